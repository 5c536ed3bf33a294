//! The seam between whoever runs the model (the service's worker pool, the eval runner) and the
//! model: what a worker hands the model for one batch and what it gets back.
//!
//! Nothing here knows HTTP: the service maps these types to its answers and status codes, the
//! eval runner to its reports. (Some derive `ToSchema` so the service's OpenAPI document can
//! describe them as they are.)
//!
//! The real pipeline (`lkalert::pipeline`: LaneNet guidance, then the VLM, on the whole batch)
//! implements [`Pipeline`], and a [`PipelineFactory`] makes one per worker; the engine only
//! batches, times, and answers. The factory loads the weights once and hands each worker a pipeline
//! sharing them (candle tensors are reference-counted, so a model clone is cheap), while
//! per-worker mutable state such as KV caches lives in each pipeline (`&mut self`). A worker
//! replaced after a panic gets a fresh pipeline, so no half-updated cache survives.

pub mod guidance_rule;
pub mod smoothing;

use std::sync::Arc;

use image::RgbImage;
use serde::Serialize;
use utoipa::ToSchema;
use uuid::Uuid;

use crate::can::CanSnapshot;

/// Per-request model options, after validation and defaults.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ItemOptions {
    /// Feed the LaneNet masks to the VLM (the pack's mode unless the request overrides it).
    pub guided: bool,
    /// Return the two guidance images as PNG.
    pub return_guidance: bool,
    /// Upper bound on generated tokens for the explanation.
    pub max_new_tokens: usize,
}

/// One validated, decoded request, ready for the model.
#[derive(Debug, Clone)]
pub struct PreparedItem {
    pub request_id: Uuid,
    /// The dash-cam frame, decoded to RGB at its own size (the model resizes).
    pub frame: Arc<RgbImage>,
    pub can: CanSnapshot,
    /// The CAN snapshot rendered by the pack's prompt template.
    pub prompt: String,
    pub options: ItemOptions,
    pub vehicle_id: Option<String>,
}

/// Summary numbers of the LaneNet guidance for one frame.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct GuidanceSummary {
    /// Fraction of mask pixels classified as lane line, 0 to 1.
    pub lane_pixel_fraction: f32,
    /// Number of lane instances found by clustering the embedding.
    pub lane_count: u32,
    /// False when the mask was not clustered: it had more lane pixels, or needed more
    /// clustering work, than the post-process's bounds allow (20 000 pixels; about 30 ms of
    /// DBSCAN), which only masks that are no lane image do. `lane_count` is then 0 and the
    /// nearest-lane offsets are absent; the coverage numbers still hold.
    pub clustered: bool,
    /// Fraction of the left / right half of the mask covered by lane pixels, 0 to 1.
    pub coverage_left: f32,
    pub coverage_right: f32,
    /// Distance from the mask's centre column to the nearest lane on each side, as a fraction
    /// of the mask width; absent when no lane was found on that side.
    pub nearest_left_offset: Option<f32>,
    pub nearest_right_offset: Option<f32>,
    /// Width and height of the masks, pixels.
    pub mask_width: u32,
    pub mask_height: u32,
}

/// What the guidance stage produced for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct GuidanceOutput {
    pub summary: GuidanceSummary,
    /// The binary and instance images as PNG bytes; only when `return_guidance` was asked.
    pub binary_png: Option<Vec<u8>>,
    pub instance_png: Option<Vec<u8>>,
}

/// Wall time of each model stage for the batch this item ran in, milliseconds. Stages run on
/// the whole batch, so every item of a batch reports the batch's stage times.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, ToSchema)]
pub struct StageTimings {
    pub guidance: f64,
    pub vision: f64,
    pub prefill: f64,
    pub generate: f64,
}

/// The model's answer for one item.
#[derive(Debug, Clone, PartialEq)]
pub struct ItemOutput {
    /// `probability >= alert_threshold` of the pack.
    pub alert: bool,
    /// Probability of "Yes" at the first answer token, 0 to 1.
    pub probability: f32,
    /// The reason after "Yes. ", if the model gave one.
    pub explanation: Option<String>,
    /// The generated text, verbatim.
    pub raw_text: String,
    /// `None` when the item ran unguided.
    pub guidance: Option<GuidanceOutput>,
    pub timings: StageTimings,
}

/// Why the model could not answer one item.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ItemError {
    /// The input passed validation but the model cannot use it (the service answers 422).
    #[error("{field}: {reason}")]
    Invalid { field: String, reason: String },
    /// The model failed (the service answers 500). The text is for the server's log, where
    /// the service puts it; clients are told only that the model failed.
    #[error("model failure: {0}")]
    Model(String),
    /// Nobody waited for the answer any more (see [`Wanted`]), so the item was dropped from
    /// its batch before it finished.
    #[error("dropped from its batch: nobody waits for the answer any more")]
    Cancelled,
}

/// Which items of a running batch someone still waits for: the pipeline asks between its
/// stages and between decoding steps and drops an item nobody wants any more (its deadline
/// passed, its client left), as vLLM and TGI abort sequences, answering it
/// [`ItemError::Cancelled`]. The other items are not affected: a row's answer does not depend
/// on the rows beside it.
#[derive(Clone, Copy)]
pub struct Wanted<'a>(Option<&'a (dyn Fn(usize) -> bool + Sync)>);

impl<'a> Wanted<'a> {
    /// Every item, to the end (evaluation, tools).
    pub fn all() -> Self {
        Wanted(None)
    }

    /// Item `i` of the batch is wanted while `still(i)` is true.
    pub fn when(still: &'a (dyn Fn(usize) -> bool + Sync)) -> Self {
        Wanted(Some(still))
    }

    pub fn contains(&self, item: usize) -> bool {
        self.0.is_none_or(|still| still(item))
    }
}

/// Describes what is loaded (the service shows it at `GET /v1/model` and in every answer).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct ModelInfo {
    /// Model pack name.
    pub name: String,
    /// Pack revision or content digest.
    pub revision: String,
    /// True when the weights are not trained (the embedded default pack): answers are not
    /// meaningful alerts.
    pub untrained: bool,
    /// VLM backbone, e.g. `Qwen2.5-VL-3B-Instruct`.
    pub backbone: String,
    /// Dtype the VLM computes in, e.g. `bf16`.
    pub dtype: String,
    /// Dtype the pack asked for on this device; differs from `dtype` where the device cannot
    /// compute in it (half precision on the CPU runs in f32).
    pub requested_dtype: String,
    /// Why `dtype` differs from `requested_dtype`, if it does.
    pub dtype_note: Option<String>,
    /// Which kernels make the VLM's bf16 matrix products on this CPU, and why (they are chosen
    /// per CPU); `None` where the VLM does not compute in bf16 on the CPU.
    pub bf16_kernels: Option<String>,
    /// Where the VLM's bf16 weights are read from on the CPU, the checkpoint's memory mapping
    /// or the process's own memory, and why (`--weights-in-memory`); `None` where the VLM does
    /// not compute in bf16 on the CPU.
    pub weights_placement: Option<String>,
    /// Device the model runs on, e.g. `cpu`, `cuda:0`.
    pub device: String,
    /// LoRA adapter merged into the decoder, if any.
    pub adapter: Option<String>,
    /// LaneNet weights (`random:<seed>` for random ones), or `None` for an unguided pack.
    pub guidance: Option<String>,
    /// The pack's default mode: lane masks are fed to the VLM.
    pub guided: bool,
    /// Probability at or above which an answer is an alert.
    pub alert_threshold: f32,
    /// How the pack wants a vehicle's stream of answers smoothed; what it leaves out, the
    /// server's settings fill in.
    pub smoothing: AlertSmoothing,
    /// The largest `max_new_tokens` a request may ask for.
    pub max_new_tokens_limit: usize,
}

impl ModelInfo {
    /// The LaneNet's weights are random (`guidance` = `random:<seed>`): its masks mean nothing.
    pub fn lanenet_is_random(&self) -> bool {
        self.guidance
            .as_deref()
            .is_some_and(|g| g.starts_with("random:"))
    }
}

/// A pack's settings for smoothing a vehicle's alerts (each optional).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, ToSchema)]
pub struct AlertSmoothing {
    /// Seconds of a vehicle's frames averaged into its smoothed probability.
    pub window_s: Option<f32>,
    /// The vehicle's alert turns on when the smoothed probability reaches this.
    pub on: Option<f32>,
    /// …and off when it falls below this.
    pub off: Option<f32>,
}

/// One worker's model.
pub trait Pipeline: Send {
    /// Runs one batch. Returns exactly one result per item, in order; an item that `wanted`
    /// stops containing may be answered [`ItemError::Cancelled`] instead of finishing. A panic
    /// here is caught by the engine, which re-runs the batch's items one by one.
    fn run_batch(
        &mut self,
        batch: &[PreparedItem],
        wanted: Wanted<'_>,
    ) -> Vec<Result<ItemOutput, ItemError>>;
}

/// LaneNet alone, for the guidance tier: an answer from the masks when the VLM cannot make
/// the deadline ([`guidance_rule`]). It computes on threads of its own, beside the workers'.
pub trait GuidanceRunner: Send {
    /// The guidance numbers of one frame (any size, RGB).
    fn summarise(&mut self, frame: &RgbImage) -> Result<GuidanceSummary, ItemError>;
}

/// The loaded model, making a pipeline for each worker.
pub trait PipelineFactory: Send + Sync + 'static {
    fn info(&self) -> ModelInfo;

    /// A pipeline for worker `worker`: called for every worker at start (an error stops the
    /// server from starting) and again when a worker is replaced after a panic.
    fn build(&self, worker: usize) -> anyhow::Result<Box<dyn Pipeline>>;

    /// A LaneNet runner sharing the model's weights, computing on `threads` threads of its
    /// own; `None` when the model has no guidance (an unguided pack).
    fn guidance_runner(&self, _threads: usize) -> Option<anyhow::Result<Box<dyn GuidanceRunner>>> {
        None
    }
}

/// The parts of an answer text of the form `Yes. <reason>` / `No.`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParsedAnswer {
    /// `Some(true)` for "Yes", `Some(false)` for "No", `None` when the text is neither.
    pub yes: Option<bool>,
    pub explanation: Option<String>,
}

/// Splits a generated answer into its verdict and reason. Case and leading space are ignored;
/// the reason is whatever follows "Yes" and its punctuation.
pub fn parse_answer(raw_text: &str) -> ParsedAnswer {
    let text = raw_text.trim();
    let lower = text.to_ascii_lowercase();
    let (yes, rest) = if lower.starts_with("yes") {
        (Some(true), &text[3..])
    } else if lower.starts_with("no") {
        (Some(false), &text[2..])
    } else {
        return ParsedAnswer {
            yes: None,
            explanation: (!text.is_empty()).then(|| text.to_string()),
        };
    };
    let reason = rest.trim_start_matches(['.', ',', ':', '!', ' ']).trim();
    ParsedAnswer {
        yes,
        explanation: (!reason.is_empty()).then(|| reason.to_string()),
    }
}

/// A small valid item for unit tests of the engine.
#[cfg(test)]
pub(crate) fn test_item() -> PreparedItem {
    PreparedItem {
        request_id: Uuid::new_v4(),
        frame: Arc::new(RgbImage::new(4, 4)),
        can: CanSnapshot::example(),
        prompt: String::from("prompt"),
        options: ItemOptions {
            guided: true,
            return_guidance: false,
            max_new_tokens: 8,
        },
        vehicle_id: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_yes_with_reason_and_plain_no() {
        let a = parse_answer(" Yes. Faded Laneline - the left marking is worn.");
        assert_eq!(a.yes, Some(true));
        assert_eq!(
            a.explanation.as_deref(),
            Some("Faded Laneline - the left marking is worn.")
        );
        assert_eq!(
            parse_answer("No."),
            ParsedAnswer {
                yes: Some(false),
                explanation: None
            }
        );
        assert_eq!(parse_answer("maybe").yes, None);
    }
}
