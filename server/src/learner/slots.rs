//! Fixture slots: which are occupied, filled and freed by the events at
//! them, and the swapped-fixture rule.

use nalgebra::Point3;

use super::{ConstraintChange, TypeState};
use crate::constraints::fit;
use crate::constraints::{Constraint, Geometry};
use crate::events::{Action, Timestamp};

impl TypeState {
    /// Step 2 of [`Learner::observe`](super::Learner::observe): an event at a
    /// slot of any fixture of the type fills it (a pick frees it; a place
    /// into a full slot is a swapped fixture, see [`set_slot`]). A declared
    /// fixture's change is reported here; a learned one's with the other
    /// moves.
    pub(super) fn mark_slots(
        &mut self,
        position: &Point3<f64>,
        action: Action,
        time: Timestamp,
        changes: &mut Vec<ConstraintChange>,
    ) {
        let slot_event = SlotEvent {
            swap_rule: action == Action::Place,
            ..SlotEvent::replayed(action, time)
        };
        for g in &mut self.groups {
            if let Some(l) = &mut g.learned {
                set_slot(&mut l.constraint, position, slot_event);
            }
        }
        for d in &mut self.declared {
            if set_slot(&mut d.constraint, position, slot_event) {
                changes.push(ConstraintChange::Updated(d.constraint.clone()));
            }
        }
    }
}

/// What an event does to the fixture slot it is at.
#[derive(Clone, Copy, Debug)]
pub(super) struct SlotEvent {
    /// A place, an observation or a teleoperated pose fill it; a pick frees it.
    occupied: bool,
    /// A place: when it filled the slot.
    filled_at: Option<Timestamp>,
    /// Apply the swapped-fixture rule (a new place, not a replayed member).
    swap_rule: bool,
}

impl SlotEvent {
    pub(super) fn replayed(action: Action, time: Timestamp) -> Self {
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
pub(super) fn set_slot(constraint: &mut Constraint, p: &Point3<f64>, event: SlotEvent) -> bool {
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
