//! lkalert: warns a driver 1–3 s before Lane Keeping Assist is about to fail, and says why.
//!
//! The data path, one module per hop:
//! - [`vlm`]: Qwen2-VL / Qwen2.5-VL inference (image processor, vision tower, M-RoPE decoder,
//!   LoRA merge, chat-template prompting, batched greedy generation).
