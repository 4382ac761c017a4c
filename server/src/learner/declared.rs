//! Declared constraints and ε: the constraints a user declares (never
//! aged, counting the events within their ε as support), and the ε of each
//! object type.

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use super::{ConstraintChange, Learner, LearnerError, MAX_EPSILON, TypeState};
use crate::constraints::{Constraint, ConstraintId, Geometry, Provenance, Role};
use crate::events::{ObjectType, Timestamp};
use crate::stable_pose::StablePoseId;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct Declared {
    pub(super) constraint: Constraint,
    /// False when ε follows the object type's.
    pub(super) explicit_epsilon: bool,
}

impl TypeState {
    /// Step 2 of [`Learner::observe`](super::Learner::observe), for the
    /// declared constraints: an event within a declared constraint's ε (and
    /// in its stable pose, when structured) supports it.
    pub(super) fn support_declared(
        &mut self,
        position: &Point3<f64>,
        stable_pose: StablePoseId,
        time: Timestamp,
    ) {
        for d in &mut self.declared {
            let in_pose = d.constraint.stable_pose.is_none_or(|sp| sp == stable_pose);
            if in_pose && d.constraint.contains(position) {
                d.constraint.support += 1;
                d.constraint.last_seen = d.constraint.last_seen.max(time);
            }
        }
    }
}

impl Learner {
    /// ε of an object type, metres.
    #[must_use]
    pub fn epsilon(&self, object_type: &ObjectType) -> f64 {
        self.types
            .get(object_type)
            .and_then(|s| s.epsilon)
            .unwrap_or(self.config.default_epsilon)
    }

    /// Object types with events, constraints or settings, in label order.
    pub fn object_types(&self) -> impl Iterator<Item = &ObjectType> {
        self.types.keys()
    }

    /// The object types whose ε was set with [`Learner::set_epsilon`], and
    /// that ε, in label order.
    pub fn configured_epsilons(&self) -> impl Iterator<Item = (&ObjectType, f64)> {
        self.types
            .iter()
            .filter_map(|(t, s)| s.epsilon.map(|e| (t, e)))
    }

    /// Whether [`Learner::set_epsilon`] set `object_type`'s ε (then it holds
    /// over a learned one when cropping).
    #[must_use]
    pub fn epsilon_configured(&self, object_type: &ObjectType) -> bool {
        self.types
            .get(object_type)
            .is_some_and(|s| s.epsilon.is_some())
    }

    /// Sets ε for an object type; its learned constraints, and declared ones
    /// without their own ε, take it at once (reported as updates).
    pub fn set_epsilon(
        &mut self,
        object_type: &ObjectType,
        epsilon: f64,
    ) -> Result<Vec<ConstraintChange>, LearnerError> {
        check_epsilon(epsilon)?;
        let config = &self.config;
        let state = self
            .types
            .entry(object_type.clone())
            .or_insert_with(|| TypeState::new(config));
        state.epsilon = Some(epsilon);
        let mut changes = Vec::new();
        for g in &mut state.groups {
            if let Some(l) = &mut g.learned {
                l.constraint.epsilon = epsilon;
                l.reported = l.constraint.clone();
                changes.push(ConstraintChange::Updated(l.constraint.clone()));
            }
        }
        for d in &mut state.declared {
            if !d.explicit_epsilon {
                d.constraint.epsilon = epsilon;
                changes.push(ConstraintChange::Updated(d.constraint.clone()));
            }
        }
        Ok(changes)
    }

    /// Adds a declared constraint, id `{type}/declared-{kind}-{k}`, after
    /// validating the geometry ([`Geometry::validate`]), ε (the type's when
    /// `None`) and the stable pose (which must be known). Declared
    /// constraints are never aged.
    pub fn declare(
        &mut self,
        object_type: ObjectType,
        geometry: Geometry,
        epsilon: Option<f64>,
        stable_pose: Option<StablePoseId>,
        now: Timestamp,
    ) -> Result<Constraint, LearnerError> {
        self.declare_with_role(
            object_type,
            geometry,
            epsilon,
            stable_pose,
            Role::Unspecified,
            now,
        )
    }

    /// [`Learner::declare`] with the role the constraint is declared for.
    pub fn declare_with_role(
        &mut self,
        object_type: ObjectType,
        geometry: Geometry,
        epsilon: Option<f64>,
        stable_pose: Option<StablePoseId>,
        role: Role,
        now: Timestamp,
    ) -> Result<Constraint, LearnerError> {
        let geometry = geometry.validate()?;
        if let Some(e) = epsilon {
            check_epsilon(e)?;
        }
        if let Some(sp) = stable_pose
            && !self.stable_poses(&object_type).iter().any(|p| p.id == sp)
        {
            return Err(LearnerError::UnknownStablePose(
                sp.0,
                object_type.as_str().to_owned(),
            ));
        }
        let type_epsilon = self.epsilon(&object_type);
        let config = &self.config;
        let state = self
            .types
            .entry(object_type.clone())
            .or_insert_with(|| TypeState::new(config));
        let id = ConstraintId(format!(
            "{object_type}/declared-{}-{}",
            geometry.kind().as_str(),
            state.next_declared
        ));
        state.next_declared += 1;
        let constraint = Constraint {
            id,
            object_type,
            geometry,
            stable_pose,
            epsilon: epsilon.unwrap_or(type_epsilon),
            support: 0,
            first_seen: now,
            last_seen: now,
            origin: Provenance::Declared,
            rms_residual: 0.0,
            retired: false,
            role,
        };
        state.declared.push(Declared {
            constraint: constraint.clone(),
            explicit_epsilon: epsilon.is_some(),
        });
        Ok(constraint)
    }
}

fn check_epsilon(epsilon: f64) -> Result<(), LearnerError> {
    if epsilon.is_finite() && epsilon > 0.0 && epsilon <= MAX_EPSILON {
        Ok(())
    } else {
        Err(LearnerError::InvalidEpsilon(epsilon))
    }
}
