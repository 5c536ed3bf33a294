//! Qwen2-VL / Qwen2.5-VL inference on candle, numerically equal to transformers.
//!
//! - [`config`]: `config.json` in both layouts.
//! - [`dtype`]: the dtype computed in on each device.
//! - [`bf16`]: which kernels make bf16 products on the CPU, and our own (decoding, and prompts
//!   on CPUs without bf16 instructions).
//! - [`products`]: the model's matrix products on the CPU, routed to the kernels below.
//! - [`dpbf16`]: prompt products by AVX512_BF16's `vdpbf16ps` (AMD Zen 4 and later).
//! - [`mkl`]: Intel MKL's GEMMs (f32, native bf16), loaded at run time.
//! - [`packed`]: bf16 weights packed once at load for MKL's bf16 GEMM (CPUs with AMX).
//! - `tiles`: what those kernels share: operands, column tasks, bf16 results from f32 tiles.
//! - [`weights`]: memory-mapped safetensors, both tensor-name conventions, shape checks.
//! - [`mapped`]: bf16 weights multiplied where they lie in the checkpoint's mapping.
//! - [`lora`]: PEFT LoRA adapters merged into the decoder at load.
//! - [`image_processor`]: transformers' Qwen2-VL image processor (smart_resize, patchify).
//! - [`prompt`]: the checkpoint's tokenizer and chat template.
//! - [`vision`]: the Qwen2-VL and Qwen2.5-VL vision towers.
//! - [`rope_index`]: the 3-D M-RoPE positions of a prompt.
//! - [`linear`]: the decoder's linear layers, with a matrix-vector path for decoding.
//! - [`text`]: the Qwen2 decoder with M-RoPE and a KV cache.
//! - [`cancel`]: whether a batch is still wanted, asked per layer of the long stages.
//! - [`model`]: vision + decoder over a left-padded batch.
//! - [`generate`]: batched greedy decoding and the alert probability.
//! - [`pipeline`]: the [`Vlm`] facade: checkpoint directory in, "images + text → answer".

mod attention;
pub mod bf16;
pub mod cancel;
pub mod config;
pub mod dpbf16;
pub mod dtype;
pub mod generate;
pub mod image_processor;
mod kernels;
pub mod linear;
pub mod lora;
pub mod mapped;
mod mapping_pages;
pub mod mkl;
pub mod model;
pub mod packed;
pub mod pipeline;
pub mod placement;
pub mod products;
pub mod prompt;
pub mod rope_index;
pub mod text;
mod tiles;
pub mod vision;
pub mod weights;

pub use cancel::StillWanted;
pub use config::{Family, VlmConfig};
pub use generate::{greedy_batch, DecodeTokens, GreedyOutput, StageTimings};
pub use model::{PromptInput, Qwen2Vl};
pub use pipeline::{Generation, Request, Vlm};
pub use tiles::Operand;
