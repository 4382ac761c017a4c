//! `locus.v1.Perception`: CAD models and segment-and-locate.

use std::sync::Arc;

use locus_proto::v1 as pb;
use locus_proto::v1::perception_server::Perception;
use prost::Name;
use tonic::{Request, Response, Status};

use super::metrics::{LocateTimings, Metrics};
use crate::blacklist::BlacklistEntry;
use crate::cloud::CloudView;
use crate::config::DEFAULT_LOCATE_QUEUE_BYTES;
use crate::engine::Engine;
use crate::events::{ObjectType, PoseEvent, Timestamp};
use crate::place::PlaceSuggestion;
use crate::segment_and_locate::LocateOutcome;

use super::admission::{Admission, CancelOnDrop};
use super::convert;
use super::convert::perception::{
    LocateQuery, ModelExport, ModelRegistration, OutcomeReport, PlaceFrame, PlaceQuery, Reported,
    SegmentQuery, locate_response, model_source_to_proto, model_to_proto, segment_response,
};
use super::sensor;

pub struct PerceptionService {
    engine: Arc<Engine>,
    max_points: usize,
    metrics: Option<Arc<Metrics>>,
    /// Bounds the Locate and Segment calls running and queued.
    admission: Arc<Admission>,
}

impl PerceptionService {
    /// A service admitting one heavy call per core and 16 more queued,
    /// holding at most [`DEFAULT_LOCATE_QUEUE_BYTES`] of clouds; see
    /// [`PerceptionService::with_admission`].
    pub fn new(engine: Arc<Engine>, max_points: usize) -> Self {
        let cores = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
        Self {
            engine,
            max_points,
            metrics: None,
            admission: Arc::new(Admission::new(cores, 16, DEFAULT_LOCATE_QUEUE_BYTES)),
        }
    }

    /// `slots` Locate/Segment calls at once, `queue` more waiting while
    /// their clouds and depth images total at most `queue_bytes`, the rest
    /// refused with RESOURCE_EXHAUSTED.
    #[must_use]
    pub fn with_admission(mut self, slots: usize, queue: usize, queue_bytes: usize) -> Self {
        self.admission = Arc::new(Admission::new(slots, queue, queue_bytes));
        self
    }

    /// Records every Locate's timings and crop ratio in `metrics`.
    #[must_use]
    pub fn with_metrics(mut self, metrics: Option<Arc<Metrics>>) -> Self {
        self.metrics = metrics;
        self
    }

    /// The admission of the heavy calls, for the metrics to read.
    #[must_use]
    pub fn admission(&self) -> Arc<Admission> {
        self.admission.clone()
    }
}

fn join_error(e: tokio::task::JoinError) -> Status {
    Status::internal(format!("worker task failed: {e}"))
}

fn record_span(object_type: &str, points_in: usize, points_out: usize) {
    let span = tracing::Span::current();
    span.record("object_type", object_type);
    span.record("points_in", points_in);
    span.record("points_out", points_out);
}

impl PerceptionService {
    /// A successful outcome: its pose event, stored.
    async fn record_success(&self, event: PoseEvent) -> Result<pb::ReportOutcomeResponse, Status> {
        let ids = self.engine.record(vec![event]).await?;
        Ok(pb::ReportOutcomeResponse {
            event_id: ids.first().map_or(0, |id| id.0),
            blacklisted_until: None,
        })
    }

    /// A failed outcome: the pose blacklisted until `entry.expires`.
    async fn blacklist_failure(
        &self,
        entry: BlacklistEntry,
    ) -> Result<pb::ReportOutcomeResponse, Status> {
        let expires = entry.expires;
        let engine = self.engine.clone();
        tokio::task::spawn_blocking(move || engine.blacklist(entry))
            .await
            .map_err(join_error)??;
        Ok(pb::ReportOutcomeResponse {
            event_id: 0,
            blacklisted_until: Some(convert::timestamp_to_proto(expires)),
        })
    }
}

/// A Segment, in the blocking pool: read the points, crop them, answer.
fn segment_blocking(
    engine: &Engine,
    query: &SegmentQuery,
    max_points: usize,
) -> Result<pb::SegmentResponse, Status> {
    let parent = pb::SegmentRequest::full_name();
    let points = sensor::points(&query.cloud, &query.depth, &parent, max_points)?;
    let cloud = points.view(max_points)?;
    let started = std::time::Instant::now();
    let s = engine.segment(&query.object_type, &cloud, &query.world_from_sensor)?;
    let segment_ms = started.elapsed().as_secs_f64() * 1e3;
    record_span(query.object_type.as_str(), s.points_in, s.points_kept);
    Ok(segment_response(&s, query.return_points, segment_ms))
}

/// A Locate, in the blocking pool: read the points, search until `stop`
/// says so, record what was found, answer.
fn locate_blocking(
    engine: &Engine,
    metrics: Option<&Metrics>,
    query: &LocateQuery,
    max_points: usize,
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<pb::LocateResponse, Status> {
    let parent = pb::LocateRequest::full_name();
    let points = sensor::points(&query.cloud, &query.depth, &parent, max_points)?;
    let cloud = points.view(max_points)?;
    let o = engine.locate(
        &query.object_type,
        &cloud,
        &query.world_from_sensor,
        query.ask,
        stop,
    )?;
    record_locate(engine, metrics, query, &cloud, &o);
    Ok(locate_response(&o))
}

/// A SuggestPlace, in the blocking pool: read the frame's points, when sent,
/// and suggest.
fn suggest_place_blocking(
    engine: &Engine,
    object_type: &ObjectType,
    frame: Option<&PlaceFrame>,
    max_points: usize,
) -> Result<PlaceSuggestion, Status> {
    let parent = pb::SuggestPlaceRequest::full_name();
    let Some(frame) = frame else {
        return Ok(engine.suggest_place(object_type, None)?);
    };
    let points = sensor::points(&frame.cloud, &frame.depth, &parent, max_points)?;
    let cloud = points.view(max_points)?;
    Ok(engine.suggest_place(object_type, Some((&cloud, &frame.world_from_sensor)))?)
}

/// What a Locate leaves behind: its span fields, the web view's recent
/// locates, the metrics, and a log line.
fn record_locate(
    engine: &Engine,
    metrics: Option<&Metrics>,
    query: &LocateQuery,
    cloud: &CloudView<'_>,
    o: &LocateOutcome,
) {
    let object_type = &query.object_type;
    record_span(object_type.as_str(), o.points_in, o.points_searched);
    engine
        .recent_locates()
        .record(object_type, cloud, &query.world_from_sensor, query.ask, o);
    if let Some(metrics) = metrics {
        metrics.locate(
            o.path,
            LocateTimings {
                segment_ms: o.segment_ms,
                estimate_ms: o.estimate_ms,
                refine_ms: o.refine_ms,
                total_ms: o.total_ms,
                points_in: o.points_in,
                points_searched: o.points_searched,
            },
        );
    }
    tracing::info!(
        object_type = %object_type,
        path = ?o.path,
        purpose = ?query.ask.purpose,
        detections = o.detections.len(),
        dropped_target = o.dropped_target,
        points_in = o.points_in,
        points_searched = o.points_searched,
        total_ms = o.total_ms,
        "located"
    );
}

#[tonic::async_trait]
impl Perception for PerceptionService {
    async fn register_model(
        &self,
        request: Request<pb::RegisterModelRequest>,
    ) -> Result<Response<pb::RegisterModelResponse>, Status> {
        let ModelRegistration {
            object_type,
            mesh,
            format,
            units,
        } = request.into_inner().try_into()?;
        tracing::Span::current().record("object_type", object_type.as_str());
        let engine = self.engine.clone();
        let info = tokio::task::spawn_blocking(move || {
            engine.register_model(object_type, &mesh, format, units)
        })
        .await
        .map_err(join_error)??;
        tracing::info!(object_type = %info.object_type, diameter = info.diameter, preparation_ms = info.preparation_ms, predicted_stable_poses = info.stable_poses.predicted, stable_pose_ms = info.stable_poses.prediction_ms, "model registered");
        Ok(Response::new(pb::RegisterModelResponse {
            model: Some(model_to_proto(&info)),
        }))
    }

    async fn list_models(
        &self,
        request: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
        let pb::ListModelsRequest {} = request.into_inner();
        let models = self
            .engine
            .list_models()
            .iter()
            .map(model_to_proto)
            .collect();
        Ok(Response::new(pb::ListModelsResponse { models }))
    }

    async fn export_model(
        &self,
        request: Request<pb::ExportModelRequest>,
    ) -> Result<Response<pb::ExportModelResponse>, Status> {
        let ModelExport { object_type } = request.into_inner().try_into()?;
        tracing::Span::current().record("object_type", object_type.as_str());
        let engine = self.engine.clone();
        let label = object_type.clone();
        let source = tokio::task::spawn_blocking(move || engine.model_source(&object_type))
            .await
            .map_err(join_error)??;
        Ok(Response::new(model_source_to_proto(&label, source)))
    }

    async fn segment(
        &self,
        request: Request<pb::SegmentRequest>,
    ) -> Result<Response<pb::SegmentResponse>, Status> {
        let query = SegmentQuery::try_from(request.into_inner())?;
        // Validate everything before the blocking work.
        let parent = pb::SegmentRequest::full_name();
        sensor::check(&query.cloud, &query.depth, &parent, self.max_points)?;
        let engine = self.engine.clone();
        let max_points = self.max_points;
        let bytes = sensor::held_bytes(&query.cloud, &query.depth);
        let permit = self.admission.enter("Segment", bytes).await?;
        let response = tokio::task::spawn_blocking(move || {
            let _slot = permit;
            segment_blocking(&engine, &query, max_points)
        })
        .await
        .map_err(join_error)??;
        Ok(Response::new(response))
    }

    async fn locate(
        &self,
        request: Request<pb::LocateRequest>,
    ) -> Result<Response<pb::LocateResponse>, Status> {
        let query = LocateQuery::try_from(request.into_inner())?;
        let parent = pb::LocateRequest::full_name();
        sensor::check(&query.cloud, &query.depth, &parent, self.max_points)?;
        let engine = self.engine.clone();
        let max_points = self.max_points;
        let metrics = self.metrics.clone();
        let bytes = sensor::held_bytes(&query.cloud, &query.depth);
        let permit = self.admission.enter("Locate", bytes).await?;
        // Dropped with this future when the client goes away or its deadline
        // passes (`deadline::DeadlineLayer` answers DEADLINE_EXCEEDED): the
        // search then stops.
        let (guard, cancel) = CancelOnDrop::new();
        let response = tokio::task::spawn_blocking(move || {
            let _slot = permit;
            locate_blocking(&engine, metrics.as_deref(), &query, max_points, &|| {
                cancel.is_raised()
            })
        })
        .await
        .map_err(join_error)??;
        guard.finish();
        Ok(Response::new(response))
    }

    async fn suggest_place(
        &self,
        request: Request<pb::SuggestPlaceRequest>,
    ) -> Result<Response<pb::SuggestPlaceResponse>, Status> {
        let PlaceQuery { object_type, frame } = request.into_inner().try_into()?;
        tracing::Span::current().record("object_type", object_type.as_str());
        let parent = pb::SuggestPlaceRequest::full_name();
        if let Some(f) = &frame {
            sensor::check(&f.cloud, &f.depth, &parent, self.max_points)?;
        }
        let engine = self.engine.clone();
        let max_points = self.max_points;
        // Vision reads a whole cloud: admitted like a Segment.
        let permit = match &frame {
            Some(f) => {
                let bytes = sensor::held_bytes(&f.cloud, &f.depth);
                Some(self.admission.enter("SuggestPlace", bytes).await?)
            }
            None => None,
        };
        let s = tokio::task::spawn_blocking(move || {
            let _slot = permit;
            suggest_place_blocking(&engine, &object_type, frame.as_ref(), max_points)
        })
        .await
        .map_err(join_error)??;
        Ok(Response::new(convert::place_suggestion_to_proto(&s)))
    }

    async fn report_outcome(
        &self,
        request: Request<pb::ReportOutcomeRequest>,
    ) -> Result<Response<pb::ReportOutcomeResponse>, Status> {
        let OutcomeReport {
            object_type,
            world_from_object,
            outcome,
        } = request.into_inner().try_into()?;
        tracing::Span::current().record("object_type", object_type.as_str());
        let now = Timestamp::now();
        let response = match outcome {
            Reported::Success {
                action,
                time,
                source,
            } => {
                self.record_success(PoseEvent {
                    object_type,
                    world_from_object,
                    action,
                    time: time.unwrap_or(now),
                    source,
                })
                .await?
            }
            Reported::Failure(spec) => {
                self.blacklist_failure(BlacklistEntry {
                    object_type,
                    world_from_object,
                    radius: spec.radius,
                    angle: spec.angle,
                    expires: now.plus_seconds(spec.ttl_s),
                })
                .await?
            }
        };
        Ok(Response::new(response))
    }
}
