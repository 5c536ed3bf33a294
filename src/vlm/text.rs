//! The Qwen2 text decoder with multimodal RoPE: GQA attention with q/k/v bias, SwiGLU MLP,
//! RMSNorm, a KV cache held outside the model (so one loaded model serves many threads), and
//! per-row padding masks for batched prompts.

use std::sync::Arc;

use anyhow::{bail, Result};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Embedding, RmsNorm};

use super::attention;
use super::cancel::StillWanted;
use super::config::TextConfig;
use super::linear::Linear;
use super::mapped::{MappedBf16, Matrix};
use super::products;
use super::weights::Weights;

/// The token embedding: candle's lookup, or rows read where the checkpoint's mapping holds them.
enum TokenEmbedding {
    Loaded(Embedding),
    InPlace(Arc<MappedBf16>),
}

impl TokenEmbedding {
    fn new(table: Matrix, hidden: usize) -> Self {
        match table {
            Matrix::Loaded(t) => Self::Loaded(Embedding::new(t, hidden)),
            Matrix::Mapped(m) => Self::InPlace(m),
        }
    }

    /// `(B, L, D)` embeddings of ids `(B, L)`.
    fn forward(&self, ids: &Tensor) -> Result<Tensor> {
        match self {
            Self::Loaded(e) => Ok(e.forward(ids)?),
            Self::InPlace(table) => {
                let mut shape = ids.dims().to_vec();
                let rows = table.rows(&ids.flatten_all()?.to_vec1::<u32>()?)?;
                shape.push(table.dims2()?.1);
                Ok(Tensor::from_vec(rows, shape, ids.device())?)
            }
        }
    }
}

fn linear(w: &Weights, name: &str, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear> {
    let weight = w.text_matrix(&format!("{name}.weight"), (out_dim, in_dim))?;
    let bias = if bias {
        Some(w.text(&format!("{name}.bias"), out_dim)?)
    } else {
        None
    };
    Linear::for_decoding(weight, bias)
}

/// 3-D positions of a batch: `rows[b][axis][l]` for axes t, h, w.
pub type BatchPositions = Vec<[Vec<i64>; 3]>;

/// Multimodal RoPE: the half head dimension is split by `mrope_section` into columns driven by
/// the t, h and w positions.
struct MultimodalRope {
    inv_freq: Vec<f32>,
    /// Position axis of each half-dimension column.
    column_axis: Vec<usize>,
}

impl MultimodalRope {
    fn new(cfg: &TextConfig) -> Self {
        let hd = cfg.head_dim();
        // Computed in f32 like transformers (`arange(0, hd, 2).float() / hd`, f32 pow).
        let theta = cfg.rope_theta as f32;
        let inv_freq = (0..hd / 2)
            .map(|j| 1.0 / theta.powf((2 * j) as f32 / hd as f32))
            .collect();
        let column_axis = cfg
            .mrope_section
            .iter()
            .enumerate()
            .flat_map(|(axis, &n)| std::iter::repeat_n(axis, n))
            .collect();
        Self {
            inv_freq,
            column_axis,
        }
    }

    /// cos and sin, `(B, L, hd/2)` in `dtype`.
    fn cos_sin(
        &self,
        positions: &BatchPositions,
        dtype: DType,
        device: &Device,
    ) -> Result<(Tensor, Tensor)> {
        let b = positions.len();
        let l = positions.first().map_or(0, |p| p[0].len());
        let half = self.inv_freq.len();
        let mut angles = Vec::with_capacity(b * l * half);
        for [t, h, w] in positions {
            for ((&pt, &ph), &pw) in t.iter().zip(h).zip(w) {
                let by_axis = [pt, ph, pw];
                let angle = |(&axis, f): (&usize, &f32)| by_axis[axis] as f32 * f;
                angles.extend(self.column_axis.iter().zip(&self.inv_freq).map(angle));
            }
        }
        let cos: Vec<f32> = angles.iter().map(|a| a.cos()).collect();
        let sin: Vec<f32> = angles.iter().map(|a| a.sin()).collect();
        let cos = Tensor::from_vec(cos, (b, l, half), device)?.to_dtype(dtype)?;
        let sin = Tensor::from_vec(sin, (b, l, half), device)?.to_dtype(dtype)?;
        Ok((cos, sin))
    }
}

struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    fn new(cfg: &TextConfig, w: &Weights, prefix: &str) -> Result<Self> {
        let (d, hd) = (cfg.hidden_size, cfg.head_dim());
        let (nh, nkv) = (cfg.num_attention_heads, cfg.num_key_value_heads);
        Ok(Self {
            q_proj: linear(w, &format!("{prefix}.q_proj"), d, nh * hd, true)?,
            k_proj: linear(w, &format!("{prefix}.k_proj"), d, nkv * hd, true)?,
            v_proj: linear(w, &format!("{prefix}.v_proj"), d, nkv * hd, true)?,
            o_proj: linear(w, &format!("{prefix}.o_proj"), nh * hd, d, false)?,
            num_heads: nh,
            num_kv_heads: nkv,
            head_dim: hd,
        })
    }

    // The layer's inputs, the shared masks and the layer's cache: grouping them in a struct
    // would only move the list.
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        xs: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        mask: Option<&Tensor>,
        key_valid: &[Vec<bool>],
        past: usize,
        cache: &mut LayerCache,
    ) -> Result<Tensor> {
        let (b, l, _) = xs.dims3()?;
        let split_heads = |t: Tensor, heads: usize| -> Result<Tensor> {
            Ok(t.reshape((b, l, heads, self.head_dim))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let q = split_heads(self.q_proj.forward(xs)?, self.num_heads)?;
        let k = split_heads(self.k_proj.forward(xs)?, self.num_kv_heads)?;
        let v = split_heads(self.v_proj.forward(xs)?, self.num_kv_heads)?;
        let q = candle_nn::rotary_emb::rope(&q, cos, sin)?;
        let k = candle_nn::rotary_emb::rope(&k, cos, sin)?;
        cache.append(&k, &v, past)?;
        let total = past + l;
        let scale = (self.head_dim as f64).powf(-0.5);
        let out = if l == 1 && attention::handles(q.device(), q.dtype()) {
            // Decoding: one query per head against the cache, read in place.
            attention::decode(&q, cache.keys(), cache.values(), total, key_valid, scale)?
        } else {
            self.prompt_attention(&q, cache, total, mask, scale)?
        };
        let out = out
            .transpose(1, 2)?
            .reshape((b, l, self.num_heads * self.head_dim))?;
        Ok(self.o_proj.forward(&out)?)
    }

    /// Grouped-query attention by matrix products, without repeating K/V per query head: the
    /// `n_rep` query heads sharing a KV head are stacked as extra query rows. Returns
    /// `(B, heads, L, hd)`.
    fn prompt_attention(
        &self,
        q: &Tensor,
        cache: &LayerCache,
        total: usize,
        mask: Option<&Tensor>,
        scale: f64,
    ) -> Result<Tensor> {
        let (b, _, l, hd) = q.dims4()?;
        let (nkv, n_rep) = (self.num_kv_heads, self.num_heads / self.num_kv_heads);
        let k = cache.keys().narrow(2, 0, total)?.contiguous()?;
        let v = cache.values().narrow(2, 0, total)?.contiguous()?;
        let q = q.reshape((b, nkv, n_rep * l, hd))?;
        let kt = k.t()?;
        // Score row r is query position r % l of batch row r / (nkv · n_rep · l).
        let row = |r: usize| (r / (nkv * n_rep * l)) * l + r % l;
        let row_mask = mask.map(|values| products::RowMask {
            values,
            row_of: &row,
        });
        if let Some(probs) = products::attention_probs(&q, &kt, scale, row_mask)? {
            return Ok(products::matmul(&probs, &v)?.reshape((b, self.num_heads, l, hd))?);
        }
        let scores = (q.matmul(&kt)? * scale)?.to_dtype(DType::F32)?;
        let scores = match mask {
            Some(mask) => scores
                .reshape((b, nkv, n_rep, l, total))?
                .broadcast_add(&mask.unsqueeze(2)?)?
                .reshape((b, nkv, n_rep * l, total))?,
            None => scores,
        };
        let probs = candle_nn::ops::softmax_last_dim(&scores)?.to_dtype(q.dtype())?;
        Ok(probs.matmul(&v)?.reshape((b, self.num_heads, l, hd))?)
    }
}

struct Mlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

impl Mlp {
    fn new(cfg: &TextConfig, w: &Weights, prefix: &str) -> Result<Self> {
        let (d, i) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Self {
            gate_proj: linear(w, &format!("{prefix}.gate_proj"), d, i, false)?,
            up_proj: linear(w, &format!("{prefix}.up_proj"), d, i, false)?,
            down_proj: linear(w, &format!("{prefix}.down_proj"), i, d, false)?,
        })
    }

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let gated =
            (candle_nn::ops::silu(&self.gate_proj.forward(xs)?)? * self.up_proj.forward(xs)?)?;
        Ok(self.down_proj.forward(&gated)?)
    }
}

struct DecoderLayer {
    input_layernorm: RmsNorm,
    post_attention_layernorm: RmsNorm,
    self_attn: Attention,
    mlp: Mlp,
}

impl DecoderLayer {
    fn new(cfg: &TextConfig, w: &Weights, i: usize) -> Result<Self> {
        let p = format!("layers.{i}");
        let norm = |name: &str| -> Result<RmsNorm> {
            Ok(RmsNorm::new(
                w.text(&format!("{p}.{name}.weight"), cfg.hidden_size)?,
                cfg.rms_norm_eps,
            ))
        };
        Ok(Self {
            input_layernorm: norm("input_layernorm")?,
            post_attention_layernorm: norm("post_attention_layernorm")?,
            self_attn: Attention::new(cfg, w, &format!("{p}.self_attn"))?,
            mlp: Mlp::new(cfg, w, &format!("{p}.mlp"))?,
        })
    }
}

/// One layer's keys and values, `(B, kv_heads, capacity, hd)` each, of which the first
/// `past + new` slots are filled. Allocated once for the whole generation (grown by doubling
/// if a caller outruns its reservation), so a decoding step writes one slot instead of copying
/// the cache.
pub struct LayerCache {
    kv: Option<(Tensor, Tensor)>,
    capacity: usize,
}

impl LayerCache {
    fn new(capacity: usize) -> Self {
        Self { kv: None, capacity }
    }

    /// Writes `k`, `v` `(B, kv_heads, L, hd)` at slots `past..past + L`.
    fn append(&mut self, k: &Tensor, v: &Tensor, past: usize) -> Result<()> {
        let (b, heads, l, hd) = k.dims4()?;
        let needed = past + l;
        let grow = match &self.kv {
            None => true,
            Some((ck, _)) => ck.dim(2)? < needed,
        };
        if grow {
            let capacity = match self.kv {
                None => self.capacity.max(needed),
                Some(_) => needed.max(2 * self.capacity),
            };
            let fresh = || Tensor::zeros((b, heads, capacity, hd), k.dtype(), k.device());
            let (nk, nv) = (fresh()?, fresh()?);
            if let Some((ok, ov)) = self.kv.take() {
                nk.slice_set(&ok.narrow(2, 0, past)?.contiguous()?, 2, 0)?;
                nv.slice_set(&ov.narrow(2, 0, past)?.contiguous()?, 2, 0)?;
            }
            self.kv = Some((nk, nv));
            self.capacity = capacity;
        }
        let (ck, cv) = self.kv.as_ref().expect("allocated above");
        ck.slice_set(&k.contiguous()?, 2, past)?;
        cv.slice_set(&v.contiguous()?, 2, past)?;
        Ok(())
    }

    fn keys(&self) -> &Tensor {
        &self.kv.as_ref().expect("append runs before attention").0
    }

    fn values(&self) -> &Tensor {
        &self.kv.as_ref().expect("append runs before attention").1
    }
}

/// Keys and values of every layer, plus which cached slots are real tokens (not padding).
pub struct KvCache {
    layers: Vec<LayerCache>,
    key_valid: Vec<Vec<bool>>,
}

impl KvCache {
    /// A cache for `batch` rows that will hold up to `capacity` tokens (prompt width plus
    /// generated tokens) without reallocating.
    pub fn new(num_layers: usize, batch: usize, capacity: usize) -> Self {
        Self {
            layers: (0..num_layers).map(|_| LayerCache::new(capacity)).collect(),
            key_valid: vec![Vec::new(); batch],
        }
    }

    /// Tokens already in the cache (padding included).
    pub fn len(&self) -> usize {
        self.key_valid.first().map_or(0, Vec::len)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Keeps only the batch rows `rows` (in that order), e.g. once the others have finished.
    pub fn retain_rows(&mut self, rows: &[usize]) -> Result<()> {
        for layer in &mut self.layers {
            if let Some((k, v)) = layer.kv.take() {
                let index = Tensor::from_vec(
                    rows.iter().map(|&r| r as u32).collect(),
                    rows.len(),
                    k.device(),
                )?;
                layer.kv = Some((k.index_select(&index, 0)?, v.index_select(&index, 0)?));
            }
        }
        self.key_valid = rows.iter().map(|&r| self.key_valid[r].clone()).collect();
        Ok(())
    }
}

pub struct TextModel {
    embed_tokens: TokenEmbedding,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    lm_head: Linear,
    rope: MultimodalRope,
    cfg: TextConfig,
    device: Device,
    dtype: DType,
}

impl TextModel {
    pub fn new(cfg: &TextConfig, w: &Weights) -> Result<Self> {
        let (v, d) = (cfg.vocab_size, cfg.hidden_size);
        let embed = w.text_matrix("embed_tokens.weight", (v, d))?;
        let lm_head = match (cfg.tie_word_embeddings, w.lm_head_matrix((v, d))?) {
            (false, Some(head)) => head,
            (true, _) => embed.clone(),
            (false, None) => {
                bail!("tie_word_embeddings is false but the checkpoint has no `lm_head.weight`")
            }
        };
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| DecoderLayer::new(cfg, w, i))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            embed_tokens: TokenEmbedding::new(embed, d),
            layers,
            norm: RmsNorm::new(w.text("norm.weight", d)?, cfg.rms_norm_eps),
            lm_head: Linear::for_decoding(lm_head, None)?,
            rope: MultimodalRope::new(cfg),
            cfg: cfg.clone(),
            device: w.device().clone(),
            dtype: w.dtype(),
        })
    }

    pub fn config(&self) -> &TextConfig {
        &self.cfg
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// Token embeddings `(B, L, D)` of ids `(B, L)`.
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        self.embed_tokens.forward(ids)
    }

    /// Runs `embeds (B, L, D)` after what `cache` holds; `valid[b][l]` is false at padding.
    /// Returns the final-normed hidden states `(B, L, D)`.
    pub fn forward(
        &self,
        embeds: &Tensor,
        positions: &BatchPositions,
        valid: &[Vec<bool>],
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        self.forward_while(embeds, positions, valid, cache, StillWanted::always())?
            .ok_or_else(|| anyhow::anyhow!("the decoder stopped though always wanted"))
    }

    /// [`Self::forward`], asking `go_on` before every layer: `None` when it said no row is
    /// wanted any more, and `cache` is then half-filled, to be dropped (see [`super::cancel`]
    /// for why per layer).
    pub fn forward_while(
        &self,
        embeds: &Tensor,
        positions: &BatchPositions,
        valid: &[Vec<bool>],
        cache: &mut KvCache,
        go_on: StillWanted,
    ) -> Result<Option<Tensor>> {
        let (b, l, _) = embeds.dims3()?;
        if positions.len() != b || valid.len() != b || cache.key_valid.len() != b {
            bail!(
                "batch of {b} rows got {} position rows, {} mask rows",
                positions.len(),
                valid.len()
            );
        }
        let past = cache.len();
        for (row, v) in cache.key_valid.iter_mut().zip(valid) {
            row.extend_from_slice(v);
        }
        // A decoding step on the CPU reads `key_valid` directly (`attention::decode`).
        let mask = if l == 1 && attention::handles(&self.device, self.dtype) {
            None
        } else {
            self.attention_mask(&cache.key_valid, past, l)?
        };
        let (cos, sin) = self.rope.cos_sin(positions, self.dtype, &self.device)?;
        let mut xs = embeds.clone();
        for (layer, kv) in self.layers.iter().zip(cache.layers.iter_mut()) {
            if !go_on.any() {
                return Ok(None);
            }
            let h = layer.self_attn.forward(
                &layer.input_layernorm.forward(&xs)?,
                &cos,
                &sin,
                mask.as_ref(),
                &cache.key_valid,
                past,
                kv,
            )?;
            xs = (xs + h)?;
            let h = layer
                .mlp
                .forward(&layer.post_attention_layernorm.forward(&xs)?)?;
            xs = (xs + h)?;
        }
        Ok(Some(self.norm.forward(&xs)?))
    }

    /// Logits in f32 for hidden states `(..., D)`.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        Ok(self.lm_head.forward(hidden)?.to_dtype(DType::F32)?)
    }

    /// Additive `(B, 1, L, past+L)` mask: causal, and padding keys hidden. A padding query still
    /// sees itself so that no softmax row is empty (its output is never used).
    fn attention_mask(
        &self,
        key_valid: &[Vec<bool>],
        past: usize,
        l: usize,
    ) -> Result<Option<Tensor>> {
        let total = past + l;
        let any_pad = key_valid.iter().any(|row| row.iter().any(|v| !v));
        if l == 1 && !any_pad {
            return Ok(None);
        }
        let b = key_valid.len();
        let mut mask = Vec::with_capacity(b * l * total);
        for row in key_valid {
            for qi in past..total {
                for (kj, &valid) in row.iter().enumerate() {
                    let visible = kj <= qi && (valid || kj == qi);
                    mask.push(if visible { 0f32 } else { f32::NEG_INFINITY });
                }
            }
        }
        Ok(Some(Tensor::from_vec(
            mask,
            (b, 1, l, total),
            &self.device,
        )?))
    }
}
