//! The vision towers: Qwen2-VL (LayerNorm, QuickGELU, full attention) and Qwen2.5-VL (RMSNorm,
//! SwiGLU, window attention except in `fullatt_block_indexes`), with the 2-D rotary embedding and
//! the 2×2 patch merger.
//!
//! Patches arrive in the image processor's order: merge-block-major, each 4 consecutive rows one
//! 2×2 merge unit. Several images are concatenated; attention never crosses an image.

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{LayerNorm, RmsNorm};

use super::cancel::StillWanted;
use super::config::{Family, VisionConfig};
use super::linear::Linear;
use super::products;
use super::weights::Weights;

const VISION_NORM_EPS: f64 = 1e-6;
const VISION_ROPE_THETA: f32 = 10000.0;

fn linear(w: &Weights, name: &str, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear> {
    let weight = w.visual_matrix(&format!("{name}.weight"), (out_dim, in_dim))?;
    let bias = if bias {
        Some(w.visual(&format!("{name}.bias"), out_dim)?)
    } else {
        None
    };
    Ok(Linear::from_matrix(weight, bias))
}

/// RMSNorm for Qwen2.5-VL, LayerNorm with bias for Qwen2-VL.
enum Norm {
    Rms(RmsNorm),
    Layer(LayerNorm),
}

impl Norm {
    fn new(family: Family, w: &Weights, name: &str, dim: usize) -> Result<Self> {
        let weight = w.visual(&format!("{name}.weight"), dim)?;
        Ok(match family {
            Family::Qwen25Vl => Norm::Rms(RmsNorm::new(weight, VISION_NORM_EPS)),
            Family::Qwen2Vl => Norm::Layer(LayerNorm::new(
                weight,
                w.visual(&format!("{name}.bias"), dim)?,
                VISION_NORM_EPS,
            )),
        })
    }

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        Ok(match self {
            Norm::Rms(n) => n.forward(xs)?,
            Norm::Layer(n) => n.forward(xs)?,
        })
    }
}

enum Mlp {
    /// Qwen2.5-VL: `down(silu(gate(x)) * up(x))`, all with bias.
    SwiGlu {
        gate: Linear,
        up: Linear,
        down: Linear,
    },
    /// Qwen2-VL: `fc2(quick_gelu(fc1(x)))`.
    QuickGelu { fc1: Linear, fc2: Linear },
}

impl Mlp {
    fn new(cfg: &VisionConfig, family: Family, w: &Weights, prefix: &str) -> Result<Self> {
        let (e, i) = (cfg.width, cfg.intermediate_size);
        Ok(match family {
            Family::Qwen25Vl => Mlp::SwiGlu {
                gate: linear(w, &format!("{prefix}.gate_proj"), e, i, true)?,
                up: linear(w, &format!("{prefix}.up_proj"), e, i, true)?,
                down: linear(w, &format!("{prefix}.down_proj"), i, e, true)?,
            },
            Family::Qwen2Vl => Mlp::QuickGelu {
                fc1: linear(w, &format!("{prefix}.fc1"), e, i, true)?,
                fc2: linear(w, &format!("{prefix}.fc2"), i, e, true)?,
            },
        })
    }

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        Ok(match self {
            Mlp::SwiGlu { gate, up, down } => {
                let gated = (candle_nn::ops::silu(&gate.forward(xs)?)? * up.forward(xs)?)?;
                down.forward(&gated)?
            }
            Mlp::QuickGelu { fc1, fc2 } => {
                let h = fc1.forward(xs)?;
                // QuickGELU: x * sigmoid(1.702 x); candle has no built-in for it.
                let h = (&h * candle_nn::ops::sigmoid(&(&h * 1.702)?)?)?;
                fc2.forward(&h)?
            }
        })
    }
}

struct Attention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    head_dim: usize,
}

impl Attention {
    fn new(cfg: &VisionConfig, w: &Weights, prefix: &str) -> Result<Self> {
        let e = cfg.width;
        Ok(Self {
            qkv: linear(w, &format!("{prefix}.qkv"), e, 3 * e, true)?,
            proj: linear(w, &format!("{prefix}.proj"), e, e, true)?,
            num_heads: cfg.num_heads,
            head_dim: cfg.head_dim(),
        })
    }

    /// Non-causal attention within each `[cu[i], cu[i+1])` segment of patches.
    fn forward(&self, xs: &Tensor, rope: &VisionRope, cu_seqlens: &[usize]) -> Result<Tensor> {
        let (n, e) = xs.dims2()?;
        let dtype = xs.dtype();
        // (N, 3, heads, hd): q|k|v is the outer split, heads contiguous inside each.
        let qkv = self
            .qkv
            .forward(xs)?
            .reshape((n, 3, self.num_heads, self.head_dim))?;
        let heads_first = |i: usize| -> Result<Tensor> {
            Ok(qkv
                .narrow(1, i, 1)?
                .squeeze(1)?
                .transpose(0, 1)?
                .unsqueeze(0)?
                .contiguous()?)
        };
        // transformers applies the vision rotary embedding in f32.
        let q = rope.apply(&heads_first(0)?)?.to_dtype(dtype)?;
        let k = rope.apply(&heads_first(1)?)?.to_dtype(dtype)?;
        let v = heads_first(2)?;
        let scale = (self.head_dim as f64).powf(-0.5);
        let mut outputs = Vec::new();
        for (start, count, len) in equal_length_runs(cu_seqlens) {
            // `count` consecutive segments of `len` patches go through one batched matmul.
            let split = |t: &Tensor| -> Result<Tensor> {
                Ok(t.narrow(2, start, count * len)?.reshape((
                    self.num_heads,
                    count,
                    len,
                    self.head_dim,
                ))?)
            };
            let (q, k, v) = (split(&q)?, split(&k)?, split(&v)?);
            let out = attention_in_chunks(&q, &k, &v, scale, dtype, SCORE_BUDGET_BYTES)?
                .reshape((1, self.num_heads, count * len, self.head_dim))?;
            outputs.push(out);
        }
        let out = Tensor::cat(&outputs, 2)?
            .squeeze(0)?
            .transpose(0, 1)?
            .reshape((n, e))?;
        Ok(self.proj.forward(&out)?)
    }
}

/// The most memory one chunk of attention scores may take (f32), bytes.
const SCORE_BUDGET_BYTES: usize = 256 << 20;

/// Non-causal softmax attention of `(.., len, hd)` queries, keys and values. The scores of a
/// full-attention block grow with the square of the image's patch count; past `budget` bytes
/// the query rows go through in chunks (softmax is per row, so the result is the same), so a
/// large frame cannot exhaust memory.
fn attention_in_chunks(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    dtype: DType,
    budget: usize,
) -> Result<Tensor> {
    let dims = q.dims();
    let len = dims[dims.len() - 2];
    let keys = k.dims()[k.dims().len() - 2];
    let others: usize = dims[..dims.len() - 2].iter().product();
    let row_bytes = others * keys * std::mem::size_of::<f32>();
    let rows = (budget / row_bytes.max(1)).clamp(1, len.max(1));
    let kt = k.t()?;
    let mut chunks = Vec::new();
    for first in (0..len).step_by(rows) {
        let q = q.narrow(q.rank() - 2, first, rows.min(len - first))?;
        // transformers computes the vision softmax in f32.
        let probs = match products::attention_probs(&q, &kt, scale, None)? {
            Some(probs) => probs,
            None => {
                candle_nn::ops::softmax_last_dim(&(q.matmul(&kt)? * scale)?.to_dtype(DType::F32)?)?
                    .to_dtype(dtype)?
            }
        };
        chunks.push(products::matmul(&probs, v)?);
    }
    Ok(Tensor::cat(&chunks, q.rank() - 2)?)
}

/// Groups consecutive non-empty segments of equal length: `(first patch, segments, length)`.
fn equal_length_runs(cu_seqlens: &[usize]) -> Vec<(usize, usize, usize)> {
    let mut runs: Vec<(usize, usize, usize)> = Vec::new();
    for pair in cu_seqlens.windows(2) {
        let (start, len) = (pair[0], pair[1] - pair[0]);
        if len == 0 {
            continue;
        }
        match runs.last_mut() {
            Some((_, count, run_len)) if *run_len == len => *count += 1,
            _ => runs.push((start, 1, len)),
        }
    }
    runs
}

struct Block {
    norm1: Norm,
    norm2: Norm,
    attn: Attention,
    mlp: Mlp,
}

impl Block {
    fn new(cfg: &VisionConfig, family: Family, w: &Weights, i: usize) -> Result<Self> {
        let p = format!("blocks.{i}");
        Ok(Self {
            norm1: Norm::new(family, w, &format!("{p}.norm1"), cfg.width)?,
            norm2: Norm::new(family, w, &format!("{p}.norm2"), cfg.width)?,
            attn: Attention::new(cfg, w, &format!("{p}.attn"))?,
            mlp: Mlp::new(cfg, family, w, &format!("{p}.mlp"))?,
        })
    }

    fn forward(&self, xs: &Tensor, rope: &VisionRope, cu_seqlens: &[usize]) -> Result<Tensor> {
        let xs = (xs
            + self
                .attn
                .forward(&self.norm1.forward(xs)?, rope, cu_seqlens)?)?;
        Ok((&xs + self.mlp.forward(&self.norm2.forward(&xs)?)?)?)
    }
}

/// `ln_q`, then 4 patches of a merge unit concatenated, then Linear, erf GELU, Linear.
struct PatchMerger {
    ln_q: Norm,
    fc1: Linear,
    fc2: Linear,
    unit_dim: usize,
}

impl PatchMerger {
    fn new(cfg: &VisionConfig, family: Family, w: &Weights) -> Result<Self> {
        let unit_dim = cfg.width * cfg.spatial_merge_size * cfg.spatial_merge_size;
        Ok(Self {
            ln_q: Norm::new(family, w, "merger.ln_q", cfg.width)?,
            fc1: linear(w, "merger.mlp.0", unit_dim, unit_dim, true)?,
            fc2: linear(w, "merger.mlp.2", unit_dim, cfg.out_hidden_size, true)?,
            unit_dim,
        })
    }

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let xs = self.ln_q.forward(xs)?;
        let units = xs.dims2()?.0 * xs.dims2()?.1 / self.unit_dim;
        let xs = xs.reshape((units, self.unit_dim))?;
        // transformers' nn.GELU() is the exact erf form, not the tanh approximation.
        Ok(self.fc2.forward(&self.fc1.forward(&xs)?.gelu_erf()?)?)
    }
}

/// cos/sin of the 2-D rotary embedding, one row per patch, half head dim wide.
struct VisionRope {
    cos: Tensor,
    sin: Tensor,
}

impl VisionRope {
    /// Rows follow the patch order: (row, col) of each patch in its image's grid.
    fn new(grids: &[[usize; 3]], head_dim: usize, merge: usize, device: &Device) -> Result<Self> {
        let quarter = head_dim / 4;
        let inv_freq: Vec<f32> = (0..quarter)
            .map(|j| 1.0 / VISION_ROPE_THETA.powf((2 * j) as f32 / (head_dim / 2) as f32))
            .collect();
        let mut freqs = Vec::new();
        for &[t, h, w] in grids {
            for _ in 0..t {
                for (row, col) in block_major_positions(h, w, merge) {
                    freqs.extend(inv_freq.iter().map(|f| row as f32 * f));
                    freqs.extend(inv_freq.iter().map(|f| col as f32 * f));
                }
            }
        }
        let rows = freqs.len() / (2 * quarter);
        let freqs = Tensor::from_vec(freqs, (rows, 2 * quarter), device)?;
        Ok(Self {
            cos: freqs.cos()?,
            sin: freqs.sin()?,
        })
    }

    /// Reorders rows by merge unit, as the patches are.
    fn permute_units(&self, unit_order: &Tensor, unit: usize) -> Result<Self> {
        let permute = |t: &Tensor| -> Result<Tensor> {
            let (n, d) = t.dims2()?;
            Ok(t.reshape((n / unit, unit * d))?
                .index_select(unit_order, 0)?
                .reshape((n, d))?)
        };
        Ok(Self {
            cos: permute(&self.cos)?,
            sin: permute(&self.sin)?,
        })
    }

    /// rotate_half rotary on `(1, heads, N, hd)`, in f32.
    fn apply(&self, xs: &Tensor) -> Result<Tensor> {
        Ok(candle_nn::rotary_emb::rope(
            &xs.to_dtype(DType::F32)?,
            &self.cos,
            &self.sin,
        )?)
    }
}

/// (row, col) of each patch of an `h×w` grid in merge-block-major order.
fn block_major_positions(h: usize, w: usize, merge: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..h / merge).flat_map(move |bh| {
        (0..w / merge).flat_map(move |bw| {
            (0..merge)
                .flat_map(move |ih| (0..merge).map(move |iw| (bh * merge + ih, bw * merge + iw)))
        })
    })
}

/// Qwen2.5-VL window order: merge units listed window by window (row-major windows of
/// `side×side` units, clipped at the edges), and the patch boundaries of the windows.
pub fn window_index(grids: &[[usize; 3]], merge: usize, side: usize) -> (Vec<usize>, Vec<usize>) {
    let unit = merge * merge;
    let mut order = Vec::new();
    let mut cu = vec![0usize];
    let mut base = 0;
    for &[t, h, w] in grids {
        let (lh, lw) = (h / merge, w / merge);
        for ti in 0..t {
            for wr in (0..lh).step_by(side) {
                for wc in (0..lw).step_by(side) {
                    for r in wr..(wr + side).min(lh) {
                        for c in wc..(wc + side).min(lw) {
                            order.push(base + ti * lh * lw + r * lw + c);
                        }
                    }
                    let len = ((wr + side).min(lh) - wr) * ((wc + side).min(lw) - wc);
                    cu.push(cu.last().unwrap() + len * unit);
                }
            }
        }
        base += t * lh * lw;
    }
    (order, cu)
}

/// One segment per (image, frame): full attention inside an image.
pub fn full_cu_seqlens(grids: &[[usize; 3]]) -> Vec<usize> {
    let mut cu = vec![0usize];
    for &[t, h, w] in grids {
        for _ in 0..t {
            cu.push(cu.last().unwrap() + h * w);
        }
    }
    cu
}

pub struct VisionTower {
    cfg: VisionConfig,
    family: Family,
    patch_embed: Tensor, // (E, C*T*P*P), transposed for the matmul
    blocks: Vec<Block>,
    merger: PatchMerger,
    device: Device,
    dtype: DType,
}

impl VisionTower {
    pub fn new(cfg: &VisionConfig, family: Family, w: &Weights) -> Result<Self> {
        let (c, t, p) = (cfg.in_channels, cfg.temporal_patch_size, cfg.patch_size);
        // Conv3d with stride == kernel over a flattened patch is a plain matmul.
        let conv = w.visual("patch_embed.proj.weight", (cfg.width, c, t, p, p))?;
        let patch_embed = conv
            .reshape((cfg.width, c * t * p * p))?
            .t()?
            .contiguous()?;
        let blocks = (0..cfg.depth)
            .map(|i| Block::new(cfg, family, w, i))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            family,
            patch_embed,
            blocks,
            merger: PatchMerger::new(cfg, family, w)?,
            device: w.device().clone(),
            dtype: w.dtype(),
        })
    }

    /// Width of one flattened patch row of `pixel_values`.
    pub fn patch_dim(&self) -> usize {
        let c = &self.cfg;
        c.in_channels * c.temporal_patch_size * c.patch_size * c.patch_size
    }

    /// `pixel_values` (N, C*T*P*P) of the concatenated images → (N/4, text hidden) embeddings,
    /// in patch order.
    pub fn forward(&self, pixel_values: &Tensor, grids: &[[usize; 3]]) -> Result<Tensor> {
        self.forward_while(pixel_values, grids, StillWanted::always())?
            .context("the vision tower stopped though always wanted")
    }

    /// [`Self::forward`], asking `go_on` before every block: `None` when it said no row of the
    /// batch is wanted any more (see [`super::cancel`] for why per block).
    pub fn forward_while(
        &self,
        pixel_values: &Tensor,
        grids: &[[usize; 3]],
        go_on: StillWanted,
    ) -> Result<Option<Tensor>> {
        let (n, dim) = pixel_values
            .dims2()
            .context("pixel_values must be a matrix")?;
        let merge = self.cfg.spatial_merge_size;
        let unit = merge * merge;
        let expected: usize = grids.iter().map(|[t, h, w]| t * h * w).sum();
        if dim != self.patch_dim() || n != expected {
            bail!(
                "pixel_values has shape ({n}, {dim}); the grids {grids:?} need ({expected}, {})",
                self.patch_dim()
            );
        }
        if let Some(g) = grids
            .iter()
            .find(|[_, h, w]| h % merge != 0 || w % merge != 0)
        {
            bail!("image grid {g:?} is not a multiple of the merge size {merge}");
        }
        let xs = pixel_values.to_dtype(self.dtype)?.to_device(&self.device)?;
        let mut xs = products::matmul(&xs, &self.patch_embed)?;
        let rope = VisionRope::new(grids, self.cfg.head_dim(), merge, &self.device)?;
        let full = full_cu_seqlens(grids);
        let embeds = match self.family {
            Family::Qwen2Vl => {
                for block in &self.blocks {
                    if !go_on.any() {
                        return Ok(None);
                    }
                    xs = block.forward(&xs, &rope, &full)?;
                }
                self.merger.forward(&xs)?
            }
            Family::Qwen25Vl => {
                let (order, windows) = window_index(grids, merge, self.cfg.merged_window_side());
                let order_t = Tensor::from_vec(
                    order.iter().map(|&i| i as u32).collect(),
                    order.len(),
                    &self.device,
                )?;
                let rope = rope.permute_units(&order_t, unit)?;
                let e = self.cfg.width;
                xs = xs
                    .reshape((n / unit, unit * e))?
                    .index_select(&order_t, 0)?
                    .reshape((n, e))?;
                for (i, block) in self.blocks.iter().enumerate() {
                    if !go_on.any() {
                        return Ok(None);
                    }
                    let cu = if self.cfg.fullatt_block_indexes.contains(&i) {
                        &full
                    } else {
                        &windows
                    };
                    xs = block.forward(&xs, &rope, cu)?;
                }
                let merged = self.merger.forward(&xs)?;
                let mut inverse = vec![0u32; order.len()];
                for (pos, &unit_idx) in order.iter().enumerate() {
                    inverse[unit_idx] = pos as u32;
                }
                let inverse = Tensor::from_vec(inverse, order.len(), &self.device)?;
                merged.index_select(&inverse, 0)?
            }
        };
        Ok(Some(embeds))
    }

    /// LLM tokens an image of this grid becomes.
    pub fn tokens_for(&self, grid: [usize; 3]) -> usize {
        let m = self.cfg.spatial_merge_size;
        grid[0] * grid[1] * grid[2] / (m * m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn attention_in_query_chunks_equals_attention_at_once() {
        let dev = Device::Cpu;
        let (heads, segs, len, hd) = (2, 3, 7, 4);
        let t = |seed: f32| {
            let n = heads * segs * len * hd;
            let data: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37 + seed).sin()).collect();
            Tensor::from_vec(data, (heads, segs, len, hd), &dev).unwrap()
        };
        let (q, k, v) = (t(0.1), t(1.3), t(2.7));
        let whole = attention_in_chunks(&q, &k, &v, 0.5, DType::F32, usize::MAX).unwrap();
        // A budget of one score row per chunk, and one that leaves a short last chunk.
        let row = heads * segs * len * 4;
        for budget in [row, 3 * row] {
            let chunked = attention_in_chunks(&q, &k, &v, 0.5, DType::F32, budget).unwrap();
            let diff = (&whole - &chunked)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap();
            assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
        }
        assert_eq!(whole.dims(), &[heads, segs, len, hd]);
    }

    #[test]
    fn window_index_matches_transformers_example() {
        // grid (1, 6, 10), window_size 56 → 2×2 merged units per window, 3×5 units.
        let (order, cu) = window_index(&[[1, 6, 10]], 2, 2);
        assert_eq!(
            order,
            vec![0, 1, 5, 6, 2, 3, 7, 8, 4, 9, 10, 11, 12, 13, 14]
        );
        assert_eq!(cu, vec![0, 16, 32, 40, 48, 56, 60]);
    }

    #[test]
    fn runs_group_equal_windows() {
        assert_eq!(
            equal_length_runs(&[0, 16, 32, 40, 48, 48, 56, 60]),
            vec![(0, 2, 16), (32, 3, 8), (56, 1, 4)]
        );
    }

    #[test]
    fn block_major_order() {
        let pos: Vec<_> = block_major_positions(2, 4, 2).collect();
        assert_eq!(
            pos,
            vec![
                (0, 0),
                (0, 1),
                (1, 0),
                (1, 1),
                (0, 2),
                (0, 3),
                (1, 2),
                (1, 3)
            ]
        );
    }
}
