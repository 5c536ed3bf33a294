//! Request and response bodies of the HTTP API.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

use crate::can::CanSnapshot;
use crate::model::{GuidanceSummary, ModelInfo};

/// Per-request model options; each falls back to the pack's or the server's default.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PredictOptions {
    /// Feed the LaneNet masks to the VLM (default: the pack's mode).
    pub guided: Option<bool>,
    /// Return the two guidance images as base64 PNG (needs guidance).
    pub return_guidance: Option<bool>,
    /// Most tokens to generate for the explanation, 1 to the model's limit.
    #[schema(minimum = 1)]
    pub max_new_tokens: Option<usize>,
    /// When the answer may come from the CAN rule instead of the model (default: the
    /// server's, `when_needed` unless configured otherwise).
    pub degraded: Option<crate::server::degraded::DegradedMode>,
}

/// One frame and the vehicle's signals at its time.
#[derive(Debug, Clone, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({
    // A real 32x20 JPEG (a grey frame with one bright line), so the example is a valid request.
    "frame": "/9j/4AAQSkZJRgABAQAAAQABAAD/2wBDABALDA4MChAODQ4SERATGCgaGBYWGDEjJR0oOjM9PDkzODdASFxOQERXRTc4UG1RV19iZ2hnPk1xeXBkeFxlZ2P/2wBDARESEhgVGC8aGi9jQjhCY2NjY2NjY2NjY2NjY2NjY2NjY2NjY2NjY2NjY2NjY2NjY2NjY2NjY2NjY2NjY2NjY2P/wAARCAAUACADASIAAhEBAxEB/8QAHwAAAQUBAQEBAQEAAAAAAAAAAAECAwQFBgcICQoL/8QAtRAAAgEDAwIEAwUFBAQAAAF9AQIDAAQRBRIhMUEGE1FhByJxFDKBkaEII0KxwRVS0fAkM2JyggkKFhcYGRolJicoKSo0NTY3ODk6Q0RFRkdISUpTVFVWV1hZWmNkZWZnaGlqc3R1dnd4eXqDhIWGh4iJipKTlJWWl5iZmqKjpKWmp6ipqrKztLW2t7i5usLDxMXGx8jJytLT1NXW19jZ2uHi4+Tl5ufo6erx8vP09fb3+Pn6/8QAHwEAAwEBAQEBAQEBAQAAAAAAAAECAwQFBgcICQoL/8QAtREAAgECBAQDBAcFBAQAAQJ3AAECAxEEBSExBhJBUQdhcRMiMoEIFEKRobHBCSMzUvAVYnLRChYkNOEl8RcYGRomJygpKjU2Nzg5OkNERUZHSElKU1RVVldYWVpjZGVmZ2hpanN0dXZ3eHl6goOEhYaHiImKkpOUlZaXmJmaoqOkpaanqKmqsrO0tba3uLm6wsPExcbHyMnK0tPU1dbX2Nna4uPk5ebn6Onq8vP09fb3+Pn6/9oADAMBAAIRAxEAPwChRVn7VD/z4W//AH1J/wDFUfaof+fC3/76k/8AiqsgrUVZ+1Q/8+Fv/wB9Sf8AxVH2qH/nwt/++pP/AIqgCtRRRQAUUUUAf//Z",
    "can": CanSnapshot::example(),
    "vehicle_id": "veh-0042",
    "timestamp": 1714956176.42,
    "deadline_ms": 1500,
    "options": {"guided": true, "return_guidance": false, "max_new_tokens": 32}
}))]
pub struct PredictRequest {
    /// The dash-cam frame, base64 JPEG or PNG (a `data:image/...;base64,` prefix is allowed).
    pub frame: String,
    pub can: CanSnapshot,
    /// The vehicle the frame comes from: its frames form a stream, where the newest frame wins
    /// (an older one still waiting is answered 409 `superseded`, one older than an answered
    /// frame 409 `stale-frame`) and answers carry the vehicle's smoothed alert (`stream`).
    /// Without it, frames are independent. Echoed back.
    #[schema(max_length = 128)]
    pub vehicle_id: Option<String>,
    /// Capture time of the frame, seconds (unix time, or any clock the vehicle keeps for all
    /// its frames, but never ahead of unix time by more than the server's
    /// `max_clock_ahead_ms`, 30 s by default: 422); orders a vehicle's frames (arrival time
    /// when absent: give it for every frame of a vehicle or for none). A frame older than the
    /// vehicle's newest is late (409 `stale-frame`); when the next frame continues a clock
    /// further back than the smoothing window (a clock that jumped back), that next frame
    /// starts a new stream (`stream.restarted`). Echoed back.
    pub timestamp: Option<f64>,
    /// Answer within this many ms of arrival or get 504 (default: the server's).
    #[schema(minimum = 1)]
    pub deadline_ms: Option<u64>,
    pub options: Option<PredictOptions>,
}

/// The multipart form of a prediction request (documentation of `multipart/form-data`).
#[derive(Debug, ToSchema)]
#[allow(dead_code)]
pub struct PredictMultipart {
    /// The frame file, JPEG or PNG.
    #[schema(value_type = String, format = Binary)]
    pub frame: Vec<u8>,
    /// The CAN snapshot as JSON text (same fields as `PredictRequest.can`).
    pub can: String,
    pub vehicle_id: Option<String>,
    /// Unix seconds, as text.
    pub timestamp: Option<String>,
    /// Deadline, ms, as text.
    pub deadline_ms: Option<String>,
    /// Options as JSON text (same fields as `PredictRequest.options`).
    pub options: Option<String>,
}

/// The multipart form of a batch (documentation of `multipart/form-data`): each item's parts
/// are those of `PredictMultipart`, named `items[N].<part>` with N = 0, 1, 2, … without gaps.
#[derive(Debug, ToSchema)]
#[allow(dead_code)]
pub struct BatchMultipart {
    /// The first item's frame file (JPEG or PNG).
    #[schema(rename = "items[0].frame", value_type = String, format = Binary)]
    pub frame_0: Vec<u8>,
    /// The first item's CAN snapshot as JSON text.
    #[schema(rename = "items[0].can")]
    pub can_0: String,
    /// The second item's frame file, and so on for `items[N].frame`, `items[N].can`,
    /// `items[N].vehicle_id`, `items[N].timestamp`, `items[N].deadline_ms`, `items[N].options`.
    #[schema(rename = "items[1].frame", value_type = Option<String>, format = Binary)]
    pub frame_1: Option<Vec<u8>>,
    #[schema(rename = "items[1].can")]
    pub can_1: Option<String>,
}

/// Many frames in one call (a fleet back end flushing its buffer).
#[derive(Debug, Clone, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BatchRequest {
    /// 1 to the server's `max_batch_items`. Queued together when the queue can take them all, else
    /// each answered as `/v1/predict` would answer it alone.
    pub items: Vec<PredictRequest>,
}

/// The guidance for a frame: summary numbers, and the images when asked.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct GuidanceReport {
    #[serde(flatten)]
    pub summary: GuidanceSummary,
    /// Binary lane mask, base64 PNG (with `return_guidance`).
    pub binary_png: Option<String>,
    /// Instance-embedding image, base64 PNG (with `return_guidance`).
    pub instance_png: Option<String>,
}

/// Which model answered.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct ModelRef {
    pub name: String,
    pub revision: String,
    /// True when the weights are untrained: the answer is not a meaningful alert.
    pub untrained: bool,
}

impl From<&ModelInfo> for ModelRef {
    fn from(info: &ModelInfo) -> Self {
        ModelRef {
            name: info.name.clone(),
            revision: info.revision.clone(),
            untrained: info.untrained,
        }
    }
}

/// Where the time went, ms. Model stages run per batch: they are the batch's times.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, ToSchema)]
pub struct TimingsMs {
    pub queue: f64,
    pub decode: f64,
    pub guidance: f64,
    pub vision: f64,
    pub prefill: f64,
    pub generate: f64,
    pub total: f64,
}

/// What produced an answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AnswerPath {
    /// The vision-language model (with LaneNet guidance when guided).
    Model,
    /// The CAN rule alone: a degraded answer.
    CanRule,
    /// The guidance rule, LaneNet's masks and the CAN signals together: a degraded answer
    /// from the guidance tier, when the masks could be had by the deadline but the VLM's
    /// answer could not.
    GuidanceRule,
}

impl AnswerPath {
    /// As the answers say it, and as `lkalert_answers_total{path}` counts it.
    pub fn label(self) -> &'static str {
        match self {
            AnswerPath::Model => "model",
            AnswerPath::CanRule => "can_rule",
            AnswerPath::GuidanceRule => "guidance_rule",
        }
    }
}

/// The vehicle's stream after this frame (requests with a `vehicle_id`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct StreamReport {
    /// Mean probability of the vehicle's answered frames within the smoothing window ending at
    /// its newest frame, 0 to 1.
    pub smoothed_probability: f32,
    /// The vehicle's alert state: on once the smoothed probability reaches the on threshold,
    /// off only when it falls below the off threshold (`/v1/model` shows both).
    pub alert: bool,
    /// Frames averaged.
    pub frames_in_window: usize,
    /// This frame began a new stream for its vehicle: it continued a clock further back than
    /// the smoothing window from the vehicle's newest frame (a clock that jumped back, e.g.
    /// after a reboot), so the earlier frames and alert state were forgotten.
    pub restarted: bool,
}

/// The answer for one frame.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[schema(example = json!({
    "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11",
    "vehicle_id": "veh-0042",
    "timestamp": 1714956176.42,
    "alert": true,
    "probability": 0.87,
    "explanation": "Faded Laneline - the left marking is worn and barely visible.",
    "raw_text": "Yes. Faded Laneline - the left marking is worn and barely visible.",
    "guidance": {"lane_pixel_fraction": 0.031, "lane_count": 2, "coverage_left": 0.028, "coverage_right": 0.034, "nearest_left_offset": 0.21, "nearest_right_offset": 0.19, "mask_width": 512, "mask_height": 256, "binary_png": null, "instance_png": null},
    "model": {"name": "lkalert-qwen2.5-vl-3b-lora", "revision": "2026-01-20", "untrained": false},
    "answered_by": "model",
    "degraded": false,
    "degraded_reason": null,
    "batch_size": 4,
    "timings_ms": {"queue": 3.1, "decode": 1.2, "guidance": 41.0, "vision": 180.5, "prefill": 95.2, "generate": 310.7, "total": 633.0},
    "stream": {"smoothed_probability": 0.74, "alert": true, "frames_in_window": 3}
}))]
pub struct PredictResponse {
    pub request_id: Uuid,
    pub vehicle_id: Option<String>,
    pub timestamp: Option<f64>,
    /// Whether LKA is predicted to fail within the alert horizon.
    pub alert: bool,
    /// Probability of "Yes", 0 to 1.
    pub probability: f32,
    /// The model's reason, when it gave one.
    pub explanation: Option<String>,
    /// The generated text, verbatim.
    pub raw_text: String,
    /// `null` when the frame ran unguided.
    pub guidance: Option<GuidanceReport>,
    pub model: ModelRef,
    /// `model`: the VLM answered. `can_rule`: the CAN rule did; `guidance_rule`: the guidance
    /// rule did, from LaneNet's masks (reported in `guidance`) and the CAN signals (see
    /// `degraded`).
    pub answered_by: AnswerPath,
    /// True when the VLM did not answer and a rule did: the guidance rule where the guidance
    /// tier had the frame's masks in time, else the CAN rule (`batch_size` 0; `raw_text` is
    /// the rule's answer in the model's form; `guidance` is null for the CAN rule). See
    /// `degraded_reason` and the README's "Degraded answers".
    pub degraded: bool,
    pub degraded_reason: Option<crate::server::degraded::DegradedReason>,
    /// Items in the batch this frame ran in (0 for a degraded answer).
    pub batch_size: usize,
    pub timings_ms: TimingsMs,
    /// The vehicle's stream after this frame. Null when the request names no vehicle, or when
    /// the frame counted in no stream: the server's vehicle table was full of vehicles that
    /// are streaming (the frame is answered alone), or the vehicle's stream restarted while
    /// this frame ran.
    pub stream: Option<StreamReport>,
}

/// One item of a batch answer: a prediction or a problem, never both.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct BatchItemResult {
    /// Position in the request's `items`.
    pub index: usize,
    /// The HTTP status this item would have had on its own.
    pub status: u16,
    pub prediction: Option<PredictResponse>,
    pub error: Option<super::problem::Problem>,
}

#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct BatchResponse {
    pub request_id: Uuid,
    pub results: Vec<BatchItemResult>,
}

#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[schema(example = json!({"status": "ok"}))]
pub struct Health {
    pub status: String,
}

/// Readiness and why not.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[schema(example = json!({"ready": true, "draining": false, "workers_alive": 2, "workers": 2, "queue_occupancy": 0, "queue_high_water": 48, "reason": null}))]
pub struct Readiness {
    pub ready: bool,
    pub draining: bool,
    pub workers_alive: usize,
    pub workers: usize,
    /// Requests queued or being decoded.
    pub queue_occupancy: usize,
    pub queue_high_water: usize,
    /// Why the service is not ready.
    pub reason: Option<String>,
}

/// The limits a client must respect.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct Limits {
    pub workers: usize,
    pub max_batch_size: usize,
    pub max_wait_ms: u64,
    pub queue_capacity: usize,
    pub default_deadline_ms: u64,
    pub max_deadline_ms: u64,
    pub max_body_bytes: usize,
    pub max_image_bytes: usize,
    pub max_image_width: u32,
    pub max_image_height: u32,
    pub max_image_pixels: u64,
    pub max_batch_items: usize,
    pub default_max_new_tokens: usize,
    /// Admission's latency target as a multiple of an idle service's time; null: off.
    pub max_latency_factor: Option<f64>,
    /// When a request that does not say may get the CAN rule's answer.
    pub degraded: crate::server::degraded::DegradedMode,
}

/// What is loaded and the limits it is served with.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[schema(example = json!({
    "model": {"name": "lkalert-qwen2.5-vl-3b-lora", "revision": "2026-01-20", "untrained": false,
              "backbone": "Qwen2.5-VL-3B-Instruct", "dtype": "bf16", "requested_dtype": "bf16",
              "dtype_note": null, "bf16_kernels": null, "weights_placement": null, "device": "cuda:0",
              "adapter": "lora", "guidance": "lanenet.safetensors", "guided": true,
              "alert_threshold": 0.5, "max_new_tokens_limit": 64,
              "smoothing": {"window_s": null, "on": null, "off": null}},
    "limits": {"workers": 1, "max_batch_size": 8, "max_wait_ms": 5, "queue_capacity": 64,
               "default_deadline_ms": 2000, "max_deadline_ms": 30000, "max_body_bytes": 16777216,
               "max_image_bytes": 8388608, "max_image_width": 4096, "max_image_height": 4096,
               "max_image_pixels": 8847360, "max_batch_items": 32, "default_max_new_tokens": 48,
               "max_latency_factor": 2.0, "degraded": "when_needed"},
    "streams": {"smoothing_window_s": 1.5, "alert_on": 0.5, "alert_off": 0.4,
                "max_vehicles": 100000, "vehicle_idle_s": 300},
    "guidance_tier": {"threads": 1, "queue_capacity": 8, "expected_ms": 96.5}
}))]
pub struct ModelReport {
    pub model: ModelInfo,
    pub limits: Limits,
    pub streams: StreamSettings,
    /// The guidance tier; null when it is off or the pack has no LaneNet.
    pub guidance_tier: Option<GuidanceTierReport>,
}

/// LaneNet alone, answering degraded guided requests by the guidance rule.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct GuidanceTierReport {
    pub threads: usize,
    /// Frames waiting or running at most.
    pub queue_capacity: usize,
    /// LaneNet's mean time per frame so far, ms (learnt first on a blank frame as the server
    /// starts). A frame is taken only when the frames ahead of it and it, at this mean, end
    /// before the request gives up on them, just before its deadline.
    pub expected_ms: Option<f64>,
}

/// How vehicle streams are smoothed and bounded (the pack's values over the server's).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct StreamSettings {
    /// Seconds of a vehicle's frames averaged into its smoothed probability.
    pub smoothing_window_s: f64,
    /// The vehicle's alert turns on when the smoothed probability reaches this…
    pub alert_on: f32,
    /// …and off when it falls below this.
    pub alert_off: f32,
    /// Vehicles whose state is kept (the least recently seen are forgotten beyond it).
    pub max_vehicles: usize,
    /// Seconds after which a silent vehicle is forgotten.
    pub vehicle_idle_s: u64,
}
