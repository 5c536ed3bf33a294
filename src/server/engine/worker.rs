//! Model workers: OS threads, each owning a pipeline, that pop batches and run them.
//!
//! A panic in the pipeline is caught and answers every job of that batch; the worker is then
//! replaced by a fresh thread with a freshly built pipeline (the panic may have left the old
//! one, or thread-local state, half-updated).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::batcher::triage;
use super::job::{Job, JobError, JobOutput};
use super::queue::JobQueue;
use crate::model::{ItemError, ItemOutput, Pipeline, PipelineFactory, PreparedItem};
use crate::server::metrics::{Metrics, Refusal};

/// Batch formation limits.
#[derive(Debug, Clone, Copy)]
pub struct BatchPolicy {
    pub max_batch_size: usize,
    pub max_wait: Duration,
}

/// What every worker thread shares.
pub struct WorkerPool {
    queue: Arc<JobQueue<Job>>,
    factory: Arc<dyn PipelineFactory>,
    metrics: Arc<Metrics>,
    policy: BatchPolicy,
    alive: AtomicUsize,
    handles: Mutex<Vec<JoinHandle<()>>>,
    /// Recent model time per item (nanoseconds, a moving average; 0 until the first batch).
    item_cost_ns: AtomicU64,
}

impl WorkerPool {
    pub fn start(
        workers: usize,
        queue: Arc<JobQueue<Job>>,
        factory: Arc<dyn PipelineFactory>,
        metrics: Arc<Metrics>,
        policy: BatchPolicy,
    ) -> anyhow::Result<Arc<Self>> {
        let pool = Arc::new(WorkerPool {
            queue,
            factory,
            metrics,
            policy,
            alive: AtomicUsize::new(0),
            handles: Mutex::new(Vec::new()),
            item_cost_ns: AtomicU64::new(0),
        });
        // Build every pipeline before serving, so a model that cannot load stops the start.
        for id in 0..workers {
            let pipeline = pool
                .factory
                .build(id)
                .map_err(|e| e.context(format!("building the pipeline of worker {id}")))?;
            Arc::clone(&pool).spawn(id, pipeline)?;
        }
        Ok(pool)
    }

    pub fn alive(&self) -> usize {
        self.alive.load(Ordering::SeqCst)
    }

    fn spawn(self: Arc<Self>, id: usize, pipeline: Box<dyn Pipeline>) -> std::io::Result<()> {
        self.alive.fetch_add(1, Ordering::SeqCst);
        let pool = Arc::clone(&self);
        let spawned = std::thread::Builder::new()
            .name(format!("lkalert-worker-{id}"))
            .spawn(move || pool.run(id, pipeline));
        match spawned {
            Ok(handle) => {
                self.handles
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .push(handle);
                Ok(())
            }
            Err(e) => {
                self.alive.fetch_sub(1, Ordering::SeqCst);
                Err(e)
            }
        }
    }

    /// Waits for every worker (replacements included) to exit after the queue was closed.
    pub fn join(&self) {
        loop {
            let handle = self.handles.lock().unwrap_or_else(|e| e.into_inner()).pop();
            match handle {
                Some(h) => {
                    let _ = h.join();
                }
                None => return,
            }
        }
    }

    fn run(self: Arc<Self>, id: usize, mut pipeline: Box<dyn Pipeline>) {
        let policy = self.policy;
        while let Some(jobs) = self.queue.pop_batch(policy.max_batch_size, policy.max_wait) {
            self.metrics.queue_depth.set(self.queue.depth() as i64);
            if !self.run_batch(pipeline.as_mut(), jobs) {
                tracing::error!(worker = id, "model panicked; replacing the worker");
                drop(pipeline);
                self.metrics.worker_restarts.inc();
                self.alive.fetch_sub(1, Ordering::SeqCst);
                self.replace(id);
                return;
            }
        }
        self.alive.fetch_sub(1, Ordering::SeqCst);
    }

    /// Starts a new worker `id` with a new pipeline. On failure the pool runs one worker
    /// short, which `/readyz` reports.
    fn replace(self: &Arc<Self>, id: usize) {
        let started = self
            .factory
            .build(id)
            .and_then(|pipeline| Ok(Arc::clone(self).spawn(id, pipeline)?));
        if let Err(e) = started {
            tracing::error!(worker = id, error = %format!("{e:#}"), "could not replace the worker");
        }
    }

    /// Runs one popped batch; false when the pipeline panicked.
    fn run_batch(&self, pipeline: &mut dyn Pipeline, jobs: Vec<Job>) -> bool {
        let started = Instant::now();
        // Work that cannot be answered in time even alone is not started: running it would
        // only spend the model on an answer nobody gets, and delay the work behind it.
        let sorted = triage(jobs, started, self.item_cost());
        for _ in 0..sorted.abandoned {
            self.metrics.refuse(Refusal::Cancelled);
        }
        // The 504 is counted where it is answered (the HTTP handler), not here.
        for job in sorted.expired {
            let _ = job.reply.send(Err(JobError::DeadlineExceeded));
        }
        if sorted.run.is_empty() {
            return true;
        }
        let (items, waiting): (Vec<PreparedItem>, Vec<Waiting>) = sorted
            .run
            .into_iter()
            .map(|job| {
                let queue_ms = ms_between(job.enqueued, started);
                let waiting = Waiting {
                    reply: job.reply,
                    queue_ms,
                };
                (job.item, waiting)
            })
            .unzip();
        let batch_size = items.len();
        self.metrics.batch_size.observe(batch_size as f64);
        for w in &waiting {
            self.metrics.observe_stage("queue", w.queue_ms);
        }
        let results = catch_unwind(AssertUnwindSafe(|| pipeline.run_batch(&items)));
        match results {
            Ok(results) => {
                self.learn_item_cost(started.elapsed(), batch_size);
                let results = fit_results(results, batch_size);
                self.record(&results);
                for (w, result) in waiting.into_iter().zip(results) {
                    let answer = result
                        .map(|output| JobOutput {
                            output,
                            queue_ms: w.queue_ms,
                            batch_size,
                        })
                        .map_err(JobError::Item);
                    let _ = w.reply.send(answer);
                }
                true
            }
            Err(_) => {
                let ids: Vec<_> = items.iter().map(|i| i.request_id).collect();
                for w in waiting {
                    let _ = w.reply.send(Err(JobError::WorkerPanic {
                        batch_request_ids: ids.clone(),
                    }));
                }
                false
            }
        }
    }

    /// The model time one item takes, from recent batches.
    fn item_cost(&self) -> Duration {
        Duration::from_nanos(self.item_cost_ns.load(Ordering::Relaxed))
    }

    /// Folds a finished batch into the per-item cost (weight 1/4 for the newest batch).
    fn learn_item_cost(&self, elapsed: Duration, batch_size: usize) {
        let per_item = (elapsed.as_nanos() / batch_size.max(1) as u128) as u64;
        let old = self.item_cost_ns.load(Ordering::Relaxed);
        let new = if old == 0 {
            per_item
        } else {
            (3 * old + per_item) / 4
        };
        self.item_cost_ns.store(new, Ordering::Relaxed);
    }

    fn record(&self, results: &[Result<ItemOutput, ItemError>]) {
        let outputs: Vec<&ItemOutput> = results.iter().filter_map(|r| r.as_ref().ok()).collect();
        self.metrics.samples_done(outputs.len());
        if let Some(first) = outputs.first() {
            // Stages run once per batch: record the batch's stage times once.
            let t = first.timings;
            for (stage, ms) in [
                ("guidance", t.guidance),
                ("vision", t.vision),
                ("prefill", t.prefill),
                ("generate", t.generate),
            ] {
                self.metrics.observe_stage(stage, ms);
            }
        }
        for out in outputs {
            let outcome = if out.alert { "alert" } else { "no_alert" };
            self.metrics.alerts.with_label_values(&[outcome]).inc();
        }
    }
}

struct Waiting {
    reply: tokio::sync::oneshot::Sender<super::job::JobResult>,
    queue_ms: f64,
}

/// A pipeline that breaks the one-result-per-item contract fails every item rather than
/// answering the wrong requests.
fn fit_results(
    results: Vec<Result<ItemOutput, ItemError>>,
    expected: usize,
) -> Vec<Result<ItemOutput, ItemError>> {
    if results.len() == expected {
        return results;
    }
    let err = ItemError::Model(format!(
        "the pipeline returned {} results for a batch of {expected}",
        results.len()
    ));
    vec![Err(err); expected]
}

pub fn ms_between(from: Instant, to: Instant) -> f64 {
    to.saturating_duration_since(from).as_secs_f64() * 1000.0
}
