//! What the HTTP layer adds on top of the pipeline, and how batching scales throughput.
//!
//! The pipeline here is synthetic, not a model: it sleeps a fixed time per batch plus a time
//! per item, so the model cost is known exactly and everything above it is the service's
//! overhead (HTTP, JSON/base64, JPEG decode, validation, queue, batcher, response). Frames and
//! CAN snapshots are real (an OpenLKA clip and its CSV).
//!
//! Run: `cargo bench --profile dev --bench server_http` (the dev profile: our crate at opt-level 1).

use std::sync::Arc;
use std::time::{Duration, Instant};

use base64::Engine as _;
use lkalert::can::{Clip, PromptTemplate};
use lkalert::model::{
    ItemError, ItemOutput, ModelInfo, Pipeline, PipelineFactory, PreparedItem, StageTimings, Wanted,
};
use lkalert::server::config::ServerConfig;
use lkalert::server::RunningServer;
use serde_json::{json, Value};

const CLIP: &str = "../shared/data/openlka-failure-sample/CHEVROLET_SILVERADO/dc7716b32bf25574/0000006c--f420f7aa12/1--2";

#[derive(Clone, Copy)]
struct FixedCost {
    per_batch: Duration,
    per_item: Duration,
}

impl FixedCost {
    fn cost(&self, n: usize) -> Duration {
        self.per_batch + self.per_item * n as u32
    }
}

impl PipelineFactory for FixedCost {
    fn build(&self, _worker: usize) -> anyhow::Result<Box<dyn Pipeline>> {
        Ok(Box::new(*self))
    }

    fn info(&self) -> ModelInfo {
        ModelInfo {
            name: "fixed-cost".into(),
            revision: "bench".into(),
            untrained: true,
            backbone: "none (synthetic cost)".into(),
            dtype: "f32".into(),
            requested_dtype: "f32".into(),
            dtype_note: None,
            bf16_kernels: None,
            weights_placement: None,
            device: "cpu".into(),
            adapter: None,
            guidance: None,
            guided: false,
            alert_threshold: 0.5,
            smoothing: Default::default(),
            max_new_tokens_limit: 64,
        }
    }
}

impl Pipeline for FixedCost {
    fn run_batch(
        &mut self,
        batch: &[PreparedItem],
        _wanted: Wanted<'_>,
    ) -> Vec<Result<ItemOutput, ItemError>> {
        std::thread::sleep(self.cost(batch.len()));
        batch
            .iter()
            .map(|_| {
                Ok(ItemOutput {
                    alert: false,
                    probability: 0.1,
                    explanation: None,
                    raw_text: "No.".into(),
                    guidance: None,
                    timings: StageTimings::default(),
                })
            })
            .collect()
    }
}

fn bodies() -> Vec<Value> {
    let clip = Clip::open(CLIP).expect("the OpenLKA sample is beside the checkout");
    clip.frame_indices()
        .unwrap()
        .into_iter()
        .map(|k| {
            let frame = std::fs::read(clip.frame_path(k)).unwrap();
            json!({
                "frame": base64::engine::general_purpose::STANDARD.encode(frame),
                "can": clip.csv.snapshot_for_frame(k).unwrap(),
            })
        })
        .collect()
}

struct Run {
    sps: f64,
    p50_ms: f64,
    p99_ms: f64,
    mean_batch: f64,
    /// Mean JPEG decode + validation time the server reported, ms.
    mean_decode_ms: f64,
}

/// `clients` concurrent clients, each sending `per_client` requests back to back.
async fn run(pipeline: FixedCost, max_batch: usize, clients: usize, per_client: usize) -> Run {
    let config = ServerConfig {
        bind: "127.0.0.1:0".parse().unwrap(),
        workers: 1,
        max_batch_size: max_batch,
        max_wait_ms: 2,
        queue_capacity: 64,
        queue_high_water: 64,
        ..ServerConfig::default()
    };
    let server = RunningServer::start(
        config,
        Arc::new(pipeline),
        PromptTemplate::default_template(),
    )
    .await
    .unwrap();
    let url = format!("http://{}/v1/predict", server.addr);
    let bodies = Arc::new(bodies());
    let client = reqwest::Client::new();
    // Warm-up: connections, allocator, page cache.
    for body in bodies.iter() {
        client.post(&url).json(body).send().await.unwrap();
    }
    let started = Instant::now();
    let tasks: Vec<_> = (0..clients)
        .map(|c| {
            let (client, url, bodies) = (client.clone(), url.clone(), Arc::clone(&bodies));
            tokio::spawn(async move {
                let mut latencies = Vec::with_capacity(per_client);
                let mut batch_sizes = 0;
                let mut decode_ms = 0.0;
                for i in 0..per_client {
                    let body = &bodies[(c + i) % bodies.len()];
                    let t = Instant::now();
                    let r = client.post(&url).json(body).send().await.unwrap();
                    assert_eq!(r.status(), 200);
                    let answer: Value = r.json().await.unwrap();
                    latencies.push(t.elapsed().as_secs_f64() * 1000.0);
                    batch_sizes += answer["batch_size"].as_u64().unwrap() as usize;
                    decode_ms += answer["timings_ms"]["decode"].as_f64().unwrap();
                }
                (latencies, batch_sizes, decode_ms)
            })
        })
        .collect();
    let mut latencies = Vec::new();
    let mut batch_sum = 0;
    let mut decode_sum = 0.0;
    for t in tasks {
        let (l, b, d) = t.await.unwrap();
        latencies.extend(l);
        batch_sum += b;
        decode_sum += d;
    }
    let elapsed = started.elapsed().as_secs_f64();
    server.shutdown();
    server.wait().await.unwrap();
    latencies.sort_by(f64::total_cmp);
    let pct = |p: f64| latencies[((latencies.len() - 1) as f64 * p).round() as usize];
    Run {
        sps: latencies.len() as f64 / elapsed,
        p50_ms: pct(0.5),
        p99_ms: pct(0.99),
        mean_batch: batch_sum as f64 / latencies.len() as f64,
        mean_decode_ms: decode_sum / latencies.len() as f64,
    }
}

/// `model_ms`: the pipeline's cost for one request alone, when the run has one client (the
/// latency above it is what the service adds); `None` under concurrency (queueing dominates).
fn report(label: &str, model_ms: Option<f64>, r: &Run) {
    let added = model_ms.map_or("—".to_string(), |m| format!("{:.2}", r.p50_ms - m));
    println!(
        "| {label} | {:.1} | {:.2} | {:.2} | {added} | {:.2} | {:.2} |",
        r.sps, r.p50_ms, r.p99_ms, r.mean_decode_ms, r.mean_batch
    );
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    println!("| setup | samples/s | p50 ms | p99 ms | p50 added by the service, ms | decode ms (mean) | mean batch |");
    println!("|---|---|---|---|---|---|---|");
    let zero = || FixedCost {
        per_batch: Duration::ZERO,
        per_item: Duration::ZERO,
    };
    let r = run(zero(), 1, 1, 200).await;
    report("zero-cost pipeline, 1 client, max batch 1", Some(0.0), &r);

    // A model that costs 40 ms per batch plus 5 ms per item.
    let model = || FixedCost {
        per_batch: Duration::from_millis(40),
        per_item: Duration::from_millis(5),
    };
    let r = run(model(), 1, 1, 40).await;
    let alone_ms = model().cost(1).as_secs_f64() * 1e3;
    report(
        "40 ms + 5 ms/item, 1 client, max batch 1",
        Some(alone_ms),
        &r,
    );
    let r = run(model(), 1, 8, 10).await;
    report("40 ms + 5 ms/item, 8 clients, max batch 1", None, &r);
    let r = run(model(), 8, 8, 20).await;
    report("40 ms + 5 ms/item, 8 clients, max batch 8", None, &r);
}
