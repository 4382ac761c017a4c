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
//!
//! Layout (schema version 2): `events` maps the big-endian event id to the
//! encoded event; `events_by_type` maps `type ‖ 0 ‖ id` to the event's time,
//! so a list of one type walks only that type's keys. A version-1 store (no
//! index) gets its index built on open, before it is marked version 2.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Condvar, Mutex};

use crate::events::{EventId, ObjectType, PoseEvent, StoredEvent};

use super::codec::{
    decode_event, decode_key, decode_type_index_key, encode_event, event_key, peek_type_and_time,
    type_index_key, type_index_prefix,
};
use super::wal::Wal;
use super::{EventPage, EventQuery, KeyValues, Logged, Store, StoreError};

/// sled's page cache unless configured (`--sled-cache-mb`), in MiB.
pub const DEFAULT_CACHE_MB: u64 = 16;
/// The largest cache `--sled-cache-mb` accepts, in MiB.
pub const MAX_CACHE_MB: u64 = 64 * 1024;

/// Keys per sled batch. sled 0.34 keeps memory for every key of a batch
/// long after it is applied and flushed: measured with 1 M events appended
/// in groups of 10 000, RSS was 6.4 GB with one batch per group, 2.1 GB with
/// batches of 1 000 and 0.11 GB with batches of 256 (16 MiB cache). So a
/// replayed log, an index build or a forget goes to sled in batches of this
/// many keys, and so does a group commit of at least this many events (a
/// smaller one goes key by key, see [`Store::apply`]).
const APPLY_CHUNK: usize = 256;

/// The layout version this build reads and writes.
pub const SCHEMA_VERSION: u32 = 2;
/// The version before the per-type index; migrated on open.
const SCHEMA_WITHOUT_TYPE_INDEX: u32 = 1;

const META_SCHEMA: &[u8] = b"schema_version";
/// The write-ahead log, beside sled's files.
const WAL_FILE: &str = "locus.wal";

pub struct SledStore {
    path: PathBuf,
    db: sled::Db,
    events: sled::Tree,
    /// The per-type index: `type ‖ 0 ‖ id` → time (i64 LE). Written with
    /// the events, from the same log record, so replay restores both.
    by_type: sled::Tree,
    blobs: sled::Tree,
    /// One key per blacklist entry: a failure report writes one small value
    /// instead of rewriting the whole list.
    blacklist: sled::Tree,
    /// sled's data file, kept open so each group commit costs one fsync.
    data_file: File,
    next_id: AtomicU64,
    count: AtomicU64,
    /// Owns the write-ahead log that makes appends durable: held to log a
    /// batch, and to empty the log (checkpoint, forget, sync), which first
    /// waits until every logged batch is applied.
    write_lock: Mutex<Wal>,
    /// How far sled holds the log, and who waits for it. Signalled by
    /// `applied_cv`.
    applied: Mutex<Applied>,
    applied_cv: Condvar,
    /// Serialises sled flushes: there is exactly one flusher at a time
    /// (sled #1308). Never held while waiting for `write_lock` or `applied`.
    flush_lock: Mutex<()>,
}

/// What [`SledStore::apply`] has done, under one lock with who waits for it.
struct Applied {
    /// The highest event id applied to sled; everything logged at or below
    /// it is in sled's trees.
    through: u64,
    /// Threads in [`SledStore::wait_applied`]. `Condvar::notify_all` is a
    /// `futex` call even with nobody waiting, which the applier made once
    /// per group commit; it now signals only when someone waits (a
    /// checkpoint, forget or sync, all rare).
    waiters: u32,
}

fn io(e: impl std::fmt::Display) -> StoreError {
    StoreError::Io(e.to_string())
}

/// The index entry of an encoded event.
fn index_entry(id: EventId, bytes: &[u8]) -> Result<(Vec<u8>, [u8; 8]), StoreError> {
    let (ty, time) = peek_type_and_time(bytes)
        .ok_or_else(|| StoreError::Corrupt(format!("event {} is truncated", id.0)))?;
    Ok((type_index_key(ty, id), time.0.to_le_bytes()))
}

/// The store's schema version: `true` when the per-type index is still to
/// be built; a new store is stamped with [`SCHEMA_VERSION`].
fn check_schema(meta: &sled::Tree, shown: &str) -> Result<bool, StoreError> {
    match meta.get(META_SCHEMA).map_err(io)? {
        Some(v) => {
            let found = <[u8; 4]>::try_from(v.as_ref())
                .map(u32::from_le_bytes)
                .map_err(|_| StoreError::Corrupt("schema version is not 4 bytes".into()))?;
            match found {
                SCHEMA_VERSION => Ok(false),
                SCHEMA_WITHOUT_TYPE_INDEX => Ok(true),
                _ => Err(StoreError::SchemaVersion {
                    path: shown.to_owned(),
                    found,
                    expected: SCHEMA_VERSION,
                }),
            }
        }
        None => {
            meta.insert(META_SCHEMA, &SCHEMA_VERSION.to_le_bytes())
                .map_err(io)?;
            Ok(false)
        }
    }
}

/// Re-applies what the log holds: events acknowledged after the last
/// checkpoint. Inserting the same bytes again is harmless.
fn replay(
    db: &sled::Db,
    events: &sled::Tree,
    by_type: &sled::Tree,
    records: &[(EventId, Vec<u8>)],
) -> Result<(), StoreError> {
    if records.is_empty() {
        return Ok(());
    }
    for chunk in records.chunks(APPLY_CHUNK) {
        let mut batch = sled::Batch::default();
        let mut index = sled::Batch::default();
        for (id, payload) in chunk {
            decode_event(*id, payload)?;
            batch.insert(&event_key(*id), payload.as_slice());
            let (key, time) = index_entry(*id, payload)?;
            index.insert(key, &time);
        }
        events.apply_batch(batch).map_err(io)?;
        by_type.apply_batch(index).map_err(io)?;
    }
    db.flush().map_err(io)?;
    tracing::info!(events = records.len(), "replayed the write-ahead log");
    Ok(())
}

/// Builds the per-type index of a store from before it, then stamps the
/// version.
fn upgrade_to_type_index(
    db: &sled::Db,
    meta: &sled::Tree,
    events: &sled::Tree,
    by_type: &sled::Tree,
) -> Result<(), StoreError> {
    let started = std::time::Instant::now();
    let n = build_type_index(events, by_type)?;
    // The index is on disk before the version says it exists.
    db.flush().map_err(io)?;
    meta.insert(META_SCHEMA, &SCHEMA_VERSION.to_le_bytes())
        .map_err(io)?;
    tracing::info!(
        events = n,
        seconds = started.elapsed().as_secs_f64(),
        from = SCHEMA_WITHOUT_TYPE_INDEX,
        to = SCHEMA_VERSION,
        "built the per-type event index"
    );
    Ok(())
}

/// Builds the per-type index from every stored event (a version-1 store).
/// Inserting an entry twice is harmless, so an interrupted build simply runs
/// again at the next open.
fn build_type_index(events: &sled::Tree, by_type: &sled::Tree) -> Result<u64, StoreError> {
    let mut batch = sled::Batch::default();
    let mut in_batch = 0;
    let mut n = 0u64;
    for item in events.iter() {
        let (k, v) = item.map_err(io)?;
        let (key, time) = index_entry(decode_key(&k)?, &v)?;
        batch.insert(key, &time);
        in_batch += 1;
        n += 1;
        if in_batch == APPLY_CHUNK {
            by_type
                .apply_batch(std::mem::take(&mut batch))
                .map_err(io)?;
            in_batch = 0;
        }
    }
    by_type.apply_batch(batch).map_err(io)?;
    Ok(n)
}

/// How long [`SledStore::open`] waits for sled's file lock.
const LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// Whether sled refused to open because another handle holds its lock.
fn is_lock_held(e: &sled::Error) -> bool {
    matches!(e, sled::Error::Io(io) if io.to_string().contains("could not acquire lock"))
}

impl SledStore {
    /// Opens (or creates) the store in `path`, with the default cache.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, StoreError> {
        Self::open_with_cache(path, DEFAULT_CACHE_MB)
    }

    /// Opens (or creates) the store in `path`, with `cache_mb` MiB of sled
    /// page cache.
    pub fn open_with_cache(path: impl AsRef<Path>, cache_mb: u64) -> Result<Self, StoreError> {
        let cache_bytes = cache_mb.saturating_mul(1024 * 1024);
        let path = path.as_ref().to_path_buf();
        let shown = path.display().to_string();
        std::fs::create_dir_all(&path).map_err(|e| StoreError::Open {
            path: shown.clone(),
            reason: format!("cannot create the directory: {e}"),
        })?;
        let db = Self::open_or_recover(&path, &shown, cache_bytes)?;
        let meta = db.open_tree("meta").map_err(io)?;
        let build_index = check_schema(&meta, &shown)?;
        let events = db.open_tree("events").map_err(io)?;
        let by_type = db.open_tree("events_by_type").map_err(io)?;
        let blobs = db.open_tree("blobs").map_err(io)?;
        let blacklist = db.open_tree("blacklist").map_err(io)?;
        // Re-apply what the log holds: events acknowledged after the last
        // checkpoint. Inserting the same bytes again is harmless.
        let (wal, records) = Wal::open(&path.join(WAL_FILE)).map_err(|e| StoreError::Open {
            path: shown.clone(),
            reason: format!("cannot read the write-ahead log: {e}"),
        })?;
        replay(&db, &events, &by_type, &records)?;
        if build_index {
            upgrade_to_type_index(&db, &meta, &events, &by_type)?;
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
            applied: Mutex::new(Applied {
                through: last,
                waiters: 0,
            }),
            applied_cv: Condvar::new(),
            flush_lock: Mutex::new(()),
            path,
            db,
            events,
            by_type,
            blobs,
            blacklist,
            write_lock: Mutex::new(wal),
        };
        // Checkpoint: sled now holds the replayed records durably.
        store.sync()?;
        Ok(store)
    }

    /// Opens sled; when it refuses, moves unfinished snapshot files aside
    /// and tries once more.
    fn open_or_recover(path: &Path, shown: &str, cache_bytes: u64) -> Result<sled::Db, StoreError> {
        let refused = |e: sled::Error| StoreError::Open {
            path: shown.to_owned(),
            reason: e.to_string(),
        };
        let first = match Self::open_db(path, cache_bytes) {
            Ok(db) => return Ok(db),
            Err(e) => e,
        };
        // Another handle holds the store: its snapshot in progress is not
        // ours to move.
        let moved = if is_lock_held(&first) {
            0
        } else {
            move_aside_unfinished_snapshots(path)
        };
        if moved == 0 {
            return Err(refused(first));
        }
        tracing::warn!(path = %shown, moved, error = %first,
            "sled refused to open; moved unfinished snapshot files aside and retried");
        Self::open_db(path, cache_bytes).map_err(refused)
    }

    /// Opens sled, waiting a bounded time for its file lock: a `Db` dropped
    /// in this process releases the lock only when sled's own I/O threads
    /// let go of the file, a moment after the drop. Another process holding
    /// the store still fails, after [`LOCK_WAIT`].
    fn open_db(path: &Path, cache_bytes: u64) -> sled::Result<sled::Db> {
        let config = sled::Config::new()
            .path(path)
            .mode(sled::Mode::HighThroughput)
            // We flush and fsync ourselves, once per group commit.
            .flush_every_ms(None)
            .cache_capacity(cache_bytes);
        let start = std::time::Instant::now();
        let mut pause = std::time::Duration::from_millis(2);
        loop {
            match config.open() {
                Err(e) if is_lock_held(&e) && start.elapsed() < LOCK_WAIT => {
                    std::thread::sleep(pause);
                    pause = (pause * 2).min(std::time::Duration::from_millis(50));
                }
                done => return done,
            }
        }
    }

    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Flush sled, then fsync its data file: `flush` alone only issues
    /// `sync_file_range`.
    fn flush_and_fsync(&self) -> Result<(), StoreError> {
        let _flusher = self.flush_lock.lock().map_err(|_| StoreError::Closed)?;
        self.db.flush().map_err(io)?;
        self.data_file.sync_data().map_err(io)
    }

    /// The highest id logged (0 before any): with `write_lock` held, every
    /// event the log can hold is at or below it.
    fn last_logged(&self) -> EventId {
        EventId(self.next_id.load(Ordering::Acquire) - 1)
    }

    /// Waits until every logged batch is applied to sled. The caller holds
    /// `write_lock`, so nothing new is logged meanwhile; the applier needs
    /// neither lock, so it always gets there.
    fn wait_applied(&self, _wal: &Wal) -> Result<(), StoreError> {
        let logged = self.next_id.load(Ordering::Acquire) - 1;
        let mut applied = self.applied.lock().map_err(|_| StoreError::Closed)?;
        while applied.through < logged {
            applied.waiters += 1;
            applied = self
                .applied_cv
                .wait(applied)
                .map_err(|_| StoreError::Closed)?;
            applied.waiters -= 1;
        }
        Ok(())
    }

    /// Makes sled hold everything durably, then empties the log.
    fn checkpoint(&self, wal: &mut Wal) -> Result<(), StoreError> {
        self.wait_applied(wal)?;
        self.flush_and_fsync()?;
        wal.reset(self.last_logged()).map_err(io)
    }

    /// fsync every file of the store and the directory itself.
    fn fsync_all(&self) -> Result<(), StoreError> {
        let _flusher = self.flush_lock.lock().map_err(|_| StoreError::Closed)?;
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

/// Whether an event's time is inside the query's `[since, until)`.
fn in_window(query: &EventQuery, time: crate::events::Timestamp) -> bool {
    !(query.since.is_some_and(|s| time < s) || query.until.is_some_and(|u| time >= u))
}

impl SledStore {
    /// A page of one type's events, walking only its index entries.
    fn list_by_type(
        &self,
        object_type: &ObjectType,
        query: &EventQuery,
    ) -> Result<EventPage, StoreError> {
        let ty = object_type.as_str().as_bytes();
        let start = query.after.map_or(0, |id| id.0.saturating_add(1));
        let from = type_index_key(ty, EventId(start));
        let to = type_index_key(ty, EventId(u64::MAX));
        let mut page = EventPage::default();
        for item in self.by_type.range(from..=to) {
            let (k, v) = item.map_err(io)?;
            let id = decode_type_index_key(&k)?;
            let time = <[u8; 8]>::try_from(v.as_ref())
                .map(|b| crate::events::Timestamp(i64::from_le_bytes(b)))
                .map_err(|_| {
                    StoreError::Corrupt(format!("index entry of event {} is not a time", id.0))
                })?;
            if !in_window(query, time) {
                continue;
            }
            let Some(bytes) = self.events.get(event_key(id)).map_err(io)? else {
                continue; // left by a crash mid-forget
            };
            if page.events.len() == query.limit {
                page.next_after = page.events.last().map(|e| e.id);
                break;
            }
            page.events.push(decode_event(id, &bytes)?);
        }
        Ok(page)
    }
}

impl Store for SledStore {
    fn log(&self, events: &[PoseEvent]) -> Result<Logged, StoreError> {
        let mut wal = self.write_lock.lock().map_err(|_| StoreError::Closed)?;
        if wal.needs_checkpoint() {
            self.checkpoint(&mut wal)?;
        }
        let first = self.next_id.load(Ordering::Acquire);
        let ids: Vec<EventId> = (0..events.len() as u64)
            .map(|i| EventId(first + i))
            .collect();
        let records: Vec<Vec<u8>> = events
            .iter()
            .map(|event| {
                let mut buf = Vec::with_capacity(96);
                encode_event(event, &mut buf);
                buf
            })
            .collect();
        // Durable once the log is fsynced; sled is flushed at checkpoints.
        wal.append(ids.iter().copied().zip(records.iter().map(Vec::as_slice)))
            .map_err(io)?;
        self.next_id
            .store(first + events.len() as u64, Ordering::Release);
        Ok(Logged { ids, records })
    }

    fn apply(&self, logged: &Logged) -> Result<(), StoreError> {
        let result = (|| {
            // A group smaller than one sled batch goes key by key: every
            // `apply_batch` rolls sled's log buffer, writing it out with a
            // waiting `sync_file_range`, before and after the batch, on
            // sled's I/O threads. Two batches per group made four such
            // writes per group commit: measured at 64 clients, 4
            // `sync_file_range` per `fdatasync` and ~30 µs of CPU per event
            // on sled's I/O threads. The batch's atomicity buys nothing
            // here: what sled holds of a group after a crash, whole or not,
            // the log restores. A larger group (an import) still goes in
            // batches of APPLY_CHUNK keys, whose writes are spread over
            // 2·APPLY_CHUNK keys: key by key, sled's files grew faster
            // there (memory bench, groups of 10 000: 53 against 45 MB per
            // 100 000 events).
            //
            // Events first: a crash between the two leaves index entries
            // missing (the log restores them), never an entry without its
            // event.
            if logged.ids.len() < APPLY_CHUNK {
                for (&id, bytes) in logged.ids.iter().zip(&logged.records) {
                    self.events
                        .insert(event_key(id), bytes.as_slice())
                        .map_err(io)?;
                }
                for (&id, bytes) in logged.ids.iter().zip(&logged.records) {
                    let (key, time) = index_entry(id, bytes)?;
                    self.by_type.insert(key, &time).map_err(io)?;
                }
            } else {
                for (ids, records) in logged
                    .ids
                    .chunks(APPLY_CHUNK)
                    .zip(logged.records.chunks(APPLY_CHUNK))
                {
                    let mut batch = sled::Batch::default();
                    let mut index = sled::Batch::default();
                    for (&id, bytes) in ids.iter().zip(records) {
                        let (key, time) = index_entry(id, bytes)?;
                        index.insert(key, &time);
                        batch.insert(&event_key(id), bytes.as_slice());
                    }
                    self.events.apply_batch(batch).map_err(io)?;
                    self.by_type.apply_batch(index).map_err(io)?;
                }
            }
            self.count
                .fetch_add(logged.ids.len() as u64, Ordering::AcqRel);
            Ok(())
        })();
        // Done with, even when it failed: nothing waits for it forever.
        if let Some(last) = logged.ids.last() {
            let mut applied = self.applied.lock().map_err(|_| StoreError::Closed)?;
            applied.through = applied.through.max(last.0);
            if applied.waiters > 0 {
                self.applied_cv.notify_all();
            }
        }
        result
    }

    fn list(&self, query: &EventQuery) -> Result<EventPage, StoreError> {
        if let Some(object_type) = &query.object_type {
            return self.list_by_type(object_type, query);
        }
        let start = query.after.map_or(0, |id| id.0.saturating_add(1));
        let mut page = EventPage::default();
        for item in self.events.range(event_key(EventId(start))..) {
            let (k, v) = item.map_err(io)?;
            let id = decode_key(&k)?;
            let (_, time) = peek_type_and_time(&v)
                .ok_or_else(|| StoreError::Corrupt(format!("event {} is truncated", id.0)))?;
            if !in_window(query, time) {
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

    fn latest_of_type(
        &self,
        object_type: &ObjectType,
        limit: usize,
    ) -> Result<Vec<StoredEvent>, StoreError> {
        let ty = object_type.as_str().as_bytes();
        let from = type_index_key(ty, EventId(0));
        let to = type_index_key(ty, EventId(u64::MAX));
        let mut out = Vec::with_capacity(limit.min(1024));
        for item in self.by_type.range(from..=to).rev() {
            if out.len() == limit {
                break;
            }
            let (k, _) = item.map_err(io)?;
            let id = decode_type_index_key(&k)?;
            let Some(bytes) = self.events.get(event_key(id)).map_err(io)? else {
                continue; // left by a crash mid-forget
            };
            out.push(decode_event(id, &bytes)?);
        }
        out.reverse();
        Ok(out)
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
        // Events logged before the call are deleted too.
        self.wait_applied(&wal)?;
        let mut batch = sled::Batch::default();
        let mut index = sled::Batch::default();
        let mut in_batch = 0;
        let mut n = 0u64;
        for item in self
            .by_type
            .scan_prefix(type_index_prefix(object_type.as_str().as_bytes()))
        {
            let (k, _) = item.map_err(io)?;
            let key = event_key(decode_type_index_key(&k)?);
            // An entry whose event is gone (a crash mid-forget) is only
            // cleaned up.
            if self.events.contains_key(key).map_err(io)? {
                batch.remove(&key);
                n += 1;
            }
            index.remove(k);
            in_batch += 1;
            if in_batch == APPLY_CHUNK {
                // Events first, as in `append`: a crash between the two
                // leaves index entries without events, which lists skip,
                // never the reverse.
                self.events
                    .apply_batch(std::mem::take(&mut batch))
                    .map_err(io)?;
                self.by_type
                    .apply_batch(std::mem::take(&mut index))
                    .map_err(io)?;
                in_batch = 0;
            }
        }
        self.events.apply_batch(batch).map_err(io)?;
        self.by_type.apply_batch(index).map_err(io)?;
        self.flush_and_fsync()?;
        // The log may hold the deleted events: empty it now that sled has
        // everything, or a replay would bring them back.
        wal.reset(self.last_logged()).map_err(io)?;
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
        self.wait_applied(&wal)?;
        self.fsync_all()?;
        wal.truncate().map_err(io)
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
                    expected: SCHEMA_VERSION,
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

    /// Every id of `ty` in `[since, until)`, following pages of `page_size`;
    /// also how many pages it took.
    fn ids_by_pages(
        store: &SledStore,
        ty: &str,
        page_size: usize,
        since: Option<i64>,
        until: Option<i64>,
    ) -> (Vec<u64>, usize) {
        let mut query = EventQuery {
            object_type: Some(ObjectType::try_new(ty).unwrap()),
            since: since.map(Timestamp),
            until: until.map(Timestamp),
            limit: page_size,
            ..Default::default()
        };
        let (mut ids, mut pages) = (Vec::new(), 0);
        loop {
            let page = store.list(&query).unwrap();
            pages += 1;
            assert!(page.events.len() <= page_size);
            assert!(
                page.events
                    .iter()
                    .all(|e| e.event.object_type.as_str() == ty)
            );
            ids.extend(page.events.iter().map(|e| e.id.0));
            match page.next_after {
                Some(after) => query.after = Some(after),
                None => return (ids, pages),
            }
        }
    }

    #[test]
    fn lists_by_type_page_like_a_filtered_scan() {
        let dir = tempfile::tempdir().unwrap();
        let store = SledStore::open(dir.path()).unwrap();
        // Four types, one of them rare, with times out of id order.
        let types = ["a", "ab", "b", "rare"];
        let events: Vec<PoseEvent> = (0..200)
            .map(|i| {
                let ty = if i % 50 == 7 { "rare" } else { types[i % 3] };
                event(ty, i as f64, ((i * 37) % 200) as i64)
            })
            .collect();
        store.append(&events[..120]).unwrap();
        store.append(&events[120..]).unwrap();
        for ty in types {
            for (since, until) in [(None, None), (Some(20), Some(150)), (Some(199), None)] {
                let expected: Vec<u64> = events
                    .iter()
                    .zip(1u64..)
                    .filter(|(e, _)| {
                        e.object_type.as_str() == ty
                            && since.is_none_or(|s| e.time.0 >= s)
                            && until.is_none_or(|u| e.time.0 < u)
                    })
                    .map(|(_, id)| id)
                    .collect();
                for page_size in [1, 3, 7, 1000] {
                    let (ids, pages) = ids_by_pages(&store, ty, page_size, since, until);
                    assert_eq!(ids, expected, "{ty} {since:?}..{until:?} by {page_size}");
                    assert_eq!(pages, expected.len().div_ceil(page_size).max(1));
                }
            }
        }
    }

    #[test]
    fn latest_of_type_is_the_types_newest_oldest_first_whatever_came_after() {
        let dir = tempfile::tempdir().unwrap();
        let store = SledStore::open(dir.path()).unwrap();
        // "a" first, then many of "ab" (an index prefix of "a"'s neighbour)
        // and "b", then a last "a" and a forgotten type.
        let mut events: Vec<PoseEvent> = (0..50).map(|i| event("a", f64::from(i), 0)).collect();
        events.extend((0..500).map(|i| event(["ab", "b"][i % 2], 0.0, 0)));
        events.push(event("a", 99.0, 0));
        events.push(event("gone", 0.0, 0));
        store.append(&events).unwrap();
        store
            .delete_object_type(&ObjectType::try_new("gone").unwrap())
            .unwrap();
        let latest = |ty: &str, n: usize| -> Vec<u64> {
            store
                .latest_of_type(&ObjectType::try_new(ty).unwrap(), n)
                .unwrap()
                .iter()
                .map(|e| e.id.0)
                .collect()
        };
        assert_eq!(latest("a", 3), vec![49, 50, 551]);
        assert_eq!(latest("a", 1000).len(), 51);
        assert_eq!(latest("ab", 2), vec![547, 549]);
        assert_eq!(latest("b", 1), vec![550]);
        assert!(latest("gone", 10).is_empty());
        assert!(latest("none", 10).is_empty());
        assert!(latest("a", 0).is_empty());
        let last = store
            .latest_of_type(&ObjectType::try_new("a").unwrap(), 1)
            .unwrap();
        assert_eq!(last[0].event.world_from_object.translation.x, 99.0);
    }

    /// Reopening right after a drop waits out sled's lock; a store that is
    /// still open is refused with an error that says so, after a bounded
    /// wait rather than never.
    #[test]
    fn a_store_still_open_is_refused_and_a_dropped_one_reopens() {
        let dir = tempfile::tempdir().unwrap();
        let held = SledStore::open(dir.path()).unwrap();
        // A snapshot the holder is writing is left where it is.
        let snapshot = dir.path().join("snap.00000000001.generating");
        std::fs::write(&snapshot, b"in progress").unwrap();
        match SledStore::open(dir.path()) {
            Err(StoreError::Open { reason, .. }) => {
                assert!(reason.contains("could not acquire lock"), "{reason}");
            }
            Err(other) => panic!("expected an open error, got {other}"),
            Ok(_) => panic!("a second handle opened a store that is held"),
        }
        assert!(snapshot.exists(), "the holder's snapshot was moved aside");
        std::fs::remove_file(&snapshot).unwrap();
        held.append(&[event("a", 0.0, 1)]).unwrap();
        drop(held);
        // Each handle is dropped at the end of its turn and the next opens
        // at once.
        for _ in 0..5 {
            let store = SledStore::open(dir.path()).unwrap();
            assert_eq!(store.count.load(Ordering::Relaxed), 1);
        }
    }

    /// A version-1 store, as the build before the index wrote it: events and
    /// the schema version, no `events_by_type` tree.
    #[test]
    fn an_old_store_gets_its_index_on_open_and_lists_by_type() {
        let dir = tempfile::tempdir().unwrap();
        {
            let db = SledStore::open_db(dir.path(), 1024 * 1024).unwrap();
            db.open_tree("meta")
                .unwrap()
                .insert(META_SCHEMA, &1u32.to_le_bytes())
                .unwrap();
            let events = db.open_tree("events").unwrap();
            let mut buf = Vec::new();
            for i in 1..=25u64 {
                let ty = if i % 3 == 0 { "rare" } else { "common" };
                encode_event(&event(ty, i as f64, i as i64), &mut buf);
                events
                    .insert(event_key(EventId(i)), buf.as_slice())
                    .unwrap();
            }
            db.flush().unwrap();
        }
        let store = SledStore::open(dir.path()).unwrap();
        let version = store
            .db
            .open_tree("meta")
            .unwrap()
            .get(META_SCHEMA)
            .unwrap();
        assert_eq!(version.as_deref(), Some(&SCHEMA_VERSION.to_le_bytes()[..]));
        let rare: Vec<u64> = (1..=25).filter(|i| i % 3 == 0).collect();
        assert_eq!(
            ids_by_pages(&store, "rare", 3, None, None),
            (rare.clone(), 3)
        );
        assert_eq!(ids_by_pages(&store, "common", 5, None, None).0.len(), 17);
        // New events are indexed, and a second open neither loses nor
        // duplicates anything.
        assert_eq!(
            store.append(&[event("rare", 0.0, 26)]).unwrap(),
            vec![EventId(26)]
        );
        drop(store);
        let store = SledStore::open(dir.path()).unwrap();
        let mut expected = rare;
        expected.push(26);
        assert_eq!(ids_by_pages(&store, "rare", 3, None, None).0, expected);
        assert_eq!(store.by_type.len(), 26);
    }

    #[test]
    fn forgetting_a_type_keeps_the_index_right() {
        let dir = tempfile::tempdir().unwrap();
        let store = SledStore::open(dir.path()).unwrap();
        let events: Vec<PoseEvent> = (0..30)
            .map(|i| event(["a", "ab", "b"][i % 3], 0.0, i as i64))
            .collect();
        store.append(&events).unwrap();
        let a = ObjectType::try_new("a").unwrap();
        assert_eq!(store.delete_object_type(&a).unwrap(), 10);
        assert_eq!(ids_by_pages(&store, "a", 4, None, None), (vec![], 1));
        assert_eq!(ids_by_pages(&store, "ab", 4, None, None).0.len(), 10);
        assert_eq!(store.by_type.len(), 20);
        // The type comes back with new events only, across a reopen.
        store.append(&[event("a", 0.0, 99)]).unwrap();
        drop(store);
        let store = SledStore::open(dir.path()).unwrap();
        assert_eq!(ids_by_pages(&store, "a", 4, None, None).0, vec![31]);
        assert_eq!(store.delete_object_type(&a).unwrap(), 1);
        assert_eq!(store.delete_object_type(&a).unwrap(), 0);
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
mod pipeline_tests {
    use super::*;
    use crate::events::{Action, Timestamp, try_pose};

    fn events(ty: &str, n: usize) -> Vec<PoseEvent> {
        (0..n)
            .map(|i| PoseEvent {
                object_type: ObjectType::try_new(ty).unwrap(),
                world_from_object: try_pose([i as f64, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]).unwrap(),
                action: Action::Pick,
                time: Timestamp(i as i64),
                source: "pipeline".into(),
            })
            .collect()
    }

    fn all_ids(store: &SledStore) -> Vec<u64> {
        store
            .list(&EventQuery {
                limit: 1000,
                ..Default::default()
            })
            .unwrap()
            .events
            .iter()
            .map(|e| e.id.0)
            .collect()
    }

    /// Logged events are durable before they are visible, and visible once
    /// applied; a reopen without the apply still has them (from the log).
    #[test]
    fn logged_is_durable_and_applied_is_visible() {
        let dir = tempfile::tempdir().unwrap();
        {
            let store = SledStore::open(dir.path()).unwrap();
            let a = store.log(&events("a", 3)).unwrap();
            assert_eq!(a.ids(), &[EventId(1), EventId(2), EventId(3)]);
            assert!(all_ids(&store).is_empty(), "not visible before apply");
            let b = store.log(&events("a", 2)).unwrap();
            assert_eq!(b.ids(), &[EventId(4), EventId(5)]);
            store.apply(&a).unwrap();
            assert_eq!(all_ids(&store), vec![1, 2, 3]);
            // `b` is never applied: as after a crash between the two steps.
        }
        let store = SledStore::open(dir.path()).unwrap();
        assert_eq!(all_ids(&store), vec![1, 2, 3, 4, 5]);
        assert_eq!(store.event_count(), 5);
    }

    /// Emptying the log (forget, sync, checkpoint) waits for the batches
    /// logged before it to be applied, so none is dropped from the log while
    /// sled does not hold it yet.
    #[test]
    fn emptying_the_log_waits_for_logged_batches() {
        let dir = tempfile::tempdir().unwrap();
        let store = std::sync::Arc::new(SledStore::open(dir.path()).unwrap());
        let logged = store.log(&events("gone", 4)).unwrap();
        let forgetter = {
            let store = store.clone();
            std::thread::spawn(move || {
                store
                    .delete_object_type(&ObjectType::try_new("gone").unwrap())
                    .unwrap()
            })
        };
        store.apply(&logged).unwrap();
        assert_eq!(
            forgetter.join().unwrap(),
            4,
            "the forget saw every logged event"
        );
        assert!(all_ids(&store).is_empty());
        let kept = store.log(&events("kept", 2)).unwrap();
        let syncer = {
            let store = store.clone();
            std::thread::spawn(move || store.sync().unwrap())
        };
        store.apply(&kept).unwrap();
        syncer.join().unwrap();
        drop(store);
        let store = SledStore::open(dir.path()).unwrap();
        assert_eq!(all_ids(&store), vec![5, 6]);
    }
}

#[cfg(test)]
mod chunk_tests {
    use super::*;
    use crate::events::{Action, Timestamp, try_pose};

    fn events(n: usize) -> Vec<PoseEvent> {
        (0..n)
            .map(|i| PoseEvent {
                object_type: ObjectType::try_new(if i % 2 == 0 { "a" } else { "b" }).unwrap(),
                world_from_object: try_pose([i as f64 * 1e-3, 0.0, 0.8], [0.0, 0.0, 0.0, 1.0])
                    .unwrap(),
                action: Action::Pick,
                time: Timestamp(i as i64),
                source: String::new(),
            })
            .collect()
    }

    fn count(store: &SledStore, ty: Option<&str>) -> usize {
        store
            .list(&EventQuery {
                object_type: ty.map(|t| ObjectType::try_new(t).unwrap()),
                limit: 1_000_000,
                ..Default::default()
            })
            .unwrap()
            .events
            .len()
    }

    /// A group, a replayed log and a forget that span several sled batches
    /// are applied whole.
    #[test]
    fn groups_larger_than_one_sled_batch_are_applied_whole() {
        let n = APPLY_CHUNK * 3 + 17;
        let dir = tempfile::tempdir().unwrap();
        {
            let store = SledStore::open(dir.path()).unwrap();
            let ids = store.append(&events(n)).unwrap();
            assert_eq!(ids.len(), n);
            assert_eq!(count(&store, None), n);
            assert_eq!(count(&store, Some("a")), n.div_ceil(2));
            assert_eq!(store.event_count(), n as u64);
        }
        // The same events again, only in the log: the replay applies them
        // in batches too.
        {
            let (mut wal, _) = Wal::open(&dir.path().join(WAL_FILE)).unwrap();
            let encoded: Vec<Vec<u8>> = events(n)
                .iter()
                .map(|e| {
                    let mut b = Vec::new();
                    encode_event(e, &mut b);
                    b
                })
                .collect();
            wal.append(
                encoded
                    .iter()
                    .enumerate()
                    .map(|(i, b)| (EventId((n + 1 + i) as u64), b.as_slice())),
            )
            .unwrap();
        }
        let store = SledStore::open(dir.path()).unwrap();
        assert_eq!(count(&store, None), 2 * n);
        assert_eq!(count(&store, Some("b")), 2 * (n / 2));
        assert_eq!(
            store
                .delete_object_type(&ObjectType::try_new("a").unwrap())
                .unwrap(),
            2 * n.div_ceil(2) as u64
        );
        assert_eq!(count(&store, Some("a")), 0);
        assert_eq!(count(&store, None), 2 * (n / 2));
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
        // The replay indexes it too.
        let by_type = store
            .list(&EventQuery {
                object_type: Some(event.object_type.clone()),
                limit: 10,
                ..Default::default()
            })
            .unwrap();
        assert_eq!(by_type.events.len(), 1);
        // The next append continues after it.
        assert_eq!(
            store.append(std::slice::from_ref(&event)).unwrap(),
            vec![EventId(2)]
        );
    }
}
