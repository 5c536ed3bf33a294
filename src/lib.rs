//! lkalert: warns a driver 1–3 s before Lane Keeping Assist is about to fail, and says why.
//!
//! The data path, one module per hop:
//! - [`decode`]: frames decoded exactly as the reference pipelines decode them (JPEG through
//!   libjpeg-turbo, as PIL and OpenCV).
//! - [`can`]: the vehicle's CAN/openpilot snapshot, typed, read from OpenLKA CSVs, and turned into
//!   prompt text.
//! - [`guidance`]: LaneNet (BiSeNetV2) lane masks, the "surrogate guidance" images.
//! - [`vlm`]: Qwen2-VL / Qwen2.5-VL inference (image processor, vision tower, M-RoPE decoder,
//!   LoRA merge, chat-template prompting, batched greedy generation).
//! - [`model`]: the seam between whoever runs the model and the model: what a worker hands it
//!   for a batch (prepared items) and gets back (outputs, per-item errors, stage timings), what
//!   is loaded ([`model::ModelInfo`]), and answer parsing. No HTTP in it.
//! - [`pack`]: model packs — the manifest naming a model's files, loading them from a folder
//!   or the binary, and the embedded default pack.
//! - [`pipeline`]: the real model behind the seam — LaneNet guidance, then the VLM, per batch —
//!   loaded from a pack.
//! - [`server`]: the HTTP service: request → validation → queue/batcher → worker
//!   (guidance → VLM) → response, with metrics at each hop.
//! - [`eval`]: the paper's metrics over a labelled set (`lkalert eval`).
//! - [`cli`]: the `lkalert` command line; the one place that composes a pack, a pipeline and
//!   the service or the eval runner.
//!
//! Layering, from the bottom: `decode`, `can`, `guidance`, `vlm` → `model` → `pack` → `pipeline`; `server`
//! and `eval` each build on `model` (and `pack`) and never on each other; `cli` on all of them.
//! `tests/layering.rs` holds the code to it.

pub mod can;
pub mod cli;
pub mod decode;
pub mod eval;
pub mod guidance;
pub mod model;
pub mod pack;
pub mod pipeline;
pub mod server;
pub mod simd;
pub mod vlm;
