//! A pack asking for half precision on the CPU computes in f32 and says so in `/v1/model`'s
//! model description (the CPU has no native half-precision matrix kernels in this build).

use lkalert::model::PipelineFactory;
use lkalert::pack::{default_pack, DtypeSetting, PerDeviceDtype};
use lkalert::pipeline::ModelFactory;

#[test]
fn bf16_on_the_cpu_computes_in_f32_and_says_so() {
    let mut pack = default_pack().unwrap();
    pack.manifest.vlm.dtype = Some(DtypeSetting::PerDevice(PerDeviceDtype {
        cpu: Some("bf16".into()),
        cuda: Some("f16".into()),
    }));
    let info = ModelFactory::load(&pack, &candle_core::Device::Cpu, 1)
        .unwrap()
        .info();
    assert_eq!(
        (info.requested_dtype.as_str(), info.dtype.as_str()),
        ("bf16", "f32")
    );
    assert!(info.dtype_note.unwrap().contains("f32"));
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
