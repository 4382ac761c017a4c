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
//! constraint (within τ of it, see [`fit::Tolerances`], and within the join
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

use std::collections::{BTreeMap, VecDeque};

use nalgebra::{Point3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

pub mod snapshot;

use crate::constraints::fit::{
    self, LatticeMoments, MAX_MEMBERS, Model, Moments, Selection, Tolerances,
};
use crate::constraints::{
    BeltConstraint, Constraint, ConstraintId, ConstraintKind, DEFAULT_EPSILON, FixtureConstraint,
    FixtureSlot, Geometry, GeometryError, Origin, PointConstraint, Role, TableConstraint,
};
use crate::events::{Action, EventId, ObjectType, StoredEvent, Timestamp};
use crate::stable_pose::{DEFAULT_STABLE_POSE_ANGLE, StablePose, StablePoseId, StablePoses};

/// The largest ε accepted, metres.
pub const MAX_EPSILON: f64 = 10.0;
/// Fraction of a group's support in one stable pose that makes it structured.
pub const STRUCTURED_FRACTION: f64 = 0.8;
/// The most retired constraints kept per object type (the oldest go first).
pub const MAX_RETIRED: usize = 256;
/// Changes smaller than this (metres, radians) are not reported as updates.
pub const REPORT_POSITION: f64 = 1e-3;
pub const REPORT_ANGLE: f64 = 1e-3;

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

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Declared {
    constraint: Constraint,
    /// False when ε follows the object type's.
    explicit_epsilon: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct TypeState {
    epsilon: Option<f64>,
    stable_poses: StablePoses,
    /// Live groups in creation order.
    groups: Vec<Group>,
    declared: Vec<Declared>,
    retired: Vec<Constraint>,
    /// Next learned id per kind, indexed by [`kind_index`].
    next_id: [u64; 4],
    next_declared: u64,
    /// Events seen per action code.
    seq: BTreeMap<u8, u64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Member {
    position: Point3<f64>,
    stable_pose: StablePoseId,
    time: Timestamp,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Group {
    action: Action,
    last_joined_seq: u64,
    /// Members ever joined (merged ones not counted).
    joins: u64,
    /// The last [`MAX_MEMBERS`] members, oldest first.
    members: VecDeque<Member>,
    learned: Option<Learned>,
}

/// A group's constraint and its statistics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Learned {
    model: Model,
    /// The fixed point whose projection onto the line or plane is the
    /// geometry's `point`, so extents stay put as the fit refines.
    anchor: Point3<f64>,
    moments: Moments,
    lattice_moments: Option<LatticeMoments>,
    lattice_residual_sq: f64,
    /// Extent in the model's coordinates: t on a line, (u, w) on a plane.
    lo: [f64; 2],
    hi: [f64; 2],
    /// Index range of a fixture, inclusive.
    node_lo: (i32, i32),
    node_hi: (i32, i32),
    /// Support per stable pose id.
    pose_counts: Vec<u64>,
    since_seq: u64,
    last_support_seq: u64,
    constraint: Constraint,
    /// The geometry last reported in a change.
    reported: Constraint,
}

fn kind_index(kind: ConstraintKind) -> usize {
    match kind {
        ConstraintKind::Point => 0,
        ConstraintKind::Fixture => 1,
        ConstraintKind::Belt => 2,
        ConstraintKind::Table => 3,
    }
}

/// In-plane axes of a table: u is world x projected onto the plane (world y
/// when the normal is near x), w = n × u.
fn plane_axes(normal: &Unit<Vector3<f64>>) -> (Unit<Vector3<f64>>, Unit<Vector3<f64>>) {
    let n = normal.into_inner();
    let x = Vector3::x();
    let seed = if n.dot(&x).abs() > 0.9 {
        Vector3::y()
    } else {
        x
    };
    let u = Unit::new_normalize(seed - n * n.dot(&seed));
    let w = Unit::new_normalize(n.cross(&u));
    (u, w)
}

impl Learned {
    /// The geometry's reference point: the anchor projected onto the model.
    fn origin(&self) -> Point3<f64> {
        match &self.model {
            Model::Point { center } => *center,
            Model::Line { point, direction } => {
                point + direction.into_inner() * (self.anchor - point).dot(direction)
            }
            Model::Plane { point, normal } => {
                self.anchor - normal.into_inner() * (self.anchor - point).dot(normal)
            }
            Model::Lattice(l) => l.origin,
        }
    }

    /// Extent coordinates of `p`: t on a line, (u, w) on a plane.
    fn coords(&self, p: &Point3<f64>) -> [f64; 2] {
        let d = p - self.origin();
        match &self.model {
            Model::Line { direction, .. } => [d.dot(direction), 0.0],
            Model::Plane { normal, .. } => {
                let (u, w) = plane_axes(normal);
                [d.dot(&u), d.dot(&w)]
            }
            _ => [0.0, 0.0],
        }
    }

    /// Distance from `p` to the bounded constraint (the extent not grown).
    fn bounded_distance(&self, p: &Point3<f64>) -> f64 {
        match &self.model {
            Model::Point { center } => (p - center).norm(),
            Model::Line { .. } | Model::Plane { .. } => {
                let c = self.coords(p);
                let residual = self.model.residual(p);
                let du = (self.lo[0] - c[0]).max(c[0] - self.hi[0]).max(0.0);
                let dw = (self.lo[1] - c[1]).max(c[1] - self.hi[1]).max(0.0);
                (residual * residual + du * du + dw * dw).sqrt()
            }
            Model::Lattice(l) => match l.nearest(p) {
                Some(((n, m), _)) => {
                    let n = n.clamp(self.node_lo.0, self.node_hi.0);
                    let m = m.clamp(self.node_lo.1, self.node_hi.1);
                    (p - (l.origin + l.span1 * f64::from(n) + l.span2 * f64::from(m))).norm()
                }
                None => f64::INFINITY,
            },
        }
    }

    /// The fixture node nearest `p` and the distance to it.
    fn slot_of(&self, p: &Point3<f64>) -> Option<((i32, i32), f64)> {
        match &self.model {
            Model::Lattice(l) => l.nearest(p),
            _ => None,
        }
    }

    /// Supports the constraint: within its kind's tolerance of the model and
    /// within the join radius of its bounded extent; a fixture grows by at
    /// most one row or column at a time, within 2τ_g of the new node.
    fn is_inlier(&self, p: &Point3<f64>, tol: &Tolerances, join: f64) -> bool {
        if let Model::Lattice(l) = &self.model {
            let Some(((n, m), r)) = l.nearest(p) else {
                return false;
            };
            let inside = n >= self.node_lo.0
                && n <= self.node_hi.0
                && m >= self.node_lo.1
                && m <= self.node_hi.1;
            // A new row or column is an extrapolation of the fitted spans:
            // twice the tolerance there, until the refit includes it.
            let tolerance = if inside {
                tol.lattice
            } else {
                2.0 * tol.lattice
            };
            return r <= tolerance
                && n >= self.node_lo.0.saturating_sub(1)
                && n <= self.node_hi.0.saturating_add(1)
                && m >= self.node_lo.1.saturating_sub(1)
                && m <= self.node_hi.1.saturating_add(1);
        }
        self.model.residual(p) <= self.model.tolerance(tol) && self.bounded_distance(p) <= join
    }

    fn add_pose(&mut self, pose: StablePoseId) {
        let i = pose.0 as usize;
        if self.pose_counts.len() <= i {
            self.pose_counts.resize(i + 1, 0);
        }
        self.pose_counts[i] += 1;
    }

    fn structured_pose(&self) -> Option<StablePoseId> {
        let total: u64 = self.pose_counts.iter().sum();
        let (i, best) = self
            .pose_counts
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(&a.0)))?;
        ((*best as f64) >= STRUCTURED_FRACTION * total as f64)
            .then(|| StablePoseId(u32::try_from(i).unwrap_or(u32::MAX)))
    }

    /// Refits the model from the moments, keeping the sign of directions,
    /// and the RMS residual with it.
    fn refit(&mut self) {
        match &mut self.model {
            Model::Point { center } => {
                let (c, rms) = self.moments.point();
                *center = c;
                self.constraint.rms_residual = rms;
            }
            Model::Line { point, direction } => {
                let (p, mut d, rms) = self.moments.line();
                if d.dot(direction) < 0.0 {
                    d = -d;
                }
                *point = p;
                *direction = d;
                self.constraint.rms_residual = rms;
            }
            Model::Plane { point, normal } => {
                let (p, mut n, rms) = self.moments.plane();
                if n.dot(normal) < 0.0 {
                    n = -n;
                }
                *point = p;
                *normal = n;
                self.constraint.rms_residual = rms;
            }
            Model::Lattice(l) => {
                if let Some(solved) = self
                    .lattice_moments
                    .as_ref()
                    .and_then(LatticeMoments::solve)
                {
                    *l = solved;
                }
                self.constraint.rms_residual =
                    (self.lattice_residual_sq / self.moments.count().max(1) as f64).sqrt();
            }
        }
    }

    /// Rebuilds the public constraint from the model and extent.
    fn sync(&mut self) {
        let origin = self.origin();
        let geometry = match &self.model {
            Model::Point { center } => Geometry::Point(PointConstraint { center: *center }),
            Model::Line { direction, .. } => Geometry::Belt(BeltConstraint {
                point: origin,
                direction: *direction,
                t_min: self.lo[0],
                t_max: self.hi[0],
            }),
            Model::Plane { normal, .. } => {
                let (axis_u, axis_w) = plane_axes(normal);
                Geometry::Table(TableConstraint {
                    point: origin,
                    normal: *normal,
                    axis_u,
                    axis_w,
                    u_min: self.lo[0],
                    u_max: self.hi[0],
                    w_min: self.lo[1],
                    w_max: self.hi[1],
                })
            }
            Model::Lattice(l) => {
                let range = (
                    self.node_lo.0,
                    self.node_hi.0,
                    self.node_lo.1,
                    self.node_hi.1,
                );
                if let Geometry::Fixture(g) = &mut self.constraint.geometry
                    && (g.n_min, g.n_max, g.m_min, g.m_max) == range
                {
                    // The same slots: update in place, no allocation.
                    g.origin = l.origin;
                    g.span1 = l.span1;
                    g.span2 = l.span2;
                    self.constraint.stable_pose = self.structured_pose();
                    return;
                }
                let old: &[FixtureSlot] = match &self.constraint.geometry {
                    Geometry::Fixture(f) => &f.slots,
                    _ => &[],
                };
                let mut f = FixtureConstraint {
                    origin: l.origin,
                    span1: l.span1,
                    span2: l.span2,
                    n_min: self.node_lo.0,
                    n_max: self.node_hi.0,
                    m_min: self.node_lo.1,
                    m_max: self.node_hi.1,
                    slots: Vec::new(),
                };
                f.slots =
                    f.slots_in_range(|n, m| old.iter().any(|s| s.n == n && s.m == m && s.occupied));
                f.keep_fill_times(old);
                Geometry::Fixture(f)
            }
        };
        self.constraint.geometry = geometry;
        self.constraint.stable_pose = self.structured_pose();
    }

    /// Adds a supporting event: O(1) statistics, refit, extent.
    fn support(&mut self, member: &Member, seq: u64) {
        let p = &member.position;
        self.moments.add(p);
        if let Model::Lattice(l) = &self.model
            && let Some(((n, m), r)) = l.nearest(p)
        {
            if let Some(lm) = &mut self.lattice_moments {
                lm.add(n, m, p);
            }
            self.lattice_residual_sq += r * r;
            self.node_lo = (self.node_lo.0.min(n), self.node_lo.1.min(m));
            self.node_hi = (self.node_hi.0.max(n), self.node_hi.1.max(m));
        }
        self.add_pose(member.stable_pose);
        self.refit();
        let c = self.coords(p);
        for ((lo, hi), c) in self.lo.iter_mut().zip(&mut self.hi).zip(c) {
            *lo = lo.min(c);
            *hi = hi.max(c);
        }
        self.last_support_seq = seq;
        self.constraint.support += 1;
        self.constraint.last_seen = self.constraint.last_seen.max(member.time);
        self.constraint.first_seen = self.constraint.first_seen.min(member.time);
        self.sync();
    }
}

/// Builds a group's constraint from a selection over its members.
fn learn(
    selection: Selection,
    members: &VecDeque<Member>,
    id: ConstraintId,
    object_type: &ObjectType,
    epsilon: f64,
    action: Action,
    seq: u64,
) -> Learned {
    let mask = selection.inliers;
    let inliers = || {
        members
            .iter()
            .enumerate()
            .filter(move |(i, _)| mask & (1 << i) != 0)
    };
    let anchor = inliers()
        .next()
        .map_or(Point3::origin(), |(_, m)| m.position);
    let mut lattice_moments = None;
    let mut lattice_residual_sq = 0.0;
    let (mut node_lo, mut node_hi) = ((i32::MAX, i32::MAX), (i32::MIN, i32::MIN));
    if let (Model::Lattice(l), Some(indices)) = (&selection.model, &selection.indices) {
        let mut lm = LatticeMoments::new(anchor);
        for (i, m) in inliers() {
            let (n, mm) = indices[i];
            lm.add(n, mm, &m.position);
            let r = l.nearest(&m.position).map_or(0.0, |(_, r)| r);
            lattice_residual_sq += r * r;
            node_lo = (node_lo.0.min(n), node_lo.1.min(mm));
            node_hi = (node_hi.0.max(n), node_hi.1.max(mm));
        }
        lattice_moments = Some(lm);
    } else {
        (node_lo, node_hi) = ((0, 0), (0, 0));
    }
    let first_seen = inliers().map(|(_, m)| m.time).min().unwrap_or_default();
    let last_seen = inliers().map(|(_, m)| m.time).max().unwrap_or_default();
    let constraint = Constraint {
        id,
        object_type: object_type.clone(),
        geometry: Geometry::Point(PointConstraint { center: anchor }),
        stable_pose: None,
        epsilon,
        support: selection.count() as u64,
        first_seen,
        last_seen,
        origin: Origin::Learned,
        rms_residual: 0.0,
        retired: false,
        role: Role::of_action(action),
    };
    let mut learned = Learned {
        model: selection.model,
        anchor,
        moments: Moments::new(anchor),
        lattice_moments,
        lattice_residual_sq,
        lo: [0.0; 2],
        hi: [0.0; 2],
        node_lo,
        node_hi,
        pose_counts: Vec::new(),
        since_seq: seq,
        last_support_seq: seq,
        reported: constraint.clone(),
        constraint,
    };
    for (_, m) in inliers() {
        learned.moments.add(&m.position);
        learned.add_pose(m.stable_pose);
    }
    let mut lo = [f64::MAX; 2];
    let mut hi = [f64::MIN; 2];
    for (_, m) in inliers() {
        let c = learned.coords(&m.position);
        for ((lo, hi), c) in lo.iter_mut().zip(&mut hi).zip(c) {
            *lo = lo.min(c);
            *hi = hi.max(c);
        }
    }
    learned.lo = lo;
    learned.hi = hi;
    learned.refit();
    learned.sync();
    if let (Model::Lattice(l), Geometry::Fixture(f)) =
        (&learned.model, &mut learned.constraint.geometry)
    {
        // The group's own members, oldest first, set the slots they are at.
        for m in members {
            if let Some(((n, mm), r)) = l.nearest(&m.position)
                && r <= epsilon
                && let Some(slot) = f.slots.iter_mut().find(|s| s.n == n && s.m == mm)
            {
                slot.occupied = action != Action::Pick;
                if action == Action::Place {
                    slot.filled_at = Some(m.time);
                }
            }
        }
    }
    learned.reported = learned.constraint.clone();
    learned
}

impl TypeState {
    fn new(config: &LearnerConfig) -> Self {
        Self {
            epsilon: None,
            stable_poses: StablePoses::new(config.stable_pose_angle),
            groups: Vec::new(),
            declared: Vec::new(),
            retired: Vec::new(),
            next_id: [0; 4],
            next_declared: 0,
            seq: BTreeMap::new(),
        }
    }

    fn next_learned_id(&mut self, object_type: &ObjectType, kind: ConstraintKind) -> ConstraintId {
        let counter = &mut self.next_id[kind_index(kind)];
        let id = ConstraintId(format!("{object_type}/{}-{counter}", kind.as_str()));
        *counter += 1;
        id
    }
}

/// Copies the members' positions into a stack array for the fits.
fn positions(members: &VecDeque<Member>) -> ([Point3<f64>; MAX_MEMBERS], usize) {
    let mut out = [Point3::origin(); MAX_MEMBERS];
    for (slot, m) in out.iter_mut().zip(members) {
        *slot = m.position;
    }
    (out, members.len().min(MAX_MEMBERS))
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
        let object_type = &event.object_type;
        let stable_pose = state.stable_poses.observe(&event.world_from_object);
        let position = Point3::from(event.world_from_object.translation.vector);
        let action = event.action;
        let seq = {
            let s = state.seq.entry(action.code()).or_insert(0);
            *s += 1;
            *s
        };
        let epsilon = state.epsilon.unwrap_or(config.default_epsilon);
        // The support normal of the event's stable pose; the tilt allowed
        // is doubled while n is still the assumed world up.
        let tol = {
            let tol = Tolerances::new(epsilon, config.position_noise);
            match state.stable_poses.poses().get(stable_pose.0 as usize) {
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
        let join = config.join_factor * epsilon;
        let member = Member {
            position,
            stable_pose,
            time: event.time,
        };
        let mut changes = Vec::new();

        // 1. The group of this action whose constraint the event supports
        // (the nearest, if several), else the nearest group within the join
        // radius.
        let mut nearest: Option<(usize, f64)> = None;
        let mut supported: Option<(usize, f64)> = None;
        for (i, g) in state.groups.iter().enumerate() {
            if g.action != action {
                continue;
            }
            let d = match &g.learned {
                Some(l) => {
                    let d = l.bounded_distance(&position);
                    if l.is_inlier(&position, &tol, join)
                        && supported.is_none_or(|(_, best)| d < best)
                    {
                        supported = Some((i, d));
                    }
                    d
                }
                None => g
                    .members
                    .iter()
                    .map(|m| (m.position - position).norm())
                    .fold(f64::INFINITY, f64::min),
            };
            if d < join && nearest.is_none_or(|(_, best)| d < best) {
                nearest = Some((i, d));
            }
        }
        let mut nearest = supported.or(nearest);
        // Several groups within reach and the event supports none: groups
        // that are not constraints yet merge into the nearest constraint (or
        // the nearest group), so that picks spread along a belt come
        // together.
        if supported.is_none()
            && let Some((i, _)) = nearest
        {
            nearest = Some((Self::merge_near(state, i, action, &position, join), 0.0));
        }
        match nearest {
            None => {
                let mut members = VecDeque::with_capacity(MAX_MEMBERS);
                members.push_back(member);
                state.groups.push(Group {
                    action,
                    last_joined_seq: seq,
                    joins: 1,
                    members,
                    learned: None,
                });
            }
            Some((i, _)) => {
                Self::join(
                    state,
                    i,
                    member,
                    object_type,
                    &tol,
                    join,
                    epsilon,
                    seq,
                    &mut changes,
                );
                Self::absorb(state, i, &tol, join, seq);
            }
        }

        // 2. Fixture slots: an event at a slot of any fixture of the type
        // fills it (a pick frees it; a place into a full slot is a swapped
        // fixture, see `set_slot`).
        let slot_event = SlotEvent {
            swap_rule: action == Action::Place,
            ..SlotEvent::replayed(action, event.time)
        };
        for g in &mut state.groups {
            if let Some(l) = &mut g.learned {
                set_slot(&mut l.constraint, &position, slot_event);
            }
        }
        for d in &mut state.declared {
            if set_slot(&mut d.constraint, &position, slot_event) {
                changes.push(ConstraintChange::Updated(d.constraint.clone()));
            }
            let in_pose = d.constraint.stable_pose.is_none_or(|sp| sp == stable_pose);
            if in_pose && d.constraint.contains(&position) {
                d.constraint.support += 1;
                d.constraint.last_seen = d.constraint.last_seen.max(event.time);
            }
        }

        // 3. Aging and pruning, among the groups of this action.
        Self::age(state, action, seq, &self.config, &mut changes);

        // 4. Report what moved.
        for g in &mut state.groups {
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
        changes
    }

    #[allow(clippy::too_many_arguments)]
    fn join(
        state: &mut TypeState,
        i: usize,
        member: Member,
        object_type: &ObjectType,
        tol: &Tolerances,
        join: f64,
        epsilon: f64,
        seq: u64,
        changes: &mut Vec<ConstraintChange>,
    ) {
        let group = &mut state.groups[i];
        group.last_joined_seq = seq;
        group.joins += 1;
        if group.members.len() == MAX_MEMBERS {
            group.members.pop_front();
        }
        let inlier = group
            .learned
            .as_ref()
            .is_some_and(|l| l.is_inlier(&member.position, tol, join));
        group.members.push_back(member);
        let (points, len) = positions(&group.members);
        let points = &points[..len];
        let selection = if inlier {
            let Some(l) = &mut group.learned else {
                return;
            };
            let Some(last) = group.members.back() else {
                return;
            };
            let old_range = (l.node_lo, l.node_hi);
            l.support(last, seq);
            if (l.node_lo, l.node_hi) != old_range {
                // New slots: the members already at them (which did not fit
                // the lattice closely enough to extend it then) fill them.
                for m in &group.members {
                    if let Some(((n, mm), _)) = l.slot_of(&m.position) {
                        let was_outside = n < old_range.0.0
                            || n > old_range.1.0
                            || mm < old_range.0.1
                            || mm > old_range.1.1;
                        if was_outside {
                            let event = SlotEvent::replayed(group.action, m.time);
                            set_slot(&mut l.constraint, &m.position, event);
                        }
                    }
                }
            }
            // A belt or table may turn out to be a fixture filling up (tried
            // at every event, it is cheap), or to have become more specific
            // (a moved belt first makes a table across old and new place):
            // a full selection every MAX_MEMBERS-th supporting event.
            let periodic = l.constraint.support.is_multiple_of(MAX_MEMBERS as u64);
            let structured = matches!(l.model, Model::Line { .. } | Model::Plane { .. });
            let current = points
                .iter()
                .filter(|p| l.model.residual(p) <= tol.shape)
                .count();
            // A fixture has two rows and two columns, so at least two members
            // off any line; a young table is checked at every event, an old
            // one with the periodic selection.
            let may_be_fixture = match l.model {
                Model::Line { .. } => current + 2 <= len,
                Model::Plane { .. } => l.constraint.support <= 2 * MAX_MEMBERS as u64,
                _ => false,
            };
            if periodic && structured {
                fit::select(points, tol)
                    .filter(|s| kind_index(s.model.kind()) < kind_index(l.model.kind()))
            } else if may_be_fixture {
                fit::admissible_fixture(points, tol)
                    .filter(|f| f.count() + fit::prefer_more_inliers(len) > current)
            } else {
                None
            }
        } else if group.learned.is_none()
            && group.members.len() == MAX_MEMBERS
            && !group.joins.is_multiple_of(4)
        {
            // A full member list that is still no constraint is mostly
            // scattered outliers: re-select at every fourth member only.
            None
        } else {
            fit::select(points, tol)
        };
        let Some(selection) = selection else {
            return;
        };
        // Hysteresis: a constraint gives way to a less specific kind, or to
        // the same kind elsewhere, only when it no longer explains the
        // members: ⌈f·|M|⌉ of them while the member list fills, half of a
        // full list (a few outliers among the last 12 must not unmake an
        // established belt).
        if let Some(l) = &group.learned
            && kind_index(selection.model.kind()) >= kind_index(l.model.kind())
        {
            let kind = l.model.kind();
            let tolerance = l.model.tolerance(tol);
            let explained = points
                .iter()
                .filter(|p| l.model.residual(p) <= tolerance)
                .count();
            let keep = if points.len() == MAX_MEMBERS {
                fit::min_support(kind).max(MAX_MEMBERS / 2)
            } else {
                tol.need(kind, points.len())
            };
            if explained >= keep {
                return;
            }
        }
        let action = group.action;
        match &group.learned {
            None => {}
            Some(l) if l.model.kind() == selection.model.kind() => {
                // Same kind elsewhere: the constraint moved; relearn it from
                // the members under the same id.
                let id = l.constraint.id.clone();
                let first_seen = l.constraint.first_seen;
                let mut learned = learn(
                    selection,
                    &group.members,
                    id,
                    object_type,
                    epsilon,
                    action,
                    seq,
                );
                learned.constraint.first_seen = first_seen.min(learned.constraint.first_seen);
                learned.reported = learned.constraint.clone();
                changes.push(ConstraintChange::Updated(learned.constraint.clone()));
                group.learned = Some(learned);
                return;
            }
            Some(l) => {
                let mut old = l.constraint.clone();
                old.retired = true;
                changes.push(ConstraintChange::Retired(old));
            }
        }
        let kind = selection.model.kind();
        let id = state.next_learned_id(object_type, kind);
        let group = &mut state.groups[i];
        let learned = learn(
            selection,
            &group.members,
            id,
            object_type,
            epsilon,
            action,
            seq,
        );
        changes.push(ConstraintChange::Created(learned.constraint.clone()));
        group.learned = Some(learned);
    }

    /// Merges the groups of `action` that are not constraints and are within
    /// `join` of `p` into one: the nearest constraint group within reach, else
    /// group `nearest`. Returns the merged group's index.
    fn merge_near(
        state: &mut TypeState,
        nearest: usize,
        action: Action,
        p: &Point3<f64>,
        join: f64,
    ) -> usize {
        let near = |g: &Group| {
            g.action == action
                && match &g.learned {
                    Some(l) => l.bounded_distance(p) < join,
                    None => g.members.iter().any(|m| (m.position - p).norm() < join),
                }
        };
        let unmodelled = state
            .groups
            .iter()
            .filter(|g| g.learned.is_none() && near(g))
            .count();
        let modelled = state
            .groups
            .iter()
            .enumerate()
            .filter(|(_, g)| g.learned.is_some() && near(g))
            .map(|(i, g)| {
                (
                    i,
                    g.learned
                        .as_ref()
                        .map_or(f64::MAX, |l| l.bounded_distance(p)),
                )
            })
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        let mut target = modelled.map_or(nearest, |(i, _)| i);
        let needs_merge = if state.groups[target].learned.is_some() {
            unmodelled >= 1
        } else {
            unmodelled >= 2
        };
        if !needs_merge {
            return target;
        }
        let mut j = state.groups.len();
        while j > 0 {
            j -= 1;
            if j == target || state.groups[j].learned.is_some() || !near(&state.groups[j]) {
                continue;
            }
            let other = state.groups.remove(j);
            if j < target {
                target -= 1;
            }
            let group = &mut state.groups[target];
            // Oldest first: merged members go before the target's own.
            for member in other.members.into_iter().rev() {
                if group.members.len() == MAX_MEMBERS {
                    break;
                }
                group.members.push_front(member);
            }
        }
        target
    }

    /// Merges into group `i` the groups of its action that are not
    /// constraints and whose members all support its constraint (the first
    /// picks of a long belt may have started apart).
    fn absorb(state: &mut TypeState, i: usize, tol: &Tolerances, join: f64, seq: u64) {
        let action = state.groups[i].action;
        let mut i = i;
        let mut j = state.groups.len();
        while j > 0 {
            j -= 1;
            let Some(l) = &state.groups[i].learned else {
                return;
            };
            let other = &state.groups[j];
            let absorbable = j != i
                && other.action == action
                && other.learned.is_none()
                && other
                    .members
                    .iter()
                    .all(|m| l.is_inlier(&m.position, tol, join));
            if !absorbable {
                continue;
            }
            let other = state.groups.remove(j);
            if j < i {
                i -= 1;
            }
            let group = &mut state.groups[i];
            for member in other.members {
                if let Some(l) = &mut group.learned {
                    l.support(&member, seq);
                }
                if group.members.len() == MAX_MEMBERS {
                    group.members.pop_front();
                }
                group.members.push_back(member);
            }
        }
    }

    fn age(
        state: &mut TypeState,
        action: Action,
        seq: u64,
        config: &LearnerConfig,
        changes: &mut Vec<ConstraintChange>,
    ) {
        let mut k = 0;
        while k < state.groups.len() {
            let g = &state.groups[k];
            let remove = if g.action != action {
                false
            } else {
                match &g.learned {
                    None => seq - g.last_joined_seq >= config.prune_after_events,
                    // Unconfirmed: little support, none for a while (chance
                    // alignments of outliers end here).
                    Some(l)
                        if l.constraint.support < 2 * fit::min_support(l.model.kind()) as u64
                            && seq - l.last_support_seq >= config.retire_after_events =>
                    {
                        true
                    }
                    Some(l) => {
                        seq - l.last_support_seq >= config.retire_after_events
                            && state.groups.iter().any(|h| {
                                h.action == action
                                    && h.learned.as_ref().is_some_and(|n| {
                                        n.since_seq > l.since_seq
                                            && n.last_support_seq > l.last_support_seq
                                            && n.model.kind() == l.model.kind()
                                            && n.constraint.stable_pose == l.constraint.stable_pose
                                    })
                            })
                    }
                }
            };
            if remove {
                let g = state.groups.remove(k);
                if let Some(l) = g.learned {
                    let mut c = l.constraint;
                    c.retired = true;
                    changes.push(ConstraintChange::Retired(c.clone()));
                    if state.retired.len() == MAX_RETIRED {
                        state.retired.remove(0);
                    }
                    state.retired.push(c);
                }
            } else {
                k += 1;
            }
        }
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

    /// ε of an object type, metres.
    #[must_use]
    pub fn epsilon(&self, object_type: &ObjectType) -> f64 {
        self.types
            .get(object_type)
            .and_then(|s| s.epsilon)
            .unwrap_or(self.config.default_epsilon)
    }

    /// The object types whose ε was set with [`Learner::set_epsilon`], and
    /// that ε, in label order.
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

    pub fn configured_epsilons(&self) -> impl Iterator<Item = (&ObjectType, f64)> {
        self.types
            .iter()
            .filter_map(|(t, s)| s.epsilon.map(|e| (t, e)))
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
            origin: Origin::Declared,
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

fn check_epsilon(epsilon: f64) -> Result<(), LearnerError> {
    if epsilon.is_finite() && epsilon > 0.0 && epsilon <= MAX_EPSILON {
        Ok(())
    } else {
        Err(LearnerError::InvalidEpsilon(epsilon))
    }
}

/// What an event does to the fixture slot it is at.
#[derive(Clone, Copy, Debug)]
struct SlotEvent {
    /// A place, an observation or a teleoperated pose fill it; a pick frees it.
    occupied: bool,
    /// A place: when it filled the slot.
    filled_at: Option<Timestamp>,
    /// Apply the swapped-fixture rule (a new place, not a replayed member).
    swap_rule: bool,
}

impl SlotEvent {
    fn replayed(action: Action, time: Timestamp) -> Self {
        Self {
            occupied: action != Action::Pick,
            filled_at: (action == Action::Place).then_some(time),
            swap_rule: false,
        }
    }
}

/// Marks the slot of a fixture nearest `p` occupied or free when `p` is at
/// it (within ε and less than half the shorter span); true if it changed.
///
/// The swapped-fixture rule: a place into a slot the events call occupied
/// means the fixture was emptied or swapped for an empty one while nobody
/// reported picks from it (a part cannot be put where one already is). The
/// fixture's other slots are then marked free, and this one filled. Their
/// fill times are kept, so the learned fill order survives the swap.
fn set_slot(constraint: &mut Constraint, p: &Point3<f64>, event: SlotEvent) -> bool {
    let occupied = event.occupied;
    let epsilon = constraint.epsilon;
    let Geometry::Fixture(f) = &mut constraint.geometry else {
        return false;
    };
    let lattice = fit::Lattice {
        origin: f.origin,
        span1: f.span1,
        span2: f.span2,
    };
    let Some(((n, m), r)) = lattice.nearest(p) else {
        return false;
    };
    let reach = epsilon.min(0.45 * f.span1.norm().min(f.span2.norm()));
    if r > reach {
        return false;
    }
    let Some(i) = f.slots.iter().position(|s| s.n == n && s.m == m) else {
        return false;
    };
    // The event itself may have filled the slot already this call, when it
    // made or extended the fixture (its time is then the slot's).
    if event.swap_rule && occupied && f.slots[i].occupied && f.slots[i].filled_at != event.filled_at
    {
        for (j, s) in f.slots.iter_mut().enumerate() {
            s.occupied = j == i;
        }
        f.slots[i].filled_at = event.filled_at.or(f.slots[i].filled_at);
        return true;
    }
    let slot = &mut f.slots[i];
    if occupied && event.filled_at.is_some() {
        slot.filled_at = event.filled_at;
    }
    if slot.occupied != occupied {
        slot.occupied = occupied;
        true
    } else {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::events::PoseEvent;
    use nalgebra::{Isometry3, Translation3};
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};
    use rand_pcg::Pcg64;

    /// Seeded pose events with σ = 2 mm position and 1° orientation noise.
    struct Cell {
        rng: Pcg64,
        next_id: u64,
        position_noise: Normal<f64>,
        angle_noise: Normal<f64>,
    }

    impl Cell {
        fn new(seed: u64) -> Self {
            Self {
                rng: Pcg64::seed_from_u64(seed),
                next_id: 1,
                position_noise: Normal::new(0.0, 0.002).unwrap(),
                angle_noise: Normal::new(0.0, 1f64.to_radians()).unwrap(),
            }
        }

        /// A part resting in `base` orientation, turned by a random yaw.
        fn event(
            &mut self,
            object_type: &str,
            action: Action,
            at: Point3<f64>,
            base: UnitQuaternion<f64>,
            random_yaw: bool,
        ) -> StoredEvent {
            let noise = Vector3::new(
                self.position_noise.sample(&mut self.rng),
                self.position_noise.sample(&mut self.rng),
                self.position_noise.sample(&mut self.rng),
            );
            let yaw = if random_yaw {
                self.rng.random_range(0.0..std::f64::consts::TAU)
            } else {
                0.0
            };
            let wobble = UnitQuaternion::from_euler_angles(
                self.angle_noise.sample(&mut self.rng),
                self.angle_noise.sample(&mut self.rng),
                self.angle_noise.sample(&mut self.rng),
            );
            let rotation = wobble * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * base;
            let id = self.next_id;
            self.next_id += 1;
            StoredEvent {
                id: EventId(id),
                event: PoseEvent {
                    object_type: ObjectType::try_new(object_type).unwrap(),
                    world_from_object: Isometry3::from_parts(
                        Translation3::from((at + noise).coords),
                        rotation,
                    ),
                    action,
                    time: Timestamp(1_000_000_000 * i64::try_from(id).unwrap()),
                    source: String::new(),
                },
            }
        }

        fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            self.rng.random_range(lo..hi)
        }
    }

    fn rotorcap() -> ObjectType {
        ObjectType::try_new("rotorcap").unwrap()
    }

    fn lying() -> UnitQuaternion<f64> {
        UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.0)
    }

    fn active(learner: &Learner) -> Vec<&Constraint> {
        learner.constraints_of(&rotorcap()).collect()
    }

    fn belt_point(t: f64) -> Point3<f64> {
        Point3::new(0.2 + t, -0.5, 0.8)
    }

    fn slot_point(n: i32, m: i32) -> Point3<f64> {
        Point3::new(0.9 + 0.1 * f64::from(n), 0.3 + 0.1 * f64::from(m), 0.75)
    }

    /// The rotorcap cell: picks along a belt in one stable pose, each placed
    /// into the next slot of a 3×4 fixture, row by row.
    fn rotorcap_cell(seed: u64, learner: &mut Learner) {
        let mut cell = Cell::new(seed);
        for k in 0..12 {
            let t = cell.uniform(0.0, 0.6);
            learner.observe(&cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true));
            let (n, m) = (k % 3, k / 3);
            learner.observe(&cell.event(
                "rotorcap",
                Action::Place,
                slot_point(n, m),
                lying(),
                false,
            ));
        }
    }

    #[test]
    fn the_rotorcap_cell_is_one_belt_and_one_fixture() {
        for seed in 0..20 {
            let mut learner = Learner::new(LearnerConfig::default());
            rotorcap_cell(seed, &mut learner);

            let active = active(&learner);
            let kinds: Vec<_> = active.iter().map(|c| c.kind()).collect();
            assert_eq!(
                kinds,
                vec![ConstraintKind::Belt, ConstraintKind::Fixture],
                "seed {seed}"
            );
            // Ids count per kind and type; the fixture was briefly a belt
            // while its first row filled, so the picks' belt may be belt-1.
            assert!(active[0].id.0.starts_with("rotorcap/belt-"));
            assert!(active[1].id.0.starts_with("rotorcap/fixture-"));
            // Picks make the source, places the target.
            assert_eq!(
                (active[0].role, active[1].role),
                (Role::Source, Role::Target)
            );
            assert_eq!(active[0].stable_pose, Some(StablePoseId(0)));
            assert_eq!(active[0].support, 12);
            let Geometry::Fixture(f) = &active[1].geometry else {
                panic!("not a fixture")
            };
            assert_eq!(
                (f.n_min, f.n_max, f.m_min, f.m_max),
                (0, 2, 0, 3),
                "seed {seed}"
            );
            // 12 places with σ = 2 mm: a few mm is the statistical error.
            assert!((f.span1 - Vector3::new(0.1, 0.0, 0.0)).norm() < 0.005);
            assert!((f.span2 - Vector3::new(0.0, 0.1, 0.0)).norm() < 0.005);
            assert!((f.origin - slot_point(0, 0)).norm() < 0.005);
            assert_eq!(f.slots.len(), 12);
            assert!(f.slots.iter().all(|s| s.occupied), "seed {seed}: {f:?}");
            assert_eq!((f.slots[4].n, f.slots[4].m), (1, 1));
            assert_eq!(learner.stable_poses(&rotorcap()).len(), 1);
            assert!(learner.stable_poses(&rotorcap())[0].normal_estimated);
        }
    }

    #[test]
    fn a_pick_at_a_slot_frees_it() {
        let mut learner = Learner::new(LearnerConfig::default());
        rotorcap_cell(1, &mut learner);
        let mut cell = Cell::new(99);
        cell.next_id = 1000;
        let changes = learner.observe(&cell.event(
            "rotorcap",
            Action::Pick,
            slot_point(2, 1),
            lying(),
            false,
        ));
        let Some(ConstraintChange::Updated(c)) = changes.first() else {
            panic!("no update: {changes:?}")
        };
        let Geometry::Fixture(f) = &c.geometry else {
            panic!("not a fixture")
        };
        let free: Vec<_> = f
            .slots
            .iter()
            .filter(|s| !s.occupied)
            .map(|s| (s.n, s.m))
            .collect();
        assert_eq!(free, vec![(2, 1)]);
    }

    /// Events until the learner's constraint for the stream has the kind,
    /// without outliers.
    fn events_until(kind: ConstraintKind, seed: u64) -> Option<usize> {
        let mut cell = Cell::new(seed);
        let mut learner = Learner::new(LearnerConfig::default());
        let order = [(0, 0), (1, 0), (2, 0), (0, 1), (1, 1), (2, 1), (0, 2)];
        for (k, (n, m)) in order.into_iter().enumerate() {
            let at = match kind {
                ConstraintKind::Point => Point3::new(0.3, 0.1, 0.5),
                // Distinct positions spread over 0.45 m (golden-ratio steps).
                ConstraintKind::Belt => belt_point((0.3 + 0.618 * k as f64).fract() * 0.45),
                ConstraintKind::Table => {
                    Point3::new(cell.uniform(0.0, 0.8), cell.uniform(0.0, 0.6), 0.7)
                }
                ConstraintKind::Fixture => slot_point(n, m),
            };
            learner.observe(&cell.event("rotorcap", Action::Pick, at, lying(), true));
            if active(&learner).iter().any(|c| c.kind() == kind) {
                return Some(k + 1);
            }
        }
        None
    }

    #[test]
    fn kinds_come_right_after_2_3_4_and_5_events() {
        for seed in 0..20 {
            assert_eq!(events_until(ConstraintKind::Point, seed), Some(2));
            assert_eq!(events_until(ConstraintKind::Fixture, seed), Some(5));
            assert_eq!(
                events_until(ConstraintKind::Belt, seed),
                Some(3),
                "seed {seed}"
            );
        }
        // Four random positions on a table are a table unless three happen to
        // be within τ of a line; most seeds are.
        let at_four = (0..20)
            .filter(|s| events_until(ConstraintKind::Table, *s) == Some(4))
            .count();
        assert!(at_four >= 14, "{at_four} of 20");
    }

    #[test]
    fn fitting_recovers_a_belt_a_table_and_a_fixture() {
        let mut cell = Cell::new(7);
        let mut learner = Learner::new(LearnerConfig::default());
        let direction = Vector3::new(1.0, 0.4, 0.05).normalize();
        let start = Point3::new(-0.2, 0.3, 0.6);
        for _ in 0..40 {
            let t = cell.uniform(0.0, 0.9);
            learner.observe(&cell.event(
                "rotorcap",
                Action::Pick,
                start + direction * t,
                lying(),
                true,
            ));
        }
        let normal = Vector3::new(0.05, -0.03, 1.0).normalize();
        let (u, w) = plane_axes(&Unit::new_normalize(normal));
        let table_origin = Point3::new(2.0, 2.0, 0.4);
        for _ in 0..40 {
            let at = table_origin
                + u.into_inner() * cell.uniform(-0.4, 0.4)
                + w.into_inner() * cell.uniform(-0.3, 0.3);
            learner.observe(&cell.event("rotorcap", Action::Observe, at, lying(), true));
        }
        for k in 0..12 {
            learner.observe(&cell.event(
                "rotorcap",
                Action::Place,
                slot_point(k % 4, k / 4),
                lying(),
                false,
            ));
        }
        let active = active(&learner);
        assert_eq!(active.len(), 3, "{active:#?}");
        for c in active {
            match &c.geometry {
                Geometry::Belt(b) => {
                    assert!(b.direction.dot(&direction).acos() < 0.5f64.to_radians());
                    let d = start - b.point;
                    assert!((d - b.direction.into_inner() * d.dot(&b.direction)).norm() < 0.002);
                    assert!(b.t_max - b.t_min > 0.8);
                }
                Geometry::Table(t) => {
                    assert!(t.normal.dot(&normal).acos() < 0.5f64.to_radians());
                    assert!((table_origin - t.point).dot(&t.normal).abs() < 0.002);
                    assert_eq!(c.stable_pose, Some(StablePoseId(0)));
                }
                Geometry::Fixture(f) => {
                    assert!((f.span1 - Vector3::new(0.1, 0.0, 0.0)).norm() < 0.002);
                    assert!((f.span2 - Vector3::new(0.0, 0.1, 0.0)).norm() < 0.002);
                    assert_eq!((f.n_max, f.m_max), (3, 2));
                }
                Geometry::Point(_) => panic!("no point here"),
            }
            assert!(c.rms_residual < 0.005);
        }
    }

    #[test]
    fn outliers_do_not_flip_the_kind() {
        let mut cell = Cell::new(3);
        let mut learner = Learner::new(LearnerConfig::default());
        for k in 0..60 {
            let t = cell.uniform(0.0, 0.6);
            let (dx, dy, dz) = (
                cell.uniform(-0.3, 0.3),
                cell.uniform(-1.0, 1.0),
                cell.uniform(0.1, 0.3),
            );
            let far = Point3::new(3.0 + dx * 3.0, 3.0 + dy, dz * 3.0);
            let event = match k % 10 {
                // A dropped part 25 cm off the belt, within the join radius.
                3 => cell.event(
                    "rotorcap",
                    Action::Pick,
                    belt_point(t) + Vector3::new(dx, dz, -0.1),
                    lying(),
                    true,
                ),
                // A part far away.
                7 => cell.event("rotorcap", Action::Pick, far, lying(), true),
                // A mislabelled orientation on the belt.
                9 => cell.event(
                    "rotorcap",
                    Action::Pick,
                    belt_point(t),
                    UnitQuaternion::identity(),
                    true,
                ),
                _ => cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true),
            };
            learner.observe(&event);
            if k >= 6 {
                let active = active(&learner);
                assert_eq!(active.len(), 1, "event {k}: {active:#?}");
                assert_eq!(active[0].id.0, "rotorcap/belt-0", "event {k}");
                assert_eq!(active[0].stable_pose, Some(StablePoseId(0)));
                let Geometry::Belt(b) = &active[0].geometry else {
                    panic!("not a belt")
                };
                assert!(b.direction.x.abs() > 1.0f64.to_radians().cos());
            }
        }
    }

    #[test]
    fn a_snapshot_from_before_roles_reads_and_gets_them_back() {
        let mut learner = Learner::new(LearnerConfig::default());
        rotorcap_cell(3, &mut learner);
        let declared = learner
            .declare_with_role(
                rotorcap(),
                Geometry::Point(PointConstraint {
                    center: Point3::new(1.0, 1.0, 0.8),
                }),
                None,
                None,
                Role::Observed,
                Timestamp(0),
            )
            .unwrap();
        assert_eq!(declared.role, Role::Observed);
        let mut json: serde_json::Value = serde_json::to_value(&learner).unwrap();
        // The form written before roles: no `role` in any constraint.
        fn strip(v: &mut serde_json::Value) -> usize {
            match v {
                serde_json::Value::Object(m) => {
                    let here = usize::from(m.remove("role").is_some());
                    here + m.values_mut().map(strip).sum::<usize>()
                }
                serde_json::Value::Array(a) => a.iter_mut().map(strip).sum(),
                _ => 0,
            }
        }
        assert!(strip(&mut json) >= 5, "constraint, reported and declared");
        let mut old: Learner = serde_json::from_value(json).unwrap();
        assert!(old.constraints().all(|c| c.role == Role::Unspecified));
        old.restore_roles();
        let roles: Vec<_> = old
            .constraints()
            .filter(|c| !c.retired)
            .map(|c| (c.kind(), c.role))
            .collect();
        assert_eq!(
            roles,
            vec![
                (ConstraintKind::Belt, Role::Source),
                (ConstraintKind::Fixture, Role::Target),
                // A declared one had no role before roles existed.
                (ConstraintKind::Point, Role::Unspecified),
            ]
        );
    }

    #[test]
    fn a_snapshot_continued_gives_the_same_constraints() {
        let mut cell = Cell::new(11);
        let events: Vec<_> = (0..80)
            .map(|k| {
                let t = cell.uniform(0.0, 0.6);
                if k % 2 == 0 {
                    cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true)
                } else {
                    cell.event(
                        "rotorcap",
                        Action::Place,
                        slot_point(k % 3, (k / 3) % 4),
                        lying(),
                        false,
                    )
                }
            })
            .collect();
        let mut straight = Learner::new(LearnerConfig::default());
        let mut before = Learner::new(LearnerConfig::default());
        for (k, e) in events.iter().enumerate() {
            straight.observe(e);
            if k < 37 {
                before.observe(e);
            }
        }
        let json = serde_json::to_string(&before).unwrap();
        let mut restored: Learner = serde_json::from_str(&json).unwrap();
        assert_eq!(restored, before);
        assert_eq!(restored.last_event_id(), Some(EventId(37)));
        // The replayed tail may overlap the snapshot: applied ids are skipped.
        for e in &events[30..] {
            restored.observe(e);
        }
        assert_eq!(restored, straight);
        let a: Vec<_> = restored.constraints().collect();
        let b: Vec<_> = straight.constraints().collect();
        assert_eq!(a, b);
    }

    #[test]
    fn a_belt_moved_far_is_relearned_and_the_old_one_retired() {
        let mut cell = Cell::new(5);
        let mut learner = Learner::new(LearnerConfig::default());
        for _ in 0..30 {
            let t = cell.uniform(0.0, 0.6);
            learner.observe(&cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true));
        }
        let declared = learner
            .declare(
                rotorcap(),
                Geometry::Point(PointConstraint {
                    center: Point3::new(0.0, 0.0, 1.0),
                }),
                None,
                None,
                Timestamp(0),
            )
            .unwrap();
        let moved = Vector3::new(0.0, 1.5, 0.0);
        let mut retired_at = None;
        for k in 0..40 {
            let t = cell.uniform(0.0, 0.6);
            let changes = learner.observe(&cell.event(
                "rotorcap",
                Action::Pick,
                belt_point(t) + moved,
                lying(),
                true,
            ));
            if changes
                .iter()
                .any(|c| matches!(c, ConstraintChange::Retired(r) if r.id.0 == "rotorcap/belt-0"))
            {
                retired_at = Some(k + 1);
            }
            if k == 2 {
                assert!(active(&learner).iter().any(|c| c.id.0 == "rotorcap/belt-1"));
            }
        }
        assert_eq!(retired_at, Some(20));
        let ids: Vec<_> = active(&learner).iter().map(|c| c.id.0.clone()).collect();
        assert_eq!(
            ids,
            vec!["rotorcap/belt-1".to_owned(), declared.id.0.clone()]
        );
        let old = learner
            .constraint(&ConstraintId("rotorcap/belt-0".into()))
            .unwrap();
        assert!(old.retired);
        assert!(!old.contains(&(belt_point(0.3) + moved)));
        assert!(!learner.constraint(&declared.id).unwrap().retired);
    }

    #[test]
    fn emptying_a_large_fixture_by_picks_does_not_retire_the_belt() {
        let mut cell = Cell::new(12);
        let mut learner = Learner::new(LearnerConfig::default());
        for _ in 0..10 {
            let t = cell.uniform(0.0, 0.6);
            learner.observe(&cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true));
        }
        // 25 picks in a row from a 5 × 5 fixture: a newer pick constraint,
        // but of another kind.
        for k in 0..25 {
            let at = slot_point(k % 5, k / 5);
            learner.observe(&cell.event("rotorcap", Action::Pick, at, lying(), false));
        }
        let kinds: Vec<_> = active(&learner).iter().map(|c| c.kind()).collect();
        assert_eq!(kinds, vec![ConstraintKind::Belt, ConstraintKind::Fixture]);
        assert!(
            learner
                .constraints()
                .all(|c| !c.retired || c.kind() != ConstraintKind::Belt)
        );
    }

    #[test]
    fn a_belt_moved_near_stops_cropping_the_old_place() {
        let mut cell = Cell::new(6);
        let mut learner = Learner::new(LearnerConfig::default());
        for _ in 0..30 {
            let t = cell.uniform(0.0, 0.6);
            learner.observe(&cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true));
        }
        let moved = Vector3::new(0.0, 0.3, 0.0);
        for _ in 0..30 {
            let t = cell.uniform(0.0, 0.6);
            learner.observe(&cell.event(
                "rotorcap",
                Action::Pick,
                belt_point(t) + moved,
                lying(),
                true,
            ));
        }
        let active = active(&learner);
        assert!(
            active.iter().all(|c| !c.contains(&belt_point(0.3))),
            "{active:#?}"
        );
        assert!(active.iter().any(|c| c.kind() == ConstraintKind::Belt && c.contains(&(belt_point(0.3) + moved))));
    }

    #[test]
    fn several_stable_poses_make_an_unstructured_table() {
        let mut cell = Cell::new(8);
        let mut learner = Learner::new(LearnerConfig::default());
        for k in 0..30 {
            let at = Point3::new(cell.uniform(0.0, 0.5), cell.uniform(0.0, 0.4), 0.7);
            let base = if k % 2 == 0 {
                lying()
            } else {
                UnitQuaternion::identity()
            };
            learner.observe(&cell.event("rotorcap", Action::Pick, at, base, true));
        }
        let active = active(&learner);
        assert_eq!(active.len(), 1);
        assert_eq!(active[0].kind(), ConstraintKind::Table);
        assert_eq!(active[0].stable_pose, None);
        assert_eq!(learner.stable_poses(&rotorcap()).len(), 2);
        assert_eq!(
            learner.classify_stable_pose(&rotorcap(), &lying()),
            Some(StablePoseId(0))
        );
    }

    #[test]
    fn declare_and_epsilon_are_validated() {
        let mut learner = Learner::new(LearnerConfig::default());
        let err = learner
            .declare(
                rotorcap(),
                Geometry::Point(PointConstraint {
                    center: Point3::new(f64::INFINITY, 0.0, 0.0),
                }),
                None,
                None,
                Timestamp(0),
            )
            .unwrap_err();
        assert!(err.to_string().contains("center.x"), "{err}");
        let err = learner
            .declare(
                rotorcap(),
                Geometry::Point(PointConstraint {
                    center: Point3::origin(),
                }),
                Some(-1.0),
                None,
                Timestamp(0),
            )
            .unwrap_err();
        assert_eq!(err, LearnerError::InvalidEpsilon(-1.0));
        let err = learner
            .declare(
                rotorcap(),
                Geometry::Point(PointConstraint {
                    center: Point3::origin(),
                }),
                None,
                Some(StablePoseId(3)),
                Timestamp(0),
            )
            .unwrap_err();
        assert_eq!(err, LearnerError::UnknownStablePose(3, "rotorcap".into()));
        assert!(learner.set_epsilon(&rotorcap(), f64::NAN).is_err());
        let bad = LearnerConfig {
            join_factor: -1.0,
            ..LearnerConfig::default()
        };
        let err = Learner::try_new(bad).unwrap_err();
        assert!(err.to_string().contains("join_factor is -1"), "{err}");
        assert!(Learner::try_new(LearnerConfig::default()).is_ok());
        let c = learner
            .declare(
                rotorcap(),
                Geometry::Point(PointConstraint {
                    center: Point3::origin(),
                }),
                None,
                None,
                Timestamp(0),
            )
            .unwrap();
        assert_eq!(c.id.0, "rotorcap/declared-point-0");
        assert_eq!(c.origin, Origin::Declared);
        let changes = learner.set_epsilon(&rotorcap(), 0.05).unwrap();
        assert_eq!(changes.len(), 1);
        assert_eq!(learner.epsilon(&rotorcap()), 0.05);
        assert_eq!(active(&learner)[0].epsilon, 0.05);
        let forgotten = learner.forget(&rotorcap());
        assert!(matches!(&forgotten[..], [ConstraintChange::Retired(c)] if c.retired));
        assert_eq!(learner.constraints().count(), 0);
    }

    #[test]
    fn the_fill_order_is_learned_and_a_place_into_a_full_slot_empties_the_fixture() {
        let mut learner = Learner::new(LearnerConfig::default());
        let declared = learner
            .declare_with_role(
                rotorcap(),
                Geometry::Fixture(FixtureConstraint {
                    origin: slot_point(0, 0),
                    span1: Vector3::new(0.1, 0.0, 0.0),
                    span2: Vector3::new(0.0, 0.1, 0.0),
                    n_min: 0,
                    n_max: 1,
                    m_min: 0,
                    m_max: 1,
                    slots: Vec::new(),
                }),
                Some(0.05),
                None,
                Role::Target,
                Timestamp(0),
            )
            .unwrap();
        let fixture = |learner: &Learner| -> FixtureConstraint {
            match learner.constraint(&declared.id).map(|c| &c.geometry) {
                Some(Geometry::Fixture(f)) => f.clone(),
                _ => panic!("no declared fixture"),
            }
        };
        let mut cell = Cell::new(8);
        // Filled backwards: slot order is (0,0) (1,0) (0,1) (1,1).
        for (n, m) in [(1, 1), (0, 1), (1, 0), (0, 0)] {
            learner.observe(&cell.event(
                "rotorcap",
                Action::Place,
                slot_point(n, m),
                lying(),
                false,
            ));
        }
        let f = fixture(&learner);
        assert!(f.slots.iter().all(|s| s.occupied));
        assert_eq!(f.fill_order(), vec![3, 2, 1, 0]);
        // An observation of a full slot is no swap.
        learner.observe(&cell.event(
            "rotorcap",
            Action::Observe,
            slot_point(0, 1),
            lying(),
            false,
        ));
        assert!(fixture(&learner).slots.iter().all(|s| s.occupied));
        // A place into a full slot: the fixture was swapped for an empty one.
        learner.observe(&cell.event("rotorcap", Action::Place, slot_point(1, 1), lying(), false));
        let f = fixture(&learner);
        let occupied: Vec<_> = f.slots.iter().map(|s| s.occupied).collect();
        assert_eq!(occupied, vec![false, false, false, true]);
        // The refilled slot goes last; the next free one is the next of the
        // last fill.
        let order = f.fill_order();
        assert_eq!(order, vec![2, 1, 0, 3]);
        let next = order.iter().find(|&&i| !f.slots[i].occupied);
        assert_eq!(next, Some(&2));
    }

    #[test]
    fn declared_fixture_slots_fill_and_free_and_count_support() {
        let mut learner = Learner::new(LearnerConfig::default());
        let declared = learner
            .declare(
                rotorcap(),
                Geometry::Fixture(FixtureConstraint {
                    origin: slot_point(0, 0),
                    span1: Vector3::new(0.1, 0.0, 0.0),
                    span2: Vector3::new(0.0, 0.1, 0.0),
                    n_min: 0,
                    n_max: 1,
                    m_min: 0,
                    m_max: 1,
                    slots: Vec::new(),
                }),
                Some(0.05),
                None,
                Timestamp(0),
            )
            .unwrap();
        let mut cell = Cell::new(4);
        let occupied = |learner: &Learner| -> Vec<(i32, i32)> {
            let Some(Geometry::Fixture(f)) = learner.constraint(&declared.id).map(|c| &c.geometry)
            else {
                panic!("no declared fixture")
            };
            f.slots
                .iter()
                .filter(|s| s.occupied)
                .map(|s| (s.n, s.m))
                .collect()
        };
        let changes = learner.observe(&cell.event(
            "rotorcap",
            Action::Place,
            slot_point(1, 0),
            lying(),
            false,
        ));
        assert!(matches!(&changes[..], [ConstraintChange::Updated(c)] if c.id == declared.id));
        assert_eq!(occupied(&learner), vec![(1, 0)]);
        learner.observe(&cell.event("rotorcap", Action::Place, slot_point(0, 1), lying(), false));
        learner.observe(&cell.event("rotorcap", Action::Pick, slot_point(1, 0), lying(), false));
        assert_eq!(occupied(&learner), vec![(0, 1)]);
        let c = learner.constraint(&declared.id).unwrap();
        assert_eq!(c.support, 3);
        assert_eq!(c.epsilon, 0.05);
        learner.set_epsilon(&rotorcap(), 0.2).unwrap();
        assert_eq!(learner.constraint(&declared.id).unwrap().epsilon, 0.05);
    }

    fn learned_belt(seed: u64, direction: Vector3<f64>) -> (Learner, Constraint) {
        let mut cell = Cell::new(seed);
        let mut learner = Learner::new(LearnerConfig::default());
        let start = Point3::new(0.1, -0.2, 0.9);
        for _ in 0..12 {
            let t = cell.uniform(0.0, 0.8);
            learner.observe(&cell.event(
                "rotorcap",
                Action::Pick,
                start + direction * t,
                lying(),
                true,
            ));
        }
        let c = active(&learner)[0].clone();
        (learner, c)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        #[test]
        fn a_learned_belt_has_the_direction_and_its_members(
            seed in 0u64..1000,
            azimuth in 0.0..std::f64::consts::TAU,
            elevation in -0.3f64..0.3,
            t in 0.0f64..1.0,
            angle in 0.0..std::f64::consts::TAU,
            inside in 0.0f64..0.9,
            outside in 1.1f64..3.0,
        ) {
            let direction = Vector3::new(
                azimuth.cos() * elevation.cos(),
                azimuth.sin() * elevation.cos(),
                elevation.sin(),
            );
            let (_, c) = learned_belt(seed, direction);
            let Geometry::Belt(b) = &c.geometry else {
                return Err(TestCaseError::fail(format!("not a belt: {c:?}")));
            };
            prop_assert!(b.direction.dot(&direction).abs() > 2f64.to_radians().cos());
            // A point on the fitted segment, offset perpendicular by r.
            let along = b.point + b.direction.into_inner() * (b.t_min + t * (b.t_max - b.t_min));
            let (u, w) = plane_axes(&b.direction);
            let radial = u.into_inner() * angle.cos() + w.into_inner() * angle.sin();
            prop_assert!(c.contains(&(along + radial * inside * c.epsilon)));
            prop_assert!(!c.contains(&(along + radial * outside * c.epsilon)));
            // Beyond the grown extent along the line is outside too.
            let beyond = b.point + b.direction.into_inner() * (b.t_max + outside * c.epsilon);
            prop_assert!(!c.contains(&beyond));
        }

        #[test]
        fn a_learned_table_and_point_hold_positions_within_epsilon(
            seed in 0u64..1000,
            tilt in -0.1f64..0.1,
            x in 0.0f64..1.0,
            y in 0.0f64..1.0,
            inside in 0.0f64..0.9,
            outside in 1.1f64..3.0,
            azimuth in 0.0..std::f64::consts::TAU,
        ) {
            let mut cell = Cell::new(seed);
            let mut learner = Learner::new(LearnerConfig::default());
            let normal = Unit::new_normalize(Vector3::new(tilt, -0.5 * tilt, 1.0));
            let (u, w) = plane_axes(&normal);
            let corner = Point3::new(0.0, 0.0, 0.7);
            for _ in 0..30 {
                let at = corner + u.into_inner() * cell.uniform(0.0, 0.5) + w.into_inner() * cell.uniform(0.0, 0.4);
                learner.observe(&cell.event("rotorcap", Action::Pick, at, lying(), true));
            }
            let center = Point3::new(2.0, 2.0, 0.5);
            for _ in 0..5 {
                learner.observe(&cell.event("rotorcap", Action::Place, center, lying(), true));
            }
            let active = active(&learner);
            prop_assert_eq!(active.len(), 2);
            let Geometry::Table(t) = &active[0].geometry else {
                return Err(TestCaseError::fail(format!("not a table: {:?}", active[0])));
            };
            let c = active[0];
            // 30 positions with σ = 2 mm: the normal's standard error is
            // about 0.2°, so 2° is far out in the tail.
            prop_assert!(t.normal.dot(&normal) > 2f64.to_radians().cos(), "{:?}", c);
            let on = t.point
                + t.axis_u.into_inner() * (t.u_min + x * (t.u_max - t.u_min))
                + t.axis_w.into_inner() * (t.w_min + y * (t.w_max - t.w_min));
            prop_assert!(c.contains(&(on + t.normal.into_inner() * inside * c.epsilon)));
            prop_assert!(!c.contains(&(on + t.normal.into_inner() * outside * c.epsilon)));
            let p = active[1];
            let Geometry::Point(pc) = &p.geometry else {
                return Err(TestCaseError::fail(format!("not a point: {p:?}")));
            };
            // Five positions: about 0.9 mm standard error per axis.
            prop_assert!((pc.center - center).norm() < 0.006);
            let d = Vector3::new(azimuth.cos(), azimuth.sin(), 0.3).normalize();
            prop_assert!(p.contains(&(pc.center + d * inside * p.epsilon)));
            prop_assert!(!p.contains(&(pc.center + d * outside * p.epsilon)));
        }

        #[test]
        fn a_learned_fixture_holds_its_nodes_and_not_between_ranges(
            seed in 0u64..1000,
            yaw in -0.7f64..0.7,
            pitch in 0.06f64..0.15,
            r in 0.0f64..0.9,
        ) {
            let rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
            let s1 = rotation * Vector3::new(pitch, 0.0, 0.0);
            let s2 = rotation * Vector3::new(0.0, pitch, 0.0);
            let origin = Point3::new(1.0, 0.5, 0.7);
            let mut cell = Cell::new(seed);
            let mut learner = Learner::new(LearnerConfig::default());
            for k in 0..12 {
                let at = origin + s1 * f64::from(k % 3) + s2 * f64::from(k / 3);
                learner.observe(&cell.event("rotorcap", Action::Place, at, lying(), false));
            }
            let active = active(&learner);
            prop_assert_eq!(active.len(), 1);
            let c = active[0];
            let Geometry::Fixture(f) = &c.geometry else {
                return Err(TestCaseError::fail(format!("not a fixture: {c:?}")));
            };
            prop_assert_eq!(f.slots.len(), 12);
            let spans_ok = |a: &Vector3<f64>, b: &Vector3<f64>| (a - b).norm() < 0.005 || (a + b).norm() < 0.005;
            prop_assert!((spans_ok(&f.span1, &s1) && spans_ok(&f.span2, &s2)) || (spans_ok(&f.span1, &s2) && spans_ok(&f.span2, &s1)));
            for slot in &f.slots {
                let node = f.node(slot.n, slot.m);
                prop_assert!(c.contains(&(node + Vector3::z() * r * c.epsilon)));
                prop_assert!(!c.contains(&(node + Vector3::z() * (1.0 + r) * c.epsilon * 1.05)));
            }
        }
    }
}
