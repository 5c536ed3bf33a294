//! The real pipeline (embedded default pack) drops the items of a running batch that nobody
//! waits for any more, and the items beside them get exactly the answer they get alone.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use lkalert::model::{
    ItemError, ItemOptions, ItemOutput, Pipeline, PipelineFactory, PreparedItem, Wanted,
};
use lkalert::pack::default_pack;
use lkalert::pipeline::ModelFactory;

fn item(shade: u8, guided: bool) -> PreparedItem {
    PreparedItem {
        request_id: uuid::Uuid::new_v4(),
        frame: Arc::new(image::RgbImage::from_fn(64, 40, |x, y| {
            image::Rgb([shade, (x * 3) as u8, (y * 5) as u8])
        })),
        can: lkalert::can::CanSnapshot::example(),
        prompt: format!("Will LKA fail? speed {shade}"),
        options: ItemOptions {
            guided,
            return_guidance: false,
            max_new_tokens: 12,
        },
        vehicle_id: None,
    }
}

fn pipeline() -> Box<dyn Pipeline> {
    let factory =
        ModelFactory::load(&default_pack().unwrap(), &candle_core::Device::Cpu, 1).unwrap();
    factory.build(0).unwrap()
}

fn answer(r: &Result<ItemOutput, ItemError>) -> (String, f32, bool) {
    let out = r.as_ref().expect("an answer");
    (
        out.raw_text.clone(),
        out.probability,
        out.guidance.is_some(),
    )
}

#[test]
fn an_item_unwanted_before_the_batch_starts_is_not_run() {
    let mut pipeline = pipeline();
    let batch = [item(40, true), item(120, true), item(200, false)];
    let results = pipeline.run_batch(&batch, Wanted::when(&|i| i != 1));
    assert_eq!(results.len(), 3);
    assert!(
        matches!(results[1], Err(ItemError::Cancelled)),
        "{:?}",
        results[1]
    );

    let alone = pipeline.run_batch(&[batch[0].clone(), batch[2].clone()], Wanted::all());
    assert_eq!(answer(&results[0]), answer(&alone[0]));
    assert_eq!(answer(&results[2]), answer(&alone[1]));
    assert!(
        answer(&results[0]).2,
        "the guided item still has its guidance"
    );
}

#[test]
fn an_item_dropped_during_generation_leaves_the_others_unchanged() {
    let mut pipeline = pipeline();
    let batch = [item(40, true), item(160, true)];
    let alone = pipeline.run_batch(&batch[1..], Wanted::all());
    let first_alone = pipeline.run_batch(&batch[..1], Wanted::all());
    let tokens_alone = first_alone[0].as_ref().unwrap().raw_text.clone();

    // Item 0 stops being wanted a few decoding steps in (each step asks once per live row).
    let asked = AtomicUsize::new(0);
    let still = |i: usize| i != 0 || asked.fetch_add(1, Ordering::SeqCst) < 4;
    let results = pipeline.run_batch(&batch, Wanted::when(&still));
    assert!(
        matches!(results[0], Err(ItemError::Cancelled)),
        "item 0 ({tokens_alone:?} alone) was not dropped: {:?}",
        results[0]
    );
    assert!(
        asked.load(Ordering::SeqCst) >= 5,
        "item 0 was asked about at each step"
    );
    assert_eq!(answer(&results[1]), answer(&alone[0]));
}
