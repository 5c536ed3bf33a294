//! The engine: a bounded queue in front of a pool of model workers, with a dynamic batcher.
//!
//! request → [`Engine::reserve`] (503 when full, before any decoding) → decode/validate →
//! [`Engine::submit`] → a worker pops up to `max_batch_size` jobs or waits `max_wait` →
//! expired jobs are answered 504, abandoned ones dropped → the pipeline runs the batch.

mod batcher;
mod job;
mod queue;
mod worker;

use std::sync::Arc;
use std::time::Instant;

use tokio::sync::oneshot;

pub use job::{JobError, JobOutput, JobResult};
pub use queue::{Refused, Reservation};
pub use worker::{ms_between, BatchPolicy};

use crate::model::{PipelineFactory, PreparedItem};
use crate::server::metrics::Metrics;
use job::Job;
use queue::JobQueue;
use worker::WorkerPool;

pub struct Engine {
    queue: Arc<JobQueue<Job>>,
    pool: Arc<WorkerPool>,
    metrics: Arc<Metrics>,
}

/// A place in the queue held by a request that is still being decoded.
pub type Slot = Reservation<Job>;

impl Engine {
    pub fn start(
        factory: Arc<dyn PipelineFactory>,
        workers: usize,
        queue_capacity: usize,
        policy: BatchPolicy,
        metrics: Arc<Metrics>,
    ) -> anyhow::Result<Self> {
        let queue = JobQueue::new(queue_capacity);
        let pool = WorkerPool::start(
            workers,
            Arc::clone(&queue),
            factory,
            Arc::clone(&metrics),
            policy,
        )?;
        Ok(Engine {
            queue,
            pool,
            metrics,
        })
    }

    pub fn reserve(&self, slots: usize) -> Result<Slot, Refused> {
        self.queue.try_reserve(slots)
    }

    /// Queues one prepared item in a reserved place; the receiver gets its answer. Dropping
    /// the receiver before a worker starts the item cancels it.
    pub fn submit(
        &self,
        slot: &mut Slot,
        item: PreparedItem,
        deadline: Instant,
    ) -> oneshot::Receiver<JobResult> {
        let (reply, answer) = oneshot::channel();
        slot.push(Job {
            item,
            deadline,
            enqueued: Instant::now(),
            reply,
        });
        self.metrics.queue_depth.set(self.queue.depth() as i64);
        answer
    }

    pub fn queue_occupancy(&self) -> usize {
        self.queue.occupancy()
    }

    pub fn queue_capacity(&self) -> usize {
        self.queue.capacity()
    }

    pub fn workers_alive(&self) -> usize {
        self.pool.alive()
    }

    /// Refuses new work; queued and reserved work is still run.
    pub fn close(&self) {
        self.queue.close();
    }

    pub fn is_closed(&self) -> bool {
        self.queue.is_closed()
    }

    /// Blocks until every worker has exited (call after [`Engine::close`]).
    pub fn join(&self) {
        self.pool.join();
    }
}
