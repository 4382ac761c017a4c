//! The door: validation of every incoming message and conversion between the
//! proto types and the domain types. A violation names the field as
//! `locus.v1.Type.field` and the rule it broke.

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

/// A required sub-message.
pub fn required<'a, T>(value: &'a Option<T>, field: &str) -> Checked<&'a T> {
    value
        .as_ref()
        .ok_or_else(|| FieldViolation::new(field, "is required"))
}

pub fn object_type(label: &str, field: &str) -> Checked<ObjectType> {
    ObjectType::try_new(label).map_err(|e| FieldViolation::new(field, e))
}

/// `parent` is the path of the Pose field, e.g. `locus.v1.PoseEvent.pose`.
pub fn pose(pose: &Option<pb::Pose>, parent: &str) -> Checked<Isometry3<f64>> {
    let p = required(pose, parent)?;
    let position = required(&p.position, &format!("{parent}.position"))?;
    let q = required(&p.orientation, &format!("{parent}.orientation"))?;
    events::try_pose([position.x, position.y, position.z], [q.x, q.y, q.z, q.w]).map_err(|e| {
        let component = match &e {
            EventError::NotFinite { component, .. } | EventError::OutOfRange { component, .. } => {
                component.to_string()
            }
            _ => "orientation".into(),
        };
        FieldViolation::new(format!("{parent}.{component}"), e)
    })
}

pub fn pose_to_proto(pose: &Isometry3<f64>) -> pb::Pose {
    let t = pose.translation.vector;
    let q = pose.rotation.quaternion().coords;
    pb::Pose {
        position: Some(pb::Vec3 {
            x: t.x,
            y: t.y,
            z: t.z,
        }),
        orientation: Some(pb::Quaternion {
            x: q.x,
            y: q.y,
            z: q.z,
            w: q.w,
        }),
    }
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
    let pb::PoseEvent {
        object_type: label,
        pose: p,
        action: a,
        time,
        source,
    } = event;
    let object_type = object_type(label, &format!("{parent}.object_type"))?;
    let world_from_object = pose(p, &format!("{parent}.pose"))?;
    let action = action(*a, &format!("{parent}.action"))?;
    let time = match time {
        Some(t) => {
            let t = timestamp(t, &format!("{parent}.time"))?;
            if t.seconds_since(now) > MAX_FUTURE_SECONDS {
                return Err(FieldViolation::new(
                    format!("{parent}.time"),
                    "lies more than a day in the future",
                ));
            }
            t
        }
        None => now,
    };
    events::check_source(source).map_err(|e| FieldViolation::new(format!("{parent}.source"), e))?;
    Ok(PoseEvent {
        object_type,
        world_from_object,
        action,
        time,
        source: source.clone(),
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
