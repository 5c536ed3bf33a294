//! LaneNet throughput on CPU: network (f32, 512x256) at batch 1 and 8, plus the per-frame
//! post-process and OpenLKA rendering. Numbers go to BENCHMARKS.md (LaneNet section), next to
//! `tools/lanenet/bench_tf.py` run on the same machine.
//!
//!     cargo run --example lanenet_bench -- [--weights FILE] [--iters N]

use std::time::Instant;

use anyhow::Result;
use candle_core::Device;
use lkalert::guidance::render::{render, Style};
use lkalert::guidance::{Guidance, LaneNet, PostprocessConfig, INPUT_HEIGHT, INPUT_WIDTH};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let flag = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let iters: usize = flag("--iters").map_or(Ok(5), |v| v.parse())?;
    let device = Device::Cpu;
    let lanenet = match flag("--weights") {
        Some(path) => LaneNet::load(path.as_ref(), &device)?,
        None => LaneNet::random(0, &device)?,
    };
    let frame = image::open("tests/fixtures/lanenet/openlka_frame_0004.png")?.to_rgb8();
    println!("threads: {}", candle_core::utils::get_num_threads());
    for batch in [1usize, 8] {
        let frames = vec![frame.clone(); batch];
        let bgr = lkalert::guidance::preprocess::resize_frame_bgr(&frame)?;
        let views = vec![bgr.as_slice(); batch];
        lanenet.forward_resized_bgr(&views)?; // warm-up
        let start = Instant::now();
        for _ in 0..iters {
            lanenet.forward_resized_bgr(&views)?;
        }
        let net = start.elapsed().as_secs_f64() / (iters * batch) as f64;
        let start = Instant::now();
        for _ in 0..iters {
            lanenet.run_batch(&frames)?;
        }
        let full = start.elapsed().as_secs_f64() / (iters * batch) as f64;
        println!("batch {batch}: network {:.1} frames/s ({:.1} ms/frame); run_batch incl. resize + post-process {:.1} frames/s", 1.0 / net, net * 1e3, 1.0 / full);
    }
    // Post-process on the random network's (dense) mask, and on a real OpenLKA mask (the
    // post-process fixture's largest case: ~10k lane pixels, 4 lanes).
    let g = lanenet.run_batch(std::slice::from_ref(&frame))?.remove(0);
    let cfg = PostprocessConfig::default();
    let fixture = candle_core::safetensors::load(
        "tests/fixtures/lanenet/postprocess_reference.safetensors",
        &device,
    )?;
    let masks = fixture["masks_0"].flatten_all()?.to_vec1::<u8>()?;
    let rgb = fixture["embedding_0"].flatten_all()?.to_vec1::<u8>()?;
    let real_mask: Vec<u8> = masks.iter().map(|m| m & 1).collect();
    let real_embedding: Vec<f32> = rgb
        .chunks_exact(3)
        .flat_map(|p| [p[0] as f32, p[1] as f32, p[2] as f32, 0.0])
        .collect();
    for (name, mask, embedding) in [
        ("random-weights mask", &g.binary, &g.embedding),
        ("OpenLKA mask", &real_mask, &real_embedding),
    ] {
        let start = Instant::now();
        let mut lanes = 0;
        for _ in 0..iters {
            lanes = Guidance::new(mask.clone(), embedding.clone(), 4, &cfg)?
                .summary
                .lane_count;
        }
        let ms = start.elapsed().as_secs_f64() / iters as f64 * 1e3;
        let fraction =
            mask.iter().map(|&b| b as f64).sum::<f64>() / (INPUT_WIDTH * INPUT_HEIGHT) as f64;
        println!(
            "post-process, {name}: {ms:.1} ms/frame (lane fraction {fraction:.3}, {lanes} lanes)"
        );
    }
    for style in [Style::Plain, Style::OpenLka] {
        render(&g, style)?; // builds the chrome once
        let start = Instant::now();
        for _ in 0..iters {
            render(&g, style)?;
        }
        println!(
            "render {style:?}: {:.2} ms/frame (both images)",
            start.elapsed().as_secs_f64() / iters as f64 * 1e3
        );
    }
    Ok(())
}
