//! The alerting HTTP service.
//!
//! request → [`api`] (routes, auth, request id, metrics) → [`validation`] (decode, limits, CAN
//! checks) → [`engine`] (bounded queue, dynamic batcher, worker pool) → [`crate::model::Pipeline`]
//! (the seam; the real one, `lkalert::pipeline`, runs LaneNet guidance, then the VLM) → JSON
//! answer. [`config`] holds the knobs; [`metrics`] what is measured at each hop. The service
//! knows the model only through [`crate::model`]: it never loads a pack itself.

pub mod api;
pub mod config;
pub mod engine;
pub mod metrics;
pub mod validation;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinHandle;

use crate::can::PromptTemplate;
use crate::model::{ModelInfo, PipelineFactory};
use api::types::{Limits, Readiness};
use config::ServerConfig;
use engine::{BatchPolicy, Engine};
use metrics::Metrics;
use validation::Validator;

/// What every handler shares.
pub struct AppState {
    pub config: ServerConfig,
    pub engine: Engine,
    pub metrics: Arc<Metrics>,
    pub validator: Validator,
    pub model: ModelInfo,
    /// Memory request bodies may hold while they are read and handled.
    pub body_budget: api::body::BodyBudget,
    draining: AtomicBool,
}

impl AppState {
    pub fn new(
        config: ServerConfig,
        factory: Arc<dyn PipelineFactory>,
        prompt: PromptTemplate,
    ) -> Result<Self> {
        config.validate()?;
        let model = factory.info();
        let metrics = Arc::new(Metrics::new(config.max_batch_size));
        let policy = BatchPolicy {
            max_batch_size: config.max_batch_size,
            max_wait: Duration::from_millis(config.max_wait_ms),
        };
        let engine = Engine::start(
            factory,
            config.workers,
            config.queue_capacity,
            policy,
            Arc::clone(&metrics),
        )
        .context("starting the model workers")?;
        let validator = Validator::new(&config, model.clone(), prompt);
        let body_budget = api::body::BodyBudget::new(
            config.max_inflight_body_bytes,
            config.max_body_bytes,
            config.retry_after_s,
        );
        Ok(AppState {
            body_budget,
            config,
            engine,
            metrics,
            validator,
            model,
            draining: AtomicBool::new(false),
        })
    }

    pub fn readiness(&self) -> Readiness {
        let draining = self.draining.load(Ordering::SeqCst);
        let workers_alive = self.engine.workers_alive();
        let occupancy = self.engine.queue_occupancy();
        let high_water = self.config.queue_high_water;
        let reason = if draining {
            Some("draining for shutdown".to_string())
        } else if workers_alive < self.config.workers {
            Some(format!(
                "{workers_alive} of {} workers are up",
                self.config.workers
            ))
        } else if occupancy >= high_water {
            Some(format!(
                "{occupancy} requests queued, at the high-water mark {high_water}"
            ))
        } else {
            None
        };
        Readiness {
            ready: reason.is_none(),
            draining,
            workers_alive,
            workers: self.config.workers,
            queue_occupancy: occupancy,
            queue_high_water: high_water,
            reason,
        }
    }

    pub fn limits(&self) -> Limits {
        let c = &self.config;
        Limits {
            workers: c.workers,
            max_batch_size: c.max_batch_size,
            max_wait_ms: c.max_wait_ms,
            queue_capacity: c.queue_capacity,
            default_deadline_ms: c.default_deadline_ms,
            max_deadline_ms: c.max_deadline_ms,
            max_body_bytes: c.max_body_bytes,
            max_image_bytes: c.max_image_bytes,
            max_image_width: c.max_image_width,
            max_image_height: c.max_image_height,
            max_image_pixels: c.max_image_pixels,
            max_batch_items: c.max_batch_items,
            default_max_new_tokens: self.validator.default_max_new_tokens,
        }
    }

    /// Readiness turns false and the queue takes no new work; accepted work still runs.
    fn begin_drain(&self) {
        self.draining.store(true, Ordering::SeqCst);
        self.engine.close();
    }
}

/// A server running on a tokio runtime.
pub struct RunningServer {
    pub addr: SocketAddr,
    pub state: Arc<AppState>,
    shutdown: watch::Sender<bool>,
    task: JoinHandle<Result<()>>,
}

impl RunningServer {
    /// Binds `config.bind` (port 0 picks a free port) and starts serving.
    pub async fn start(
        config: ServerConfig,
        factory: Arc<dyn PipelineFactory>,
        prompt: PromptTemplate,
    ) -> Result<Self> {
        let listener = TcpListener::bind(config.bind)
            .await
            .with_context(|| format!("binding {}", config.bind))?;
        let addr = listener.local_addr()?;
        let state = Arc::new(AppState::new(config, factory, prompt)?);
        let (shutdown, signal) = watch::channel(false);
        let task = tokio::spawn(serve(listener, Arc::clone(&state), signal));
        tracing::info!(%addr, model = %state.model.name, untrained = state.model.untrained, "serving");
        Ok(RunningServer {
            addr,
            state,
            shutdown,
            task,
        })
    }

    /// Starts the graceful shutdown (what SIGTERM does).
    pub fn shutdown(&self) {
        let _ = self.shutdown.send(true);
    }

    /// Waits until the server has shut down and every worker has exited.
    pub async fn wait(self) -> Result<()> {
        self.task.await.context("the server task failed")?
    }
}

/// Serves until `signal` turns true, then: readiness false, no new connections or queue
/// entries, queued and running work finished, workers joined. Each of the last two waits at
/// most the grace period; then this returns anyway, and the process exiting closes whatever
/// connection is still open.
async fn serve(
    listener: TcpListener,
    state: Arc<AppState>,
    signal: watch::Receiver<bool>,
) -> Result<()> {
    let grace = Duration::from_secs(state.config.grace_period_s);
    let app = api::router(Arc::clone(&state));
    let mut on_signal = signal.clone();
    let drain_state = Arc::clone(&state);
    let graceful = async move {
        let _ = on_signal.wait_for(|stop| *stop).await;
        tracing::info!("shutting down: draining");
        drain_state.begin_drain();
    };
    let server = axum::serve(listener, app).with_graceful_shutdown(graceful);
    let mut on_signal = signal.clone();
    let grace_over = async move {
        let _ = on_signal.wait_for(|stop| *stop).await;
        tokio::time::sleep(grace).await;
    };
    tokio::select! {
        served = server => served.context("serving HTTP")?,
        _ = grace_over => tracing::warn!(?grace, "grace period over; dropping the remaining connections"),
    }
    state.begin_drain();
    let workers = Arc::clone(&state);
    let joined = tokio::task::spawn_blocking(move || workers.engine.join());
    if tokio::time::timeout(grace, joined).await.is_err() {
        tracing::warn!("workers still running after the grace period; exiting anyway");
    }
    tracing::info!("shut down");
    Ok(())
}
