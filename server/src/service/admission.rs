//! Admission of the CPU-heavy calls (Locate, Segment, SuggestPlace with a
//! cloud): a few run at once, a bounded queue waits, and the rest are refused
//! at once with RESOURCE_EXHAUSTED, so a burst of clouds cannot pile up
//! unbounded work and every caller learns quickly whether it will be served.
//!
//! The queue is bounded twice: in calls (`--locate-queue`) and in the bytes
//! of the clouds and depth images those calls hold while they wait
//! (`--locate-queue-bytes`). Under load the server's memory is the waiting
//! requests, each holding its whole cloud; a running call is bounded by
//! `--max-points` already, so a call that finds a free slot is admitted
//! whatever its size, and only a call that must wait is held to the budget.
//!
//! A call's slot is held by the blocking work itself, not by the handler's
//! future: when a client goes away or its deadline passes, tonic drops the
//! future, [`CancelOnDrop`] raises the call's flag, the work stops at its next
//! check, and only then is the slot free.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::Status;

/// Slots for the heavy calls and the queue before them.
pub struct Admission {
    slots: Arc<Semaphore>,
    total: usize,
    queue: usize,
    /// Most bytes of clouds and depth images held by the waiting calls.
    queue_bytes: usize,
    waiting: AtomicUsize,
    queued_bytes: AtomicUsize,
}

/// Decrements the waiting count however the wait ends (granted, refused, or
/// the future dropped).
struct Waiting<'a>(&'a AtomicUsize);

impl Drop for Waiting<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Gives a waiting call's bytes back however the wait ends (granted, or the
/// future dropped). Made only once the bytes were reserved.
struct QueuedBytes<'a> {
    counter: &'a AtomicUsize,
    bytes: usize,
}

impl Drop for QueuedBytes<'_> {
    fn drop(&mut self) {
        self.counter.fetch_sub(self.bytes, Ordering::AcqRel);
    }
}

impl Admission {
    /// `slots` calls at once (at least 1), `queue` more waiting, holding at
    /// most `queue_bytes` of clouds between them (0: no call with a cloud
    /// may wait, whatever `queue` says; the config refuses 0).
    #[must_use]
    pub fn new(slots: usize, queue: usize, queue_bytes: usize) -> Self {
        Self {
            slots: Arc::new(Semaphore::new(slots.max(1))),
            total: slots.max(1),
            queue,
            queue_bytes,
            waiting: AtomicUsize::new(0),
            queued_bytes: AtomicUsize::new(0),
        }
    }

    /// A slot for `what`, a call holding `bytes` of cloud or depth image: at
    /// once if one is free (whatever `bytes`), after a wait in the queue if
    /// it has room for one more call and for `bytes`, else
    /// RESOURCE_EXHAUSTED.
    pub async fn enter(&self, what: &str, bytes: usize) -> Result<OwnedSemaphorePermit, Status> {
        if let Ok(permit) = self.slots.clone().try_acquire_owned() {
            return Ok(permit);
        }
        let before = self.waiting.fetch_add(1, Ordering::AcqRel);
        let _waiting = Waiting(&self.waiting);
        if before >= self.queue {
            return Err(Status::resource_exhausted(format!(
                "{what}: all {} slots are busy and {} calls are queued; retry later",
                self.total, self.queue
            )));
        }
        let _bytes = self.reserve(what, bytes)?;
        self.slots
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| Status::unavailable(format!("{what}: the server is shutting down")))
    }

    /// Adds `bytes` to the queued bytes if they stay within the budget. A
    /// compare-exchange loop, not an add rolled back: a refusal never
    /// touches the counter, so no concurrent caller sees a passing excess.
    fn reserve(&self, what: &str, bytes: usize) -> Result<QueuedBytes<'_>, Status> {
        let (total, budget) = (self.total, self.queue_bytes);
        if bytes > budget {
            return Err(Status::resource_exhausted(format!(
                "{what}: all {total} slots are busy and its {bytes} bytes of cloud are more \
                 than the whole --locate-queue-bytes budget of {budget}, so it cannot wait; \
                 retry later or raise --locate-queue-bytes"
            )));
        }
        self.queued_bytes
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |queued| {
                queued.checked_add(bytes).filter(|&sum| sum <= budget)
            })
            .map_err(|queued| {
                Status::resource_exhausted(format!(
                    "{what}: all {total} slots are busy and the queued calls hold {queued} of \
                     the {budget} bytes of --locate-queue-bytes, too few left for its {bytes}; \
                     retry later or raise --locate-queue-bytes"
                ))
            })?;
        Ok(QueuedBytes {
            counter: &self.queued_bytes,
            bytes,
        })
    }

    /// Calls holding a slot now.
    #[must_use]
    pub fn running(&self) -> usize {
        self.total.saturating_sub(self.slots.available_permits())
    }

    /// Calls waiting for a slot now.
    #[must_use]
    pub fn waiting(&self) -> usize {
        self.waiting.load(Ordering::Acquire)
    }

    /// Bytes of clouds and depth images held by the calls waiting now.
    #[must_use]
    pub fn queued_bytes(&self) -> usize {
        self.queued_bytes.load(Ordering::Acquire)
    }

    /// Calls that may run at once.
    #[must_use]
    pub fn slots(&self) -> usize {
        self.total
    }

    /// Calls that may wait for a slot.
    #[must_use]
    pub fn queue_limit(&self) -> usize {
        self.queue
    }

    /// Bytes of clouds and depth images the waiting calls may hold.
    #[must_use]
    pub fn queue_bytes_limit(&self) -> usize {
        self.queue_bytes
    }
}

/// Raised when the handler's future is dropped before the work finished:
/// the client went away or its deadline passed.
#[derive(Clone, Default)]
pub struct CancelFlag(Arc<AtomicBool>);

impl CancelFlag {
    #[must_use]
    pub fn is_raised(&self) -> bool {
        self.0.load(Ordering::Acquire)
    }
}

/// Raises its flag on drop unless [`CancelOnDrop::finish`] was called.
pub struct CancelOnDrop {
    flag: CancelFlag,
    armed: bool,
}

impl CancelOnDrop {
    #[must_use]
    pub fn new() -> (Self, CancelFlag) {
        let flag = CancelFlag::default();
        (
            Self {
                flag: flag.clone(),
                armed: true,
            },
            flag,
        )
    }

    /// The work completed and its answer was taken: nothing to cancel.
    pub fn finish(mut self) {
        self.armed = false;
    }
}

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        if self.armed {
            self.flag.0.store(true, Ordering::Release);
        }
    }
}

#[cfg(test)]
mod tests {
    use std::pin::pin;
    use std::task::Poll;

    use futures::poll;

    use super::*;

    #[tokio::test]
    async fn slots_then_the_queue_then_refusal() {
        let a = Arc::new(Admission::new(1, 1, 1024));
        let first = a.enter("Locate", 100).await.expect("a free slot");
        assert_eq!(a.running(), 1);
        // The second waits in the queue…
        let queued = {
            let a = a.clone();
            tokio::spawn(async move { a.enter("Locate", 100).await.map(drop) })
        };
        while a.waiting() == 0 {
            tokio::task::yield_now().await;
        }
        // …and the third finds the queue full.
        let refused = a.enter("Locate", 100).await.expect_err("the queue is full");
        assert_eq!(refused.code(), tonic::Code::ResourceExhausted);
        assert!(
            refused
                .message()
                .starts_with("Locate: all 1 slots are busy")
        );
        assert_eq!(a.waiting(), 1, "a refusal leaves the queue as it was");
        drop(first);
        queued
            .await
            .expect("joins")
            .expect("the queued call gets the slot");
        assert_eq!((a.running(), a.waiting()), (0, 0));
    }

    #[tokio::test]
    async fn a_waiter_that_goes_away_leaves_the_queue() {
        let a = Arc::new(Admission::new(1, 1, 1024));
        let _first = a.enter("Segment", 100).await.expect("a free slot");
        let waiter = {
            let a = a.clone();
            tokio::spawn(async move { a.enter("Segment", 100).await.map(drop) })
        };
        while a.waiting() == 0 {
            tokio::task::yield_now().await;
        }
        waiter.abort();
        let _ = waiter.await;
        assert_eq!(a.waiting(), 0);
        // Room in the queue again: this one waits rather than being refused.
        let again = {
            let a = a.clone();
            tokio::spawn(async move { a.enter("Segment", 100).await.map(drop) })
        };
        while a.waiting() == 0 {
            tokio::task::yield_now().await;
        }
        again.abort();
    }

    /// A call expected to be refused at once: polled once, never awaited (one
    /// that queued instead would wait for ever and hang the test).
    async fn refused_at_once(a: &Admission, what: &str, bytes: usize) -> Status {
        let mut entry = pin!(a.enter(what, bytes));
        match poll!(entry.as_mut()) {
            Poll::Ready(Err(status)) => {
                assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
                status
            }
            Poll::Ready(Ok(_)) => panic!("{what} of {bytes} bytes was admitted"),
            Poll::Pending => panic!("{what} of {bytes} bytes queued instead of being refused"),
        }
    }

    /// With the slot held, a waiting call's bytes count against the budget:
    /// a call that would take the queued bytes past it is refused though the
    /// count queue has room, and one that fits still queues.
    #[tokio::test]
    async fn a_call_that_must_wait_is_held_to_the_byte_budget() {
        let a = Admission::new(1, 4, 1000);
        let _first = a.enter("Locate", 100).await.expect("a free slot");
        let mut queued = pin!(a.enter("Locate", 600));
        assert!(poll!(queued.as_mut()).is_pending(), "it waits");
        assert_eq!((a.waiting(), a.queued_bytes()), (1, 600));

        let refused = refused_at_once(&a, "Locate", 500).await;
        assert_eq!(refused.code(), tonic::Code::ResourceExhausted);
        let message = refused.message();
        assert!(
            message.starts_with(
                "Locate: all 1 slots are busy and the queued calls hold 600 of the 1000 bytes"
            ),
            "{message}"
        );
        assert!(message.contains("raise --locate-queue-bytes"), "{message}");
        assert_eq!(
            (a.waiting(), a.queued_bytes()),
            (1, 600),
            "a refusal leaves the queue as it was"
        );

        // 600 + 400 is the budget exactly: it queues.
        let mut fits = pin!(a.enter("Locate", 400));
        assert!(poll!(fits.as_mut()).is_pending());
        assert_eq!((a.waiting(), a.queued_bytes()), (2, 1000));
        let refused = refused_at_once(&a, "Locate", 1).await;
        assert_eq!(refused.code(), tonic::Code::ResourceExhausted);
    }

    /// The bytes of a waiting call come back when it gets the slot and when
    /// its future is dropped: a call of the whole budget can then queue.
    #[tokio::test]
    async fn queued_bytes_are_released_when_granted_or_dropped() {
        let a = Admission::new(1, 4, 1000);
        let first = a.enter("Segment", 100).await.expect("a free slot");
        let mut queued = pin!(a.enter("Segment", 1000));
        assert!(poll!(queued.as_mut()).is_pending());
        assert_eq!(a.queued_bytes(), 1000);
        refused_at_once(&a, "Segment", 1).await;

        // Granted: the slot passes to the waiter, its bytes leave the queue.
        drop(first);
        let Poll::Ready(Ok(second)) = poll!(queued.as_mut()) else {
            panic!("the waiter gets the freed slot");
        };
        assert_eq!((a.running(), a.waiting(), a.queued_bytes()), (1, 0, 0));

        // Dropped while waiting: its bytes leave the queue too.
        {
            let mut gone = pin!(a.enter("Segment", 1000));
            assert!(poll!(gone.as_mut()).is_pending());
            assert_eq!((a.waiting(), a.queued_bytes()), (1, 1000));
        }
        assert_eq!((a.waiting(), a.queued_bytes()), (0, 0));

        let mut again = pin!(a.enter("Segment", 1000));
        assert!(poll!(again.as_mut()).is_pending(), "room for it again");
        assert_eq!(a.queued_bytes(), 1000);
        drop(second);
        assert!(matches!(poll!(again.as_mut()), Poll::Ready(Ok(_))));
        assert_eq!(a.queued_bytes(), 0);
    }

    /// A free slot admits a call whatever its size; with none free, a call
    /// larger than the whole budget is refused, saying so.
    #[tokio::test]
    async fn a_free_slot_admits_any_size_and_the_queue_refuses_one_above_its_budget() {
        let a = Admission::new(1, 4, 1000);
        let first = a.enter("Locate", usize::MAX).await.expect("a free slot");
        let refused = refused_at_once(&a, "Locate", 1001).await;
        assert_eq!(refused.code(), tonic::Code::ResourceExhausted);
        let message = refused.message();
        assert!(
            message.contains("its 1001 bytes of cloud are more than the whole --locate-queue-bytes budget of 1000"),
            "{message}"
        );
        assert_eq!((a.waiting(), a.queued_bytes()), (0, 0));
        drop(first);
        drop(
            a.enter("Locate", 1001)
                .await
                .expect("the slot is free again"),
        );

        // A budget of 0: no call with a cloud may wait, but a free slot
        // still admits.
        let none = Admission::new(1, 4, 0);
        let _held = none.enter("Locate", 5000).await.expect("a free slot");
        refused_at_once(&none, "Locate", 1).await;
    }

    /// Many callers at once on two threads: the queued bytes never pass the
    /// budget, and every count comes back to 0 however the calls ended.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn concurrent_callers_leak_no_bytes() {
        let a = Arc::new(Admission::new(1, 8, 1000));
        let calls: Vec<_> = (0..64_usize)
            .map(|i| {
                let a = a.clone();
                tokio::spawn(async move {
                    let bytes = 100 + (i * 37) % 400;
                    let entered = a.enter("Locate", bytes).await;
                    assert!(a.queued_bytes() <= 1000);
                    if let Ok(permit) = entered {
                        tokio::task::yield_now().await;
                        drop(permit);
                    }
                })
            })
            .collect();
        for (i, call) in calls.into_iter().enumerate() {
            if i % 5 == 0 {
                call.abort();
                let _ = call.await;
            } else {
                call.await.expect("no caller panicked");
            }
        }
        assert_eq!((a.running(), a.waiting(), a.queued_bytes()), (0, 0, 0));
    }

    #[test]
    fn the_flag_rises_only_when_dropped_unfinished() {
        let (guard, flag) = CancelOnDrop::new();
        guard.finish();
        assert!(!flag.is_raised());
        let (guard, flag) = CancelOnDrop::new();
        drop(guard);
        assert!(flag.is_raised());
    }
}
