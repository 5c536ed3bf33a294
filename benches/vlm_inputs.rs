//! VLM input preparation on the LKAlert input (a 526×330 frame and its two 640×480 LaneNet masks
//! plus a CAN-signal prompt): JPEG decode, image processor, chat template + tokenisation.
//! `tools/bench_vlm_inputs.py` times transformers' PIL processor on the same files.
//!
//! Run from the repository root: `cargo bench --bench vlm_inputs`.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use lkalert::vlm::image_processor::{open_image, ImageProcessor, PreprocessorConfig};
use lkalert::vlm::prompt::Prompter;

const CLIP: &str = "../shared/data/openlka-failure-sample/CHEVROLET_SILVERADO_1500_2020/dc7716b32bf25574/00000011--858b557bc6/1--5";
const ROUNDS: usize = 20;

/// Median wall time of `ROUNDS` runs (after one warm-up).
fn median(mut f: impl FnMut()) -> Duration {
    f();
    let mut times: Vec<Duration> = (0..ROUNDS)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed()
        })
        .collect();
    times.sort();
    times[ROUNDS / 2]
}

fn ms(d: Duration) -> String {
    format!("{:.2}", d.as_secs_f64() * 1e3)
}

fn main() -> anyhow::Result<()> {
    let paths: Vec<PathBuf> = ["frame_0004.jpg", "binary_0004.jpg", "instance_0004.jpg"]
        .iter()
        .map(|n| PathBuf::from(CLIP).join(n))
        .collect();
    let images = paths
        .iter()
        .map(open_image)
        .collect::<anyhow::Result<Vec<_>>>()?;
    let decode = median(|| {
        for p in &paths {
            std::hint::black_box(open_image(p).unwrap());
        }
    });
    println!("decode 3 JPEGs (image crate)            {} ms", ms(decode));

    // The hub Qwen2-VL / Qwen2.5-VL preprocessor_config.json (min/max pixels 3136 / 12845056).
    let hub = ImageProcessor::new(PreprocessorConfig {
        max_pixels: 12_845_056,
        ..PreprocessorConfig::default()
    });
    let tiny = ImageProcessor::from_dir("tests/fixtures/vlm/qwen2_5_vl_tiny")?;
    for (name, processor) in [("hub config", &hub), ("tiny fixture config", &tiny)] {
        let tokens: usize = images
            .iter()
            .map(|i| processor.num_image_tokens(processor.preprocess(i).unwrap().grid_thw))
            .sum();
        let t = median(|| {
            for img in &images {
                std::hint::black_box(processor.preprocess(img).unwrap());
            }
        });
        println!(
            "preprocess 3 images, {name:<20} {} ms  ({tokens} image tokens)",
            ms(t)
        );
    }

    let prompter = Prompter::from_dir("tests/fixtures/vlm/qwen2_5_vl_tiny")?;
    let can_text = "Vehicle signals: vEgo 17.54 m/s, aEgo -0.11 m/s^2, steering angle -2.3 deg, \
        steering torque 0.00, curvature desired -0.00127, curvature actual -0.00085, lanes visible \
        True, left lane visible False, right lane visible True, lane departure left False, lane \
        departure right False. Based on the frame, the binary lane mask and the instance lane mask, \
        will lane keeping assist fail in the next seconds? Answer Yes or No and give the reason.";
    let tokens_per_image: Vec<usize> = images
        .iter()
        .map(|i| hub.num_image_tokens(hub.preprocess(i).unwrap().grid_thw))
        .collect();
    let ids = prompter.user_turn_ids(&tokens_per_image, can_text)?;
    let t = median(|| {
        std::hint::black_box(prompter.user_turn_ids(&tokens_per_image, can_text).unwrap());
    });
    println!(
        "render + tokenise LKAlert prompt        {} ms  ({} tokens)",
        ms(t),
        ids.len()
    );
    Ok(())
}
