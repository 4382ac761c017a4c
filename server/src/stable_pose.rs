//! Stable poses (paper III-A): resting orientations of a part on a planar
//! support, told apart by the support normal seen in object coordinates.

use nalgebra::{Isometry3, Unit, Vector3};
use serde::{Deserialize, Serialize};

/// The paper's same-stable-pose threshold on the angle between u vectors.
pub const DEFAULT_STABLE_POSE_ANGLE: f64 = 10.0 * std::f64::consts::PI / 180.0;

/// Unique within an object type, in order of discovery from 0.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct StablePoseId(pub u32);

/// A resting orientation: all its poses R share u = Rᵀn.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StablePose {
    pub id: StablePoseId,
    /// u = Rᵀn, the support normal in object coordinates.
    pub axis_in_object: Unit<Vector3<f64>>,
    /// n, the support normal in the world frame.
    pub support_normal: Unit<Vector3<f64>>,
    /// True once n is estimated from the data rather than assumed world up.
    pub normal_estimated: bool,
    pub count: u64,
    /// RMS angle of the members' u about the mean u, radians.
    pub spread: f64,
    /// The first member, world_from_object.
    pub example: Isometry3<f64>,
}
