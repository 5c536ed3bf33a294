//! Prefill and decode timings of the candle Qwen2.5-VL on the LKAlert input shape: a 526×330
//! frame and two 640×480 masks (after smart_resize: grids 24×38, 34×46, 34×46 → 1010 image
//! tokens) plus 174 text tokens, 1190 prompt tokens in all.
//!
//! `tools/bench_vlm_transformers.py` writes the random checkpoint this reads, times
//! transformers on the same input and runs this binary next to it. One JSON line per setting:
//! `{"impl","dtype","computes","batch","vision_s","prefill_s","decode_s_per_step"}`; `dtype` is the
//! one asked for, `computes` the one the service would use on this device (see `vlm::dtype`).
//!
//! Usage: `bench_vlm --model DIR [--dtype f32|bf16] [--batch N]... [--steps K] [--repeats R]
//! [--device cpu|cuda:N] [--keep-mapped]`; `--keep-mapped` computes from the checkpoint's
//! mapping, as a fresh server does before its weights are copied into memory.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use candle_core::DType;
use lkalert::vlm::{greedy_batch, DecodeTokens, PromptInput, Qwen2Vl};

/// The service's allocator, so that the benchmark measures what it runs.
#[global_allocator]
static ALLOCATOR: lkalert::cli::allocator::TensorAllocator =
    lkalert::cli::allocator::TensorAllocator;

/// Patch grids of the three LKAlert images after smart_resize (max_pixels 12845056).
const GRIDS: [[usize; 3]; 3] = [[1, 24, 38], [1, 34, 46], [1, 34, 46]];
const PREFIX_TEXT_TOKENS: usize = 20;
const SUFFIX_TEXT_TOKENS: usize = 154;

struct Args {
    model: PathBuf,
    dtypes: Vec<DType>,
    batches: Vec<usize>,
    steps: usize,
    repeats: usize,
    device: lkalert::cli::device::DeviceChoice,
    /// Compute from the checkpoint's mapping, as a fresh server does before its weights are
    /// copied into memory.
    keep_mapped: bool,
}

fn parse_args() -> Result<Args> {
    let mut args = Args {
        model: PathBuf::new(),
        dtypes: Vec::new(),
        batches: Vec::new(),
        steps: 8,
        repeats: 1,
        keep_mapped: false,
        device: lkalert::cli::device::DeviceChoice::Cpu,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--model" => args.model = PathBuf::from(value()?),
            "--dtype" => {
                let name = value()?;
                let dtype = lkalert::vlm::dtype::parse(&name)
                    .with_context(|| format!("unknown dtype {name}"))?;
                args.dtypes.push(dtype);
            }
            "--batch" => args.batches.push(value()?.parse()?),
            "--steps" => args.steps = value()?.parse()?,
            "--repeats" => args.repeats = value()?.parse()?,
            "--keep-mapped" => args.keep_mapped = true,
            "--device" => args.device = value()?.parse().map_err(anyhow::Error::msg)?,
            other => bail!("unknown argument {other}"),
        }
    }
    if args.model.as_os_str().is_empty() {
        bail!("--model DIR is required");
    }
    if args.dtypes.is_empty() {
        args.dtypes.push(DType::F32);
    }
    if args.batches.is_empty() {
        args.batches = vec![1, 4];
    }
    Ok(args)
}

/// The same token layout the transformers script builds: text, then each image wrapped in
/// vision_start/end, then text. Text ids are arbitrary ordinary tokens.
fn lkalert_prompt(model: &Qwen2Vl, grids: &[[usize; 3]]) -> PromptInput {
    let cfg = &model.config;
    let text_token = |i: usize| (1000 + (i * 7919) % 100_000) as u32;
    let mut ids: Vec<u32> = (0..PREFIX_TEXT_TOKENS).map(text_token).collect();
    for &grid in grids {
        ids.push(cfg.vision_start_token_id);
        ids.extend(std::iter::repeat_n(
            cfg.image_token_id,
            model.tokens_per_image(grid),
        ));
        ids.push(cfg.vision_end_token_id);
    }
    ids.extend((0..SUFFIX_TEXT_TOKENS).map(|i| text_token(PREFIX_TEXT_TOKENS + i)));
    let patch_dim =
        cfg.vision.in_channels * cfg.vision.temporal_patch_size * cfg.vision.patch_size.pow(2);
    let patches: usize = grids.iter().map(|[t, h, w]| t * h * w).sum();
    // Deterministic values in the range of normalised pixels.
    let pixel_values = (0..patches * patch_dim)
        .map(|i| ((i * 2654435761usize) % 1000) as f32 / 500.0 - 1.0)
        .collect();
    PromptInput {
        input_ids: ids,
        pixel_values,
        grids: grids.to_vec(),
    }
}

fn main() -> Result<()> {
    lkalert::cli::allocator::tune_for_tensors();
    let args = parse_args()?;
    let device = args.device.open()?;
    for &requested in &args.dtypes {
        // What the service would compute in on this device (half precision on the CPU: f32).
        let dtype = lkalert::vlm::dtype::plan(requested, &device).computes;
        let model = Qwen2Vl::load(&args.model, None, dtype, &device)?;
        if !args.keep_mapped {
            // The service's steady state: bf16 weights copied out of the mapping.
            let never = std::sync::atomic::AtomicBool::new(false);
            model.mapped_weights().copy_into_memory(&never);
        }
        let prompt = lkalert_prompt(&model, &GRIDS);
        // No stop tokens: every row decodes exactly `steps` more tokens.
        let tokens = DecodeTokens {
            stop: Vec::new(),
            yes: 0,
            no: 1,
        };
        // Warm-up on a small input that still touches every weight.
        let warm = lkalert_prompt(&model, &[[1, 4, 4]]);
        greedy_batch(&model, &[warm], &[2], &tokens)?;
        for &batch in &args.batches {
            let prompts = vec![prompt.clone(); batch];
            let budgets = vec![args.steps + 1; batch];
            let (mut vision, mut prefill, mut decode) = (f64::MAX, f64::MAX, f64::MAX);
            for _ in 0..args.repeats {
                let (_, t) = greedy_batch(&model, &prompts, &budgets, &tokens)?;
                vision = vision.min(t.vision.as_secs_f64());
                prefill = prefill.min((t.vision + t.prefill).as_secs_f64());
                decode = decode.min(t.generate.as_secs_f64() / t.decode_steps.max(1) as f64);
            }
            let line = serde_json::json!({
                "impl": "candle",
                "dtype": lkalert::vlm::dtype::name(requested),
                "computes": lkalert::vlm::dtype::name(dtype),
                "batch": batch,
                "prompt_tokens": prompt.input_ids.len(),
                "vision_s": vision,
                "prefill_s": prefill,
                "decode_s_per_step": decode,
            });
            println!("{line}");
        }
    }
    Ok(())
}
