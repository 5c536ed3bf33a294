//! The LaneNet graph on the CPU, on NHWC buffers and the kernels of [`kernels`], with every
//! inference-time batch norm and ReLU fused into the convolution before it.
//!
//! The same graph as [`super::network`] (same TF scopes, same maths up to f32 rounding; both
//! are held to the TF graph by `tests/guidance_parity.rs`), built for speed where candle's CPU
//! backend is slow for these shapes: its convolutions copy nine shifted NCHW views per 3x3
//! layer, its depthwise convolution is nine broadcast passes, and BN, bias, ReLU and the ×8
//! upsample are separate passes over memory. The candle graph stays for other devices.

pub mod kernels;

use anyhow::Result;
use candle_core::Tensor;

use super::network::{NetworkConfig, SemanticPlan, BN_EPS};
use super::weights::Weights;
use kernels::{
    add_per_frame, concat_channels, pool_same, resize_affine_relu_project, resize_bilinear_legacy,
    spatial_mean, Act, Affine, Conv, Depthwise,
};

/// The network's raw outputs at 256x512, NHWC on the host.
pub struct CpuOutput {
    /// `[N, H, W, 2]`.
    pub binary_logits: Act,
    /// `[N, H, W, embedding_dims]`.
    pub embedding: Act,
}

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

/// `_conv_block`: conv (scope `conv`) → BN (scope `bn`) → ReLU if `relu`, as one layer.
fn conv_block(
    vb: &Weights,
    c_in: usize,
    c_out: usize,
    kernel: usize,
    stride: usize,
    relu: bool,
) -> Result<Conv> {
    let bn = batch_norm(&vb.pp("bn"), c_out)?;
    conv(&vb.pp("conv"), c_in, c_out, kernel, stride, Some(&bn), relu)
}

/// `depthwise_conv` (variable `depthwise_filter_w`) and the BN of its sibling scope `bn`.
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

/// `layers` one after the other (at least one), reading `x` in place.
fn chain(layers: &[Conv], x: &Act) -> Act {
    let (first, rest) = layers.split_first().expect("a chain of at least one layer");
    rest.iter().fold(first.forward(x), |x, l| l.forward(&x))
}

/// Detail branch: three stages of 3x3 conv blocks to 1/8 resolution, 128 channels.
struct DetailBranch {
    blocks: Vec<Conv>,
}

impl DetailBranch {
    fn new(vb: &Weights) -> Result<Self> {
        let mut blocks = vec![];
        let mut c_in = 3;
        for (stage, params) in super::network::DETAIL_STAGES {
            for (b, (c_out, stride, repeats)) in params.into_iter().enumerate() {
                for r in 0..repeats {
                    let scope = vb
                        .pp(stage)
                        .pp(&format!("conv_block_{}_repeat_{}", b + 1, r + 1))
                        .pp("3x3_conv");
                    // The branch's very last block has no ReLU.
                    let relu = !(stage == "stage_3" && b == 1 && r == 1);
                    blocks.push(conv_block(&scope, c_in, c_out, 3, stride, relu)?);
                    c_in = c_out;
                }
            }
        }
        Ok(Self { blocks })
    }
}

/// Stem: strided conv, then a conv path and a max-pool path, concatenated (conv first), fused.
struct Stem {
    conv: Conv,
    left: [Conv; 2],
    fuse: Conv,
}

impl Stem {
    fn new(vb: &Weights, c: usize) -> Result<Self> {
        let left = vb.pp("downsample_branch_left");
        Ok(Self {
            conv: conv_block(&vb.pp("conv_block_1"), 3, c, 3, 2, true)?,
            left: [
                conv_block(&left.pp("1x1_conv_block"), c, c / 2, 1, 1, true)?,
                conv_block(&left.pp("3x3_conv_block"), c / 2, c, 3, 2, true)?,
            ],
            fuse: conv_block(&vb.pp("final_conv_block"), 2 * c, c, 3, 1, true)?,
        })
    }

    fn forward(&self, x: &Act) -> Act {
        let x = self.conv.forward(x);
        let left = chain(&self.left, &x);
        let right = pool_same(&x, 3, 2, true);
        self.fuse.forward(&concat_channels(&left, &right))
    }
}

/// Gather-and-expansion layer, stride 1 (residual) or 2 (projected shortcut).
enum GatherExpansion {
    Stride1 {
        conv: Conv,
        dw: Depthwise,
        project: Conv,
    },
    Stride2 {
        short_dw: Depthwise,
        short_project: Conv,
        conv: Conv,
        dw1: Depthwise,
        dw2: Depthwise,
        project: Conv,
    },
}

impl GatherExpansion {
    fn new(vb: &Weights, c_in: usize, c_out: usize, expand: usize, stride: usize) -> Result<Self> {
        let wide = c_in * expand;
        if stride == 1 {
            let vb = vb.pp("stride_equal_one_module");
            return Ok(Self::Stride1 {
                conv: conv_block(&vb.pp("3x3_conv_block"), c_in, c_in, 3, 1, true)?,
                dw: depthwise_bn(&vb, "depthwise_conv_block", "dw_bn", c_in, expand, 1)?,
                project: conv_block(&vb.pp("1x1_conv_block"), wide, c_out, 1, 1, false)?,
            });
        }
        let vb = vb.pp("stride_equal_two_module");
        Ok(Self::Stride2 {
            short_dw: depthwise_bn(
                &vb,
                "input_project_dw_conv_block",
                "input_project_bn",
                c_in,
                1,
                2,
            )?,
            short_project: conv_block(
                &vb.pp("input_project_1x1_conv_block"),
                c_in,
                c_out,
                1,
                1,
                false,
            )?,
            conv: conv_block(&vb.pp("3x3_conv_block"), c_in, c_in, 3, 1, true)?,
            dw1: depthwise_bn(&vb, "depthwise_conv_block_1", "dw_bn_1", c_in, expand, 2)?,
            dw2: depthwise_bn(&vb, "depthwise_conv_block_2", "dw_bn_2", wide, 1, 1)?,
            project: conv_block(&vb.pp("1x1_conv_block"), wide, c_out, 1, 1, false)?,
        })
    }

    fn forward(&self, x: &Act) -> Act {
        let add_relu = |m: f32, s: f32| (s + m).max(0.0);
        match self {
            // The shortcut is the input itself, read in place.
            Self::Stride1 { conv, dw, project } => project
                .forward(&dw.forward(&conv.forward(x)))
                .zip_map(x, add_relu),
            Self::Stride2 {
                short_dw,
                short_project,
                conv,
                dw1,
                dw2,
                project,
            } => {
                let shortcut = short_project.forward(&short_dw.forward(x));
                project
                    .forward(&dw2.forward(&dw1.forward(&conv.forward(x))))
                    .zip_map(&shortcut, add_relu)
            }
        }
    }
}

/// Context embedding: global average → BN → 1x1 conv block, added back, then a plain 3x3 conv.
struct ContextEmbedding {
    bn: Affine,
    conv: Conv,
    fuse: Conv,
}

impl ContextEmbedding {
    fn new(vb: &Weights, c: usize) -> Result<Self> {
        Ok(Self {
            bn: batch_norm(&vb.pp("bn"), c)?,
            conv: conv_block(&vb.pp("conv_block_1"), c, c, 1, 1, true)?,
            fuse: conv(&vb.pp("final_conv_block"), c, c, 3, 1, None, false)?,
        })
    }

    fn forward(&self, x: Act) -> Act {
        let mut mean = spatial_mean(&x);
        self.bn.apply(&mut mean);
        let context = self.conv.forward(&mean);
        self.fuse.forward(&add_per_frame(x, &context))
    }
}

/// Semantic branch: stem, GE stages 3–5, context embedding; 1/32 resolution, 128 channels.
struct SemanticBranch {
    stem: Stem,
    layers: Vec<GatherExpansion>,
    context: ContextEmbedding,
}

impl SemanticBranch {
    fn new(vb: &Weights, cfg: &NetworkConfig) -> Result<Self> {
        let plan = SemanticPlan::new(cfg);
        let stem = Stem::new(&vb.pp(SemanticPlan::STEM), plan.stem_channels)?;
        let layers = plan
            .layers
            .iter()
            .map(|l| {
                GatherExpansion::new(&vb.pp(&l.prefix), l.c_in, l.c_out, plan.expand, l.stride)
            })
            .collect::<Result<Vec<_>>>()?;
        let context = ContextEmbedding::new(&vb.pp(SemanticPlan::CONTEXT), plan.out_channels)?;
        Ok(Self {
            stem,
            layers,
            context,
        })
    }

    fn forward(&self, x: &Act) -> Act {
        let x = self
            .layers
            .iter()
            .fold(self.stem.forward(x), |x, l| l.forward(&x));
        self.context.forward(x)
    }
}

/// Bilateral guided aggregation of the detail (1/8) and semantic (1/32) features.
struct GuidedAggregation {
    detail_dw: Depthwise,
    detail_1x1: Conv,
    detail_down: Conv,
    semantic_dw: Depthwise,
    semantic_1x1: Conv,
    semantic_up: Conv,
    output: Conv,
}

fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

impl GuidedAggregation {
    fn new(vb: &Weights, c: usize) -> Result<Self> {
        let (d, s) = (vb.pp("detail_branch"), vb.pp("semantic_branch"));
        Ok(Self {
            detail_dw: depthwise_bn(&d, "3x3_dw_conv_block", "bn_1", c, 1, 1)?,
            detail_1x1: conv(&d.pp("1x1_conv_block"), c, c, 1, 1, None, false)?,
            detail_down: conv_block(&d.pp("3x3_conv_block"), c, c, 3, 2, false)?,
            semantic_dw: depthwise_bn(&s, "3x3_dw_conv_block", "bn_1", c, 1, 1)?,
            semantic_1x1: conv(&s.pp("1x1_conv_block"), c, c, 1, 1, None, false)?,
            semantic_up: conv_block(&s.pp("3x3_conv_block"), c, c, 3, 1, false)?,
            output: conv_block(
                &vb.pp("aggregation_features/aggregation_feature_output"),
                c,
                c,
                3,
                1,
                true,
            )?,
        })
    }

    fn forward(&self, detail: &Act, semantic: &Act) -> Act {
        let (h, w) = (detail.h, detail.w);
        let detail_keep = self.detail_1x1.forward(&self.detail_dw.forward(detail));
        let detail_down = pool_same(&self.detail_down.forward(detail), 3, 2, false);
        let semantic_keep = self
            .semantic_1x1
            .forward(&self.semantic_dw.forward(semantic))
            .map(sigmoid);
        let semantic_up =
            resize_bilinear_legacy(&self.semantic_up.forward(semantic), h, w).map(sigmoid);
        let guided_detail = detail_keep.zip_map(&semantic_up, |a, b| a * b);
        let guided_semantic =
            resize_bilinear_legacy(&detail_down.zip_map(&semantic_keep, |a, b| a * b), h, w);
        self.output
            .forward(&guided_detail.zip_map(&guided_semantic, |a, b| a + b))
    }
}

/// BiSeNetV2 front end + LaneNet back end on the CPU.
pub struct CpuNetwork {
    detail: DetailBranch,
    semantic: SemanticBranch,
    aggregation: GuidedAggregation,
    binary_head: [Conv; 3],
    instance_head: [Conv; 2],
    /// The back end: `pix_bn`, ReLU and `pix_embedding_conv` (`[embedding_dims, 128]`) after
    /// the ×8 upsample, fused into one pass.
    pix_bn: Affine,
    pix_embedding: Vec<f32>,
}

impl CpuNetwork {
    /// Builds from weights whose root is the TF graph root (tensors named `LaneNet/...`).
    pub fn new(cfg: &NetworkConfig, vb: &Weights) -> Result<Self> {
        let front = vb.pp("LaneNet/bisenetv2_frontend");
        let back = vb.pp("LaneNet/bisenetv2_backend/instance_seg");
        let c = 128;
        let bin = front.pp("binary_segmentation_branch");
        let inst = front.pp("instance_segmentation_branch");
        Ok(Self {
            detail: DetailBranch::new(&front.pp("detail_branch"))?,
            semantic: SemanticBranch::new(&front.pp("semantic_branch"), cfg)?,
            aggregation: GuidedAggregation::new(
                &front.pp("aggregation_branch/guided_aggregation_block"),
                c,
            )?,
            binary_head: [
                conv_block(&bin.pp("conv_3x3"), c, 64, 3, 1, true)?,
                conv_block(&bin.pp("conv_1x1"), 64, c, 1, 1, true)?,
                conv_block(&bin.pp("final_conv"), c, cfg.num_classes, 1, 1, false)?,
            ],
            instance_head: [
                conv_block(&inst.pp("conv_3x3"), c, 64, 3, 1, true)?,
                conv_block(&inst.pp("conv_1x1"), 64, c, 1, 1, false)?,
            ],
            pix_bn: batch_norm(&back.pp("pix_bn"), c)?,
            pix_embedding: host(
                &back
                    .pp("pix_embedding_conv")
                    .get(&[cfg.embedding_dims, c, 1, 1], "W")?,
            )?,
        })
    }

    /// `x`: `[N, H, W, 3]` BGR scaled to [-1, 1]; H and W multiples of 32.
    pub fn forward(&self, x: &Act) -> CpuOutput {
        let (h, w) = (x.h, x.w);
        let (detail, semantic) = rayon::join(
            || chain(&self.detail.blocks, x),
            || self.semantic.forward(x),
        );
        let features = self.aggregation.forward(&detail, &semantic);
        let logits = chain(&self.binary_head, &features);
        let binary_logits = resize_bilinear_legacy(&logits, h, w);
        let inst = chain(&self.instance_head, &features);
        let embedding = resize_affine_relu_project(&inst, h, w, &self.pix_bn, &self.pix_embedding);
        CpuOutput {
            binary_logits,
            embedding,
        }
    }
}
