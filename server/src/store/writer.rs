//! The single writer: group commit of pose events, in two pipelined stages.
//!
//! Every RPC that records events sends them here and waits. The writer thread
//! takes every job waiting in the queue and logs them as one batch
//! ([`Store::log`]: ids, the write-ahead log, one `fdatasync`). It hands the
//! durable batch to the applier thread and goes on with the next group, whose
//! `fdatasync` thus runs while the applier puts the previous group into sled
//! ([`Store::apply`]), tells the [`CommitSink`] (the learner) in id order, and
//! only then answers its jobs. An answer therefore still means "on disk and
//! visible to reads"; durability costs one fsync per group, not per event.

use std::sync::Arc;
use std::thread::JoinHandle;

use tokio::sync::{mpsc, oneshot};

use crate::events::{EventId, PoseEvent, StoredEvent};

use super::{Logged, Store, StoreError};

/// The most events one group commit takes.
pub const MAX_GROUP_EVENTS: usize = 16_384;
/// Jobs waiting before senders are made to wait (back-pressure).
const QUEUE_DEPTH: usize = 65_536;
/// Logged groups waiting for the applier while it works on one: the writer
/// runs at most this many groups ahead.
const PIPELINE_DEPTH: usize = 1;

/// Receives events once they are durable, in id order, on the writer thread.
pub trait CommitSink: Send + 'static {
    fn committed(&mut self, events: &[StoredEvent]);
}

impl<F: FnMut(&[StoredEvent]) + Send + 'static> CommitSink for F {
    fn committed(&mut self, events: &[StoredEvent]) {
        self(events);
    }
}

type Reply = oneshot::Sender<Result<Vec<EventId>, StoreError>>;

/// A durable group on its way to the applier: the events, and each job's
/// reply with how many of the events are its own.
struct Group {
    logged: Logged,
    events: Vec<PoseEvent>,
    replies: Vec<(Reply, usize)>,
}

struct Job {
    events: Vec<PoseEvent>,
    reply: Reply,
}

/// A handle to the writer thread. Cloning shares the queue; the thread ends
/// when every handle is dropped and the queue is drained.
#[derive(Clone)]
pub struct EventWriter {
    tx: mpsc::Sender<Job>,
}

impl EventWriter {
    /// Starts the writer thread.
    pub fn spawn(store: Arc<dyn Store>, sink: impl CommitSink) -> (Self, JoinHandle<()>) {
        let (tx, rx) = mpsc::channel(QUEUE_DEPTH);
        let handle = std::thread::Builder::new()
            .name("locus-writer".into())
            .spawn(move || run(store, rx, sink))
            .unwrap_or_else(|e| panic!("cannot start the writer thread: {e}"));
        (Self { tx }, handle)
    }

    /// Appends `events` durably and returns their ids, in order.
    pub async fn append(&self, events: Vec<PoseEvent>) -> Result<Vec<EventId>, StoreError> {
        if events.is_empty() {
            return Ok(Vec::new());
        }
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Job { events, reply })
            .await
            .map_err(|_| StoreError::Closed)?;
        rx.await.map_err(|_| StoreError::Closed)?
    }
}

fn run(store: Arc<dyn Store>, mut rx: mpsc::Receiver<Job>, sink: impl CommitSink) {
    let (to_applier, groups) = std::sync::mpsc::sync_channel::<Group>(PIPELINE_DEPTH);
    let applier_store = store.clone();
    let applier = std::thread::Builder::new()
        .name("locus-applier".into())
        .spawn(move || apply_groups(applier_store.as_ref(), &groups, sink))
        .unwrap_or_else(|e| panic!("cannot start the applier thread: {e}"));
    while let Some(first) = rx.blocking_recv() {
        let mut replies: Vec<(Reply, usize)> = Vec::new();
        let mut batch: Vec<PoseEvent> = Vec::new();
        let mut take = |mut job: Job, batch: &mut Vec<PoseEvent>| {
            replies.push((job.reply, job.events.len()));
            batch.append(&mut job.events);
        };
        take(first, &mut batch);
        while batch.len() < MAX_GROUP_EVENTS {
            match rx.try_recv() {
                Ok(job) => take(job, &mut batch),
                Err(_) => break,
            }
        }
        match store.log(&batch) {
            Ok(logged) => {
                let group = Group {
                    logged,
                    events: batch,
                    replies,
                };
                if let Err(std::sync::mpsc::SendError(group)) = to_applier.send(group) {
                    // The applier is gone (it panicked): nothing answers
                    // these jobs but us. Their events are in the log.
                    fail(group.replies, &StoreError::Closed);
                }
            }
            Err(e) => {
                tracing::error!(error = %e, events = batch.len(), "group commit failed");
                fail(replies, &e);
            }
        }
    }
    drop(to_applier);
    if applier.join().is_err() {
        tracing::error!("the applier thread panicked");
    }
}

/// The second stage: applies each durable group to the store, tells the
/// sink, then answers the group's jobs.
fn apply_groups(
    store: &dyn Store,
    groups: &std::sync::mpsc::Receiver<Group>,
    mut sink: impl CommitSink,
) {
    for group in groups {
        if let Err(e) = store.apply(&group.logged) {
            tracing::error!(error = %e, events = group.events.len(), "applying a group failed");
            fail(group.replies, &e);
            continue;
        }
        let ids = group.logged.ids();
        let stored: Vec<StoredEvent> = ids
            .iter()
            .zip(group.events)
            .map(|(&id, event)| StoredEvent { id, event })
            .collect();
        sink.committed(&stored);
        let mut offset = 0;
        for (reply, len) in group.replies {
            let _ = reply.send(Ok(ids[offset..offset + len].to_vec()));
            offset += len;
        }
    }
}

fn fail(replies: Vec<(Reply, usize)>, e: &StoreError) {
    let msg = e.to_string();
    for (reply, _) in replies {
        let _ = reply.send(Err(StoreError::Io(msg.clone())));
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Mutex;

    use super::*;
    use crate::events::{Action, ObjectType, Timestamp};
    use crate::store::SledStore;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn concurrent_appends_get_distinct_ids_and_the_sink_sees_id_order() {
        let dir = tempfile::tempdir().unwrap();
        let store: Arc<dyn Store> = Arc::new(SledStore::open(dir.path()).unwrap());
        let seen = Arc::new(Mutex::new(Vec::new()));
        let sink_seen = seen.clone();
        let (writer, handle) =
            EventWriter::spawn(store.clone(), move |events: &[StoredEvent]| {
                sink_seen
                    .lock()
                    .unwrap()
                    .extend(events.iter().map(|e| e.id.0));
            });
        let mut tasks = Vec::new();
        for task in 0..8 {
            let writer = writer.clone();
            let store = store.clone();
            tasks.push(tokio::spawn(async move {
                let mut ids = Vec::new();
                for i in 0..50 {
                    let event = PoseEvent {
                        object_type: ObjectType::try_new(format!("t{task}")).unwrap(),
                        world_from_object: nalgebra::Isometry3::identity(),
                        action: Action::Observe,
                        time: Timestamp(i),
                        source: String::new(),
                    };
                    let got = writer.append(vec![event]).await.unwrap();
                    // An answer means visible to reads, not only durable.
                    let page = store
                        .list(&crate::store::EventQuery {
                            after: Some(EventId(got[0].0 - 1)),
                            limit: 1,
                            ..Default::default()
                        })
                        .unwrap();
                    assert_eq!(page.events[0].id, got[0]);
                    ids.extend(got);
                }
                ids
            }));
        }
        let mut all = Vec::new();
        for t in tasks {
            let ids = t.await.unwrap();
            assert!(
                ids.windows(2).all(|w| w[0] < w[1]),
                "one client's ids must increase"
            );
            all.extend(ids.into_iter().map(|id| id.0));
        }
        drop(writer);
        handle.join().unwrap();
        all.sort_unstable();
        assert_eq!(all, (1..=400).collect::<Vec<u64>>());
        assert_eq!(*seen.lock().unwrap(), (1..=400).collect::<Vec<u64>>());
        assert_eq!(store.event_count(), 400);
    }

    fn event_of(task: usize, i: usize) -> PoseEvent {
        PoseEvent {
            object_type: ObjectType::try_new(format!("t{task}")).unwrap(),
            world_from_object: nalgebra::Isometry3::translation(i as f64 * 1e-3, 0.0, 0.8),
            action: Action::Observe,
            time: Timestamp(i as i64),
            // Sources of varying length, so a checkpoint's records and the
            // ones written over them in place do not line up.
            source: format!("{task}/{i}/{}", "x".repeat((task * 7 + i) % 23)),
        }
    }

    /// Concurrent writers while the log is emptied again and again under
    /// them, in place (forgets) and truncated (syncs): after a reopen every acknowledged
    /// event is there, with what was sent, each type's events in the order
    /// they were recorded, and the forgotten type's events, though their
    /// bytes may still be in the log file, do not come back.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn acknowledged_events_survive_reopen_across_checkpoints_in_order() {
        const TASKS: usize = 6;
        const PER_TASK: usize = 120;
        let dir = tempfile::tempdir().unwrap();
        let store: Arc<dyn Store> = Arc::new(SledStore::open(dir.path()).unwrap());
        let (writer, handle) = EventWriter::spawn(store.clone(), |_: &[StoredEvent]| {});
        let mut tasks = Vec::new();
        for task in 0..TASKS {
            let writer = writer.clone();
            tasks.push(tokio::spawn(async move {
                let mut acked = Vec::new();
                let mut i = 0;
                while i < PER_TASK {
                    // One, then two events per call, alternately.
                    let n = 1 + i % 2;
                    let batch: Vec<PoseEvent> = (i..(i + n).min(PER_TASK))
                        .map(|i| event_of(task, i))
                        .collect();
                    let len = batch.len();
                    let ids = writer.append(batch).await.unwrap();
                    assert_eq!(ids.len(), len);
                    acked.extend(ids.into_iter().zip(i..i + len));
                    i += len;
                }
                acked
            }));
        }
        // Empty the log under the writers, many times: forget a type that
        // is still being written (in place), or sync (truncated).
        let syncer = {
            let store = store.clone();
            tokio::task::spawn_blocking(move || {
                for round in 0..40 {
                    if round % 2 == 0 {
                        store
                            .delete_object_type(&ObjectType::try_new("forgotten").unwrap())
                            .unwrap();
                    } else {
                        store.sync().unwrap();
                    }
                    std::thread::yield_now();
                }
            })
        };
        let forgotten = {
            let writer = writer.clone();
            tokio::spawn(async move {
                for i in 0..200 {
                    let mut e = event_of(0, i);
                    e.object_type = ObjectType::try_new("forgotten").unwrap();
                    writer.append(vec![e]).await.unwrap();
                }
            })
        };
        let mut acked = Vec::new();
        for t in tasks {
            acked.push(t.await.unwrap());
        }
        syncer.await.unwrap();
        forgotten.await.unwrap();
        // What the forget did not see is forgotten now.
        let ty = ObjectType::try_new("forgotten").unwrap();
        store.delete_object_type(&ty).unwrap();
        drop(writer);
        handle.join().unwrap();
        drop(store);
        let store = SledStore::open(dir.path()).unwrap();
        let total: usize = acked.iter().map(Vec::len).sum();
        assert_eq!(total, TASKS * PER_TASK);
        assert_eq!(store.event_count(), total as u64);
        for (task, acked) in acked.iter().enumerate() {
            let listed = store
                .list(&crate::store::EventQuery {
                    object_type: Some(ObjectType::try_new(format!("t{task}")).unwrap()),
                    limit: 10_000,
                    ..Default::default()
                })
                .unwrap()
                .events;
            // The type's events, in id order, are the task's in the order it
            // sent them, each with the id it was acknowledged with.
            assert_eq!(listed.len(), acked.len(), "t{task}");
            for (stored, &(id, i)) in listed.iter().zip(acked) {
                assert_eq!(stored.id, id, "t{task} #{i}");
                assert_eq!(stored.event, event_of(task, i), "t{task} #{i}");
            }
        }
        let gone = store
            .list(&crate::store::EventQuery {
                object_type: Some(ty),
                limit: 10,
                ..Default::default()
            })
            .unwrap();
        assert!(gone.events.is_empty(), "a forgotten event came back");
    }
}
