//! A queued unit of work and the answer it gets.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::oneshot;
use uuid::Uuid;

use crate::model::{ItemError, ItemOutput, PreparedItem};

/// Why the engine answered without a model output.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobError {
    #[error(transparent)]
    Item(#[from] ItemError),
    /// The deadline passed while the job waited; it was not started.
    #[error("the deadline passed before a worker could start this request")]
    DeadlineExceeded,
    /// A newer frame of the same vehicle replaced this one before a worker started it.
    #[error("a newer frame of the same vehicle replaced this one before it was started")]
    Superseded { by: Uuid, timestamp: f64 },
    /// The last model worker stopped while this job waited: nothing will run it.
    #[error("no model worker is alive")]
    NoWorkers,
    /// The model panicked on this job, run alone (after its batch failed).
    #[error("the model failed on this request")]
    WorkerPanic {
        /// The requests that failed together: only this one, since a failed batch is re-run
        /// item by item.
        batch_request_ids: Vec<Uuid>,
    },
}

/// A model answer with what the engine measured around it.
#[derive(Debug, Clone)]
pub struct JobOutput {
    pub output: ItemOutput,
    /// Time from enqueue to the batch start, ms.
    pub queue_ms: f64,
    pub batch_size: usize,
}

pub type JobResult = Result<JobOutput, JobError>;

pub struct Job {
    pub item: PreparedItem,
    /// The server's own key for the job when a vehicle stream may withdraw it (request ids
    /// come from clients and need not be unique).
    pub key: Option<u64>,
    /// Set by the requester when it stopped waiting because the server answered it another
    /// way (degraded, shutting down): then a closed reply is not a client that left.
    pub settled: Settle,
    pub deadline: Instant,
    /// Its place in the queue (≤ `deadline`; earlier when it took over a replaced job's).
    pub place: Instant,
    pub enqueued: Instant,
    /// When admission expects it answered at the latest (see `admission`).
    pub promised: Option<Instant>,
    pub reply: oneshot::Sender<JobResult>,
}

impl super::queue::Queued for Job {
    fn deadline(&self) -> Instant {
        self.deadline
    }
    fn place(&self) -> Instant {
        self.place
    }
    fn enqueued(&self) -> Instant {
        self.enqueued
    }
    fn promised(&self) -> Option<Instant> {
        self.promised
    }
    fn is_dead(&self, now: Instant) -> bool {
        self.deadline <= now || self.is_abandoned()
    }
}

impl Job {
    /// The requester went away (client disconnect, or its own deadline timer fired).
    pub fn is_abandoned(&self) -> bool {
        self.reply.is_closed()
    }
}

/// Shared by a job and its requester: whether the requester was answered another way.
#[derive(Clone, Default)]
pub struct Settle(Arc<AtomicBool>);

impl Settle {
    /// Call before dropping the answer's receiver when the request was answered otherwise.
    pub fn answered_otherwise(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    pub fn is_answered_otherwise(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}
