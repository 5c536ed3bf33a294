//! LaneNet weights: a safetensors file keyed by TF variable names, or deterministic random values.
//!
//! Names are the TF variable names with `/` separators (see `tools/lanenet/convert_checkpoint.py`),
//! so a tensor is found by joining scopes exactly as the TF graph nests them. Convolutions are OIHW,
//! depthwise filters `[C*m, 1, kh, kw]`, BN tensors 1-D.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use rand::{rngs::StdRng, Rng, SeedableRng};

enum Source {
    File {
        path: String,
        tensors: HashMap<String, Tensor>,
    },
    Random {
        seed: u64,
    },
}

/// A view of the weights under one TF variable scope.
#[derive(Clone)]
pub struct Weights {
    source: Arc<Source>,
    scope: String,
    device: Device,
}

impl Weights {
    /// Reads every tensor of a safetensors file (any float dtype; used as f32).
    pub fn from_file(path: &Path, device: &Device) -> Result<Self> {
        let tensors = candle_core::safetensors::load(path, device).with_context(|| {
            format!(
                "LaneNet weights {}: cannot read safetensors",
                path.display()
            )
        })?;
        let source = Source::File {
            path: path.display().to_string(),
            tensors,
        };
        Ok(Self {
            source: Arc::new(source),
            scope: String::new(),
            device: device.clone(),
        })
    }

    /// Deterministic random weights (He-uniform convolutions, BN near identity): same seed, same net.
    pub fn random(seed: u64, device: &Device) -> Self {
        Self {
            source: Arc::new(Source::Random { seed }),
            scope: String::new(),
            device: device.clone(),
        }
    }

    /// The sub-scope `name` (TF `variable_scope(name)`).
    pub fn pp(&self, name: &str) -> Self {
        let scope = if self.scope.is_empty() {
            name.to_string()
        } else {
            format!("{}/{name}", self.scope)
        };
        Self {
            scope,
            ..self.clone()
        }
    }

    /// The f32 tensor `scope/name`, checked against `shape`.
    pub fn get(&self, shape: &[usize], name: &str) -> Result<Tensor> {
        let full = self.pp(name).scope;
        match self.source.as_ref() {
            Source::File { path, tensors } => {
                let t = tensors.get(&full).with_context(|| {
                    format!("LaneNet weights {path}: tensor `{full}` is missing")
                })?;
                if t.dims() != shape {
                    bail!("LaneNet weights {path}: tensor `{full}` has shape {:?}, expected {shape:?}", t.dims());
                }
                Ok(t.to_dtype(DType::F32)?)
            }
            Source::Random { seed } => random_tensor(*seed, &full, shape, &self.device),
        }
    }
}

/// FNV-1a: a stable per-name seed (std's hasher is randomised per process).
fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn random_tensor(seed: u64, name: &str, shape: &[usize], device: &Device) -> Result<Tensor> {
    let mut rng = StdRng::seed_from_u64(seed ^ name_hash(name));
    let n: usize = shape.iter().product();
    let (lo, hi) = match name.rsplit('/').next().unwrap_or_default() {
        "gamma" | "moving_variance" => (0.8, 1.2),
        "beta" | "moving_mean" => (-0.1, 0.1),
        _ => {
            // OIHW or [C*m, 1, kh, kw]: the fan-in is everything but the output dimension.
            let fan_in: usize = shape[1..].iter().product();
            let a = (6.0 / fan_in.max(1) as f32).sqrt();
            (-a, a)
        }
    };
    let values: Vec<f32> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
    Ok(Tensor::from_vec(values, shape, device)?)
}
