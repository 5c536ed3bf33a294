//! Which dtype the VLM computes in, given the one asked for and the device.
//!
//! candle's CPU backend widens bf16 and f16 operands to f32 inside every product, so a
//! half-precision decoder on candle alone re-reads and converts every weight at every decoding
//! step (17× slower than f32 on the 3B-shaped benchmark). On the CPU a bf16 pack therefore
//! computes in bf16 where [`super::bf16`] has kernels for it: MKL's native bf16 GEMM (a CPU
//! with bf16 instructions and MKL found at run time) or our own (any CPU with AVX2+FMA, which
//! widen bf16 to f32 in registers or cache-sized tiles). Otherwise, and for f16, it computes in
//! f32 (weights widened once at load) and says why in the log and in `/v1/model`. CUDA computes
//! in what was asked.

use std::sync::OnceLock;

use candle_core::{DType, Device};

use super::bf16;

/// The dtype asked for, the one used, and why they differ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DtypePlan {
    pub requested: DType,
    pub computes: DType,
    /// Set when `computes` differs from `requested`.
    pub reason: Option<&'static str>,
}

const CPU_F16: &str = "no native f16 matrix kernels on the CPU in this build: computing in f32 \
                       (weights widened once at load)";

/// Why a bf16 pack computes in f32 on this CPU, or `None` when it can compute in bf16.
fn cpu_bf16_fallback() -> Option<&'static str> {
    static REASON: OnceLock<Option<String>> = OnceLock::new();
    REASON
        .get_or_init(|| {
            bf16::plan().err().map(|why| {
                format!(
                    "no native bf16 matrix products here ({why}): computing in f32 (weights \
                     widened once at load)"
                )
            })
        })
        .as_deref()
}

pub fn plan(requested: DType, device: &Device) -> DtypePlan {
    let fallback = match (requested, device) {
        (DType::F16, Device::Cpu) => Some(CPU_F16),
        (DType::BF16, Device::Cpu) => cpu_bf16_fallback(),
        _ => None,
    };
    DtypePlan {
        requested,
        computes: if fallback.is_some() {
            DType::F32
        } else {
            requested
        },
        reason: fallback,
    }
}

/// `f32`, `bf16`, `f16`.
pub fn name(dtype: DType) -> &'static str {
    match dtype {
        DType::BF16 => "bf16",
        DType::F16 => "f16",
        _ => "f32",
    }
}

/// Parses `f32`, `bf16`, `f16`.
pub fn parse(name: &str) -> Option<DType> {
    match name {
        "f32" => Some(DType::F32),
        "bf16" => Some(DType::BF16),
        "f16" => Some(DType::F16),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_on_the_cpu_computes_in_f32_and_says_why() {
        let p = plan(DType::F16, &Device::Cpu);
        assert_eq!((p.requested, p.computes), (DType::F16, DType::F32));
        assert!(p.reason.is_some());
        let p = plan(DType::F32, &Device::Cpu);
        assert_eq!((p.computes, p.reason), (DType::F32, None));
    }

    #[test]
    fn bf16_on_the_cpu_computes_in_bf16_wherever_it_has_bf16_kernels() {
        let p = plan(DType::BF16, &Device::Cpu);
        match bf16::plan() {
            Ok(_) => assert_eq!((p.computes, p.reason), (DType::BF16, None)),
            Err(why) => {
                assert_eq!(p.computes, DType::F32);
                assert!(p.reason.is_some_and(|r| r.contains(why)), "{p:?}");
            }
        }
    }

    #[test]
    fn names_round_trip() {
        for d in [DType::F32, DType::BF16, DType::F16] {
            assert_eq!(parse(name(d)), Some(d));
        }
        assert_eq!(parse("fp8"), None);
    }
}
