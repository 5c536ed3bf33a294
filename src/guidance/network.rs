//! The LaneNet graph's candle backend: the layers of [`super::graph`] on NCHW tensors, on any
//! device (the CPU graph, [`super::cpu`], is faster on the CPU), and the network's config.

use anyhow::Result;
use candle_core::Tensor;
use candle_nn::ops::sigmoid;

use super::graph::{Backend, LaneNetGraph, Output};
use super::ops::{
    avg_pool_same, max_pool_same_nonneg, resize_bilinear_legacy, spatial_mean, DepthwiseConv,
    SameConv,
};
use super::weights::Weights;

/// TF `tf.layers.batch_normalization` default epsilon.
pub(crate) const BN_EPS: f64 = 1e-3;

/// Hyper-parameters of the public `config/tusimple_lanenet.yaml` that shape the graph.
#[derive(Debug, Clone, serde::Deserialize, serde::Serialize)]
pub struct NetworkConfig {
    /// `MODEL.EMBEDDING_FEATS_DIMS`.
    pub embedding_dims: usize,
    /// `BISENETV2.GE_EXPAND_RATIO`.
    pub ge_expand_ratio: usize,
    /// `BISENETV2.SEMANTIC_CHANNEL_LAMBDA`.
    pub semantic_channel_lambda: f64,
    /// `DATASET.NUM_CLASSES`.
    pub num_classes: usize,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        Self {
            embedding_dims: 4,
            ge_expand_ratio: 6,
            semantic_channel_lambda: 0.25,
            num_classes: 2,
        }
    }
}

/// Inference-time BN folded into `x * scale + shift`, the same affine TF evaluates.
pub struct BatchNorm {
    scale: Tensor,
    shift: Tensor,
}

impl BatchNorm {
    fn new(vb: &Weights, channels: usize) -> Result<Self> {
        let gamma = vb.get(&[channels], "gamma")?;
        let beta = vb.get(&[channels], "beta")?;
        let mean = vb.get(&[channels], "moving_mean")?;
        let var = vb.get(&[channels], "moving_variance")?;
        let scale = (gamma * (var + BN_EPS)?.sqrt()?.recip()?)?;
        let shift = (beta - (&mean * &scale)?)?;
        Ok(Self {
            scale: scale.reshape((1, channels, 1, 1))?,
            shift: shift.reshape((1, channels, 1, 1))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_mul(&self.scale)?.broadcast_add(&self.shift)?)
    }
}

/// `cnn_basenet.conv2d(use_bias=False, padding='SAME')`: variable `W`.
struct Conv(SameConv);

impl Conv {
    fn new(vb: &Weights, c_in: usize, c_out: usize, kernel: usize, stride: usize) -> Result<Self> {
        Ok(Self(SameConv::new(
            vb.get(&[c_out, c_in, kernel, kernel], "W")?,
            stride,
        )?))
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.0.forward(x)
    }
}

/// `_conv_block`: conv (scope `conv`) → BN (scope `bn`) → ReLU if `relu`; or a plain conv.
pub struct ConvBlock {
    conv: Conv,
    bn: Option<BatchNorm>,
    relu: bool,
}

impl ConvBlock {
    fn new(
        vb: &Weights,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        relu: bool,
    ) -> Result<Self> {
        let conv = Conv::new(&vb.pp("conv"), c_in, c_out, kernel, stride)?;
        Ok(Self {
            conv,
            bn: Some(BatchNorm::new(&vb.pp("bn"), c_out)?),
            relu,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv.forward(x)?;
        let y = match &self.bn {
            Some(bn) => bn.forward(&y)?,
            None => y,
        };
        Ok(if self.relu { y.relu()? } else { y })
    }
}

/// `depthwise_conv` (variable `depthwise_filter_w`) followed by a BN in a sibling scope.
pub struct DepthwiseBn {
    conv: DepthwiseConv,
    bn: BatchNorm,
}

impl DepthwiseBn {
    fn new(
        vb: &Weights,
        conv: &str,
        bn: &str,
        c_in: usize,
        multiplier: usize,
        stride: usize,
    ) -> Result<Self> {
        let weight = vb
            .pp(conv)
            .get(&[c_in * multiplier, 1, 3, 3], "depthwise_filter_w")?;
        let conv = DepthwiseConv::new(&weight, multiplier, stride)?;
        Ok(Self {
            conv,
            bn: BatchNorm::new(&vb.pp(bn), c_in * multiplier)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.bn.forward(&self.conv.forward(x)?)
    }
}

/// The candle backend of [`super::graph::LaneNetGraph`].
pub struct Candle;

impl Backend for Candle {
    type Act = Tensor;
    type Conv = ConvBlock;
    type Depthwise = DepthwiseBn;
    type Norm = BatchNorm;
    type Embedding = Embedding;

    fn conv_block(
        vb: &Weights,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        relu: bool,
    ) -> Result<ConvBlock> {
        ConvBlock::new(vb, c_in, c_out, kernel, stride, relu)
    }

    fn conv(
        vb: &Weights,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
    ) -> Result<ConvBlock> {
        Ok(ConvBlock {
            conv: Conv::new(vb, c_in, c_out, kernel, stride)?,
            bn: None,
            relu: false,
        })
    }

    fn depthwise_bn(
        vb: &Weights,
        conv: &str,
        bn: &str,
        c_in: usize,
        multiplier: usize,
        stride: usize,
    ) -> Result<DepthwiseBn> {
        DepthwiseBn::new(vb, conv, bn, c_in, multiplier, stride)
    }

    fn norm(vb: &Weights, channels: usize) -> Result<BatchNorm> {
        BatchNorm::new(vb, channels)
    }

    fn embedding(vb: &Weights, channels: usize, dims: usize) -> Result<Embedding> {
        let projection = vb
            .pp("pix_embedding_conv")
            .get(&[dims, channels, 1, 1], "W")?;
        Ok(Embedding {
            pix_bn: BatchNorm::new(&vb.pp("pix_bn"), channels)?,
            projection: projection.reshape((dims, channels))?,
        })
    }

    fn run_conv(layer: &ConvBlock, x: &Tensor) -> Result<Tensor> {
        layer.forward(x)
    }

    fn run_depthwise(layer: &DepthwiseBn, x: &Tensor) -> Result<Tensor> {
        layer.forward(x)
    }

    fn size(x: &Tensor) -> Result<(usize, usize)> {
        let (_, _, h, w) = x.dims4()?;
        Ok((h, w))
    }

    fn pool(x: &Tensor, max: bool) -> Result<Tensor> {
        // The max pool follows a ReLU here (the stem's), which its zero padding relies on.
        if max {
            max_pool_same_nonneg(x, 3, 2)
        } else {
            avg_pool_same(x, 3, 2)
        }
    }

    fn concat(a: &Tensor, b: &Tensor) -> Result<Tensor> {
        Ok(Tensor::cat(&[a, b], 1)?)
    }

    fn add_relu(main: Tensor, shortcut: &Tensor) -> Result<Tensor> {
        Ok((shortcut + main)?.relu()?)
    }

    fn add_context(x: Tensor, norm: &BatchNorm, conv: &ConvBlock) -> Result<Tensor> {
        let context = conv.forward(&norm.forward(&spatial_mean(&x)?)?)?;
        Ok(x.broadcast_add(&context)?)
    }

    fn sigmoid(x: Tensor) -> Result<Tensor> {
        Ok(sigmoid(&x)?)
    }

    fn mul(a: Tensor, b: &Tensor) -> Result<Tensor> {
        Ok((a * b)?)
    }

    fn add(a: Tensor, b: &Tensor) -> Result<Tensor> {
        Ok((a + b)?)
    }

    fn resize(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        resize_bilinear_legacy(x, h, w)
    }

    fn embed(e: &Embedding, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        // pix_bn is a per-channel affine and the resize's weights sum to one, so the BN can run
        // before the x8 upsampling (64x fewer pixels); the ReLU cannot.
        let x = resize_bilinear_legacy(&e.pix_bn.forward(x)?, h, w)?.relu()?;
        let (n, c, _, _) = x.dims4()?;
        let embedding = e.projection.broadcast_matmul(&x.reshape((n, c, h * w))?)?;
        Ok(embedding.reshape((n, (), h, w))?)
    }

    fn join<A: Send, B: Send>(
        a: impl FnOnce() -> A + Send,
        b: impl FnOnce() -> B + Send,
    ) -> (A, B) {
        // One after the other: candle's ops are parallel inside (and on a GPU, queued).
        (a(), b())
    }
}

/// The back end: `pix_bn`, then `pix_embedding_conv` as a `[dims, channels]` matrix.
pub struct Embedding {
    pix_bn: BatchNorm,
    projection: Tensor,
}

/// BiSeNetV2 front end + LaneNet back end on candle tensors (`[N, 3, H, W]` in).
pub type Network = LaneNetGraph<Candle>;

/// The raw outputs at 256x512: `binary_logits` `[N, 2, H, W]`, `embedding`
/// `[N, embedding_dims, H, W]`.
pub type NetworkOutput = Output<Tensor>;

/// `argmax` over the class axis for two classes: 1 where logit 1 exceeds logit 0 (ties → 0).
pub fn binary_argmax(logits: &Tensor) -> Result<Tensor> {
    let l0 = logits.narrow(1, 0, 1)?;
    let l1 = logits.narrow(1, 1, 1)?;
    Ok(l1.gt(&l0)?.squeeze(1)?)
}
