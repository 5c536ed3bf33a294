//! LaneNet guidance: binary lane mask and instance-embedding image for each frame.
//!
//! A port of the public TensorFlow BiSeNetV2 LaneNet (MaybeShewill-CV/lanenet-lane-detection),
//! computing what its `tools/test_lanenet.py` computes: [`preprocess`] (OpenCV-exact resize to
//! 512x256, BGR scaled to [-1, 1]), [`network`] (the test-time graph), then the public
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

pub mod network;
pub mod ops;
pub mod postprocess;
pub mod preprocess;
pub mod render;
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

/// The LaneNet model on one device.
pub struct LaneNet {
    network: network::Network,
    config: NetworkConfig,
    postprocess: PostprocessConfig,
    device: Device,
}

impl LaneNet {
    /// Loads weights converted by `tools/lanenet/convert_checkpoint.py` (TF variable names).
    pub fn load(weights: &Path, device: &Device) -> Result<Self> {
        let vb = Weights::from_file(weights, device)?;
        Self::build(&vb, device)
            .with_context(|| format!("loading LaneNet from {}", weights.display()))
    }

    /// Deterministic random weights (no checkpoint needed; output is meaningless but stable).
    pub fn random(seed: u64, device: &Device) -> Result<Self> {
        Self::build(&Weights::random(seed, device), device)
    }

    fn build(vb: &Weights, device: &Device) -> Result<Self> {
        let config = NetworkConfig::default();
        let network = network::Network::new(&config, vb)?;
        Ok(Self {
            network,
            config,
            postprocess: PostprocessConfig::default(),
            device: device.clone(),
        })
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

    /// Runs the network on frames already resized to 512x256, interleaved BGR uint8.
    pub fn forward_resized_bgr(&self, frames: &[&[u8]]) -> Result<NetworkOutput> {
        if frames.is_empty() {
            bail!("LaneNet: empty batch");
        }
        let mut input = Vec::with_capacity(frames.len() * 3 * INPUT_WIDTH * INPUT_HEIGHT);
        for (i, f) in frames.iter().enumerate() {
            if f.len() != INPUT_WIDTH * INPUT_HEIGHT * 3 {
                bail!(
                    "LaneNet: frame {i} has {} bytes, expected 512x256x3 BGR",
                    f.len()
                );
            }
            input.extend(preprocess::normalise_chw(f, INPUT_WIDTH, INPUT_HEIGHT));
        }
        let x = Tensor::from_vec(
            input,
            (frames.len(), 3, INPUT_HEIGHT, INPUT_WIDTH),
            &self.device,
        )?;
        self.network.forward(&x)
    }

    /// Guidance for each frame (any size, RGB): argmax mask, embedding and lane summary.
    pub fn run_batch(&self, frames: &[RgbImage]) -> Result<Vec<Guidance>> {
        let resized = frames
            .iter()
            .map(preprocess::resize_frame_bgr)
            .collect::<Result<Vec<_>>>()?;
        let views: Vec<&[u8]> = resized.iter().map(|f| f.as_slice()).collect();
        let out = self.forward_resized_bgr(&views)?;
        let binary = network::binary_argmax(&out.binary_logits)?.to_dtype(DType::U8)?;
        // NCHW → NHWC on the device, then one copy per frame to the host.
        let embedding = out.embedding.permute((0, 2, 3, 1))?.contiguous()?;
        let dims = self.config.embedding_dims;
        (0..frames.len())
            .map(|i| {
                let binary = binary.get(i)?.flatten_all()?.to_vec1::<u8>()?;
                let embedding = embedding.get(i)?.flatten_all()?.to_vec1::<f32>()?;
                Guidance::new(binary, embedding, dims, &self.postprocess)
            })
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
