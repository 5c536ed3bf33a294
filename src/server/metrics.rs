//! Prometheus metrics of the service, one registry per server (tests run several at once).
//!
//! Latency buckets start at 1 ms and double up to ~16 s: the alert budget is 1–3 s end to end,
//! so most of the resolution sits below a second.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts,
    Registry, TextEncoder,
};

/// How far back the recent samples-per-second gauge looks.
const SPS_WINDOW: Duration = Duration::from_secs(10);
/// Samples recorded within this span of each other share one entry, so what the gauge keeps
/// is bounded by the window, not by the rate (nor by how often `/metrics` is scraped).
const SPS_BUCKET: Duration = Duration::from_millis(100);

/// Why a request was refused before the model answered it (the `reason` label).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    QueueFull,
    Deadline,
    Invalid,
    Cancelled,
    Unauthorized,
    ShuttingDown,
    /// Admission expected the answer after the deadline.
    Overloaded,
    /// No worker is alive to run the request.
    NoWorkers,
    /// The bytes of bodies being read are at their bound.
    BodyBudget,
}

impl Refusal {
    pub fn label(self) -> &'static str {
        match self {
            Refusal::QueueFull => "queue_full",
            Refusal::Deadline => "deadline",
            Refusal::Invalid => "invalid",
            Refusal::Cancelled => "cancelled",
            Refusal::Unauthorized => "unauthorized",
            Refusal::ShuttingDown => "shutting_down",
            Refusal::Overloaded => "overloaded",
            Refusal::NoWorkers => "no_workers",
            Refusal::BodyBudget => "body_budget",
        }
    }
}

pub struct Metrics {
    registry: Registry,
    pub request_duration: HistogramVec,
    pub stage_duration: HistogramVec,
    pub batch_size: Histogram,
    pub queue_depth: IntGauge,
    pub in_flight: IntGauge,
    pub samples: IntCounter,
    samples_per_second: prometheus::Gauge,
    pub alerts: IntCounterVec,
    pub refusals: IntCounterVec,
    pub worker_restarts: IntCounter,
    pub workers_alive: IntGauge,
    /// Items dropped from a batch that was already running, by why.
    pub dropped_while_running: IntCounterVec,
    /// Frames of vehicle streams, by what became of them on entering the queue.
    pub stream_frames: IntCounterVec,
    /// Vehicles with stream state.
    pub streams_active: IntGauge,
    /// The process's resident set size, read at each scrape.
    resident_memory: IntGauge,
    /// Vehicles forgotten, by why (idle, capacity).
    pub streams_expired: IntCounterVec,
    /// Answers by the path that produced them (model, guidance_rule, can_rule).
    pub answers: IntCounterVec,
    /// Degraded answers, by why the model's answer was not used.
    pub degraded: IntCounterVec,
    /// What admission and the batcher expect a batch of one to take, by `bound`.
    batch_cost: prometheus::GaugeVec,
    recent_samples: Mutex<RecentSamples>,
}

/// Samples answered lately, in [`SPS_BUCKET`]s: `(when the bucket began, samples in it)`.
/// Pruned on every insert as well as on every render: with nobody scraping, it would
/// otherwise grow for as long as the service runs.
#[derive(Default)]
struct RecentSamples(VecDeque<(Instant, usize)>);

impl RecentSamples {
    fn add(&mut self, now: Instant, n: usize) {
        self.prune(now);
        match self.0.back_mut() {
            Some((began, count)) if now.saturating_duration_since(*began) < SPS_BUCKET => {
                *count += n
            }
            _ => self.0.push_back((now, n)),
        }
    }

    /// Drops the buckets that began before the window. A bucket is kept or dropped whole, so
    /// the rate is exact to within one bucket's samples.
    fn prune(&mut self, now: Instant) {
        while self
            .0
            .front()
            .is_some_and(|(t, _)| now.saturating_duration_since(*t) > SPS_WINDOW)
        {
            self.0.pop_front();
        }
    }

    fn per_second(&mut self, now: Instant) -> f64 {
        self.prune(now);
        let count: usize = self.0.iter().map(|(_, n)| n).sum();
        count as f64 / SPS_WINDOW.as_secs_f64()
    }
}

/// Doubling from 1 ms, with the bounds a deadline is judged by (the 2 s default deadline, the
/// 1 and 3 s edges of the alert horizon) added, so `le="2"` counts the answers in time.
fn latency_buckets() -> Vec<f64> {
    let mut b = prometheus::exponential_buckets(0.001, 2.0, 15).expect("valid bucket layout");
    b.extend([1.0, 1.5, 2.0, 3.0]);
    b.sort_by(f64::total_cmp);
    b.dedup();
    b
}

impl Metrics {
    pub fn new(max_batch_size: usize) -> Self {
        let registry =
            Registry::new_custom(Some("lkalert".into()), None).expect("a valid metric prefix");
        let request_duration = HistogramVec::new(
            HistogramOpts::new(
                "http_request_duration_seconds",
                "HTTP request latency by route and status",
            )
            .buckets(latency_buckets()),
            &["route", "status"],
        )
        .expect("valid metric");
        let stage_duration = HistogramVec::new(
            HistogramOpts::new(
                "stage_duration_seconds",
                "Latency of each stage: queue, decode, guidance, vision, prefill, generate; guidance_tier (LaneNet alone, for the guidance rule)",
            )
            .buckets(latency_buckets()),
            &["stage"],
        )
        .expect("valid metric");
        let batch_buckets = (1..=max_batch_size.max(1)).map(|b| b as f64).collect();
        let batch_size = Histogram::with_opts(
            HistogramOpts::new("batch_size", "Items per batch run by a worker")
                .buckets(batch_buckets),
        )
        .expect("valid metric");
        let queue_depth = IntGauge::new(
            "queue_depth",
            "Items queued or holding a queue place, waiting for a worker",
        )
        .expect("valid metric");
        let in_flight = IntGauge::new("in_flight_requests", "HTTP requests being handled")
            .expect("valid metric");
        let samples = IntCounter::new(
            "samples_processed_total",
            "Model answers delivered to a waiting request (as answers_total{path=\"model\"}); \
             rate() gives samples/s. An output nobody took any more (answered by the CAN rule \
             meanwhile, or its client gone) is not counted",
        )
        .expect("valid metric");
        let samples_per_second = prometheus::Gauge::new(
            "samples_per_second",
            "Model answers delivered per second over the last 10 s",
        )
        .expect("valid metric");
        let alerts = IntCounterVec::new(
            Opts::new(
                "alerts_total",
                "Model answers delivered, by outcome (alert, no_alert); the CAN rule's are in \
                 degraded_total",
            ),
            &["outcome"],
        )
        .expect("valid metric");
        let refusals = IntCounterVec::new(
            Opts::new("refusals_total", "Requests refused, by reason"),
            &["reason"],
        )
        .expect("valid metric");
        let worker_restarts = IntCounter::new(
            "worker_restarts_total",
            "Model pipelines rebuilt after a panic in the model",
        )
        .expect("valid metric");
        let resident_memory = IntGauge::new(
            "resident_memory_bytes",
            "Resident set size of the server process, read at each scrape (Linux; 0 elsewhere)",
        )
        .expect("valid metric");
        let workers_alive = IntGauge::new("workers_alive", "Model workers able to run batches")
            .expect("valid metric");
        let dropped_while_running = IntCounterVec::new(
            Opts::new(
                "dropped_while_running_total",
                "Items dropped from a running batch because nobody waited for them any more: \
                 deadline, client_gone, answered_otherwise (degraded or shutting down)",
            ),
            &["reason"],
        )
        .expect("valid metric");
        let stream_frames = IntCounterVec::new(
            Opts::new(
                "stream_frames_total",
                "Frames naming a vehicle_id: entered their vehicle's stream (queued, or answered \
                 degraded at once), superseded by a newer frame of the vehicle, refused as \
                 older than its newest answered frame within the window (stale), entered as \
                 the first of a new stream after the vehicle's clock jumped back (restarted, \
                 also counted as entered), or answered alone with the vehicle table full of \
                 streaming vehicles (untracked)",
            ),
            &["outcome"],
        )
        .expect("valid metric");
        let streams_active =
            IntGauge::new("streams_active", "Vehicles with stream state").expect("valid metric");
        let streams_expired = IntCounterVec::new(
            Opts::new(
                "streams_expired_total",
                "Vehicle stream states dropped: idle, or to stay under the vehicle cap",
            ),
            &["reason"],
        )
        .expect("valid metric");
        let answers = IntCounterVec::new(
            Opts::new(
                "answers_total",
                "Answers by the path that produced them: model (the VLM), guidance_rule and can_rule (degraded)",
            ),
            &["path"],
        )
        .expect("valid metric");
        let degraded = IntCounterVec::new(
            Opts::new(
                "degraded_total",
                "Degraded answers by why: overloaded, late, model_failure, no_workers, asked",
            ),
            &["reason"],
        )
        .expect("valid metric");
        let batch_cost = prometheus::GaugeVec::new(
            Opts::new(
                "batch_cost_seconds",
                "The engine's time for a batch of one, as admission uses it: estimate (the fit \
                 to finished batches, or the lower bound when larger; 0 before any batch), \
                 lower_bound (the longest a batch ran cut short, nobody waiting for it any \
                 more, unless one has since finished in less time; 0 when none)",
            ),
            &["bound"],
        )
        .expect("valid metric");
        let metrics = Metrics {
            registry,
            request_duration,
            stage_duration,
            batch_size,
            queue_depth,
            in_flight,
            samples,
            samples_per_second,
            alerts,
            refusals,
            worker_restarts,
            workers_alive,
            dropped_while_running,
            stream_frames,
            streams_active,
            streams_expired,
            answers,
            degraded,
            batch_cost,
            resident_memory,
            recent_samples: Mutex::new(RecentSamples::default()),
        };
        metrics.register_all();
        metrics.report_cost(None, None);
        metrics
    }

    fn register_all(&self) {
        let collectors: [Box<dyn prometheus::core::Collector>; 19] = [
            Box::new(self.request_duration.clone()),
            Box::new(self.stage_duration.clone()),
            Box::new(self.batch_size.clone()),
            Box::new(self.queue_depth.clone()),
            Box::new(self.in_flight.clone()),
            Box::new(self.samples.clone()),
            Box::new(self.samples_per_second.clone()),
            Box::new(self.alerts.clone()),
            Box::new(self.refusals.clone()),
            Box::new(self.worker_restarts.clone()),
            Box::new(self.workers_alive.clone()),
            Box::new(self.dropped_while_running.clone()),
            Box::new(self.stream_frames.clone()),
            Box::new(self.streams_active.clone()),
            Box::new(self.streams_expired.clone()),
            Box::new(self.answers.clone()),
            Box::new(self.degraded.clone()),
            Box::new(self.batch_cost.clone()),
            Box::new(self.resident_memory.clone()),
        ];
        for c in collectors {
            self.registry.register(c).expect("metric names are unique");
        }
    }

    pub fn refuse(&self, why: Refusal) {
        self.refusals.with_label_values(&[why.label()]).inc();
    }

    /// Publishes the cost a batch of one is expected to take, and its lower bound.
    pub fn report_cost(&self, estimate: Option<Duration>, lower_bound: Option<Duration>) {
        for (bound, d) in [("estimate", estimate), ("lower_bound", lower_bound)] {
            let secs = d.map_or(0.0, |d| d.as_secs_f64());
            self.batch_cost.with_label_values(&[bound]).set(secs);
        }
    }

    pub fn observe_stage(&self, stage: &str, ms: f64) {
        self.stage_duration
            .with_label_values(&[stage])
            .observe(ms / 1000.0);
    }

    /// Counts a model answer delivered to its request: the answer, the sample and its
    /// outcome, together. Counted where the answer is written rather than where the model
    /// finished, so that an output nobody takes any more (its request answered by the CAN rule
    /// meanwhile, or its client gone) is no sample: samples/s is what clients received.
    pub fn model_answered(&self, alert: bool) {
        self.answers.with_label_values(&["model"]).inc();
        self.samples_done(1);
        let outcome = if alert { "alert" } else { "no_alert" };
        self.alerts.with_label_values(&[outcome]).inc();
    }

    /// Records `n` samples for the counter and the recent-rate gauge.
    fn samples_done(&self, n: usize) {
        self.samples.inc_by(n as u64);
        let mut recent = self
            .recent_samples
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        recent.add(Instant::now(), n);
    }

    fn refresh_samples_per_second(&self) {
        let rate = self
            .recent_samples
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .per_second(Instant::now());
        self.samples_per_second.set(rate);
    }

    /// Entries the recent-rate gauge holds.
    #[cfg(test)]
    fn recent_len(&self) -> usize {
        self.recent_samples
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .0
            .len()
    }

    /// The text exposition format.
    pub fn render(&self) -> String {
        self.refresh_samples_per_second();
        (self.resident_memory).set(resident_bytes().map_or(0, |b| b as i64));
        let mut out = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut out)
            .expect("encoding metrics into memory");
        String::from_utf8(out).expect("metrics text is UTF-8")
    }
}

/// The process's resident set size, from `/proc/self/statm` (Linux); `None` elsewhere.
pub fn resident_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    // SAFETY: sysconf only reads a system constant.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    Some(pages * u64::try_from(page).ok()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_counts_and_fine_buckets() {
        let m = Metrics::new(8);
        m.refuse(Refusal::QueueFull);
        m.samples_done(3);
        m.observe_stage("queue", 0.5);
        let text = m.render();
        assert!(
            text.contains("lkalert_refusals_total{reason=\"queue_full\"} 1"),
            "{text}"
        );
        assert!(text.contains("lkalert_samples_processed_total 3"), "{text}");
        if cfg!(target_os = "linux") {
            // A test process holds at least a few MB; the value is the kernel's, not ours.
            let rss: f64 = text
                .lines()
                .find_map(|l| l.strip_prefix("lkalert_resident_memory_bytes "))
                .expect("the resident memory gauge")
                .parse()
                .unwrap();
            assert!(rss > 1e6, "{rss}");
        }
        assert!(text.contains("lkalert_samples_per_second 0.3"), "{text}");
        assert!(
            text.contains("lkalert_stage_duration_seconds_bucket{stage=\"queue\",le=\"0.001\"} 1"),
            "{text}"
        );
        assert!(
            text.contains("lkalert_batch_size_bucket{le=\"8\"}"),
            "{text}"
        );
    }

    /// Nothing scrapes `/metrics`: what the gauge keeps stays bounded however many batches
    /// are recorded.
    #[test]
    fn unscraped_samples_stay_bounded() {
        let m = Metrics::new(8);
        for _ in 0..100_000 {
            m.samples_done(1);
        }
        let most = (SPS_WINDOW.as_millis() / SPS_BUCKET.as_millis()) as usize + 1;
        assert!(m.recent_len() <= most, "{} entries", m.recent_len());
        assert!(m
            .render()
            .contains("lkalert_samples_processed_total 100000"));
    }

    /// A steady 1000 samples/s for a minute, on a clock the test drives: the buckets stay
    /// within the window's count throughout, and the rate read at the end is exact.
    #[test]
    fn the_recent_rate_is_bounded_and_exact_on_bucket_edges() {
        let start = Instant::now();
        let most = (SPS_WINDOW.as_millis() / SPS_BUCKET.as_millis()) as usize + 1;
        let mut recent = RecentSamples::default();
        for ms in 0..60_000 {
            recent.add(start + Duration::from_millis(ms), 1);
            assert!(
                recent.0.len() <= most,
                "{} buckets at {ms} ms",
                recent.0.len()
            );
        }
        // The window ends now: the buckets begun from 50 s on, 100 of 100 samples each.
        assert_eq!(recent.per_second(start + Duration::from_secs(60)), 1000.0);
        // Ten seconds of silence later, nothing is recent.
        assert_eq!(recent.per_second(start + Duration::from_secs(71)), 0.0);
        assert!(recent.0.is_empty());
    }
}
