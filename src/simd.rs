//! Plain Rust loops compiled for the widest vectors the CPU has, chosen at run time: LaneNet's
//! CPU kernels (Winograd's transforms, depthwise convolutions, pooling, resizing, element-wise
//! maps) and the VLM's f32 matrix-vector kernels (`vlm::kernels`).
//!
//! The crate is built for baseline x86-64, so without this such loops run on 128-bit SSE2
//! while gemm's products already pick AVX2 or AVX-512 at run time. [`wide`] runs a closure
//! inside a function compiled with AVX-512 (F, BW, DQ, VL) or AVX2 and FMA enabled, into which
//! the closure is inlined (mark it, and what it calls, `#[inline(always)]`). Rust never
//! contracts `a * b + c` into a fused multiply-add on its own (`mul_add` is fused on every
//! level) and the loops keep their order of operations, so every level computes the same
//! bits; only the width of the instructions changes.

use std::sync::OnceLock;

/// The instruction sets [`wide`] compiles for, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Baseline,
    Avx2,
    Avx512,
}

/// What [`wide`] runs at: the widest this CPU has (in the unit tests, at most [`force`]'s).
fn level() -> Level {
    let detected = detected();
    #[cfg(test)]
    if let Some(forced) = tests_only::forced() {
        return forced.min(detected);
    }
    detected
}

/// The widest level this CPU has.
pub fn detected() -> Level {
    static LEVEL: OnceLock<Level> = OnceLock::new();
    *LEVEL.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f")
                && std::is_x86_feature_detected!("avx512bw")
                && std::is_x86_feature_detected!("avx512dq")
                && std::is_x86_feature_detected!("avx512vl")
                && std::is_x86_feature_detected!("avx2")
                && std::is_x86_feature_detected!("fma")
            {
                return Level::Avx512;
            }
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                return Level::Avx2;
            }
        }
        Level::Baseline
    })
}

/// `f()`, compiled for the widest vector instructions this CPU has.
#[inline(always)]
pub fn wide<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
        unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        match level() {
            // SAFETY: `level` found these features on this CPU.
            Level::Avx512 => return unsafe { avx512(f) },
            Level::Avx2 => return unsafe { avx2(f) },
            Level::Baseline => {}
        }
    }
    f()
}

/// Lets a unit test run the kernels at a narrower level than the CPU's, process-wide. Every
/// level computes the same bits, so tests running beside it are not disturbed.
#[cfg(test)]
pub mod tests_only {
    use super::Level;
    use std::sync::atomic::{AtomicU8, Ordering};

    static FORCED: AtomicU8 = AtomicU8::new(0);

    pub fn force(level: Option<Level>) {
        let v = match level {
            None => 0,
            Some(Level::Baseline) => 1,
            Some(Level::Avx2) => 2,
            Some(Level::Avx512) => 3,
        };
        FORCED.store(v, Ordering::SeqCst);
    }

    pub(super) fn forced() -> Option<Level> {
        match FORCED.load(Ordering::SeqCst) {
            1 => Some(Level::Baseline),
            2 => Some(Level::Avx2),
            3 => Some(Level::Avx512),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_the_closure_once_and_returns_its_value() {
        let mut calls = 0;
        let v = wide(|| {
            calls += 1;
            (0..100).map(|i| i as f32 * 0.5).sum::<f32>()
        });
        assert_eq!((v, calls), (2475.0, 1));
    }
}
