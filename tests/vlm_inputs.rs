//! VLM inputs against transformers: image processor (pixel_values, grid_thw, PIL bicubic resize)
//! and prompting (chat template, placeholder expansion, input_ids, special tokens).
//!
//! Fixtures: tests/fixtures/vlm (see its README), made by tools/make_vlm_fixtures.py.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use image::RgbImage;
use lkalert::vlm::image_processor::{
    decode_image, open_image, resize_bicubic, smart_resize, ImageProcessor, PreprocessorConfig,
};
use lkalert::vlm::prompt::{Prompter, TemplateSource};
use safetensors::{Dtype, SafeTensors};
use serde_json::Value;

const FIXTURES: &str = "tests/fixtures/vlm";
const CHECKPOINTS: [&str; 2] = ["qwen2_5_vl_tiny", "qwen2_vl_tiny"];

fn fixtures() -> PathBuf {
    PathBuf::from(FIXTURES)
}

fn manifest() -> Value {
    read_json(&fixtures().join("expected/manifest.json"))
}

fn read_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A safetensors file as name → (dtype, shape, little-endian bytes).
struct Tensors(HashMap<String, (Dtype, Vec<usize>, Vec<u8>)>);

impl Tensors {
    fn load(path: &Path) -> Self {
        let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let map = st
            .tensors()
            .into_iter()
            .map(|(name, view)| {
                (
                    name,
                    (view.dtype(), view.shape().to_vec(), view.data().to_vec()),
                )
            })
            .collect();
        Self(map)
    }

    fn get(&self, name: &str, dtype: Dtype) -> (&[usize], &[u8]) {
        let (dt, shape, data) = self
            .0
            .get(name)
            .unwrap_or_else(|| panic!("no tensor {name}"));
        assert_eq!(*dt, dtype, "{name}");
        (shape, data)
    }

    fn f32(&self, name: &str) -> Vec<f32> {
        let (_, data) = self.get(name, Dtype::F32);
        data.chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }

    fn i64(&self, name: &str) -> Vec<i64> {
        let (_, data) = self.get(name, Dtype::I64);
        data.chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }

    fn rgb(&self, name: &str) -> RgbImage {
        let (shape, data) = self.get(name, Dtype::U8);
        RgbImage::from_raw(shape[1] as u32, shape[0] as u32, data.to_vec()).unwrap()
    }
}

fn image_path(name: &str) -> PathBuf {
    let rel = manifest()["images"][name].as_str().unwrap().to_owned();
    PathBuf::from(rel)
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// (max level difference, number of differing channel values)
fn u8_diff(a: &RgbImage, b: &RgbImage) -> (u8, usize) {
    assert_eq!(a.dimensions(), b.dimensions());
    let diffs = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| x.abs_diff(*y));
    diffs.fold((0, 0), |(m, n), d| (m.max(d), n + (d > 0) as usize))
}

// ------------------------------------------------------------------------------------------------
// Image processor
// ------------------------------------------------------------------------------------------------

#[test]
fn pixel_values_match_where_no_resampling_happens() {
    for ckpt in CHECKPOINTS {
        let processor = ImageProcessor::from_dir(fixtures().join(ckpt)).unwrap();
        let expected = Tensors::load(
            &fixtures()
                .join("expected")
                .join(ckpt)
                .join("images.safetensors"),
        );
        let img = open_image(image_path("synthetic")).unwrap();
        let out = processor.preprocess(&img).unwrap();
        let grid: Vec<i64> = out.grid_thw.iter().map(|&g| g as i64).collect();
        assert_eq!(grid, expected.i64("synthetic.image_grid_thw"), "{ckpt}");
        assert_eq!(out.row_len(), 1176);
        let diff = max_abs_diff(&out.pixel_values, &expected.f32("synthetic.pixel_values"));
        assert!(
            diff <= 1e-5,
            "{ckpt}: synthetic pixel_values differ by {diff}"
        );
    }
}

#[test]
fn alpha_is_composited_onto_white_like_transformers() {
    for ckpt in CHECKPOINTS {
        let processor = ImageProcessor::from_dir(fixtures().join(ckpt)).unwrap();
        let expected = Tensors::load(
            &fixtures()
                .join("expected")
                .join(ckpt)
                .join("images.safetensors"),
        );
        let img = open_image(image_path("alpha")).unwrap();
        assert!(img.color().has_alpha());
        let resized = processor.resize(&img).unwrap();
        let (max, count) = u8_diff(&resized, &expected.rgb("alpha.resized_u8"));
        assert_eq!(
            (max, count),
            (0, 0),
            "{ckpt}: alpha image differs by {max} levels"
        );
        let out = processor.preprocess(&img).unwrap();
        let grid: Vec<i64> = out.grid_thw.iter().map(|&g| g as i64).collect();
        assert_eq!(grid, expected.i64("alpha.image_grid_thw"), "{ckpt}");
        let diff = max_abs_diff(&out.pixel_values, &expected.f32("alpha.pixel_values"));
        assert!(diff <= 1e-5, "{ckpt}: alpha pixel_values differ by {diff}");
    }
}

#[test]
fn pil_bicubic_resize_is_bit_exact_on_a_lossless_image() {
    let expected = Tensors::load(&fixtures().join("expected/resize_checks.safetensors"));
    let img = open_image(image_path("synthetic")).unwrap().to_rgb8();
    for (name, _) in expected.0.iter() {
        let want = expected.rgb(name);
        let got = resize_bicubic(&img, want.width() as usize, want.height() as usize);
        let (max, count) = u8_diff(&got, &want);
        assert_eq!(
            (max, count),
            (0, 0),
            "resize to {name}: max diff {max} on {count} values"
        );
    }
}

/// The JPEGs as PIL (libjpeg-turbo) decodes them, stored as lossless PNG by the fixture script.
fn pil_decoded(name: &str) -> image::DynamicImage {
    open_image(
        fixtures()
            .join("expected/decoded")
            .join(format!("{name}.png")),
    )
    .unwrap()
}

#[test]
fn resize_and_normalise_exact_from_the_same_decoded_pixels() {
    for ckpt in CHECKPOINTS {
        let processor = ImageProcessor::from_dir(fixtures().join(ckpt)).unwrap();
        let expected = Tensors::load(
            &fixtures()
                .join("expected")
                .join(ckpt)
                .join("images.safetensors"),
        );
        for name in ["frame", "binary", "instance"] {
            let img = pil_decoded(name);
            let resized = processor.resize(&img).unwrap();
            let (max, count) = u8_diff(&resized, &expected.rgb(&format!("{name}.resized_u8")));
            assert_eq!(
                (max, count),
                (0, 0),
                "{ckpt}/{name}: resized image differs by {max} levels"
            );

            let out = processor.preprocess(&img).unwrap();
            let grid: Vec<i64> = out.grid_thw.iter().map(|&g| g as i64).collect();
            assert_eq!(
                grid,
                expected.i64(&format!("{name}.image_grid_thw")),
                "{ckpt}/{name}"
            );
            let diff = max_abs_diff(
                &out.pixel_values,
                &expected.f32(&format!("{name}.pixel_values")),
            );
            assert!(diff <= 1e-5, "{ckpt}/{name}: pixel_values differ by {diff}");
        }
    }
}

/// From the JPEG files themselves: decoded as PIL decodes them (libjpeg-turbo, see
/// `lkalert::decode`), so the resized pixels and pixel_values are transformers' own.
#[test]
fn resize_and_normalise_exact_from_the_jpeg_files() {
    for ckpt in CHECKPOINTS {
        let processor = ImageProcessor::from_dir(fixtures().join(ckpt)).unwrap();
        let expected = Tensors::load(
            &fixtures()
                .join("expected")
                .join(ckpt)
                .join("images.safetensors"),
        );
        for name in ["frame", "binary", "instance"] {
            let img = open_image(image_path(name)).unwrap();
            assert_eq!(
                u8_diff(&img.to_rgb8(), &pil_decoded(name).to_rgb8()),
                (0, 0),
                "{ckpt}/{name}: JPEG decode differs from PIL"
            );
            let resized = processor.resize(&img).unwrap();
            let (max, count) = u8_diff(&resized, &expected.rgb(&format!("{name}.resized_u8")));
            assert_eq!(
                (max, count),
                (0, 0),
                "{ckpt}/{name}: resized image differs by {max} levels"
            );
            let out = processor.preprocess(&img).unwrap();
            let diff = max_abs_diff(
                &out.pixel_values,
                &expected.f32(&format!("{name}.pixel_values")),
            );
            assert!(diff <= 1e-5, "{ckpt}/{name}: pixel_values differ by {diff}");
        }
    }
}

#[test]
fn grids_and_token_counts_match_the_processor() {
    for ckpt in CHECKPOINTS {
        let processor = ImageProcessor::from_dir(fixtures().join(ckpt)).unwrap();
        let expected = Tensors::load(
            &fixtures()
                .join("expected")
                .join(ckpt)
                .join("images.safetensors"),
        );
        for name in ["frame", "binary", "instance", "synthetic", "alpha"] {
            let img = open_image(image_path(name)).unwrap();
            let (h, w) = processor
                .target_size(img.height() as usize, img.width() as usize)
                .unwrap();
            let grid = expected.i64(&format!("{name}.image_grid_thw"));
            assert_eq!(
                [1, h as i64 / 14, w as i64 / 14],
                grid.as_slice(),
                "{ckpt}/{name}"
            );
            let tokens = processor.num_image_tokens([1, h / 14, w / 14]);
            assert_eq!(tokens as i64, grid.iter().product::<i64>() / 4);
        }
    }
}

#[test]
fn preprocessor_configs_are_read_from_both_layouts() {
    // min_pixels/max_pixels keys
    let a = PreprocessorConfig::from_file(fixtures().join("qwen2_5_vl_tiny")).unwrap();
    assert_eq!((a.min_pixels, a.max_pixels), (3136, 25088));
    // transformers 5 `size` dict, mean/std defaults
    let b = PreprocessorConfig::from_file(fixtures().join("qwen2_vl_tiny")).unwrap();
    assert_eq!((b.min_pixels, b.max_pixels), (3136, 37632));
    assert_eq!(a.image_mean, b.image_mean);
    assert_eq!(a.image_std, b.image_std);
    assert_eq!(
        (b.patch_size, b.merge_size, b.temporal_patch_size),
        (14, 2, 2)
    );
}

#[test]
fn smart_resize_cases_from_transformers() {
    let hub_max = 16384 * 28 * 28;
    assert_eq!(smart_resize(42, 70, 28, 3136, hub_max).unwrap(), (56, 56));
    assert_eq!(smart_resize(70, 98, 28, 3136, hub_max).unwrap(), (56, 112));
    assert_eq!(
        smart_resize(10, 2000, 28, 3136, hub_max).unwrap(),
        (28, 812)
    );
    assert_eq!(
        smart_resize(1080, 1920, 28, 3136, hub_max).unwrap(),
        (1092, 1932)
    );
    // The fixture frame: 330x526 is not a multiple of 28 and exceeds max_pixels.
    assert_eq!(smart_resize(330, 526, 28, 3136, 25088).unwrap(), (112, 196));
}

#[test]
fn bad_images_are_errors() {
    let err = decode_image(b"definitely not an image", "garbage.jpg").unwrap_err();
    assert!(format!("{err:#}").contains("garbage.jpg"), "{err:#}");
    assert!(open_image("tests/fixtures/vlm/images/missing.png").is_err());

    let processor = ImageProcessor::new(PreprocessorConfig::default());
    let empty = image::DynamicImage::new_rgb8(0, 0);
    assert!(processor.preprocess(&empty).is_err());
    let sliver = image::DynamicImage::new_rgb8(201 * 2, 2);
    let err = processor.preprocess(&sliver).unwrap_err();
    assert!(format!("{err:#}").contains("aspect ratio"), "{err:#}");
    assert!(PreprocessorConfig::from_file("tests/fixtures/vlm/no_such_checkpoint").is_err());
    // patchify takes only sizes smart_resize can produce.
    let err = processor.patchify(&RgbImage::new(30, 28)).unwrap_err();
    assert!(format!("{err:#}").contains("multiples of 28"), "{err:#}");
}

// ------------------------------------------------------------------------------------------------
// Prompting
// ------------------------------------------------------------------------------------------------

fn cases(ckpt: &str) -> Vec<(String, Value, Tensors)> {
    let dir = fixtures().join("expected").join(ckpt).join("base");
    ["a_lkalert", "b_single", "c_batch"]
        .iter()
        .map(|case| {
            let meta = read_json(&dir.join(format!("{case}.json")));
            let tensors = Tensors::load(&dir.join(format!("{case}.safetensors")));
            (case.to_string(), meta, tensors)
        })
        .collect()
}

#[test]
fn input_ids_identical_to_transformers() {
    for ckpt in CHECKPOINTS {
        let prompter = Prompter::from_dir(fixtures().join(ckpt)).unwrap();
        let processor = ImageProcessor::from_dir(fixtures().join(ckpt)).unwrap();
        let images = Tensors::load(
            &fixtures()
                .join("expected")
                .join(ckpt)
                .join("images.safetensors"),
        );
        for (case, meta, tensors) in cases(ckpt) {
            for (r, row) in meta["rows"].as_array().unwrap().iter().enumerate() {
                let names: Vec<&str> = row["images"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_str().unwrap())
                    .collect();
                let text = row["text"].as_str().unwrap();
                let rendered = prompter.render_user_turn(names.len(), text).unwrap();
                assert_eq!(
                    rendered,
                    row["rendered"].as_str().unwrap(),
                    "{ckpt}/{case}/{r}: rendered prompt"
                );

                let tokens: Vec<usize> = names
                    .iter()
                    .map(|n| {
                        let g = images.i64(&format!("{n}.image_grid_thw"));
                        processor.num_image_tokens([g[0] as usize, g[1] as usize, g[2] as usize])
                    })
                    .collect();
                let want: Vec<usize> = row["num_image_tokens"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_u64().unwrap() as usize)
                    .collect();
                assert_eq!(tokens, want, "{ckpt}/{case}/{r}: image tokens");

                let ids = prompter.encode(&rendered, &tokens).unwrap();
                let expected: Vec<u32> = tensors
                    .i64(&format!("{r}.input_ids"))
                    .iter()
                    .map(|&i| i as u32)
                    .collect();
                assert_eq!(ids, expected, "{ckpt}/{case}/{r}: input_ids");
                assert_eq!(prompter.user_turn_ids(&tokens, text).unwrap(), expected);
            }
        }
    }
}

#[test]
fn templates_come_from_each_source() {
    let a = Prompter::from_dir(fixtures().join("qwen2_5_vl_tiny")).unwrap();
    assert!(matches!(
        a.template_source(),
        TemplateSource::ChatTemplateJson(_)
    ));
    let b = Prompter::from_dir(fixtures().join("qwen2_vl_tiny")).unwrap();
    assert!(matches!(
        b.template_source(),
        TemplateSource::ChatTemplateJinja(_)
    ));

    // The same template moved into tokenizer_config.json renders the same prompt.
    let dir = scratch_copy("qwen2_vl_tiny", "template_in_tokenizer_config");
    let template = std::fs::read_to_string(dir.join("chat_template.jinja")).unwrap();
    std::fs::remove_file(dir.join("chat_template.jinja")).unwrap();
    let mut cfg = read_json(&dir.join("tokenizer_config.json"));
    cfg["chat_template"] = Value::String(template);
    std::fs::write(dir.join("tokenizer_config.json"), cfg.to_string()).unwrap();
    let c = Prompter::from_dir(&dir).unwrap();
    assert!(matches!(
        c.template_source(),
        TemplateSource::TokenizerConfig(_)
    ));
    assert_eq!(
        c.render_user_turn(2, "hi").unwrap(),
        b.render_user_turn(2, "hi").unwrap()
    );
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn special_token_ids_match_the_configs() {
    let manifest = manifest();
    for ckpt in CHECKPOINTS {
        let prompter = Prompter::from_dir(fixtures().join(ckpt)).unwrap();
        let s = prompter.special();
        let cfg = read_json(&fixtures().join(ckpt).join("config.json"));
        let text = if cfg.get("text_config").is_some() && cfg.get("eos_token_id").is_none() {
            cfg["text_config"].clone()
        } else {
            cfg.clone()
        };
        assert_eq!(
            s.image_pad as u64,
            cfg["image_token_id"].as_u64().unwrap(),
            "{ckpt}"
        );
        assert_eq!(
            s.vision_start as u64,
            cfg["vision_start_token_id"].as_u64().unwrap()
        );
        assert_eq!(
            s.vision_end as u64,
            cfg["vision_end_token_id"].as_u64().unwrap()
        );
        assert_eq!(s.im_end as u64, text["eos_token_id"].as_u64().unwrap());
        assert_eq!(s.pad as u64, text["pad_token_id"].as_u64().unwrap());
        let generation = read_json(&fixtures().join(ckpt).join("generation_config.json"));
        let eos: Vec<u32> = generation["eos_token_id"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
        assert_eq!(s.eos, eos);
        assert_eq!(s.yes as u64, manifest["yes_id"].as_u64().unwrap());
        assert_eq!(s.no as u64, manifest["no_id"].as_u64().unwrap());
        assert_ne!(s.yes, s.no);
    }
}

#[test]
fn decode_matches_transformers() {
    for ckpt in CHECKPOINTS {
        let prompter = Prompter::from_dir(fixtures().join(ckpt)).unwrap();
        for variant in ["base", "lora"] {
            let dir = fixtures().join("expected").join(ckpt).join(variant);
            for case in ["a_lkalert", "b_single", "c_batch"] {
                let meta = read_json(&dir.join(format!("{case}.json")));
                for row in meta["rows"].as_array().unwrap() {
                    let ids: Vec<u32> = row["generated_ids"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|v| v.as_u64().unwrap() as u32)
                        .collect();
                    let text = prompter.decode(&ids).unwrap();
                    assert_eq!(
                        text,
                        row["generated_text"].as_str().unwrap(),
                        "{ckpt}/{variant}/{case}"
                    );
                }
            }
        }
    }
}

/// A copy of a fixture checkpoint's text files in a scratch directory, to break on purpose.
fn scratch_copy(ckpt: &str, tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lkalert-vlm-inputs-{}-{tag}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    std::fs::create_dir_all(&dir).unwrap();
    for entry in std::fs::read_dir(fixtures().join(ckpt)).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_str().unwrap().to_owned();
        if name.ends_with(".json") || name.ends_with(".jinja") {
            std::fs::copy(&path, dir.join(name)).unwrap();
        }
    }
    dir
}

fn load_err(dir: &Path) -> String {
    format!("{:#}", Prompter::from_dir(dir).unwrap_err())
}

#[test]
fn prompt_errors_are_clear() {
    // Missing tokenizer.
    let dir = scratch_copy("qwen2_5_vl_tiny", "no_tokenizer");
    std::fs::remove_file(dir.join("tokenizer.json")).unwrap();
    assert!(
        load_err(&dir).contains("tokenizer.json"),
        "{}",
        load_err(&dir)
    );
    // Malformed tokenizer.
    std::fs::write(dir.join("tokenizer.json"), "{ not json").unwrap();
    assert!(load_err(&dir).contains("tokenizer"), "{}", load_err(&dir));
    std::fs::remove_dir_all(&dir).ok();

    // No template anywhere, and a template that does not parse.
    let dir = scratch_copy("qwen2_5_vl_tiny", "no_template");
    std::fs::remove_file(dir.join("chat_template.json")).unwrap();
    assert!(
        load_err(&dir).contains("no chat template"),
        "{}",
        load_err(&dir)
    );
    std::fs::write(dir.join("chat_template.jinja"), "{% for m in messages %}").unwrap();
    assert!(
        load_err(&dir).contains("chat_template.jinja"),
        "{}",
        load_err(&dir)
    );
    std::fs::write(dir.join("chat_template.json"), "[]").unwrap();
    assert!(
        load_err(&dir).contains("chat_template.json"),
        "{}",
        load_err(&dir)
    );
    std::fs::remove_dir_all(&dir).ok();

    // A template that raises while rendering.
    let dir = scratch_copy("qwen2_5_vl_tiny", "raising_template");
    std::fs::remove_file(dir.join("chat_template.json")).unwrap();
    std::fs::write(
        dir.join("chat_template.jinja"),
        "{{ raise_exception('only system turns') }}",
    )
    .unwrap();
    let prompter = Prompter::from_dir(&dir).unwrap();
    let err = format!("{:#}", prompter.render_user_turn(1, "x").unwrap_err());
    assert!(err.contains("only system turns"), "{err}");
    std::fs::remove_dir_all(&dir).ok();

    // A tokenizer without the image token.
    let dir = scratch_copy("qwen2_5_vl_tiny", "no_image_token");
    let mut tok = read_json(&dir.join("tokenizer.json"));
    tok["added_tokens"]
        .as_array_mut()
        .unwrap()
        .retain(|t| t["content"] != "<|image_pad|>");
    std::fs::write(dir.join("tokenizer.json"), tok.to_string()).unwrap();
    assert!(
        load_err(&dir).contains("<|image_pad|>"),
        "{}",
        load_err(&dir)
    );
    std::fs::remove_dir_all(&dir).ok();

    // A tokenizer where "Yes" is not one token.
    let dir = scratch_copy("qwen2_5_vl_tiny", "no_yes_token");
    let mut tok = read_json(&dir.join("tokenizer.json"));
    let merges = tok["model"]["merges"].as_array_mut().unwrap();
    merges.retain(|m| {
        let pair = if let Some(a) = m.as_array() {
            format!("{}{}", a[0].as_str().unwrap(), a[1].as_str().unwrap())
        } else {
            m.as_str().unwrap().replace(' ', "")
        };
        pair != "Yes"
    });
    tok["model"]["vocab"].as_object_mut().unwrap().remove("Yes");
    std::fs::write(dir.join("tokenizer.json"), tok.to_string()).unwrap();
    assert!(
        load_err(&dir).contains("\"Yes\" is not a single token"),
        "{}",
        load_err(&dir)
    );
    std::fs::remove_dir_all(&dir).ok();

    // Placeholder count different from the image count.
    let prompter = Prompter::from_dir(fixtures().join("qwen2_vl_tiny")).unwrap();
    let rendered = prompter.render_user_turn(2, "two images").unwrap();
    let err = format!("{:#}", prompter.encode(&rendered, &[4]).unwrap_err());
    assert!(err.contains("2 image placeholder(s)"), "{err}");
}

/// A scratch checkpoint: the configs of `ckpt` (no weights) with `extra` files written over.
fn scratch_with(ckpt: &str, tag: &str, extra: &[(&str, String)]) -> PathBuf {
    let dir = scratch_copy(ckpt, tag);
    for (name, text) in extra {
        let path = dir.join(name);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    }
    dir
}

#[test]
fn transformers5_processor_config_is_read_and_wins_over_preprocessor_config() {
    // What `processor.save_pretrained` wrote with transformers 5.27 (tests/fixtures/vlm/layouts).
    for ckpt in CHECKPOINTS {
        let layout = fixtures().join("layouts/transformers5").join(ckpt);
        let saved = PreprocessorConfig::from_file(layout.join("processor_config.json")).unwrap();
        let original = PreprocessorConfig::from_file(fixtures().join(ckpt)).unwrap();
        assert_eq!(saved, original, "{ckpt}");

        // Only processor_config.json: read from the directory.
        let dir = scratch_copy(ckpt, "processor_config_only");
        std::fs::remove_file(dir.join("preprocessor_config.json")).unwrap();
        std::fs::copy(
            layout.join("processor_config.json"),
            dir.join("processor_config.json"),
        )
        .unwrap();
        assert_eq!(PreprocessorConfig::from_file(&dir).unwrap(), original);
        std::fs::remove_dir_all(dir).ok();
    }
    // Both files: the nested `image_processor` wins (transformers 5 never reads the other).
    let mut nested =
        read_json(&fixtures().join("layouts/transformers5/qwen2_vl_tiny/processor_config.json"));
    nested["image_processor"]["size"]["longest_edge"] = Value::from(50176);
    let dir = scratch_with(
        "qwen2_vl_tiny",
        "processor_config_wins",
        &[("processor_config.json", nested.to_string())],
    );
    assert_eq!(
        PreprocessorConfig::from_file(&dir).unwrap().max_pixels,
        50176
    );
    // A processor_config.json without `image_processor` (4.x wrote one for other attributes)
    // falls back to preprocessor_config.json.
    std::fs::write(
        dir.join("processor_config.json"),
        r#"{"processor_class": "X"}"#,
    )
    .unwrap();
    assert_eq!(
        PreprocessorConfig::from_file(&dir).unwrap().max_pixels,
        37632
    );
    // Neither: a clear error naming both files.
    std::fs::remove_file(dir.join("preprocessor_config.json")).unwrap();
    let err = format!("{:#}", PreprocessorConfig::from_file(&dir).unwrap_err());
    assert!(
        err.contains("processor_config.json") && err.contains("preprocessor_config.json"),
        "{err}"
    );
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn chat_templates_follow_the_processors_order_of_precedence() {
    let marker = |tag: &str| format!("{{{{- '{tag}' -}}}}");
    let render = |dir: &Path| {
        Prompter::from_dir(dir)
            .unwrap()
            .render_user_turn(0, "hi")
            .unwrap()
    };

    // processor_config.json's chat_template beats chat_template.json and .jinja.
    let processor = serde_json::json!({"chat_template": marker("processor")}).to_string();
    let json = serde_json::json!({"chat_template": marker("json")}).to_string();
    let dir = scratch_with(
        "qwen2_vl_tiny",
        "template_order",
        &[
            ("processor_config.json", processor),
            ("chat_template.json", json),
            ("chat_template.jinja", marker("jinja")),
        ],
    );
    let p = Prompter::from_dir(&dir).unwrap();
    assert!(matches!(
        p.template_source(),
        TemplateSource::ProcessorConfig(_)
    ));
    assert_eq!(render(&dir), "processor");
    // chat_template.json beats chat_template.jinja.
    std::fs::remove_file(dir.join("processor_config.json")).unwrap();
    assert_eq!(render(&dir), "json");
    // then chat_template.jinja, over additional_chat_templates/default.jinja.
    std::fs::remove_file(dir.join("chat_template.json")).unwrap();
    std::fs::create_dir_all(dir.join("additional_chat_templates")).unwrap();
    std::fs::write(
        dir.join("additional_chat_templates/default.jinja"),
        marker("additional"),
    )
    .unwrap();
    assert_eq!(render(&dir), "jinja");
    // Without chat_template.jinja, the additional folder's default.
    std::fs::remove_file(dir.join("chat_template.jinja")).unwrap();
    let p = Prompter::from_dir(&dir).unwrap();
    assert!(matches!(
        p.template_source(),
        TemplateSource::AdditionalDefault(_)
    ));
    assert_eq!(render(&dir), "additional");
    // A folder of named templates with no default is an error, not a silent pick.
    std::fs::rename(
        dir.join("additional_chat_templates/default.jinja"),
        dir.join("additional_chat_templates/tool_use.jinja"),
    )
    .unwrap();
    assert!(load_err(&dir).contains("default"), "{}", load_err(&dir));
    std::fs::remove_dir_all(dir).ok();
}
