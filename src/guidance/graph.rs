//! The BiSeNetV2 LaneNet graph of the public TF implementation at test time, written once over
//! the operations of a [`Backend`]: the candle graph ([`super::network`], NCHW tensors on any
//! device) and the CPU graph ([`super::cpu`], NHWC buffers and kernels of its own).
//!
//! Module names follow the TF variable scopes (`detail_branch/stage_1/conv_block_1_repeat_1/…`)
//! so each `new` reads its tensors from the scope it builds; see the TF code's `bisenet_v2.py`
//! and `lanenet_back_end.py`. Every convolution is bias-free with `SAME` padding. Both backends
//! are held to the TF graph by `tests/guidance_parity.rs`.

use anyhow::Result;

use super::network::NetworkConfig;
use super::weights::Weights;

/// The layers and operations the graph is made of, as one backend builds and runs them.
pub trait Backend {
    /// Activations (a batch of frames).
    type Act: Send + Sync;
    /// A convolution with the affine and ReLU that follow it, if any.
    type Conv: Send + Sync;
    /// A depthwise convolution and its batch norm.
    type Depthwise: Send + Sync;
    /// An inference-time batch norm.
    type Norm: Send + Sync;
    /// The back end after the instance head: `pix_bn`, ReLU and `pix_embedding_conv`.
    type Embedding: Send + Sync;

    /// `_conv_block`: conv (scope `conv`) → BN (scope `bn`) → ReLU if `relu`.
    fn conv_block(
        vb: &Weights,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        relu: bool,
    ) -> Result<Self::Conv>;
    /// `cnn_basenet.conv2d` alone (variable `W`).
    fn conv(
        vb: &Weights,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
    ) -> Result<Self::Conv>;
    /// `depthwise_conv` (scope `conv`, variable `depthwise_filter_w`) and the BN of its sibling
    /// scope `bn`.
    fn depthwise_bn(
        vb: &Weights,
        conv: &str,
        bn: &str,
        c_in: usize,
        multiplier: usize,
        stride: usize,
    ) -> Result<Self::Depthwise>;
    /// The batch norm in scope `vb`.
    fn norm(vb: &Weights, channels: usize) -> Result<Self::Norm>;
    /// The back end: `pix_bn` and `pix_embedding_conv` (`[dims, channels, 1, 1]`) under `vb`.
    fn embedding(vb: &Weights, channels: usize, dims: usize) -> Result<Self::Embedding>;

    fn run_conv(layer: &Self::Conv, x: &Self::Act) -> Result<Self::Act>;
    fn run_depthwise(layer: &Self::Depthwise, x: &Self::Act) -> Result<Self::Act>;
    /// Height and width.
    fn size(x: &Self::Act) -> Result<(usize, usize)>;
    /// 3x3, stride 2, `SAME` pooling: the maximum, or the mean over the window's valid pixels.
    fn pool(x: &Self::Act, max: bool) -> Result<Self::Act>;
    /// `a` then `b` along the channels.
    fn concat(a: &Self::Act, b: &Self::Act) -> Result<Self::Act>;
    /// `relu(shortcut + main)`.
    fn add_relu(main: Self::Act, shortcut: &Self::Act) -> Result<Self::Act>;
    /// `x + conv(norm(mean of x over its pixels))`, per frame.
    fn add_context(x: Self::Act, norm: &Self::Norm, conv: &Self::Conv) -> Result<Self::Act>;
    fn sigmoid(x: Self::Act) -> Result<Self::Act>;
    fn mul(a: Self::Act, b: &Self::Act) -> Result<Self::Act>;
    fn add(a: Self::Act, b: &Self::Act) -> Result<Self::Act>;
    /// TF 1's `resize_bilinear` (`align_corners=False`, no half-pixel centres).
    fn resize(x: &Self::Act, h: usize, w: usize) -> Result<Self::Act>;
    /// The back end on the instance head's features, to `h × w`.
    fn embed(e: &Self::Embedding, x: &Self::Act, h: usize, w: usize) -> Result<Self::Act>;
    /// Two independent parts of the graph: at once where the backend runs them in parallel.
    fn join<A: Send, B: Send>(a: impl FnOnce() -> A + Send, b: impl FnOnce() -> B + Send)
        -> (A, B);
}

/// `layers` one after the other (at least one), reading `x` in place.
fn chain<B: Backend>(layers: &[B::Conv], x: &B::Act) -> Result<B::Act> {
    let (first, rest) = layers.split_first().expect("a chain of at least one layer");
    rest.iter()
        .try_fold(B::run_conv(first, x)?, |x, l| B::run_conv(l, &x))
}

type Block = (usize, usize, usize);

/// Detail branch stages: (output channels, stride, repeats) of their two blocks.
const DETAIL_STAGES: [(&str, [Block; 2]); 3] = [
    ("stage_1", [(64, 2, 1), (64, 1, 1)]),
    ("stage_2", [(64, 2, 1), (64, 1, 2)]),
    ("stage_3", [(128, 2, 1), (128, 1, 2)]),
];

/// Detail branch: three stages of 3x3 conv blocks to 1/8 resolution, 128 channels.
struct DetailBranch<B: Backend> {
    blocks: Vec<B::Conv>,
}

impl<B: Backend> DetailBranch<B> {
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
                    blocks.push(B::conv_block(&scope, c_in, c_out, 3, stride, relu)?);
                    c_in = c_out;
                }
            }
        }
        Ok(Self { blocks })
    }
}

/// Stem: strided conv, then a conv path and a max-pool path, concatenated (conv first), fused.
struct Stem<B: Backend> {
    conv: B::Conv,
    left: [B::Conv; 2],
    fuse: B::Conv,
}

impl<B: Backend> Stem<B> {
    fn new(vb: &Weights, c: usize) -> Result<Self> {
        let left = vb.pp("downsample_branch_left");
        Ok(Self {
            conv: B::conv_block(&vb.pp("conv_block_1"), 3, c, 3, 2, true)?,
            left: [
                B::conv_block(&left.pp("1x1_conv_block"), c, c / 2, 1, 1, true)?,
                B::conv_block(&left.pp("3x3_conv_block"), c / 2, c, 3, 2, true)?,
            ],
            fuse: B::conv_block(&vb.pp("final_conv_block"), 2 * c, c, 3, 1, true)?,
        })
    }

    fn forward(&self, x: &B::Act) -> Result<B::Act> {
        let x = B::run_conv(&self.conv, x)?;
        let left = chain::<B>(&self.left, &x)?;
        let right = B::pool(&x, true)?;
        B::run_conv(&self.fuse, &B::concat(&left, &right)?)
    }
}

/// Gather-and-expansion layer, stride 1 (residual) or 2 (projected shortcut).
enum GatherExpansion<B: Backend> {
    Stride1 {
        conv: B::Conv,
        dw: B::Depthwise,
        project: B::Conv,
    },
    Stride2 {
        short_dw: B::Depthwise,
        short_project: B::Conv,
        conv: B::Conv,
        dw1: B::Depthwise,
        dw2: B::Depthwise,
        project: B::Conv,
    },
}

impl<B: Backend> GatherExpansion<B> {
    fn new(vb: &Weights, c_in: usize, c_out: usize, expand: usize, stride: usize) -> Result<Self> {
        let wide = c_in * expand;
        if stride == 1 {
            let vb = vb.pp("stride_equal_one_module");
            return Ok(Self::Stride1 {
                conv: B::conv_block(&vb.pp("3x3_conv_block"), c_in, c_in, 3, 1, true)?,
                dw: B::depthwise_bn(&vb, "depthwise_conv_block", "dw_bn", c_in, expand, 1)?,
                project: B::conv_block(&vb.pp("1x1_conv_block"), wide, c_out, 1, 1, false)?,
            });
        }
        let vb = vb.pp("stride_equal_two_module");
        Ok(Self::Stride2 {
            short_dw: B::depthwise_bn(
                &vb,
                "input_project_dw_conv_block",
                "input_project_bn",
                c_in,
                1,
                2,
            )?,
            short_project: B::conv_block(
                &vb.pp("input_project_1x1_conv_block"),
                c_in,
                c_out,
                1,
                1,
                false,
            )?,
            conv: B::conv_block(&vb.pp("3x3_conv_block"), c_in, c_in, 3, 1, true)?,
            dw1: B::depthwise_bn(&vb, "depthwise_conv_block_1", "dw_bn_1", c_in, expand, 2)?,
            dw2: B::depthwise_bn(&vb, "depthwise_conv_block_2", "dw_bn_2", wide, 1, 1)?,
            project: B::conv_block(&vb.pp("1x1_conv_block"), wide, c_out, 1, 1, false)?,
        })
    }

    fn forward(&self, x: &B::Act) -> Result<B::Act> {
        match self {
            // The shortcut is the input itself.
            Self::Stride1 { conv, dw, project } => {
                let main = B::run_conv(project, &B::run_depthwise(dw, &B::run_conv(conv, x)?)?)?;
                B::add_relu(main, x)
            }
            Self::Stride2 {
                short_dw,
                short_project,
                conv,
                dw1,
                dw2,
                project,
            } => {
                let shortcut = B::run_conv(short_project, &B::run_depthwise(short_dw, x)?)?;
                let main = B::run_depthwise(dw1, &B::run_conv(conv, x)?)?;
                let main = B::run_conv(project, &B::run_depthwise(dw2, &main)?)?;
                B::add_relu(main, &shortcut)
            }
        }
    }
}

/// Context embedding: global average → BN → 1x1 conv block, added back, then a plain 3x3 conv.
struct ContextEmbedding<B: Backend> {
    norm: B::Norm,
    conv: B::Conv,
    fuse: B::Conv,
}

impl<B: Backend> ContextEmbedding<B> {
    fn new(vb: &Weights, c: usize) -> Result<Self> {
        Ok(Self {
            norm: B::norm(&vb.pp("bn"), c)?,
            conv: B::conv_block(&vb.pp("conv_block_1"), c, c, 1, 1, true)?,
            fuse: B::conv(&vb.pp("final_conv_block"), c, c, 3, 1)?,
        })
    }

    fn forward(&self, x: B::Act) -> Result<B::Act> {
        B::run_conv(&self.fuse, &B::add_context(x, &self.norm, &self.conv)?)
    }
}

/// The semantic branch's layout for a config: channels and the GE layers' scopes.
pub(crate) struct SemanticPlan {
    pub stem_channels: usize,
    pub expand: usize,
    pub layers: Vec<GeLayer>,
    pub out_channels: usize,
}

/// One gather-and-expansion layer of [`SemanticPlan`].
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
struct SemanticBranch<B: Backend> {
    stem: Stem<B>,
    layers: Vec<GatherExpansion<B>>,
    context: ContextEmbedding<B>,
}

impl<B: Backend> SemanticBranch<B> {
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

    fn forward(&self, x: &B::Act) -> Result<B::Act> {
        let x = self
            .layers
            .iter()
            .try_fold(self.stem.forward(x)?, |x, l| l.forward(&x))?;
        self.context.forward(x)
    }
}

/// Bilateral guided aggregation of the detail (1/8) and semantic (1/32) features.
struct GuidedAggregation<B: Backend> {
    detail_dw: B::Depthwise,
    detail_1x1: B::Conv,
    detail_down: B::Conv,
    semantic_dw: B::Depthwise,
    semantic_1x1: B::Conv,
    semantic_up: B::Conv,
    output: B::Conv,
}

impl<B: Backend> GuidedAggregation<B> {
    fn new(vb: &Weights, c: usize) -> Result<Self> {
        let (d, s) = (vb.pp("detail_branch"), vb.pp("semantic_branch"));
        Ok(Self {
            detail_dw: B::depthwise_bn(&d, "3x3_dw_conv_block", "bn_1", c, 1, 1)?,
            detail_1x1: B::conv(&d.pp("1x1_conv_block"), c, c, 1, 1)?,
            detail_down: B::conv_block(&d.pp("3x3_conv_block"), c, c, 3, 2, false)?,
            semantic_dw: B::depthwise_bn(&s, "3x3_dw_conv_block", "bn_1", c, 1, 1)?,
            semantic_1x1: B::conv(&s.pp("1x1_conv_block"), c, c, 1, 1)?,
            semantic_up: B::conv_block(&s.pp("3x3_conv_block"), c, c, 3, 1, false)?,
            output: B::conv_block(
                &vb.pp("aggregation_features/aggregation_feature_output"),
                c,
                c,
                3,
                1,
                true,
            )?,
        })
    }

    fn forward(&self, detail: &B::Act, semantic: &B::Act) -> Result<B::Act> {
        let (h, w) = B::size(detail)?;
        let detail_keep = B::run_conv(
            &self.detail_1x1,
            &B::run_depthwise(&self.detail_dw, detail)?,
        )?;
        let detail_down = B::pool(&B::run_conv(&self.detail_down, detail)?, false)?;
        let semantic_keep = B::sigmoid(B::run_conv(
            &self.semantic_1x1,
            &B::run_depthwise(&self.semantic_dw, semantic)?,
        )?)?;
        let semantic_up = B::sigmoid(B::resize(&B::run_conv(&self.semantic_up, semantic)?, h, w)?)?;
        let guided_detail = B::mul(detail_keep, &semantic_up)?;
        let guided_semantic = B::resize(&B::mul(detail_down, &semantic_keep)?, h, w)?;
        B::run_conv(&self.output, &B::add(guided_detail, &guided_semantic)?)
    }
}

/// The network's raw outputs at the input's size.
pub struct Output<A> {
    /// `binary_logits`: two classes per pixel.
    pub binary_logits: A,
    /// The back end's pixel embedding.
    pub embedding: A,
}

/// BiSeNetV2 front end + LaneNet back end.
pub struct LaneNetGraph<B: Backend> {
    detail: DetailBranch<B>,
    semantic: SemanticBranch<B>,
    aggregation: GuidedAggregation<B>,
    binary_head: [B::Conv; 3],
    instance_head: [B::Conv; 2],
    embedding: B::Embedding,
}

impl<B: Backend> LaneNetGraph<B> {
    /// Builds from weights whose root is the TF graph root (tensors named `LaneNet/...`).
    pub fn new(cfg: &NetworkConfig, vb: &Weights) -> Result<Self> {
        let front = vb.pp("LaneNet/bisenetv2_frontend");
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
                B::conv_block(&bin.pp("conv_3x3"), c, 64, 3, 1, true)?,
                B::conv_block(&bin.pp("conv_1x1"), 64, c, 1, 1, true)?,
                B::conv_block(&bin.pp("final_conv"), c, cfg.num_classes, 1, 1, false)?,
            ],
            instance_head: [
                B::conv_block(&inst.pp("conv_3x3"), c, 64, 3, 1, true)?,
                B::conv_block(&inst.pp("conv_1x1"), 64, c, 1, 1, false)?,
            ],
            embedding: B::embedding(
                &vb.pp("LaneNet/bisenetv2_backend/instance_seg"),
                c,
                cfg.embedding_dims,
            )?,
        })
    }

    /// `x`: BGR scaled to [-1, 1], height and width multiples of 32.
    pub fn forward(&self, x: &B::Act) -> Result<Output<B::Act>> {
        let (h, w) = B::size(x)?;
        let (detail, semantic) = B::join(
            || chain::<B>(&self.detail.blocks, x),
            || self.semantic.forward(x),
        );
        let features = self.aggregation.forward(&detail?, &semantic?)?;
        let logits = chain::<B>(&self.binary_head, &features)?;
        let binary_logits = B::resize(&logits, h, w)?;
        let inst = chain::<B>(&self.instance_head, &features)?;
        let embedding = B::embed(&self.embedding, &inst, h, w)?;
        Ok(Output {
            binary_logits,
            embedding,
        })
    }
}
