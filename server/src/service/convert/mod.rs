//! The door: validation of every incoming message and conversion between the
//! proto types and the domain types. A violation names the field as
//! `locus.v1.Type.field` and the rule it broke.

pub mod context;
pub mod perception;

use locus_proto::v1 as pb;
use nalgebra::Isometry3;

use crate::events::{self, Action, EventError, ObjectType, PoseEvent, Timestamp};

/// A field that broke a rule.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct FieldViolation {
    pub field: String,
    pub message: String,
}

impl FieldViolation {
    pub fn new(field: impl Into<String>, message: impl std::fmt::Display) -> Self {
        Self {
            field: field.into(),
            message: message.to_string(),
        }
    }

    /// Prefixes the path with its parent, `parent.field`.
    #[must_use]
    pub fn within(self, parent: &str) -> Self {
        Self {
            field: format!("{parent}.{}", self.field),
            message: self.message,
        }
    }
}

impl From<FieldViolation> for tonic::Status {
    fn from(v: FieldViolation) -> Self {
        tonic::Status::invalid_argument(v.to_string())
    }
}

pub type Checked<T> = Result<T, FieldViolation>;

/// The path of a field of message `M`, `locus.v1.M.field`, with the
/// message's name from prost ([`prost::Name`]), so a renamed message cannot
/// leave a stale path behind.
#[must_use]
pub fn field<M: prost::Name>(field: &str) -> String {
    format!("{}.{field}", M::full_name())
}

/// A required sub-message.
pub fn required<'a, T>(value: &'a Option<T>, field: &str) -> Checked<&'a T> {
    value
        .as_ref()
        .ok_or_else(|| FieldViolation::new(field, "is required"))
}

pub fn object_type(label: &str, field: &str) -> Checked<ObjectType> {
    ObjectType::try_new(label).map_err(|e| FieldViolation::new(field, e))
}

/// An optional filter label: empty means "all object types".
pub fn optional_object_type(label: &str, field: &str) -> Checked<Option<ObjectType>> {
    if label.is_empty() {
        Ok(None)
    } else {
        object_type(label, field).map(Some)
    }
}

/// `parent` is the path of the Pose field, e.g. `locus.v1.PoseEvent.pose`.
pub fn pose(pose: &Option<pb::Pose>, parent: &str) -> Checked<Isometry3<f64>> {
    pose_at(pose, &|| parent.to_owned())
}

/// [`pose`], with the Pose field's path built only for a violation: a
/// valid pose costs no formatting (RecordEvent's hot path).
fn pose_at(pose: &Option<pb::Pose>, parent: &dyn Fn() -> String) -> Checked<Isometry3<f64>> {
    let required = |name: &str| FieldViolation::new(format!("{}.{name}", parent()), "is required");
    let p = pose
        .as_ref()
        .ok_or_else(|| FieldViolation::new(parent(), "is required"))?;
    let position = p.position.as_ref().ok_or_else(|| required("position"))?;
    let q = p
        .orientation
        .as_ref()
        .ok_or_else(|| required("orientation"))?;
    events::try_pose([position.x, position.y, position.z], [q.x, q.y, q.z, q.w]).map_err(|e| {
        let component = match &e {
            EventError::NotFinite { component, .. } | EventError::OutOfRange { component, .. } => {
                component.to_string()
            }
            _ => "orientation".into(),
        };
        FieldViolation::new(format!("{}.{component}", parent()), e)
    })
}

pub fn pose_to_proto(pose: &Isometry3<f64>) -> pb::Pose {
    locus_proto::pose_from_isometry(pose)
}

pub fn action(code: i32, field: &str) -> Checked<Action> {
    match pb::Action::try_from(code) {
        Ok(pb::Action::Pick) => Ok(Action::Pick),
        Ok(pb::Action::Place) => Ok(Action::Place),
        Ok(pb::Action::Observe) => Ok(Action::Observe),
        Ok(pb::Action::Teleop) => Ok(Action::Teleop),
        Ok(pb::Action::Unspecified) => Err(FieldViolation::new(
            field,
            "is ACTION_UNSPECIFIED; say what produced the pose (PICK, PLACE, OBSERVE or TELEOP)",
        )),
        Err(_) => Err(FieldViolation::new(
            field,
            format!("{code} is not a known Action"),
        )),
    }
}

pub fn action_to_proto(action: Action) -> pb::Action {
    match action {
        Action::Pick => pb::Action::Pick,
        Action::Place => pb::Action::Place,
        Action::Observe => pb::Action::Observe,
        Action::Teleop => pb::Action::Teleop,
    }
}

/// The most a timestamp may lie in the future (clock skew between the cell
/// and the server), seconds.
const MAX_FUTURE_SECONDS: f64 = 24.0 * 3600.0;

pub fn timestamp(t: &prost_types::Timestamp, field: &str) -> Checked<Timestamp> {
    if !(0..1_000_000_000).contains(&t.nanos) {
        return Err(FieldViolation::new(
            field,
            format!("nanos {} is outside 0..1e9", t.nanos),
        ));
    }
    // Years 1970..=2200 keep nanoseconds in an i64.
    if !(0..=7_258_118_400).contains(&t.seconds) {
        return Err(FieldViolation::new(
            field,
            format!("seconds {} is outside 1970..2200", t.seconds),
        ));
    }
    Ok(Timestamp(t.seconds * 1_000_000_000 + i64::from(t.nanos)))
}

pub fn timestamp_to_proto(t: Timestamp) -> prost_types::Timestamp {
    prost_types::Timestamp {
        seconds: t.0.div_euclid(1_000_000_000),
        nanos: i32::try_from(t.0.rem_euclid(1_000_000_000)).unwrap_or(0),
    }
}

/// Validates a pose event; `now` stamps an event without a time.
pub fn pose_event(event: &pb::PoseEvent, parent: &str, now: Timestamp) -> Checked<PoseEvent> {
    pose_event_at(event.clone(), &|| parent.to_owned(), now)
}

/// [`pose_event`] of an owned message, whose strings it keeps, with the
/// paths of its fields built only for a violation: a valid event costs no
/// formatting and no copy (RecordEvent's hot path, where both were ~5 000
/// instructions of a call). `parent` gives the PoseEvent field's path.
pub fn pose_event_at(
    event: pb::PoseEvent,
    parent: &dyn Fn() -> String,
    now: Timestamp,
) -> Checked<PoseEvent> {
    let pb::PoseEvent {
        object_type: label,
        pose: p,
        action: a,
        time,
        source,
    } = event;
    let at = |name: &str| format!("{}.{name}", parent());
    let object_type =
        ObjectType::try_new(label).map_err(|e| FieldViolation::new(at("object_type"), e))?;
    let world_from_object = pose_at(&p, &|| at("pose"))?;
    let action = action(a, "").map_err(|v| FieldViolation::new(at("action"), v.message))?;
    let time = match time {
        Some(t) => {
            let t = timestamp(&t, "").map_err(|v| FieldViolation::new(at("time"), v.message))?;
            if t.seconds_since(now) > MAX_FUTURE_SECONDS {
                return Err(FieldViolation::new(
                    at("time"),
                    "lies more than a day in the future",
                ));
            }
            t
        }
        None => now,
    };
    events::check_source(&source).map_err(|e| FieldViolation::new(at("source"), e))?;
    Ok(PoseEvent {
        object_type,
        world_from_object,
        action,
        time,
        source,
    })
}

pub fn pose_event_to_proto(event: &PoseEvent) -> pb::PoseEvent {
    let PoseEvent {
        object_type,
        world_from_object,
        action,
        time,
        source,
    } = event;
    pb::PoseEvent {
        object_type: object_type.as_str().to_owned(),
        pose: Some(pose_to_proto(world_from_object)),
        action: action_to_proto(*action).into(),
        time: Some(timestamp_to_proto(*time)),
        source: source.clone(),
    }
}

// ---- blacklist ----------------------------------------------------------------

/// The longest a blacklist entry may last, seconds (a week).
pub const MAX_BLACKLIST_TTL_S: f64 = 7.0 * 24.0 * 3600.0;

/// How much around a failed pose a ReportOutcome blacklists.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BlacklistSpec {
    /// Metres, in (0, 1].
    pub radius: f64,
    /// Radians, in (0, π].
    pub angle: f64,
    /// Seconds, in (0, a week].
    pub ttl_s: f64,
}

/// Validates a failure report's blacklist fields; 0 (or unset) takes the
/// default. `parent` is the request's path.
pub fn blacklist_spec(
    radius: f64,
    angle: f64,
    ttl: Option<&prost_types::Duration>,
    parent: &str,
) -> Checked<BlacklistSpec> {
    use crate::blacklist::{DEFAULT_ANGLE, DEFAULT_RADIUS, DEFAULT_TTL_S};
    use std::f64::consts::PI;
    let radius = match radius {
        0.0 => DEFAULT_RADIUS,
        r if r.is_finite() && r > 0.0 && r <= 1.0 => r,
        r => {
            return Err(FieldViolation::new(
                format!("{parent}.blacklist_radius"),
                format!("{} is not in (0, 1] m", events::Compact(r)),
            ));
        }
    };
    let angle = match angle {
        0.0 => DEFAULT_ANGLE,
        a if a.is_finite() && a > 0.0 && a <= PI => a,
        a => {
            return Err(FieldViolation::new(
                format!("{parent}.blacklist_angle"),
                format!(
                    "{} is not in (0, π] rad (0 means {DEFAULT_ANGLE:.4})",
                    events::Compact(a)
                ),
            ));
        }
    };
    let ttl_s = match ttl {
        None => DEFAULT_TTL_S,
        Some(d) => {
            let s = d.seconds as f64 + f64::from(d.nanos) * 1e-9;
            if !(s > 0.0 && s <= MAX_BLACKLIST_TTL_S) {
                return Err(FieldViolation::new(
                    format!("{parent}.blacklist_ttl"),
                    format!("{s} s is not in (0, {MAX_BLACKLIST_TTL_S}] s"),
                ));
            }
            s
        }
    };
    Ok(BlacklistSpec {
        radius,
        angle,
        ttl_s,
    })
}

// ---- constraints and stable poses -------------------------------------------

use crate::constraints::{
    BeltConstraint, Constraint, ConstraintKind, FixtureConstraint, Geometry, PointConstraint,
    Provenance, Role, TableConstraint,
};
use crate::mesh::symmetry::PartSymmetry;
use crate::place::{Evidence, PlaceSuggestion, SlotState};
use crate::stable_pose::predicted::{PredictedStablePose, PredictedStablePoses};
use crate::stable_pose::{StablePose, StablePoseId};
use nalgebra::{Point3, Unit, Vector3};

fn vec3(v: &Vector3<f64>) -> pb::Vec3 {
    pb::Vec3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn point3(p: &Point3<f64>) -> pb::Vec3 {
    vec3(&p.coords)
}

pub fn kind_to_proto(kind: ConstraintKind) -> pb::ConstraintKind {
    match kind {
        ConstraintKind::Point => pb::ConstraintKind::Point,
        ConstraintKind::Belt => pb::ConstraintKind::Belt,
        ConstraintKind::Table => pb::ConstraintKind::Table,
        ConstraintKind::Fixture => pb::ConstraintKind::Fixture,
    }
}

/// `None` for UNSPECIFIED (all kinds).
pub fn kind_filter(code: i32, field: &str) -> Checked<Option<ConstraintKind>> {
    match pb::ConstraintKind::try_from(code) {
        Ok(pb::ConstraintKind::Unspecified) => Ok(None),
        Ok(pb::ConstraintKind::Point) => Ok(Some(ConstraintKind::Point)),
        Ok(pb::ConstraintKind::Belt) => Ok(Some(ConstraintKind::Belt)),
        Ok(pb::ConstraintKind::Table) => Ok(Some(ConstraintKind::Table)),
        Ok(pb::ConstraintKind::Fixture) => Ok(Some(ConstraintKind::Fixture)),
        Err(_) => Err(FieldViolation::new(
            field,
            format!("{code} is not a known ConstraintKind"),
        )),
    }
}

pub fn constraint_to_proto(c: &Constraint) -> pb::Constraint {
    let Constraint {
        id,
        object_type,
        geometry,
        stable_pose,
        epsilon,
        support,
        first_seen,
        last_seen,
        origin,
        rms_residual,
        retired: _,
        role,
    } = c;
    let geometry = geometry_to_proto(geometry);
    pb::Constraint {
        id: id.0.clone(),
        object_type: object_type.as_str().to_owned(),
        kind: kind_to_proto(c.kind()).into(),
        structured: stable_pose.is_some(),
        stable_pose_id: stable_pose.map_or(0, |s| s.0),
        epsilon: *epsilon,
        support: *support,
        first_seen: Some(timestamp_to_proto(*first_seen)),
        last_seen: Some(timestamp_to_proto(*last_seen)),
        origin: match origin {
            Provenance::Learned => pb::ConstraintOrigin::Learned,
            Provenance::Declared => pb::ConstraintOrigin::Declared,
        }
        .into(),
        rms_residual: *rms_residual,
        geometry: Some(geometry),
        role: role_to_proto(*role).into(),
        // listed_constraint_to_proto sets these (every RPC that answers with
        // a constraint uses it): the engine knows the crop's ε.
        crop_epsilon: 0.0,
        provisional: false,
    }
}

fn geometry_to_proto(geometry: &Geometry) -> pb::constraint::Geometry {
    use pb::constraint::Geometry as G;
    match geometry {
        Geometry::Point(p) => G::Point(pb::PointGeometry {
            center: Some(point3(&p.center)),
        }),
        Geometry::Belt(b) => G::Belt(pb::BeltGeometry {
            point: Some(point3(&b.point)),
            direction: Some(vec3(&b.direction)),
            t_min: b.t_min,
            t_max: b.t_max,
        }),
        Geometry::Table(t) => G::Table(pb::TableGeometry {
            point: Some(point3(&t.point)),
            normal: Some(vec3(&t.normal)),
            axis_u: Some(vec3(&t.axis_u)),
            axis_w: Some(vec3(&t.axis_w)),
            u_min: t.u_min,
            u_max: t.u_max,
            w_min: t.w_min,
            w_max: t.w_max,
        }),
        Geometry::Fixture(f) => G::Fixture(pb::FixtureGeometry {
            origin: Some(point3(&f.origin)),
            span1: Some(vec3(&f.span1)),
            span2: Some(vec3(&f.span2)),
            n_min: f.n_min,
            n_max: f.n_max,
            m_min: f.m_min,
            m_max: f.m_max,
            slots: f
                .slots
                .iter()
                .enumerate()
                .map(|(order, s)| pb::FixtureSlot {
                    n: s.n,
                    m: s.m,
                    position: Some(point3(&f.node(s.n, s.m))),
                    occupied: s.occupied,
                    order: u32::try_from(order).unwrap_or(u32::MAX),
                })
                .collect(),
        }),
    }
}

pub fn role_to_proto(role: Role) -> pb::ConstraintRole {
    match role {
        Role::Unspecified => pb::ConstraintRole::Unspecified,
        Role::Source => pb::ConstraintRole::Source,
        Role::Target => pb::ConstraintRole::Target,
        Role::Observed => pb::ConstraintRole::Observed,
    }
}

/// A role as given (UNSPECIFIED is [`Role::Unspecified`]).
pub fn role(code: i32, field: &str) -> Checked<Role> {
    match pb::ConstraintRole::try_from(code) {
        Ok(pb::ConstraintRole::Unspecified) => Ok(Role::Unspecified),
        Ok(pb::ConstraintRole::Source) => Ok(Role::Source),
        Ok(pb::ConstraintRole::Target) => Ok(Role::Target),
        Ok(pb::ConstraintRole::Observed) => Ok(Role::Observed),
        Err(_) => Err(FieldViolation::new(
            field,
            format!("{code} is not a known ConstraintRole"),
        )),
    }
}

/// `None` for UNSPECIFIED (all roles).
pub fn role_filter(code: i32, field: &str) -> Checked<Option<Role>> {
    role(code, field).map(|r| (r != Role::Unspecified).then_some(r))
}

pub fn place_suggestion_to_proto(s: &PlaceSuggestion) -> pb::SuggestPlaceResponse {
    let PlaceSuggestion {
        world_from_object,
        constraint_id,
        slot_index,
        slots,
    } = s;
    let index = |i: usize| u32::try_from(i).unwrap_or(u32::MAX);
    pb::SuggestPlaceResponse {
        pose: Some(pose_to_proto(world_from_object)),
        constraint_id: constraint_id.0.clone(),
        slot_index: index(*slot_index),
        slots: slots
            .iter()
            .map(|s| {
                let SlotState {
                    index: i,
                    n,
                    m,
                    position,
                    occupied,
                    evidence,
                    points,
                } = s;
                pb::SlotState {
                    index: index(*i),
                    n: *n,
                    m: *m,
                    position: Some(point3(position)),
                    occupied: *occupied,
                    evidence: match evidence {
                        Evidence::Events => pb::SlotEvidence::Events,
                        Evidence::Vision => pb::SlotEvidence::Vision,
                    }
                    .into(),
                    points: *points,
                }
            })
            .collect(),
    }
}

/// A learned stable pose; `predicted_id` is the predicted one it matches.
pub fn stable_pose_to_proto(
    object_type: &str,
    p: &StablePose,
    predicted_id: Option<usize>,
) -> pb::StablePose {
    let StablePose {
        id,
        axis_in_object,
        support_normal,
        normal_estimated,
        count,
        spread,
        example,
    } = p;
    pb::StablePose {
        id: id.0,
        object_type: object_type.to_owned(),
        axis_in_object: Some(vec3(axis_in_object)),
        support_normal: Some(vec3(support_normal)),
        count: *count,
        spread: *spread,
        normal_estimated: *normal_estimated,
        example: Some(pose_to_proto(example)),
        source: pb::StablePoseSource::Learned.into(),
        probability: 0.0,
        com_height: 0.0,
        equivalent_axes: Vec::new(),
        matches_predicted: predicted_id.is_some(),
        predicted_id: predicted_id.map_or(0, |i| u32::try_from(i).unwrap_or(u32::MAX)),
    }
}

/// The predicted stable pose `index` of `predicted` (its id is its rank).
pub fn predicted_stable_pose_to_proto(
    object_type: &str,
    predicted: &PredictedStablePoses,
    index: usize,
) -> Option<pb::StablePose> {
    let PredictedStablePose {
        axis_in_object,
        probability,
        com_height,
        equivalent_axes,
    } = predicted.poses().get(index)?;
    Some(pb::StablePose {
        id: u32::try_from(index).unwrap_or(u32::MAX),
        object_type: object_type.to_owned(),
        axis_in_object: Some(vec3(axis_in_object)),
        support_normal: Some(vec3(&crate::stable_pose::world_up())),
        count: 0,
        spread: 0.0,
        normal_estimated: false,
        example: predicted.resting_pose(index).map(|p| pose_to_proto(&p)),
        source: pb::StablePoseSource::Predicted.into(),
        probability: *probability,
        com_height: *com_height,
        equivalent_axes: equivalent_axes.iter().map(|u| vec3(u)).collect(),
        matches_predicted: false,
        predicted_id: 0,
    })
}

pub fn symmetry_to_proto(s: &PartSymmetry) -> pb::Symmetry {
    let (kind, order) = match s {
        PartSymmetry::None => (pb::SymmetryKind::None, 0),
        PartSymmetry::Continuous { .. } => (pb::SymmetryKind::Continuous, 0),
        PartSymmetry::Discrete { order, .. } => (pb::SymmetryKind::Discrete, *order),
    };
    let axis = s.axis();
    pb::Symmetry {
        kind: kind.into(),
        axis: axis.map(|(_, a)| vec3(&a)),
        axis_point: axis.map(|(p, _)| vec3(&p.coords)),
        order,
    }
}

fn required_vec(v: &Option<pb::Vec3>, field: &str) -> Checked<Vector3<f64>> {
    let v = required(v, field)?;
    let out = Vector3::new(v.x, v.y, v.z);
    if let Some(bad) = out.iter().find(|c| !c.is_finite()) {
        return Err(FieldViolation::new(
            field,
            format!("component {bad} is not a finite number"),
        ));
    }
    Ok(out)
}

fn unit(v: &Option<pb::Vec3>, field: &str) -> Checked<Unit<Vector3<f64>>> {
    let v = required_vec(v, field)?;
    let norm = v.norm();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(FieldViolation::new(
            field,
            format!("has norm {}, not within 0.001 of 1", events::Compact(norm)),
        ));
    }
    Ok(Unit::new_normalize(v))
}

/// What a DeclareConstraint asks for.
pub struct Declaration {
    pub object_type: ObjectType,
    pub geometry: Geometry,
    pub epsilon: Option<f64>,
    pub stable_pose: Option<StablePoseId>,
    pub role: Role,
}

/// Validates a declared constraint. The server sets id, support, times,
/// origin, slot occupancy, the crop's ε and whether a region is
/// provisional; those fields are ignored.
pub fn declaration(c: &pb::Constraint, parent: &str) -> Checked<Declaration> {
    let pb::Constraint {
        id: _,
        object_type: label,
        kind,
        structured,
        stable_pose_id,
        epsilon,
        support: _,
        first_seen: _,
        last_seen: _,
        origin: _,
        rms_residual: _,
        geometry,
        role: role_code,
        crop_epsilon: _,
        provisional: _,
    } = c;
    let object_type = object_type(label, &format!("{parent}.object_type"))?;
    let f = |name: &str| format!("{parent}.{name}");
    let geometry = declared_geometry(geometry.as_ref(), parent)?;
    let Some(declared_kind) = kind_filter(*kind, &f("kind"))? else {
        return Err(FieldViolation::new(
            f("kind"),
            format!(
                "is CONSTRAINT_KIND_UNSPECIFIED; say which kind the geometry is ({})",
                geometry.kind().as_str()
            ),
        ));
    };
    if declared_kind != geometry.kind() {
        return Err(FieldViolation::new(
            f("kind"),
            format!(
                "says {:?} but the geometry is a {}",
                c.kind(),
                geometry.kind().as_str()
            ),
        ));
    }
    // The learner checks these again; here the caller learns which field.
    let kind = geometry.kind();
    let geometry = geometry
        .validate()
        .map_err(|e| FieldViolation::new(f(kind.as_str()), e))?;
    let epsilon = declared_epsilon(*epsilon, &f("epsilon"))?;
    let stable_pose = structured.then_some(StablePoseId(*stable_pose_id));
    let role = role(*role_code, &f("role"))?;
    if role == Role::Target && !matches!(geometry, Geometry::Fixture(_)) {
        return Err(FieldViolation::new(
            f("role"),
            format!(
                "is CONSTRAINT_ROLE_TARGET but the geometry is a {}: a place target is a fixture (its slots say where to place)",
                geometry.kind().as_str()
            ),
        ));
    }
    Ok(Declaration {
        object_type,
        geometry,
        epsilon,
        stable_pose,
        role,
    })
}

/// A declared constraint's geometry, its vectors finite and its directions
/// unit (its extent is checked by [`Geometry::validate`]).
fn declared_geometry(
    geometry: Option<&pb::constraint::Geometry>,
    parent: &str,
) -> Checked<Geometry> {
    use pb::constraint::Geometry as G;
    let f = |name: &str| format!("{parent}.{name}");
    Ok(match geometry {
        None => {
            return Err(FieldViolation::new(
                f("geometry"),
                "is required (point, belt, table or fixture)",
            ));
        }
        Some(G::Point(p)) => Geometry::Point(PointConstraint {
            center: Point3::from(required_vec(&p.center, &f("point.center"))?),
        }),
        Some(G::Belt(b)) => Geometry::Belt(BeltConstraint {
            point: Point3::from(required_vec(&b.point, &f("belt.point"))?),
            direction: unit(&b.direction, &f("belt.direction"))?,
            t_min: b.t_min,
            t_max: b.t_max,
        }),
        Some(G::Table(t)) => Geometry::Table(TableConstraint {
            point: Point3::from(required_vec(&t.point, &f("table.point"))?),
            normal: unit(&t.normal, &f("table.normal"))?,
            axis_u: unit(&t.axis_u, &f("table.axis_u"))?,
            axis_w: unit(&t.axis_w, &f("table.axis_w"))?,
            u_min: t.u_min,
            u_max: t.u_max,
            w_min: t.w_min,
            w_max: t.w_max,
        }),
        Some(G::Fixture(x)) => Geometry::Fixture(FixtureConstraint {
            origin: Point3::from(required_vec(&x.origin, &f("fixture.origin"))?),
            span1: required_vec(&x.span1, &f("fixture.span1"))?,
            span2: required_vec(&x.span2, &f("fixture.span2"))?,
            n_min: x.n_min,
            n_max: x.n_max,
            m_min: x.m_min,
            m_max: x.m_max,
            slots: Vec::new(),
        }),
    })
}

/// 0 is the type's ε (`None`).
fn declared_epsilon(epsilon: f64, field: &str) -> Checked<Option<f64>> {
    match epsilon {
        0.0 => Ok(None),
        e if e.is_finite() && e > 0.0 && e <= crate::learner::MAX_EPSILON => Ok(Some(e)),
        e => Err(FieldViolation::new(
            field,
            format!(
                "is {}, not 0 (the type's ε) or a finite number in (0, {}] m",
                events::Compact(e),
                crate::learner::MAX_EPSILON
            ),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn valid() -> pb::PoseEvent {
        pb::PoseEvent {
            object_type: "rotorcap".into(),
            pose: Some(pb::Pose {
                position: Some(pb::Vec3 {
                    x: 0.1,
                    y: 0.2,
                    z: 0.8,
                }),
                orientation: Some(pb::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                }),
            }),
            action: pb::Action::Pick.into(),
            time: None,
            source: "cell".into(),
        }
    }

    const P: &str = "locus.v1.RecordEventRequest.event";

    fn field_of(e: pb::PoseEvent) -> String {
        pose_event(&e, P, Timestamp(0)).unwrap_err().field
    }

    #[test]
    fn each_rule_names_its_field() {
        assert!(pose_event(&valid(), P, Timestamp(0)).is_ok());
        let mut e = valid();
        e.object_type.clear();
        assert_eq!(field_of(e), format!("{P}.object_type"));
        let mut e = valid();
        e.pose = None;
        assert_eq!(field_of(e), format!("{P}.pose"));
        let mut e = valid();
        e.pose.as_mut().unwrap().position.as_mut().unwrap().z = f64::NAN;
        assert_eq!(field_of(e), format!("{P}.pose.position.z"));
        let mut e = valid();
        e.pose.as_mut().unwrap().orientation.as_mut().unwrap().w = 3.0;
        assert_eq!(field_of(e), format!("{P}.pose.orientation"));
        let mut e = valid();
        e.action = 0;
        assert_eq!(field_of(e), format!("{P}.action"));
        let mut e = valid();
        e.action = 42;
        assert_eq!(field_of(e), format!("{P}.action"));
        let mut e = valid();
        e.source = "s".repeat(300);
        assert_eq!(field_of(e), format!("{P}.source"));
        let mut e = valid();
        e.time = Some(prost_types::Timestamp {
            seconds: 1,
            nanos: -5,
        });
        assert_eq!(field_of(e), format!("{P}.time"));
    }

    #[test]
    fn blacklist_fields_take_defaults_and_name_the_field_they_break() {
        const R: &str = "locus.v1.ReportOutcomeRequest";
        let spec = blacklist_spec(0.0, 0.0, None, R).unwrap();
        assert_eq!(spec.radius, crate::blacklist::DEFAULT_RADIUS);
        assert_eq!(spec.angle, crate::blacklist::DEFAULT_ANGLE);
        assert_eq!(spec.ttl_s, crate::blacklist::DEFAULT_TTL_S);
        let pi = std::f64::consts::PI;
        assert_eq!(blacklist_spec(0.05, pi, None, R).unwrap().angle, pi);
        for angle in [-0.1, 3.2, f64::NAN, f64::INFINITY] {
            let e = blacklist_spec(0.0, angle, None, R).unwrap_err();
            assert_eq!(e.field, format!("{R}.blacklist_angle"), "{angle}");
        }
        let e = blacklist_spec(2.0, 0.0, None, R).unwrap_err();
        assert_eq!(e.field, format!("{R}.blacklist_radius"));
        let week_and_a_bit = prost_types::Duration {
            seconds: 7 * 24 * 3600 + 1,
            nanos: 0,
        };
        let e = blacklist_spec(0.0, 0.0, Some(&week_and_a_bit), R).unwrap_err();
        assert_eq!(e.field, format!("{R}.blacklist_ttl"));
    }

    #[test]
    fn a_field_path_is_the_prost_type_name_and_the_field() {
        assert_eq!(
            field::<pb::LocateRequest>("sensor_pose"),
            "locus.v1.LocateRequest.sensor_pose"
        );
    }

    #[test]
    fn timestamps_round_trip() {
        let t = prost_types::Timestamp {
            seconds: 1_765_000_000,
            nanos: 123,
        };
        assert_eq!(timestamp_to_proto(timestamp(&t, "t").unwrap()), t);
    }

    #[test]
    fn event_round_trips_through_proto() {
        let domain = pose_event(&valid(), P, Timestamp(5)).unwrap();
        let back = pose_event(&pose_event_to_proto(&domain), P, Timestamp(0)).unwrap();
        assert_eq!(back, domain);
    }
}
