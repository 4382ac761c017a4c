//! `locus.v1.Perception`: CAD models and segment-and-locate.

use std::sync::Arc;

use locus_proto::v1 as pb;
use locus_proto::v1::perception_server::Perception;
use tonic::{Request, Response, Status};

use crate::engine::Engine;

pub struct PerceptionService {
    #[allow(dead_code)]
    engine: Arc<Engine>,
}

impl PerceptionService {
    pub fn new(engine: Arc<Engine>) -> Self {
        Self { engine }
    }
}

fn missing(rpc: &str) -> Status {
    Status::unimplemented(format!(
        "{rpc}: CAD models, segmentation and pose estimation (issue 4) are not in this build"
    ))
}

#[tonic::async_trait]
impl Perception for PerceptionService {
    async fn register_model(
        &self,
        _request: Request<pb::RegisterModelRequest>,
    ) -> Result<Response<pb::RegisterModelResponse>, Status> {
        Err(missing("RegisterModel"))
    }

    async fn list_models(
        &self,
        _request: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
        Err(missing("ListModels"))
    }

    async fn segment(
        &self,
        _request: Request<pb::SegmentRequest>,
    ) -> Result<Response<pb::SegmentResponse>, Status> {
        Err(missing("Segment"))
    }

    async fn locate(
        &self,
        _request: Request<pb::LocateRequest>,
    ) -> Result<Response<pb::LocateResponse>, Status> {
        Err(missing("Locate"))
    }

    async fn report_outcome(
        &self,
        _request: Request<pb::ReportOutcomeRequest>,
    ) -> Result<Response<pb::ReportOutcomeResponse>, Status> {
        Err(missing("ReportOutcome"))
    }
}
