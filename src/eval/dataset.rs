//! Labelled samples to evaluate, from an OpenLKA folder or a JSONL manifest (formats in the
//! [module docs](super)).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::can::{CanSnapshot, Clip};

/// One labelled frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sample {
    /// `<clip>/frame_NNNN` for OpenLKA; the manifest's `id`, else `line N`.
    pub id: String,
    /// Clip name (OpenLKA: the clip folder relative to the dataset root).
    pub clip: Option<String>,
    pub frame: Option<usize>,
    pub image: PathBuf,
    pub can: CanSnapshot,
    /// The reference verdict: an LKA failure is coming ("Yes").
    pub label_yes: bool,
    /// A labelled failure frame: an `annotation.json` entry (OpenLKA), a "Yes" sample
    /// (manifest). The lead time of a clip's alerts is measured against the first.
    pub failure_frame: bool,
    /// The reference reason for a "Yes" sample, when known.
    pub reason: Option<String>,
}

impl Sample {
    /// The reference answer the model's text is scored against: `Yes. <reason>` or `No.`,
    /// the answer form the model is trained on. `None` for a "Yes" sample without a reason:
    /// it counts for the classification metrics only.
    pub fn reference_answer(&self) -> Option<String> {
        if self.label_yes {
            self.reason.as_ref().map(|r| format!("Yes. {r}"))
        } else {
            Some("No.".to_string())
        }
    }
}

/// Which frames of an OpenLKA clip become samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum FrameSelection {
    /// Only frames with an `annotation.json` entry (each has a reference reason).
    #[default]
    Annotated,
    /// Every `frame_NNNN.jpg`; frames without an entry count for classification only.
    All,
}

/// How an OpenLKA folder is read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpenLkaOptions {
    pub frames: FrameSelection,
    /// The label of every frame: "Yes" for the failure set, "No" for a normal-driving set
    /// stored in the same layout.
    pub label_yes: bool,
}

impl Default for OpenLkaOptions {
    fn default() -> Self {
        OpenLkaOptions {
            frames: FrameSelection::Annotated,
            label_yes: true,
        }
    }
}

/// Samples and what was found while reading them.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub samples: Vec<Sample>,
    pub summary: DatasetSummary,
}

#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct DatasetSummary {
    /// Where the samples came from.
    pub source: String,
    /// Clip folders (OpenLKA) or distinct `clip` values (manifest).
    pub clips: usize,
    /// Frames found (OpenLKA: every `frame_NNNN.jpg`; manifest: every line).
    pub frames: usize,
    /// Frames that have a reference reason.
    pub annotated_frames: usize,
    /// Frames left out by the frame selection.
    pub skipped_frames: usize,
}

/// Reads `path`: a `.jsonl` file is a manifest, a folder is the OpenLKA layout.
pub fn load(path: &Path, openlka: OpenLkaOptions) -> Result<Dataset> {
    if path.is_dir() {
        load_openlka(path, openlka)
    } else if path.extension().is_some_and(|e| e == "jsonl") {
        load_manifest(path)
    } else if path.exists() {
        bail!(
            "{}: expected an OpenLKA folder or a .jsonl manifest",
            path.display()
        )
    } else {
        bail!("{}: no such file or folder", path.display())
    }
}

/// One entry of a clip's `annotation.json` (the other keys are the annotator's steps).
#[derive(Debug, Deserialize)]
struct AnnotationEntry {
    frame: String,
    #[serde(default)]
    reason: Option<String>,
}

/// Reads every clip folder under `root` (any depth) in path order.
pub fn load_openlka(root: &Path, options: OpenLkaOptions) -> Result<Dataset> {
    let mut clip_dirs = Vec::new();
    find_clip_dirs(root, &mut clip_dirs)?;
    clip_dirs.sort();
    if clip_dirs.is_empty() {
        bail!(
            "{}: no clip folder (one holding frame_NNNN.jpg)",
            root.display()
        );
    }
    let mut summary = DatasetSummary {
        source: root.display().to_string(),
        clips: clip_dirs.len(),
        ..Default::default()
    };
    let mut samples = Vec::new();
    for dir in &clip_dirs {
        let name = clip_name(root, dir);
        let clip = Clip::open(dir).with_context(|| format!("clip {name}"))?;
        let reasons = read_annotations(dir)?;
        let frames = clip.frame_indices()?;
        summary.frames += frames.len();
        summary.annotated_frames += reasons.keys().filter(|k| frames.contains(k)).count();
        for k in frames {
            let reason = reasons.get(&k).cloned();
            if reason.is_none() && options.frames == FrameSelection::Annotated {
                summary.skipped_frames += 1;
                continue;
            }
            let can = clip
                .csv
                .snapshot_for_frame(k)
                .with_context(|| format!("clip {name}, frame {k}"))?;
            samples.push(Sample {
                id: format!("{name}/frame_{k:04}"),
                clip: Some(name.clone()),
                frame: Some(k),
                image: clip.frame_path(k),
                can,
                label_yes: options.label_yes,
                failure_frame: options.label_yes && reason.is_some(),
                reason: reason.flatten(),
            });
        }
    }
    Ok(Dataset { samples, summary })
}

/// The clip folder relative to the dataset root; its own name when the root is the clip.
fn clip_name(root: &Path, dir: &Path) -> String {
    let relative = dir.strip_prefix(root).unwrap_or(dir);
    let relative = if relative.as_os_str().is_empty() {
        Path::new(dir.file_name().unwrap_or(dir.as_os_str()))
    } else {
        relative
    };
    relative.to_string_lossy().replace('\\', "/")
}

fn find_clip_dirs(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let mut has_frames = false;
    let entries = std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))?;
    for entry in entries {
        let entry = entry.with_context(|| format!("listing {}", dir.display()))?;
        let path = entry.path();
        if path.is_dir() {
            find_clip_dirs(&path, out)?;
        } else if is_frame_name(&entry.file_name().to_string_lossy()) {
            has_frames = true;
        }
    }
    if has_frames {
        out.push(dir.to_path_buf());
    }
    Ok(())
}

fn is_frame_name(name: &str) -> bool {
    frame_index(name).is_some()
}

/// `frame_0003.jpg` → 3.
fn frame_index(name: &str) -> Option<usize> {
    name.strip_prefix("frame_")?
        .strip_suffix(".jpg")?
        .parse()
        .ok()
}

/// The labelled failure frames of a clip folder: frame index → reason (`None` inside when the
/// entry has no usable reason). A clip without `annotation.json` has no entries.
pub fn read_annotations(dir: &Path) -> Result<BTreeMap<usize, Option<String>>> {
    let path = dir.join("annotation.json");
    if !path.exists() {
        return Ok(BTreeMap::new());
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let entries: Vec<AnnotationEntry> = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a list of annotation entries", path.display()))?;
    let mut reasons = BTreeMap::new();
    for (i, entry) in entries.into_iter().enumerate() {
        let k = frame_index(&entry.frame).with_context(|| {
            format!(
                "{}: entry {i}: `frame` = {:?} is not frame_NNNN.jpg",
                path.display(),
                entry.frame
            )
        })?;
        if !dir.join(&entry.frame).is_file() {
            bail!(
                "{}: entry {i} names {} which is not in the clip",
                path.display(),
                entry.frame
            );
        }
        let reason = entry
            .reason
            .map(|r| r.trim().to_string())
            .filter(|r| !r.is_empty());
        reasons.insert(k, reason);
    }
    Ok(reasons)
}

/// One line of a JSONL manifest.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestLine {
    #[serde(default)]
    id: Option<String>,
    #[serde(default)]
    clip: Option<String>,
    #[serde(default)]
    frame: Option<usize>,
    /// The dash-cam frame, relative to the manifest's folder (or absolute).
    image: PathBuf,
    can: CanSnapshot,
    label: ManifestLabel,
    #[serde(default)]
    reason: Option<String>,
}

#[derive(Debug, Clone, Copy, Deserialize)]
enum ManifestLabel {
    Yes,
    No,
}

/// Reads a JSONL manifest; blank lines are skipped, images are checked to exist.
pub fn load_manifest(path: &Path) -> Result<Dataset> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading manifest {}", path.display()))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let mut samples = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let line_no = i + 1;
        let sample = manifest_sample(line, line_no, base)
            .with_context(|| format!("{}: line {line_no}", path.display()))?;
        samples.push(sample);
    }
    if samples.is_empty() {
        bail!("{}: the manifest has no samples", path.display());
    }
    let clips: std::collections::BTreeSet<_> =
        samples.iter().filter_map(|s| s.clip.clone()).collect();
    let summary = DatasetSummary {
        source: path.display().to_string(),
        clips: clips.len(),
        frames: samples.len(),
        annotated_frames: samples.iter().filter(|s| s.reason.is_some()).count(),
        skipped_frames: 0,
    };
    Ok(Dataset { samples, summary })
}

fn manifest_sample(line: &str, line_no: usize, base: &Path) -> Result<Sample> {
    let mut de = serde_json::Deserializer::from_str(line);
    let parsed: ManifestLine = serde_path_to_error::deserialize(&mut de)
        .map_err(|e| anyhow::anyhow!("field `{}`: {}", e.path(), e.inner()))?;
    parsed
        .can
        .validate()
        .map_err(|e| anyhow::anyhow!("can.{}: {e}", e.field))?;
    let image = base.join(&parsed.image);
    if !image.is_file() {
        bail!("image {} does not exist", image.display());
    }
    let label_yes = matches!(parsed.label, ManifestLabel::Yes);
    let reason = parsed
        .reason
        .map(|r| r.trim().to_string())
        .filter(|r| !r.is_empty());
    if !label_yes && reason.is_some() {
        bail!("`reason` is given for a \"No\" sample; only \"Yes\" answers carry a reason");
    }
    Ok(Sample {
        id: parsed.id.unwrap_or_else(|| format!("line {line_no}")),
        clip: parsed.clip,
        frame: parsed.frame,
        image,
        can: parsed.can,
        label_yes,
        failure_frame: label_yes,
        reason,
    })
}
