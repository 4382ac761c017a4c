//! The learner's snapshot in the store: its serialised form, its version,
//! and the restart that loads it and replays only the events after it.

use serde::{Deserialize, Serialize};

use super::{Learner, LearnerConfig};
use crate::constraints::Role;
use crate::events::EventId;
use crate::store::{Store, StoreError};

const SNAPSHOT_KEY: &str = "learner/snapshot";
/// Bumped when the learner's serialised form changes; an older snapshot is
/// then ignored and the learner rebuilt from the events.
const SNAPSHOT_VERSION: u32 = 1;

#[derive(Serialize)]
struct SnapshotRef<'a> {
    version: u32,
    learner: &'a Learner,
}

#[derive(Deserialize)]
struct SnapshotOwned {
    version: u32,
    learner: Learner,
}

/// Serialises the learner into the store.
pub fn write_snapshot(store: &dyn Store, learner: &Learner) -> Result<(), StoreError> {
    let bytes = serde_json::to_vec(&SnapshotRef {
        version: SNAPSHOT_VERSION,
        learner,
    })
    .map_err(|e| StoreError::Io(format!("cannot serialise the learner: {e}")))?;
    store.put_blob(SNAPSHOT_KEY, Some(&bytes))?;
    Ok(())
}

/// The learner of the store's snapshot (a new one when there is none, or it
/// does not match), with the events after it replayed; also how many were
/// replayed and the snapshot's last event id.
pub fn load_learner(
    store: &dyn Store,
    config: &LearnerConfig,
) -> Result<(Learner, u64, Option<EventId>), StoreError> {
    let mut learner = match store.get_blob(SNAPSHOT_KEY)? {
        Some(bytes) => match serde_json::from_slice::<SnapshotOwned>(&bytes) {
            Ok(s)
                if s.version == SNAPSHOT_VERSION
                    && s.learner.last_event_id() <= store.last_event_id() =>
            {
                // Version 1 gained constraint roles with a default; a
                // snapshot written before them gets them back here.
                let mut learner = s.learner;
                learner.restore_roles();
                learner
            }
            Ok(s) => {
                tracing::warn!(
                    version = s.version,
                    "learner snapshot does not match; rebuilding from events"
                );
                Learner::new(config.clone())
            }
            Err(e) => {
                tracing::warn!(error = %e, "learner snapshot unreadable; rebuilding from events");
                Learner::new(config.clone())
            }
        },
        None => Learner::new(config.clone()),
    };
    let from = learner.last_event_id();
    let replayed = store.for_each_after(from, &mut |e| {
        learner.observe(&e);
    })?;
    Ok((learner, replayed, from))
}

impl Learner {
    /// Gives the learned constraints of a snapshot written before roles
    /// their role, from their group's action (the snapshot's version did not
    /// change: a missing role reads as [`Role::Unspecified`]). Retired
    /// constraints of such a snapshot keep no role; declared ones had none.
    pub fn restore_roles(&mut self) {
        for state in self.types.values_mut() {
            for g in &mut state.groups {
                if let Some(l) = &mut g.learned {
                    let role = Role::of_action(g.action);
                    l.constraint.role = role;
                    l.reported.role = role;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A snapshot written by the learner as it was before `learner.rs` became
    /// this folder: three object types with a belt, a fixture, a belt
    /// relearned at a new place (the old one retired), an ε set and a
    /// declared point.
    const GOLDEN_V1: &str = include_str!("testdata/snapshot-v1.json");

    #[test]
    fn a_version_1_snapshot_reads_and_writes_back_the_same() {
        let owned: SnapshotOwned = serde_json::from_str(GOLDEN_V1).unwrap();
        assert_eq!(owned.version, SNAPSHOT_VERSION);
        let learner = owned.learner;
        assert_eq!(learner.object_type_count(), 3);
        let ids: Vec<_> = learner.constraints().map(|c| c.id.0.as_str()).collect();
        assert_eq!(
            ids,
            [
                "gear/belt-1",
                "gear/declared-point-0",
                "gear/belt-0",
                "plate/belt-0",
                "rotorcap/belt-0",
                "rotorcap/fixture-0",
            ]
        );
        let written = serde_json::to_value(SnapshotRef {
            version: SNAPSHOT_VERSION,
            learner: &learner,
        })
        .unwrap();
        let golden: serde_json::Value = serde_json::from_str(GOLDEN_V1).unwrap();
        assert_eq!(written, golden);
    }
}
