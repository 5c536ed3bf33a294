//! `lkalert guidance --frame PATH... [--weights FILE] [--style openlka|plain] --out DIR`:
//! LaneNet guidance images and a lane summary for each frame.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::guidance::render::{encode_jpeg_q75, render, Style};
use crate::guidance::{Guidance, LaneNet};

#[derive(Debug, clap::Args)]
pub struct GuidanceArgs {
    #[command(flatten)]
    pub device: super::device::DeviceArgs,
    /// Dash-cam frames (JPEG or PNG, any size; resized to 512x256 like the public LaneNet).
    #[arg(long = "frame", required = true, num_args = 1..)]
    pub frames: Vec<PathBuf>,
    /// LaneNet weights converted by tools/lanenet/convert_checkpoint.py. Without it the network
    /// uses deterministic random weights (the images then carry no lane information).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// `openlka`: the dataset's 640x480 figures; `plain`: the bare 512x256 images.
    #[arg(long, value_enum, default_value = "openlka")]
    pub style: Style,
    /// Also write the figures as JPEG quality 75, as the OpenLKA dataset stores them.
    #[arg(long)]
    pub jpeg: bool,
    /// Frames per network batch.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Seed of the random weights used without --weights.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory (created if missing).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: GuidanceArgs) -> Result<()> {
    if args.batch == 0 {
        bail!("--batch must be at least 1");
    }
    let device = args.device.device.open()?;
    let lanenet = match &args.weights {
        Some(path) => LaneNet::load(path, &device)?,
        None => {
            tracing::warn!(
                "no --weights given: using random LaneNet weights (seed {})",
                args.seed
            );
            LaneNet::random(args.seed, &device)?
        }
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let names = output_names(&args.frames);
    for (paths, names) in args.frames.chunks(args.batch).zip(names.chunks(args.batch)) {
        let frames = paths
            .iter()
            .map(|p| Ok(crate::decode::open_image(p)?.to_rgb8()))
            .collect::<Result<Vec<_>>>()?;
        for ((guidance, name), path) in lanenet.run_batch(&frames)?.iter().zip(names).zip(paths) {
            write_outputs(&args, guidance, name, path)?;
        }
    }
    Ok(())
}

/// File stems for the outputs: the frame's stem, made unique with its position when two frames
/// share one (OpenLKA clips all name theirs `frame_NNNN`).
fn output_names(frames: &[PathBuf]) -> Vec<String> {
    let stems: Vec<String> = frames
        .iter()
        .map(|p| {
            p.file_stem()
                .map_or("frame".into(), |s| s.to_string_lossy().into_owned())
        })
        .collect();
    let mut seen = HashSet::new();
    let duplicated: HashSet<&String> = stems.iter().filter(|s| !seen.insert(*s)).collect();
    stems
        .iter()
        .enumerate()
        .map(|(i, s)| {
            if duplicated.contains(s) {
                format!("{s}_{i}")
            } else {
                s.clone()
            }
        })
        .collect()
}

fn write_outputs(args: &GuidanceArgs, guidance: &Guidance, name: &str, frame: &Path) -> Result<()> {
    let (binary, instance) = render(guidance, args.style)?;
    for (kind, img) in [("binary", &binary), ("instance", &instance)] {
        let path = args.out.join(format!("{kind}_{name}.png"));
        img.save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
        if args.jpeg {
            let path = args.out.join(format!("{kind}_{name}.jpg"));
            std::fs::write(&path, encode_jpeg_q75(img)?)
                .with_context(|| format!("writing {}", path.display()))?;
        }
    }
    let summary =
        serde_json::json!({ "frame": frame.display().to_string(), "summary": guidance.summary });
    let path = args.out.join(format!("summary_{name}.json"));
    std::fs::write(&path, serde_json::to_string_pretty(&summary)?)
        .with_context(|| format!("writing {}", path.display()))?;
    println!(
        "{}: {} lanes -> {}",
        frame.display(),
        guidance.summary.lane_count,
        args.out.join(format!("*_{name}.*")).display()
    );
    Ok(())
}
