//! Poses that failed (paper IV: "false-positives are blacklisted in order to
//! avoid repeated detections of the same false positive"). Each entry drops
//! detections within its radius until it expires; entries persist in the
//! store.

use std::sync::{Arc, Mutex};

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::events::{ObjectType, Timestamp};
use crate::store::{Store, StoreError};

const KEY: &str = "blacklist";
/// The most live entries kept; the oldest go first.
pub const MAX_ENTRIES: usize = 10_000;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BlacklistEntry {
    pub object_type: ObjectType,
    pub position: Point3<f64>,
    /// Metres.
    pub radius: f64,
    pub expires: Timestamp,
}

pub struct Blacklist {
    store: Arc<dyn Store>,
    entries: Mutex<Vec<BlacklistEntry>>,
}

impl Blacklist {
    pub fn open(store: Arc<dyn Store>) -> Result<Self, StoreError> {
        let entries = match store.get_blob(KEY)? {
            Some(bytes) => serde_json::from_slice(&bytes).unwrap_or_else(|e| {
                tracing::warn!(error = %e, "blacklist unreadable; starting empty");
                Vec::new()
            }),
            None => Vec::new(),
        };
        Ok(Self {
            store,
            entries: Mutex::new(entries),
        })
    }

    fn persist(&self, entries: &[BlacklistEntry]) -> Result<(), StoreError> {
        let bytes = serde_json::to_vec(entries).map_err(|e| StoreError::Io(e.to_string()))?;
        self.store.put_blob(KEY, Some(&bytes))
    }

    /// Adds an entry durably; expired entries are dropped on the way.
    pub fn add(&self, entry: BlacklistEntry, now: Timestamp) -> Result<(), StoreError> {
        let mut entries = self.entries.lock().map_err(|_| StoreError::Closed)?;
        let mut next: Vec<BlacklistEntry> = entries
            .iter()
            .filter(|e| e.expires > now)
            .cloned()
            .collect();
        next.push(entry);
        if next.len() > MAX_ENTRIES {
            let excess = next.len() - MAX_ENTRIES;
            next.drain(..excess);
        }
        self.persist(&next)?;
        *entries = next;
        Ok(())
    }

    /// True when `position` falls in a live entry of `object_type`.
    #[must_use]
    pub fn contains(
        &self,
        object_type: &ObjectType,
        position: &Point3<f64>,
        now: Timestamp,
    ) -> bool {
        self.entries.lock().is_ok_and(|entries| {
            entries.iter().any(|e| {
                e.expires > now
                    && &e.object_type == object_type
                    && (e.position - position).norm() < e.radius
            })
        })
    }

    /// Drops an object type's entries (ForgetObject).
    pub fn forget(&self, object_type: &ObjectType) -> Result<(), StoreError> {
        let mut entries = self.entries.lock().map_err(|_| StoreError::Closed)?;
        let next: Vec<BlacklistEntry> = entries
            .iter()
            .filter(|e| &e.object_type != object_type)
            .cloned()
            .collect();
        self.persist(&next)?;
        *entries = next;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::SledStore;

    #[test]
    fn entries_match_by_type_radius_and_expiry_and_persist() {
        let dir = tempfile::tempdir().unwrap();
        let cap = ObjectType::try_new("cap").unwrap();
        {
            let store: Arc<dyn Store> = Arc::new(SledStore::open(dir.path()).unwrap());
            let b = Blacklist::open(store).unwrap();
            let entry = BlacklistEntry {
                object_type: cap.clone(),
                position: Point3::new(1.0, 0.0, 0.0),
                radius: 0.02,
                expires: Timestamp(100),
            };
            b.add(entry, Timestamp(0)).unwrap();
        }
        let store: Arc<dyn Store> = Arc::new(SledStore::open(dir.path()).unwrap());
        let b = Blacklist::open(store).unwrap();
        assert!(b.contains(&cap, &Point3::new(1.01, 0.0, 0.0), Timestamp(50)));
        assert!(
            !b.contains(&cap, &Point3::new(1.03, 0.0, 0.0), Timestamp(50)),
            "outside the radius"
        );
        assert!(
            !b.contains(&cap, &Point3::new(1.0, 0.0, 0.0), Timestamp(100)),
            "expired"
        );
        let other = ObjectType::try_new("gear").unwrap();
        assert!(
            !b.contains(&other, &Point3::new(1.0, 0.0, 0.0), Timestamp(50)),
            "another type"
        );
        b.forget(&cap).unwrap();
        assert!(!b.contains(&cap, &Point3::new(1.0, 0.0, 0.0), Timestamp(50)));
    }
}
