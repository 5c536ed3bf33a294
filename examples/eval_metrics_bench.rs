//! Throughput of the eval text metrics (BLEU-4 + ROUGE-1/2/L of one answer) on the metric
//! fixture's pairs, for comparison with `tools/eval/bench_metrics.py` (the Python originals,
//! LLaMA-Factory's loop) on the same pairs; then what the eval runner itself costs per sample
//! (JPEG decode, prompt rendering, scoring) with a pipeline that answers instantly, on the
//! OpenLKA sample.
//!
//! `cargo run --example eval_metrics_bench [ROUNDS]`

use std::time::Instant;

use std::path::Path;

use lkalert::can::PromptTemplate;
use lkalert::eval::metrics::TextScorer;
use lkalert::eval::{self, EvalOptions, OpenLkaOptions};
use lkalert::model::{
    ItemError, ItemOutput, ModelInfo, Pipeline, PipelineFactory, PreparedItem, StageTimings,
};
use serde_json::Value;

/// Answers every item "Yes." at once: what is left is the runner's own cost.
struct Instant0;

impl PipelineFactory for Instant0 {
    fn info(&self) -> ModelInfo {
        ModelInfo {
            name: "instant".into(),
            revision: "0".into(),
            untrained: true,
            backbone: "none".into(),
            dtype: "f32".into(),
            requested_dtype: "f32".into(),
            dtype_note: None,
            bf16_kernels: None,
            weights_placement: None,
            device: "cpu".into(),
            adapter: None,
            guidance: Some("random:0".into()),
            guided: true,
            alert_threshold: 0.5,
            smoothing: Default::default(),
            max_new_tokens_limit: 64,
        }
    }

    fn build(&self, _worker: usize) -> anyhow::Result<Box<dyn Pipeline>> {
        Ok(Box::new(Instant0))
    }
}

impl Pipeline for Instant0 {
    fn run_batch(
        &mut self,
        batch: &[PreparedItem],
        _wanted: lkalert::model::Wanted<'_>,
    ) -> Vec<Result<ItemOutput, ItemError>> {
        batch
            .iter()
            .map(|_| {
                Ok(ItemOutput {
                    alert: true,
                    probability: 1.0,
                    explanation: None,
                    raw_text: "Yes. Faded Laneline - the markings are worn.".into(),
                    guidance: None,
                    timings: StageTimings::default(),
                })
            })
            .collect()
    }
}

fn main() -> anyhow::Result<()> {
    let rounds: usize = std::env::args()
        .nth(1)
        .map(|a| a.parse())
        .transpose()?
        .unwrap_or(50);
    let text = std::fs::read_to_string("tests/fixtures/eval/metric_pairs.json")?;
    let fixture: Value = serde_json::from_str(&text)?;
    let pairs: Vec<(String, String)> = fixture["pairs"]
        .as_array()
        .ok_or_else(|| anyhow::anyhow!("fixture has no `pairs` list"))?
        .iter()
        .map(|p| {
            let s = |k: &str| p[k].as_str().unwrap_or_default().to_string();
            (s("hypothesis"), s("reference"))
        })
        .collect();

    let load = Instant::now();
    let scorer = TextScorer::new();
    let load_s = load.elapsed().as_secs_f64();
    // One warm-up round: the first cut builds jieba's scratch buffers.
    let mut checksum = 0.0;
    for (h, r) in &pairs {
        checksum += scorer.score(h, r).bleu_4;
    }
    let start = Instant::now();
    for _ in 0..rounds {
        for (h, r) in &pairs {
            checksum += scorer.score(h, r).rouge_l;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    let n = rounds * pairs.len();
    println!(
        "rust: {n} pairs in {secs:.3} s = {:.0} pairs/s (dictionary load {load_s:.3} s, checksum {checksum:.1})",
        n as f64 / secs
    );

    let data = eval::load(
        Path::new("../shared/data/openlka-failure-sample"),
        OpenLkaOptions::default(),
    )?;
    let options = EvalOptions {
        batch: 8,
        progress: false,
        ..EvalOptions::default()
    };
    let prompt = PromptTemplate::default_template();
    let start = Instant::now();
    let report = eval::run(&Instant0, &data.samples, &data.summary, &prompt, &options)?;
    let secs = start.elapsed().as_secs_f64();
    println!(
        "runner with an instant pipeline: {} samples in {secs:.3} s = {:.0} samples/s overall, \
         {:.0} samples/s counted as SPS (decode + prompt + pipeline)",
        report.samples,
        report.samples as f64 / secs,
        report.samples_per_second
    );
    print!("{}", eval::terminal_table(&report));
    Ok(())
}
