//! `--device cpu|cuda|cuda:N` (or `LKALERT_DEVICE`): where the models run, for every command
//! that loads one.

use std::fmt;
use std::str::FromStr;

use anyhow::{bail, Context, Result};
use candle_core::Device;

/// A compute device as the command line names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceChoice {
    Cpu,
    /// A CUDA GPU by ordinal (`cuda` is `cuda:0`).
    Cuda(usize),
}

impl FromStr for DeviceChoice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "cpu" => Ok(Self::Cpu),
            "cuda" | "gpu" => Ok(Self::Cuda(0)),
            other => other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::Cuda)
                .ok_or_else(|| format!("`{s}` is not a device: expected cpu, cuda or cuda:N")),
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cpu => write!(f, "cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceChoice {
    /// Opens the device; a CUDA device in a binary built without the `cuda` feature, or one
    /// that is not there, is a clear error rather than a silent fall back to the CPU.
    pub fn open(self) -> Result<Device> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Cuda(n) => {
                if !candle_core::utils::cuda_is_available() {
                    bail!(
                        "--device {self}: this binary was built without CUDA support (build it \
                         with `--features cuda`)"
                    );
                }
                Device::new_cuda(n).with_context(|| format!("opening CUDA device {n}"))
            }
        }
    }
}

/// The `--device` flag, shared by the commands that load a model.
#[derive(Debug, Clone, clap::Args)]
pub struct DeviceArgs {
    /// Where the models run: cpu, cuda or cuda:N.
    #[arg(long, env = "LKALERT_DEVICE", default_value = "cpu")]
    pub device: DeviceChoice,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_what_users_write() {
        assert_eq!("cpu".parse(), Ok(DeviceChoice::Cpu));
        assert_eq!(" CUDA ".parse(), Ok(DeviceChoice::Cuda(0)));
        assert_eq!("cuda:1".parse(), Ok(DeviceChoice::Cuda(1)));
        assert!("cuda:x".parse::<DeviceChoice>().is_err());
        assert!("tpu".parse::<DeviceChoice>().is_err());
        assert_eq!(DeviceChoice::Cuda(2).to_string(), "cuda:2");
    }

    #[test]
    fn cuda_without_the_feature_is_a_clear_error() {
        if candle_core::utils::cuda_is_available() {
            return; // a CUDA build: nothing to check here
        }
        let err = format!("{:#}", DeviceChoice::Cuda(0).open().unwrap_err());
        assert!(
            err.contains("without CUDA") && err.contains("--features cuda"),
            "{err}"
        );
        assert!(DeviceChoice::Cpu.open().unwrap().is_cpu());
    }
}
