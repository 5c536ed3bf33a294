//! `lkalert eval`: runs the model pipeline over a labelled set and reports the paper's metrics.

use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::can::PromptTemplate;
use crate::eval::{self, EvalOptions, FrameSelection, OpenLkaOptions, Report};
use crate::model::PipelineFactory;
use crate::pack::ModelPack;
use crate::pipeline::ModelFactory;

#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Model pack directory (with lkalert-pack.toml); the embedded default pack when absent.
    #[arg(long, env = "LKALERT_MODEL_PACK")]
    pub model_pack: Option<PathBuf>,
    #[command(flatten)]
    pub device: super::device::DeviceArgs,
    /// An OpenLKA folder (clip folders, annotation.json, clip CSVs) or a .jsonl manifest.
    #[arg(long)]
    pub data: PathBuf,
    /// Evaluate only the first N samples.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Samples per model batch.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Folder for metrics.json, predictions.jsonl, table.md, per_clip.csv, confusion_matrix.svg.
    #[arg(long, default_value = "eval-out")]
    pub out: PathBuf,
    /// OpenLKA frames to evaluate: only annotated ones, or all (unannotated ones count for
    /// classification only).
    #[arg(long, value_enum, default_value_t = FrameSelection::Annotated)]
    pub frames: FrameSelection,
    /// OpenLKA folder of normal driving: label every frame "No" instead of "Yes".
    #[arg(long)]
    pub normal: bool,
    /// Run without the lane masks, whatever the pack's mode.
    #[arg(long)]
    pub unguided: bool,
    /// Upper bound on generated tokens (the pack's limit by default).
    #[arg(long)]
    pub max_new_tokens: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

impl EvalArgs {
    pub fn options(&self) -> EvalOptions {
        EvalOptions {
            limit: self.limit,
            batch: self.batch,
            guided: self.unguided.then_some(false),
            max_new_tokens: self.max_new_tokens,
            progress: !self.quiet,
        }
    }

    pub fn openlka_options(&self) -> OpenLkaOptions {
        OpenLkaOptions {
            frames: self.frames,
            label_yes: !self.normal,
        }
    }
}

/// Loads the data, evaluates `pipeline` with the pack's prompt template, prints the table and
/// writes the output files. Returns the report (for callers that want the numbers).
pub fn run_with(
    args: &EvalArgs,
    pipeline: &dyn PipelineFactory,
    prompt: &PromptTemplate,
) -> Result<Report> {
    let dataset = eval::load(&args.data, args.openlka_options())
        .with_context(|| format!("loading the evaluation set {}", args.data.display()))?;
    eprintln!(
        "{}: {} samples ({} clips, {} frames, {} annotated, {} left out)",
        dataset.summary.source,
        dataset.samples.len(),
        dataset.summary.clips,
        dataset.summary.frames,
        dataset.summary.annotated_frames,
        dataset.summary.skipped_frames
    );
    let report = eval::run(
        pipeline,
        &dataset.samples,
        &dataset.summary,
        prompt,
        &args.options(),
    )?;
    print!("{}", eval::terminal_table(&report));
    let files = eval::write_outputs(&report, &args.out)?;
    for file in files {
        println!("wrote {}", file.display());
    }
    Ok(report)
}

/// `lkalert eval`: opens the model pack (the embedded default when none is given), loads its
/// pipeline (LaneNet guidance → VLM), and evaluates it with the pack's prompt template.
pub fn run(args: EvalArgs) -> Result<()> {
    let pack = match &args.model_pack {
        Some(dir) => ModelPack::open_dir(dir)?,
        None => crate::pack::default_pack()?,
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let device = args.device.device.open()?;
    let factory = ModelFactory::load(&pack, &device, threads)
        .with_context(|| format!("loading model pack `{}`", pack.manifest.name))?;
    if factory.info().untrained {
        eprintln!(
            "warning: model pack `{}` is UNTRAINED: its answers are not meaningful",
            pack.manifest.name
        );
    }
    run_with(&args, &factory, &pack.prompt)?;
    Ok(())
}
