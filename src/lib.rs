//! lkalert: warns a driver 1–3 s before Lane Keeping Assist is about to fail, and says why.
//!
//! The data path, one module per hop:
//! - [`can`]: the vehicle's CAN/openpilot snapshot, typed, read from OpenLKA CSVs, and turned into
//!   prompt text.
//! - [`guidance`]: LaneNet (BiSeNetV2) lane masks, the "surrogate guidance" images.
//! - [`vlm`]: Qwen2-VL / Qwen2.5-VL inference (image processor, vision tower, M-RoPE decoder,
//!   LoRA merge, chat-template prompting, batched greedy generation).
//! - [`pipeline`]: the model behind the service — LaneNet guidance, then the VLM, per batch —
//!   and the embedded default model pack.
//! - [`server`]: the HTTP service: request → validation → queue/batcher → worker
//!   (guidance → VLM) → response, with metrics at each hop.
//! - [`eval`]: the paper's metrics over a labelled set (`lkalert eval`).
//! - [`cli`]: the `lkalert` command line.

pub mod can;
pub mod cli;
pub mod eval;
pub mod guidance;
pub mod pipeline;
pub mod server;
pub mod vlm;
