//! The alerting HTTP service.
//!
//! request → [`api`] (routes, auth, request id, metrics) → [`validation`] (decode, limits, CAN
//! checks) → [`engine`] (bounded queue, dynamic batcher, worker pool) → [`crate::model::Pipeline`]
//! (the seam; the real one, `lkalert::pipeline`, runs LaneNet guidance, then the VLM) → JSON
//! answer. [`config`] holds the knobs; [`metrics`] what is measured at each hop. The service
//! knows the model only through [`crate::model`]: it never loads a pack itself.

pub mod api;
pub mod config;
pub mod degraded;
pub mod engine;
pub mod guidance_tier;
pub mod metrics;
pub mod streams;
pub mod validation;

use std::future::IntoFuture;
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
    /// Per-vehicle streams: newest frame wins, smoothed alerts.
    pub streams: Arc<streams::Streams>,
    /// LaneNet alone for degraded guided requests; `None` when off or the pack is unguided.
    pub guidance_tier: Option<guidance_tier::GuidanceTier>,
    /// This replica's name, sent in every answer's `X-Lkalert-Replica` header.
    pub replica: axum::http::HeaderValue,
    draining: AtomicBool,
    /// Turns true near the end of the grace period: whatever still waits for an answer is
    /// answered 503 `shutting-down` then, so no accepted request is left without an answer.
    giving_up: watch::Sender<bool>,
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
        let guidance_tier = match config
            .guidance_tier_threads
            .resolve(model.lanenet_is_random())
        {
            0 => None,
            threads => match factory.guidance_runner(threads) {
                None => None,
                Some(runner) => Some(guidance_tier::GuidanceTier::start(
                    runner.context("starting the guidance tier")?,
                    threads,
                    Arc::clone(&metrics),
                    Some(guidance_tier::warm_up_frame()),
                )?),
            },
        };
        let engine = Engine::start(
            factory,
            config.workers,
            config.queue_capacity,
            policy,
            admission_policy(&config),
            Arc::clone(&metrics),
        )
        .context("starting the model workers")?;
        let validator = Validator::new(&config, model.clone(), prompt);
        let body_budget = api::body::BodyBudget::new(
            config.max_inflight_body_bytes,
            config.max_body_bytes,
            config.retry_after_s,
        );
        let smoothing = config.smoothing(&model);
        if smoothing.off > smoothing.on {
            anyhow::bail!(
                "the vehicle alert would turn off at {} above where it turns on at {}: set the pack's `alert.alert_off` at most its `alert_on` (default: `alert.threshold`)",
                smoothing.off,
                smoothing.on
            );
        }
        let streams = Arc::new(streams::Streams::new(
            smoothing,
            config.max_vehicles,
            Duration::from_secs(config.vehicle_idle_s),
            Arc::clone(&metrics),
        ));
        let replica = replica_name(config.replica_id.as_deref());
        Ok(AppState {
            body_budget,
            streams,
            guidance_tier,
            replica,
            config,
            engine,
            metrics,
            validator,
            model,
            draining: AtomicBool::new(false),
            giving_up: watch::channel(false).0,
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
            max_latency_factor: admission_policy(c).latency_factor,
            degraded: c.degraded,
        }
    }

    pub fn stream_settings(&self) -> api::types::StreamSettings {
        let s = self.streams.smoothing();
        api::types::StreamSettings {
            smoothing_window_s: s.window_s,
            alert_on: s.on,
            alert_off: s.off,
            max_vehicles: self.config.max_vehicles,
            vehicle_idle_s: self.config.vehicle_idle_s,
        }
    }

    /// Resolves once the shutdown gives up on the work still waiting (see
    /// [`AppState::giving_up`]); never, while the service runs normally.
    pub async fn given_up(&self) {
        let mut giving_up = self.giving_up.subscribe();
        let _ = giving_up.wait_for(|g| *g).await;
    }
}

/// Admission's limits besides the deadline, from the settings (a factor of 0 is off).
fn admission_policy(config: &ServerConfig) -> engine::AdmissionPolicy {
    engine::AdmissionPolicy {
        latency_factor: (config.max_latency_factor > 0.0).then_some(config.max_latency_factor),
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

/// Serves until `signal` turns true, then shuts down within one grace period G:
///
/// 1. unready (`unready_before_close_ms`): `/readyz` answers 503 so load balancers stop routing
///    here, while requests are still accepted and served;
/// 2. closing: the listener closes and the queue refuses new work (503 `shutting-down`); queued
///    and running work goes on;
/// 3. giving up, in the last fifth of G (at most 3 s): whatever is still unanswered is answered
///    503 `shutting-down`, and the workers drop the batch rows nobody waits for any more;
/// 4. at G at the latest this returns, even if a worker is stuck in the model; the process
///    exits without it (its thread is not joined, and no runtime task waits on it).
async fn serve(
    listener: TcpListener,
    state: Arc<AppState>,
    signal: watch::Receiver<bool>,
) -> Result<()> {
    let grace = Duration::from_secs(state.config.grace_period_s);
    let unready = Duration::from_millis(state.config.unready_before_close_ms);
    let last_phase = (grace / 5).min(Duration::from_secs(3));
    let app = api::router(Arc::clone(&state));

    let stopping = {
        let mut signal = signal.clone();
        async move {
            let _ = signal.wait_for(|stop| *stop).await;
        }
    };
    // What `with_graceful_shutdown` waits for before it closes the listener: the unready phase.
    let close_state = Arc::clone(&state);
    let mut close_signal = signal.clone();
    let close = async move {
        let _ = close_signal.wait_for(|stop| *stop).await;
        close_state.draining.store(true, Ordering::SeqCst);
        tracing::info!(?unready, "shutting down: unready, still serving");
        tokio::time::sleep(unready).await;
        tracing::info!("shutting down: listener closed, finishing accepted work");
        close_state.engine.close();
    };
    let server = axum::serve(listener, app).with_graceful_shutdown(close);
    let mut server = std::pin::pin!(server.into_future());

    let signalled = tokio::select! {
        served = &mut server => {
            // The server ended without a signal: an accept error.
            return served.context("serving HTTP");
        }
        () = stopping => tokio::time::Instant::now(),
    };
    let give_up_at = signalled + grace - last_phase;
    let end_at = signalled + grace;
    tokio::select! {
        served = &mut server => served.context("serving HTTP")?,
        () = tokio::time::sleep_until(give_up_at) => {
            tracing::warn!(?grace, "grace period nearly over: answering what still waits with 503");
            state.draining.store(true, Ordering::SeqCst);
            state.engine.close();
            state.giving_up.send_replace(true);
            if tokio::time::timeout_at(end_at, &mut server).await.is_err() {
                tracing::warn!("connections still open at the end of the grace period; closing them");
            }
        }
    }

    // Join the workers from a plain thread: a stuck worker must not hold a runtime thread,
    // which dropping the runtime would wait for.
    let (joined, workers_gone) = tokio::sync::oneshot::channel();
    let workers = Arc::clone(&state);
    std::thread::Builder::new()
        .name("lkalert-join".into())
        .spawn(move || {
            workers.engine.join();
            let _ = joined.send(());
        })
        .context("starting the worker join thread")?;
    if tokio::time::timeout_at(end_at, workers_gone).await.is_err() {
        state.giving_up.send_replace(true);
        tracing::warn!(
            "a worker is still running at the end of the grace period; exiting without it"
        );
    }
    tracing::info!("shut down");
    Ok(())
}

/// The configured replica id, else the host name (a pod's or container's name), else
/// `lkalert`: what tells replicas apart behind a balancer.
fn replica_name(configured: Option<&str>) -> axum::http::HeaderValue {
    let host = || {
        std::fs::read_to_string("/proc/sys/kernel/hostname")
            .ok()
            .or_else(|| std::env::var("HOSTNAME").ok())
    };
    configured
        .map(str::to_string)
        .or_else(host)
        .and_then(|name| axum::http::HeaderValue::from_str(name.trim()).ok())
        .filter(|v| !v.is_empty())
        .unwrap_or_else(|| axum::http::HeaderValue::from_static("lkalert"))
}
