//! `locus.v1.Perception` at the door: each request becomes its domain query
//! by `TryFrom`, destructuring every field, so a field added to the proto
//! breaks the build here until it is handled; and each answer goes back to
//! proto.
//!
//! A Segment's or Locate's points stay as sent (`cloud` or `depth`): the
//! handler checks them against the server's limits before admission
//! ([`crate::service::sensor::check`]) and reads them in the blocking task,
//! where a depth image is unprojected.

use locus_proto::v1 as pb;
use nalgebra::Isometry3;
use prost::Name;

use crate::events::{self, Action, ObjectType, Timestamp};
use crate::mesh::{MeshFormat, Units};
use crate::model_registry::{ModelInfo, ModelSource};
use crate::segment::{Region, Segmentation};
use crate::segment_and_locate::{
    LocateAsk, LocateMode, LocateOutcome, LocatePath, LocatePurpose, LocatedPart,
};

use super::{BlacklistSpec, Checked, FieldViolation, field};

/// Detections of a Locate that leaves `max_instances` at 0.
const DEFAULT_MAX_INSTANCES: u32 = 16;
/// The most detections a Locate may ask for.
const MAX_INSTANCES: u32 = 256;

// ---- RegisterModel, ExportModel, ListModels -----------------------------------

/// What a RegisterModel asks for: a mesh, as sent, and how to read it.
pub struct ModelRegistration {
    pub object_type: ObjectType,
    pub mesh: Vec<u8>,
    pub format: MeshFormat,
    pub units: Units,
}

impl TryFrom<pb::RegisterModelRequest> for ModelRegistration {
    type Error = FieldViolation;

    fn try_from(request: pb::RegisterModelRequest) -> Checked<Self> {
        let pb::RegisterModelRequest {
            object_type,
            mesh,
            format,
            units,
        } = request;
        let object_type = super::object_type(
            &object_type,
            &field::<pb::RegisterModelRequest>("object_type"),
        )?;
        if mesh.is_empty() {
            return Err(FieldViolation::new(
                field::<pb::RegisterModelRequest>("mesh"),
                "is empty",
            ));
        }
        let format = mesh_format(format, &field::<pb::RegisterModelRequest>("format"))?;
        let units = length_unit(units, &field::<pb::RegisterModelRequest>("units"))?;
        Ok(Self {
            object_type,
            mesh,
            format,
            units,
        })
    }
}

/// UNSPECIFIED asks the server to tell STL from PLY by content.
pub fn mesh_format(code: i32, field: &str) -> Checked<MeshFormat> {
    match pb::MeshFormat::try_from(code) {
        Ok(pb::MeshFormat::Unspecified) => Ok(MeshFormat::Detect),
        Ok(pb::MeshFormat::Stl) => Ok(MeshFormat::Stl),
        Ok(pb::MeshFormat::Ply) => Ok(MeshFormat::Ply),
        Err(_) => Err(FieldViolation::new(
            field,
            format!("{code} is not a known MeshFormat"),
        )),
    }
}

/// UNSPECIFIED is metres.
pub fn length_unit(code: i32, field: &str) -> Checked<Units> {
    match pb::LengthUnit::try_from(code) {
        Ok(pb::LengthUnit::Unspecified | pb::LengthUnit::Metres) => Ok(Units::Metres),
        Ok(pb::LengthUnit::Millimetres) => Ok(Units::Millimetres),
        Err(_) => Err(FieldViolation::new(
            field,
            format!("{code} is not a known LengthUnit"),
        )),
    }
}

pub fn mesh_format_to_proto(format: MeshFormat) -> pb::MeshFormat {
    match format {
        MeshFormat::Detect => pb::MeshFormat::Unspecified,
        MeshFormat::Stl => pb::MeshFormat::Stl,
        MeshFormat::Ply => pb::MeshFormat::Ply,
    }
}

pub fn length_unit_to_proto(units: Units) -> pb::LengthUnit {
    match units {
        Units::Metres => pb::LengthUnit::Metres,
        Units::Millimetres => pb::LengthUnit::Millimetres,
    }
}

/// What an ExportModel asks for: the mesh registered for a type.
pub struct ModelExport {
    pub object_type: ObjectType,
}

impl TryFrom<pb::ExportModelRequest> for ModelExport {
    type Error = FieldViolation;

    fn try_from(request: pb::ExportModelRequest) -> Checked<Self> {
        let pb::ExportModelRequest { object_type } = request;
        let object_type = super::object_type(
            &object_type,
            &field::<pb::ExportModelRequest>("object_type"),
        )?;
        Ok(Self { object_type })
    }
}

/// The mesh of `object_type` as it was registered.
pub fn model_source_to_proto(
    object_type: &ObjectType,
    source: ModelSource,
) -> pb::ExportModelResponse {
    let ModelSource {
        mesh,
        format,
        units,
    } = source;
    pb::ExportModelResponse {
        object_type: object_type.as_str().to_owned(),
        mesh,
        format: mesh_format_to_proto(format).into(),
        units: length_unit_to_proto(units).into(),
    }
}

pub fn model_to_proto(m: &ModelInfo) -> pb::ModelInfo {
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
        registered_at: Some(super::timestamp_to_proto(*registered_at)),
        symmetry_axis: symmetry_axis.map(|[x, y, z]| pb::Vec3 { x, y, z }),
        predicted_stable_poses: u32::try_from(stable_poses.predicted).unwrap_or(u32::MAX),
        symmetry: Some(super::symmetry_to_proto(&stable_poses.symmetry)),
        stable_pose_ms: stable_poses.prediction_ms,
        stable_pose_note: stable_poses.note.clone().unwrap_or_default(),
    }
}

// ---- Segment ------------------------------------------------------------------

/// What a Segment asks for.
pub struct SegmentQuery {
    pub object_type: ObjectType,
    pub world_from_sensor: Isometry3<f64>,
    /// The points as sent: exactly one of the two, checked by the handler.
    pub cloud: Option<pb::PointCloud>,
    pub depth: Option<pb::DepthImage>,
    /// Send each region's points back, not only their count.
    pub return_points: bool,
}

impl TryFrom<pb::SegmentRequest> for SegmentQuery {
    type Error = FieldViolation;

    fn try_from(request: pb::SegmentRequest) -> Checked<Self> {
        let pb::SegmentRequest {
            object_type,
            cloud,
            sensor_pose,
            return_points,
            depth,
        } = request;
        let object_type =
            super::object_type(&object_type, &field::<pb::SegmentRequest>("object_type"))?;
        let world_from_sensor =
            super::pose(&sensor_pose, &field::<pb::SegmentRequest>("sensor_pose"))?;
        Ok(Self {
            object_type,
            world_from_sensor,
            cloud,
            depth,
            return_points,
        })
    }
}

/// A segmentation's answer; `segment_ms` is the time it took.
pub fn segment_response(
    s: &Segmentation,
    return_points: bool,
    segment_ms: f64,
) -> pb::SegmentResponse {
    let Segmentation {
        regions,
        points_in,
        points_kept,
        non_finite,
    } = s;
    pb::SegmentResponse {
        regions: regions
            .iter()
            .map(|r| region_to_proto(r, return_points))
            .collect(),
        points_in: *points_in as u64,
        points_kept: *points_kept as u64,
        points_nonfinite: *non_finite as u64,
        segment_ms,
    }
}

/// A region, its points (world frame, packed xyz) when `with_points`.
pub fn region_to_proto(r: &Region, with_points: bool) -> pb::Region {
    let Region {
        constraint_id,
        kind,
        points,
    } = r;
    pb::Region {
        constraint_id: constraint_id.0.clone(),
        kind: super::kind_to_proto(*kind).into(),
        point_count: points.len() as u64,
        points: with_points.then(|| pb::PointCloud {
            data: points
                .iter()
                .flatten()
                .flat_map(|c| c.to_le_bytes())
                .collect(),
            point_step: 12,
            width: u32::try_from(points.len()).unwrap_or(u32::MAX),
            height: 1,
            frame_id: "world".into(),
        }),
    }
}

// ---- Locate -------------------------------------------------------------------

/// What a Locate asks for.
pub struct LocateQuery {
    pub object_type: ObjectType,
    pub world_from_sensor: Isometry3<f64>,
    pub ask: LocateAsk,
    /// The points as sent: exactly one of the two, checked by the handler.
    pub cloud: Option<pb::PointCloud>,
    pub depth: Option<pb::DepthImage>,
}

impl TryFrom<pb::LocateRequest> for LocateQuery {
    type Error = FieldViolation;

    fn try_from(request: pb::LocateRequest) -> Checked<Self> {
        let pb::LocateRequest {
            object_type,
            cloud,
            sensor_pose,
            mode,
            max_instances,
            purpose,
            depth,
            resting,
        } = request;
        let object_type =
            super::object_type(&object_type, &field::<pb::LocateRequest>("object_type"))?;
        let world_from_sensor =
            super::pose(&sensor_pose, &field::<pb::LocateRequest>("sensor_pose"))?;
        let ask = LocateAsk {
            mode: locate_mode(mode, &field::<pb::LocateRequest>("mode"))?,
            max_instances: max_instances_or_default(
                max_instances,
                &field::<pb::LocateRequest>("max_instances"),
            )?,
            purpose: locate_purpose(purpose, &field::<pb::LocateRequest>("purpose"))?,
            resting,
        };
        Ok(Self {
            object_type,
            world_from_sensor,
            ask,
            cloud,
            depth,
        })
    }
}

/// UNSPECIFIED is AUTO.
pub fn locate_mode(code: i32, field: &str) -> Checked<LocateMode> {
    match pb::LocateMode::try_from(code) {
        Ok(pb::LocateMode::Unspecified | pb::LocateMode::Auto) => Ok(LocateMode::Auto),
        Ok(pb::LocateMode::FullScene) => Ok(LocateMode::FullScene),
        Ok(pb::LocateMode::ConstraintsOnly) => Ok(LocateMode::ConstraintsOnly),
        Err(_) => Err(FieldViolation::new(
            field,
            format!("{code} is not a known LocateMode"),
        )),
    }
}

/// UNSPECIFIED is INSPECT.
pub fn locate_purpose(code: i32, field: &str) -> Checked<LocatePurpose> {
    match pb::LocatePurpose::try_from(code) {
        Ok(pb::LocatePurpose::Unspecified | pb::LocatePurpose::Inspect) => {
            Ok(LocatePurpose::Inspect)
        }
        Ok(pb::LocatePurpose::Pick) => Ok(LocatePurpose::Pick),
        Err(_) => Err(FieldViolation::new(
            field,
            format!("{code} is not a known LocatePurpose"),
        )),
    }
}

/// 0 is [`DEFAULT_MAX_INSTANCES`]; at most [`MAX_INSTANCES`].
fn max_instances_or_default(n: u32, field: &str) -> Checked<usize> {
    match n {
        0 => Ok(DEFAULT_MAX_INSTANCES as usize),
        n if n <= MAX_INSTANCES => Ok(n as usize),
        n => Err(FieldViolation::new(
            field,
            format!("{n} is above the limit of {MAX_INSTANCES}"),
        )),
    }
}

pub fn locate_path_to_proto(path: LocatePath) -> pb::LocatePath {
    match path {
        LocatePath::Constraint => pb::LocatePath::Constraint,
        LocatePath::Fallback => pb::LocatePath::Fallback,
        LocatePath::FullScene => pb::LocatePath::FullScene,
    }
}

pub fn detection_to_proto(d: &LocatedPart) -> pb::Detection {
    let LocatedPart {
        world_from_object,
        score,
        stable_pose,
        constraint_id,
        yaw_observable,
    } = d;
    pb::Detection {
        pose: Some(super::pose_to_proto(world_from_object)),
        score: *score,
        has_stable_pose: stable_pose.is_some(),
        stable_pose_id: stable_pose.map_or(0, |s| s.0),
        constraint_id: constraint_id
            .as_ref()
            .map(|c| c.0.clone())
            .unwrap_or_default(),
        yaw_observable: *yaw_observable,
    }
}

pub fn locate_response(o: &LocateOutcome) -> pb::LocateResponse {
    let LocateOutcome {
        detections,
        path,
        segment_ms,
        estimate_ms,
        refine_ms,
        total_ms,
        points_in,
        points_searched,
        dropped_stable_pose,
        dropped_blacklist,
        dropped_target,
        regions_searched,
    } = o;
    pb::LocateResponse {
        detections: detections.iter().map(detection_to_proto).collect(),
        path: locate_path_to_proto(*path).into(),
        timings: Some(pb::Timings {
            segment_ms: *segment_ms,
            estimate_ms: *estimate_ms,
            refine_ms: *refine_ms,
            total_ms: *total_ms,
        }),
        points_in: *points_in as u64,
        points_searched: *points_searched as u64,
        dropped_stable_pose: *dropped_stable_pose,
        dropped_blacklist: *dropped_blacklist,
        dropped_target: *dropped_target,
        regions_searched: *regions_searched,
    }
}

// ---- SuggestPlace -------------------------------------------------------------

/// What a SuggestPlace asks for.
pub struct PlaceQuery {
    pub object_type: ObjectType,
    /// A frame of the cell, when sent: its slots are then checked by vision.
    pub frame: Option<PlaceFrame>,
}

/// A SuggestPlace's frame: the points as sent (exactly one of the two,
/// checked by the handler) and where the sensor was.
pub struct PlaceFrame {
    pub world_from_sensor: Isometry3<f64>,
    pub cloud: Option<pb::PointCloud>,
    pub depth: Option<pb::DepthImage>,
}

impl TryFrom<pb::SuggestPlaceRequest> for PlaceQuery {
    type Error = FieldViolation;

    fn try_from(request: pb::SuggestPlaceRequest) -> Checked<Self> {
        let pb::SuggestPlaceRequest {
            object_type,
            cloud,
            sensor_pose,
            depth,
        } = request;
        let f = field::<pb::SuggestPlaceRequest>;
        let object_type = super::object_type(&object_type, &f("object_type"))?;
        let frame = if cloud.is_none() && depth.is_none() {
            None
        } else {
            Some(PlaceFrame {
                world_from_sensor: super::pose(&sensor_pose, &f("sensor_pose"))?,
                cloud,
                depth,
            })
        };
        Ok(Self { object_type, frame })
    }
}

// ---- ReportOutcome ------------------------------------------------------------

/// What a ReportOutcome says happened at a pose.
pub struct OutcomeReport {
    pub object_type: ObjectType,
    pub world_from_object: Isometry3<f64>,
    pub outcome: Reported,
}

/// The two outcomes and what each carries.
pub enum Reported {
    /// The part was where Locus said: a pose event (`time` `None` is now).
    Success {
        action: Action,
        time: Option<Timestamp>,
        source: String,
    },
    /// It was not: blacklist the pose, this much around it.
    Failure(BlacklistSpec),
}

impl TryFrom<pb::ReportOutcomeRequest> for OutcomeReport {
    type Error = FieldViolation;

    fn try_from(request: pb::ReportOutcomeRequest) -> Checked<Self> {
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
        } = request;
        let f = field::<pb::ReportOutcomeRequest>;
        let object_type = super::object_type(&object_type, &f("object_type"))?;
        let world_from_object = super::pose(&pose, &f("pose"))?;
        let outcome = match pb::Outcome::try_from(outcome) {
            Ok(pb::Outcome::Success) => {
                let action = if action == pb::Action::Unspecified as i32 {
                    Action::Pick
                } else {
                    super::action(action, &f("action"))?
                };
                let time = time.map(|t| super::timestamp(&t, &f("time"))).transpose()?;
                events::check_source(&source).map_err(|e| FieldViolation::new(f("source"), e))?;
                Reported::Success {
                    action,
                    time,
                    source,
                }
            }
            Ok(pb::Outcome::Failure) => Reported::Failure(super::blacklist_spec(
                blacklist_radius,
                blacklist_angle,
                blacklist_ttl.as_ref(),
                &pb::ReportOutcomeRequest::full_name(),
            )?),
            Ok(pb::Outcome::Unspecified) | Err(_) => {
                return Err(FieldViolation::new(
                    f("outcome"),
                    "must be OUTCOME_SUCCESS or OUTCOME_FAILURE",
                ));
            }
        };
        Ok(Self {
            object_type,
            world_from_object,
            outcome,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn locate() -> pb::LocateRequest {
        pb::LocateRequest {
            object_type: "cube".into(),
            cloud: None,
            sensor_pose: Some(super::super::pose_to_proto(&Isometry3::identity())),
            mode: 0,
            max_instances: 0,
            purpose: 0,
            depth: None,
            resting: false,
        }
    }

    fn field_of(r: pb::LocateRequest) -> String {
        LocateQuery::try_from(r)
            .err()
            .map(|e| e.field)
            .unwrap_or_default()
    }

    #[test]
    fn a_locate_takes_defaults_and_names_the_field_it_breaks() {
        let q = LocateQuery::try_from(locate()).unwrap();
        assert_eq!(
            q.ask,
            LocateAsk {
                mode: LocateMode::Auto,
                max_instances: DEFAULT_MAX_INSTANCES as usize,
                purpose: LocatePurpose::Inspect,
                resting: false,
            }
        );
        let lr = "locus.v1.LocateRequest";
        assert_eq!(
            field_of(pb::LocateRequest {
                mode: 42,
                ..locate()
            }),
            format!("{lr}.mode")
        );
        assert_eq!(
            field_of(pb::LocateRequest {
                purpose: 42,
                ..locate()
            }),
            format!("{lr}.purpose")
        );
        assert_eq!(
            field_of(pb::LocateRequest {
                max_instances: MAX_INSTANCES + 1,
                ..locate()
            }),
            format!("{lr}.max_instances")
        );
        assert_eq!(
            field_of(pb::LocateRequest {
                sensor_pose: None,
                ..locate()
            }),
            format!("{lr}.sensor_pose")
        );
    }

    #[test]
    fn an_outcome_is_success_or_failure_and_a_success_defaults_to_a_pick() {
        let report = |outcome: pb::Outcome| pb::ReportOutcomeRequest {
            object_type: "cube".into(),
            pose: Some(super::super::pose_to_proto(&Isometry3::identity())),
            outcome: outcome.into(),
            ..Default::default()
        };
        let success = OutcomeReport::try_from(report(pb::Outcome::Success)).unwrap();
        assert!(matches!(
            success.outcome,
            Reported::Success {
                action: Action::Pick,
                time: None,
                ..
            }
        ));
        let failure = OutcomeReport::try_from(report(pb::Outcome::Failure)).unwrap();
        assert!(matches!(failure.outcome, Reported::Failure(_)));
        let e = OutcomeReport::try_from(report(pb::Outcome::Unspecified))
            .err()
            .unwrap();
        assert_eq!(e.field, "locus.v1.ReportOutcomeRequest.outcome");
    }

    #[test]
    fn mesh_enums_round_trip() {
        for f in [MeshFormat::Detect, MeshFormat::Stl, MeshFormat::Ply] {
            assert_eq!(mesh_format(mesh_format_to_proto(f).into(), "f"), Ok(f));
        }
        for u in [Units::Metres, Units::Millimetres] {
            assert_eq!(length_unit(length_unit_to_proto(u).into(), "u"), Ok(u));
        }
        assert_eq!(
            mesh_format(9, "locus.v1.RegisterModelRequest.format")
                .unwrap_err()
                .field,
            "locus.v1.RegisterModelRequest.format"
        );
    }
}
