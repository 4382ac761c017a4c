//! Stable poses (paper III-A): resting orientations of a part on a planar
//! support, told apart by the support normal seen in object coordinates.

pub mod predicted;

use nalgebra::{Isometry3, Matrix3, SymmetricEigen, Unit, UnitQuaternion, Vector3};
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

/// Relative rotations smaller than this carry too little information about
/// their axis to estimate the support normal from (1° orientation noise gives
/// an axis error of about noise/angle), radians.
pub const MIN_RELATIVE_ROTATION: f64 = 15.0 * std::f64::consts::PI / 180.0;

/// The support normal is estimated once the accumulated weight Σ sin²(θ/2) of
/// the informative relative rotations reaches this (two rotations of 60°).
pub const NORMAL_MIN_WEIGHT: f64 = 0.5;

/// The world up, the support normal assumed until one is estimated.
#[must_use]
pub fn world_up() -> Unit<Vector3<f64>> {
    Vector3::z_axis()
}

/// Sufficient statistics of one stable pose (all O(1) to update).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct StablePoseStats {
    /// S = Σ Rᵢᵀ. With the support normal n, Σ uᵢ = S n, so the mean u and
    /// the spread follow for any n without revisiting the members.
    sum_rotation_t: Matrix3<f64>,
    /// The first member's orientation, the reference of the relative
    /// rotations Rᵢ R₀ᵀ.
    reference: UnitQuaternion<f64>,
    /// M = Σ qᵥ qᵥᵀ over the vector parts qᵥ = sin(θ/2)·a of the informative
    /// relative rotations: its principal eigenvector is their common axis a.
    axis_scatter: Matrix3<f64>,
    /// Σ sin²(θ/2) = trace M.
    axis_weight: f64,
}

/// The stable poses of one object type, classified incrementally (paper
/// III-A).
///
/// For R = world_from_object on a planar support with normal n, u = Rᵀn is
/// invariant to rotation about n. A pose belongs to the stable pose whose mean
/// u is nearest, when the angle between the two is under the threshold;
/// otherwise it starts a new stable pose. The support normal is estimated per
/// stable pose as the common axis of the relative rotations Rᵢ R₀ᵀ =
/// Rot(n, θᵢ − θ₀); until the members have rotated enough about it
/// ([`NORMAL_MIN_WEIGHT`]) it is world up. Its sign is chosen so that n·z ≥ 0.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StablePoses {
    angle: f64,
    poses: Vec<StablePose>,
    clusters: Vec<StablePoseStats>,
}

impl StablePoses {
    /// An empty classifier with the given same-stable-pose angle, radians.
    #[must_use]
    pub fn new(angle: f64) -> Self {
        Self {
            angle,
            poses: Vec::new(),
            clusters: Vec::new(),
        }
    }

    /// The stable poses in order of discovery.
    #[must_use]
    pub fn poses(&self) -> &[StablePose] {
        &self.poses
    }

    /// The known stable pose of `rotation` (world_from_object), if the angle
    /// between its u = Rᵀn and that stable pose's mean u is under the
    /// threshold; the nearest one when several are.
    #[must_use]
    pub fn classify(&self, rotation: &UnitQuaternion<f64>) -> Option<StablePoseId> {
        self.nearest(rotation).map(|(i, _)| self.poses[i].id)
    }

    fn nearest(&self, rotation: &UnitQuaternion<f64>) -> Option<(usize, f64)> {
        let cos_threshold = self.angle.cos();
        let mut best: Option<(usize, f64)> = None;
        for (i, pose) in self.poses.iter().enumerate() {
            let u = rotation.inverse_transform_vector(&pose.support_normal);
            let cos = u.dot(&pose.axis_in_object);
            if cos >= cos_threshold && best.is_none_or(|(_, c)| cos > c) {
                best = Some((i, cos));
            }
        }
        best
    }

    /// Classifies `pose` and adds it to its stable pose (a new one when none
    /// is within the threshold). O(number of stable poses).
    pub fn observe(&mut self, pose: &Isometry3<f64>) -> StablePoseId {
        let rotation = &pose.rotation;
        let r_t = rotation.to_rotation_matrix().matrix().transpose();
        match self.nearest(rotation) {
            Some((i, _)) => {
                let cluster = &mut self.clusters[i];
                cluster.sum_rotation_t += r_t;
                let relative = rotation * cluster.reference.inverse();
                if relative.angle() >= MIN_RELATIVE_ROTATION {
                    let q = relative.quaternion().vector().into_owned();
                    cluster.axis_scatter += q * q.transpose();
                    cluster.axis_weight += q.norm_squared();
                }
                self.poses[i].count += 1;
                let (cluster, stable_pose) = (&self.clusters[i], &mut self.poses[i]);
                refresh(cluster, stable_pose);
                stable_pose.id
            }
            None => {
                let id = StablePoseId(u32::try_from(self.poses.len()).unwrap_or(u32::MAX));
                let n = world_up();
                self.clusters.push(StablePoseStats {
                    sum_rotation_t: r_t,
                    reference: *rotation,
                    axis_scatter: Matrix3::zeros(),
                    axis_weight: 0.0,
                });
                self.poses.push(StablePose {
                    id,
                    axis_in_object: Unit::new_normalize(rotation.inverse_transform_vector(&n)),
                    support_normal: n,
                    normal_estimated: false,
                    count: 1,
                    spread: 0.0,
                    example: *pose,
                });
                id
            }
        }
    }
}

/// Recomputes n, the mean u and the spread of a stable pose from its
/// statistics.
fn refresh(cluster: &StablePoseStats, pose: &mut StablePose) {
    if cluster.axis_weight >= NORMAL_MIN_WEIGHT {
        let eigen = SymmetricEigen::new(cluster.axis_scatter);
        let i = eigen.eigenvalues.imax();
        let mut axis = eigen.eigenvectors.column(i).into_owned();
        if axis.z < 0.0 {
            axis = -axis;
        }
        if let Some(axis) = Unit::try_new(axis, 1e-9) {
            pose.support_normal = axis;
            pose.normal_estimated = true;
        }
    }
    // Σ uᵢ = (Σ Rᵢᵀ) n.
    let sum_u = cluster.sum_rotation_t * pose.support_normal.into_inner();
    let count = pose.count as f64;
    if let Some(mean) = Unit::try_new(sum_u, 1e-12) {
        pose.axis_in_object = mean;
    }
    // Mean squared chord Σ‖uᵢ − ū‖²/N = 2 − 2‖Σuᵢ‖/N; the angle of a chord c
    // is 2·asin(c/2).
    let chord_sq = (2.0 - 2.0 * sum_u.norm() / count).max(0.0);
    pose.spread = 2.0 * (chord_sq.sqrt() / 2.0).min(1.0).asin();
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;

    fn pose(rotation: UnitQuaternion<f64>) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(0.1, 0.2, 0.3), rotation)
    }

    #[test]
    fn yaw_about_world_up_is_one_stable_pose_and_a_flip_is_another() {
        let mut poses = StablePoses::new(DEFAULT_STABLE_POSE_ANGLE);
        let lying = UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        for k in 0..8 {
            let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7 * f64::from(k));
            assert_eq!(poses.observe(&pose(yaw * lying)), StablePoseId(0));
        }
        let upright = UnitQuaternion::identity();
        assert_eq!(poses.observe(&pose(upright)), StablePoseId(1));
        assert_eq!(poses.poses().len(), 2);
        assert_eq!(poses.poses()[0].count, 8);
        assert!(poses.poses()[0].spread < 1e-6);
        assert!(poses.poses()[0].normal_estimated);
        assert!(!poses.poses()[1].normal_estimated);
        assert_eq!(poses.classify(&lying), Some(StablePoseId(0)));
        let tilted = UnitQuaternion::from_euler_angles(0.5, 0.0, 0.0);
        assert_eq!(poses.classify(&tilted), None);
    }

    #[test]
    fn support_normal_is_estimated_from_rotations_about_a_tilted_support() {
        // A support tilted by 3.3°: within the threshold of world up, so the
        // first members classify together before n is estimated.
        let n = Unit::new_normalize(Vector3::new(0.05, -0.03, 1.0));
        let base = UnitQuaternion::from_euler_angles(0.3, 1.1, -0.4);
        let mut poses = StablePoses::new(DEFAULT_STABLE_POSE_ANGLE);
        for k in 0..6 {
            let spin = UnitQuaternion::from_axis_angle(&n, 0.9 * f64::from(k));
            poses.observe(&pose(spin * base));
        }
        let sp = &poses.poses()[0];
        assert_eq!(sp.count, 6);
        assert!(sp.normal_estimated);
        assert!(sp.support_normal.dot(&n) > (0.1f64).to_radians().cos());
        // u = Rᵀn with the estimated n is the same for every member.
        let u = base.inverse_transform_vector(&n);
        assert!(sp.axis_in_object.dot(&u) > (0.1f64).to_radians().cos());
        assert!(sp.spread < 1e-3);
    }

    #[test]
    fn poses_without_rotation_about_the_normal_keep_world_up() {
        let mut poses = StablePoses::new(DEFAULT_STABLE_POSE_ANGLE);
        for k in 0..5 {
            let wobble = UnitQuaternion::from_euler_angles(0.001 * f64::from(k), 0.0, 0.0);
            poses.observe(&pose(wobble));
        }
        assert!(!poses.poses()[0].normal_estimated);
        assert_eq!(poses.poses()[0].support_normal, world_up());
    }
}
