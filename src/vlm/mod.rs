//! Qwen2-VL / Qwen2.5-VL inference on candle, numerically equal to transformers.

pub mod image_processor;
pub mod prompt;
