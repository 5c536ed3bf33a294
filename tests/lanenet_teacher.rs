//! `lkalert lanenet teacher` and `lkalert lanenet score` on real OpenLKA clips: whole clips held
//! out, instance labels that cover the teacher's mask exactly, TuSimple examples added to
//! training, and a score that a random LaneNet cannot pass.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::process::Command;

const DATA: &str = "../shared/data/openlka-failure-sample";
const TUSIMPLE: &str = "../shared/data/tusimple-sample/train-example";
/// Four clips with masks, two vehicles.
const CLIPS: [&str; 4] = [
    "CHEVROLET_SILVERADO/dc7716b32bf25574/00000016--a9ec955169/1--0",
    "CHEVROLET_SILVERADO/dc7716b32bf25574/00000058--986050004c/1--2",
    "CHEVROLET_SILVERADO_1500_2020/dc7716b32bf25574/00000011--858b557bc6/1--5",
    "CHEVROLET_SILVERADO_1500_2020/dc7716b32bf25574/2024-02-18--21-47-54/1--0",
];

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lkalert-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    dir
}

/// A dataset root holding `clips` (each clip folder and its CSV, linked).
fn dataset(name: &str, clips: &[&str]) -> PathBuf {
    let root = scratch(name);
    for clip in clips {
        let source = Path::new(DATA).join(clip).canonicalize().unwrap();
        let target = root.join(clip);
        std::fs::create_dir_all(target.parent().unwrap()).unwrap();
        std::os::unix::fs::symlink(&source, &target).unwrap();
        let csv = source.with_extension("csv");
        std::os::unix::fs::symlink(&csv, target.with_extension("csv")).unwrap();
    }
    root
}

fn lkalert(args: &[&str], extra: &[&Path]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_lkalert"))
        .args(args)
        .args(extra)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "lkalert {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn gray(path: &Path) -> Vec<u8> {
    image::open(path).unwrap().to_luma8().into_raw()
}

#[test]
fn teacher_data_holds_out_whole_clips_and_labels_every_lane_pixel() {
    let data = dataset("teacher-data", &CLIPS);
    let out = scratch("teacher-out");
    lkalert(
        &[
            "lanenet",
            "teacher",
            "--heldout-every",
            "2",
            "--tusimple",
            TUSIMPLE,
            "--data",
        ],
        &[&data, Path::new("--out"), &out],
    );
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(out.join("manifest.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let mut clips: HashMap<&str, BTreeSet<String>> = HashMap::new();
    let (mut openlka, mut with_lanes) = (0, 0);
    for row in &rows {
        let split = row["split"].as_str().unwrap();
        if let Some(clip) = row["clip"].as_str() {
            clips.entry(split).or_default().insert(clip.to_string());
            openlka += 1;
            with_lanes += usize::from(row["lanes"].as_u64().unwrap() > 0);
        } else {
            assert_eq!(split, "train", "TuSimple examples are for training");
        }
        let stem = out.join(row["stem"].as_str().unwrap());
        let binary = gray(&PathBuf::from(format!("{}_binary.png", stem.display())));
        let instance = gray(&PathBuf::from(format!("{}_instance.png", stem.display())));
        let input = image::open(format!("{}_input.png", stem.display())).unwrap();
        assert_eq!((input.width(), input.height()), (512, 256));
        assert_eq!(binary.len(), 512 * 256);
        assert!(binary.contains(&255), "{stem:?} has no lane pixel");
        for (b, i) in binary.iter().zip(&instance) {
            assert_eq!(
                *b == 255,
                *i != 0,
                "{stem:?}: a lane pixel without an instance label or the reverse"
            );
        }
    }
    // Clips 2 and 4 (in path order) are held out, whole.
    let heldout = &clips["heldout"];
    let train = &clips["train"];
    assert_eq!(heldout.len(), 2, "{heldout:?}");
    assert_eq!(train.len(), 2, "{train:?}");
    assert!(heldout.is_disjoint(train));
    assert!(heldout.contains(CLIPS[1]) && heldout.contains(CLIPS[3]));
    assert_eq!(rows.len() - openlka, 6, "the six TuSimple examples");
    // The labels' clustering finds lanes in the teacher's colours on most frames (16 of these
    // 25; the rest have only short fragments, which then form one instance).
    assert!(
        with_lanes * 5 >= openlka * 3,
        "{with_lanes} of {openlka} frames with a lane"
    );
    std::fs::remove_dir_all(&data).ok();
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn a_random_lanenet_scores_far_below_the_teacher() {
    let data = dataset("teacher-score", &CLIPS[..2]);
    let frames = scratch("teacher-score-frames.jsonl");
    let out = lkalert(
        &[
            "lanenet",
            "score",
            "--heldout-every",
            "2",
            "--all",
            "--random-seed",
            "20260112",
            "--data",
        ],
        &[&data, Path::new("--frames-out"), &frames],
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for split in ["heldout", "train"] {
        let r = &report[split];
        assert_eq!(r["clips"], 1, "{r}");
        let f1 = r["mean_f1"].as_f64().unwrap();
        // Random weights mark about a third of every frame as lane.
        assert!(f1 < 0.3, "{split}: F1 {f1}");
        assert!(r["mean_recall"].as_f64().unwrap() > r["mean_precision"].as_f64().unwrap());
    }
    let lines = std::fs::read_to_string(&frames).unwrap();
    let n =
        report["heldout"]["frames"].as_u64().unwrap() + report["train"]["frames"].as_u64().unwrap();
    assert_eq!(lines.lines().count() as u64, n);
    std::fs::remove_dir_all(&data).ok();
    std::fs::remove_file(&frames).ok();
}

/// `lkalert lanenet baselines`: the lane prior is made from the training clip alone and its
/// threshold is one of those tried; the teacher's next frame is paired within a clip only; on
/// the held-out clip the prior scores below its fit and below the teacher's own next frame.
#[test]
fn baselines_pair_frames_within_clips_and_fit_the_prior_on_training_alone() {
    let data = dataset("teacher-baselines", &CLIPS[..2]);
    let out = lkalert(
        &["lanenet", "baselines", "--heldout-every", "2", "--data"],
        &[&data],
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let prior = &report["lane_prior"];
    let train_frames = report["train"]["frames"].as_u64().unwrap();
    assert_eq!(prior["from_training_frames"], train_frames, "{report}");
    let threshold = prior["threshold"].as_f64().unwrap();
    assert!((0.05..=0.5).contains(&threshold), "{threshold}");
    assert_eq!(
        prior["training_mean_f1"], report["train"]["lane_prior_mean_f1"],
        "the prior's training score is the one reported for the training split"
    );
    for split in ["heldout", "train"] {
        let r = &report[split];
        let (frames, pairs) = (
            r["frames"].as_u64().unwrap(),
            r["next_frame_pairs"].as_u64().unwrap(),
        );
        // One clip per split: at most one pair fewer than its frames, none across clips.
        assert!(pairs > 0 && pairs < frames, "{split}: {r}");
        let (next, fixed) = (
            r["next_frame_mean_f1"].as_f64().unwrap(),
            r["lane_prior_mean_f1"].as_f64().unwrap(),
        );
        assert!(
            (0.0..=1.0).contains(&next) && (0.0..=1.0).contains(&fixed),
            "{r}"
        );
    }
    // Fitted to the training clip, the prior scores better there than on the held-out clip,
    // where the teacher's own next frame beats it.
    let score = |split: &str, key: &str| report[split][key].as_f64().unwrap();
    let heldout_prior = score("heldout", "lane_prior_mean_f1");
    assert!(
        heldout_prior < score("train", "lane_prior_mean_f1"),
        "{report}"
    );
    assert!(
        score("heldout", "next_frame_mean_f1") > heldout_prior,
        "{report}"
    );
    std::fs::remove_dir_all(&data).ok();
}

/// `lkalert lanenet rules` with the public LaneNet's masks: every frame with figures scored by
/// both rules; the guidance rule never below the CAN rule (it adds the masks' risks), and on a
/// night clip whose CAN signals look calm the masks' missing lines alert from its first frame.
#[test]
fn the_guidance_rule_alerts_where_the_masks_show_what_the_can_signals_miss() {
    let root = dataset("rules", &CLIPS);
    let frames = scratch("rules-frames").with_extension("jsonl");
    let out = lkalert(
        &[
            "lanenet",
            "rules",
            "--data",
            root.to_str().unwrap(),
            "--frames-out",
        ],
        &[&frames],
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(&frames)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let with_figures: usize = CLIPS
        .iter()
        .map(|c| {
            std::fs::read_dir(Path::new(DATA).join(c))
                .unwrap()
                .filter(|e| {
                    let name = e.as_ref().unwrap().file_name();
                    let name = name.to_string_lossy();
                    name.starts_with("binary_") && {
                        let k = &name["binary_".len()..];
                        Path::new(DATA)
                            .join(c)
                            .join(format!("instance_{k}"))
                            .exists()
                    }
                })
                .count()
        })
        .sum();
    assert_eq!(rows.len(), with_figures);
    for row in &rows {
        let (can, masks) = (
            row["can_probability"].as_f64().unwrap(),
            row["guidance_probability"].as_f64().unwrap(),
        );
        assert!(masks >= can, "{row}");
    }
    let night = rows
        .iter()
        .filter(|r| {
            r["clip"]
                .as_str()
                .unwrap()
                .ends_with("00000011--858b557bc6/1--5")
        })
        .collect::<Vec<_>>();
    assert!(!night.is_empty());
    for row in &night {
        assert!(row["can_probability"].as_f64().unwrap() < 0.5, "{row}");
        assert!(
            row["guidance_probability"].as_f64().unwrap() >= 0.5,
            "{row}"
        );
        let why = row["guidance_explanation"].as_str().unwrap();
        assert!(why.contains("LaneNet"), "{why}");
    }
    let clips = report["clips"].as_array().unwrap();
    assert_eq!(clips.len(), CLIPS.len());
    let clip = clips
        .iter()
        .find(|c| {
            c["clip"]
                .as_str()
                .unwrap()
                .ends_with("00000011--858b557bc6/1--5")
        })
        .unwrap();
    assert_eq!(
        clip["guidance_rule"]["first_alert_t_s"], clip["first_failure_t_s"],
        "{clip}"
    );
    assert!(clip["can_rule"]["first_alert_t_s"].is_null(), "{clip}");
    assert_eq!(report["heldout"]["clips"], 1, "{report}");
    assert_eq!(report["train"]["clips"], 3, "{report}");
}
