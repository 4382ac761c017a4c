//! The learner's settings, each range-checked.

use serde::{Deserialize, Serialize};

use super::{LearnerError, MAX_EPSILON};
use crate::constraints::DEFAULT_EPSILON;
use crate::stable_pose::DEFAULT_STABLE_POSE_ANGLE;

/// The learner's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnerConfig {
    /// ε for object types without their own, metres (paper V-A: 0.12).
    pub default_epsilon: f64,
    /// Same-stable-pose threshold on the angle between u vectors, radians.
    pub stable_pose_angle: f64,
    /// σ, the position noise of the events, metres; sets the lattice
    /// tolerance max(5 mm, 4σ).
    pub position_noise: f64,
    /// An event joins a group within `join_factor`·ε of its region.
    pub join_factor: f64,
    /// The largest tilt of a table, belt or fixture from the support plane
    /// of its parts' stable pose (doubled while the support normal is the
    /// assumed world up), radians; 0 disables the check.
    pub max_support_tilt: f64,
    /// A learned constraint superseded by a newer one is retired after this
    /// many events of its type and action without support.
    pub retire_after_events: u64,
    /// A group that is not a constraint is dropped after this many events of
    /// its type and action without a new member.
    pub prune_after_events: u64,
}

impl LearnerConfig {
    /// Checks each setting's range; the error names the field and value.
    pub fn validate(&self) -> Result<(), LearnerError> {
        let half_turn = std::f64::consts::FRAC_PI_2;
        let checks: [(&'static str, f64, bool, &'static str); 7] = [
            (
                "default_epsilon",
                self.default_epsilon,
                self.default_epsilon > 0.0 && self.default_epsilon <= MAX_EPSILON,
                "(0, 10] m",
            ),
            (
                "stable_pose_angle",
                self.stable_pose_angle,
                self.stable_pose_angle > 0.0 && self.stable_pose_angle <= half_turn,
                "(0, π/2] rad",
            ),
            (
                "position_noise",
                self.position_noise,
                (0.0..=0.1).contains(&self.position_noise),
                "[0, 0.1] m",
            ),
            (
                "join_factor",
                self.join_factor,
                (1.0..=100.0).contains(&self.join_factor),
                "[1, 100]",
            ),
            (
                "max_support_tilt",
                self.max_support_tilt,
                (0.0..=half_turn).contains(&self.max_support_tilt),
                "[0, π/2] rad (0 disables)",
            ),
            (
                "retire_after_events",
                self.retire_after_events as f64,
                self.retire_after_events >= 1,
                "≥ 1",
            ),
            (
                "prune_after_events",
                self.prune_after_events as f64,
                self.prune_after_events >= 1,
                "≥ 1",
            ),
        ];
        for (field, value, ok, rule) in checks {
            if !ok || !value.is_finite() {
                return Err(LearnerError::InvalidConfig { field, value, rule });
            }
        }
        Ok(())
    }
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            default_epsilon: DEFAULT_EPSILON,
            stable_pose_angle: DEFAULT_STABLE_POSE_ANGLE,
            position_noise: 0.002,
            join_factor: 6.0,
            max_support_tilt: 20f64.to_radians(),
            retire_after_events: 20,
            prune_after_events: 100,
        }
    }
}
