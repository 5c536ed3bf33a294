//! End to end: the `Vlm` facade (image processor + chat template + model) and the
//! `lkalert vlm generate` command on the committed tiny checkpoints, against transformers.

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Device};
use lkalert::vlm::image_processor::open_image as load_image;
use lkalert::vlm::pipeline::{Request, Vlm};
use serde_json::Value;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn fixtures() -> PathBuf {
    root().join("tests/fixtures/vlm")
}

fn manifest() -> Value {
    serde_json::from_str(
        &std::fs::read_to_string(fixtures().join("expected/manifest.json")).unwrap(),
    )
    .unwrap()
}

/// Path of a fixture image, relative to the repository root like the manifest lists it.
fn image_path(name: &str) -> PathBuf {
    root().join(manifest()["images"][name].as_str().unwrap())
}

fn expected_row(kind: &str, variant: &str, case: &str, row: usize) -> Value {
    let path = fixtures().join(format!("expected/{kind}/{variant}/{case}.json"));
    let meta: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    meta["rows"][row].clone()
}

fn request(row: &Value) -> Request {
    let images = row["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| load_image(image_path(n.as_str().unwrap())).unwrap())
        .collect();
    Request {
        images,
        text: row["text"].as_str().unwrap().to_string(),
        max_new_tokens: 12,
    }
}

fn ids(v: &Value) -> Vec<u32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as u32)
        .collect()
}

/// images + text → answer through the whole pipeline, batched, for both checkpoints.
#[test]
fn facade_matches_transformers_end_to_end() {
    for kind in ["qwen2_5_vl_tiny", "qwen2_vl_tiny"] {
        for (variant, adapter) in [
            ("base", None),
            ("lora", Some(fixtures().join(format!("{kind}_lora")))),
        ] {
            let vlm = Vlm::load(
                &fixtures().join(kind),
                adapter.as_deref(),
                DType::F32,
                &Device::Cpu,
            )
            .unwrap();
            let rows: Vec<Value> = (0..2)
                .map(|r| expected_row(kind, variant, "c_batch", r))
                .collect();
            let mut requests: Vec<Request> = rows.iter().map(request).collect();
            let single = expected_row(kind, variant, "b_single", 0);
            requests.push(request(&single));
            let results = vlm.generate_batch(&requests);
            for (i, (res, row)) in results
                .into_iter()
                .zip(rows.iter().chain([&single]))
                .enumerate()
            {
                let what = format!("{kind} {variant} request {i}");
                let g = res.unwrap();
                assert_eq!(
                    g.prompt_tokens as u64,
                    row["prompt_tokens"].as_u64().unwrap(),
                    "{what}"
                );
                assert_eq!(g.token_ids, ids(&row["generated_ids"]), "{what}");
                assert_eq!(g.text, row["generated_text"].as_str().unwrap(), "{what}");
                // JPEG frames decode as PIL decodes them and resize exactly, so the pixels are
                // transformers' own; only the f32 arithmetic differs.
                let p = row["yes_probability"].as_f64().unwrap();
                assert!(
                    (g.yes_probability - p).abs() < 1e-5,
                    "{what}: {} vs {p}",
                    g.yes_probability
                );
            }
        }
    }
}

#[test]
fn facade_errors_per_request() {
    let dir = fixtures().join("qwen2_5_vl_tiny");
    let vlm = Vlm::load(&dir, None, DType::F32, &Device::Cpu).unwrap();
    let ok = request(&expected_row("qwen2_5_vl_tiny", "base", "b_single", 0));
    let too_long = Request {
        text: "lane ".repeat(5000),
        ..ok.clone()
    };
    let results = vlm.generate_batch(&[too_long, ok]);
    let err = format!("{:#}", results[0].as_ref().unwrap_err());
    assert!(err.contains("longer than the model's context"), "{err}");
    assert!(results[1].is_ok(), "the valid request still runs");

    let garbage = Path::new(env!("CARGO_TARGET_TMPDIR")).join("not_an_image.jpg");
    std::fs::write(&garbage, b"definitely not a jpeg").unwrap();
    let err = format!("{:#}", load_image(&garbage).unwrap_err());
    assert!(
        err.contains("cannot decode image") && err.contains("not_an_image.jpg"),
        "{err}"
    );

    let scratch = Path::new(env!("CARGO_TARGET_TMPDIR")).join("vlm_no_tokenizer");
    let _ = std::fs::remove_dir_all(&scratch);
    std::fs::create_dir_all(&scratch).unwrap();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let entry = entry.unwrap();
        if entry.file_name() != "tokenizer.json" {
            std::fs::copy(entry.path(), scratch.join(entry.file_name())).unwrap();
        }
    }
    let err = format!(
        "{:#}",
        Vlm::load(&scratch, None, DType::F32, &Device::Cpu)
            .err()
            .unwrap()
    );
    assert!(err.contains("tokenizer"), "{err}");
}

fn lkalert() -> Command {
    Command::new(env!("CARGO_BIN_EXE_lkalert"))
}

#[test]
fn cli_json_matches_transformers() {
    for (variant, adapter) in [("base", false), ("lora", true)] {
        let row = expected_row("qwen2_5_vl_tiny", variant, "b_single", 0);
        let mut cmd = lkalert();
        cmd.args(["vlm", "generate", "--model"])
            .arg(fixtures().join("qwen2_5_vl_tiny"));
        if adapter {
            cmd.arg("--adapter")
                .arg(fixtures().join("qwen2_5_vl_tiny_lora"));
        }
        cmd.arg("--image").arg(image_path("synthetic"));
        cmd.args([
            "--prompt",
            row["text"].as_str().unwrap(),
            "--max-new-tokens",
            "12",
            "--json",
        ]);
        let out = cmd.output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let json: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(
            ids(&json["token_ids"]),
            ids(&row["generated_ids"]),
            "{variant}"
        );
        assert_eq!(json["text"], row["generated_text"], "{variant}");
        assert_eq!(json["prompt_tokens"], row["prompt_tokens"], "{variant}");
        let p = json["yes_probability"].as_f64().unwrap();
        assert!(
            (p - row["yes_probability"].as_f64().unwrap()).abs() < 1e-5,
            "{variant}: {p}"
        );
        for stage in ["preprocess", "vision", "prefill", "generate"] {
            assert!(
                json["timings_ms"][stage].as_f64().unwrap() >= 0.0,
                "{stage}"
            );
        }
    }
}

#[test]
fn cli_reports_bad_input() {
    let garbage = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli_not_an_image.png");
    std::fs::write(&garbage, b"\x89PNG broken").unwrap();
    let out = lkalert()
        .args(["vlm", "generate", "--model"])
        .arg(fixtures().join("qwen2_5_vl_tiny"))
        .arg("--image")
        .arg(&garbage)
        .args(["--prompt", "hi", "--json"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("cannot decode image"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");

    let out = lkalert()
        .args([
            "vlm",
            "generate",
            "--model",
            "no/such/dir",
            "--prompt",
            "hi",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("does not exist"));
}

/// A checkpoint as transformers 5 saves it: the fixture's weights and model configs, and only
/// the files `processor.save_pretrained` wrote (`tests/fixtures/vlm/layouts/transformers5/`:
/// `processor_config.json`, `chat_template.jinja`, tokenizer files; no
/// `preprocessor_config.json`, no `chat_template.json`).
fn transformers5_checkpoint(kind: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("transformers5_{kind}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for entry in std::fs::read_dir(fixtures().join(kind)).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_str().unwrap().to_string();
        if name.contains("safetensors") || name == "config.json" || name == "generation_config.json"
        {
            std::fs::copy(&path, dir.join(&name)).unwrap();
        }
    }
    let layout = fixtures().join("layouts/transformers5").join(kind);
    for entry in std::fs::read_dir(&layout).unwrap() {
        let path = entry.unwrap().path();
        if path.file_name().unwrap() != "expected.json" {
            std::fs::copy(&path, dir.join(path.file_name().unwrap())).unwrap();
        }
    }
    for absent in ["preprocessor_config.json", "chat_template.json"] {
        assert!(!dir.join(absent).exists());
    }
    dir
}

/// The transformers-5 layout gives transformers' own tokens and yes_probability (the fixture's
/// expected outputs: transformers 5.27 loads this layout to the same inputs and weights, see
/// `tools/make_layout_fixtures.py`).
#[test]
fn transformers5_layout_matches_transformers() {
    for kind in ["qwen2_5_vl_tiny", "qwen2_vl_tiny"] {
        let dir = transformers5_checkpoint(kind);
        let vlm = Vlm::load(&dir, None, DType::F32, &Device::Cpu).unwrap();
        let rows: Vec<Value> = (0..2)
            .map(|r| expected_row(kind, "base", "c_batch", r))
            .chain([expected_row(kind, "base", "b_single", 0)])
            .collect();
        let requests: Vec<Request> = rows.iter().map(request).collect();
        for (res, row) in vlm.generate_batch(&requests).into_iter().zip(&rows) {
            let g = res.unwrap();
            assert_eq!(
                g.prompt_tokens as u64,
                row["prompt_tokens"].as_u64().unwrap(),
                "{kind}"
            );
            assert_eq!(g.token_ids, ids(&row["generated_ids"]), "{kind}");
            let p = row["yes_probability"].as_f64().unwrap();
            assert!(
                (g.yes_probability - p).abs() < 1e-5,
                "{kind}: {} vs {p}",
                g.yes_probability
            );
        }
        // The same numbers as the checkpoint's own layout, exactly.
        let original = Vlm::load(&fixtures().join(kind), None, DType::F32, &Device::Cpu).unwrap();
        for (a, b) in vlm
            .generate_batch(&requests)
            .into_iter()
            .zip(original.generate_batch(&requests))
        {
            let (a, b) = (a.unwrap(), b.unwrap());
            assert_eq!(
                (a.token_ids, a.yes_probability),
                (b.token_ids, b.yes_probability)
            );
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
