//! Admission of the CPU-heavy calls (Locate, Segment): a few run at once, a
//! bounded queue waits, and the rest are refused at once with
//! RESOURCE_EXHAUSTED, so a burst of clouds cannot pile up unbounded work
//! and every caller learns quickly whether it will be served.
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
    waiting: AtomicUsize,
}

/// Decrements the waiting count however the wait ends (granted, or the
/// future dropped).
struct Waiting<'a>(&'a AtomicUsize);

impl Drop for Waiting<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Admission {
    /// `slots` calls at once (at least 1), `queue` more waiting.
    #[must_use]
    pub fn new(slots: usize, queue: usize) -> Self {
        Self {
            slots: Arc::new(Semaphore::new(slots.max(1))),
            total: slots.max(1),
            queue,
            waiting: AtomicUsize::new(0),
        }
    }

    /// A slot for `what`: at once if one is free, after a wait in the queue
    /// if it has room, else RESOURCE_EXHAUSTED.
    pub async fn enter(&self, what: &str) -> Result<OwnedSemaphorePermit, Status> {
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
        self.slots
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| Status::unavailable(format!("{what}: the server is shutting down")))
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
    use super::*;

    #[tokio::test]
    async fn slots_then_the_queue_then_refusal() {
        let a = Arc::new(Admission::new(1, 1));
        let first = a.enter("Locate").await.expect("a free slot");
        assert_eq!(a.running(), 1);
        // The second waits in the queue…
        let queued = {
            let a = a.clone();
            tokio::spawn(async move { a.enter("Locate").await.map(drop) })
        };
        while a.waiting() == 0 {
            tokio::task::yield_now().await;
        }
        // …and the third finds the queue full.
        let refused = a.enter("Locate").await.expect_err("the queue is full");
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
        let a = Arc::new(Admission::new(1, 1));
        let _first = a.enter("Segment").await.expect("a free slot");
        let waiter = {
            let a = a.clone();
            tokio::spawn(async move { a.enter("Segment").await.map(drop) })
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
            tokio::spawn(async move { a.enter("Segment").await.map(drop) })
        };
        while a.waiting() == 0 {
            tokio::task::yield_now().await;
        }
        again.abort();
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
