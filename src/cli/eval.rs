//! `lkalert eval`: runs the model pipeline over a labelled set and reports the paper's metrics.

use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::can::PromptTemplate;
use crate::eval::metrics::calibration::ThresholdGoal;
use crate::eval::{self, EvalOptions, FrameSelection, OpenLkaOptions, Report};
use crate::model::smoothing::DEFAULT_OFF_MARGIN;
use crate::model::PipelineFactory;
use crate::pack::{AlertSettings, ModelPack};
use crate::pipeline::ModelFactory;

/// The labelled set a command reads (`eval`, `dataset export`).
#[derive(Debug, Clone, clap::Args)]
pub struct LabelledSet {
    /// An OpenLKA folder (clip folders, annotation.json, clip CSVs) or a .jsonl manifest.
    #[arg(long)]
    pub data: PathBuf,
    /// OpenLKA frames to read: only annotated ones (each with a reason), or all (unannotated
    /// ones count for classification only).
    #[arg(long, value_enum, default_value_t = FrameSelection::Annotated)]
    pub frames: FrameSelection,
    /// OpenLKA folder of normal driving: label every frame "No" instead of "Yes".
    #[arg(long)]
    pub normal: bool,
}

impl LabelledSet {
    pub fn load(&self) -> Result<eval::Dataset> {
        let options = OpenLkaOptions {
            frames: self.frames,
            label_yes: !self.normal,
        };
        eval::load(&self.data, options).with_context(|| format!("loading {}", self.data.display()))
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Model pack directory (with lkalert-pack.toml); the embedded default pack when absent.
    #[arg(long, env = "LKALERT_MODEL_PACK")]
    pub model_pack: Option<PathBuf>,
    #[command(flatten)]
    pub device: super::device::DeviceArgs,
    #[command(flatten)]
    pub set: LabelledSet,
    /// Evaluate only the first N samples.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Samples per model batch.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Folder for metrics.json, predictions.jsonl, table.md, per_clip.csv, confusion_matrix.svg.
    #[arg(long, default_value = "eval-out")]
    pub out: PathBuf,
    /// Run without the lane masks, whatever the pack's mode.
    #[arg(long)]
    pub unguided: bool,
    /// Upper bound on generated tokens (the pack's limit by default).
    #[arg(long)]
    pub max_new_tokens: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// What the thresholds chosen on the set should achieve: `best-f1`, or `recall:R` (the
    /// highest threshold whose recall is at least R: few missed failures).
    #[arg(long, default_value = "best-f1")]
    pub threshold_goal: ThresholdGoal,
    /// Write a copy of the pack here with `[alert] threshold`, `alert_on` and `alert_off` set
    /// from the thresholds chosen on this set, and this evaluation's report beside it.
    #[arg(long)]
    pub write_pack: Option<PathBuf>,
}

impl EvalArgs {
    pub fn options(&self) -> EvalOptions {
        EvalOptions {
            limit: self.limit,
            batch: self.batch,
            guided: self.unguided.then_some(false),
            max_new_tokens: self.max_new_tokens,
            progress: !self.quiet,
            threshold_goal: self.threshold_goal,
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
    let dataset = args.set.load().context("the evaluation set")?;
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
    // Many samples follow: weights read into memory at load, not computed from the mapping.
    crate::vlm::weights::copy_weights_at_load(true);
    let factory = ModelFactory::load(&pack, &device, threads)
        .with_context(|| format!("loading model pack `{}`", pack.manifest.name))?;
    if factory.info().untrained {
        eprintln!(
            "warning: model pack `{}` is UNTRAINED: its answers are not meaningful",
            pack.manifest.name
        );
    }
    let report = run_with(&args, &factory, &pack.prompt)?;
    if let Some(dir) = &args.write_pack {
        write_pack(&pack, &report, dir)?;
    }
    Ok(())
}

/// The alert settings the evaluation chose: the raw probability's threshold, the smoothed
/// one's as `alert_on`, and `alert_off` as far below it as the pack had it (or the default
/// margin).
pub fn chosen_alert(pack: &ModelPack, report: &Report) -> Result<AlertSettings> {
    let t = &report.thresholds;
    let (Some(raw), Some(smoothed)) = (&t.raw, &t.smoothed) else {
        anyhow::bail!(
            "no threshold can be chosen: the set has no positive (\"Yes\") sample with a \
             probability{}",
            if t.raw.is_some() {
                " in a clip's frame order (smoothing needs frame indices)"
            } else {
                ""
            }
        );
    };
    let a = &pack.manifest.alert;
    let margin = match (a.alert_on, a.alert_off) {
        (Some(on), Some(off)) => on - off,
        _ => DEFAULT_OFF_MARGIN,
    };
    let alert_on = smoothed.threshold as f32;
    Ok(AlertSettings {
        threshold: raw.threshold as f32,
        alert_on,
        alert_off: (alert_on - margin).max(0.0),
    })
}

/// `--write-pack`: the copy with the chosen thresholds, and the report in its `eval/`.
fn write_pack(pack: &ModelPack, report: &Report, dir: &std::path::Path) -> Result<()> {
    let alert = chosen_alert(pack, report)?;
    let goal = match report.thresholds.goal {
        ThresholdGoal::BestF1 => "the best F1".to_string(),
        ThresholdGoal::MinRecall { recall } => format!("a recall of at least {recall}"),
    };
    let note = format!(
        "Thresholds chosen by `lkalert eval` for {goal} on {} ({} samples); its report is in eval/.",
        report.dataset.source, report.samples
    );
    let copy = pack.write_copy(dir, alert, &note)?;
    eval::write_outputs(report, &dir.join(crate::pack::REPORT_DIR))?;
    println!(
        "wrote pack {} (threshold {}, alert_on {}, alert_off {})",
        dir.display(),
        copy.manifest.alert.threshold,
        alert.alert_on,
        alert.alert_off
    );
    Ok(())
}
