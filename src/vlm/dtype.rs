//! Which dtype the VLM computes in, given the one asked for and the device.
//!
//! On the CPU this build has matrix kernels for f32 only: candle's CPU backend widens bf16 and
//! f16 operands to f32 inside every product, so a half-precision decoder re-reads and converts
//! every weight at every decoding step (17× slower than f32 on the 3B-shaped benchmark). A pack
//! that asks for bf16 or f16 on the CPU therefore computes in f32, its weights widened once at
//! load, and says so in the log and in `/v1/model`. CUDA computes in what was asked.

use candle_core::{DType, Device};

/// The dtype asked for, the one used, and why they differ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DtypePlan {
    pub requested: DType,
    pub computes: DType,
    /// Set when `computes` differs from `requested`.
    pub reason: Option<&'static str>,
}

const CPU_HALF: &str = "no native half-precision matrix kernels on the CPU in this build: \
                        computing in f32 (weights widened once at load)";

pub fn plan(requested: DType, device: &Device) -> DtypePlan {
    let half = matches!(requested, DType::BF16 | DType::F16);
    if half && matches!(device, Device::Cpu) {
        return DtypePlan {
            requested,
            computes: DType::F32,
            reason: Some(CPU_HALF),
        };
    }
    DtypePlan {
        requested,
        computes: requested,
        reason: None,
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
    fn half_precision_on_the_cpu_computes_in_f32_and_says_why() {
        for half in [DType::BF16, DType::F16] {
            let p = plan(half, &Device::Cpu);
            assert_eq!((p.requested, p.computes), (half, DType::F32));
            assert!(p.reason.is_some());
        }
        let p = plan(DType::F32, &Device::Cpu);
        assert_eq!((p.computes, p.reason), (DType::F32, None));
    }

    #[test]
    fn names_round_trip() {
        for d in [DType::F32, DType::BF16, DType::F16] {
            assert_eq!(parse(name(d)), Some(d));
        }
        assert_eq!(parse("fp8"), None);
    }
}
