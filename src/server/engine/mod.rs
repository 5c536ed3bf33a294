//! The engine: a bounded queue in front of a pool of model workers, with a dynamic batcher.
//!
//! request → [`Engine::reserve`] (503 when full, when no worker is alive, or when the expected
//! wait would miss the deadline or the latency target; before any frame decoding) → decode/validate →
//! [`Engine::submit`] → a worker pops the earliest-deadline jobs, up to `max_batch_size` or
//! until the gather window closes → expired jobs are answered 504, abandoned ones dropped →
//! the pipeline runs the batch (a failed batch again item by item).
//!
//! # Three notions of "when"
//!
//! - The **deadline**: the client's. After it an answer is worth nothing (504, or the CAN
//!   rule's answer just before it). Hard.
//! - The **place**: where a job stands in the queue, which is earliest place first. It is the
//!   deadline, or earlier: a vehicle's frame that replaced an older one keeps the older one's
//!   place ([`Engine::withdraw`]). Never later than the deadline.
//! - The **promise**: when admission expects the answer, at the latest (`admission`): the
//!   share of the budget an estimate may use, or the latency target when nearer. Never later
//!   than the deadline. Soft: the estimate is a mean, and later arrivals with nearer places can
//!   still pass a job.
//!
//! # Invariants, and the tests named after them
//!
//! 1. Admission is one step: the backlog a request is decided on holds every request decided
//!    before it, reservations included (`admission_decides_and_reserves_in_one_step`).
//! 2. What is admitted is promised its limit, which is within its deadline
//!    (`what_is_admitted_is_promised_its_limit`).
//! 3. The estimate never falls below what a batch cut short was seen to run, until a batch as
//!    large runs to its end in less time (`a_cut_short_batch_teaches_a_lower_bound`,
//!    `a_batch_run_to_its_end_slower_than_a_bound_confirms_it`); so after one such batch on a
//!    model slower than the deadlines, requests are refused (or degraded) at once
//!    (`a_model_slower_than_every_deadline_is_answered_at_once_after_its_first_batch`), also
//!    after a request with a long enough deadline was answered in full
//!    (`a_long_deadline_answered_in_full_keeps_short_ones_answered_at_once`).
//! 4. An idle engine refuses only on what it has seen (a lower bound), and lets a probe through
//!    now and then: no estimate refuses everything for good
//!    (`an_idle_engine_refuses_only_on_what_it_has_seen`,
//!    `a_cost_learnt_too_high_does_not_refuse_for_good`).
//! 5. A dead job (deadline passed, or nobody waiting) holds no place and counts in no backlog
//!    from the first look at the queue after its death (`a_dead_item_holds_no_place`,
//!    `dead_jobs_free_their_place_at_once`).
//! 6. Jobs leave in place order (`items_leave_in_place_order`).
//! 7. Waiting for company never makes a job miss its promise or deadline
//!    (`gathering_never_outlasts_an_items_budget`).
//! 8. A joiner never breaks a commitment (promise or deadline) its batch still keeps without
//!    it, and a batch with a late job still takes joiners that save time
//!    (`a_joiner_never_breaks_a_commitment_that_can_still_be_kept`,
//!    `a_late_batch_takes_in_joiners_that_save_time`).
//! 9. No work is started that cannot end by its deadline, unless the worker would idle
//!    otherwise (`no_work_starts_that_cannot_end_by_its_deadline`).
//!
//! Who keeps what: `admission` (1, 2, 4) decides under the queue's lock, `queue` (5-8)
//! orders, gathers and forms batches, the batcher (9) triages a popped batch, and the worker
//! (3) teaches the cost model what each batch showed, before it stops counting as running.

mod admission;
mod batcher;
mod cost;
mod job;
mod queue;
mod worker;

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

pub use admission::{AdmissionPolicy, Backlog, Limit, WouldMiss};
pub use cost::CostModel;
pub use job::{JobError, JobOutput, JobResult, Settle};
pub use queue::Reservation;
pub use worker::{ms_between, BatchPolicy};

/// Why a request was not admitted.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Refused {
    #[error("the queue is full")]
    Full { retry_after: Duration },
    #[error("the service is shutting down")]
    Closed,
    #[error("no model worker is alive")]
    NoWorkers,
    #[error("the expected wait would miss the deadline or the latency target")]
    WouldMiss(WouldMiss),
}

use crate::model::{PipelineFactory, PreparedItem};
use crate::server::metrics::Metrics;
use job::Job;
use queue::{JobQueue, RefusedWith, Undertaker};
use worker::WorkerPool;

pub struct Engine {
    queue: Arc<JobQueue<Job>>,
    pool: Arc<WorkerPool>,
    admission: AdmissionPolicy,
}

/// See [`Engine::activity`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Activity {
    /// Batches the workers have started so far.
    pub batches_started: u64,
    /// A batch is running, or an item is queued or holds a place.
    pub busy: bool,
}

/// A place in the queue held by a request that is still being decoded.
pub type Slot = Reservation<Job>;

impl Engine {
    pub fn start(
        factory: Arc<dyn PipelineFactory>,
        workers: usize,
        queue_capacity: usize,
        policy: BatchPolicy,
        admission: AdmissionPolicy,
        metrics: Arc<Metrics>,
    ) -> anyhow::Result<Self> {
        let queue = JobQueue::with_hooks(
            queue_capacity,
            Some(metrics.queue_depth.clone()),
            Some(undertaker(Arc::clone(&metrics))),
        );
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
            admission,
        })
    }

    /// Reserves `slots` places for items that must be answered by `deadline`: decided and
    /// reserved in one step (invariant 5 of the module notes).
    pub fn reserve(&self, slots: usize, deadline: Instant) -> Result<Slot, Refused> {
        if self.queue.is_closed() {
            return Err(Refused::Closed);
        }
        if self.pool.alive() == 0 {
            return Err(Refused::NoWorkers);
        }
        let now = Instant::now();
        let budget = deadline.saturating_duration_since(now);
        let cost = self.pool.cost();
        let decided = self
            .queue
            .try_reserve_with(slots, |occupancy| -> Result<_, WouldMiss> {
                let backlog = self.pool.backlog(occupancy);
                let promised = backlog.admit(slots, budget, self.admission, cost)?;
                Ok(now.checked_add(promised))
            });
        decided.map_err(|e| match e {
            RefusedWith::Decided(miss) => Refused::WouldMiss(miss),
            RefusedWith::Queue(queue::Refused::Closed) => Refused::Closed,
            // A hint: read apart from the decision, which is no matter.
            RefusedWith::Queue(queue::Refused::Full) => Refused::Full {
                retry_after: (self.pool.backlog(self.queue.occupancy())).retry_after(cost),
            },
        })
    }

    /// Queues one prepared item in a reserved place; the receiver gets its answer. Dropping
    /// the receiver before a worker starts the item cancels it (call
    /// [`Settle::answered_otherwise`] first when the request was answered some other way).
    /// `place`: stand in the queue there when it is before `deadline` (the place of a job it
    /// replaces, from [`Engine::withdraw`]); `key`: the key `withdraw` finds it by.
    pub fn submit(
        &self,
        slot: &mut Slot,
        item: PreparedItem,
        deadline: Instant,
        place: Option<Instant>,
        key: Option<u64>,
    ) -> (oneshot::Receiver<JobResult>, Settle) {
        let (reply, answer) = oneshot::channel();
        let settle = Settle::default();
        slot.push(Job {
            item,
            key,
            settled: settle.clone(),
            deadline,
            place: place.map_or(deadline, |p| p.min(deadline)),
            enqueued: Instant::now(),
            promised: slot.promised,
            reply,
        });
        (answer, settle)
    }

    /// Answers the queued job of `key` with `why` instead of running it, and returns its
    /// place in the queue; `None` when it is no longer queued (a worker has started it, or it
    /// was answered).
    pub fn withdraw(&self, key: u64, why: JobError) -> Option<Instant> {
        let job = self.queue.remove_where(|job| job.key == Some(key))?;
        let place = job.place;
        let _ = job.reply.send(Err(why));
        Some(place)
    }

    /// What the engine has done and is doing: for work that should wait until it is idle (the
    /// allocator's release of freed memory, `cli::allocator`).
    pub fn activity(&self) -> Activity {
        Activity {
            batches_started: self.pool.batches_started(),
            busy: self.queue.occupancy() > 0 || self.pool.is_running(),
        }
    }

    /// Items queued or reserved (by requests still decoding).
    pub fn queue_occupancy(&self) -> usize {
        self.queue.occupancy()
    }

    /// Items queued for a worker (reservations not counted).
    pub fn queue_depth(&self) -> usize {
        self.queue.depth()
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

/// Answers a job that died in the queue (see `queue`) as the batcher would have on popping
/// it: past its deadline, 504 (the handler may have answered already); abandoned, counted as
/// cancelled unless the server answered it another way.
fn undertaker(metrics: Arc<Metrics>) -> Undertaker<Job> {
    Box::new(move |job: Job| {
        let now = Instant::now();
        if job.deadline <= now {
            metrics.observe_stage("queue", ms_between(job.enqueued, now));
            let _ = job.reply.send(Err(JobError::DeadlineExceeded));
        } else if !job.settled.is_answered_otherwise() {
            metrics.refuse(crate::server::metrics::Refusal::Cancelled);
        }
    })
}
