//! The BiSeNetV2 LaneNet graph of the public TF implementation at test time, in NCHW.
//!
//! Module names follow the TF variable scopes (`detail_branch/stage_1/conv_block_1_repeat_1/…`) so
//! each `new` reads its tensors from the scope it builds; see the TF code's `bisenet_v2.py`,
//! `lanenet_back_end.py`. Every convolution is bias-free with `SAME` padding.

use anyhow::Result;
use candle_core::Tensor;
use candle_nn::ops::sigmoid;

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
struct BatchNorm {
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

/// `_conv_block`: conv (scope `conv`) → BN (scope `bn`) → ReLU if `relu`.
struct ConvBlock {
    conv: Conv,
    bn: BatchNorm,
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
            bn: BatchNorm::new(&vb.pp("bn"), c_out)?,
            relu,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.bn.forward(&self.conv.forward(x)?)?;
        Ok(if self.relu { y.relu()? } else { y })
    }
}

/// `depthwise_conv` (variable `depthwise_filter_w`) followed by a BN in a sibling scope.
struct DepthwiseBn {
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

/// (output channels, stride, repeats) of one detail-branch block.
type Block = (usize, usize, usize);

/// (stage, [(channels, stride, repeats)]) from `_build_detail_branch_hyper_params`.
pub(crate) const DETAIL_STAGES: [(&str, [Block; 2]); 3] = [
    ("stage_1", [(64, 2, 1), (64, 1, 1)]),
    ("stage_2", [(64, 2, 1), (64, 1, 2)]),
    ("stage_3", [(128, 2, 1), (128, 1, 2)]),
];

/// Detail branch: three stages of 3x3 conv blocks, 1/8 resolution, 128 channels.
struct DetailBranch {
    blocks: Vec<ConvBlock>,
}

impl DetailBranch {
    fn new(vb: &Weights) -> Result<Self> {
        let mut blocks = vec![];
        let mut c_in = 3;
        for (stage, params) in DETAIL_STAGES {
            for (b, (c_out, stride, repeats)) in params.into_iter().enumerate() {
                for r in 0..repeats {
                    let scope = vb
                        .pp(stage)
                        .pp(&format!("conv_block_{}_repeat_{}", b + 1, r + 1))
                        .pp("3x3_conv");
                    // The branch's very last block has no ReLU.
                    let relu = !(stage == "stage_3" && b == 1 && r == 1);
                    blocks.push(ConvBlock::new(&scope, c_in, c_out, 3, stride, relu)?);
                    c_in = c_out;
                }
            }
        }
        Ok(Self { blocks })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.blocks.iter().try_fold(x.clone(), |x, b| b.forward(&x))
    }
}

/// Stem: a strided conv, then a conv path and a max-pool path concatenated (conv first) and fused.
struct Stem {
    conv: ConvBlock,
    left_1x1: ConvBlock,
    left_3x3: ConvBlock,
    fuse: ConvBlock,
}

impl Stem {
    fn new(vb: &Weights, c: usize) -> Result<Self> {
        let left = vb.pp("downsample_branch_left");
        Ok(Self {
            conv: ConvBlock::new(&vb.pp("conv_block_1"), 3, c, 3, 2, true)?,
            left_1x1: ConvBlock::new(&left.pp("1x1_conv_block"), c, c / 2, 1, 1, true)?,
            left_3x3: ConvBlock::new(&left.pp("3x3_conv_block"), c / 2, c, 3, 2, true)?,
            fuse: ConvBlock::new(&vb.pp("final_conv_block"), 2 * c, c, 3, 1, true)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.conv.forward(x)?;
        let left = self.left_3x3.forward(&self.left_1x1.forward(&x)?)?;
        let right = max_pool_same_nonneg(&x, 3, 2)?;
        self.fuse.forward(&Tensor::cat(&[left, right], 1)?)
    }
}

/// Gather-and-expansion layer, stride 1 (residual) or 2 (projected shortcut).
enum GatherExpansion {
    Stride1 {
        conv: ConvBlock,
        dw: DepthwiseBn,
        project: ConvBlock,
    },
    Stride2 {
        short_dw: DepthwiseBn,
        short_project: ConvBlock,
        conv: ConvBlock,
        dw1: DepthwiseBn,
        dw2: DepthwiseBn,
        project: ConvBlock,
    },
}

impl GatherExpansion {
    fn new(vb: &Weights, c_in: usize, c_out: usize, expand: usize, stride: usize) -> Result<Self> {
        let wide = c_in * expand;
        if stride == 1 {
            let vb = vb.pp("stride_equal_one_module");
            return Ok(Self::Stride1 {
                conv: ConvBlock::new(&vb.pp("3x3_conv_block"), c_in, c_in, 3, 1, true)?,
                dw: DepthwiseBn::new(&vb, "depthwise_conv_block", "dw_bn", c_in, expand, 1)?,
                project: ConvBlock::new(&vb.pp("1x1_conv_block"), wide, c_out, 1, 1, false)?,
            });
        }
        let vb = vb.pp("stride_equal_two_module");
        Ok(Self::Stride2 {
            short_dw: DepthwiseBn::new(
                &vb,
                "input_project_dw_conv_block",
                "input_project_bn",
                c_in,
                1,
                2,
            )?,
            short_project: ConvBlock::new(
                &vb.pp("input_project_1x1_conv_block"),
                c_in,
                c_out,
                1,
                1,
                false,
            )?,
            conv: ConvBlock::new(&vb.pp("3x3_conv_block"), c_in, c_in, 3, 1, true)?,
            dw1: DepthwiseBn::new(&vb, "depthwise_conv_block_1", "dw_bn_1", c_in, expand, 2)?,
            dw2: DepthwiseBn::new(&vb, "depthwise_conv_block_2", "dw_bn_2", wide, 1, 1)?,
            project: ConvBlock::new(&vb.pp("1x1_conv_block"), wide, c_out, 1, 1, false)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let sum = match self {
            Self::Stride1 { conv, dw, project } => {
                (x + project.forward(&dw.forward(&conv.forward(x)?)?)?)?
            }
            Self::Stride2 {
                short_dw,
                short_project,
                conv,
                dw1,
                dw2,
                project,
            } => {
                let shortcut = short_project.forward(&short_dw.forward(x)?)?;
                let main = project.forward(&dw2.forward(&dw1.forward(&conv.forward(x)?)?)?)?;
                (shortcut + main)?
            }
        };
        Ok(sum.relu()?)
    }
}

/// Context embedding: global average → BN → 1x1 conv block, added back, then a plain 3x3 conv.
struct ContextEmbedding {
    bn: BatchNorm,
    conv: ConvBlock,
    fuse: Conv,
}

impl ContextEmbedding {
    fn new(vb: &Weights, c: usize) -> Result<Self> {
        Ok(Self {
            bn: BatchNorm::new(&vb.pp("bn"), c)?,
            conv: ConvBlock::new(&vb.pp("conv_block_1"), c, c, 1, 1, true)?,
            fuse: Conv::new(&vb.pp("final_conv_block"), c, c, 3, 1)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let context = self.conv.forward(&self.bn.forward(&spatial_mean(x)?)?)?;
        self.fuse.forward(&x.broadcast_add(&context)?)
    }
}

/// The semantic branch's layout, shared by both implementations of the network: the stem, the
/// gather-expansion layers of stages 3–5 (`_build_semantic_branch_hyper_params`: a stride-2
/// block, then stride-1 repeats) and the context embedding, with their weight prefixes.
pub(crate) struct SemanticPlan {
    pub stem_channels: usize,
    pub expand: usize,
    pub layers: Vec<GeLayer>,
    /// Channels into the context embedding (the last layer's output).
    pub out_channels: usize,
}

/// One gather-expansion layer of the semantic branch.
pub(crate) struct GeLayer {
    pub prefix: String,
    pub c_in: usize,
    pub c_out: usize,
    pub stride: usize,
}

impl SemanticPlan {
    pub const STEM: &'static str = "stage_1/se_block_1_repeat_1/stem_block";
    pub const CONTEXT: &'static str = "stage_5/ce_block_3_repeat_1/context_embedding_block";

    pub fn new(cfg: &NetworkConfig) -> Self {
        let c1 = (64.0 * cfg.semantic_channel_lambda) as usize;
        let c3 = (128.0 * cfg.semantic_channel_lambda) as usize;
        let mut layers = Vec::new();
        let mut c_in = c1;
        // (stage, output channels, stride-1 repeats).
        for (stage, c_out, repeats) in [
            ("stage_3", c3, 1),
            ("stage_4", 2 * c3, 1),
            ("stage_5", 4 * c3, 3),
        ] {
            let prefix = |block: usize, repeat: usize| {
                format!("{stage}/ge_block_{block}_repeat_{repeat}/gather_expansion_block")
            };
            layers.push(GeLayer {
                prefix: prefix(1, 1),
                c_in,
                c_out,
                stride: 2,
            });
            for r in 0..repeats {
                layers.push(GeLayer {
                    prefix: prefix(2, r + 1),
                    c_in: c_out,
                    c_out,
                    stride: 1,
                });
            }
            c_in = c_out;
        }
        Self {
            stem_channels: c1,
            expand: cfg.ge_expand_ratio,
            layers,
            out_channels: c_in,
        }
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

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = self
            .layers
            .iter()
            .try_fold(self.stem.forward(x)?, |x, l| l.forward(&x))?;
        self.context.forward(&x)
    }
}

/// Bilateral guided aggregation of the detail (1/8) and semantic (1/32) features.
struct GuidedAggregation {
    detail_dw: DepthwiseBn,
    detail_1x1: Conv,
    detail_down: ConvBlock,
    semantic_dw: DepthwiseBn,
    semantic_1x1: Conv,
    semantic_up: ConvBlock,
    output: ConvBlock,
}

impl GuidedAggregation {
    fn new(vb: &Weights, c: usize) -> Result<Self> {
        let (d, s) = (vb.pp("detail_branch"), vb.pp("semantic_branch"));
        Ok(Self {
            detail_dw: DepthwiseBn::new(&d, "3x3_dw_conv_block", "bn_1", c, 1, 1)?,
            detail_1x1: Conv::new(&d.pp("1x1_conv_block"), c, c, 1, 1)?,
            detail_down: ConvBlock::new(&d.pp("3x3_conv_block"), c, c, 3, 2, false)?,
            semantic_dw: DepthwiseBn::new(&s, "3x3_dw_conv_block", "bn_1", c, 1, 1)?,
            semantic_1x1: Conv::new(&s.pp("1x1_conv_block"), c, c, 1, 1)?,
            semantic_up: ConvBlock::new(&s.pp("3x3_conv_block"), c, c, 3, 1, false)?,
            output: ConvBlock::new(
                &vb.pp("aggregation_features/aggregation_feature_output"),
                c,
                c,
                3,
                1,
                true,
            )?,
        })
    }

    fn forward(&self, detail: &Tensor, semantic: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = detail.dims4()?;
        let detail_keep = self.detail_1x1.forward(&self.detail_dw.forward(detail)?)?;
        let detail_down = avg_pool_same(&self.detail_down.forward(detail)?, 3, 2)?;
        let semantic_keep = sigmoid(
            &self
                .semantic_1x1
                .forward(&self.semantic_dw.forward(semantic)?)?,
        )?;
        let semantic_up = sigmoid(&resize_bilinear_legacy(
            &self.semantic_up.forward(semantic)?,
            h,
            w,
        )?)?;
        let guided_detail = (detail_keep * semantic_up)?;
        let guided_semantic = resize_bilinear_legacy(&(detail_down * semantic_keep)?, h, w)?;
        self.output.forward(&(guided_detail + guided_semantic)?)
    }
}

/// The raw outputs at 256x512.
pub struct NetworkOutput {
    /// `binary_logits`, `[N, 2, H, W]`.
    pub binary_logits: Tensor,
    /// The back end's pixel embedding, `[N, embedding_dims, H, W]`.
    pub embedding: Tensor,
}

/// BiSeNetV2 front end + LaneNet back end.
pub struct Network {
    detail: DetailBranch,
    semantic: SemanticBranch,
    aggregation: GuidedAggregation,
    binary_head: [ConvBlock; 3],
    instance_head: [ConvBlock; 2],
    pix_bn: BatchNorm,
    pix_embedding: Tensor,
}

impl Network {
    /// Builds from weights whose root is the TF graph root (tensors named `LaneNet/...`).
    pub fn new(cfg: &NetworkConfig, vb: &Weights) -> Result<Self> {
        let front = vb.pp("LaneNet/bisenetv2_frontend");
        let back = vb.pp("LaneNet/bisenetv2_backend/instance_seg");
        let c = 128;
        let bin = front.pp("binary_segmentation_branch");
        let inst = front.pp("instance_segmentation_branch");
        let pix_embedding = back
            .pp("pix_embedding_conv")
            .get(&[cfg.embedding_dims, c, 1, 1], "W")?;
        Ok(Self {
            detail: DetailBranch::new(&front.pp("detail_branch"))?,
            semantic: SemanticBranch::new(&front.pp("semantic_branch"), cfg)?,
            aggregation: GuidedAggregation::new(
                &front.pp("aggregation_branch/guided_aggregation_block"),
                c,
            )?,
            binary_head: [
                ConvBlock::new(&bin.pp("conv_3x3"), c, 64, 3, 1, true)?,
                ConvBlock::new(&bin.pp("conv_1x1"), 64, c, 1, 1, true)?,
                ConvBlock::new(&bin.pp("final_conv"), c, cfg.num_classes, 1, 1, false)?,
            ],
            instance_head: [
                ConvBlock::new(&inst.pp("conv_3x3"), c, 64, 3, 1, true)?,
                ConvBlock::new(&inst.pp("conv_1x1"), 64, c, 1, 1, false)?,
            ],
            pix_bn: BatchNorm::new(&back.pp("pix_bn"), c)?,
            pix_embedding: pix_embedding.reshape((cfg.embedding_dims, c))?,
        })
    }

    /// `x`: `[N, 3, H, W]` BGR scaled to [-1, 1]; H and W multiples of 32.
    pub fn forward(&self, x: &Tensor) -> Result<NetworkOutput> {
        let (_, _, h, w) = x.dims4()?;
        let detail = self.detail.forward(x)?;
        let semantic = self.semantic.forward(x)?;
        let features = self.aggregation.forward(&detail, &semantic)?;

        let logits = self
            .binary_head
            .iter()
            .try_fold(features.clone(), |x, b| b.forward(&x))?;
        let binary_logits = resize_bilinear_legacy(&logits, h, w)?;

        // pix_bn is a per-channel affine and the resize's weights sum to one, so the BN can run
        // before the x8 upsampling (64x fewer pixels); the ReLU cannot.
        let inst = self
            .instance_head
            .iter()
            .try_fold(features, |x, b| b.forward(&x))?;
        let inst = resize_bilinear_legacy(&self.pix_bn.forward(&inst)?, h, w)?.relu()?;
        let (n, c, _, _) = inst.dims4()?;
        let embedding = self
            .pix_embedding
            .broadcast_matmul(&inst.reshape((n, c, h * w))?)?;
        let embedding = embedding.reshape((n, (), h, w))?;
        Ok(NetworkOutput {
            binary_logits,
            embedding,
        })
    }
}

/// `argmax` over the class axis for two classes: 1 where logit 1 exceeds logit 0 (ties → 0).
pub fn binary_argmax(logits: &Tensor) -> Result<Tensor> {
    let l0 = logits.narrow(1, 0, 1)?;
    let l1 = logits.narrow(1, 1, 1)?;
    Ok(l1.gt(&l0)?.squeeze(1)?)
}
