//! Shared by the server integration tests: a test pipeline (not a model: it derives its answer
//! from the lane-line probabilities so tests can predict it), a server launcher, and real
//! OpenLKA frames with CAN snapshots from their clip's CSV.
#![allow(dead_code)]

use std::io::Cursor;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use base64::Engine as _;
use image::{ImageFormat, Luma, RgbImage};
use lkalert::can::{CanSnapshot, Clip, PromptTemplate};
use lkalert::model::{
    GuidanceOutput, GuidanceRunner, GuidanceSummary, ItemError, ItemOutput, ModelInfo, Pipeline,
    PipelineFactory, PreparedItem, StageTimings, Wanted,
};
use lkalert::server::config::ServerConfig;
use lkalert::server::RunningServer;
use serde_json::Value;

pub const CLIP: &str = "../shared/data/openlka-failure-sample/CHEVROLET_SILVERADO/dc7716b32bf25574/0000006c--f420f7aa12/1--2";
pub const CLIP_68_COLUMNS: &str = "../shared/data/openlka-failure-sample/CHEVROLET_SILVERADO_1500_2020/dc7716b32bf25574/2024-02-03--00-17-20/1--5";

/// A vehicle id that makes the test pipeline panic on the batch holding it.
pub const PANIC_VEHICLE: &str = "panic-please";

/// A vehicle id whose item the test pipeline fails with a model error carrying
/// [`MODEL_ERROR_SECRET`], as a real model's error chain carries file paths.
pub const MODEL_ERROR_VEHICLE: &str = "model-error-please";
pub const MODEL_ERROR_SECRET: &str = "/opt/models/fleet-7/vlm.safetensors";

/// Knobs and records of the test pipeline, shared with the test.
#[derive(Default)]
pub struct Controls {
    /// While true, a batch waits in the pipeline (to fill the queue behind it).
    held: Mutex<bool>,
    released: Condvar,
    /// While held, drop the items nobody waits for any more (as the real pipeline does between
    /// decoding steps), ending the batch once none is left.
    pub drop_unwanted: std::sync::atomic::AtomicBool,
    /// Items the pipeline dropped that way.
    pub items_dropped: AtomicUsize,
    /// Extra time each batch takes.
    pub batch_delay: Mutex<Duration>,
    /// Extra time each item of a batch takes (a batch of n: n times this).
    pub item_delay: Mutex<Duration>,
    pub batches_started: AtomicUsize,
    /// Batches the pipeline returned from (not those it panicked on).
    pub batches_finished: AtomicUsize,
    /// Pipelines built: one per worker, plus one per rebuild after a panic.
    pub pipelines_built: AtomicUsize,
    /// When set, building more pipelines than this fails (a model that cannot be reloaded).
    pub build_limit: Mutex<Option<usize>>,
    /// Sizes of the batches run, and the vehicle ids of every item run.
    pub batch_sizes: Mutex<Vec<usize>>,
    pub vehicles_run: Mutex<Vec<Option<String>>>,
    /// When set before the server starts, the factory gives the guidance tier a runner that
    /// answers every frame with these numbers.
    pub tier_summary: Mutex<Option<GuidanceSummary>>,
    /// Frames the guidance tier's runner ran.
    pub tier_runs: AtomicUsize,
    /// Time the guidance tier's runner takes per frame.
    pub tier_delay: Mutex<Duration>,
}

impl Controls {
    pub fn hold(&self) {
        *self.held.lock().unwrap() = true;
    }

    pub fn release(&self) {
        *self.held.lock().unwrap() = false;
        self.released.notify_all();
    }

    /// Waits (bounded) until `n` batches have started.
    pub async fn wait_batches_started(&self, n: usize) {
        wait_until(|| self.batches_started.load(Ordering::SeqCst) >= n).await;
    }
}

/// Polls `cond` every 5 ms; gives up (failing the test) after 120 s, a bound only a hung
/// server reaches.
pub async fn wait_until(cond: impl Fn() -> bool) {
    let until = Instant::now() + Duration::from_secs(120);
    while !cond() {
        assert!(Instant::now() < until, "condition not reached within 120 s");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// Answers with P(alert) = 1 - min(left, right lane-line probability): a rule a test can
/// recompute from the CSV row. Guidance: the share of bright pixels in the frame.
pub struct TestPipeline {
    pub controls: Arc<Controls>,
}

pub const THRESHOLD: f32 = 0.5;

/// The probability the test pipeline gives for a snapshot.
pub fn expected_probability(can: &CanSnapshot) -> f32 {
    (1.0 - can.op_lane_left_prob.min(can.op_lane_right_prob)) as f32
}

/// Makes the test pipelines, one per worker.
pub struct TestFactory {
    pub controls: Arc<Controls>,
}

/// The guidance tier's runner of the test factory: [`Controls::tier_summary`] for any frame.
pub struct TestGuidanceRunner {
    pub controls: Arc<Controls>,
    pub summary: GuidanceSummary,
}

impl GuidanceRunner for TestGuidanceRunner {
    fn summarise(&mut self, _frame: &RgbImage) -> Result<GuidanceSummary, ItemError> {
        std::thread::sleep(*self.controls.tier_delay.lock().unwrap());
        self.controls.tier_runs.fetch_add(1, Ordering::SeqCst);
        Ok(self.summary.clone())
    }
}

impl PipelineFactory for TestFactory {
    fn guidance_runner(&self, _threads: usize) -> Option<anyhow::Result<Box<dyn GuidanceRunner>>> {
        let summary = self.controls.tier_summary.lock().unwrap().clone()?;
        Some(Ok(Box::new(TestGuidanceRunner {
            controls: Arc::clone(&self.controls),
            summary,
        })))
    }

    fn build(&self, _worker: usize) -> anyhow::Result<Box<dyn Pipeline>> {
        let limit = *self.controls.build_limit.lock().unwrap();
        if limit.is_some_and(|l| self.controls.pipelines_built.load(Ordering::SeqCst) >= l) {
            anyhow::bail!("the test pipeline may not be built again");
        }
        self.controls.pipelines_built.fetch_add(1, Ordering::SeqCst);
        Ok(Box::new(TestPipeline {
            controls: Arc::clone(&self.controls),
        }))
    }

    fn info(&self) -> ModelInfo {
        ModelInfo {
            name: "test-pipeline".into(),
            revision: "test".into(),
            untrained: true,
            backbone: "none (test pipeline)".into(),
            dtype: "f32".into(),
            requested_dtype: "f32".into(),
            dtype_note: None,
            bf16_kernels: None,
            weights_placement: None,
            device: "cpu".into(),
            adapter: None,
            guidance: Some("bright-pixel mask".into()),
            guided: true,
            alert_threshold: THRESHOLD,
            smoothing: Default::default(),
            max_new_tokens_limit: 64,
        }
    }
}

impl Pipeline for TestPipeline {
    fn run_batch(
        &mut self,
        batch: &[PreparedItem],
        wanted: Wanted<'_>,
    ) -> Vec<Result<ItemOutput, ItemError>> {
        let c = &self.controls;
        c.batches_started.fetch_add(1, Ordering::SeqCst);
        c.batch_sizes.lock().unwrap().push(batch.len());
        c.vehicles_run
            .lock()
            .unwrap()
            .extend(batch.iter().map(|i| i.vehicle_id.clone()));
        let mut dropped = vec![false; batch.len()];
        let mut held = c.held.lock().unwrap();
        while *held {
            if !c.drop_unwanted.load(Ordering::SeqCst) {
                held = c.released.wait(held).unwrap();
                continue;
            }
            // One "decoding step" every 5 ms, asking which items are still wanted.
            held = c
                .released
                .wait_timeout(held, Duration::from_millis(5))
                .unwrap()
                .0;
            for (i, d) in dropped.iter_mut().enumerate() {
                if !*d && !wanted.contains(i) {
                    *d = true;
                    c.items_dropped.fetch_add(1, Ordering::SeqCst);
                }
            }
            if dropped.iter().all(|&d| d) {
                break;
            }
        }
        drop(held);
        if dropped.iter().any(|&d| d) {
            c.batches_finished.fetch_add(1, Ordering::SeqCst);
            return batch
                .iter()
                .zip(&dropped)
                .map(|(item, &d)| {
                    if d {
                        Err(ItemError::Cancelled)
                    } else {
                        answer(item)
                    }
                })
                .collect();
        }
        std::thread::sleep(
            *c.batch_delay.lock().unwrap() + *c.item_delay.lock().unwrap() * batch.len() as u32,
        );
        if batch
            .iter()
            .any(|i| i.vehicle_id.as_deref() == Some(PANIC_VEHICLE))
        {
            panic!("test pipeline asked to panic");
        }
        c.batches_finished.fetch_add(1, Ordering::SeqCst);
        batch.iter().map(answer).collect()
    }
}

fn answer(item: &PreparedItem) -> Result<ItemOutput, ItemError> {
    if item.vehicle_id.as_deref() == Some(MODEL_ERROR_VEHICLE) {
        return Err(ItemError::Model(format!(
            "vision tower: reading {MODEL_ERROR_SECRET}: permission denied (os error 13)"
        )));
    }
    let p = expected_probability(&item.can);
    let raw_text = if p >= THRESHOLD {
        format!(
            "Yes. Low lane-line confidence - left {:.3}, right {:.3}.",
            item.can.op_lane_left_prob, item.can.op_lane_right_prob
        )
    } else {
        "No.".to_string()
    };
    let parsed = lkalert::model::parse_answer(&raw_text);
    let guidance = item
        .options
        .guided
        .then(|| guidance(&item.frame, item.options.return_guidance));
    Ok(ItemOutput {
        alert: p >= THRESHOLD,
        probability: p,
        explanation: parsed.explanation,
        raw_text,
        guidance,
        timings: StageTimings {
            guidance: 1.0,
            vision: 2.0,
            prefill: 3.0,
            generate: 4.0,
        },
    })
}

fn guidance(frame: &RgbImage, with_images: bool) -> GuidanceOutput {
    let mask = image::GrayImage::from_fn(frame.width(), frame.height(), |x, y| {
        let p = frame.get_pixel(x, y).0;
        Luma([if p.iter().all(|&c| c > 200) { 255 } else { 0 }])
    });
    let bright = mask.pixels().filter(|p| p.0[0] == 255).count();
    let png = |img: &image::GrayImage| {
        let mut out = Vec::new();
        img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
            .unwrap();
        out
    };
    GuidanceOutput {
        summary: GuidanceSummary {
            lane_pixel_fraction: bright as f32 / (frame.width() * frame.height()) as f32,
            lane_count: 0,
            clustered: true,
            coverage_left: 0.0,
            coverage_right: 0.0,
            nearest_left_offset: None,
            nearest_right_offset: None,
            mask_width: frame.width(),
            mask_height: frame.height(),
        },
        binary_png: with_images.then(|| png(&mask)),
        instance_png: with_images.then(|| png(&mask)),
    }
}

/// Deadline (and largest deadline) for every test that answers through a real model: far above
/// any machine's time for the few frames a test sends, so a slow or loaded machine never turns
/// an answer into a 504. Deadline behaviour itself is tested with the test pipeline, whose
/// timing the test controls.
pub const REAL_MODEL_DEADLINE_MS: u64 = 600_000;

/// `ServerConfig` fields for a server on a real model: deadlines of [`REAL_MODEL_DEADLINE_MS`].
pub fn real_model_config(config: ServerConfig) -> ServerConfig {
    ServerConfig {
        default_deadline_ms: REAL_MODEL_DEADLINE_MS,
        max_deadline_ms: REAL_MODEL_DEADLINE_MS,
        ..config
    }
}

/// The same as `lkalert serve` flags.
pub fn real_model_flags() -> Vec<String> {
    let ms = REAL_MODEL_DEADLINE_MS.to_string();
    ["--default-deadline-ms", &ms, "--max-deadline-ms", &ms]
        .map(String::from)
        .to_vec()
}

/// A config for tests: a free loopback port, quick batching, short grace period.
pub fn test_config() -> ServerConfig {
    ServerConfig {
        bind: "127.0.0.1:0".parse().unwrap(),
        workers: 2,
        threads_per_worker: 1,
        max_batch_size: 8,
        max_wait_ms: 2,
        queue_capacity: 32,
        queue_high_water: 32,
        max_batch_items: 16,
        grace_period_s: 10,
        unready_before_close_ms: 100,
        // Generous, so a loaded machine does not turn answers into 504s; the deadline tests
        // set their own.
        default_deadline_ms: 60_000,
        max_deadline_ms: 60_000,
        // Refusals, timeouts and failures as such; `server_degraded.rs` tests the degraded
        // answers that stand in for them by default.
        degraded: lkalert::server::degraded::DegradedMode::Never,
        // The deadline alone decides admission: a latency target compares waits with the
        // learnt batch cost, which a busy test machine makes uneven; `server_overload.rs`
        // sets one where it tests it.
        max_latency_factor: 0.0,
        ..ServerConfig::default()
    }
}

pub struct TestServer {
    pub server: RunningServer,
    pub controls: Arc<Controls>,
    pub client: reqwest::Client,
    pub base: String,
}

impl TestServer {
    pub async fn start(config: ServerConfig) -> Self {
        Self::start_with(config, Controls::default()).await
    }

    /// A server whose factory has a guidance tier answering every frame with `summary`.
    pub async fn start_with_tier(config: ServerConfig, summary: GuidanceSummary) -> Self {
        let controls = Controls::default();
        *controls.tier_summary.lock().unwrap() = Some(summary);
        Self::start_with(config, controls).await
    }

    pub async fn start_with(config: ServerConfig, controls: Controls) -> Self {
        let controls = Arc::new(controls);
        let factory = Arc::new(TestFactory {
            controls: Arc::clone(&controls),
        });
        let server = RunningServer::start(config, factory, PromptTemplate::default_template())
            .await
            .unwrap();
        let base = format!("http://{}", server.addr);
        TestServer {
            server,
            controls,
            client: reqwest::Client::new(),
            base,
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub async fn post_json(&self, path: &str, body: &Value) -> reqwest::Response {
        self.client
            .post(self.url(path))
            .json(body)
            .send()
            .await
            .unwrap()
    }

    /// Like `post_json`, but a transport error (connection dropped) is returned, not a panic.
    pub async fn post_json_result(&self, path: &str, body: &Value) -> reqwest::Result<u16> {
        let r = self.client.post(self.url(path)).json(body).send().await?;
        Ok(r.status().as_u16())
    }

    /// `GET path`, answered 200 with JSON.
    pub async fn get_json(&self, path: &str) -> Value {
        let r = self.client.get(self.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        r.json().await.unwrap()
    }

    pub async fn metrics(&self) -> String {
        let r = self.client.get(self.url("/metrics")).send().await.unwrap();
        assert_eq!(r.status(), 200);
        r.text().await.unwrap()
    }
}

/// The value of one sample line of the Prometheus text (`name{labels}`), 0 when absent.
pub fn metric(text: &str, series: &str) -> f64 {
    text.lines()
        .find_map(|l| {
            l.strip_prefix(series)
                .and_then(|rest| rest.strip_prefix(' '))
        })
        .map_or(0.0, |v| v.trim().parse().unwrap())
}

/// A real frame of the sample clip and the CAN snapshot for it under the documented rule.
pub struct Sample {
    pub frame_jpeg: Vec<u8>,
    pub can: CanSnapshot,
}

pub fn samples(clip_dir: &str, count: usize) -> Vec<Sample> {
    let clip = Clip::open(clip_dir).unwrap();
    clip.frame_indices()
        .unwrap()
        .into_iter()
        .take(count)
        .map(|k| Sample {
            frame_jpeg: std::fs::read(clip.frame_path(k)).unwrap(),
            can: clip.csv.snapshot_for_frame(k).unwrap(),
        })
        .collect()
}

pub fn json_body(sample: &Sample, vehicle_id: &str) -> Value {
    serde_json::json!({
        "frame": base64::engine::general_purpose::STANDARD.encode(&sample.frame_jpeg),
        "can": sample.can,
        "vehicle_id": vehicle_id,
        "timestamp": 1714956176.5,
    })
}

/// Checks a prediction against the API schema and the test pipeline's rule.
pub fn check_prediction(body: &Value, can: &CanSnapshot) {
    let p = body["probability"]
        .as_f64()
        .expect("probability is a number");
    assert!(
        (p - f64::from(expected_probability(can))).abs() < 1e-6,
        "{body}"
    );
    assert_eq!(
        body["alert"].as_bool(),
        Some(p >= f64::from(THRESHOLD)),
        "{body}"
    );
    let raw = body["raw_text"].as_str().expect("raw_text is a string");
    if p >= f64::from(THRESHOLD) {
        assert!(raw.starts_with("Yes. "), "{body}");
        assert!(
            body["explanation"]
                .as_str()
                .unwrap()
                .starts_with("Low lane-line"),
            "{body}"
        );
    } else {
        assert_eq!(raw, "No.");
        assert!(body["explanation"].is_null(), "{body}");
    }
    uuid::Uuid::parse_str(body["request_id"].as_str().unwrap()).unwrap();
    assert_eq!(body["model"]["name"], "test-pipeline");
    assert_eq!(body["model"]["untrained"], true);
    let g = &body["guidance"];
    let fraction = g["lane_pixel_fraction"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&fraction), "{body}");
    assert_eq!(
        (g["mask_width"].as_u64(), g["mask_height"].as_u64()),
        (Some(526), Some(330))
    );
    let t = &body["timings_ms"];
    for stage in [
        "queue", "decode", "guidance", "vision", "prefill", "generate", "total",
    ] {
        assert!(t[stage].as_f64().unwrap() >= 0.0, "{stage}: {body}");
    }
    assert_eq!(t["vision"].as_f64(), Some(2.0));
    assert!(t["total"].as_f64().unwrap() >= t["queue"].as_f64().unwrap());
    assert!(body["batch_size"].as_u64().unwrap() >= 1);
}

/// Checks a problem+json answer and returns its body.
pub async fn expect_problem(
    response: reqwest::Response,
    status: u16,
    field: Option<&str>,
) -> Value {
    assert_eq!(response.status().as_u16(), status);
    assert_eq!(
        response.headers()["content-type"],
        "application/problem+json",
        "problem content type"
    );
    let header_id = response.headers()["x-request-id"]
        .to_str()
        .unwrap()
        .to_string();
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["status"].as_u64(), Some(u64::from(status)), "{body}");
    assert!(
        body["type"]
            .as_str()
            .unwrap()
            .starts_with("urn:lkalert:problem:"),
        "{body}"
    );
    assert!(!body["title"].as_str().unwrap().is_empty());
    assert!(!body["detail"].as_str().unwrap().is_empty());
    assert_eq!(
        body["request_id"].as_str(),
        Some(header_id.as_str()),
        "{body}"
    );
    assert_eq!(body["field"].as_str(), field, "{body}");
    body
}
