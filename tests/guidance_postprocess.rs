//! The post-process against the public `lanenet_postprocess.py` (OpenCV close + components,
//! sklearn StandardScaler + DBSCAN) on masks and embeddings recovered from OpenLKA figures
//! (fixture from `tools/lanenet/make_postprocess_fixture.py`).

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use lkalert::guidance::postprocess::{cluster_lanes, summarise, PostprocessConfig, BACKGROUND};

const FIXTURES: &str = "tests/fixtures/lanenet";

fn vec_u8(t: &Tensor) -> Vec<u8> {
    t.flatten_all().unwrap().to_vec1::<u8>().unwrap()
}

fn fixture() -> (HashMap<String, Tensor>, serde_json::Value) {
    let tensors = candle_core::safetensors::load(
        format!("{FIXTURES}/postprocess_reference.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let meta = std::fs::read_to_string(format!("{FIXTURES}/postprocess.json")).unwrap();
    (tensors, serde_json::from_str(&meta).unwrap())
}

/// The fixture stores `label + 2` as uint8.
fn labels(t: &Tensor) -> Vec<i32> {
    vec_u8(t).into_iter().map(|b| b as i32 - 2).collect()
}

#[test]
fn matches_public_postprocess() {
    let (t, meta) = fixture();
    let cases = meta["cases"].as_array().unwrap();
    let mut clustered_lanes = 0;
    for (i, case) in cases.iter().enumerate() {
        let masks = vec_u8(&t[&format!("masks_{i}")]);
        let binary: Vec<u8> = masks.iter().map(|m| m & 1).collect();
        let expected_clean: Vec<u8> = masks.iter().map(|m| (m >> 1) & 1).collect();
        let rgb = vec_u8(&t[&format!("embedding_{i}")]);
        let embedding: Vec<f32> = rgb
            .chunks_exact(3)
            .flat_map(|p| [p[0] as f32, p[1] as f32, p[2] as f32, 0.0])
            .collect();
        for run in case["runs"].as_array().unwrap() {
            let min_samples = run["min_samples"].as_u64().unwrap() as usize;
            let cfg = PostprocessConfig {
                dbscan_min_samples: min_samples,
                ..Default::default()
            };
            let c = cluster_lanes(&binary, &embedding, 4, 512, 256, &cfg).unwrap();
            assert_eq!(
                c.cleaned, expected_clean,
                "case {i}: cleaned mask differs from OpenCV"
            );
            let expected = labels(&t[&format!("labels_{i}_min_samples_{min_samples}")]);
            let differing = c
                .labels
                .iter()
                .zip(&expected)
                .filter(|(a, b)| a != b)
                .count();
            let s = summarise(&c, 512, 256);
            println!(
                "case {i} min_samples {min_samples}: {} lanes, {} noise, {differing} labels differ",
                s.lane_count, s.noise_pixels
            );
            assert_eq!(
                differing, 0,
                "case {i}, min_samples {min_samples}: labels differ from sklearn"
            );
            assert_eq!(s.lane_count as u64, run["clusters"].as_u64().unwrap());
            assert_eq!(s.noise_pixels as u64, run["noise"].as_u64().unwrap());
            assert_eq!(
                s.lane_pixels,
                c.labels.iter().filter(|&&l| l != BACKGROUND).count()
            );
            clustered_lanes += s.lane_count;
        }
    }
    assert!(clustered_lanes >= 4, "fixture should contain real clusters");
}

#[test]
fn summary_sides() {
    // Two vertical lanes at x = 100 and x = 400 over the lower half, 4 px wide.
    let (w, h) = (512, 256);
    let mut binary = vec![0u8; w * h];
    let mut embedding = vec![0f32; w * h * 4];
    for y in 100..h {
        for x in (98..102).chain(398..402) {
            binary[y * w + x] = 1;
            embedding[(y * w + x) * 4] = if x < 256 { 0.0 } else { 10.0 };
        }
    }
    let cfg = PostprocessConfig {
        dbscan_min_samples: 50,
        ..Default::default()
    };
    let s = summarise(
        &cluster_lanes(&binary, &embedding, 4, w, h, &cfg).unwrap(),
        w,
        h,
    );
    assert_eq!(s.lane_count, 2);
    assert_eq!(s.lane_pixels, 2 * 4 * 156);
    let left = s.nearest_left_offset.unwrap();
    let right = s.nearest_right_offset.unwrap();
    assert!((left - (0.5 - 100.0 / 512.0)).abs() < 1e-3, "{left}");
    assert!((right - (400.0 / 512.0 - 0.5)).abs() < 1e-3, "{right}");
    assert!((s.coverage_left - s.coverage_right).abs() < 1e-6);
}

#[test]
fn empty_mask_has_no_lanes_and_bad_sizes_error() {
    let s = summarise(
        &cluster_lanes(&[0; 8], &[0.0; 32], 4, 4, 2, &Default::default()).unwrap(),
        4,
        2,
    );
    assert_eq!((s.lane_count, s.lane_pixels), (0, 0));
    assert_eq!(s.nearest_left_offset, None);
    // Past max_cluster_pixels the mask is reported but not clustered.
    let cfg = PostprocessConfig {
        max_cluster_pixels: 3,
        min_area: 0,
        ..Default::default()
    };
    let c = cluster_lanes(&[1; 8], &[0.0; 32], 4, 4, 2, &cfg).unwrap();
    let s = summarise(&c, 4, 2);
    assert!(
        s.clustering_skipped && s.lane_count == 0 && s.noise_pixels == 8,
        "{s:?}"
    );
    let err = cluster_lanes(&[0; 8], &[0.0; 31], 4, 4, 2, &Default::default())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("4x2x4"), "{err}");
}

#[test]
fn a_mask_over_the_work_budget_is_reported_unclustered() {
    // The fixture's first real mask clusters into lanes with the default budget, and is
    // reported as not clustered (every lane pixel noise, no lanes) with a tiny one.
    let (t, _) = fixture();
    let masks = vec_u8(&t["masks_0"]);
    let binary: Vec<u8> = masks.iter().map(|m| m & 1).collect();
    let embedding: Vec<f32> = vec_u8(&t["embedding_0"])
        .chunks_exact(3)
        .flat_map(|p| [p[0] as f32, p[1] as f32, p[2] as f32, 0.0])
        .collect();
    let run = |cfg: &PostprocessConfig| {
        summarise(
            &cluster_lanes(&binary, &embedding, 4, 512, 256, cfg).unwrap(),
            512,
            256,
        )
    };
    let full = run(&PostprocessConfig::default());
    assert!(!full.clustering_skipped && full.lane_count == 4, "{full:?}");
    let starved = run(&PostprocessConfig {
        max_cluster_work: 10_000,
        ..Default::default()
    });
    assert!(starved.clustering_skipped, "{starved:?}");
    assert_eq!(starved.lane_count, 0);
    assert_eq!(starved.noise_pixels, full.lane_pixels);
    assert_eq!(starved.lane_pixels, full.lane_pixels);
}
