//! JPEG decoding bit-exact to PIL and OpenCV: every JPEG of `../shared/data`, against the
//! SHA-256 of the RGB bytes each reference decoder gives (`tests/fixtures/jpeg/decoded.json`,
//! made by `tools/make_jpeg_fixtures.py`). The `image` crate's own decoder is shown to differ,
//! so the fixture can tell the two apart.

use std::path::Path;

use serde_json::Value;
use sha2::{Digest, Sha256};

const DATA: &str = "../shared/data";

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn fixture() -> Value {
    let text = std::fs::read_to_string("tests/fixtures/jpeg/decoded.json").unwrap();
    serde_json::from_str(&text).unwrap()
}

#[test]
fn every_sample_jpeg_decodes_exactly_as_pil_and_opencv() {
    let fixture = fixture();
    let columns: Vec<&str> = fixture["columns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap())
        .collect();
    let col = |name: &str| columns.iter().position(|c| *c == name).unwrap();
    let rows = fixture["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 549, "the fixture covers every sample JPEG");
    let (mut image_crate_differs, mut checked) = (0, 0);
    for row in rows {
        let rel = row[col("path")].as_str().unwrap();
        let bytes = std::fs::read(Path::new(DATA).join(rel)).unwrap();
        let (w, h) = lkalert::decode::jpeg_dimensions(&bytes).unwrap();
        assert_eq!(
            (u64::from(w), u64::from(h)),
            (
                row[col("w")].as_u64().unwrap(),
                row[col("h")].as_u64().unwrap()
            ),
            "{rel}"
        );
        let rgb = lkalert::decode::decode_jpeg(&bytes, u64::from(w) * u64::from(h)).unwrap();
        let ours = sha256_hex(rgb.as_raw());
        assert_eq!(
            ours,
            row[col("pil")].as_str().unwrap(),
            "{rel}: differs from PIL"
        );
        assert_eq!(
            ours,
            row[col("cv2")].as_str().unwrap(),
            "{rel}: differs from OpenCV"
        );
        checked += 1;
        if checked % 25 == 0 {
            let other = image::load_from_memory(&bytes).unwrap().to_rgb8();
            image_crate_differs += usize::from(sha256_hex(other.as_raw()) != ours);
        }
    }
    // Every JPEG in the folder is in the fixture.
    let mut on_disk = 0;
    let mut stack = vec![Path::new(DATA).to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|e| e == "jpg") {
                on_disk += 1;
            }
        }
    }
    assert_eq!(on_disk, checked);
    assert!(
        image_crate_differs > 0,
        "the image crate's decoder matched PIL on every sampled file: the fixture cannot tell \
         decoders apart"
    );
}

#[test]
fn the_decoders_of_every_entry_point_are_libjpeg_turbo() {
    // The service's validation, the VLM's file loader and the generic decoder give the same
    // pixels as the exact decoder.
    let rel = "openlka-failure-sample/CHEVROLET_SILVERADO_1500_2020/dc7716b32bf25574/00000011--858b557bc6/1--5/frame_0004.jpg";
    let path = Path::new(DATA).join(rel);
    let bytes = std::fs::read(&path).unwrap();
    let exact = lkalert::decode::decode_jpeg(&bytes, u64::MAX).unwrap();
    let generic = lkalert::decode::decode_image(&bytes).unwrap().to_rgb8();
    assert_eq!(generic, exact);
    let vlm = lkalert::vlm::image_processor::open_image(&path)
        .unwrap()
        .to_rgb8();
    assert_eq!(vlm, exact);
}
