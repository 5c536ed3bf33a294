//! Parity of the candle Qwen2-VL / Qwen2.5-VL with transformers (+ peft), on the tiny random
//! checkpoints and expected outputs in `tests/fixtures/vlm/` (made by
//! `tools/make_vlm_fixtures.py`; see its README for the layout).
//!
//! The models run on the CPU, or where `LKALERT_TEST_DEVICE` says (`cuda`, `cuda:N`; a binary
//! built with `--features cuda`): `tools/gpu-check.sh` runs these same checks on a GPU.
//! `LKALERT_REPO_ROOT` points a test binary carried to another machine at the fixtures.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use candle_core::{DType, Device, Tensor};
use lkalert::vlm::generate::greedy_batch_while;
use lkalert::vlm::lora::LoraAdapter;
use lkalert::vlm::{greedy_batch, DecodeTokens, PromptInput, Qwen2Vl};
use serde_json::Value;

const KINDS: [&str; 2] = ["qwen2_5_vl_tiny", "qwen2_vl_tiny"];
const CASES: [&str; 3] = ["a_lkalert", "b_single", "c_batch"];

fn fixtures() -> PathBuf {
    let root = std::env::var_os("LKALERT_REPO_ROOT")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from);
    root.join("tests/fixtures/vlm")
}

/// Where the models under test run.
fn device() -> Device {
    let choice: lkalert::cli::device::DeviceChoice = std::env::var("LKALERT_TEST_DEVICE")
        .unwrap_or_else(|_| "cpu".into())
        .parse()
        .expect("LKALERT_TEST_DEVICE");
    choice.open().expect("opening LKALERT_TEST_DEVICE")
}

fn manifest() -> Value {
    let text = std::fs::read_to_string(fixtures().join("expected/manifest.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn decode_tokens() -> DecodeTokens {
    let m = manifest();
    let special = &m["special_token_ids"];
    DecodeTokens {
        stop: vec![
            special["<|im_end|>"].as_u64().unwrap() as u32,
            special["<|endoftext|>"].as_u64().unwrap() as u32,
        ],
        yes: m["yes_id"].as_u64().unwrap() as u32,
        no: m["no_id"].as_u64().unwrap() as u32,
    }
}

fn load(kind: &str, lora: bool, dtype: DType) -> Qwen2Vl {
    let adapter =
        lora.then(|| LoraAdapter::from_dir(&fixtures().join(format!("{kind}_lora"))).unwrap());
    Qwen2Vl::load(&fixtures().join(kind), adapter, dtype, &device()).unwrap()
}

/// One expected case: its tensors and its JSON summary.
struct Case {
    tensors: HashMap<String, Tensor>,
    meta: Value,
    images: HashMap<String, Tensor>,
}

impl Case {
    fn read(kind: &str, variant: &str, case: &str) -> Self {
        let dir = fixtures().join("expected").join(kind);
        let base = dir.join(variant);
        let tensors =
            candle_core::safetensors::load(base.join(format!("{case}.safetensors")), &Device::Cpu)
                .unwrap();
        let meta = serde_json::from_str(
            &std::fs::read_to_string(base.join(format!("{case}.json"))).unwrap(),
        )
        .unwrap();
        let images =
            candle_core::safetensors::load(dir.join("images.safetensors"), &Device::Cpu).unwrap();
        Self {
            tensors,
            meta,
            images,
        }
    }

    fn rows(&self) -> usize {
        self.meta["rows"].as_array().unwrap().len()
    }

    fn tensor(&self, name: &str) -> &Tensor {
        self.tensors
            .get(name)
            .unwrap_or_else(|| panic!("fixture tensor {name}"))
    }

    fn ids(&self, name: &str) -> Vec<u32> {
        self.tensor(name)
            .to_vec1::<i64>()
            .unwrap()
            .into_iter()
            .map(|v| v as u32)
            .collect()
    }

    fn f32s(&self, name: &str) -> Vec<f32> {
        self.tensor(name)
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    }

    fn prompt(&self, row: usize) -> PromptInput {
        let names = self.meta["rows"][row]["images"].as_array().unwrap();
        let mut pixel_values = Vec::new();
        let mut grids = Vec::new();
        for name in names {
            let name = name.as_str().unwrap();
            pixel_values.extend(
                self.images[&format!("{name}.pixel_values")]
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap(),
            );
            let g = self.images[&format!("{name}.image_grid_thw")]
                .to_vec1::<i64>()
                .unwrap();
            grids.push([g[0] as usize, g[1] as usize, g[2] as usize]);
        }
        let expected_grids: Vec<Vec<i64>> = self
            .tensor(&format!("{row}.image_grid_thw"))
            .to_vec2()
            .unwrap();
        let as_i64: Vec<Vec<i64>> = grids
            .iter()
            .map(|g| g.iter().map(|&v| v as i64).collect())
            .collect();
        assert_eq!(as_i64, expected_grids, "row {row} grids");
        PromptInput {
            input_ids: self.ids(&format!("{row}.input_ids")),
            pixel_values,
            grids,
        }
    }

    fn yes_probability(&self, row: usize) -> f64 {
        self.meta["rows"][row]["yes_probability"].as_f64().unwrap()
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn image_embeddings_and_positions_match_transformers() {
    for kind in KINDS {
        let model = load(kind, false, DType::F32);
        for case_name in CASES {
            let case = Case::read(kind, "base", case_name);
            for row in 0..case.rows() {
                let prompt = case.prompt(row);
                let embeds = model
                    .image_embeddings(&prompt.pixel_values, &prompt.grids)
                    .unwrap();
                let expected = case.tensor(&format!("{row}.image_embeds"));
                assert_eq!(embeds.dims(), expected.dims(), "{kind} {case_name} {row}");
                let diff = max_abs_diff(
                    &embeds.flatten_all().unwrap().to_vec1().unwrap(),
                    &case.f32s(&format!("{row}.image_embeds")),
                );
                assert!(
                    diff < 1e-4,
                    "{kind} {case_name} row {row}: image embeds differ by {diff}"
                );

                let pos = model.positions(&prompt).unwrap();
                let expected: Vec<Vec<i64>> = case
                    .tensor(&format!("{row}.position_ids"))
                    .to_vec2()
                    .unwrap();
                assert_eq!(
                    pos.axes.to_vec(),
                    expected,
                    "{kind} {case_name} row {row}: position ids"
                );
                let delta = case
                    .tensor(&format!("{row}.rope_deltas"))
                    .to_vec1::<i64>()
                    .unwrap()[0];
                assert_eq!(
                    pos.delta(),
                    delta,
                    "{kind} {case_name} row {row}: rope delta"
                );
            }
        }
    }
}

/// Each prompt alone: last-position logits, greedy tokens and yes-probability.
fn check_alone(kind: &str, lora: bool) {
    let variant = if lora { "lora" } else { "base" };
    let model = load(kind, lora, DType::F32);
    let tokens = decode_tokens();
    for case_name in CASES {
        let case = Case::read(kind, variant, case_name);
        for row in 0..case.rows() {
            let prompt = case.prompt(row);
            let expected_ids = case.ids(&format!("{row}.generated_ids"));
            let (out, timings) =
                greedy_batch(&model, &[prompt], &[expected_ids.len()], &tokens).unwrap();
            let what = format!("{kind} {variant} {case_name} row {row}");
            let diff = max_abs_diff(
                &out[0].first_logits,
                &case.f32s(&format!("{row}.last_logits")),
            );
            assert!(diff < 1e-4, "{what}: last logits differ by {diff}");
            eprintln!(
                "{what}: max |logit diff| {diff:.2e}, yes_probability diff {:.2e}",
                (out[0].yes_probability - case.yes_probability(row)).abs()
            );
            assert_eq!(out[0].token_ids, expected_ids, "{what}: greedy tokens");
            let p = out[0].yes_probability;
            assert!(
                (p - case.yes_probability(row)).abs() < 1e-5,
                "{what}: yes_probability {p} vs {}",
                case.yes_probability(row)
            );
            assert_eq!(timings.decode_steps, expected_ids.len() - 1, "{what}");
        }
    }
}

#[test]
fn qwen2_5_vl_matches_transformers() {
    check_alone("qwen2_5_vl_tiny", false);
}

#[test]
fn qwen2_vl_matches_transformers() {
    check_alone("qwen2_vl_tiny", false);
}

#[test]
fn qwen2_5_vl_lora_matches_peft() {
    check_alone("qwen2_5_vl_tiny", true);
}

#[test]
fn qwen2_vl_lora_matches_peft() {
    check_alone("qwen2_vl_tiny", true);
}

/// Where MKL is loaded the tests above go through its products; the same checks with every
/// product left to candle, as on a machine without MKL.
#[test]
fn candle_products_match_transformers_too() {
    lkalert::vlm::products::with_candle_products(|| {
        check_alone("qwen2_5_vl_tiny", false);
        check_alone("qwen2_vl_tiny", true);
    });
}

/// Layers the tiny Qwen2.5-VL runs before its first token: its vision blocks and decoder layers.
fn prefill_layers(model: &Qwen2Vl) -> usize {
    model.config.vision.depth + model.config.text.num_hidden_layers
}

/// A batch nobody waits for stops inside the vision tower or the prompt forward, before the
/// next layer: row 0 is unwanted from the start (alone it must not stop a batch computed
/// together), row 1 for its first `n` checks only. Every row comes back cancelled, with no token.
#[test]
fn prefill_stops_within_a_layer_once_no_row_is_wanted() {
    let tokens = decode_tokens();
    let kind = "qwen2_5_vl_tiny";
    let model = load(kind, false, DType::F32);
    let case = Case::read(kind, "base", "c_batch");
    let prompts: Vec<PromptInput> = (0..case.rows()).map(|r| case.prompt(r)).collect();
    let layers = prefill_layers(&model);
    for n in 0..layers {
        let asked = std::cell::Cell::new(0usize);
        let wanted = |row: usize| {
            if row == 0 {
                return false;
            }
            asked.set(asked.get() + 1);
            asked.get() <= n
        };
        let (out, _) = greedy_batch_while(&model, &prompts, &[12, 12], &tokens, &wanted).unwrap();
        // One check per layer: `n` layers ran, and the check that said no was the last one.
        assert_eq!(asked.get(), n + 1, "stopped after {n} layers of {layers}");
        for (row, o) in out.iter().enumerate() {
            assert!(o.cancelled, "n = {n}, row {row}");
            assert!(o.token_ids.is_empty(), "n = {n}, row {row}");
        }
    }
}

/// Asked and always answered yes, the checks change nothing: the same tokens and bit for bit
/// the same logits as the entry point that cannot be cancelled.
#[test]
fn always_wanted_equals_the_uncancellable_entry_point() {
    let tokens = decode_tokens();
    for kind in KINDS {
        let model = load(kind, false, DType::F32);
        let case = Case::read(kind, "base", "c_batch");
        let prompts: Vec<PromptInput> = (0..case.rows()).map(|r| case.prompt(r)).collect();
        let budgets = [12, 7];
        let asked = std::cell::Cell::new(0usize);
        let wanted = |_: usize| {
            asked.set(asked.get() + 1);
            true
        };
        let (checked, _) =
            greedy_batch_while(&model, &prompts, &budgets, &tokens, &wanted).unwrap();
        let (plain, _) = greedy_batch(&model, &prompts, &budgets, &tokens).unwrap();
        // The prefill asked (row 0 answers for the batch) before each of its layers.
        assert!(
            asked.get() >= prefill_layers(&model),
            "{kind}: {} checks",
            asked.get()
        );
        for (row, (c, p)) in checked.iter().zip(&plain).enumerate() {
            assert!(!c.cancelled, "{kind} row {row}");
            assert_eq!(c.token_ids, p.token_ids, "{kind} row {row}");
            assert_eq!(c.first_logits, p.first_logits, "{kind} row {row}");
        }
    }
}

/// Two prompts of different lengths and image sizes in one forward give each one's own result.
#[test]
fn batched_equals_unbatched() {
    let tokens = decode_tokens();
    for kind in KINDS {
        for (variant, lora) in [("base", false), ("lora", true)] {
            let model = load(kind, lora, DType::F32);
            let case = Case::read(kind, variant, "c_batch");
            let prompts: Vec<PromptInput> = (0..case.rows()).map(|r| case.prompt(r)).collect();
            assert_ne!(prompts[0].input_ids.len(), prompts[1].input_ids.len());
            // Different budgets per row exercise the per-row stop.
            let budgets = [12, 7];
            let (batched, _) = greedy_batch(&model, &prompts, &budgets, &tokens).unwrap();
            for row in 0..case.rows() {
                let what = format!("{kind} {variant} row {row}");
                let (alone, _) =
                    greedy_batch(&model, &prompts[row..=row], &budgets[row..=row], &tokens)
                        .unwrap();
                assert_eq!(batched[row].token_ids, alone[0].token_ids, "{what}");
                let expected = case.ids(&format!("{row}.generated_ids"));
                let n = budgets[row].min(expected.len());
                assert_eq!(batched[row].token_ids, expected[..n], "{what}");
                let diff = max_abs_diff(&batched[row].first_logits, &alone[0].first_logits);
                assert!(
                    diff < 1e-5,
                    "{what}: batched logits differ from alone by {diff}"
                );
                assert!(
                    (batched[row].yes_probability - alone[0].yes_probability).abs() < 1e-6,
                    "{what}"
                );
            }
            // transformers' own left-padded batch gives the same tokens.
            let padded: Vec<Vec<i64>> = case.tensor("padded.generated_ids").to_vec2().unwrap();
            let full = greedy_batch(&model, &prompts, &[12, 12], &tokens)
                .unwrap()
                .0;
            for (row, out) in full.iter().enumerate() {
                let expected: Vec<u32> = padded[row][..out.token_ids.len()]
                    .iter()
                    .map(|&v| v as u32)
                    .collect();
                assert_eq!(
                    out.token_ids, expected,
                    "{kind} {variant} row {row} vs padded transformers batch"
                );
            }
        }
    }
}

/// bf16 and f16 run and stay near the f32 result (tokens may differ after rounding).
#[test]
fn half_precision_is_close_to_f32() {
    let tokens = decode_tokens();
    let case = Case::read("qwen2_5_vl_tiny", "base", "b_single");
    let prompt = case.prompt(0);
    let reference = case.f32s("0.last_logits");
    let spread = reference.iter().cloned().fold(f32::MIN, f32::max)
        - reference.iter().cloned().fold(f32::MAX, f32::min);
    for dtype in [DType::BF16, DType::F16] {
        let model = load("qwen2_5_vl_tiny", false, dtype);
        let (out, _) = greedy_batch(&model, std::slice::from_ref(&prompt), &[4], &tokens).unwrap();
        let diff = max_abs_diff(&out[0].first_logits, &reference);
        assert!(
            out[0].first_logits.iter().all(|v| v.is_finite()),
            "{dtype:?}: non-finite logits"
        );
        assert!(
            diff < 0.05 * spread,
            "{dtype:?}: logits differ by {diff} (spread {spread})"
        );
        assert!(
            (out[0].yes_probability - case.yes_probability(0)).abs() < 0.05,
            "{dtype:?} yes_probability"
        );
        assert_eq!(out[0].token_ids.len(), 4);
    }
}

/// bf16 weights packed for MKL (as the real checkpoints' large ones are; the tiny ones only on
/// request) give the tokens and logits of the plain bf16 weights, and a prompt decoded in a
/// batch gets its logits alone.
#[test]
fn packed_bf16_weights_match_the_plain_ones() {
    match lkalert::vlm::mkl::bf16() {
        Ok(mkl) if mkl.has_packed_bf16() => {}
        other => {
            let why = other.err().unwrap_or("this MKL has no packed bf16 GEMM");
            assert!(
                std::env::var_os("LKALERT_REQUIRE_MKL").is_none()
                    || !lkalert::vlm::mkl::cpu_has_bf16(),
                "MKL was required: {why}"
            );
            eprintln!("skipped: {why}");
            return;
        }
    }
    if !matches!(device(), Device::Cpu) {
        eprintln!("skipped: weights are packed on the CPU only");
        return;
    }
    let tokens = decode_tokens();
    let kind = "qwen2_5_vl_tiny";
    let plain = load(kind, true, DType::BF16);
    let (before, _) = lkalert::vlm::packed::packed_so_far();
    let packed = lkalert::vlm::packed::with_every_weight_packed(|| load(kind, true, DType::BF16));
    let (after, _) = lkalert::vlm::packed::packed_so_far();
    assert!(after > before, "no weight was packed");
    let case = Case::read(kind, "lora", "c_batch");
    let prompts: Vec<PromptInput> = (0..case.rows()).map(|r| case.prompt(r)).collect();
    let budgets = [6, 6];
    let (batched, _) = greedy_batch(&packed, &prompts, &budgets, &tokens).unwrap();
    for row in 0..case.rows() {
        let one = &prompts[row..=row];
        let (alone, _) = greedy_batch(&packed, one, &budgets[..1], &tokens).unwrap();
        let (unpacked, _) = greedy_batch(&plain, one, &budgets[..1], &tokens).unwrap();
        let reference = case.f32s(&format!("{row}.last_logits"));
        let spread = reference.iter().cloned().fold(f32::MIN, f32::max)
            - reference.iter().cloned().fold(f32::MAX, f32::min);
        let (ours, theirs) = (&alone[0].first_logits, &unpacked[0].first_logits);
        assert!(
            max_abs_diff(ours, &reference) < 0.05 * spread,
            "row {row}: packed logits off the f32 ones"
        );
        // The same bf16 products, only summed in another order; a 1 % error in every packed
        // product moves these logits by about 2 % of their spread.
        assert!(
            max_abs_diff(ours, theirs) < 0.01 * spread,
            "row {row}: packed and plain bf16 logits differ by {}",
            max_abs_diff(ours, theirs)
        );
        assert_eq!(alone[0].token_ids, unpacked[0].token_ids, "row {row}");
        assert_eq!(batched[row].token_ids, alone[0].token_ids, "row {row}");
        assert!(
            max_abs_diff(&batched[row].first_logits, ours) < 1e-3 * spread,
            "row {row}: batched logits off the alone ones"
        );
    }
}

/// A bf16 checkpoint computed in bf16 by our kernels is multiplied where it lies in the file's
/// mapping, with the bits of the same weights copied out of it (at load, or into memory later
/// while it is served): tokens and logits alike, batched, with and without the (merged, so
/// copied) LoRA layers, and packed for MKL from the mapping where MKL can pack.
#[test]
fn bf16_weights_in_place_give_the_bits_of_copied_ones() {
    if !matches!(device(), Device::Cpu) || !lkalert::vlm::products::takes_bf16_products() {
        eprintln!("skipped: no bf16 kernels of ours here");
        return;
    }
    let dir = scratch_checkpoint("bf16_in_place");
    edit_weights(&dir, |tensors| {
        for t in tensors.values_mut() {
            if t.dtype().is_float() {
                *t = t.to_dtype(DType::BF16).unwrap();
            }
        }
    });
    let tokens = decode_tokens();
    let kind = "qwen2_5_vl_tiny";
    let case = Case::read(kind, "lora", "c_batch");
    let prompts: Vec<PromptInput> = (0..case.rows()).map(|r| case.prompt(r)).collect();
    let budgets = [6, 6];
    for lora in [false, true] {
        let adapter = || {
            lora.then(|| LoraAdapter::from_dir(&fixtures().join(format!("{kind}_lora"))).unwrap())
        };
        let load = || Qwen2Vl::load(&dir, adapter(), DType::BF16, &Device::Cpu).unwrap();
        let copy = || lkalert::vlm::weights::with_every_weight_copied(load);
        let mut pairs = vec![("plain", load(), copy())];
        use lkalert::vlm::packed::with_every_weight_packed as packed;
        if lkalert::vlm::mkl::bf16().is_ok_and(|m| m.has_packed_bf16()) {
            // Packed for MKL straight from the mapping, or from a copy.
            pairs.push(("packed", packed(load), packed(copy)));
        }
        for (how, in_place, copied) in pairs {
            assert_eq!(copied.mapped_weights().len(), 0);
            // Every linear layer and the embedding, less the LoRA-merged ones.
            assert!(
                !in_place.mapped_weights().is_empty(),
                "{how} lora {lora}: nothing in place"
            );
            let (ours, _) = greedy_batch(&in_place, &prompts, &budgets, &tokens).unwrap();
            let (theirs, _) = greedy_batch(&copied, &prompts, &budgets, &tokens).unwrap();
            // Copied into memory later, as the service does once it is ready.
            let mapped = in_place.mapped_weights();
            let copied_later = mapped.copy_into_memory(&AtomicBool::new(false));
            assert_eq!(copied_later.matrices, mapped.len(), "{how} lora {lora}");
            assert_eq!(mapped.still_mapped().matrices, 0);
            let (later, _) = greedy_batch(&in_place, &prompts, &budgets, &tokens).unwrap();
            // Placed by `--weights-in-memory auto`: a test checkpoint, far smaller than a 2 MiB
            // page, is never mapped with 2 MiB pages, so it is copied before serving.
            let placed = if how == "plain" { load() } else { packed(load) };
            let placement = lkalert::vlm::placement::keep_or_copy(placed.mapped_weights());
            assert!(!placement.mapped(), "{how} lora {lora}: {placement:?}");
            assert_eq!(placed.mapped_weights().still_mapped().matrices, 0);
            let (auto, _) = greedy_batch(&placed, &prompts, &budgets, &tokens).unwrap();
            for row in 0..prompts.len() {
                let at = format!("{how} lora {lora} row {row}");
                assert_eq!(ours[row].token_ids, theirs[row].token_ids, "{at}");
                assert_eq!(ours[row].first_logits, theirs[row].first_logits, "{at}");
                assert_eq!(later[row].token_ids, theirs[row].token_ids, "{at}");
                assert_eq!(later[row].first_logits, theirs[row].first_logits, "{at}");
                assert_eq!(auto[row].token_ids, theirs[row].token_ids, "{at}");
                assert_eq!(auto[row].first_logits, theirs[row].first_logits, "{at}");
            }
        }
    }
}

// ------------------------------------------------------------------------------------------------
// Bad input gives an error that says what is wrong, never a panic.

/// A scratch copy of the Qwen2.5-VL checkpoint that a test may break.
fn scratch_checkpoint(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("vlm_{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for entry in std::fs::read_dir(fixtures().join("qwen2_5_vl_tiny")).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dir.join(entry.file_name())).unwrap();
    }
    dir
}

fn load_err(dir: &Path) -> String {
    match Qwen2Vl::load(dir, None, DType::F32, &Device::Cpu) {
        Ok(_) => panic!("loading {} should fail", dir.display()),
        Err(e) => format!("{e:#}"),
    }
}

fn edit_config(dir: &Path, edit: impl FnOnce(&mut Value)) {
    let path = dir.join("config.json");
    let mut cfg: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut cfg);
    std::fs::write(path, cfg.to_string()).unwrap();
}

/// Rewrites model.safetensors with `edit` applied to the tensor map.
fn edit_weights(dir: &Path, edit: impl FnOnce(&mut HashMap<String, Tensor>)) {
    let path = dir.join("model.safetensors");
    let mut tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    edit(&mut tensors);
    candle_core::safetensors::save(&tensors, &path).unwrap();
}

#[test]
fn broken_checkpoints_are_clear_errors() {
    let dir = scratch_checkpoint("no_config");
    std::fs::remove_file(dir.join("config.json")).unwrap();
    let err = load_err(&dir);
    assert!(err.contains("config.json"), "{err}");

    let dir = scratch_checkpoint("bad_json");
    std::fs::write(dir.join("config.json"), "{\"model_type\": \"qwen2_5_vl\",").unwrap();
    let err = load_err(&dir);
    assert!(err.contains("not valid JSON"), "{err}");

    let dir = scratch_checkpoint("model_type");
    edit_config(&dir, |c| c["model_type"] = "qwen3_vl".into());
    let err = load_err(&dir);
    assert!(err.contains("unsupported model_type `qwen3_vl`"), "{err}");

    let dir = scratch_checkpoint("no_weights");
    std::fs::remove_file(dir.join("model.safetensors")).unwrap();
    let err = load_err(&dir);
    assert!(err.contains("no model.safetensors"), "{err}");

    let dir = scratch_checkpoint("truncated_weights");
    std::fs::write(
        dir.join("model.safetensors"),
        b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\":",
    )
    .unwrap();
    let err = load_err(&dir);
    assert!(err.contains("safetensors"), "{err}");

    let name = "model.layers.1.self_attn.k_proj.weight";
    let dir = scratch_checkpoint("wrong_shape");
    edit_weights(&dir, |t| {
        let w = t[name].narrow(0, 0, 16).unwrap();
        t.insert(name.to_string(), w);
    });
    let err = load_err(&dir);
    assert!(
        err.contains(&format!(
            "tensor `{name}` has shape [16, 64], expected [32, 64]"
        )),
        "{err}"
    );

    let name = "visual.blocks.2.attn.qkv.bias";
    let dir = scratch_checkpoint("missing_tensor");
    edit_weights(&dir, |t| {
        t.remove(name);
    });
    let err = load_err(&dir);
    assert!(
        err.contains(&format!("tensor `{name}` is missing")),
        "{err}"
    );

    let dir = scratch_checkpoint("untied_without_head");
    edit_config(&dir, |c| c["tie_word_embeddings"] = false.into());
    let err = load_err(&dir);
    assert!(err.contains("lm_head"), "{err}");
}

#[test]
fn bad_prompts_are_clear_errors() {
    let tokens = decode_tokens();
    let case = Case::read("qwen2_5_vl_tiny", "base", "b_single");
    let prompt = case.prompt(0);

    let dir = scratch_checkpoint("short_context");
    edit_config(&dir, |c| c["max_position_embeddings"] = 40.into());
    let model = Qwen2Vl::load(&dir, None, DType::F32, &Device::Cpu).unwrap();
    let err = format!(
        "{:#}",
        greedy_batch(&model, std::slice::from_ref(&prompt), &[4], &tokens).unwrap_err()
    );
    assert!(
        err.contains("longer than the model's context of 40"),
        "{err}"
    );

    let model = load("qwen2_5_vl_tiny", false, DType::F32);
    let mut no_image = prompt.clone();
    no_image.grids.clear();
    no_image.pixel_values.clear();
    let err = format!(
        "{:#}",
        greedy_batch(&model, &[no_image], &[4], &tokens).unwrap_err()
    );
    assert!(err.contains("more image-token runs"), "{err}");

    let mut short_pixels = prompt.clone();
    short_pixels.pixel_values.truncate(1176 * 3);
    let err = format!(
        "{:#}",
        greedy_batch(&model, &[short_pixels], &[4], &tokens).unwrap_err()
    );
    assert!(err.contains("pixel_values"), "{err}");

    let mut bad_token = prompt.clone();
    bad_token.input_ids[0] = 100_000;
    let err = format!(
        "{:#}",
        greedy_batch(&model, &[bad_token], &[4], &tokens).unwrap_err()
    );
    assert!(err.contains("outside the vocabulary"), "{err}");
}

#[test]
fn broken_adapters_are_clear_errors() {
    let adapter = |name: &str| -> PathBuf {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("lora_{name}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        for file in ["adapter_config.json", "adapter_model.safetensors"] {
            std::fs::copy(
                fixtures().join("qwen2_vl_tiny_lora").join(file),
                dir.join(file),
            )
            .unwrap();
        }
        dir
    };
    let err = |dir: &Path| {
        format!(
            "{:#}",
            LoraAdapter::from_dir(dir)
                .err()
                .expect("adapter should fail")
        )
    };

    let dir = adapter("no_weights");
    std::fs::remove_file(dir.join("adapter_model.safetensors")).unwrap();
    assert!(
        err(&dir).contains("adapter_model.safetensors"),
        "{}",
        err(&dir)
    );

    let dir = adapter("dora");
    let path = dir.join("adapter_config.json");
    let mut cfg: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    cfg["use_dora"] = true.into();
    std::fs::write(&path, cfg.to_string()).unwrap();
    assert!(err(&dir).contains("DoRA"), "{}", err(&dir));

    let dir = adapter("bad_rank");
    let path = dir.join("adapter_config.json");
    let mut cfg: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    cfg["r"] = 8.into();
    std::fs::write(&path, cfg.to_string()).unwrap();
    assert!(err(&dir).contains("rank r = 8"), "{}", err(&dir));

    // An adapter for a model with more layers than this decoder has.
    let dir = adapter("extra_layer");
    let path = dir.join("adapter_model.safetensors");
    let mut t = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let extra: Vec<(String, Tensor)> = t
        .iter()
        .filter(|(k, _)| k.contains("layers.1."))
        .map(|(k, v)| (k.replace("layers.1.", "layers.9."), v.clone()))
        .collect();
    t.extend(extra);
    candle_core::safetensors::save(&t, &path).unwrap();
    let lora = LoraAdapter::from_dir(&dir).unwrap();
    let e = Qwen2Vl::load(
        &fixtures().join("qwen2_vl_tiny"),
        Some(lora),
        DType::F32,
        &Device::Cpu,
    )
    .err()
    .unwrap();
    assert!(format!("{e:#}").contains("layers.9."), "{e:#}");
}
