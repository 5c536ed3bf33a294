//! Writes a model pack of real size with random weights: a Qwen2.5-VL-3B (or 7B) shaped
//! checkpoint at its real widths and depths, so the service can be measured where it will be
//! deployed without any weights to download.
//!
//! What the pack holds, and why each part is as it is:
//! - `vlm/config.json`: the hub checkpoint's flat `config.json` values for the chosen model
//!   (widths, depths, window attention layers, token ids, mrope sections);
//! - `vlm/model-0000N-of-0000M.safetensors` + `model.safetensors.index.json`: every tensor the
//!   hub checkpoint has, in bf16, sharded as the hub does (so the sharded loader is what runs),
//!   each filled as transformers initialises it (weights random with its std of 0.02, here
//!   uniform from a generator seeded per tensor; norms 1; biases 0) and streamed to disk, never
//!   held in memory;
//! - `vlm/tokenizer.json`: the project's small byte-level BPE (the embedded default's), with its
//!   vocabulary padded by unreachable placeholders to 151643 entries so that Qwen2's special
//!   tokens get Qwen2's ids (`<|endoftext|>` 151643 … `<|video_pad|>` 151656): the prompt's image
//!   tokens, the stop tokens and the embedding rows they index are those of a real checkpoint;
//! - `vlm/preprocessor_config.json`: the hub processor config (`max_pixels` 12845056), so images
//!   are resized as the real model's are;
//! - `vlm/chat_template.json`, `tokenizer_config.json`, `generation_config.json`;
//! - `lkalert-pack.toml`: `untrained = true` (every answer says so), bf16, random LaneNet.
//!
//! Nothing it writes is committed: it is output (7.5 GB for 3B). transformers'
//! `from_pretrained` loads the same folder, which is how `tools/fullsize-check.sh` compares the
//! two on it.
//!
//! Usage: `make_random_pack --out DIR [--model qwen2.5-vl-3b|qwen2.5-vl-7b] [--seed N]`

#![recursion_limit = "256"]

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Parser, ValueEnum};
use half::bf16;
use rayon::prelude::*;
use serde_json::{json, Value};

#[derive(Parser)]
#[command(about = "Write a real-size Qwen2.5-VL model pack with random weights")]
struct Args {
    /// Folder to write the pack into (created; must not hold a pack already).
    #[arg(long)]
    out: PathBuf,
    /// Which hub checkpoint's shape to copy.
    #[arg(long, value_enum, default_value_t = Shape::Qwen25Vl3b)]
    model: Shape,
    /// Seed of the weights (each tensor's generator is derived from it and the tensor's name).
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Clone, Copy, ValueEnum)]
enum Shape {
    #[value(name = "qwen2.5-vl-3b")]
    Qwen25Vl3b,
    #[value(name = "qwen2.5-vl-7b")]
    Qwen25Vl7b,
}

/// The text widths that differ between the hub's Qwen2.5-VL checkpoints (the facts sheet's
/// table of config values); the vision tower is the same in both.
struct TextShape {
    name: &'static str,
    hidden: usize,
    intermediate: usize,
    layers: usize,
    heads: usize,
    kv_heads: usize,
    vocab: usize,
    tied: bool,
    max_window_layers: usize,
}

impl Shape {
    fn text(self) -> TextShape {
        match self {
            Shape::Qwen25Vl3b => TextShape {
                name: "qwen2.5-vl-3b",
                hidden: 2048,
                intermediate: 11008,
                layers: 36,
                heads: 16,
                kv_heads: 2,
                vocab: 151936,
                tied: true,
                max_window_layers: 70,
            },
            Shape::Qwen25Vl7b => TextShape {
                name: "qwen2.5-vl-7b",
                hidden: 3584,
                intermediate: 18944,
                layers: 28,
                heads: 28,
                kv_heads: 4,
                vocab: 152064,
                tied: false,
                max_window_layers: 28,
            },
        }
    }
}

const VISION_HIDDEN: usize = 1280;
const VISION_INTERMEDIATE: usize = 3420;
const VISION_DEPTH: usize = 32;
const VISION_HEADS: usize = 16;
const FULL_ATTENTION_BLOCKS: [usize; 4] = [7, 15, 23, 31];
const PATCH: usize = 14;
const TEMPORAL_PATCH: usize = 2;
const MERGE: usize = 2;
const HEAD_DIM: usize = 128;

/// Qwen2's special tokens and their ids (the first is where the BPE vocabulary ends).
const SPECIAL_TOKENS: [(&str, u32); 14] = [
    ("<|endoftext|>", 151643),
    ("<|im_start|>", 151644),
    ("<|im_end|>", 151645),
    ("<|object_ref_start|>", 151646),
    ("<|object_ref_end|>", 151647),
    ("<|box_start|>", 151648),
    ("<|box_end|>", 151649),
    ("<|quad_start|>", 151650),
    ("<|quad_end|>", 151651),
    ("<|vision_start|>", 151652),
    ("<|vision_end|>", 151653),
    ("<|vision_pad|>", 151654),
    ("<|image_pad|>", 151655),
    ("<|video_pad|>", 151656),
];

/// The hub splits the 3B checkpoint into shards of about this size.
const SHARD_BYTES: usize = 4 << 30;

/// The project's tokenizer and template, the same files the embedded default pack carries.
const BASE_TOKENIZER: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/vlm/qwen2_5_vl_tiny/tokenizer.json"
));
const BASE_TOKENIZER_CONFIG: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/vlm/qwen2_5_vl_tiny/tokenizer_config.json"
));
const CHAT_TEMPLATE: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/vlm/qwen2_5_vl_tiny/chat_template.json"
));

/// One tensor of the checkpoint: its hub name and shape.
struct TensorSpec {
    name: String,
    shape: Vec<usize>,
}

impl TensorSpec {
    fn new(name: impl Into<String>, shape: &[usize]) -> Self {
        Self {
            name: name.into(),
            shape: shape.to_vec(),
        }
    }

    fn elements(&self) -> usize {
        self.shape.iter().product()
    }

    /// transformers' initialisation: norms 1, biases 0, everything else N(0, 0.02) (here a
    /// uniform distribution of the same spread, cheaper to draw).
    fn fill(&self) -> Fill {
        if self.name.ends_with(".bias") {
            Fill::Constant(0.0)
        } else if self.name.contains("norm") || self.name.contains("ln_q") {
            Fill::Constant(1.0)
        } else {
            Fill::Uniform(0.02 * 3f32.sqrt())
        }
    }
}

enum Fill {
    Constant(f32),
    /// Uniform on [-a, a].
    Uniform(f32),
}

/// Every tensor of the hub checkpoint, in the hub's on-disk names (`visual.*`, `model.*`).
fn tensors(text: &TextShape) -> Vec<TensorSpec> {
    let mut t = Vec::new();
    let (e, iv) = (VISION_HIDDEN, VISION_INTERMEDIATE);
    t.push(TensorSpec::new(
        "visual.patch_embed.proj.weight",
        &[e, 3, TEMPORAL_PATCH, PATCH, PATCH],
    ));
    for i in 0..VISION_DEPTH {
        let p = format!("visual.blocks.{i}");
        t.push(TensorSpec::new(format!("{p}.norm1.weight"), &[e]));
        t.push(TensorSpec::new(format!("{p}.norm2.weight"), &[e]));
        t.push(TensorSpec::new(format!("{p}.attn.qkv.weight"), &[3 * e, e]));
        t.push(TensorSpec::new(format!("{p}.attn.qkv.bias"), &[3 * e]));
        t.push(TensorSpec::new(format!("{p}.attn.proj.weight"), &[e, e]));
        t.push(TensorSpec::new(format!("{p}.attn.proj.bias"), &[e]));
        for m in ["gate_proj", "up_proj"] {
            t.push(TensorSpec::new(format!("{p}.mlp.{m}.weight"), &[iv, e]));
            t.push(TensorSpec::new(format!("{p}.mlp.{m}.bias"), &[iv]));
        }
        t.push(TensorSpec::new(
            format!("{p}.mlp.down_proj.weight"),
            &[e, iv],
        ));
        t.push(TensorSpec::new(format!("{p}.mlp.down_proj.bias"), &[e]));
    }
    let merged = e * MERGE * MERGE;
    t.push(TensorSpec::new("visual.merger.ln_q.weight", &[e]));
    t.push(TensorSpec::new(
        "visual.merger.mlp.0.weight",
        &[merged, merged],
    ));
    t.push(TensorSpec::new("visual.merger.mlp.0.bias", &[merged]));
    t.push(TensorSpec::new(
        "visual.merger.mlp.2.weight",
        &[text.hidden, merged],
    ));
    t.push(TensorSpec::new("visual.merger.mlp.2.bias", &[text.hidden]));

    let (d, kv) = (text.hidden, text.kv_heads * HEAD_DIM);
    t.push(TensorSpec::new(
        "model.embed_tokens.weight",
        &[text.vocab, d],
    ));
    for l in 0..text.layers {
        let p = format!("model.layers.{l}");
        t.push(TensorSpec::new(format!("{p}.input_layernorm.weight"), &[d]));
        t.push(TensorSpec::new(
            format!("{p}.post_attention_layernorm.weight"),
            &[d],
        ));
        t.push(TensorSpec::new(
            format!("{p}.self_attn.q_proj.weight"),
            &[d, d],
        ));
        t.push(TensorSpec::new(format!("{p}.self_attn.q_proj.bias"), &[d]));
        t.push(TensorSpec::new(
            format!("{p}.self_attn.k_proj.weight"),
            &[kv, d],
        ));
        t.push(TensorSpec::new(format!("{p}.self_attn.k_proj.bias"), &[kv]));
        t.push(TensorSpec::new(
            format!("{p}.self_attn.v_proj.weight"),
            &[kv, d],
        ));
        t.push(TensorSpec::new(format!("{p}.self_attn.v_proj.bias"), &[kv]));
        t.push(TensorSpec::new(
            format!("{p}.self_attn.o_proj.weight"),
            &[d, d],
        ));
        let i = text.intermediate;
        t.push(TensorSpec::new(
            format!("{p}.mlp.gate_proj.weight"),
            &[i, d],
        ));
        t.push(TensorSpec::new(format!("{p}.mlp.up_proj.weight"), &[i, d]));
        t.push(TensorSpec::new(
            format!("{p}.mlp.down_proj.weight"),
            &[d, i],
        ));
    }
    t.push(TensorSpec::new("model.norm.weight", &[d]));
    if !text.tied {
        t.push(TensorSpec::new("lm_head.weight", &[text.vocab, d]));
    }
    t
}

/// The hub's flat `config.json` for the shape.
fn config_json(text: &TextShape) -> Value {
    json!({
        "architectures": ["Qwen2_5_VLForConditionalGeneration"],
        "model_type": "qwen2_5_vl",
        "attention_dropout": 0.0,
        "bos_token_id": 151643,
        "eos_token_id": 151645,
        "vision_start_token_id": 151652,
        "vision_end_token_id": 151653,
        "vision_token_id": 151654,
        "image_token_id": 151655,
        "video_token_id": 151656,
        "hidden_act": "silu",
        "hidden_size": text.hidden,
        "initializer_range": 0.02,
        "intermediate_size": text.intermediate,
        "max_position_embeddings": 128000,
        "max_window_layers": text.max_window_layers,
        "num_attention_heads": text.heads,
        "num_hidden_layers": text.layers,
        "num_key_value_heads": text.kv_heads,
        "rms_norm_eps": 1e-6,
        "rope_theta": 1000000.0,
        "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]},
        "sliding_window": 32768,
        "use_sliding_window": false,
        "tie_word_embeddings": text.tied,
        "torch_dtype": "bfloat16",
        "use_cache": true,
        "vocab_size": text.vocab,
        "vision_config": {
            "depth": VISION_DEPTH,
            "hidden_act": "silu",
            "hidden_size": VISION_HIDDEN,
            "intermediate_size": VISION_INTERMEDIATE,
            "num_heads": VISION_HEADS,
            "in_chans": 3,
            "out_hidden_size": text.hidden,
            "patch_size": PATCH,
            "spatial_merge_size": MERGE,
            "spatial_patch_size": PATCH,
            "temporal_patch_size": TEMPORAL_PATCH,
            "window_size": 112,
            "fullatt_block_indexes": FULL_ATTENTION_BLOCKS,
            "tokens_per_second": 2
        }
    })
}

/// The hub's `preprocessor_config.json` (Qwen2.5-VL-Instruct).
fn preprocessor_json() -> Value {
    json!({
        "image_processor_type": "Qwen2VLImageProcessor",
        "processor_class": "Qwen2_5_VLProcessor",
        "do_convert_rgb": true,
        "do_normalize": true,
        "do_rescale": true,
        "do_resize": true,
        "image_mean": [0.48145466, 0.4578275, 0.40821073],
        "image_std": [0.26862954, 0.26130258, 0.27577711],
        "min_pixels": 3136,
        "max_pixels": 12845056,
        "merge_size": MERGE,
        "patch_size": PATCH,
        "temporal_patch_size": TEMPORAL_PATCH,
        "resample": 3,
        "rescale_factor": 1.0 / 255.0
    })
}

fn generation_json() -> Value {
    // The hub file's stop and pad ids; greedy, which is how the service decodes.
    json!({
        "bos_token_id": 151643,
        "eos_token_id": [151645, 151643],
        "pad_token_id": 151643,
        "do_sample": false
    })
}

/// The project's BPE with Qwen2's special-token ids: the vocabulary is padded with entries no
/// merge can produce (a private-use character no text byte maps to under the byte-level
/// alphabet), then the special tokens take 151643 onwards.
fn tokenizer_json() -> Result<Value> {
    let mut tok: Value = serde_json::from_slice(BASE_TOKENIZER)?;
    let first_special = SPECIAL_TOKENS[0].1 as usize;
    let vocab = tok["model"]["vocab"]
        .as_object_mut()
        .context("the base tokenizer has no BPE vocabulary")?;
    let base_len = vocab.len();
    if base_len > first_special {
        bail!("the base tokenizer's vocabulary ({base_len}) is larger than Qwen2's");
    }
    for id in base_len..first_special {
        vocab.insert(format!("\u{E000}unused{id}"), json!(id));
    }
    let added = tok["added_tokens"]
        .as_array_mut()
        .context("the base tokenizer has no added tokens")?;
    for token in added.iter_mut() {
        let content = token["content"].as_str().unwrap_or_default().to_string();
        let Some((_, id)) = SPECIAL_TOKENS.iter().find(|(t, _)| *t == content) else {
            bail!("the base tokenizer's added token {content:?} is not one of Qwen2's");
        };
        token["id"] = json!(id);
    }
    if added.len() != SPECIAL_TOKENS.len() {
        bail!(
            "the base tokenizer has {} special tokens, Qwen2 {}",
            added.len(),
            SPECIAL_TOKENS.len()
        );
    }
    Ok(tok)
}

fn manifest(text: &TextShape) -> String {
    format!(
        r#"# A {name}-shaped pack with random weights, written by `make_random_pack`: real widths,
# depths and token ids, so load time, memory and per-sample time are those of the real model.
# Its answers mean nothing, and every answer says so (`untrained = true`).
name = "lkalert-random-{name}"
revision = "random-seeded"
untrained = true

[vlm]
checkpoint = "vlm"
dtype = "bf16"

[guidance]
lanenet = "random:20260112"
guided = true

[alert]
threshold = 0.5

[generation]
max_new_tokens = 64
"#,
        name = text.name
    )
}

/// splitmix64: a small, fast generator; each tensor gets its own stream so that shards can be
/// written in any order and a tensor's values depend only on the seed and its name.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

fn name_hash(name: &str) -> u64 {
    // FNV-1a: stable across builds, unlike the std hasher.
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Bytes of one tensor in bf16, filled chunk by chunk on all cores.
fn write_tensor(out: &mut impl Write, spec: &TensorSpec, seed: u64) -> Result<()> {
    const CHUNK: usize = 1 << 20;
    let n = spec.elements();
    let fill = spec.fill();
    let base = seed ^ name_hash(&spec.name);
    let mut buf = vec![0u8; CHUNK.min(n) * 2 * 8];
    let mut start = 0;
    while start < n {
        let len = (n - start).min(CHUNK * 8);
        let bytes = &mut buf[..len * 2];
        bytes
            .par_chunks_mut(CHUNK * 2)
            .enumerate()
            .for_each(|(c, chunk)| {
                let mut rng = SplitMix(base ^ ((start / CHUNK + c) as u64).wrapping_mul(31));
                for pair in chunk.chunks_exact_mut(2) {
                    let v = match fill {
                        Fill::Constant(v) => v,
                        Fill::Uniform(a) => {
                            // 24 random bits to [-1, 1), scaled.
                            let u = (rng.next() >> 40) as f32 / (1u64 << 23) as f32 - 1.0;
                            u * a
                        }
                    };
                    pair.copy_from_slice(&bf16::from_f32(v).to_le_bytes());
                }
            });
        out.write_all(bytes)?;
        start += len;
    }
    Ok(())
}

/// Writes `specs` as one safetensors file (header, then the tensors in order).
fn write_shard(path: &Path, specs: &[&TensorSpec], seed: u64) -> Result<usize> {
    let mut header = serde_json::Map::new();
    header.insert("__metadata__".into(), json!({"format": "pt"}));
    let mut offset = 0usize;
    for spec in specs {
        let bytes = spec.elements() * 2;
        header.insert(
            spec.name.clone(),
            json!({"dtype": "BF16", "shape": spec.shape, "data_offsets": [offset, offset + bytes]}),
        );
        offset += bytes;
    }
    let mut header = serde_json::to_vec(&Value::Object(header))?;
    // The data starts 8-byte aligned, as the safetensors writers leave it.
    while header.len() % 8 != 0 {
        header.push(b' ');
    }
    let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut out = BufWriter::with_capacity(8 << 20, file);
    out.write_all(&(header.len() as u64).to_le_bytes())?;
    out.write_all(&header)?;
    for spec in specs {
        write_tensor(&mut out, spec, seed)?;
    }
    out.flush()?;
    Ok(offset)
}

fn write_json(path: &Path, value: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value)? + "\n";
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

fn main() -> Result<()> {
    let args = Args::parse();
    let text = args.model.text();
    if args.out.join("lkalert-pack.toml").exists() {
        bail!("{} already holds a pack", args.out.display());
    }
    let vlm = args.out.join("vlm");
    std::fs::create_dir_all(&vlm).with_context(|| format!("creating {}", vlm.display()))?;

    write_json(&vlm.join("config.json"), &config_json(&text))?;
    write_json(&vlm.join("preprocessor_config.json"), &preprocessor_json())?;
    write_json(&vlm.join("generation_config.json"), &generation_json())?;
    write_json(&vlm.join("tokenizer.json"), &tokenizer_json()?)?;
    std::fs::write(vlm.join("tokenizer_config.json"), BASE_TOKENIZER_CONFIG)?;
    std::fs::write(vlm.join("chat_template.json"), CHAT_TEMPLATE)?;

    // Shards in tensor order, each closed once it passes the hub's shard size.
    let specs = tensors(&text);
    let mut shards: Vec<Vec<&TensorSpec>> = vec![Vec::new()];
    let mut in_shard = 0usize;
    for spec in &specs {
        let bytes = spec.elements() * 2;
        if in_shard > 0 && in_shard + bytes > SHARD_BYTES {
            shards.push(Vec::new());
            in_shard = 0;
        }
        shards.last_mut().expect("one shard at least").push(spec);
        in_shard += bytes;
    }
    let count = shards.len();
    let mut weight_map = serde_json::Map::new();
    let mut total = 0usize;
    for (i, shard) in shards.iter().enumerate() {
        let file = format!("model-{:05}-of-{:05}.safetensors", i + 1, count);
        let started = std::time::Instant::now();
        total += write_shard(&vlm.join(&file), shard, args.seed)?;
        eprintln!(
            "wrote {file}: {} tensors in {:.1} s",
            shard.len(),
            started.elapsed().as_secs_f64()
        );
        for spec in shard {
            weight_map.insert(spec.name.clone(), json!(file));
        }
    }
    write_json(
        &vlm.join("model.safetensors.index.json"),
        &json!({"metadata": {"total_size": total}, "weight_map": weight_map}),
    )?;
    std::fs::write(args.out.join("lkalert-pack.toml"), manifest(&text))?;
    eprintln!(
        "{}: {} tensors, {:.2} GB of bf16 in {count} shards",
        args.out.display(),
        specs.len(),
        total as f64 / 1e9
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::str::FromStr;

    use super::*;

    #[test]
    fn the_tokenizer_has_qwen2_special_ids_and_the_base_vocabulary() {
        let json = serde_json::to_string(&tokenizer_json().unwrap()).unwrap();
        let tok = tokenizers::Tokenizer::from_str(&json).unwrap();
        for (token, id) in SPECIAL_TOKENS {
            assert_eq!(tok.token_to_id(token), Some(id), "{token}");
        }
        assert_eq!(tok.get_vocab_size(true), 151657);
        let base: Value = serde_json::from_slice(BASE_TOKENIZER).unwrap();
        let base = tokenizers::Tokenizer::from_str(&base.to_string()).unwrap();
        // Ordinary text tokenises as the base tokenizer does (the padding is unreachable).
        let text = "Yes. The left lane line appears worn.";
        assert_eq!(
            tok.encode(text, false).unwrap().get_ids(),
            base.encode(text, false).unwrap().get_ids()
        );
        let ids = tok
            .encode(
                "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>",
                false,
            )
            .unwrap();
        let ids = ids.get_ids();
        assert_eq!(ids[0], 151644);
        assert_eq!(&ids[ids.len() - 3..], &[151652, 151655, 151653]);
    }

    #[test]
    fn the_3b_shape_has_the_hub_checkpoints_tensors() {
        let specs = tensors(&Shape::Qwen25Vl3b.text());
        // 32 vision blocks of 12 tensors, 36 decoder layers of 12, patch embed, merger (5),
        // embeddings and final norm; no lm_head (tied).
        assert_eq!(specs.len(), 1 + 32 * 12 + 5 + 1 + 36 * 12 + 1);
        let params: usize = specs.iter().map(TensorSpec::elements).sum();
        // Qwen2.5-VL-3B-Instruct: 3.75 B parameters.
        assert!((3.74e9..3.76e9).contains(&(params as f64)), "{params}");
        assert!(!specs.iter().any(|s| s.name == "lm_head.weight"));
        let specs7 = tensors(&Shape::Qwen25Vl7b.text());
        assert!(specs7.iter().any(|s| s.name == "lm_head.weight"));
        let params7: usize = specs7.iter().map(TensorSpec::elements).sum();
        // Qwen2.5-VL-7B-Instruct: 8.29 B parameters.
        assert!((8.28e9..8.30e9).contains(&(params7 as f64)), "{params7}");
    }

    #[test]
    fn weights_follow_transformers_initialisation() {
        let norm = TensorSpec::new("model.layers.0.input_layernorm.weight", &[8]);
        let bias = TensorSpec::new("visual.blocks.0.attn.qkv.bias", &[8]);
        let weight = TensorSpec::new("model.layers.0.mlp.up_proj.weight", &[64, 1024]);
        let mut bytes = Vec::new();
        for spec in [&norm, &bias, &weight] {
            write_tensor(&mut bytes, spec, 7).unwrap();
        }
        let values: Vec<f32> = bytes
            .chunks_exact(2)
            .map(|b| bf16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect();
        assert!(values[..8].iter().all(|&v| v == 1.0));
        assert!(values[8..16].iter().all(|&v| v == 0.0));
        let w = &values[16..];
        let mean = w.iter().sum::<f32>() / w.len() as f32;
        let std = (w.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / w.len() as f32).sqrt();
        assert!(
            mean.abs() < 1e-3 && (std - 0.02).abs() < 1e-3,
            "{mean} {std}"
        );
        // Another seed, other values; the same seed, the same values.
        let mut again = Vec::new();
        write_tensor(&mut again, &weight, 7).unwrap();
        assert_eq!(again, bytes[32..]);
        let mut other = Vec::new();
        write_tensor(&mut other, &weight, 8).unwrap();
        assert_ne!(other, again);
    }
}
