//! A group's learned constraint: its model, the sufficient statistics it is
//! refitted from in O(1) per supporting event (eqs. 1–4), its extent, and
//! the public [`Constraint`] rebuilt from them.

use std::collections::VecDeque;

use nalgebra::{Point3, Unit, Vector3};
use serde::{Deserialize, Serialize};

use super::extent::{Extent, NodeRange};
use super::groups::Member;
use super::{EventContext, STRUCTURED_FRACTION};
use crate::constraints::fit::{
    LatticeMoments, Model, PositionMoments, Selection, SelectionTolerances,
};
use crate::constraints::{
    BeltConstraint, Constraint, ConstraintId, FixtureConstraint, FixtureSlot, Geometry,
    PointConstraint, Provenance, Role, TableConstraint,
};
use crate::events::Action;
use crate::stable_pose::StablePoseId;

/// A group's constraint and its statistics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct Learned {
    pub(super) model: Model,
    /// The fixed point whose projection onto the line or plane is the
    /// geometry's `point`, so extents stay put as the fit refines.
    pub(super) anchor: Point3<f64>,
    pub(super) moments: PositionMoments,
    pub(super) lattice_moments: Option<LatticeMoments>,
    pub(super) lattice_residual_sq: f64,
    /// Extent of a belt or table.
    #[serde(flatten)]
    pub(super) extent: Extent,
    /// Index range of a fixture.
    #[serde(flatten)]
    pub(super) nodes: NodeRange,
    /// Support per stable pose id.
    pub(super) pose_counts: Vec<u64>,
    pub(super) since_seq: u64,
    pub(super) last_support_seq: u64,
    pub(super) constraint: Constraint,
    /// The geometry last reported in a change.
    pub(super) reported: Constraint,
}

/// In-plane axes of a table: u is world x projected onto the plane (world y
/// when the normal is near x), w = n × u.
pub(super) fn plane_axes(normal: &Unit<Vector3<f64>>) -> (Unit<Vector3<f64>>, Unit<Vector3<f64>>) {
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
    pub(super) fn bounded_distance(&self, p: &Point3<f64>) -> f64 {
        match &self.model {
            Model::Point { center } => (p - center).norm(),
            Model::Line { .. } | Model::Plane { .. } => {
                let c = self.coords(p);
                let residual = self.model.residual(p);
                let [du, dw] = self.extent.outside(c);
                (residual * residual + du * du + dw * dw).sqrt()
            }
            Model::Lattice(l) => match l.nearest(p) {
                Some(((n, m), _)) => {
                    let (n, m) = self.nodes.clamp(n, m);
                    (p - (l.origin + l.span1 * f64::from(n) + l.span2 * f64::from(m))).norm()
                }
                None => f64::INFINITY,
            },
        }
    }

    /// The fixture node nearest `p` and the distance to it.
    pub(super) fn slot_of(&self, p: &Point3<f64>) -> Option<((i32, i32), f64)> {
        match &self.model {
            Model::Lattice(l) => l.nearest(p),
            _ => None,
        }
    }

    /// Supports the constraint: within its kind's tolerance of the model and
    /// within the join radius of its bounded extent; a fixture grows by at
    /// most one row or column at a time, within 2τ_g of the new node.
    pub(super) fn is_inlier(&self, p: &Point3<f64>, tol: &SelectionTolerances, join: f64) -> bool {
        if let Model::Lattice(l) = &self.model {
            let Some(((n, m), r)) = l.nearest(p) else {
                return false;
            };
            let inside = self.nodes.contains(n, m);
            // A new row or column is an extrapolation of the fitted spans:
            // twice the tolerance there, until the refit includes it.
            let tolerance = if inside {
                tol.lattice
            } else {
                2.0 * tol.lattice
            };
            return r <= tolerance && self.nodes.reaches(n, m);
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
                t_min: self.extent.lo[0],
                t_max: self.extent.hi[0],
            }),
            Model::Plane { normal, .. } => {
                let (axis_u, axis_w) = plane_axes(normal);
                Geometry::Table(TableConstraint {
                    point: origin,
                    normal: *normal,
                    axis_u,
                    axis_w,
                    u_min: self.extent.lo[0],
                    u_max: self.extent.hi[0],
                    w_min: self.extent.lo[1],
                    w_max: self.extent.hi[1],
                })
            }
            Model::Lattice(l) => {
                let range = self.nodes.bounds();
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
                    n_min: range.0,
                    n_max: range.1,
                    m_min: range.2,
                    m_max: range.3,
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
    pub(super) fn support(&mut self, member: &Member, seq: u64) {
        let p = &member.position;
        self.moments.add(p);
        if let Model::Lattice(l) = &self.model
            && let Some(((n, m), r)) = l.nearest(p)
        {
            if let Some(lm) = &mut self.lattice_moments {
                lm.add(n, m, p);
            }
            self.lattice_residual_sq += r * r;
            self.nodes.include(n, m);
        }
        self.add_pose(member.stable_pose);
        self.refit();
        self.extent.include(self.coords(p));
        self.last_support_seq = seq;
        self.constraint.support += 1;
        self.constraint.last_seen = self.constraint.last_seen.max(member.time);
        self.constraint.first_seen = self.constraint.first_seen.min(member.time);
        self.sync();
    }
}

/// Builds a group's constraint from a selection over its members.
pub(super) fn learn(
    selection: Selection,
    members: &VecDeque<Member>,
    id: ConstraintId,
    ctx: &EventContext<'_>,
) -> Learned {
    let EventContext {
        object_type,
        epsilon,
        action,
        seq,
        ..
    } = *ctx;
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
    let (lattice_moments, lattice_residual_sq, nodes) =
        lattice_statistics(&selection, inliers(), anchor);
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
        origin: Provenance::Learned,
        rms_residual: 0.0,
        retired: false,
        role: Role::of_action(action),
    };
    let mut learned = Learned {
        model: selection.model,
        anchor,
        moments: PositionMoments::new(anchor),
        lattice_moments,
        lattice_residual_sq,
        extent: Extent {
            lo: [0.0; 2],
            hi: [0.0; 2],
        },
        nodes,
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
    let mut extent = Extent::EMPTY;
    for (_, m) in inliers() {
        extent.include(learned.coords(&m.position));
    }
    learned.extent = extent;
    learned.refit();
    learned.sync();
    learned.set_member_slots(members, action);
    learned.reported = learned.constraint.clone();
    learned
}

/// A fixture selection's lattice moments, residual sum and node range over
/// its inliers; none, 0 and [`NodeRange::NONE`] for other kinds.
fn lattice_statistics<'m>(
    selection: &Selection,
    inliers: impl Iterator<Item = (usize, &'m Member)>,
    anchor: Point3<f64>,
) -> (Option<LatticeMoments>, f64, NodeRange) {
    let (Model::Lattice(l), Some(indices)) = (&selection.model, &selection.indices) else {
        return (None, 0.0, NodeRange::NONE);
    };
    let mut lm = LatticeMoments::new(anchor);
    let mut residual_sq = 0.0;
    let mut nodes = NodeRange::EMPTY;
    for (i, m) in inliers {
        let (n, mm) = indices[i];
        lm.add(n, mm, &m.position);
        let r = l.nearest(&m.position).map_or(0.0, |(_, r)| r);
        residual_sq += r * r;
        nodes.include(n, mm);
    }
    (Some(lm), residual_sq, nodes)
}

impl Learned {
    /// A new fixture: the group's own members, oldest first, set the slots
    /// they are at (within ε).
    fn set_member_slots(&mut self, members: &VecDeque<Member>, action: Action) {
        let epsilon = self.constraint.epsilon;
        let (Model::Lattice(l), Geometry::Fixture(f)) =
            (&self.model, &mut self.constraint.geometry)
        else {
            return;
        };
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
}
