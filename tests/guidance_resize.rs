//! Preprocessing: our 512x256 resize against OpenCV's `cv2.resize(INTER_LINEAR)` on real frames
//! (fixture from `tools/lanenet/make_resize_fixture.py`; lossless inputs).

use candle_core::Device;
use lkalert::guidance::preprocess::{resize_frame_bgr, resize_linear_u8};

const FIXTURES: &str = "tests/fixtures/lanenet";
const DATA: &str = "../shared/data";

#[test]
fn resize_matches_opencv_on_real_frames() {
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(format!("{FIXTURES}/resize.json")).unwrap())
            .unwrap();
    let expected = candle_core::safetensors::load(
        format!("{FIXTURES}/resize_opencv.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let cases = meta["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 3);
    for (i, case) in cases.iter().enumerate() {
        let root = if case["source"] == "data" {
            DATA
        } else {
            FIXTURES
        };
        let path = format!("{root}/{}", case["path"].as_str().unwrap());
        // Decoded as OpenCV decodes it, so only the resize is under test.
        let bytes = std::fs::read(&path).unwrap();
        let mut frame = lkalert::decode::decode_image(&bytes).unwrap().to_rgb8();
        if let Some(c) = case.get("crop") {
            let dim = |k: &str| c[k].as_u64().unwrap() as u32;
            frame =
                image::imageops::crop_imm(&frame, dim("x"), dim("y"), dim("width"), dim("height"))
                    .to_image();
        }
        let ours = resize_frame_bgr(&frame).unwrap();
        let theirs = expected[&format!("case_{i}")]
            .flatten_all()
            .unwrap()
            .to_vec1::<u8>()
            .unwrap();
        assert_eq!(ours.len(), theirs.len());
        let close = ours
            .iter()
            .zip(&theirs)
            .filter(|(a, b)| a.abs_diff(**b) <= 1)
            .count();
        let exact = ours.iter().zip(&theirs).filter(|(a, b)| a == b).count();
        let (close, exact) = (
            close as f64 / ours.len() as f64,
            exact as f64 / ours.len() as f64,
        );
        println!(
            "{path} {}x{}: within 1 level {close:.5}, identical {exact:.5}",
            frame.width(),
            frame.height()
        );
        assert!(
            close >= 0.999,
            "{path}: only {close} of pixels within one level of OpenCV"
        );
    }
}

#[test]
fn exact_half_size_uses_area_average() {
    // OpenCV hands an exact 2x reduction to INTER_AREA: (a + b + c + d + 2) >> 2.
    let src: Vec<u8> = vec![10, 0, 0, 11, 0, 0, 12, 0, 0, 14, 0, 0];
    let out = resize_linear_u8(&src, 2, 2, 1, 1).unwrap();
    assert_eq!(out, vec![12, 0, 0]);
}

#[test]
fn wrong_buffer_size_is_an_error() {
    let err = resize_linear_u8(&[0; 10], 2, 2, 1, 1)
        .unwrap_err()
        .to_string();
    assert!(err.contains("2x2x3"), "{err}");
}
