//! `locus.v1.Perception`: CAD models and segment-and-locate.

use std::sync::Arc;

use locus_proto::v1 as pb;
use locus_proto::v1::perception_server::Perception;
use prost::Name;
use tonic::{Request, Response, Status};

use super::metrics::{LocateTimings, Metrics};
use crate::blacklist::BlacklistEntry;
use crate::engine::Engine;
use crate::events::{Action, PoseEvent, Timestamp};
use crate::mesh::{MeshFormat, Units};
use crate::models::{ModelInfo, ModelSource};
use crate::perception::{LocateAsk, LocateMode, LocatePath, LocatePurpose};

use super::admission::{Admission, CancelOnDrop};
use super::convert::{self, FieldViolation, field};
use super::sensor;

const DEFAULT_MAX_INSTANCES: u32 = 16;
const MAX_INSTANCES: u32 = 256;

pub struct PerceptionService {
    engine: Arc<Engine>,
    max_points: usize,
    metrics: Option<Arc<Metrics>>,
    /// Bounds the Locate and Segment calls running and queued.
    admission: Arc<Admission>,
}

impl PerceptionService {
    /// A service admitting one heavy call per core and 16 more queued; see
    /// [`PerceptionService::with_admission`].
    pub fn new(engine: Arc<Engine>, max_points: usize) -> Self {
        let cores = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
        Self {
            engine,
            max_points,
            metrics: None,
            admission: Arc::new(Admission::new(cores, 16)),
        }
    }

    /// `slots` Locate/Segment calls at once, `queue` more waiting, the rest
    /// refused with RESOURCE_EXHAUSTED.
    #[must_use]
    pub fn with_admission(mut self, slots: usize, queue: usize) -> Self {
        self.admission = Arc::new(Admission::new(slots, queue));
        self
    }

    /// Records every Locate's timings and crop ratio in `metrics`.
    #[must_use]
    pub fn with_metrics(mut self, metrics: Option<Arc<Metrics>>) -> Self {
        self.metrics = metrics;
        self
    }
}

fn model_to_proto(m: &ModelInfo) -> pb::ModelInfo {
    let ModelInfo {
        object_type,
        diameter,
        triangles,
        surface_points,
        voting_points,
        preparation_ms,
        registered_at,
        symmetry_axis,
        stable_poses,
    } = m;
    pb::ModelInfo {
        object_type: object_type.as_str().to_owned(),
        diameter: *diameter,
        triangles: u32::try_from(*triangles).unwrap_or(u32::MAX),
        surface_points: u32::try_from(*surface_points).unwrap_or(u32::MAX),
        voting_points: u32::try_from(*voting_points).unwrap_or(u32::MAX),
        preparation_ms: *preparation_ms,
        registered_at: Some(convert::timestamp_to_proto(*registered_at)),
        symmetry_axis: symmetry_axis.map(|[x, y, z]| pb::Vec3 { x, y, z }),
        predicted_stable_poses: u32::try_from(stable_poses.predicted).unwrap_or(u32::MAX),
        symmetry: Some(convert::symmetry_to_proto(&stable_poses.symmetry)),
        stable_pose_ms: stable_poses.prediction_ms,
        stable_pose_note: stable_poses.note.clone().unwrap_or_default(),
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

#[tonic::async_trait]
impl Perception for PerceptionService {
    async fn register_model(
        &self,
        request: Request<pb::RegisterModelRequest>,
    ) -> Result<Response<pb::RegisterModelResponse>, Status> {
        let pb::RegisterModelRequest {
            object_type,
            mesh,
            format,
            units,
        } = request.into_inner();
        let object_type = convert::object_type(
            &object_type,
            &field::<pb::RegisterModelRequest>("object_type"),
        )?;
        if mesh.is_empty() {
            return Err(
                FieldViolation::new(field::<pb::RegisterModelRequest>("mesh"), "is empty").into(),
            );
        }
        let format = match pb::MeshFormat::try_from(format) {
            Ok(pb::MeshFormat::Unspecified) => MeshFormat::Detect,
            Ok(pb::MeshFormat::Stl) => MeshFormat::Stl,
            Ok(pb::MeshFormat::Ply) => MeshFormat::Ply,
            Err(_) => {
                return Err(FieldViolation::new(
                    field::<pb::RegisterModelRequest>("format"),
                    format!("{format} is not a known MeshFormat"),
                )
                .into());
            }
        };
        let units = match pb::LengthUnit::try_from(units) {
            Ok(pb::LengthUnit::Unspecified | pb::LengthUnit::Metres) => Units::Metres,
            Ok(pb::LengthUnit::Millimetres) => Units::Millimetres,
            Err(_) => {
                return Err(FieldViolation::new(
                    field::<pb::RegisterModelRequest>("units"),
                    format!("{units} is not a known LengthUnit"),
                )
                .into());
            }
        };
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
        _request: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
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
        let pb::ExportModelRequest { object_type } = request.into_inner();
        let object_type = convert::object_type(
            &object_type,
            &field::<pb::ExportModelRequest>("object_type"),
        )?;
        tracing::Span::current().record("object_type", object_type.as_str());
        let engine = self.engine.clone();
        let label = object_type.as_str().to_owned();
        let source = tokio::task::spawn_blocking(move || engine.model_source(&object_type))
            .await
            .map_err(join_error)??;
        let ModelSource {
            mesh,
            format,
            units,
        } = source;
        Ok(Response::new(pb::ExportModelResponse {
            object_type: label,
            mesh,
            format: match format {
                MeshFormat::Detect => pb::MeshFormat::Unspecified,
                MeshFormat::Stl => pb::MeshFormat::Stl,
                MeshFormat::Ply => pb::MeshFormat::Ply,
            }
            .into(),
            units: match units {
                Units::Metres => pb::LengthUnit::Metres,
                Units::Millimetres => pb::LengthUnit::Millimetres,
            }
            .into(),
        }))
    }

    async fn segment(
        &self,
        request: Request<pb::SegmentRequest>,
    ) -> Result<Response<pb::SegmentResponse>, Status> {
        let request = request.into_inner();
        let parent = pb::SegmentRequest::full_name();
        let object_type =
            convert::object_type(&request.object_type, &format!("{parent}.object_type"))?;
        // Validate everything before the blocking work.
        sensor::check(&request.cloud, &request.depth, &parent, self.max_points)?;
        let world_from_sensor =
            convert::pose(&request.sensor_pose, &format!("{parent}.sensor_pose"))?;
        let engine = self.engine.clone();
        let max_points = self.max_points;
        let permit = self.admission.enter("Segment").await?;
        let response =
            tokio::task::spawn_blocking(move || -> Result<pb::SegmentResponse, Status> {
                let _slot = permit;
                let points = sensor::points(&request.cloud, &request.depth, &parent, max_points)?;
                let cloud = points.view(max_points)?;
                let started = std::time::Instant::now();
                let s = engine.segment(&object_type, &cloud, &world_from_sensor)?;
                let segment_ms = started.elapsed().as_secs_f64() * 1e3;
                record_span(object_type.as_str(), s.points_in, s.points_kept);
                Ok(pb::SegmentResponse {
                    regions: s
                        .regions
                        .iter()
                        .map(|r| pb::Region {
                            constraint_id: r.constraint_id.0.clone(),
                            kind: convert::kind_to_proto(r.kind).into(),
                            point_count: r.points.len() as u64,
                            points: request.return_points.then(|| pb::PointCloud {
                                data: r
                                    .points
                                    .iter()
                                    .flatten()
                                    .flat_map(|c| c.to_le_bytes())
                                    .collect(),
                                point_step: 12,
                                width: u32::try_from(r.points.len()).unwrap_or(u32::MAX),
                                height: 1,
                                frame_id: "world".into(),
                            }),
                        })
                        .collect(),
                    points_in: s.points_in as u64,
                    points_kept: s.points_kept as u64,
                    points_nonfinite: s.non_finite as u64,
                    segment_ms,
                })
            })
            .await
            .map_err(join_error)??;
        Ok(Response::new(response))
    }

    async fn locate(
        &self,
        request: Request<pb::LocateRequest>,
    ) -> Result<Response<pb::LocateResponse>, Status> {
        let request = request.into_inner();
        let parent = pb::LocateRequest::full_name();
        let object_type =
            convert::object_type(&request.object_type, &format!("{parent}.object_type"))?;
        sensor::check(&request.cloud, &request.depth, &parent, self.max_points)?;
        let world_from_sensor =
            convert::pose(&request.sensor_pose, &format!("{parent}.sensor_pose"))?;
        let mode = match pb::LocateMode::try_from(request.mode) {
            Ok(pb::LocateMode::Unspecified | pb::LocateMode::Auto) => LocateMode::Auto,
            Ok(pb::LocateMode::FullScene) => LocateMode::FullScene,
            Ok(pb::LocateMode::ConstraintsOnly) => LocateMode::ConstraintsOnly,
            Err(_) => {
                return Err(FieldViolation::new(
                    format!("{parent}.mode"),
                    format!("{} is not a known LocateMode", request.mode),
                )
                .into());
            }
        };
        let max_instances = match request.max_instances {
            0 => DEFAULT_MAX_INSTANCES,
            n if n <= MAX_INSTANCES => n,
            n => {
                return Err(FieldViolation::new(
                    format!("{parent}.max_instances"),
                    format!("{n} is above the limit of {MAX_INSTANCES}"),
                )
                .into());
            }
        };
        let resting = request.resting;
        let purpose = match pb::LocatePurpose::try_from(request.purpose) {
            Ok(pb::LocatePurpose::Unspecified | pb::LocatePurpose::Inspect) => {
                LocatePurpose::Inspect
            }
            Ok(pb::LocatePurpose::Pick) => LocatePurpose::Pick,
            Err(_) => {
                return Err(FieldViolation::new(
                    format!("{parent}.purpose"),
                    format!("{} is not a known LocatePurpose", request.purpose),
                )
                .into());
            }
        };
        let ask = LocateAsk {
            mode,
            max_instances: max_instances as usize,
            purpose,
            resting,
        };
        let engine = self.engine.clone();
        let max_points = self.max_points;
        let metrics = self.metrics.clone();
        let permit = self.admission.enter("Locate").await?;
        // Dropped with this future when the client goes away or its deadline
        // passes (`deadline::DeadlineLayer` answers DEADLINE_EXCEEDED): the
        // search then stops.
        let (guard, cancel) = CancelOnDrop::new();
        let response =
            tokio::task::spawn_blocking(move || -> Result<pb::LocateResponse, Status> {
                let _slot = permit;
                let points = sensor::points(&request.cloud, &request.depth, &parent, max_points)?;
                let cloud = points.view(max_points)?;
                let o = engine.locate(&object_type, &cloud, &world_from_sensor, ask, &|| {
                    cancel.is_raised()
                })?;
                record_span(object_type.as_str(), o.points_in, o.points_searched);
                engine
                    .recent_locates()
                    .record(&object_type, &cloud, &world_from_sensor, ask, &o);
                if let Some(metrics) = &metrics {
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
                    purpose = ?purpose,
                    detections = o.detections.len(),
                    dropped_target = o.dropped_target,
                    points_in = o.points_in,
                    points_searched = o.points_searched,
                    total_ms = o.total_ms,
                    "located"
                );
                Ok(pb::LocateResponse {
                    detections: o
                        .detections
                        .iter()
                        .map(|d| pb::Detection {
                            pose: Some(convert::pose_to_proto(&d.world_from_object)),
                            score: d.score,
                            has_stable_pose: d.stable_pose.is_some(),
                            stable_pose_id: d.stable_pose.map_or(0, |s| s.0),
                            constraint_id: d
                                .constraint_id
                                .as_ref()
                                .map(|c| c.0.clone())
                                .unwrap_or_default(),
                            yaw_observable: d.yaw_observable,
                        })
                        .collect(),
                    path: match o.path {
                        LocatePath::Constraint => pb::LocatePath::Constraint,
                        LocatePath::Fallback => pb::LocatePath::Fallback,
                        LocatePath::FullScene => pb::LocatePath::FullScene,
                    }
                    .into(),
                    timings: Some(pb::Timings {
                        segment_ms: o.segment_ms,
                        estimate_ms: o.estimate_ms,
                        refine_ms: o.refine_ms,
                        total_ms: o.total_ms,
                    }),
                    points_in: o.points_in as u64,
                    points_searched: o.points_searched as u64,
                    dropped_stable_pose: o.dropped_stable_pose,
                    dropped_blacklist: o.dropped_blacklist,
                    dropped_target: o.dropped_target,
                    regions_searched: o.regions_searched,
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
        let request = request.into_inner();
        let parent = pb::SuggestPlaceRequest::full_name();
        let object_type =
            convert::object_type(&request.object_type, &format!("{parent}.object_type"))?;
        tracing::Span::current().record("object_type", object_type.as_str());
        let world_from_sensor = if request.cloud.is_none() && request.depth.is_none() {
            None
        } else {
            sensor::check(&request.cloud, &request.depth, &parent, self.max_points)?;
            Some(convert::pose(
                &request.sensor_pose,
                &format!("{parent}.sensor_pose"),
            )?)
        };
        let engine = self.engine.clone();
        let max_points = self.max_points;
        // Vision reads a whole cloud: admitted like a Segment.
        let permit = match world_from_sensor {
            Some(_) => Some(self.admission.enter("SuggestPlace").await?),
            None => None,
        };
        let s = tokio::task::spawn_blocking(move || -> Result<_, Status> {
            let _slot = permit;
            let points = match &world_from_sensor {
                Some(pose) => Some((
                    sensor::points(&request.cloud, &request.depth, &parent, max_points)?,
                    pose,
                )),
                None => None,
            };
            let frame = match &points {
                Some((points, pose)) => Some((points.view(max_points)?, *pose)),
                None => None,
            };
            Ok(engine.suggest_place(&object_type, frame.as_ref().map(|(c, p)| (c, *p)))?)
        })
        .await
        .map_err(join_error)??;
        Ok(Response::new(convert::place_suggestion_to_proto(&s)))
    }

    async fn report_outcome(
        &self,
        request: Request<pb::ReportOutcomeRequest>,
    ) -> Result<Response<pb::ReportOutcomeResponse>, Status> {
        let pb::ReportOutcomeRequest {
            object_type,
            pose,
            outcome,
            action,
            time,
            source,
            blacklist_radius,
            blacklist_ttl,
            blacklist_angle,
        } = request.into_inner();
        let parent = pb::ReportOutcomeRequest::full_name();
        let object_type = convert::object_type(&object_type, &format!("{parent}.object_type"))?;
        let world_from_object = convert::pose(&pose, &format!("{parent}.pose"))?;
        tracing::Span::current().record("object_type", object_type.as_str());
        let now = Timestamp::now();
        match pb::Outcome::try_from(outcome) {
            Ok(pb::Outcome::Success) => {
                let action = if action == pb::Action::Unspecified as i32 {
                    Action::Pick
                } else {
                    convert::action(action, &format!("{parent}.action"))?
                };
                let time = time
                    .map(|t| convert::timestamp(&t, &format!("{parent}.time")))
                    .transpose()?
                    .unwrap_or(now);
                crate::events::check_source(&source)
                    .map_err(|e| FieldViolation::new(format!("{parent}.source"), e))?;
                let event = PoseEvent {
                    object_type,
                    world_from_object,
                    action,
                    time,
                    source,
                };
                let ids = self.engine.record(vec![event]).await?;
                Ok(Response::new(pb::ReportOutcomeResponse {
                    event_id: ids.first().map_or(0, |id| id.0),
                    blacklisted_until: None,
                }))
            }
            Ok(pb::Outcome::Failure) => {
                let spec = convert::blacklist_spec(
                    blacklist_radius,
                    blacklist_angle,
                    blacklist_ttl.as_ref(),
                    &parent,
                )?;
                let expires = now.plus_seconds(spec.ttl_s);
                let entry = BlacklistEntry {
                    object_type,
                    world_from_object,
                    radius: spec.radius,
                    angle: spec.angle,
                    expires,
                };
                let engine = self.engine.clone();
                tokio::task::spawn_blocking(move || engine.blacklist(entry))
                    .await
                    .map_err(join_error)??;
                Ok(Response::new(pb::ReportOutcomeResponse {
                    event_id: 0,
                    blacklisted_until: Some(convert::timestamp_to_proto(expires)),
                }))
            }
            Ok(pb::Outcome::Unspecified) | Err(_) => Err(FieldViolation::new(
                format!("{parent}.outcome"),
                "must be OUTCOME_SUCCESS or OUTCOME_FAILURE",
            )
            .into()),
        }
    }
}
