//! `lkalert lanenet teacher|score`: the public LaneNet's masks in the OpenLKA sample as training
//! data for the project's own LaneNet weights, and a LaneNet scored against them on clips held
//! out from that training.
//!
//! Which clips are held out is one rule, shared by both commands: of the clips that have mask
//! figures, in path order, every `--heldout-every`-th (by default the 4th, 8th, …). Whole clips, so no
//! frame of a held-out clip (nor its neighbours half a second away) is seen in training. The
//! rule counts the clips under `--data`, so `score` must be given the same `--data` and
//! `--heldout-every` as the `teacher` run the weights were trained on (a subset would shift
//! which clips count as held out).

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use image::{GrayImage, RgbImage};
use serde_json::json;

use crate::eval::{load_openlka, FrameSelection, OpenLkaOptions, Sample};
use crate::guidance::postprocess::{cluster_lanes, PostprocessConfig, BACKGROUND, NOISE};
use crate::guidance::preprocess::resize_frame_bgr;
use crate::guidance::teacher::{
    lane_f1, lane_prior, prior_mask, recover_binary, recover_embedding, teacher_guidance,
};
use crate::guidance::{Guidance, LaneNet, INPUT_HEIGHT, INPUT_WIDTH};
use crate::pack::ModelPack;
use crate::pipeline::GuidanceImages;

#[derive(Debug, clap::Subcommand)]
pub enum LanenetCommand {
    /// Write the public LaneNet's masks (read back from the sample's figures) and the frames
    /// as training data.
    Teacher(TeacherArgs),
    /// Score a LaneNet against the public LaneNet's masks on the held-out clips.
    Score(ScoreArgs),
    /// How early the guidance rule (masks and CAN) alerts on each clip against the CAN rule
    /// alone: with the public LaneNet's masks, or with a LaneNet's.
    Rules(RulesArgs),
    /// What `score`'s figures mean on this data: two references scored the same way, no
    /// network run. The teacher's own mask of the next frame (half a second on), and one fixed
    /// mask, the training clips' lane prior.
    Baselines(BaselinesArgs),
}

#[derive(Debug, clap::Args)]
pub struct BaselinesArgs {
    #[command(flatten)]
    pub split: SplitArgs,
    /// Distance in pixels within which a lane pixel counts as matched.
    #[arg(long, default_value_t = 2)]
    pub tolerance: usize,
}

#[derive(Debug, clap::Args)]
pub struct RulesArgs {
    #[command(flatten)]
    pub split: SplitArgs,
    #[command(flatten)]
    pub device: super::device::DeviceArgs,
    /// Run these LaneNet weights for the masks; without `--weights` or `--model-pack`, the
    /// public LaneNet's masks read back from the sample's figures.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Run this model pack's LaneNet for the masks.
    #[arg(long, conflicts_with = "weights")]
    pub model_pack: Option<PathBuf>,
    /// Probability at or above which a rule's answer is an alert (the packs' default).
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f32,
    /// Write one JSON line per frame here.
    #[arg(long)]
    pub frames_out: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct SplitArgs {
    /// The OpenLKA folder (clip folders with frame_, binary_ and instance_NNNN.jpg).
    #[arg(long)]
    pub data: PathBuf,
    /// Every N-th clip with masks (in path order) is held out.
    #[arg(long, default_value_t = 4)]
    pub heldout_every: usize,
}

#[derive(Debug, clap::Args)]
pub struct TeacherArgs {
    #[command(flatten)]
    pub split: SplitArgs,
    /// TuSimple-style examples (image/, gt_binary_image/, gt_instance_image/) added to training.
    #[arg(long)]
    pub tusimple: Option<PathBuf>,
    /// DBSCAN's `min_samples` for the instance labels. The public post-process's 1000 leaves
    /// short or dashed lanes unclustered (noise), which would merge every lane of such a frame
    /// into one instance; the labels need each lane apart.
    #[arg(long, default_value_t = 150)]
    pub label_min_samples: usize,
    /// Output folder (new or empty).
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct ScoreArgs {
    #[command(flatten)]
    pub split: SplitArgs,
    #[command(flatten)]
    pub device: super::device::DeviceArgs,
    /// LaneNet weights (safetensors); without it, the pack's LaneNet.
    #[arg(long, conflicts_with = "random_seed")]
    pub weights: Option<PathBuf>,
    /// Deterministic random weights with this seed instead (what an untrained LaneNet scores).
    #[arg(long)]
    pub random_seed: Option<u64>,
    /// Model pack whose LaneNet is scored; the embedded default pack when absent.
    #[arg(long, env = "LKALERT_MODEL_PACK", conflicts_with_all = ["weights", "random_seed"])]
    pub model_pack: Option<PathBuf>,
    /// Score the training clips too (each split reported on its own).
    #[arg(long)]
    pub all: bool,
    /// Distance in pixels within which a lane pixel counts as matched.
    #[arg(long, default_value_t = 2)]
    pub tolerance: usize,
    /// Write one JSON line per frame here.
    #[arg(long)]
    pub frames_out: Option<PathBuf>,
}

pub fn run(cmd: LanenetCommand) -> Result<()> {
    match cmd {
        LanenetCommand::Teacher(args) => teacher(args),
        LanenetCommand::Score(args) => score(args),
        LanenetCommand::Rules(args) => rules(args),
        LanenetCommand::Baselines(args) => baselines(args),
    }
}

/// A frame with the public LaneNet's figures beside it.
pub struct TeacherFrame {
    pub sample: Sample,
    pub binary_figure: PathBuf,
    pub instance_figure: PathBuf,
    pub heldout: bool,
}

/// Every frame of `data` that has both figures, with its split.
pub fn teacher_frames(split: &SplitArgs) -> Result<Vec<TeacherFrame>> {
    if split.heldout_every < 2 {
        bail!("--heldout-every must be at least 2 (1 would hold out every clip)");
    }
    let options = OpenLkaOptions {
        frames: FrameSelection::All,
        label_yes: true,
    };
    let dataset = load_openlka(&split.data, options)?;
    let mut frames = Vec::new();
    let mut clips: Vec<String> = Vec::new();
    for sample in dataset.samples {
        let (Some(clip), Some(k)) = (sample.clip.clone(), sample.frame) else {
            continue;
        };
        let dir = sample
            .image
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        let binary_figure = dir.join(format!("binary_{k:04}.jpg"));
        let instance_figure = dir.join(format!("instance_{k:04}.jpg"));
        if !binary_figure.exists() || !instance_figure.exists() {
            continue;
        }
        if clips.last() != Some(&clip) {
            clips.push(clip);
        }
        let heldout = clips.len().is_multiple_of(split.heldout_every);
        frames.push(TeacherFrame {
            sample,
            binary_figure,
            instance_figure,
            heldout,
        });
    }
    if frames.is_empty() {
        bail!(
            "{}: no frame has binary_ and instance_ figures",
            split.data.display()
        );
    }
    Ok(frames)
}

fn open_rgb(path: &Path) -> Result<RgbImage> {
    Ok(crate::decode::open_image(path)?.to_rgb8())
}

impl TeacherFrame {
    /// The public LaneNet's guidance for this frame, read back from its two figures.
    fn teacher(&self, cfg: &PostprocessConfig) -> Result<Guidance> {
        teacher_guidance(
            &open_rgb(&self.binary_figure)?,
            &open_rgb(&self.instance_figure)?,
            cfg,
        )
    }
}

/// `lanenet`'s guidance for the frames of `chunk`, in one batch.
fn run_on(lanenet: &LaneNet, chunk: &[TeacherFrame]) -> Result<Vec<Guidance>> {
    let images = chunk
        .iter()
        .map(|f| open_rgb(&f.sample.image))
        .collect::<Result<Vec<_>>>()?;
    lanenet.run_batch(&images)
}

/// The LaneNet of the pack in `dir`.
fn pack_lanenet(dir: &Path, device: &candle_core::Device) -> Result<LaneNet> {
    Ok(GuidanceImages::load(&ModelPack::open_dir(dir)?, device)?
        .context("the pack has no LaneNet")?
        .into_lanenet())
}

fn bgr_to_rgb_image(bgr: Vec<u8>) -> RgbImage {
    let mut rgb = bgr;
    rgb.chunks_exact_mut(3).for_each(|p| p.swap(0, 2));
    RgbImage::from_raw(INPUT_WIDTH as u32, INPUT_HEIGHT as u32, rgb).expect("512x256x3")
}

/// Grey levels of the instance label image, as the public TuSimple generator writes them
/// (background 0, lane k at 20 + 50·k); up to five lanes, more share the last level.
fn lane_level(k: usize) -> u8 {
    (20 + 50 * k.min(4)) as u8
}

/// The teacher's instance labels: its post-process clusters the recovered colours; every lane
/// pixel of the raw mask that no cluster took (noise, or cleaned away as a small component) joins
/// the cluster whose mean colour is nearest, so binary and instance labels cover the same pixels.
fn instance_labels(
    binary: &[u8],
    colours: &[f32],
    cfg: &PostprocessConfig,
) -> Result<(Vec<u8>, usize)> {
    let clustering = cluster_lanes(binary, colours, 3, INPUT_WIDTH, INPUT_HEIGHT, cfg)?;
    let n = clustering.lane_count();
    let mut sums = vec![[0f64; 4]; n];
    for (i, &l) in clustering.labels.iter().enumerate() {
        if l >= 0 {
            let s = &mut sums[l as usize];
            (0..3).for_each(|c| s[c] += colours[i * 3 + c] as f64);
            s[3] += 1.0;
        }
    }
    let means: Vec<[f64; 3]> = sums
        .iter()
        .map(|s| [s[0] / s[3], s[1] / s[3], s[2] / s[3]])
        .collect();
    let mut out = vec![0u8; binary.len()];
    for (i, &b) in binary.iter().enumerate() {
        if b == 0 {
            continue;
        }
        let label = clustering.labels[i];
        let k = if label >= 0 {
            label as usize
        } else {
            debug_assert!(label == NOISE || label == BACKGROUND);
            (0..n)
                .min_by(|&a, &b| {
                    let d = |m: &[f64; 3]| {
                        (0..3)
                            .map(|c| (colours[i * 3 + c] as f64 - m[c]).powi(2))
                            .sum::<f64>()
                    };
                    d(&means[a]).total_cmp(&d(&means[b]))
                })
                .unwrap_or(0)
        };
        out[i] = lane_level(k);
    }
    Ok((out, n))
}

fn teacher(args: TeacherArgs) -> Result<()> {
    let out = &args.out;
    if out.exists() && std::fs::read_dir(out)?.next().is_some() {
        bail!("{} is not empty", out.display());
    }
    // Everything that can be refused is checked before anything is written.
    let frames = teacher_frames(&args.split)?;
    for split in ["train", "heldout"] {
        std::fs::create_dir_all(out.join(split))
            .with_context(|| format!("creating {}", out.join(split).display()))?;
    }
    let cfg = PostprocessConfig {
        dbscan_min_samples: args.label_min_samples,
        ..PostprocessConfig::default()
    };
    let mut manifest = std::fs::File::create(out.join("manifest.jsonl"))?;
    let (mut train, mut heldout) = (0usize, 0usize);
    for frame in frames {
        let binary = recover_binary(&open_rgb(&frame.binary_figure)?)
            .with_context(|| format!("{}", frame.binary_figure.display()))?;
        let colours = recover_embedding(&open_rgb(&frame.instance_figure)?)
            .with_context(|| format!("{}", frame.instance_figure.display()))?;
        let (instance, lanes) = instance_labels(&binary, &colours, &cfg)?;
        let input = bgr_to_rgb_image(resize_frame_bgr(&open_rgb(&frame.sample.image)?)?);
        let split = if frame.heldout { "heldout" } else { "train" };
        let stem = frame.sample.id.replace('/', "__");
        write_example(&out.join(split), &stem, &input, &binary, &instance)?;
        writeln!(
            manifest,
            "{}",
            json!({"id": frame.sample.id, "clip": frame.sample.clip, "split": split,
                   "stem": format!("{split}/{stem}"), "lanes": lanes,
                   "lane_fraction": binary.iter().filter(|&&b| b != 0).count() as f64 / binary.len() as f64})
        )?;
        if frame.heldout {
            heldout += 1;
        } else {
            train += 1;
        }
    }
    let mut tusimple = 0usize;
    if let Some(dir) = &args.tusimple {
        tusimple = write_tusimple(dir, &out.join("train"), &mut manifest)?;
    }
    println!(
        "{}: {train} training and {heldout} held-out OpenLKA frames, {tusimple} TuSimple examples",
        out.display()
    );
    Ok(())
}

fn write_example(
    dir: &Path,
    stem: &str,
    input: &RgbImage,
    binary: &[u8],
    instance: &[u8],
) -> Result<()> {
    let gray = |v: Vec<u8>| {
        GrayImage::from_raw(INPUT_WIDTH as u32, INPUT_HEIGHT as u32, v).expect("512x256")
    };
    let files = [
        (format!("{stem}_input.png"), None),
        (
            format!("{stem}_binary.png"),
            Some(gray(binary.iter().map(|&b| b * 255).collect())),
        ),
        (
            format!("{stem}_instance.png"),
            Some(gray(instance.to_vec())),
        ),
    ];
    for (name, img) in files {
        let path = dir.join(&name);
        match img {
            None => input.save(&path),
            Some(img) => img.save(&path),
        }
        .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// TuSimple examples: the frame resized as the service resizes, labels by nearest neighbour.
fn write_tusimple(dir: &Path, out: &Path, manifest: &mut std::fs::File) -> Result<usize> {
    let images = dir.join("image");
    let mut names: Vec<_> = std::fs::read_dir(&images)
        .with_context(|| format!("listing {}", images.display()))?
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.ends_with(".png") || n.ends_with(".jpg"))
        .collect();
    names.sort();
    let nearest = |path: &Path| -> Result<Vec<u8>> {
        let img = crate::decode::open_image(path)?.to_luma8();
        Ok(image::imageops::resize(
            &img,
            INPUT_WIDTH as u32,
            INPUT_HEIGHT as u32,
            image::imageops::FilterType::Nearest,
        )
        .into_raw())
    };
    for name in &names {
        let input = bgr_to_rgb_image(resize_frame_bgr(&open_rgb(&images.join(name))?)?);
        let label = Path::new(name).with_extension("png");
        let binary: Vec<u8> = nearest(&dir.join("gt_binary_image").join(&label))?
            .into_iter()
            .map(|v| u8::from(v > 127))
            .collect();
        let instance: Vec<u8> = nearest(&dir.join("gt_instance_image").join(&label))?
            .iter()
            .zip(&binary)
            .map(|(&v, &b)| if b == 0 { 0 } else { v.max(1) })
            .collect();
        let stem = format!("tusimple__{}", Path::new(name).with_extension("").display());
        write_example(out, &stem, &input, &binary, &instance)?;
        writeln!(
            manifest,
            "{}",
            json!({"id": stem, "clip": null, "split": "train", "stem": format!("train/{stem}")})
        )?;
    }
    Ok(names.len())
}

/// One frame's score.
#[derive(Debug, serde::Serialize)]
struct FrameScore {
    id: String,
    heldout: bool,
    f1: f64,
    precision: f64,
    recall: f64,
    /// Lanes the service's post-process finds in the student's full embedding (what it serves).
    lanes: usize,
    /// Lanes it finds in the student's first three channels: what the teacher's count is made
    /// from (its figure shows no more), so the two counts compare like with like.
    lanes_3ch: usize,
    teacher_lanes: usize,
}

fn score(args: ScoreArgs) -> Result<()> {
    let device = args.device.device.open()?;
    let lanenet = match (&args.weights, args.random_seed) {
        (Some(path), _) => LaneNet::load(path, &device)?,
        (None, Some(seed)) => LaneNet::random(seed, &device)?,
        (None, None) => match &args.model_pack {
            Some(dir) => pack_lanenet(dir, &device)?,
            None => GuidanceImages::load(&crate::pack::default_pack()?, &device)?
                .context("the pack has no LaneNet")?
                .into_lanenet(),
        },
    };
    let cfg = PostprocessConfig::default();
    let frames: Vec<TeacherFrame> = teacher_frames(&args.split)?
        .into_iter()
        .filter(|f| args.all || f.heldout)
        .collect();
    if frames.is_empty() {
        bail!(
            "{}: no clip is held out with --heldout-every {} (fewer clips with masks than that); \
             use --all to score every clip",
            args.split.data.display(),
            args.split.heldout_every
        );
    }
    let mut scores = Vec::with_capacity(frames.len());
    let mut out = match &args.frames_out {
        Some(p) => {
            Some(std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?)
        }
        None => None,
    };
    for chunk in frames.chunks(8) {
        for (frame, student) in chunk.iter().zip(run_on(&lanenet, chunk)?) {
            let teacher = frame.teacher(&cfg)?;
            let s = lane_f1(
                &student.binary,
                &teacher.binary,
                INPUT_WIDTH,
                INPUT_HEIGHT,
                args.tolerance,
            )?;
            let dims = student.embedding_dims;
            let first3: Vec<f32> = student
                .embedding
                .chunks_exact(dims)
                .flat_map(|e| e[..3.min(dims)].iter().copied())
                .collect();
            let lanes_3ch = Guidance::new(student.binary.clone(), first3, 3.min(dims), &cfg)?
                .summary
                .lane_count;
            let row = FrameScore {
                id: frame.sample.id.clone(),
                heldout: frame.heldout,
                f1: s.f1,
                precision: s.precision,
                recall: s.recall,
                lanes: student.summary.lane_count,
                lanes_3ch,
                teacher_lanes: teacher.summary.lane_count,
            };
            if let Some(out) = out.as_mut() {
                writeln!(out, "{}", serde_json::to_string(&row)?)?;
            }
            scores.push(row);
        }
    }
    let mut report = serde_json::Map::new();
    for (name, heldout) in [("heldout", true), ("train", false)] {
        let rows: Vec<&FrameScore> = scores.iter().filter(|r| r.heldout == heldout).collect();
        if rows.is_empty() {
            continue;
        }
        let n = rows.len() as f64;
        let mean = |f: fn(&FrameScore) -> f64| rows.iter().map(|r| f(r)).sum::<f64>() / n;
        let mut clips: Vec<&str> = rows
            .iter()
            .filter_map(|r| r.id.rsplit_once('/').map(|c| c.0))
            .collect();
        clips.dedup();
        report.insert(
            name.into(),
            json!({
                "frames": rows.len(),
                "clips": clips.len(),
                "mean_f1": mean(|r| r.f1),
                "mean_precision": mean(|r| r.precision),
                "mean_recall": mean(|r| r.recall),
                "lane_count_equal": rows.iter().filter(|r| r.lanes_3ch == r.teacher_lanes).count() as f64 / n,
                "served_lane_count_equal": rows.iter().filter(|r| r.lanes == r.teacher_lanes).count() as f64 / n,
                "teacher_frames_without_lanes": rows.iter().filter(|r| r.teacher_lanes == 0).count(),
                "tolerance_px": args.tolerance,
            }),
        );
    }
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// Thresholds of the lane prior tried on the training clips (shares of their frames).
const PRIOR_THRESHOLDS: [f32; 10] = [0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5];

/// The mean F1 of one fixed mask against each of `masks`.
fn fixed_mask_f1(fixed: &[u8], masks: &[&[u8]], tolerance: usize) -> Result<f64> {
    let mut sum = 0.0;
    for mask in masks {
        sum += lane_f1(fixed, mask, INPUT_WIDTH, INPUT_HEIGHT, tolerance)?.f1;
    }
    Ok(sum / masks.len().max(1) as f64)
}

/// Pairs (frame, the next frame of its clip), as indices into `frames`: the same clip and the
/// next frame number (half a second later), never across clips or gaps. `frames` must be in
/// [`teacher_frames`]' order (clips in path order, each clip's frames by number), which the
/// held-out rule relies on too.
fn next_frame_pairs(frames: &[TeacherFrame]) -> Vec<(usize, usize)> {
    frames
        .windows(2)
        .enumerate()
        .filter(|(_, w)| {
            w[0].sample.clip.is_some()
                && w[0].sample.clip == w[1].sample.clip
                && w[0]
                    .sample
                    .frame
                    .zip(w[1].sample.frame)
                    .is_some_and(|(a, b)| b == a + 1)
        })
        .map(|(i, _)| (i, i + 1))
        .collect()
}

fn baselines(args: BaselinesArgs) -> Result<()> {
    let frames = teacher_frames(&args.split)?;
    let masks = frames
        .iter()
        .map(|f| recover_binary(&open_rgb(&f.binary_figure)?))
        .collect::<Result<Vec<_>>>()?;
    let of_split = |heldout: bool| -> Vec<&[u8]> {
        frames
            .iter()
            .zip(&masks)
            .filter(|(f, _)| f.heldout == heldout)
            .map(|(_, m)| m.as_slice())
            .collect()
    };
    let (train, heldout) = (of_split(false), of_split(true));
    if train.is_empty() {
        bail!("no training clip under {}", args.split.data.display());
    }
    // The prior and its threshold come from the training clips alone, like trained weights.
    let share = lane_prior(&train)?;
    let mut best = (PRIOR_THRESHOLDS[0], f64::NEG_INFINITY);
    for t in PRIOR_THRESHOLDS {
        let f1 = fixed_mask_f1(&prior_mask(&share, t), &train, args.tolerance)?;
        if f1 > best.1 {
            best = (t, f1);
        }
    }
    let prior = prior_mask(&share, best.0);
    let pairs = next_frame_pairs(&frames);
    let mut report = serde_json::Map::new();
    for (name, split, is_heldout) in [("heldout", &heldout, true), ("train", &train, false)] {
        if split.is_empty() {
            continue;
        }
        let mut next = Vec::new();
        for &(a, b) in pairs
            .iter()
            .filter(|(a, _)| frames[*a].heldout == is_heldout)
        {
            next.push(
                lane_f1(
                    &masks[b],
                    &masks[a],
                    INPUT_WIDTH,
                    INPUT_HEIGHT,
                    args.tolerance,
                )?
                .f1,
            );
        }
        report.insert(
            name.into(),
            json!({
                "frames": split.len(),
                "lane_prior_mean_f1": fixed_mask_f1(&prior, split, args.tolerance)?,
                "next_frame_pairs": next.len(),
                "next_frame_mean_f1": next.iter().sum::<f64>() / next.len().max(1) as f64,
                "tolerance_px": args.tolerance,
            }),
        );
    }
    report.insert(
        "lane_prior".into(),
        json!({
            "from_training_frames": train.len(),
            "threshold": best.0,
            "training_mean_f1": best.1,
            "lane_pixels": prior.iter().filter(|&&p| p != 0).count(),
        }),
    );
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// One frame under both rules.
#[derive(Debug, serde::Serialize)]
struct RuleFrame {
    id: String,
    clip: String,
    heldout: bool,
    t_s: f64,
    failure: bool,
    can_probability: f32,
    guidance_probability: f32,
    guidance: crate::model::GuidanceSummary,
    guidance_explanation: Option<String>,
}

fn rules(args: RulesArgs) -> Result<()> {
    use crate::eval::timeline::{LeadTime, TimelineFrame};
    if !(0.0..=1.0).contains(&args.threshold) {
        bail!("--threshold {} is outside 0 to 1", args.threshold);
    }
    let lanenet = match (&args.weights, &args.model_pack) {
        (None, None) => None,
        (Some(path), _) => Some(LaneNet::load(path, &args.device.device.open()?)?),
        (None, Some(dir)) => Some(pack_lanenet(dir, &args.device.device.open()?)?),
    };
    let cfg = PostprocessConfig::default();
    let frames = teacher_frames(&args.split)?;
    let mut rows = Vec::with_capacity(frames.len());
    for chunk in frames.chunks(8) {
        let guidance: Vec<Guidance> = match &lanenet {
            Some(net) => run_on(net, chunk)?,
            None => chunk
                .iter()
                .map(|f| f.teacher(&cfg))
                .collect::<Result<_>>()?,
        };
        for (frame, g) in chunk.iter().zip(guidance) {
            let summary = crate::pipeline::guidance_summary(&g);
            let by_masks = crate::model::guidance_rule::assess(&summary, &frame.sample.can);
            rows.push(RuleFrame {
                id: frame.sample.id.clone(),
                clip: frame.sample.clip.clone().unwrap_or_default(),
                heldout: frame.heldout,
                t_s: crate::can::FRAME_PERIOD_S * frame.sample.frame.unwrap_or(0) as f64,
                failure: frame.sample.failure_frame,
                can_probability: crate::can::risk::assess(&frame.sample.can).probability,
                guidance_probability: by_masks.probability,
                guidance_explanation: by_masks.explanation(),
                guidance: summary,
            });
        }
    }
    if let Some(path) = &args.frames_out {
        let mut out =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        for row in &rows {
            writeln!(out, "{}", serde_json::to_string(row)?)?;
        }
    }
    // Per clip: when each rule first alerts against the first labelled failure frame.
    let timeline = |clip: &[&RuleFrame], p: fn(&RuleFrame) -> f32| -> LeadTime {
        let frames: Vec<TimelineFrame> = clip
            .iter()
            .map(|r| TimelineFrame {
                t_s: r.t_s,
                probability: Some(f64::from(p(r))),
                smoothed_probability: None,
                alert: Some(p(r) >= args.threshold),
                stream_alert: None,
                degraded: true,
                failure: r.failure,
            })
            .collect();
        LeadTime::of(&frames)
    };
    let mut clips: Vec<&str> = rows.iter().map(|r| r.clip.as_str()).collect();
    clips.dedup();
    let mut per_clip = Vec::new();
    for clip in &clips {
        let frames: Vec<&RuleFrame> = rows.iter().filter(|r| r.clip == *clip).collect();
        let can = timeline(&frames, |r| r.can_probability);
        let guided = timeline(&frames, |r| r.guidance_probability);
        per_clip.push(json!({
            "clip": clip, "heldout": frames[0].heldout, "frames": frames.len(),
            "first_failure_t_s": can.first_failure_t_s,
            "can_rule": {"first_alert_t_s": can.first_alert_t_s, "lead_time_s": can.lead_time_s},
            "guidance_rule": {"first_alert_t_s": guided.first_alert_t_s, "lead_time_s": guided.lead_time_s},
        }));
    }
    let mut report = serde_json::Map::new();
    report.insert(
        "masks".into(),
        json!(match (&args.weights, &args.model_pack) {
            (Some(w), _) => format!("LaneNet weights {}", w.display()),
            (None, Some(p)) => format!("the LaneNet of pack {}", p.display()),
            (None, None) => "the public LaneNet's, from the sample's figures".to_string(),
        }),
    );
    for (name, heldout) in [("heldout", true), ("train", false)] {
        let clips: Vec<&serde_json::Value> = per_clip
            .iter()
            .filter(|c| c["heldout"] == heldout)
            .collect();
        if clips.is_empty() {
            continue;
        }
        let frames: Vec<&RuleFrame> = rows.iter().filter(|r| r.heldout == heldout).collect();
        let rule = |key: &str, p: fn(&RuleFrame) -> f32| {
            let leads: Vec<f64> = clips
                .iter()
                .filter_map(|c| c[key]["lead_time_s"].as_f64())
                .collect();
            let share = |keep: fn(&RuleFrame) -> bool| {
                let kept: Vec<&&RuleFrame> = frames.iter().filter(|r| keep(r)).collect();
                let alerted = kept.iter().filter(|r| p(r) >= args.threshold).count();
                (!kept.is_empty()).then(|| alerted as f64 / kept.len() as f64)
            };
            json!({
                "clips_alerted_by_first_failure": leads.iter().filter(|&&l| l >= 0.0).count(),
                "clips_first_alert_after_failure": leads.iter().filter(|&&l| l < 0.0).count(),
                "mean_lead_time_s": (!leads.is_empty()).then(|| leads.iter().sum::<f64>() / leads.len() as f64),
                "failure_frames_alerted": share(|r| r.failure),
                "other_frames_alerted": share(|r| !r.failure),
            })
        };
        report.insert(
            name.into(),
            json!({
                "clips": clips.len(),
                "clips_with_failure": clips.iter().filter(|c| !c["first_failure_t_s"].is_null()).count(),
                "frames": frames.len(),
                "can_rule": rule("can_rule", |r| r.can_probability),
                "guidance_rule": rule("guidance_rule", |r| r.guidance_probability),
            }),
        );
    }
    report.insert("clips".into(), json!(per_clip));
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
