//! The learner: turns the stream of stored pose events into stable poses and
//! spatial constraints (paper Section III), online, one event at a time.
//!
//! # Groups
//!
//! Events are grouped per object type and per action (picks, places,
//! observations and teleoperated poses never share a group), and within that
//! by distance. An event goes to the group whose constraint it supports (the
//! nearest, if several); otherwise to the nearest group whose region — the
//! bounded constraint if it has one, else its nearest member — is within
//! `join_factor`·ε (6ε = 0.72 m by default), merging on the way the groups
//! within that radius that are not constraints yet; otherwise it starts a
//! new group. Separating by action is what keeps the rotorcap cell's belt
//! (picks) and fixture (places) apart even though ε (0.12 m) exceeds the
//! slot pitch (0.1 m); the join radius is a few ε so that the first picks
//! spread along a belt fall in one group. Two regions of one type and action
//! closer than the join radius become one group (and then, say, one table):
//! set a smaller ε for such a type. Stable poses do not split groups: a
//! group's constraint is *structured* (it carries the stable pose) when at
//! least 80 % of its supporting events are in one stable pose, and
//! *unstructured* otherwise (bin picking with several resting orientations).
//!
//! # Fitting
//!
//! Each group keeps its last [`MAX_MEMBERS`] members and, for its current
//! constraint, sufficient statistics: the moments (count, Σp, scatter matrix
//! in f64) of its supporting events, and for a fixture the lattice moments
//! Σaaᵀ, Σapᵀ with a = (1, n, m). An event that supports the current
//! constraint (within τ of it, see [`fit::SelectionTolerances`], and within the join
//! radius of its bounded extent; for a fixture within τ_g of a node of its
//! index range, or 2τ_g of a node one row or column beyond) updates them in O(1) and the
//! constraint is refitted from them (eqs. 1–4 by least squares). A young
//! table, or a belt with members off its line, also tries the fixture
//! hypothesis on its members, and every [`MAX_MEMBERS`]-th supporting event
//! of a belt or table re-runs the selection for a more specific kind. Any
//! other event that joins the group re-runs the model selection of [`fit`]
//! on the member list: the rule (most specific kind first, point → fixture
//! → belt → table, with minimum support 2/5/3/4 and a quarter of outliers
//! tolerated, and tables, belts and fixtures lying in the support plane of
//! the event's stable pose within `max_support_tilt`, 20°, doubled while
//! its support normal is still the assumed world up) is documented and
//! tested there. An established constraint
//! keeps its kind and place while it still explains half of a full member
//! list (⌈¾·|M|⌉ while the list fills): a few outliers among the last 12
//! events do not unmake it. So an outlier near a group changes nothing
//! unless the members agree with it, and an outlier far away starts its own
//! group, which only becomes a constraint with enough support; groups that
//! never do are dropped after `prune_after_events` (100) events of their
//! action, and a group whose full member list is still no constraint
//! (scattered outliers) re-runs the selection at every fourth member only.
//!
//! A group whose kind changes (belt → table → fixture while a fixture fills)
//! gets a new id of its new kind; the old id is reported
//! [`ConstraintChange::Retired`] and dropped. Ids are `{type}/{kind}-{k}`,
//! counted per type and kind in order of creation.
//!
//! # Aging
//!
//! A learned constraint is retired — kept in [`Learner::constraints`] with
//! `retired` set, no longer in [`Learner::constraints_of`], so it stops
//! cropping — when a newer learned constraint of the same kind, object
//! type, action and stable pose (or both unstructured) has been supported
//! more recently, and the old one has had no supporting event for
//! `retire_after_events` (20) events of that type and action. A moved belt
//! is thus relearned after 3 events at its new place and the old one retired
//! 20 events later. A learned constraint with less than twice its kind's
//! minimum support and no support for `retire_after_events` events of its
//! type and action is unconfirmed and retired too (chance alignments of
//! outliers end there). A belt moved by less than the join radius stays in
//! its group: the members of old and new place make it a table for a while,
//! and the periodic re-selection turns it back into a belt at the new place
//! once its recent members are all there; either way the old place stops
//! being cropped. Declared constraints are never aged; they count as support
//! the events within their ε (and stable pose, when structured), and their
//! fixture slots fill and free like learned ones.
//!
//! # Determinism
//!
//! The learner holds only ordered containers (`Vec`, `VecDeque`, `BTreeMap`)
//! and consumes events in id order, ignoring ids it has already seen; the
//! same events always give the same constraints, and a serde snapshot (see
//! [`Learner::last_event_id`]) continued with the tail gives the same result
//! as never snapshotting.

use std::collections::BTreeMap;

use nalgebra::{Point3, UnitQuaternion};
use serde::{Deserialize, Serialize};

mod aging;
mod config;
mod declared;
mod extent;
mod groups;
mod learned;
mod per_kind;
mod reselect;
mod slots;
pub mod snapshot;
#[cfg(test)]
mod tests;

pub use config::LearnerConfig;

use declared::Declared;
use groups::{Group, Member};
use per_kind::PerKind;

use crate::constraints::fit::SelectionTolerances;
use crate::constraints::{Constraint, ConstraintId, ConstraintKind, GeometryError};
use crate::events::{Action, EventId, ObjectType, StoredEvent};
use crate::stable_pose::{StablePose, StablePoseId, StablePoses};

/// The largest ε accepted, metres.
pub const MAX_EPSILON: f64 = 10.0;
/// Fraction of a group's support in one stable pose that makes it structured.
pub const STRUCTURED_FRACTION: f64 = 0.8;
/// The most retired constraints kept per object type (the oldest go first).
pub const MAX_RETIRED: usize = 256;
/// Changes smaller than this (metres, radians) are not reported as updates.
pub const REPORT_POSITION: f64 = 1e-3;
pub const REPORT_ANGLE: f64 = 1e-3;

/// What changed in the constraints, for `WatchConstraints`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum ConstraintChange {
    Created(Constraint),
    /// The geometry, extent, slots, stable pose or ε changed (support and
    /// last-seen counts alone are not reported; they are always current in
    /// [`Learner::constraints`]).
    Updated(Constraint),
    /// Aged out, superseded by a new kind, or forgotten: stop cropping.
    Retired(Constraint),
}

/// Why a learner call was refused; each names the offending value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LearnerError {
    #[error("epsilon is {}, not a finite number in (0, {MAX_EPSILON}] m", crate::events::Compact(*.0))]
    InvalidEpsilon(f64),
    #[error("stable pose {0} is not known for object type {1}")]
    UnknownStablePose(u32, String),
    #[error("geometry: {0}")]
    Geometry(#[from] GeometryError),
    #[error("config {field} is {}, outside {rule}", crate::events::Compact(*.value))]
    InvalidConfig {
        field: &'static str,
        value: f64,
        rule: &'static str,
    },
}

/// The learner of all object types.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Learner {
    config: LearnerConfig,
    types: BTreeMap<ObjectType, TypeState>,
    last_event_id: Option<EventId>,
}

/// What one event brings to the steps of [`Learner::observe`]: its object
/// type and action, its sequence number among the type's events of that
/// action, the type's ε, the tolerances of the selection rule for its stable
/// pose, and the join radius `join_factor`·ε.
#[derive(Clone, Copy, Debug)]
struct EventContext<'a> {
    object_type: &'a ObjectType,
    action: Action,
    seq: u64,
    epsilon: f64,
    tol: SelectionTolerances,
    join: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct TypeState {
    epsilon: Option<f64>,
    stable_poses: StablePoses,
    /// Live groups in creation order.
    groups: Vec<Group>,
    declared: Vec<Declared>,
    retired: Vec<Constraint>,
    /// Next learned id per kind.
    next_id: PerKind<u64>,
    next_declared: u64,
    /// Events seen per action code.
    seq: BTreeMap<u8, u64>,
}

impl TypeState {
    fn new(config: &LearnerConfig) -> Self {
        Self {
            epsilon: None,
            stable_poses: StablePoses::new(config.stable_pose_angle),
            groups: Vec::new(),
            declared: Vec::new(),
            retired: Vec::new(),
            next_id: PerKind::default(),
            next_declared: 0,
            seq: BTreeMap::new(),
        }
    }

    fn next_learned_id(&mut self, object_type: &ObjectType, kind: ConstraintKind) -> ConstraintId {
        let counter = &mut self.next_id[kind];
        let id = ConstraintId(format!("{object_type}/{}-{counter}", kind.as_str()));
        *counter += 1;
        id
    }

    /// The context of an event of `action` in `stable_pose`, counted here
    /// among the type's events of that action.
    fn context<'a>(
        &mut self,
        object_type: &'a ObjectType,
        action: Action,
        stable_pose: StablePoseId,
        config: &LearnerConfig,
    ) -> EventContext<'a> {
        let seq = {
            let s = self.seq.entry(action.code()).or_insert(0);
            *s += 1;
            *s
        };
        let epsilon = self.epsilon.unwrap_or(config.default_epsilon);
        // The support normal of the event's stable pose; the tilt allowed
        // is doubled while n is still the assumed world up.
        let tol = {
            let tol = SelectionTolerances::new(epsilon, config.position_noise);
            match self.stable_poses.poses().get(stable_pose.0 as usize) {
                Some(sp) if config.max_support_tilt > 0.0 => {
                    let tilt = if sp.normal_estimated {
                        config.max_support_tilt
                    } else {
                        2.0 * config.max_support_tilt
                    };
                    tol.with_support(sp.support_normal, tilt)
                }
                _ => tol,
            }
        };
        EventContext {
            object_type,
            action,
            seq,
            epsilon,
            tol,
            join: config.join_factor * epsilon,
        }
    }

    /// Step 4 of [`Learner::observe`]: reports the learned constraints whose
    /// geometry, stable pose or ε moved since they were last reported.
    fn report_moved(&mut self, changes: &mut Vec<ConstraintChange>) {
        for g in &mut self.groups {
            if let Some(l) = &mut g.learned
                && (l.constraint.geometry.differs(
                    &l.reported.geometry,
                    REPORT_POSITION,
                    REPORT_ANGLE,
                ) || l.constraint.stable_pose != l.reported.stable_pose
                    || l.constraint.epsilon != l.reported.epsilon)
            {
                l.reported = l.constraint.clone();
                changes.push(ConstraintChange::Updated(l.constraint.clone()));
            }
        }
    }
}

impl Learner {
    #[must_use]
    pub fn new(config: LearnerConfig) -> Self {
        Self {
            config,
            types: BTreeMap::new(),
            last_event_id: None,
        }
    }

    /// A learner after checking the settings ([`LearnerConfig::validate`]).
    pub fn try_new(config: LearnerConfig) -> Result<Self, LearnerError> {
        config.validate()?;
        Ok(Self::new(config))
    }

    #[must_use]
    pub fn config(&self) -> &LearnerConfig {
        &self.config
    }

    /// The id of the last event applied: a snapshot holds every event up to
    /// it, so a restart replays only the events after it.
    #[must_use]
    pub fn last_event_id(&self) -> Option<EventId> {
        self.last_event_id
    }

    /// Learns from one stored event and returns what changed. Events with an
    /// id not above [`Learner::last_event_id`] were already applied and are
    /// ignored. The hot path (an event supporting an existing constraint) is
    /// an O(1) statistics update; returns an empty (unallocated) `Vec` when
    /// nothing is worth reporting.
    pub fn observe(&mut self, stored: &StoredEvent) -> Vec<ConstraintChange> {
        if self.last_event_id.is_some_and(|last| stored.id <= last) {
            return Vec::new();
        }
        self.last_event_id = Some(stored.id);
        let event = &stored.event;
        let config = &self.config;
        if !self.types.contains_key(&event.object_type) {
            self.types
                .insert(event.object_type.clone(), TypeState::new(config));
        }
        let Some(state) = self.types.get_mut(&event.object_type) else {
            return Vec::new();
        };
        let stable_pose = state.stable_poses.observe(&event.world_from_object);
        let ctx = state.context(&event.object_type, event.action, stable_pose, config);
        let position = Point3::from(event.world_from_object.translation.vector);
        let member = Member {
            position,
            stable_pose,
            time: event.time,
        };
        let mut changes = Vec::new();
        // 1. Into a group, whose constraint it supports or reselects.
        state.place(member, &ctx, &mut changes);
        // 2. Fixture slots and the support of declared constraints.
        state.mark_slots(&position, ctx.action, event.time, &mut changes);
        state.support_declared(&position, stable_pose, event.time);
        // 3. Aging and pruning, among the groups of this action.
        state.age(ctx.action, ctx.seq, config, &mut changes);
        // 4. Report what moved.
        state.report_moved(&mut changes);
        changes
    }

    /// Every constraint of every object type, active, declared and retired
    /// (flagged; the last [`MAX_RETIRED`] per type), ordered by object type, then learned (in group order),
    /// declared and retired.
    pub fn constraints(&self) -> impl Iterator<Item = &Constraint> {
        self.types.values().flat_map(|s| {
            s.groups
                .iter()
                .filter_map(|g| g.learned.as_ref().map(|l| &l.constraint))
                .chain(s.declared.iter().map(|d| &d.constraint))
                .chain(s.retired.iter())
        })
    }

    /// The active constraints of one object type (learned and declared, not
    /// retired): the ones to crop to.
    pub fn constraints_of<'a>(
        &'a self,
        object_type: &ObjectType,
    ) -> impl Iterator<Item = &'a Constraint> + 'a {
        self.types.get(object_type).into_iter().flat_map(|s| {
            s.groups
                .iter()
                .filter_map(|g| g.learned.as_ref().map(|l| &l.constraint))
                .chain(s.declared.iter().map(|d| &d.constraint))
        })
    }

    /// Where parts were placed recently: the last [`MAX_MEMBERS`] members
    /// of each of the type's place groups, whether or not a constraint
    /// explains them (the first places, before a fixture is learned, and a
    /// place the group's young constraint, say a belt along the first row,
    /// does not hold). A part is likely still there, so a locate for picking
    /// skips it.
    pub fn recent_places<'a>(
        &'a self,
        object_type: &ObjectType,
    ) -> impl Iterator<Item = Point3<f64>> + 'a {
        self.types.get(object_type).into_iter().flat_map(|s| {
            s.groups
                .iter()
                .filter(|g| g.action == Action::Place)
                .flat_map(|g| g.members.iter().map(|m| m.position))
        })
    }

    /// The members of the type's groups that are no constraint yet (a
    /// single event, or a few too far apart for a point), with their action,
    /// stable pose and time, group by group in creation order: where the
    /// engine serves provisional regions until a kind is fitted.
    pub fn unfitted_members<'a>(
        &'a self,
        object_type: &ObjectType,
    ) -> impl Iterator<Item = (Action, Point3<f64>, StablePoseId, crate::events::Timestamp)> + 'a
    {
        self.types.get(object_type).into_iter().flat_map(|s| {
            s.groups
                .iter()
                .filter(|g| g.learned.is_none())
                .flat_map(|g| {
                    g.members
                        .iter()
                        .map(|m| (g.action, m.position, m.stable_pose, m.time))
                })
        })
    }

    /// The constraint with this id, active or retired.
    #[must_use]
    pub fn constraint(&self, id: &ConstraintId) -> Option<&Constraint> {
        self.constraints().find(|c| &c.id == id)
    }

    /// The stable poses of an object type, in order of discovery.
    #[must_use]
    pub fn stable_poses(&self, object_type: &ObjectType) -> &[StablePose] {
        self.types
            .get(object_type)
            .map_or(&[], |s| s.stable_poses.poses())
    }

    /// The known stable pose of an orientation (world_from_object), for the
    /// locate stage's filter; `None` when none is within the threshold.
    #[must_use]
    pub fn classify_stable_pose(
        &self,
        object_type: &ObjectType,
        rotation: &UnitQuaternion<f64>,
    ) -> Option<StablePoseId> {
        self.types.get(object_type)?.stable_poses.classify(rotation)
    }

    /// Whether the object type has events, constraints or settings.
    #[must_use]
    pub fn knows(&self, object_type: &ObjectType) -> bool {
        self.types.contains_key(object_type)
    }

    /// Object types with events, constraints or settings.
    #[must_use]
    pub fn object_type_count(&self) -> usize {
        self.types.len()
    }

    /// Forgets an object type: its stable poses, groups and constraints
    /// (learned, declared and retired). Returns the active ones as retired.
    pub fn forget(&mut self, object_type: &ObjectType) -> Vec<ConstraintChange> {
        let Some(state) = self.types.remove(object_type) else {
            return Vec::new();
        };
        state
            .groups
            .into_iter()
            .filter_map(|g| g.learned.map(|l| l.constraint))
            .chain(state.declared.into_iter().map(|d| d.constraint))
            .map(|mut c| {
                c.retired = true;
                ConstraintChange::Retired(c)
            })
            .collect()
    }
}
