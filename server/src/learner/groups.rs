//! Groups and their membership: events of one object type and action
//! grouped by distance, with the last [`MAX_MEMBERS`] members of each.

use std::collections::VecDeque;

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use super::learned::Learned;
use super::{ConstraintChange, EventContext, TypeState};
use crate::constraints::fit::{MAX_MEMBERS, SelectionTolerances};
use crate::events::{Action, Timestamp};
use crate::stable_pose::StablePoseId;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct Member {
    pub(super) position: Point3<f64>,
    pub(super) stable_pose: StablePoseId,
    pub(super) time: Timestamp,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct Group {
    pub(super) action: Action,
    pub(super) last_joined_seq: u64,
    /// Members ever joined (merged ones not counted).
    pub(super) joins: u64,
    /// The last [`MAX_MEMBERS`] members, oldest first.
    pub(super) members: VecDeque<Member>,
    pub(super) learned: Option<Learned>,
}

/// Copies the members' positions into a stack array for the fits.
pub(super) fn positions(members: &VecDeque<Member>) -> ([Point3<f64>; MAX_MEMBERS], usize) {
    let mut out = [Point3::origin(); MAX_MEMBERS];
    for (slot, m) in out.iter_mut().zip(members) {
        *slot = m.position;
    }
    (out, members.len().min(MAX_MEMBERS))
}

impl TypeState {
    /// Step 1 of [`Learner::observe`]: puts the event's member into the
    /// group of its action whose constraint it supports (the nearest, if
    /// several), else into the nearest group within the join radius (merging
    /// on the way the groups near it that are no constraint yet), else into
    /// a new group.
    pub(super) fn place(
        &mut self,
        member: Member,
        ctx: &EventContext<'_>,
        changes: &mut Vec<ConstraintChange>,
    ) {
        match self.group_for(&member.position, ctx) {
            None => {
                let mut members = VecDeque::with_capacity(MAX_MEMBERS);
                members.push_back(member);
                self.groups.push(Group {
                    action: ctx.action,
                    last_joined_seq: ctx.seq,
                    joins: 1,
                    members,
                    learned: None,
                });
            }
            Some(i) => {
                self.join(i, member, ctx, changes);
                self.absorb(i, &ctx.tol, ctx.join, ctx.seq);
            }
        }
    }

    /// The group an event at `position` joins, if any (see [`TypeState::place`]).
    fn group_for(&mut self, position: &Point3<f64>, ctx: &EventContext<'_>) -> Option<usize> {
        let (action, tol, join) = (ctx.action, &ctx.tol, ctx.join);
        let mut nearest: Option<(usize, f64)> = None;
        let mut supported: Option<(usize, f64)> = None;
        for (i, g) in self.groups.iter().enumerate() {
            if g.action != action {
                continue;
            }
            let d = match &g.learned {
                Some(l) => {
                    let d = l.bounded_distance(position);
                    if l.is_inlier(position, tol, join)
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
            nearest = Some((self.merge_near(i, action, position, join), 0.0));
        }
        nearest.map(|(i, _)| i)
    }

    /// Merges the groups of `action` that are not constraints and are within
    /// `join` of `p` into one: the nearest constraint group within reach, else
    /// group `nearest`. Returns the merged group's index.
    fn merge_near(&mut self, nearest: usize, action: Action, p: &Point3<f64>, join: f64) -> usize {
        let near = |g: &Group| {
            g.action == action
                && match &g.learned {
                    Some(l) => l.bounded_distance(p) < join,
                    None => g.members.iter().any(|m| (m.position - p).norm() < join),
                }
        };
        let unmodelled = self
            .groups
            .iter()
            .filter(|g| g.learned.is_none() && near(g))
            .count();
        let modelled = self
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
        let needs_merge = if self.groups[target].learned.is_some() {
            unmodelled >= 1
        } else {
            unmodelled >= 2
        };
        if !needs_merge {
            return target;
        }
        let mut j = self.groups.len();
        while j > 0 {
            j -= 1;
            if j == target || self.groups[j].learned.is_some() || !near(&self.groups[j]) {
                continue;
            }
            let other = self.groups.remove(j);
            if j < target {
                target -= 1;
            }
            let group = &mut self.groups[target];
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
    fn absorb(&mut self, i: usize, tol: &SelectionTolerances, join: f64, seq: u64) {
        let action = self.groups[i].action;
        let mut i = i;
        let mut j = self.groups.len();
        while j > 0 {
            j -= 1;
            let Some(l) = &self.groups[i].learned else {
                return;
            };
            let other = &self.groups[j];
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
            let other = self.groups.remove(j);
            if j < i {
                i -= 1;
            }
            let group = &mut self.groups[i];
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
}
