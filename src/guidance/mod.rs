//! LaneNet guidance: binary lane mask and instance-embedding image for each frame.
//!
//! A port of the public TensorFlow BiSeNetV2 LaneNet (MaybeShewill-CV/lanenet-lane-detection),
//! computing what its `tools/test_lanenet.py` computes: [`preprocess`] (OpenCV-exact resize to
//! 512x256, BGR scaled to [-1, 1]), [`graph`] (the test-time graph, on the CPU backend [`cpu`]
//! or the candle one [`network`]), then the public
//! post-process in [`postprocess`] and the dataset's figure style in [`render`].
//!
//! ```no_run
//! # fn main() -> anyhow::Result<()> {
//! use lkalert::guidance::{LaneNet, Style};
//! let device = candle_core::Device::Cpu;
//! let lanenet = LaneNet::load("lanenet.safetensors".as_ref(), &device)?;
//! let frame = image::open("frame.jpg")?.to_rgb8();
//! let guidance = lanenet.run_batch(&[frame])?;
//! let (binary, instance) = lkalert::guidance::render(&guidance[0], Style::OpenLka)?;
//! println!("{} lanes", guidance[0].summary.lane_count);
//! # Ok(()) }
//! ```

pub mod cpu;
pub mod graph;
pub mod network;
pub mod ops;
pub mod postprocess;
pub mod preprocess;
pub mod render;
pub mod teacher;
pub mod weights;

use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use image::RgbImage;

pub use network::{NetworkConfig, NetworkOutput};
pub use postprocess::{Lane, LaneSummary, PostprocessConfig};
pub use preprocess::{INPUT_HEIGHT, INPUT_WIDTH};
pub use render::{render, Style};
use weights::Weights;

/// Which implementation of the same network runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Graph {
    /// The NHWC kernels of [`cpu`] (batch norms fused into the convolutions, the ×8 upsample
    /// fused with the embedding projection): the default on the CPU.
    Cpu,
    /// The candle graph of [`network`]: runs on any candle device; the default elsewhere.
    Candle,
}

impl Graph {
    pub fn for_device(device: &Device) -> Self {
        if device.is_cpu() {
            Self::Cpu
        } else {
            Self::Candle
        }
    }
}

enum Implementation {
    Cpu(cpu::CpuNetwork),
    Candle(network::Network),
}

/// The LaneNet model on one device.
pub struct LaneNet {
    network: Implementation,
    config: NetworkConfig,
    postprocess: PostprocessConfig,
    device: Device,
}

impl LaneNet {
    /// Loads weights converted by `tools/lanenet/convert_checkpoint.py` (TF variable names).
    pub fn load(weights: &Path, device: &Device) -> Result<Self> {
        Self::load_with(weights, device, Graph::for_device(device))
    }

    /// [`Self::load`] with a chosen implementation (`Graph::Cpu` needs the CPU device).
    pub fn load_with(weights: &Path, device: &Device, graph: Graph) -> Result<Self> {
        let vb = Weights::from_file(weights, device)?;
        Self::build(&vb, device, graph)
            .with_context(|| format!("loading LaneNet from {}", weights.display()))
    }

    /// Deterministic random weights (no checkpoint needed; output is meaningless but stable).
    pub fn random(seed: u64, device: &Device) -> Result<Self> {
        Self::random_with(seed, device, Graph::for_device(device))
    }

    pub fn random_with(seed: u64, device: &Device, graph: Graph) -> Result<Self> {
        Self::build(&Weights::random(seed, device), device, graph)
    }

    fn build(vb: &Weights, device: &Device, graph: Graph) -> Result<Self> {
        let config = NetworkConfig::default();
        let network = match graph {
            Graph::Cpu if !device.is_cpu() => {
                bail!("LaneNet: the CPU graph runs on the CPU device only")
            }
            Graph::Cpu => Implementation::Cpu(cpu::CpuNetwork::new(&config, vb)?),
            Graph::Candle => Implementation::Candle(network::Network::new(&config, vb)?),
        };
        Ok(Self {
            network,
            config,
            postprocess: PostprocessConfig::default(),
            device: device.clone(),
        })
    }

    pub fn graph(&self) -> Graph {
        match self.network {
            Implementation::Cpu(_) => Graph::Cpu,
            Implementation::Candle(_) => Graph::Candle,
        }
    }

    /// Replaces the public post-process settings (min area, DBSCAN eps / min_samples).
    pub fn with_postprocess(mut self, cfg: PostprocessConfig) -> Self {
        self.postprocess = cfg;
        self
    }

    pub fn config(&self) -> &NetworkConfig {
        &self.config
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    fn check_frames(frames: &[&[u8]]) -> Result<()> {
        if frames.is_empty() {
            bail!("LaneNet: empty batch");
        }
        for (i, f) in frames.iter().enumerate() {
            if f.len() != INPUT_WIDTH * INPUT_HEIGHT * 3 {
                bail!(
                    "LaneNet: frame {i} has {} bytes, expected 512x256x3 BGR",
                    f.len()
                );
            }
        }
        Ok(())
    }

    /// The CPU graph's NHWC outputs for frames already resized to 512x256 BGR.
    fn forward_cpu(net: &cpu::CpuNetwork, frames: &[&[u8]]) -> Result<cpu::CpuOutput> {
        let input: Vec<f32> = frames
            .iter()
            .flat_map(|f| preprocess::normalise_hwc(f))
            .collect();
        let x = cpu::kernels::Act::from_data(frames.len(), INPUT_HEIGHT, INPUT_WIDTH, 3, input);
        net.forward(&x)
    }

    /// Runs the network on frames already resized to 512x256, interleaved BGR uint8; NCHW
    /// tensors on the model's device, whichever implementation runs.
    pub fn forward_resized_bgr(&self, frames: &[&[u8]]) -> Result<NetworkOutput> {
        Self::check_frames(frames)?;
        match &self.network {
            Implementation::Cpu(net) => {
                let out = Self::forward_cpu(net, frames)?;
                let nchw = |a: cpu::kernels::Act| -> Result<Tensor> {
                    Ok(
                        Tensor::from_vec(a.data, (a.n, a.h, a.w, a.c), &self.device)?
                            .permute((0, 3, 1, 2))?
                            .contiguous()?,
                    )
                };
                Ok(NetworkOutput {
                    binary_logits: nchw(out.binary_logits)?,
                    embedding: nchw(out.embedding)?,
                })
            }
            Implementation::Candle(net) => {
                let input: Vec<f32> = frames
                    .iter()
                    .flat_map(|f| preprocess::normalise_chw(f, INPUT_WIDTH, INPUT_HEIGHT))
                    .collect();
                let x = Tensor::from_vec(
                    input,
                    (frames.len(), 3, INPUT_HEIGHT, INPUT_WIDTH),
                    &self.device,
                )?;
                net.forward(&x)
            }
        }
    }

    /// Per frame: the argmax mask (0/1, row-major 512x256) and the HWC embedding, on the host.
    fn masks_and_embeddings(&self, frames: &[&[u8]]) -> Result<Vec<(Vec<u8>, Vec<f32>)>> {
        Self::check_frames(frames)?;
        let plane = INPUT_WIDTH * INPUT_HEIGHT;
        let dims = self.config.embedding_dims;
        if let Implementation::Cpu(net) = &self.network {
            let out = Self::forward_cpu(net, frames)?;
            let classes = out.binary_logits.c;
            return Ok((0..frames.len())
                .map(|i| {
                    let logits = &out.binary_logits.data[i * plane * classes..][..plane * classes];
                    // argmax of two classes: 1 where logit 1 exceeds logit 0 (ties → 0).
                    let binary = logits
                        .chunks_exact(classes)
                        .map(|l| u8::from(l[1] > l[0]))
                        .collect();
                    let embedding = out.embedding.data[i * plane * dims..][..plane * dims].to_vec();
                    (binary, embedding)
                })
                .collect());
        }
        let out = self.forward_resized_bgr(frames)?;
        let binary = network::binary_argmax(&out.binary_logits)?.to_dtype(DType::U8)?;
        // NCHW → NHWC on the device, then one copy per frame to the host.
        let embedding = out.embedding.permute((0, 2, 3, 1))?.contiguous()?;
        (0..frames.len())
            .map(|i| {
                Ok((
                    binary.get(i)?.flatten_all()?.to_vec1::<u8>()?,
                    embedding.get(i)?.flatten_all()?.to_vec1::<f32>()?,
                ))
            })
            .collect()
    }

    /// Guidance for each frame (any size, RGB): argmax mask, embedding and lane summary.
    pub fn run_batch(&self, frames: &[RgbImage]) -> Result<Vec<Guidance>> {
        let resized = frames
            .iter()
            .map(preprocess::resize_frame_bgr)
            .collect::<Result<Vec<_>>>()?;
        let views: Vec<&[u8]> = resized.iter().map(|f| f.as_slice()).collect();
        let dims = self.config.embedding_dims;
        self.masks_and_embeddings(&views)?
            .into_iter()
            .map(|(binary, embedding)| Guidance::new(binary, embedding, dims, &self.postprocess))
            .collect()
    }
}

/// LaneNet's outputs for one frame at 512x256 (row-major), with the post-processed summary.
#[derive(Debug, Clone)]
pub struct Guidance {
    /// The raw argmax lane mask, 0 or 1 per pixel (what the dataset's binary figures show).
    pub binary: Vec<u8>,
    /// The pixel embedding, `[256, 512, embedding_dims]` (HWC).
    pub embedding: Vec<f32>,
    pub embedding_dims: usize,
    /// Lane count and per-side numbers from the public post-process.
    pub summary: LaneSummary,
}

impl Guidance {
    /// Post-processes a 512x256 mask and embedding.
    pub fn new(
        binary: Vec<u8>,
        embedding: Vec<f32>,
        dims: usize,
        cfg: &PostprocessConfig,
    ) -> Result<Self> {
        let clustering =
            postprocess::cluster_lanes(&binary, &embedding, dims, INPUT_WIDTH, INPUT_HEIGHT, cfg)?;
        let summary = postprocess::summarise(&clustering, INPUT_WIDTH, INPUT_HEIGHT);
        Ok(Self {
            binary,
            embedding,
            embedding_dims: dims,
            summary,
        })
    }
}
