//! The guidance tier's LaneNet, as the real pipeline builds it: it reports for a frame exactly
//! what the serving pipeline's guidance stage reports, computing on threads of its own.

use candle_core::Device;
use lkalert::model::PipelineFactory;
use lkalert::pipeline::{guidance_summary, GuidanceImages, ModelFactory};

const FRAME: &str = "../shared/data/openlka-failure-sample/CHEVROLET_SILVERADO/dc7716b32bf25574/0000006c--f420f7aa12/1--2/frame_0001.jpg";

#[test]
fn the_tier_runner_reports_what_the_pipeline_lanenet_computes() {
    let pack = lkalert::pack::default_pack().unwrap();
    let factory = ModelFactory::load(&pack, &Device::Cpu, 1).unwrap();
    let mut runner = factory
        .guidance_runner(1)
        .expect("the default pack is guided")
        .unwrap();
    let frame = image::open(FRAME).unwrap().to_rgb8();
    let got = runner.summarise(&frame).unwrap();
    let lanenet = GuidanceImages::load(&pack, &Device::Cpu)
        .unwrap()
        .unwrap()
        .into_lanenet();
    // On a pool of one thread as the runner's, so every sum is made in the same order.
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let want = one.install(|| guidance_summary(&lanenet.run_batch(&[frame]).unwrap()[0]));
    assert_eq!(got, want);
    assert_eq!((got.mask_width, got.mask_height), (512, 256));
}
