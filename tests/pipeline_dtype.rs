//! A pack asking for bf16 on the CPU computes in bf16 wherever the CPU has bf16 kernels (MKL's
//! native ones, or the project's own on any CPU with AVX2+FMA) and says which; otherwise in
//! f32, saying why in `/v1/model`'s model description.

use lkalert::model::PipelineFactory;
use lkalert::pack::{default_pack, DtypeSetting, PerDeviceDtype};
use lkalert::pipeline::ModelFactory;

#[test]
fn bf16_on_the_cpu_computes_in_bf16_with_bf16_kernels_else_in_f32_saying_why() {
    let mut pack = default_pack().unwrap();
    pack.manifest.vlm.dtype = Some(DtypeSetting::PerDevice(PerDeviceDtype {
        cpu: Some("bf16".into()),
        cuda: Some("f16".into()),
    }));
    let info = ModelFactory::load(&pack, &candle_core::Device::Cpu, 1)
        .unwrap()
        .info();
    match lkalert::vlm::bf16::plan() {
        Ok(plan) => {
            assert_eq!(
                (info.requested_dtype.as_str(), info.dtype.as_str()),
                ("bf16", "bf16")
            );
            assert_eq!(info.dtype_note, None);
            assert_eq!(info.bf16_kernels, Some(plan.describe()));
        }
        Err(why) => {
            assert_eq!(
                (info.requested_dtype.as_str(), info.dtype.as_str()),
                ("bf16", "f32")
            );
            let note = info.dtype_note.unwrap();
            assert!(note.contains("f32") && note.contains(why), "{note}");
            assert_eq!(info.bf16_kernels, None);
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
    assert_eq!(info.bf16_kernels, None);
}

/// On an x86-64 CPU with AVX2+FMA bf16 is always computed in bf16 (MKL's kernels or ours), so
/// the CI's machines, whichever CPU they have, exercise the bf16 path; which kernels follows
/// the CPU.
#[test]
fn bf16_kernels_exist_on_every_avx2_cpu() {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        let plan = lkalert::vlm::bf16::plan().expect("bf16 kernels on an AVX2+FMA CPU");
        use lkalert::vlm::bf16::{DecodeKernel, PromptKernel};
        if !lkalert::vlm::mkl::cpu_has_bf16() {
            assert_eq!(plan.prompt, PromptKernel::Widened);
            assert!(!plan.packs_weights());
        } else if lkalert::vlm::dpbf16::available()
            && !lkalert::vlm::bf16::cpu_has_amx_bf16()
            && std::env::var("LKALERT_BF16_KERNELS").is_err()
        {
            // AVX512_BF16 without AMX (AMD Zen 4): our vdpbf16ps kernels for both.
            assert_eq!(
                (plan.prompt, plan.decode),
                (PromptKernel::Dpbf16, DecodeKernel::Dpbf16)
            );
        }
    }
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
