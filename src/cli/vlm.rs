//! `lkalert vlm …`: run the vision-language model by hand, e.g. to check a checkpoint.

use std::path::PathBuf;

use anyhow::Result;
use candle_core::DType;
use clap::{Args, Subcommand, ValueEnum};

use crate::vlm::image_processor::open_image;
use crate::vlm::pipeline::{Request, Vlm};

#[derive(Debug, Subcommand)]
pub enum VlmCommand {
    /// Answer one user turn (images first, in order, then the prompt text).
    Generate(GenerateArgs),
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum DtypeArg {
    F32,
    Bf16,
    F16,
}

impl From<DtypeArg> for DType {
    fn from(d: DtypeArg) -> Self {
        match d {
            DtypeArg::F32 => DType::F32,
            DtypeArg::Bf16 => DType::BF16,
            DtypeArg::F16 => DType::F16,
        }
    }
}

#[derive(Debug, Args)]
pub struct GenerateArgs {
    #[command(flatten)]
    pub device: super::device::DeviceArgs,
    /// Checkpoint directory (config.json, safetensors, tokenizer, chat template, preprocessor).
    #[arg(long)]
    pub model: PathBuf,
    /// PEFT LoRA adapter directory, merged into the decoder at load.
    #[arg(long)]
    pub adapter: Option<PathBuf>,
    /// An image of the user turn; repeat for several, in order.
    #[arg(long = "image")]
    pub images: Vec<PathBuf>,
    /// The text of the user turn.
    #[arg(long)]
    pub prompt: String,
    #[arg(long, default_value_t = 64)]
    pub max_new_tokens: usize,
    #[arg(long, value_enum, default_value = "f32")]
    pub dtype: DtypeArg,
    /// Print {"text","token_ids","yes_probability","prompt_tokens","timings_ms"}.
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: VlmCommand) -> Result<()> {
    match cmd {
        VlmCommand::Generate(args) => generate(args),
    }
}

fn generate(args: GenerateArgs) -> Result<()> {
    let device = args.device.device.open()?;
    let vlm = Vlm::load(
        &args.model,
        args.adapter.as_deref(),
        args.dtype.into(),
        &device,
    )?;
    let images = args
        .images
        .iter()
        .map(open_image)
        .collect::<Result<Vec<_>>>()?;
    let request = Request {
        images,
        text: args.prompt,
        max_new_tokens: args.max_new_tokens,
    };
    let out = vlm.generate(&request)?;
    if args.json {
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        let t = out.timings;
        let value = serde_json::json!({
            "text": out.text,
            "token_ids": out.token_ids,
            "yes_probability": out.yes_probability,
            "prompt_tokens": out.prompt_tokens,
            "timings_ms": {
                "preprocess": ms(t.preprocess),
                "vision": ms(t.vision),
                "prefill": ms(t.prefill),
                "generate": ms(t.generate),
            },
        });
        println!("{value}");
    } else {
        println!("{}", out.text);
    }
    Ok(())
}
