//! The pose event: where the cell saw, picked or placed a part, and its
//! validation. Everything past this module holds only valid events.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

/// The longest object-type label, in bytes.
pub const MAX_OBJECT_TYPE_BYTES: usize = 128;
/// The longest source string, in bytes.
pub const MAX_SOURCE_BYTES: usize = 256;
/// How far |q| may be from 1 before a quaternion is rejected rather than
/// normalised.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;
/// No coordinate of a cell is farther than this from its base, metres.
pub const MAX_ABS_COORDINATE: f64 = 1.0e4;

/// A monotonic event id, unique for the lifetime of a store, from 1.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct EventId(pub u64);

/// Nanoseconds since the Unix epoch, UTC.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, Default,
)]
pub struct Timestamp(pub i64);

impl Timestamp {
    /// The current wall-clock time.
    #[must_use]
    pub fn now() -> Self {
        let since_epoch = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        Self(i64::try_from(since_epoch.as_nanos()).unwrap_or(i64::MAX))
    }

    /// Seconds between `earlier` and `self` (negative when `earlier` is later).
    #[must_use]
    pub fn seconds_since(self, earlier: Timestamp) -> f64 {
        (self.0 - earlier.0) as f64 * 1e-9
    }

    /// `self` moved by `seconds`, saturating.
    #[must_use]
    pub fn plus_seconds(self, seconds: f64) -> Self {
        Self(self.0.saturating_add((seconds * 1e9) as i64))
    }
}

/// What produced a pose event.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Action {
    Pick,
    Place,
    Observe,
    Teleop,
}

impl Action {
    /// A stable one-byte code, used by the store.
    #[must_use]
    pub fn code(self) -> u8 {
        match self {
            Action::Pick => 1,
            Action::Place => 2,
            Action::Observe => 3,
            Action::Teleop => 4,
        }
    }

    /// The inverse of [`Action::code`].
    #[must_use]
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            1 => Some(Action::Pick),
            2 => Some(Action::Place),
            3 => Some(Action::Observe),
            4 => Some(Action::Teleop),
            _ => None,
        }
    }

    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Action::Pick => "pick",
            Action::Place => "place",
            Action::Observe => "observe",
            Action::Teleop => "teleop",
        }
    }
}

/// A validated part-type label: 1..=128 bytes, no control characters.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct ObjectType(String);

impl ObjectType {
    /// Checks the label's rules.
    pub fn try_new(label: impl Into<String>) -> Result<Self, EventError> {
        let label = label.into();
        if label.is_empty() {
            return Err(EventError::EmptyObjectType);
        }
        if label.len() > MAX_OBJECT_TYPE_BYTES {
            return Err(EventError::ObjectTypeTooLong(label.len()));
        }
        if label.chars().any(char::is_control) {
            return Err(EventError::ObjectTypeControlChar);
        }
        Ok(Self(label))
    }

    #[must_use]
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Display for ObjectType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// A valid pose event.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseEvent {
    pub object_type: ObjectType,
    /// The part's pose in the cell's world frame.
    pub world_from_object: Isometry3<f64>,
    pub action: Action,
    pub time: Timestamp,
    pub source: String,
}

/// An event together with the id the store gave it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StoredEvent {
    pub id: EventId,
    pub event: PoseEvent,
}

/// Why a pose or an event is invalid. Each names the rule it broke; the gRPC
/// layer adds the field path.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EventError {
    #[error("must not be empty")]
    EmptyObjectType,
    #[error("is {0} bytes, longer than the limit of {MAX_OBJECT_TYPE_BYTES}")]
    ObjectTypeTooLong(usize),
    #[error("must not contain control characters")]
    ObjectTypeControlChar,
    #[error("is {0} bytes, longer than the limit of {MAX_SOURCE_BYTES}")]
    SourceTooLong(usize),
    #[error("must not contain control characters (CR, LF, NUL, …): found {0:?}")]
    SourceControlChar(char),
    #[error("component {component} is {}, not a finite number", Compact(*.value))]
    NotFinite { component: &'static str, value: f64 },
    #[error("component {component} is {}, beyond ±{MAX_ABS_COORDINATE} m", Compact(*.value))]
    OutOfRange { component: &'static str, value: f64 },
    #[error("has norm {0}, not within {QUATERNION_NORM_TOLERANCE} of 1")]
    NotUnitQuaternion(f64),
}

/// Builds a pose from a position (metres) and a quaternion in (x, y, z, w)
/// order: the position must be finite and within the cell, the quaternion
/// within [`QUATERNION_NORM_TOLERANCE`] of unit length, and it is normalised.
pub fn try_pose(
    position: [f64; 3],
    quaternion_xyzw: [f64; 4],
) -> Result<Isometry3<f64>, EventError> {
    const POSITION: [&str; 3] = ["position.x", "position.y", "position.z"];
    const ORIENTATION: [&str; 4] = [
        "orientation.x",
        "orientation.y",
        "orientation.z",
        "orientation.w",
    ];
    for (value, component) in position.iter().zip(POSITION) {
        if !value.is_finite() {
            return Err(EventError::NotFinite {
                component,
                value: *value,
            });
        }
        if value.abs() > MAX_ABS_COORDINATE {
            return Err(EventError::OutOfRange {
                component,
                value: *value,
            });
        }
    }
    for (value, component) in quaternion_xyzw.iter().zip(ORIENTATION) {
        if !value.is_finite() {
            return Err(EventError::NotFinite {
                component,
                value: *value,
            });
        }
    }
    let [x, y, z, w] = quaternion_xyzw;
    let q = Quaternion::new(w, x, y, z);
    let norm = q.norm();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(EventError::NotUnitQuaternion(norm));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(position[0], position[1], position[2]),
        UnitQuaternion::new_normalize(q),
    ))
}

/// Checks the free-text source: bounded, and one line of printable text
/// (it is shown in logs and tables, where a CR, LF or NUL would forge or
/// cut a line).
pub fn check_source(source: &str) -> Result<(), EventError> {
    if source.len() > MAX_SOURCE_BYTES {
        return Err(EventError::SourceTooLong(source.len()));
    }
    if let Some(c) = source.chars().find(|c| c.is_control()) {
        return Err(EventError::SourceControlChar(c));
    }
    Ok(())
}

/// A number as error messages print it: plainly when it reads well
/// (`0.05`, `-3`, `12000`), in exponent form when plain digits would run
/// long (`1e300`, `2.5e-9`), so a message stays one short line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Compact(pub f64);

impl std::fmt::Display for Compact {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = self.0;
        let a = v.abs();
        if v.is_finite() && a != 0.0 && !(1e-4..1e7).contains(&a) {
            write!(f, "{v:e}")
        } else {
            write!(f, "{v}")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_print_compactly() {
        let shown = |v: f64| Compact(v).to_string();
        assert_eq!(shown(1e300), "1e300");
        assert_eq!(shown(-2.5e-9), "-2.5e-9");
        assert_eq!(shown(0.05), "0.05");
        assert_eq!(shown(12000.0), "12000");
        assert_eq!(shown(0.0), "0");
        assert_eq!(shown(f64::NAN), "NaN");
        assert_eq!(shown(f64::NEG_INFINITY), "-inf");
        let err = try_pose([1e300, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "component position.x is 1e300, beyond ±10000 m"
        );
    }

    #[test]
    fn a_source_with_a_cr_lf_or_nul_is_refused() {
        assert!(check_source("cell-3/robot-1").is_ok());
        for (s, c) in [("a\rb", '\r'), ("a\nb", '\n'), ("a\0b", '\0')] {
            assert_eq!(check_source(s), Err(EventError::SourceControlChar(c)));
        }
    }

    #[test]
    fn near_unit_quaternion_is_normalised() {
        let pose = try_pose([0.1, 0.2, 0.3], [0.0, 0.0, 0.0, 1.0005]).unwrap();
        assert!((pose.rotation.quaternion().norm() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn far_from_unit_quaternion_is_rejected() {
        let err = try_pose([0.0; 3], [0.0, 0.0, 0.0, 2.0]).unwrap_err();
        assert_eq!(err, EventError::NotUnitQuaternion(2.0));
        assert!(try_pose([0.0; 3], [0.0; 4]).is_err());
    }

    #[test]
    fn nan_and_infinite_components_are_named() {
        let err = try_pose([0.0, f64::NAN, 0.0], [0.0, 0.0, 0.0, 1.0]).unwrap_err();
        assert!(matches!(
            err,
            EventError::NotFinite {
                component: "position.y",
                ..
            }
        ));
        let err = try_pose([0.0; 3], [0.0, 0.0, f64::INFINITY, 1.0]).unwrap_err();
        assert!(matches!(
            err,
            EventError::NotFinite {
                component: "orientation.z",
                ..
            }
        ));
    }

    #[test]
    fn object_type_rules() {
        assert!(ObjectType::try_new("rotorcap").is_ok());
        assert_eq!(ObjectType::try_new(""), Err(EventError::EmptyObjectType));
        assert_eq!(
            ObjectType::try_new("x".repeat(129)),
            Err(EventError::ObjectTypeTooLong(129))
        );
        assert!(ObjectType::try_new("x".repeat(128)).is_ok());
        assert_eq!(
            ObjectType::try_new("a\nb"),
            Err(EventError::ObjectTypeControlChar)
        );
    }

    #[test]
    fn action_codes_round_trip() {
        for a in [Action::Pick, Action::Place, Action::Observe, Action::Teleop] {
            assert_eq!(Action::from_code(a.code()), Some(a));
        }
        assert_eq!(Action::from_code(0), None);
    }
}
