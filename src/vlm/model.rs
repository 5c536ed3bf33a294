//! The whole Qwen2-VL / Qwen2.5-VL model: vision tower + decoder, with image embeddings
//! scattered into the image-token slots and batched (left-padded) prompts.

use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};

use super::cancel::StillWanted;
use super::config::VlmConfig;
use super::lora::LoraAdapter;
use super::mapped::MappedWeights;
use super::rope_index::{rope_positions, RopePositions};
use super::text::{BatchPositions, KvCache, TextModel};
use super::vision::VisionTower;
use super::weights::Weights;

/// One prompt, tokenised, with its images already preprocessed.
#[derive(Debug, Clone)]
pub struct PromptInput {
    pub input_ids: Vec<u32>,
    /// `(N, C*T*P*P)` rows of all the prompt's images, concatenated in order.
    pub pixel_values: Vec<f32>,
    /// `[t, h, w]` patch grid of each image, in prompt order.
    pub grids: Vec<[usize; 3]>,
}

pub struct Qwen2Vl {
    pub config: VlmConfig,
    vision: VisionTower,
    text: TextModel,
    device: Device,
    dtype: DType,
    /// Matrices multiplied where they lie in the checkpoint's mapping ([`super::mapped`]).
    mapped: MappedWeights,
}

/// A batch after prefill: the cache, each row's next position and the last-position logits.
pub struct Prefilled {
    pub cache: KvCache,
    pub next_positions: Vec<i64>,
    /// `(B, vocab)` f32 logits at each row's last prompt token.
    pub logits: Tensor,
    pub vision_time: std::time::Duration,
}

impl Qwen2Vl {
    /// Loads `dir` (config.json + safetensors), merging `lora` into the decoder.
    pub fn load(
        dir: &Path,
        lora: Option<LoraAdapter>,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let config = VlmConfig::from_dir(dir)?;
        let weights = Weights::open(dir, dtype, device, lora)?;
        weights.check_lora_used()?;
        let vision = VisionTower::new(&config.vision, config.family, &weights)
            .with_context(|| format!("loading the vision tower from {}", dir.display()))?;
        let text = TextModel::new(&config.text, &weights)
            .with_context(|| format!("loading the decoder from {}", dir.display()))?;
        Ok(Self {
            config,
            vision,
            text,
            device: device.clone(),
            dtype,
            mapped: weights.into_mapped(),
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The weight matrices the loader handed out in the checkpoint's mapping rather than
    /// copied, to copy into memory when there is time (see [`super::mapped`]; a decoder layer
    /// packed for MKL keeps only its packed copy and is not among them).
    pub fn mapped_weights(&self) -> &MappedWeights {
        &self.mapped
    }

    pub fn max_context(&self) -> usize {
        self.config.text.max_position_embeddings
    }

    /// LLM tokens an image with this patch grid becomes.
    pub fn tokens_per_image(&self, grid: [usize; 3]) -> usize {
        self.vision.tokens_for(grid)
    }

    /// Image embeddings `(tokens, hidden)` for the concatenated images of `grids`.
    pub fn image_embeddings(&self, pixel_values: &[f32], grids: &[[usize; 3]]) -> Result<Tensor> {
        self.image_embeddings_while(pixel_values, grids, StillWanted::always())?
            .context("the vision tower stopped though always wanted")
    }

    fn image_embeddings_while(
        &self,
        pixel_values: &[f32],
        grids: &[[usize; 3]],
        go_on: StillWanted,
    ) -> Result<Option<Tensor>> {
        let dim = self.vision.patch_dim();
        if !pixel_values.len().is_multiple_of(dim) {
            bail!(
                "pixel_values has {} values, not a multiple of the patch size {dim}",
                pixel_values.len()
            );
        }
        let pv = Tensor::from_slice(pixel_values, (pixel_values.len() / dim, dim), &self.device)?;
        self.vision.forward_while(&pv, grids, go_on)
    }

    /// transformers' `get_rope_index` for one prompt.
    pub fn positions(&self, prompt: &PromptInput) -> Result<RopePositions> {
        rope_positions(
            &prompt.input_ids,
            self.config.image_token_id,
            &prompt.grids,
            self.config.vision.spatial_merge_size,
        )
    }

    /// Runs the vision tower and the decoder over all prompts at once (left-padded), with a
    /// cache that has room for `new_tokens` more per row.
    pub fn prefill(&self, prompts: &[PromptInput], new_tokens: usize) -> Result<Prefilled> {
        self.prefill_while(prompts, new_tokens, StillWanted::always())?
            .context("the prefill stopped though always wanted")
    }

    /// [`Self::prefill`], asking `go_on` before every layer of the vision tower and of the
    /// decoder: `None` when no row of the batch was wanted any more.
    pub fn prefill_while(
        &self,
        prompts: &[PromptInput],
        new_tokens: usize,
        go_on: StillWanted,
    ) -> Result<Option<Prefilled>> {
        if prompts.is_empty() {
            bail!("no prompts to run");
        }
        let positions = prompts
            .iter()
            .enumerate()
            .map(|(i, p)| self.positions(p).with_context(|| format!("prompt {i}")))
            .collect::<Result<Vec<_>>>()?;
        for (i, p) in prompts.iter().enumerate() {
            if p.input_ids.is_empty() {
                bail!("prompt {i} has no tokens");
            }
            if p.input_ids.len() > self.max_context() {
                bail!(
                    "prompt {i} has {} tokens, longer than the model's context of {}",
                    p.input_ids.len(),
                    self.max_context()
                );
            }
            if let Some(bad) = p
                .input_ids
                .iter()
                .find(|&&t| t as usize >= self.config.text.vocab_size)
            {
                bail!(
                    "prompt {i} has token id {bad}, outside the vocabulary of {}",
                    self.config.text.vocab_size
                );
            }
        }
        let started = std::time::Instant::now();
        let image_embeds = match self.batch_image_embeddings(prompts, go_on)? {
            Some(embeds) => embeds,
            None => return Ok(None),
        };
        // A GPU runs the kernels after they are queued: wait for them, so the vision time is
        // the vision encoder's and not the time to queue it (a no-op on the CPU).
        self.device.synchronize()?;
        let vision_time = started.elapsed();

        let batch = prompts.len();
        let width = prompts.iter().map(|p| p.input_ids.len()).max().unwrap_or(0);
        let mut ids = Vec::with_capacity(batch * width);
        let mut valid = Vec::with_capacity(batch);
        let mut batch_positions: BatchPositions = Vec::with_capacity(batch);
        // Row-major flat slots of (B, width): image-token slots take the next image row.
        let mut gather = Vec::with_capacity(batch * width);
        let mut next_image = 0u32;
        for (p, pos) in prompts.iter().zip(&positions) {
            let pad = width - p.input_ids.len();
            let mut row_valid = vec![false; pad];
            row_valid.resize(width, true);
            valid.push(row_valid);
            let mut row_pos: [Vec<i64>; 3] = Default::default();
            for (axis, out) in row_pos.iter_mut().enumerate() {
                out.resize(pad, 0);
                out.extend_from_slice(&pos.axes[axis]);
            }
            batch_positions.push(row_pos);
            for slot in 0..width {
                let flat = ids.len() as u32;
                let id = if slot < pad {
                    0
                } else {
                    p.input_ids[slot - pad]
                };
                if slot >= pad && id == self.config.image_token_id {
                    gather.push((batch * width) as u32 + next_image);
                    next_image += 1;
                } else {
                    gather.push(flat);
                }
                ids.push(id);
            }
        }
        let ids = Tensor::from_vec(ids, (batch, width), &self.device)?;
        let token_embeds = self
            .text
            .embed(&ids)?
            .reshape((batch * width, self.config.text.hidden_size))?;
        let embeds = match image_embeds {
            Some(img) => {
                if img.dim(0)? != next_image as usize {
                    bail!(
                        "{} image embeddings for {} image tokens",
                        img.dim(0)?,
                        next_image
                    );
                }
                let table = Tensor::cat(&[&token_embeds, &img.to_dtype(token_embeds.dtype())?], 0)?;
                let gather = Tensor::from_vec(gather, batch * width, &self.device)?;
                table.index_select(&gather, 0)?
            }
            None => token_embeds,
        };
        let embeds = embeds.reshape((batch, width, self.config.text.hidden_size))?;
        let mut cache = KvCache::new(self.text.num_layers(), batch, width + new_tokens);
        let Some(hidden) =
            self.text
                .forward_while(&embeds, &batch_positions, &valid, &mut cache, go_on)?
        else {
            return Ok(None);
        };
        let last = hidden.narrow(1, width - 1, 1)?.squeeze(1)?;
        let logits = self.text.logits(&last)?;
        Ok(Some(Prefilled {
            cache,
            next_positions: positions.iter().map(|p| p.next).collect(),
            logits,
            vision_time,
        }))
    }

    /// One decoding step: `tokens[b]` at position `positions[b]`; returns `(B, vocab)` logits.
    pub fn decode_step(
        &self,
        tokens: &[u32],
        positions: &[i64],
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        let batch = tokens.len();
        let ids = Tensor::from_slice(tokens, (batch, 1), &self.device)?;
        let embeds = self.text.embed(&ids)?;
        let pos: BatchPositions = positions
            .iter()
            .map(|&p| [vec![p], vec![p], vec![p]])
            .collect();
        let valid = vec![vec![true]; batch];
        let hidden = self.text.forward(&embeds, &pos, &valid, cache)?;
        self.text.logits(&hidden.squeeze(1)?)
    }

    /// The batch's image embeddings: `Some(None)` when it has no image, `None` when `go_on`
    /// stopped the vision tower.
    fn batch_image_embeddings(
        &self,
        prompts: &[PromptInput],
        go_on: StillWanted,
    ) -> Result<Option<Option<Tensor>>> {
        let grids: Vec<[usize; 3]> = prompts
            .iter()
            .flat_map(|p| p.grids.iter().copied())
            .collect();
        if grids.is_empty() {
            return Ok(Some(None));
        }
        let pixels: Vec<f32> = prompts
            .iter()
            .flat_map(|p| p.pixel_values.iter().copied())
            .collect();
        Ok(self
            .image_embeddings_while(&pixels, &grids, go_on)?
            .map(Some))
    }
}
