//! [`Store`] on sled 0.34.
//!
//! What we measured about sled 0.34.7 shapes this file:
//! - `flush()` uses `sync_file_range`, not fsync, so it does not survive a
//!   power cut on its own: after each flush we `fsync` sled's files.
//! - concurrent `flush_async` deadlocks (sled #1308): only the single writer
//!   thread flushes.
//! - after an abrupt stop sled can refuse to open with `Corruption` and a
//!   leftover `snap.*.generating` file (sled #1527, #1533): we move such files
//!   aside and retry once, and otherwise fail with what to do.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use crate::events::{EventId, ObjectType, PoseEvent, StoredEvent};

use super::codec::{decode_event, decode_key, encode_event, event_key, peek_type_and_time};
use super::wal::Wal;
use super::{EventPage, EventQuery, KeyValues, Store, StoreError};

/// The layout version this build reads and writes.
pub const SCHEMA_VERSION: u32 = 1;

const META_SCHEMA: &[u8] = b"schema_version";
/// The write-ahead log, beside sled's files.
const WAL_FILE: &str = "locus.wal";

pub struct SledStore {
    path: PathBuf,
    db: sled::Db,
    events: sled::Tree,
    blobs: sled::Tree,
    /// One key per blacklist entry: a failure report writes one small value
    /// instead of rewriting the whole list.
    blacklist: sled::Tree,
    /// sled's data file, kept open so each group commit costs one fsync.
    data_file: File,
    next_id: AtomicU64,
    count: AtomicU64,
    /// Serialises appends and fsyncs (there is one writer anyway) and owns
    /// the write-ahead log that makes appends durable.
    write_lock: Mutex<Wal>,
}

fn io(e: impl std::fmt::Display) -> StoreError {
    StoreError::Io(e.to_string())
}

impl SledStore {
    /// Opens (or creates) the store in `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, StoreError> {
        let path = path.as_ref().to_path_buf();
        let shown = path.display().to_string();
        std::fs::create_dir_all(&path).map_err(|e| StoreError::Open {
            path: shown.clone(),
            reason: format!("cannot create the directory: {e}"),
        })?;
        let db = match Self::open_db(&path) {
            Ok(db) => db,
            Err(first) => {
                let moved = move_aside_unfinished_snapshots(&path);
                if moved == 0 {
                    return Err(StoreError::Open {
                        path: shown,
                        reason: first.to_string(),
                    });
                }
                tracing::warn!(path = %shown, moved, error = %first,
                    "sled refused to open; moved unfinished snapshot files aside and retried");
                Self::open_db(&path).map_err(|e| StoreError::Open {
                    path: shown.clone(),
                    reason: e.to_string(),
                })?
            }
        };
        let meta = db.open_tree("meta").map_err(io)?;
        match meta.get(META_SCHEMA).map_err(io)? {
            Some(v) => {
                let found = <[u8; 4]>::try_from(v.as_ref())
                    .map(u32::from_le_bytes)
                    .map_err(|_| StoreError::Corrupt("schema version is not 4 bytes".into()))?;
                if found != SCHEMA_VERSION {
                    return Err(StoreError::SchemaVersion {
                        path: shown,
                        found,
                        expected: SCHEMA_VERSION,
                    });
                }
            }
            None => {
                meta.insert(META_SCHEMA, &SCHEMA_VERSION.to_le_bytes())
                    .map_err(io)?;
            }
        }
        let events = db.open_tree("events").map_err(io)?;
        let blobs = db.open_tree("blobs").map_err(io)?;
        let blacklist = db.open_tree("blacklist").map_err(io)?;
        // Re-apply what the log holds: events acknowledged after the last
        // checkpoint. Inserting the same bytes again is harmless.
        let (wal, records) = Wal::open(&path.join(WAL_FILE)).map_err(|e| StoreError::Open {
            path: shown.clone(),
            reason: format!("cannot read the write-ahead log: {e}"),
        })?;
        if !records.is_empty() {
            let mut batch = sled::Batch::default();
            for (id, payload) in &records {
                decode_event(*id, payload)?;
                batch.insert(&event_key(*id), payload.as_slice());
            }
            events.apply_batch(batch).map_err(io)?;
            db.flush().map_err(io)?;
            tracing::info!(events = records.len(), "replayed the write-ahead log");
        }
        let last = match events.last().map_err(io)? {
            Some((k, _)) => decode_key(&k)?.0,
            None => 0,
        };
        let data_file = File::open(path.join("db")).map_err(|e| StoreError::Open {
            path: shown.clone(),
            reason: format!("cannot open sled's data file: {e}"),
        })?;
        let store = Self {
            data_file,
            count: AtomicU64::new(events.len() as u64),
            next_id: AtomicU64::new(last + 1),
            path,
            db,
            events,
            blobs,
            blacklist,
            write_lock: Mutex::new(wal),
        };
        // Checkpoint: sled now holds the replayed records durably.
        store.sync()?;
        Ok(store)
    }

    fn open_db(path: &Path) -> sled::Result<sled::Db> {
        sled::Config::new()
            .path(path)
            .mode(sled::Mode::HighThroughput)
            // We flush and fsync ourselves, once per group commit.
            .flush_every_ms(None)
            .cache_capacity(256 * 1024 * 1024)
            .open()
    }

    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Flush sled, then fsync its data file: `flush` alone only issues
    /// `sync_file_range`. One fsync per group commit.
    fn flush_and_fsync(&self) -> Result<(), StoreError> {
        self.db.flush().map_err(io)?;
        self.data_file.sync_data().map_err(io)
    }

    /// fsync every file of the store and the directory itself.
    fn fsync_all(&self) -> Result<(), StoreError> {
        self.db.flush().map_err(io)?;
        for entry in std::fs::read_dir(&self.path).map_err(io)? {
            let entry = entry.map_err(io)?;
            if entry.file_type().map_err(io)?.is_file() {
                File::open(entry.path())
                    .and_then(|f| f.sync_all())
                    .map_err(io)?;
            }
        }
        File::open(&self.path)
            .and_then(|d| d.sync_all())
            .map_err(io)?;
        Ok(())
    }
}

/// Renames `snap.*.generating` files to `*.aside`; returns how many.
fn move_aside_unfinished_snapshots(path: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(path) else {
        return 0;
    };
    let mut moved = 0;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with("snap.") && name.ends_with(".generating") {
            let to = path.join(format!("{name}.aside"));
            if std::fs::rename(entry.path(), to).is_ok() {
                moved += 1;
            }
        }
    }
    moved
}

impl Store for SledStore {
    fn append(&self, events: &[PoseEvent]) -> Result<Vec<EventId>, StoreError> {
        let mut wal = self.write_lock.lock().map_err(|_| StoreError::Closed)?;
        let first = self.next_id.load(Ordering::Acquire);
        let mut encoded: Vec<(EventId, Vec<u8>)> = Vec::with_capacity(events.len());
        for (i, event) in events.iter().enumerate() {
            let mut buf = Vec::with_capacity(96);
            encode_event(event, &mut buf);
            encoded.push((EventId(first + i as u64), buf));
        }
        // Durable once the log is fsynced; sled is flushed at checkpoints.
        wal.append(encoded.iter().map(|(id, b)| (*id, b.as_slice())))
            .map_err(io)?;
        let mut batch = sled::Batch::default();
        let mut ids = Vec::with_capacity(events.len());
        for (id, bytes) in encoded {
            batch.insert(&event_key(id), bytes);
            ids.push(id);
        }
        self.events.apply_batch(batch).map_err(io)?;
        if wal.needs_checkpoint() {
            self.flush_and_fsync()?;
            wal.reset().map_err(io)?;
        }
        self.next_id
            .store(first + events.len() as u64, Ordering::Release);
        self.count.fetch_add(events.len() as u64, Ordering::AcqRel);
        Ok(ids)
    }

    fn list(&self, query: &EventQuery) -> Result<EventPage, StoreError> {
        let start = query.after.map_or(0, |id| id.0.saturating_add(1));
        let wanted = query.object_type.as_ref().map(|t| t.as_str().as_bytes());
        let mut page = EventPage::default();
        for item in self.events.range(event_key(EventId(start))..) {
            let (k, v) = item.map_err(io)?;
            let id = decode_key(&k)?;
            let (ty, time) = peek_type_and_time(&v)
                .ok_or_else(|| StoreError::Corrupt(format!("event {} is truncated", id.0)))?;
            if wanted.is_some_and(|w| w != ty)
                || query.since.is_some_and(|s| time < s)
                || query.until.is_some_and(|u| time >= u)
            {
                continue;
            }
            if page.events.len() == query.limit {
                page.next_after = page.events.last().map(|e| e.id);
                break;
            }
            page.events.push(decode_event(id, &v)?);
        }
        Ok(page)
    }

    fn for_each_after(
        &self,
        after: Option<EventId>,
        f: &mut dyn FnMut(StoredEvent),
    ) -> Result<u64, StoreError> {
        let start = after.map_or(0, |id| id.0.saturating_add(1));
        let mut n = 0;
        for item in self.events.range(event_key(EventId(start))..) {
            let (k, v) = item.map_err(io)?;
            f(decode_event(decode_key(&k)?, &v)?);
            n += 1;
        }
        Ok(n)
    }

    fn last_event_id(&self) -> Option<EventId> {
        let next = self.next_id.load(Ordering::Acquire);
        (next > 1).then(|| EventId(next - 1))
    }

    fn event_count(&self) -> u64 {
        self.count.load(Ordering::Acquire)
    }

    fn delete_object_type(&self, object_type: &ObjectType) -> Result<u64, StoreError> {
        let mut wal = self.write_lock.lock().map_err(|_| StoreError::Closed)?;
        let wanted = object_type.as_str().as_bytes();
        let mut batch = sled::Batch::default();
        let mut n = 0u64;
        for item in self.events.iter() {
            let (k, v) = item.map_err(io)?;
            if peek_type_and_time(&v).is_some_and(|(ty, _)| ty == wanted) {
                batch.remove(k);
                n += 1;
            }
        }
        self.events.apply_batch(batch).map_err(io)?;
        self.flush_and_fsync()?;
        // The log may hold the deleted events: empty it now that sled has
        // everything, or a replay would bring them back.
        wal.reset().map_err(io)?;
        self.count.fetch_sub(n, Ordering::AcqRel);
        Ok(n)
    }

    fn get_blob(&self, key: &str) -> Result<Option<Vec<u8>>, StoreError> {
        Ok(self
            .blobs
            .get(key.as_bytes())
            .map_err(io)?
            .map(|v| v.to_vec()))
    }

    fn put_blob(&self, key: &str, value: Option<&[u8]>) -> Result<(), StoreError> {
        let _guard = self.write_lock.lock().map_err(|_| StoreError::Closed)?;
        match value {
            Some(v) => self.blobs.insert(key.as_bytes(), v).map(drop).map_err(io)?,
            None => self.blobs.remove(key.as_bytes()).map(drop).map_err(io)?,
        }
        self.flush_and_fsync()
    }

    fn blobs_with_prefix(&self, prefix: &str) -> Result<Vec<(String, Vec<u8>)>, StoreError> {
        self.blobs
            .scan_prefix(prefix.as_bytes())
            .map(|item| {
                let (k, v) = item.map_err(io)?;
                Ok((String::from_utf8_lossy(&k).into_owned(), v.to_vec()))
            })
            .collect()
    }

    fn blacklist_entries(&self) -> Result<KeyValues, StoreError> {
        self.blacklist
            .iter()
            .map(|item| {
                let (k, v) = item.map_err(io)?;
                Ok((k.to_vec(), v.to_vec()))
            })
            .collect()
    }

    fn update_blacklist(
        &self,
        insert: &[(Vec<u8>, Vec<u8>)],
        remove: &[Vec<u8>],
    ) -> Result<(), StoreError> {
        let _guard = self.write_lock.lock().map_err(|_| StoreError::Closed)?;
        let mut batch = sled::Batch::default();
        for k in remove {
            batch.remove(k.as_slice());
        }
        for (k, v) in insert {
            batch.insert(k.as_slice(), v.as_slice());
        }
        self.blacklist.apply_batch(batch).map_err(io)?;
        self.flush_and_fsync()
    }

    fn size_on_disk(&self) -> u64 {
        self.db.size_on_disk().unwrap_or(0)
    }

    fn sync(&self) -> Result<(), StoreError> {
        let mut wal = self.write_lock.lock().map_err(|_| StoreError::Closed)?;
        self.fsync_all()?;
        wal.reset().map_err(io)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::events::{Action, Timestamp, try_pose};

    fn event(ty: &str, x: f64, t: i64) -> PoseEvent {
        PoseEvent {
            object_type: ObjectType::try_new(ty).unwrap(),
            world_from_object: try_pose([x, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]).unwrap(),
            action: Action::Pick,
            time: Timestamp(t),
            source: "test".into(),
        }
    }

    #[test]
    fn ids_are_monotonic_across_reopen_and_pages_are_in_order() {
        let dir = tempfile::tempdir().unwrap();
        {
            let store = SledStore::open(dir.path()).unwrap();
            let ids = store
                .append(&[event("a", 0.0, 1), event("b", 1.0, 2)])
                .unwrap();
            assert_eq!(ids, vec![EventId(1), EventId(2)]);
        }
        let store = SledStore::open(dir.path()).unwrap();
        assert_eq!(store.last_event_id(), Some(EventId(2)));
        let ids = store
            .append(&[event("a", 2.0, 3), event("a", 3.0, 4)])
            .unwrap();
        assert_eq!(ids, vec![EventId(3), EventId(4)]);
        assert_eq!(store.event_count(), 4);

        let q = EventQuery {
            object_type: Some(ObjectType::try_new("a").unwrap()),
            limit: 2,
            ..Default::default()
        };
        let page = store.list(&q).unwrap();
        let got: Vec<u64> = page.events.iter().map(|e| e.id.0).collect();
        assert_eq!(got, vec![1, 3]);
        assert_eq!(page.next_after, Some(EventId(3)));
        let page = store
            .list(&EventQuery {
                after: page.next_after,
                ..q.clone()
            })
            .unwrap();
        assert_eq!(
            page.events.iter().map(|e| e.id.0).collect::<Vec<_>>(),
            vec![4]
        );
        assert_eq!(page.next_after, None);

        let windowed = EventQuery {
            since: Some(Timestamp(2)),
            until: Some(Timestamp(4)),
            limit: 10,
            ..Default::default()
        };
        let ids: Vec<u64> = store
            .list(&windowed)
            .unwrap()
            .events
            .iter()
            .map(|e| e.id.0)
            .collect();
        assert_eq!(ids, vec![2, 3]);
    }

    #[test]
    fn unknown_schema_version_fails_with_a_clear_message() {
        let dir = tempfile::tempdir().unwrap();
        {
            let store = SledStore::open(dir.path()).unwrap();
            let meta = store.db.open_tree("meta").unwrap();
            meta.insert(META_SCHEMA, &99u32.to_le_bytes()).unwrap();
            store.sync().unwrap();
        }
        let err = SledStore::open(dir.path()).err().unwrap();
        assert!(
            matches!(
                err,
                StoreError::SchemaVersion {
                    found: 99,
                    expected: 1,
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("schema version 99"));
    }

    #[test]
    fn delete_object_type_removes_only_that_type() {
        let dir = tempfile::tempdir().unwrap();
        let store = SledStore::open(dir.path()).unwrap();
        store
            .append(&[event("a", 0.0, 1), event("b", 1.0, 2), event("a", 2.0, 3)])
            .unwrap();
        assert_eq!(
            store
                .delete_object_type(&ObjectType::try_new("a").unwrap())
                .unwrap(),
            2
        );
        let all = store
            .list(&EventQuery {
                limit: 10,
                ..Default::default()
            })
            .unwrap();
        assert_eq!(all.events.len(), 1);
        assert_eq!(all.events[0].event.object_type.as_str(), "b");
        assert_eq!(store.event_count(), 1);
    }

    #[test]
    fn blobs_round_trip_and_delete() {
        let dir = tempfile::tempdir().unwrap();
        let store = SledStore::open(dir.path()).unwrap();
        store.put_blob("model/a", Some(b"xyz")).unwrap();
        store.put_blob("model/b", Some(b"uvw")).unwrap();
        store.put_blob("other", Some(b"1")).unwrap();
        assert_eq!(
            store.get_blob("model/a").unwrap().as_deref(),
            Some(&b"xyz"[..])
        );
        assert_eq!(store.blobs_with_prefix("model/").unwrap().len(), 2);
        store.put_blob("model/a", None).unwrap();
        assert_eq!(store.get_blob("model/a").unwrap(), None);
    }
}

#[cfg(test)]
mod wal_tests {
    use super::*;
    use crate::events::{Action, Timestamp, try_pose};

    /// An event acknowledged after the last checkpoint lives only in the
    /// write-ahead log until sled is flushed; opening the store applies it.
    #[test]
    fn events_only_in_the_log_are_recovered_on_open() {
        let dir = tempfile::tempdir().unwrap();
        drop(SledStore::open(dir.path()).unwrap());
        let event = PoseEvent {
            object_type: ObjectType::try_new("cap").unwrap(),
            world_from_object: try_pose([0.5, 0.0, 0.8], [0.0, 0.0, 0.0, 1.0]).unwrap(),
            action: Action::Place,
            time: Timestamp(42),
            source: "log".into(),
        };
        let mut bytes = Vec::new();
        encode_event(&event, &mut bytes);
        {
            let (mut wal, _) = Wal::open(&dir.path().join(WAL_FILE)).unwrap();
            wal.append(std::iter::once((EventId(1), bytes.as_slice())))
                .unwrap();
        }
        let store = SledStore::open(dir.path()).unwrap();
        assert_eq!(store.last_event_id(), Some(EventId(1)));
        let page = store
            .list(&EventQuery {
                limit: 10,
                ..Default::default()
            })
            .unwrap();
        assert_eq!(page.events.len(), 1);
        assert_eq!(page.events[0].event, event);
        // The next append continues after it.
        assert_eq!(
            store.append(std::slice::from_ref(&event)).unwrap(),
            vec![EventId(2)]
        );
    }
}
