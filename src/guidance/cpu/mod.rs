//! The LaneNet graph's CPU backend: the layers of [`super::graph`] on NHWC buffers and the
//! kernels of [`kernels`], with every inference-time batch norm and ReLU fused into the
//! convolution before it.
//!
//! The same graph as the candle backend ([`super::network`]; same maths up to f32 rounding;
//! both are held to the TF graph by `tests/guidance_parity.rs`), built for speed where candle's
//! CPU backend is slow for these shapes: its convolutions copy nine shifted NCHW views per 3x3
//! layer, its depthwise convolution is nine broadcast passes, and BN, bias, ReLU and the ×8
//! upsample are separate passes over memory. The candle backend stays for other devices.

pub mod kernels;
mod winograd;

use anyhow::Result;
use candle_core::Tensor;

use super::graph::{Backend, LaneNetGraph, Output};
use super::network::BN_EPS;
use super::weights::Weights;
use kernels::{
    add_per_frame, concat_channels, pool_same, resize_affine_relu_project, resize_bilinear_legacy,
    spatial_mean, Act, Affine, Conv, Depthwise,
};

/// BiSeNetV2 front end + LaneNet back end on the CPU (`[N, H, W, 3]` in).
pub type CpuNetwork = LaneNetGraph<Cpu>;

/// The network's raw outputs at 256x512, NHWC on the host: `binary_logits` `[N, H, W, 2]`,
/// `embedding` `[N, H, W, embedding_dims]`.
pub type CpuOutput = Output<Act>;

fn host(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

/// The inference-time batch norm in scope `vb`: `x * gamma / sqrt(var + eps) + beta - mean * …`.
fn batch_norm(vb: &Weights, channels: usize) -> Result<Affine> {
    let gamma = host(&vb.get(&[channels], "gamma")?)?;
    let beta = host(&vb.get(&[channels], "beta")?)?;
    let mean = host(&vb.get(&[channels], "moving_mean")?)?;
    let var = host(&vb.get(&[channels], "moving_variance")?)?;
    // The same f32 arithmetic as the candle graph's BatchNorm.
    let scale: Vec<f32> = gamma
        .iter()
        .zip(&var)
        .map(|(g, v)| g * (v + BN_EPS as f32).sqrt().recip())
        .collect();
    let shift = beta
        .iter()
        .zip(&mean)
        .zip(&scale)
        .map(|((b, m), s)| b - m * s)
        .collect();
    Ok(Affine { scale, shift })
}

/// `cnn_basenet.conv2d` (variable `W`, OIHW) with the affine that follows it fused in.
fn conv(
    vb: &Weights,
    c_in: usize,
    c_out: usize,
    kernel: usize,
    stride: usize,
    affine: Option<&Affine>,
    relu: bool,
) -> Result<Conv> {
    let dims = [c_out, c_in, kernel, kernel];
    let w = host(&vb.get(&dims, "W")?)?;
    Ok(Conv::new(&w, dims, stride, affine, relu))
}

fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

/// The CPU backend of [`LaneNetGraph`]: infallible kernels, the two branches in parallel.
pub struct Cpu;

/// The back end: `pix_bn`, ReLU and `pix_embedding_conv` (`[embedding_dims, 128]`) after the
/// ×8 upsample, fused into one pass.
pub struct Embedding {
    pix_bn: Affine,
    projection: Vec<f32>,
}

impl Backend for Cpu {
    type Act = Act;
    type Conv = Conv;
    type Depthwise = Depthwise;
    type Norm = Affine;
    type Embedding = Embedding;

    fn conv_block(
        vb: &Weights,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        relu: bool,
    ) -> Result<Conv> {
        // One layer: the BN and ReLU fused into the convolution.
        let bn = batch_norm(&vb.pp("bn"), c_out)?;
        conv(&vb.pp("conv"), c_in, c_out, kernel, stride, Some(&bn), relu)
    }

    fn conv(vb: &Weights, c_in: usize, c_out: usize, kernel: usize, stride: usize) -> Result<Conv> {
        conv(vb, c_in, c_out, kernel, stride, None, false)
    }

    fn depthwise_bn(
        vb: &Weights,
        conv: &str,
        bn: &str,
        c_in: usize,
        multiplier: usize,
        stride: usize,
    ) -> Result<Depthwise> {
        let cm = c_in * multiplier;
        let w = host(&vb.pp(conv).get(&[cm, 1, 3, 3], "depthwise_filter_w")?)?;
        let bn = batch_norm(&vb.pp(bn), cm)?;
        Ok(Depthwise::new(&w, c_in, multiplier, 3, stride, &bn))
    }

    fn norm(vb: &Weights, channels: usize) -> Result<Affine> {
        batch_norm(vb, channels)
    }

    fn embedding(vb: &Weights, channels: usize, dims: usize) -> Result<Embedding> {
        Ok(Embedding {
            pix_bn: batch_norm(&vb.pp("pix_bn"), channels)?,
            projection: host(
                &vb.pp("pix_embedding_conv")
                    .get(&[dims, channels, 1, 1], "W")?,
            )?,
        })
    }

    fn run_conv(layer: &Conv, x: &Act) -> Result<Act> {
        Ok(layer.forward(x))
    }

    fn run_depthwise(layer: &Depthwise, x: &Act) -> Result<Act> {
        Ok(layer.forward(x))
    }

    fn size(x: &Act) -> Result<(usize, usize)> {
        Ok((x.h, x.w))
    }

    fn pool(x: &Act, max: bool) -> Result<Act> {
        Ok(pool_same(x, 3, 2, max))
    }

    fn concat(a: &Act, b: &Act) -> Result<Act> {
        Ok(concat_channels(a, b))
    }

    fn add_relu(main: Act, shortcut: &Act) -> Result<Act> {
        Ok(main.zip_map(shortcut, |m, s| (s + m).max(0.0)))
    }

    fn add_context(x: Act, norm: &Affine, conv: &Conv) -> Result<Act> {
        let mut mean = spatial_mean(&x);
        norm.apply(&mut mean);
        let context = conv.forward(&mean);
        Ok(add_per_frame(x, &context))
    }

    fn sigmoid(x: Act) -> Result<Act> {
        Ok(x.map(sigmoid))
    }

    fn mul(a: Act, b: &Act) -> Result<Act> {
        Ok(a.zip_map(b, |a, b| a * b))
    }

    fn add(a: Act, b: &Act) -> Result<Act> {
        Ok(a.zip_map(b, |a, b| a + b))
    }

    fn resize(x: &Act, h: usize, w: usize) -> Result<Act> {
        Ok(resize_bilinear_legacy(x, h, w))
    }

    fn embed(e: &Embedding, x: &Act, h: usize, w: usize) -> Result<Act> {
        Ok(resize_affine_relu_project(
            x,
            h,
            w,
            &e.pix_bn,
            &e.projection,
        ))
    }

    fn join<A: Send, B: Send>(
        a: impl FnOnce() -> A + Send,
        b: impl FnOnce() -> B + Send,
    ) -> (A, B) {
        rayon::join(a, b)
    }
}
