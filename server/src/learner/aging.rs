//! Aging and retirement: a learned constraint superseded by a newer one of
//! the same kind, or never confirmed, is retired after a while without
//! support; a group that never becomes a constraint is dropped.

use super::{ConstraintChange, LearnerConfig, MAX_RETIRED, TypeState};
use crate::constraints::fit;
use crate::events::Action;

impl TypeState {
    /// Step 3 of [`Learner::observe`](super::Learner::observe): ages and
    /// prunes the groups of `action`, reporting the retired constraints.
    pub(super) fn age(
        &mut self,
        action: Action,
        seq: u64,
        config: &LearnerConfig,
        changes: &mut Vec<ConstraintChange>,
    ) {
        let mut k = 0;
        while k < self.groups.len() {
            let g = &self.groups[k];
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
                            && self.groups.iter().any(|h| {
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
                let g = self.groups.remove(k);
                if let Some(l) = g.learned {
                    let mut c = l.constraint;
                    c.retired = true;
                    changes.push(ConstraintChange::Retired(c.clone()));
                    if self.retired.len() == MAX_RETIRED {
                        self.retired.remove(0);
                    }
                    self.retired.push(c);
                }
            } else {
                k += 1;
            }
        }
    }
}
