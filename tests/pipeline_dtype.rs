//! A pack asking for half precision on the CPU computes in it only with native products (bf16
//! through MKL on a CPU with bf16 instructions); otherwise in f32, saying so in `/v1/model`'s
//! model description.

use lkalert::model::PipelineFactory;
use lkalert::pack::{default_pack, DtypeSetting, PerDeviceDtype};
use lkalert::pipeline::ModelFactory;

#[test]
fn bf16_on_the_cpu_computes_in_bf16_with_mkl_else_in_f32_saying_why() {
    let mut pack = default_pack().unwrap();
    pack.manifest.vlm.dtype = Some(DtypeSetting::PerDevice(PerDeviceDtype {
        cpu: Some("bf16".into()),
        cuda: Some("f16".into()),
    }));
    let info = ModelFactory::load(&pack, &candle_core::Device::Cpu, 1)
        .unwrap()
        .info();
    match lkalert::vlm::mkl::bf16() {
        Ok(_) => {
            assert_eq!(
                (info.requested_dtype.as_str(), info.dtype.as_str()),
                ("bf16", "bf16")
            );
            assert_eq!(info.dtype_note, None);
        }
        Err(why) => {
            assert_eq!(
                (info.requested_dtype.as_str(), info.dtype.as_str()),
                ("bf16", "f32")
            );
            let note = info.dtype_note.unwrap();
            assert!(note.contains("f32") && note.contains(why), "{note}");
        }
    }
}

/// Where the CI installed MKL, it loads; on a CPU with bf16 instructions, with native bf16.
#[test]
fn mkl_is_used_where_it_was_required() {
    use lkalert::vlm::mkl;
    if std::env::var_os("LKALERT_REQUIRE_MKL").is_some() {
        if let Err(why) = mkl::get() {
            panic!("MKL was required: {why}");
        }
        if mkl::cpu_has_bf16() {
            if let Err(why) = mkl::bf16() {
                panic!("native bf16 was required: {why}");
            }
        }
    }
}

#[test]
fn f32_is_computed_as_asked() {
    let mut pack = default_pack().unwrap();
    pack.manifest.vlm.dtype = Some(DtypeSetting::Every("f32".into()));
    let info = ModelFactory::load(&pack, &candle_core::Device::Cpu, 1)
        .unwrap()
        .info();
    assert_eq!(
        (info.requested_dtype.as_str(), info.dtype.as_str()),
        ("f32", "f32")
    );
    assert_eq!(info.dtype_note, None);
}

#[test]
fn an_unknown_dtype_is_a_clear_error() {
    let mut pack = default_pack().unwrap();
    pack.manifest.vlm.dtype = Some(DtypeSetting::Every("fp8".into()));
    let err = ModelFactory::load(&pack, &candle_core::Device::Cpu, 1)
        .err()
        .unwrap();
    assert!(format!("{err:#}").contains("vlm.dtype"), "{err:#}");
}

/// A prompt that overflows the model's context (4096 tokens for the embedded default) is the
/// request's fault: a per-item invalid field (422 over HTTP), not a model failure, and the item
/// beside it in the batch is answered.
#[test]
fn a_prompt_longer_than_the_context_is_invalid_input() {
    use lkalert::model::{ItemError, ItemOptions, PreparedItem, Wanted};
    use std::sync::Arc;
    let pack = default_pack().unwrap();
    let factory = ModelFactory::load(&pack, &candle_core::Device::Cpu, 1).unwrap();
    let mut pipeline = factory.build(0).unwrap();
    let item = |prompt: String| PreparedItem {
        request_id: uuid::Uuid::new_v4(),
        frame: Arc::new(image::RgbImage::from_pixel(
            64,
            40,
            image::Rgb([90, 100, 110]),
        )),
        can: lkalert::can::CanSnapshot::example(),
        prompt,
        options: ItemOptions {
            guided: false,
            return_guidance: false,
            max_new_tokens: 2,
        },
        vehicle_id: None,
    };
    // The embedded pack's images are a few dozen tokens: the text overflows, so the CAN
    // snapshot (what the text is rendered from) is named.
    let long = "speed 17.076 ".repeat(3000);
    let results = pipeline.run_batch(&[item(long), item("Will LKA fail?".into())], Wanted::all());
    match &results[0] {
        Err(ItemError::Invalid { field, reason }) => {
            assert_eq!(field, "can");
            assert!(
                reason.contains("longer than the model's context"),
                "{reason}"
            );
        }
        other => panic!("expected an invalid frame, got {other:?}"),
    }
    assert!(results[1].is_ok(), "{:?}", results[1]);
}
