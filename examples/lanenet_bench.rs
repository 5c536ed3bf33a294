//! LaneNet guidance speed on CPU, for BENCHMARKS.md ("LaneNet"), next to
//! `tools/lanenet/bench_tf.py` run on the same machine in the same session:
//!
//! - the network alone (f32, 512x256) at batch 1 and 8, for the CPU graph and the candle graph;
//! - the whole guidance stage per frame (JPEG decode, resize, network, post-process, plain
//!   rendering) over real frames of `../shared/data`, at batch 1 and 8;
//! - the post-process on every frame of the sample (the embedded default's random-weights
//!   LaneNet masks, and the dataset's own binary masks with their embedding images) and on
//!   synthetic worst cases: empty, all lane, one huge blob, random speckle, stripes.
//!
//!     cargo run --release --example lanenet_bench -- [--weights FILE] [--iters N] [--frames N]
//!       [--network-only] (the CPU graph's network alone, e.g. under a profiler)

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Device;
use lkalert::guidance::render::{render, Style};
use lkalert::guidance::{Graph, Guidance, LaneNet, PostprocessConfig, INPUT_HEIGHT, INPUT_WIDTH};

/// The service's allocator, so that the benchmark measures what it runs.
#[global_allocator]
static ALLOCATOR: lkalert::cli::allocator::TensorAllocator =
    lkalert::cli::allocator::TensorAllocator;

const DATA: &str = "../shared/data";

fn flag(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .cloned()
}

/// Every file under `dir` whose name starts with `prefix` and ends with `.jpg`, sorted.
fn files(dir: &Path, prefix: &str, out: &mut Vec<PathBuf>) -> Result<()> {
    collect(dir, prefix, out)?;
    out.sort();
    Ok(())
}

fn collect(dir: &Path, prefix: &str, out: &mut Vec<PathBuf>) -> Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_dir() {
            collect(&path, prefix, out)?;
        } else if path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with(prefix) && n.ends_with(".jpg"))
        {
            out.push(path);
        }
    }
    Ok(())
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn summary(name: &str, mut ms: Vec<f64>) {
    ms.sort_by(f64::total_cmp);
    println!(
        "{name}: n {} p50 {:.2} ms p99 {:.2} ms max {:.2} ms",
        ms.len(),
        percentile(&ms, 0.5),
        percentile(&ms, 0.99),
        ms[ms.len() - 1]
    );
}

fn timed<T>(f: impl FnOnce() -> Result<T>) -> Result<(T, f64)> {
    let start = Instant::now();
    let out = f()?;
    Ok((out, start.elapsed().as_secs_f64() * 1e3))
}

fn main() -> Result<()> {
    lkalert::cli::allocator::tune_for_tensors();
    let args: Vec<String> = std::env::args().collect();
    let iters: usize = flag(&args, "--iters").map_or(Ok(5), |v| v.parse())?;
    let max_frames: usize = flag(&args, "--frames").map_or(Ok(32), |v| v.parse())?;
    let device = Device::Cpu;
    let load = |graph| match flag(&args, "--weights") {
        Some(path) => LaneNet::load_with(path.as_ref(), &device, graph),
        // The embedded default pack's seed.
        None => LaneNet::random_with(20260112, &device, graph),
    };
    println!("rayon threads: {}", rayon::current_num_threads());

    // --- network alone ------------------------------------------------------------------
    let frame = image::open("tests/fixtures/lanenet/openlka_frame_0004.png")?.to_rgb8();
    let bgr = lkalert::guidance::preprocess::resize_frame_bgr(&frame)?;
    let network_only = args.iter().any(|a| a == "--network-only");
    let graphs: &[Graph] = if network_only {
        &[Graph::Cpu]
    } else {
        &[Graph::Cpu, Graph::Candle]
    };
    for &graph in graphs {
        let lanenet = load(graph)?;
        for batch in [1usize, 8] {
            let views = vec![bgr.as_slice(); batch];
            lanenet.forward_resized_bgr(&views)?; // warm-up
            let start = Instant::now();
            for _ in 0..iters {
                lanenet.forward_resized_bgr(&views)?;
            }
            let per_frame = start.elapsed().as_secs_f64() / (iters * batch) as f64;
            println!(
                "network {graph:?} batch {batch}: {:.2} frames/s ({:.1} ms/frame)",
                1.0 / per_frame,
                per_frame * 1e3
            );
        }
    }

    if network_only {
        return Ok(());
    }

    // --- the whole stage over real frames ---------------------------------------------
    let lanenet = load(Graph::Cpu)?;
    let mut frames = Vec::new();
    files(
        Path::new(DATA).join("openlka-failure-sample").as_path(),
        "frame_",
        &mut frames,
    )?;
    let all_frames = frames.clone();
    frames.truncate(max_frames);
    let jpegs: Vec<Vec<u8>> = frames
        .iter()
        .map(std::fs::read)
        .collect::<std::io::Result<_>>()?;
    for batch in [1usize, 8] {
        let start = Instant::now();
        for chunk in jpegs.chunks(batch) {
            let decoded = chunk
                .iter()
                .map(|j| lkalert::decode::decode_jpeg(j, u64::MAX))
                .collect::<Result<Vec<_>>>()?;
            for g in lanenet.run_batch(&decoded)? {
                render(&g, Style::Plain)?;
            }
        }
        let per_frame = start.elapsed().as_secs_f64() * 1e3 / jpegs.len() as f64;
        println!(
            "whole stage (decode, resize, network, post-process, plain render) batch {batch}: \
             {per_frame:.1} ms/frame over {} frames",
            jpegs.len()
        );
    }

    // --- post-process: every sample frame ---------------------------------------------
    let cfg = PostprocessConfig::default();
    let mut random_masks = Vec::new();
    let mut worst = (0.0, String::new());
    for path in &all_frames {
        let decoded = lkalert::decode::decode_jpeg(&std::fs::read(path)?, u64::MAX)?;
        let g = lanenet.run_batch(std::slice::from_ref(&decoded))?.remove(0);
        let (_, ms) = timed(|| Guidance::new(g.binary.clone(), g.embedding.clone(), 4, &cfg))?;
        if ms > worst.0 {
            worst = (ms, path.display().to_string());
        }
        random_masks.push(ms);
    }
    summary(
        "post-process, random-weights LaneNet masks of every sample frame",
        random_masks,
    );
    println!("  slowest: {:.2} ms on {}", worst.0, worst.1);

    // The dataset's own figures: 640x480 renders of the public LaneNet's outputs; the plot
    // area is cut out and resized back to 512x256 (mask: any bright pixel; embedding: RGB).
    let mut binaries = Vec::new();
    files(Path::new(DATA), "binary_", &mut binaries)?;
    let mut real = Vec::new();
    for path in &binaries {
        let instance = PathBuf::from(path.to_string_lossy().replace("binary_", "instance_"));
        let (mask, embedding) = dataset_guidance(path, &instance)
            .with_context(|| format!("reading {}", path.display()))?;
        let (_, ms) = timed(|| Guidance::new(mask.clone(), embedding.clone(), 4, &cfg))?;
        real.push(ms);
    }
    summary("post-process, the dataset's own masks", real);

    // --- post-process: synthetic worst cases --------------------------------------------
    let n = INPUT_WIDTH * INPUT_HEIGHT;
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let noise: Vec<f32> = (0..n * 4).map(|_| (next() % 1000) as f32 / 100.0).collect();
    let ellipse = |r: f64| -> Vec<u8> {
        (0..n)
            .map(|i| {
                let (x, y) = (
                    (i % INPUT_WIDTH) as f64 - 256.0,
                    (i / INPUT_WIDTH) as f64 - 128.0,
                );
                u8::from(x * x / 4.0 + y * y < r * r)
            })
            .collect()
    };
    let blob = ellipse(90.0);
    // Just under the 20 000-pixel cap, so it is clustered: the costliest masks still clustered.
    let near_cap = ellipse(55.0);
    let stripes: Vec<u8> = (0..n)
        .map(|i| u8::from((i % INPUT_WIDTH) % 16 < 6))
        .collect();
    let speckle: Vec<u8> = (0..n).map(|_| u8::from(next() % 100 < 30)).collect();
    let smooth: Vec<f32> = (0..n)
        .flat_map(|i| {
            let (x, y) = ((i % INPUT_WIDTH) as f32, (i / INPUT_WIDTH) as f32);
            [x / 50.0, y / 25.0, (x + y) / 80.0, 1.0]
        })
        .collect();
    for (name, mask, embedding) in [
        ("empty", vec![0u8; n], &noise),
        ("all lane, noise embedding", vec![1u8; n], &noise),
        ("all lane, smooth embedding", vec![1u8; n], &smooth),
        ("one blob (~51k px), noise embedding", blob.clone(), &noise),
        ("one blob (~51k px), smooth embedding", blob, &smooth),
        (
            "one blob (~19k px), smooth embedding",
            near_cap.clone(),
            &smooth,
        ),
        ("one blob (~19k px), noise embedding", near_cap, &noise),
        ("stripes (37 %), smooth embedding", stripes, &smooth),
        ("speckle (30 %), noise embedding", speckle, &noise),
    ] {
        let mut ms = Vec::new();
        let mut last = None;
        for _ in 0..iters {
            let (g, t) = timed(|| Guidance::new(mask.clone(), embedding.clone(), 4, &cfg))?;
            ms.push(t);
            last = Some(g.summary);
        }
        let s = last.unwrap();
        summary(
            &format!(
                "post-process, synthetic {name} (lane px {}, lanes {}, clustered {})",
                s.lane_pixels, s.lane_count, !s.clustering_skipped
            ),
            ms,
        );
    }
    Ok(())
}

/// A dataset figure pair → (0/1 mask, HWC embedding with a zero 4th channel) at 512x256.
fn dataset_guidance(binary: &Path, instance: &Path) -> Result<(Vec<u8>, Vec<f32>)> {
    // The plot area of the 640x480 figures: 496x248 at (80, 118) (the axes box, to the
    // pixel), scaled back to 512x256. Nearest-neighbour is rough at the edges, which does not
    // matter for timing: the mask's size and shape do.
    let cut = |path: &Path| -> Result<image::RgbImage> {
        let img = lkalert::decode::decode_jpeg(&std::fs::read(path)?, u64::MAX)?;
        let plot = image::imageops::crop_imm(&img, 80, 118, 496, 248).to_image();
        Ok(image::imageops::resize(
            &plot,
            INPUT_WIDTH as u32,
            INPUT_HEIGHT as u32,
            image::imageops::FilterType::Nearest,
        ))
    };
    let mask = cut(binary)?
        .pixels()
        .map(|p| u8::from(p.0.iter().any(|&c| c > 127)))
        .collect();
    let embedding = cut(instance)?
        .pixels()
        .flat_map(|p| [p.0[0] as f32, p.0[1] as f32, p.0[2] as f32, 0.0])
        .collect();
    Ok((mask, embedding))
}
