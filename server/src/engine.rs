//! The service's domain core: owns the store and the writer, and answers the
//! domain questions the gRPC layer asks. It knows nothing of gRPC.

use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use crate::events::{EventId, PoseEvent, StoredEvent};
use crate::store::writer::EventWriter;
use crate::store::{EventPage, EventQuery, SledStore, Store, StoreError};

/// Why a domain request failed. The gRPC layer maps each to one status code.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// What the engine needs at start.
#[derive(Clone, Debug)]
pub struct EngineConfig {
    pub data_dir: std::path::PathBuf,
}

pub struct Engine {
    store: Arc<dyn Store>,
    writer: Mutex<Option<EventWriter>>,
    writer_thread: Mutex<Option<JoinHandle<()>>>,
}

impl Engine {
    /// Opens the store and starts the writer.
    pub fn open(config: &EngineConfig) -> Result<Self, EngineError> {
        let store: Arc<dyn Store> = Arc::new(SledStore::open(&config.data_dir)?);
        let (writer, thread) = EventWriter::spawn(store.clone(), |_events: &[StoredEvent]| {});
        Ok(Self {
            store,
            writer: Mutex::new(Some(writer)),
            writer_thread: Mutex::new(Some(thread)),
        })
    }

    fn writer(&self) -> Result<EventWriter, EngineError> {
        self.writer
            .lock()
            .ok()
            .and_then(|w| w.clone())
            .ok_or(EngineError::Store(StoreError::Closed))
    }

    /// Records events durably, in order; answers with their ids.
    pub async fn record(&self, events: Vec<PoseEvent>) -> Result<Vec<EventId>, EngineError> {
        Ok(self.writer()?.append(events).await?)
    }

    pub fn list_events(&self, query: &EventQuery) -> Result<EventPage, EngineError> {
        Ok(self.store.list(query)?)
    }

    #[must_use]
    pub fn event_count(&self) -> u64 {
        self.store.event_count()
    }

    #[must_use]
    pub fn store_size(&self) -> u64 {
        self.store.size_on_disk()
    }

    /// Stops the writer once its queue is drained, then fsyncs the store.
    /// Call after the gRPC server has stopped taking requests.
    pub fn close(&self) -> Result<(), EngineError> {
        if let Ok(mut w) = self.writer.lock() {
            w.take();
        }
        let thread = self.writer_thread.lock().ok().and_then(|mut t| t.take());
        if let Some(thread) = thread {
            // Handlers still holding a writer clone finish first; the thread
            // exits when the last clone is dropped.
            let _ = thread.join();
        }
        Ok(self.store.sync()?)
    }
}
