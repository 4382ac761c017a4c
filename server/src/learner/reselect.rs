//! Joining a group, and the reselection of its kind: an event that supports
//! the group's constraint updates it in O(1), any other re-runs the model
//! selection of [`fit`], and a new kind or place replaces the constraint
//! only past the hysteresis.

use nalgebra::Point3;

use super::groups::{Group, Member, positions};
use super::learned::learn;
use super::slots::{SlotEvent, set_slot};
use super::{ConstraintChange, EventContext, TypeState};
use crate::constraints::fit::{self, MAX_MEMBERS, Model, Selection, SelectionTolerances};

impl TypeState {
    /// Adds `member` to group `i`: supports its constraint, or re-runs the
    /// selection and, past the hysteresis, replaces the constraint.
    pub(super) fn join(
        &mut self,
        i: usize,
        member: Member,
        ctx: &EventContext<'_>,
        changes: &mut Vec<ConstraintChange>,
    ) {
        let group = &mut self.groups[i];
        group.last_joined_seq = ctx.seq;
        group.joins += 1;
        if group.members.len() == MAX_MEMBERS {
            group.members.pop_front();
        }
        let inlier = group
            .learned
            .as_ref()
            .is_some_and(|l| l.is_inlier(&member.position, &ctx.tol, ctx.join));
        group.members.push_back(member);
        let (points, len) = positions(&group.members);
        let points = &points[..len];
        let candidate = if inlier {
            group.support_last(ctx.seq);
            group.more_specific(points, &ctx.tol)
        } else {
            group.reselect(points, &ctx.tol)
        };
        let Some(selection) = candidate else {
            return;
        };
        if group.keeps_its_constraint(&selection, points, &ctx.tol) {
            return;
        }
        self.replace(i, selection, ctx, changes);
    }
}

impl Group {
    /// The newest member supports the constraint: O(1) statistics, and the
    /// members at the fixture's new slots, if it grew, fill them.
    fn support_last(&mut self, seq: u64) {
        let (Some(l), Some(last)) = (&mut self.learned, self.members.back()) else {
            return;
        };
        let old = l.nodes;
        l.support(last, seq);
        if l.nodes != old {
            // New slots: the members already at them (which did not fit
            // the lattice closely enough to extend it then) fill them.
            for m in &self.members {
                if let Some(((n, mm), _)) = l.slot_of(&m.position)
                    && !old.contains(n, mm)
                {
                    let event = SlotEvent::replayed(self.action, m.time);
                    set_slot(&mut l.constraint, &m.position, event);
                }
            }
        }
    }

    /// After a supporting event: a more specific kind, if the members now
    /// make one.
    ///
    /// A belt or table may turn out to be a fixture filling up (tried at
    /// every event, it is cheap), or to have become more specific (a moved
    /// belt first makes a table across old and new place): a full selection
    /// every [`MAX_MEMBERS`]-th supporting event.
    fn more_specific(
        &self,
        points: &[Point3<f64>],
        tol: &SelectionTolerances,
    ) -> Option<Selection> {
        let l = self.learned.as_ref()?;
        let len = points.len();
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
            fit::select(points, tol).filter(|s| s.model.kind() < l.model.kind())
        } else if may_be_fixture {
            fit::admissible_fixture(points, tol)
                .filter(|f| f.count() + fit::prefer_more_inliers(len) > current)
        } else {
            None
        }
    }

    /// After an event that does not support the constraint (or joins a
    /// group that has none): the selection over the members.
    fn reselect(&self, points: &[Point3<f64>], tol: &SelectionTolerances) -> Option<Selection> {
        if self.learned.is_none()
            && self.members.len() == MAX_MEMBERS
            && !self.joins.is_multiple_of(4)
        {
            // A full member list that is still no constraint is mostly
            // scattered outliers: re-select at every fourth member only.
            return None;
        }
        fit::select(points, tol)
    }

    /// Hysteresis: a constraint gives way to a less specific kind, or to the
    /// same kind elsewhere, only when it no longer explains the members:
    /// ⌈f·|M|⌉ of them while the member list fills, half of a full list (a
    /// few outliers among the last 12 must not unmake an established belt).
    fn keeps_its_constraint(
        &self,
        selection: &Selection,
        points: &[Point3<f64>],
        tol: &SelectionTolerances,
    ) -> bool {
        let Some(l) = &self.learned else {
            return false;
        };
        if selection.model.kind() < l.model.kind() {
            return false;
        }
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
        explained >= keep
    }
}

impl TypeState {
    /// Group `i` takes the constraint of `selection`: the same kind
    /// elsewhere keeps its id (the constraint moved), a new kind gets a new
    /// id and retires the old one.
    fn replace(
        &mut self,
        i: usize,
        selection: Selection,
        ctx: &EventContext<'_>,
        changes: &mut Vec<ConstraintChange>,
    ) {
        let group = &mut self.groups[i];
        match &group.learned {
            None => {}
            Some(l) if l.model.kind() == selection.model.kind() => {
                // Same kind elsewhere: the constraint moved; relearn it from
                // the members under the same id.
                let id = l.constraint.id.clone();
                let first_seen = l.constraint.first_seen;
                let mut learned = learn(selection, &group.members, id, ctx);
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
        let id = self.next_learned_id(ctx.object_type, kind);
        let group = &mut self.groups[i];
        let learned = learn(selection, &group.members, id, ctx);
        changes.push(ConstraintChange::Created(learned.constraint.clone()));
        group.learned = Some(learned);
    }
}
