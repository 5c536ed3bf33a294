//! Dataset loading on the real OpenLKA sample, and the runner end to end with test pipelines.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use lkalert::can::{Clip, PromptTemplate};
use lkalert::eval::{self, EvalOptions, FrameSelection, OpenLkaOptions, Sample};
use lkalert::model::{
    ItemError, ItemOutput, ModelInfo, Pipeline, PipelineFactory, PreparedItem, StageTimings, Wanted,
};
use serde_json::Value;

const SAMPLE: &str = "../shared/data/openlka-failure-sample";
const CLIP: &str = "CHEVROLET_SILVERADO/dc7716b32bf25574/0000006c--f420f7aa12/1--2";

fn info() -> ModelInfo {
    ModelInfo {
        name: "test-pack".into(),
        revision: "0".into(),
        untrained: true,
        backbone: "none".into(),
        dtype: "f32".into(),
        requested_dtype: "f32".into(),
        dtype_note: None,
        bf16_kernels: None,
        weights_placement: None,
        device: "cpu".into(),
        adapter: None,
        guidance: Some("random:0".into()),
        guided: true,
        alert_threshold: 0.5,
        smoothing: Default::default(),
        max_new_tokens_limit: 64,
    }
}

/// A test model: one object answering every worker's batches.
trait TestModel: Send + Sync + 'static {
    fn info(&self) -> ModelInfo;
    fn answer(&self, batch: &[PreparedItem]) -> Vec<Result<ItemOutput, ItemError>>;
}

/// Serves a [`TestModel`] to the runner as a pipeline factory.
struct Factory<M>(Arc<M>);

fn factory<M: TestModel>(model: &Arc<M>) -> Factory<M> {
    Factory(Arc::clone(model))
}

impl<M: TestModel> PipelineFactory for Factory<M> {
    fn info(&self) -> ModelInfo {
        self.0.info()
    }
    fn build(&self, _worker: usize) -> anyhow::Result<Box<dyn Pipeline>> {
        Ok(Box::new(Worker(Arc::clone(&self.0))))
    }
}

struct Worker<M>(Arc<M>);

impl<M: TestModel> Pipeline for Worker<M> {
    fn run_batch(
        &mut self,
        batch: &[PreparedItem],
        _wanted: Wanted<'_>,
    ) -> Vec<Result<ItemOutput, ItemError>> {
        self.0.answer(batch)
    }
}

/// Answers the scripted texts in order (`Err` for `None`), recording what it was given.
struct ScriptedPipeline {
    answers: Mutex<VecDeque<Option<String>>>,
    seen: Mutex<Vec<(usize, String, u32, u32)>>,
}

impl ScriptedPipeline {
    fn new(answers: impl IntoIterator<Item = Option<String>>) -> Self {
        ScriptedPipeline {
            answers: Mutex::new(answers.into_iter().collect()),
            seen: Mutex::new(Vec::new()),
        }
    }
}

impl TestModel for ScriptedPipeline {
    fn info(&self) -> ModelInfo {
        info()
    }

    fn answer(&self, batch: &[PreparedItem]) -> Vec<Result<ItemOutput, ItemError>> {
        let mut answers = self.answers.lock().unwrap();
        let mut seen = self.seen.lock().unwrap();
        batch
            .iter()
            .map(|item| {
                seen.push((
                    batch.len(),
                    item.prompt.clone(),
                    item.frame.width(),
                    item.frame.height(),
                ));
                let answer = answers.pop_front().expect("an answer per item");
                answer
                    .map(|text| ItemOutput {
                        alert: text.starts_with("Yes"),
                        probability: if text.starts_with("Yes") { 0.9 } else { 0.1 },
                        explanation: None,
                        raw_text: text,
                        guidance: None,
                        timings: StageTimings::default(),
                    })
                    .ok_or_else(|| ItemError::Model("scripted failure".into()))
            })
            .collect()
    }
}

fn quiet(batch: usize) -> EvalOptions {
    EvalOptions {
        batch,
        progress: false,
        ..EvalOptions::default()
    }
}

fn out_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lkalert-eval-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn openlka_sample_loads_annotated_frames_with_their_reasons_and_can() {
    let data = eval::load(Path::new(SAMPLE), OpenLkaOptions::default()).unwrap();
    assert_eq!(data.summary.clips, 21);
    assert_eq!(data.summary.frames, 209);
    assert_eq!(data.summary.annotated_frames, 172);
    assert_eq!(data.summary.skipped_frames, 37);
    assert_eq!(data.samples.len(), 172);
    assert!(data
        .samples
        .iter()
        .all(|s| s.label_yes && s.reason.is_some()));

    // Read one clip's annotation independently and compare.
    let text = std::fs::read_to_string(format!("{SAMPLE}/{CLIP}/annotation.json")).unwrap();
    let entries: Vec<Value> = serde_json::from_str(&text).unwrap();
    let first = &entries[0];
    let frame_name = first["frame"].as_str().unwrap();
    let k: usize = frame_name[6..10].parse().unwrap();
    let sample: &Sample = data
        .samples
        .iter()
        .find(|s| s.id == format!("{CLIP}/{}", &frame_name[..10]))
        .unwrap();
    assert_eq!(sample.reason.as_deref(), first["reason"].as_str());
    assert_eq!(sample.frame, Some(k));
    assert_eq!(sample.clip.as_deref(), Some(CLIP));
    assert!(sample.image.ends_with(frame_name));
    let clip = Clip::open(format!("{SAMPLE}/{CLIP}")).unwrap();
    assert_eq!(sample.can, clip.csv.snapshot_for_frame(k).unwrap());
    assert_eq!(
        sample.reference_answer().unwrap(),
        format!("Yes. {}", first["reason"].as_str().unwrap())
    );
    let in_clip = data
        .samples
        .iter()
        .filter(|s| s.clip.as_deref() == Some(CLIP))
        .count();
    assert_eq!(in_clip, entries.len());

    // A single clip folder is a dataset of its own.
    let one = eval::load(
        Path::new(&format!("{SAMPLE}/{CLIP}")),
        OpenLkaOptions::default(),
    )
    .unwrap();
    assert_eq!((one.summary.clips, one.samples.len()), (1, entries.len()));
    assert_eq!(one.samples[0].clip.as_deref(), Some("1--2"));
}

#[test]
fn all_frames_keeps_unannotated_frames_without_a_reference() {
    let options = OpenLkaOptions {
        frames: FrameSelection::All,
        label_yes: true,
    };
    let data = eval::load(Path::new(SAMPLE), options).unwrap();
    assert_eq!(data.samples.len(), 209);
    assert_eq!(
        data.samples
            .iter()
            .filter(|s| s.reference_answer().is_none())
            .count(),
        37
    );
    // The annotated frames are the clips' labelled failure frames.
    assert_eq!(
        data.samples.iter().filter(|s| s.failure_frame).count(),
        data.summary.annotated_frames
    );
}

/// Per clip, the lead time of the first alert against the clip's first labelled failure frame
/// (its first `annotation.json` entry), with every frame of the clip evaluated: here the model
/// says "Yes" from the frame two before the first failure frame (one second ahead at 2 Hz).
#[test]
fn per_clip_lead_time_against_the_first_failure_frame() {
    let options = OpenLkaOptions {
        frames: FrameSelection::All,
        label_yes: true,
    };
    let data = eval::load(Path::new(SAMPLE), options).unwrap();
    let first_failure = |clip: &str| {
        data.samples
            .iter()
            .filter(|s| s.clip.as_deref() == Some(clip) && s.failure_frame)
            .filter_map(|s| s.frame)
            .min()
    };
    let answers: Vec<Option<String>> = data
        .samples
        .iter()
        .map(|s| {
            let first = first_failure(s.clip.as_deref().unwrap());
            let yes = matches!((first, s.frame), (Some(f), Some(k)) if k + 2 >= f);
            Some(if yes { "Yes. scripted" } else { "No." }.to_string())
        })
        .collect();
    let pipeline = Arc::new(ScriptedPipeline::new(answers));
    let prompt = PromptTemplate::default_template();
    let report = eval::run(
        &factory(&pipeline),
        &data.samples,
        &data.summary,
        &prompt,
        &quiet(8),
    )
    .unwrap();
    let mut checked = 0;
    for clip in &report.per_clip {
        let Some(f) = first_failure(&clip.clip) else {
            assert_eq!(clip.lead.lead_time_s, None, "{}", clip.clip);
            continue;
        };
        assert_eq!(
            clip.lead.first_failure_t_s,
            Some(0.5 * f as f64),
            "{}",
            clip.clip
        );
        // Frame f-2 exists when f >= 2: the alert came 1 s ahead; else at frame 0.
        let ahead = 0.5 * f.min(2) as f64;
        assert_eq!(clip.lead.lead_time_s, Some(ahead), "{}", clip.clip);
        // The smoothed alert (0.9s after 0.1s) cannot come before the raw one.
        let smoothed = clip.lead.smoothed_lead_time_s.unwrap();
        assert!(smoothed <= ahead + 1e-9, "{}: {smoothed}", clip.clip);
        checked += 1;
    }
    assert!(checked >= 10, "{checked} clips with failure frames");
}

#[test]
fn answering_the_reference_scores_perfectly_and_writes_every_file() {
    let data = eval::load(Path::new(SAMPLE), OpenLkaOptions::default()).unwrap();
    let answers: Vec<Option<String>> = data.samples.iter().map(|s| s.reference_answer()).collect();
    let pipeline = Arc::new(ScriptedPipeline::new(answers));
    let prompt = PromptTemplate::default_template();
    let report = eval::run(
        &factory(&pipeline),
        &data.samples,
        &data.summary,
        &prompt,
        &quiet(8),
    )
    .unwrap();

    assert_eq!(report.samples, 172);
    assert_eq!(report.confusion.true_positive, 172);
    assert_eq!(report.classification.accuracy, 1.0);
    assert_eq!(report.classification.f1, 1.0);
    assert_eq!(report.text_samples, 172);
    assert_eq!(report.text.bleu_4, 100.0);
    assert_eq!(report.text.rouge_1, 100.0);
    assert_eq!(report.text.rouge_l, 100.0);
    assert_eq!(report.per_clip.len(), 18);
    assert!(report.samples_per_second > 0.0);

    // Items are built like the service's: the frame as decoded, the pack's prompt.
    let seen = pipeline.seen.lock().unwrap();
    assert_eq!(
        seen[0].1,
        prompt.render(&data.samples[0].can, true).unwrap()
    );
    assert_eq!((seen[0].2, seen[0].3), (526, 330));
    assert!(seen.iter().all(|s| s.0 == 8 || s.0 == 172 % 8));

    let dir = out_dir("perfect");
    let files = eval::write_outputs(&report, &dir).unwrap();
    // Six report files and one alert timeline per clip.
    assert_eq!(files.len(), 6 + 18);
    let timelines: Vec<_> = std::fs::read_dir(dir.join(eval::TIMELINES_DIR))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(timelines.len(), 18);
    let picture = std::fs::read_to_string(&timelines[0]).unwrap();
    assert!(picture.starts_with("<svg") && picture.contains("labelled failure frame"));
    let metrics: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(eval::METRICS_FILE)).unwrap())
            .unwrap();
    assert_eq!(metrics["classification"]["accuracy"], 1.0);
    assert_eq!(metrics["text"]["bleu-4"], 100.0);
    assert_eq!(metrics["dataset"]["annotated_frames"], 172);
    assert_eq!(metrics["per_clip"].as_array().unwrap().len(), 18);
    let lines: Vec<Value> = std::fs::read_to_string(dir.join(eval::PREDICTIONS_FILE))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 172);
    assert_eq!(lines[0]["clip"], data.samples[0].clip.as_deref().unwrap());
    assert_eq!(lines[0]["frame"], data.samples[0].frame.unwrap());
    assert_eq!(lines[0]["predicted"], "Yes");
    assert_eq!(lines[0]["scores"]["rouge-2"], 100.0);
    let table = std::fs::read_to_string(dir.join(eval::TABLE_FILE)).unwrap();
    assert!(table
        .starts_with("| Method | Acc | P | R | F1 | BLEU-4 | ROUGE-1 | ROUGE-2 | ROUGE-L | SPS |"));
    assert!(table.contains("| test-pack (guided) | 100.00 | 100.00 | 100.00 | 100.00 | 100.00 | 100.00 | 100.00 | 100.00 |"), "{table}");
    let per_clip = std::fs::read_to_string(dir.join(eval::PER_CLIP_FILE)).unwrap();
    assert_eq!(per_clip.lines().count(), 19);
    let svg = std::fs::read_to_string(dir.join(eval::CONFUSION_FILE)).unwrap();
    assert!(svg.starts_with("<svg"), "{}", &svg[..80.min(svg.len())]);
    assert!(
        svg.replace('\n', "").contains(">172</text>"),
        "the TP count is drawn"
    );
    let terminal = eval::terminal_table(&report);
    assert!(
        terminal.contains("ROUGE-L") && terminal.contains("100.00"),
        "{terminal}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Writes a manifest of `lines` (label, reason) over real frames of the sample.
fn write_manifest(dir: &Path, lines: &[(&str, Option<&str>)]) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let clip = Clip::open(format!("{SAMPLE}/{CLIP}")).unwrap();
    let mut text = String::new();
    for (i, (label, reason)) in lines.iter().enumerate() {
        let image = std::fs::canonicalize(clip.frame_path(i)).unwrap();
        let mut line = serde_json::json!({
            "id": format!("s{i}"),
            "clip": if i < 3 { "a" } else { "b" },
            "frame": i,
            "image": image,
            "can": clip.csv.snapshot_for_frame(i).unwrap(),
            "label": label,
        });
        if let Some(r) = reason {
            line["reason"] = Value::from(*r);
        }
        text.push_str(&line.to_string());
        text.push_str("\n\n");
    }
    let path = dir.join("set.jsonl");
    std::fs::write(&path, text).unwrap();
    path
}

/// BLEU-4 of "No." against "No." as nltk computed it (the metric fixture).
fn python_bleu_no_vs_no() -> f64 {
    let text = std::fs::read_to_string("tests/fixtures/eval/metric_pairs.json").unwrap();
    let fixture: Value = serde_json::from_str(&text).unwrap();
    let pair = fixture["pairs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["hypothesis"] == "No." && p["reference"] == "No.")
        .unwrap();
    pair["bleu-4"].as_f64().unwrap()
}

#[test]
fn manifest_with_mixed_answers_counts_every_outcome() {
    let dir = out_dir("mixed");
    let manifest = write_manifest(
        &dir,
        &[
            ("Yes", Some("Faded Laneline - worn paint.")),
            ("Yes", Some("Glare - the sun washes out the markings.")),
            ("No", None),
            ("No", None),
            ("Yes", Some("Construction - cones cover the lane.")),
            ("Yes", None),
        ],
    );
    let data = eval::load(&manifest, OpenLkaOptions::default()).unwrap();
    assert_eq!(data.samples.len(), 6);
    assert_eq!((data.summary.clips, data.summary.annotated_frames), (2, 3));
    let pipeline = Arc::new(ScriptedPipeline::new([
        Some("Yes. Faded Laneline - worn paint.".to_string()), // TP, perfect text
        Some("No.".to_string()),                               // FN
        Some("Yes. Glare.".to_string()),                       // FP
        Some("No.".to_string()),                               // TN, "No." vs "No."
        None,                                                  // model failure
        Some("Perhaps.".to_string()),                          // unparsed: a "No" verdict, FN
    ]));
    let prompt = PromptTemplate::default_template();
    let report = eval::run(
        &factory(&pipeline),
        &data.samples,
        &data.summary,
        &prompt,
        &quiet(4),
    )
    .unwrap();

    let m = report.confusion;
    assert_eq!(
        (
            m.true_positive,
            m.false_negative,
            m.false_positive,
            m.true_negative
        ),
        (1, 2, 1, 1)
    );
    assert_eq!((report.samples, report.failed, report.unparsed), (6, 1, 1));
    let c = report.classification;
    assert!((c.accuracy - 0.4).abs() < 1e-12);
    assert!((c.precision - 0.5).abs() < 1e-12);
    assert!((c.recall - 1.0 / 3.0).abs() < 1e-12);
    assert!((c.f1 - 0.4).abs() < 1e-12);
    // Scored: s0, s1, s2, s3 (s4 failed, s5 has no reference answer).
    assert_eq!(report.text_samples, 4);
    let p = &report.predictions;
    assert_eq!(p[0].scores.unwrap().bleu_4, 100.0);
    assert_eq!(
        p[1].reference.as_deref(),
        Some("Yes. Glare - the sun washes out the markings.")
    );
    assert!((p[3].scores.unwrap().bleu_4 - python_bleu_no_vs_no()).abs() < 0.01);
    assert_eq!(
        p[4].error.as_deref(),
        Some("model failure: scripted failure")
    );
    assert_eq!(p[5].predicted, None);
    assert_eq!(
        report
            .per_clip
            .iter()
            .map(|c| c.samples)
            .collect::<Vec<_>>(),
        [3, 2]
    );
    assert_eq!(
        pipeline
            .seen
            .lock()
            .unwrap()
            .iter()
            .map(|s| s.0)
            .collect::<Vec<_>>(),
        [4, 4, 4, 4, 2, 2]
    );

    // --limit
    let pipeline = Arc::new(ScriptedPipeline::new([
        Some("No.".to_string()),
        Some("No.".to_string()),
    ]));
    let options = EvalOptions {
        limit: Some(2),
        ..quiet(4)
    };
    let report = eval::run(
        &factory(&pipeline),
        &data.samples,
        &data.summary,
        &prompt,
        &options,
    )
    .unwrap();
    assert_eq!((report.samples, report.confusion.false_negative), (2, 2));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_manifests_name_the_line_and_the_field() {
    let dir = out_dir("bad");
    let manifest = write_manifest(&dir, &[("Yes", Some("x")), ("Maybe", None)]);
    let err = format!(
        "{:#}",
        eval::load(&manifest, OpenLkaOptions::default()).unwrap_err()
    );
    assert!(err.contains("line 3") && err.contains("label"), "{err}");

    let path = dir.join("missing.jsonl");
    let line = std::fs::read_to_string(&manifest)
        .unwrap()
        .lines()
        .next()
        .unwrap()
        .to_string();
    let line = line.replace("frame_0000.jpg", "frame_9999.jpg");
    std::fs::write(&path, line).unwrap();
    let err = format!(
        "{:#}",
        eval::load(&path, OpenLkaOptions::default()).unwrap_err()
    );
    assert!(
        err.contains("line 1") && err.contains("frame_9999.jpg"),
        "{err}"
    );

    std::fs::write(
        &path,
        r#"{"image": "a.jpg", "label": "No", "can": {}, "colour": 1}"#,
    )
    .unwrap();
    let err = format!(
        "{:#}",
        eval::load(&path, OpenLkaOptions::default()).unwrap_err()
    );
    assert!(err.contains("line 1"), "{err}");

    let err = format!(
        "{:#}",
        eval::load(Path::new("no/such/set"), OpenLkaOptions::default()).unwrap_err()
    );
    assert!(err.contains("no/such/set"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn guided_eval_of_an_unguided_pack_is_refused() {
    struct Unguided;
    impl TestModel for Unguided {
        fn info(&self) -> ModelInfo {
            ModelInfo {
                guidance: None,
                guided: false,
                ..info()
            }
        }
        fn answer(&self, _: &[PreparedItem]) -> Vec<Result<ItemOutput, ItemError>> {
            unreachable!("refused before running")
        }
    }
    let data = eval::load(Path::new(SAMPLE), OpenLkaOptions::default()).unwrap();
    let options = EvalOptions {
        guided: Some(true),
        ..quiet(2)
    };
    let prompt = PromptTemplate::default_template();
    let err = eval::run(
        &factory(&Arc::new(Unguided)),
        &data.samples,
        &data.summary,
        &prompt,
        &options,
    )
    .unwrap_err();
    assert!(format!("{err}").contains("no LaneNet guidance"), "{err}");
}

#[test]
fn cli_run_with_prints_and_writes_the_outputs() {
    use clap::Parser;
    use lkalert::cli::eval::{run_with, EvalArgs};

    #[derive(Parser)]
    struct Cmd {
        #[command(flatten)]
        eval: EvalArgs,
    }
    let dir = out_dir("cli");
    let out = dir.to_str().unwrap();
    let cmd = Cmd::parse_from([
        "eval", "--data", SAMPLE, "--limit", "5", "--batch", "2", "--out", out, "--quiet",
    ]);
    let answers = (0..5).map(|_| Some("No.".to_string()));
    let pipeline = Arc::new(ScriptedPipeline::new(answers));
    let report = run_with(
        &cmd.eval,
        &factory(&pipeline),
        &PromptTemplate::default_template(),
    )
    .unwrap();
    assert_eq!((report.samples, report.confusion.false_negative), (5, 5));
    assert_eq!(report.classification.recall, 0.0);
    for name in [
        eval::METRICS_FILE,
        eval::PREDICTIONS_FILE,
        eval::TABLE_FILE,
        eval::PER_CLIP_FILE,
        eval::CONFUSION_FILE,
        eval::CALIBRATION_FILE,
    ] {
        assert!(dir.join(name).is_file(), "{name}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_panicking_batch_fails_its_items_and_the_run_goes_on() {
    /// Panics on its first batch, answers "Yes." afterwards.
    struct PanicsOnce(Mutex<bool>);
    impl TestModel for PanicsOnce {
        fn info(&self) -> ModelInfo {
            info()
        }
        fn answer(&self, batch: &[PreparedItem]) -> Vec<Result<ItemOutput, ItemError>> {
            let first = std::mem::replace(&mut *self.0.lock().unwrap(), false);
            if first {
                panic!("out of memory");
            }
            ScriptedPipeline::new(batch.iter().map(|_| Some("Yes.".to_string()))).answer(batch)
        }
    }
    let data = eval::load(Path::new(SAMPLE), OpenLkaOptions::default()).unwrap();
    let options = EvalOptions {
        limit: Some(5),
        ..quiet(2)
    };
    let prompt = PromptTemplate::default_template();
    let pipeline = Arc::new(PanicsOnce(Mutex::new(true)));
    let report = eval::run(
        &factory(&pipeline),
        &data.samples,
        &data.summary,
        &prompt,
        &options,
    )
    .unwrap();
    assert_eq!(
        (
            report.samples,
            report.failed,
            report.confusion.true_positive
        ),
        (5, 2, 3)
    );
    assert_eq!(
        report.predictions[0].error.as_deref(),
        Some("model failure: the pipeline panicked: out of memory")
    );
}

#[test]
fn an_undecodable_image_fails_its_sample_and_the_run_goes_on() {
    let dir = out_dir("broken-image");
    let manifest = write_manifest(&dir, &[("Yes", None), ("Yes", None), ("Yes", None)]);
    // Point the second sample at a file that is not an image.
    let broken = dir.join("broken.jpg");
    std::fs::write(&broken, b"not a jpeg").unwrap();
    let text = std::fs::read_to_string(&manifest).unwrap();
    let mut lines: Vec<Value> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    lines[1]["image"] = Value::from(broken.to_str().unwrap());
    let text: String = lines.iter().map(|l| format!("{l}\n")).collect();
    std::fs::write(&manifest, text).unwrap();

    let data = eval::load(&manifest, OpenLkaOptions::default()).unwrap();
    let pipeline = Arc::new(ScriptedPipeline::new([
        Some("Yes.".to_string()),
        Some("Yes.".to_string()),
    ]));
    let prompt = PromptTemplate::default_template();
    let report = eval::run(
        &factory(&pipeline),
        &data.samples,
        &data.summary,
        &prompt,
        &quiet(3),
    )
    .unwrap();
    assert_eq!((report.samples, report.failed), (3, 1));
    assert_eq!(report.confusion.true_positive, 2);
    let error = report.predictions[1].error.as_deref().unwrap();
    assert!(error.contains("decoding"), "{error}");
    // The model saw one batch of the two good samples.
    let seen = pipeline.seen.lock().unwrap();
    assert_eq!(seen.len(), 2);
    assert!(seen.iter().all(|s| s.0 == 2), "{seen:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Answers "Yes."/"No." with scripted probabilities, in order.
struct ProbabilityPipeline(Mutex<VecDeque<f32>>);

impl TestModel for ProbabilityPipeline {
    fn info(&self) -> ModelInfo {
        info()
    }

    fn answer(&self, batch: &[PreparedItem]) -> Vec<Result<ItemOutput, ItemError>> {
        let mut probabilities = self.0.lock().unwrap();
        batch
            .iter()
            .map(|_| {
                let probability = probabilities.pop_front().expect("a probability per item");
                let yes = probability >= 0.5;
                Ok(ItemOutput {
                    alert: yes,
                    probability,
                    explanation: None,
                    raw_text: if yes { "Yes." } else { "No." }.to_string(),
                    guidance: None,
                    timings: StageTimings::default(),
                })
            })
            .collect()
    }
}

/// The report carries the calibration of the raw and the smoothed probability and the
/// thresholds chosen for the goal; `--write-pack` writes a pack with them that loads.
#[test]
fn calibration_and_chosen_thresholds_make_a_pack_that_loads() {
    use lkalert::eval::metrics::calibration::{calibration, ThresholdGoal};
    let dir = out_dir("calibration");
    let labels = ["Yes", "No", "Yes", "No", "Yes", "No"];
    let lines: Vec<(&str, Option<&str>)> = labels.iter().map(|l| (*l, None)).collect();
    let manifest = write_manifest(&dir, &lines);
    let data = eval::load(&manifest, OpenLkaOptions::default()).unwrap();
    // Clip a: frames 0-2, clip b: frames 3-5. The Yes at 0.4 is missed at 0.5.
    let probabilities = [0.8f32, 0.3, 0.4, 0.2, 0.9, 0.6];
    let run = |goal| {
        let pipeline = Arc::new(ProbabilityPipeline(Mutex::new(probabilities.into())));
        let options = EvalOptions {
            threshold_goal: goal,
            ..quiet(2)
        };
        let prompt = PromptTemplate::default_template();
        eval::run(
            &factory(&pipeline),
            &data.samples,
            &data.summary,
            &prompt,
            &options,
        )
        .unwrap()
    };
    let report = run(ThresholdGoal::BestF1);
    let scored: Vec<(f64, bool)> = probabilities
        .iter()
        .zip(labels)
        .map(|(p, l)| (f64::from(*p), l == "Yes"))
        .collect();
    assert_eq!(report.calibration.raw, calibration(&scored));
    // Best F1 on the raw probability: alerting at 0.4 catches all three Yes for one false
    // alert (F1 6/7), better than 0.8 (F1 0.8).
    let raw = report.thresholds.raw.as_ref().unwrap();
    assert_eq!(raw.threshold, f64::from(0.4f32));
    assert!((raw.f1 - 6.0 / 7.0).abs() < 1e-12);
    let smoothed = report.calibration.smoothed.as_ref().unwrap();
    assert_eq!(smoothed.samples, 6);
    assert!(report.thresholds.smoothed.is_some());
    // A recall goal of 1 keeps the same threshold here; one of 1/3 the highest.
    let strict = run(ThresholdGoal::MinRecall { recall: 0.3 });
    assert_eq!(strict.thresholds.raw.unwrap().threshold, f64::from(0.9f32));

    let out = dir.join("out");
    let files = eval::write_outputs(&report, &out).unwrap();
    let svg = std::fs::read_to_string(out.join(eval::CALIBRATION_FILE)).unwrap();
    assert!(files.contains(&out.join(eval::CALIBRATION_FILE)));
    assert!(
        svg.starts_with("<svg") && svg.contains("ROC AUC"),
        "{svg:.200}"
    );
    let metrics: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join(eval::METRICS_FILE)).unwrap())
            .unwrap();
    assert_eq!(metrics["thresholds"]["goal"], "best_f1");
    assert!(metrics["calibration"]["raw"]["ece"].as_f64().is_some());

    // The written pack: the embedded default with the chosen thresholds, and it loads.
    let pack = lkalert::pack::default_pack().unwrap();
    let alert = lkalert::cli::eval::chosen_alert(&pack, &report).unwrap();
    assert_eq!(alert.threshold, 0.4);
    assert!((alert.alert_on - alert.alert_off - 0.1).abs() < 1e-6);
    let copy = pack
        .write_copy(&dir.join("pack"), alert, "chosen on a test set")
        .unwrap();
    let a = &copy.manifest.alert;
    assert_eq!(
        (a.threshold, a.alert_on, a.alert_off),
        (0.4, Some(alert.alert_on), Some(alert.alert_off))
    );
    assert_eq!(copy.manifest.name, pack.manifest.name);
    assert_eq!(
        copy.read("vlm/model.safetensors").unwrap(),
        pack.read("vlm/model.safetensors").unwrap()
    );
    // A second copy into the same (now full) folder is refused.
    assert!(pack.write_copy(&dir.join("pack"), alert, "again").is_err());
    // A copy of a written pack leaves the original's report out (its own is written beside).
    eval::write_outputs(&report, &dir.join("pack").join(lkalert::pack::REPORT_DIR)).unwrap();
    let again = lkalert::pack::ModelPack::open_dir(dir.join("pack")).unwrap();
    again
        .write_copy(&dir.join("pack2"), alert, "again")
        .unwrap();
    assert!(!dir.join("pack2").join(lkalert::pack::REPORT_DIR).exists());
    assert!(dir.join("pack2/vlm/model.safetensors").is_file());
    std::fs::remove_dir_all(&dir).unwrap();
}
