//! Durable storage: the event log, a few named blobs (the learner's
//! snapshot, prepared models, declared settings) and the blacklist, one key
//! per entry.
//!
//! The domain talks to the narrow [`Store`] trait; [`SledStore`] is the one
//! engine today. Writes reach it only through the [`writer`]'s group commit.

mod codec;
mod sled_store;
mod wal;
pub mod writer;

pub use sled_store::{DEFAULT_CACHE_MB, MAX_CACHE_MB, SCHEMA_VERSION, SledStore};

use crate::events::{EventId, ObjectType, PoseEvent, StoredEvent, Timestamp};

/// Why the store failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error(
        "the store at {path} could not be opened: {reason}. If the service was stopped abruptly, \
         restart it once more; if that fails, move the directory aside and restore the latest \
         backup into a fresh one (see the README's runbook)"
    )]
    Open { path: String, reason: String },
    #[error(
        "the store at {path} has schema version {found}, this build reads version {expected}; \
         run a build that matches it, or restore a backup into a fresh directory"
    )]
    SchemaVersion {
        path: String,
        found: u32,
        expected: u32,
    },
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
    #[error("storage I/O failed: {0}")]
    Io(String),
    #[error("the store is shutting down")]
    Closed,
}

/// Raw (key, value) pairs, in key order.
pub type KeyValues = Vec<(Vec<u8>, Vec<u8>)>;

/// A page of events, in id order.
#[derive(Debug, Clone, Default)]
pub struct EventPage {
    pub events: Vec<StoredEvent>,
    /// The id to continue after, when there may be more.
    pub next_after: Option<EventId>,
}

/// Which events to list.
#[derive(Debug, Clone, Default)]
pub struct EventQuery {
    pub object_type: Option<ObjectType>,
    /// Only ids greater than this.
    pub after: Option<EventId>,
    /// time >= since.
    pub since: Option<Timestamp>,
    /// time < until.
    pub until: Option<Timestamp>,
    pub limit: usize,
}

/// Events that [`Store::log`] made durable, with their ids, which reads do
/// not see until [`Store::apply`].
#[derive(Debug)]
pub struct Logged {
    ids: Vec<EventId>,
    /// The encoded events, as the log holds them.
    records: Vec<Vec<u8>>,
}

impl Logged {
    #[must_use]
    pub fn ids(&self) -> &[EventId] {
        &self.ids
    }
}

/// The storage the domain needs. Implementations are internally synchronised.
pub trait Store: Send + Sync + 'static {
    /// Appends events with consecutive ids, durably (fsynced) before it
    /// returns: [`Store::log`], then [`Store::apply`].
    fn append(&self, events: &[PoseEvent]) -> Result<Vec<EventId>, StoreError> {
        let logged = self.log(events)?;
        self.apply(&logged)?;
        Ok(logged.ids)
    }
    /// The first half of an append: gives the events consecutive ids and
    /// makes them durable (fsynced) before it returns; reads do not see them
    /// yet. Only the [`writer`] calls it, so ids are monotonic.
    fn log(&self, events: &[PoseEvent]) -> Result<Logged, StoreError>;
    /// The second half: makes logged events visible to reads. Called once
    /// per [`Logged`], in the order they were logged, possibly while the next
    /// batch is being logged.
    fn apply(&self, logged: &Logged) -> Result<(), StoreError>;
    /// Events matching `query`, in id order.
    fn list(&self, query: &EventQuery) -> Result<EventPage, StoreError>;
    /// The newest `limit` events of `object_type`, oldest first (the web
    /// view's dots): a walk back along the type's index, so it reads
    /// `limit` events however many the store holds of it and of other types.
    fn latest_of_type(
        &self,
        object_type: &ObjectType,
        limit: usize,
    ) -> Result<Vec<StoredEvent>, StoreError>;
    /// Calls `f` on every event with id > `after`, in id order (for replay).
    fn for_each_after(
        &self,
        after: Option<EventId>,
        f: &mut dyn FnMut(StoredEvent),
    ) -> Result<u64, StoreError>;
    fn last_event_id(&self) -> Option<EventId>;
    fn event_count(&self) -> u64;
    /// Deletes every event of `object_type`, durably; returns how many.
    fn delete_object_type(&self, object_type: &ObjectType) -> Result<u64, StoreError>;
    /// A named blob, e.g. `learner/snapshot` or `model/rotorcap`.
    fn get_blob(&self, key: &str) -> Result<Option<Vec<u8>>, StoreError>;
    /// Writes (or with `None` deletes) a named blob, durably.
    fn put_blob(&self, key: &str, value: Option<&[u8]>) -> Result<(), StoreError>;
    /// Blobs whose key starts with `prefix`, in key order.
    fn blobs_with_prefix(&self, prefix: &str) -> Result<Vec<(String, Vec<u8>)>, StoreError>;
    /// Every blacklist entry, (key, value) in key order. Keys are opaque to
    /// the store; [`crate::blacklist`] lays them out.
    fn blacklist_entries(&self) -> Result<KeyValues, StoreError>;
    /// Inserts and removes blacklist entries in one batch, durably (fsynced)
    /// before it returns.
    fn update_blacklist(
        &self,
        insert: &[(Vec<u8>, Vec<u8>)],
        remove: &[Vec<u8>],
    ) -> Result<(), StoreError>;
    /// Bytes on disk.
    fn size_on_disk(&self) -> u64;
    /// Flushes and fsyncs everything (for shutdown).
    fn sync(&self) -> Result<(), StoreError>;
}
