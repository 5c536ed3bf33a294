//! The `Vlm` facade: load a checkpoint directory (and optionally a LoRA adapter), then turn
//! "images + text" requests into answers, several requests per forward.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use image::DynamicImage;

use super::dtype::{self, DtypePlan};
use super::generate::{greedy_batch_while, DecodeTokens, StageTimings};
use super::image_processor::{ImageProcessor, PreprocessorConfig};
use super::lora::LoraAdapter;
use super::model::{PromptInput, Qwen2Vl};
use super::prompt::Prompter;

/// One user turn: the images (in order) then the text, answered greedily.
#[derive(Debug, Clone)]
pub struct Request {
    pub images: Vec<DynamicImage>,
    pub text: String,
    pub max_new_tokens: usize,
}

/// The answer to one [`Request`].
#[derive(Debug, Clone, PartialEq)]
pub struct Generation {
    /// The generated text, special tokens removed.
    pub text: String,
    /// The generated ids, including the stop token if one ended the answer.
    pub token_ids: Vec<u32>,
    /// P(Yes) / (P(Yes) + P(No)) at the first generated position.
    pub yes_probability: f64,
    /// Tokens of the rendered, image-expanded prompt.
    pub prompt_tokens: usize,
    /// `preprocess` is this request's own; `vision`, `prefill` and `generate` are those of the
    /// batch it ran in (they are shared by all its requests).
    pub timings: StageTimings,
}

/// A request's prompt (its images' tokens and its text) does not fit the model's context: the
/// request's fault, not the model's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the prompt has {tokens} tokens ({image_tokens} of them for images), longer than the model's context of {context}")]
pub struct PromptTooLong {
    pub tokens: usize,
    pub image_tokens: usize,
    pub context: usize,
}

/// The request was dropped from its batch before it finished: nobody wanted it any more.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("dropped from the batch before it finished: no longer wanted")]
pub struct Cancelled;

pub struct Vlm {
    model: Qwen2Vl,
    dtype: DtypePlan,
    processor: ImageProcessor,
    prompter: Prompter,
    tokens: DecodeTokens,
}

impl Vlm {
    /// Loads `model_dir` (config.json, safetensors, tokenizer, chat template,
    /// image processor config) and merges the PEFT adapter in `adapter_dir`, if given. `dtype`
    /// is the one asked for; [`dtype::plan`] decides what `device` computes in (logged when it
    /// differs).
    pub fn load(
        model_dir: &Path,
        adapter_dir: Option<&Path>,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        if !model_dir.is_dir() {
            bail!("model directory {} does not exist", model_dir.display());
        }
        let processor_cfg = PreprocessorConfig::from_file(model_dir)?;
        let processor = ImageProcessor::new(processor_cfg);
        let prompter = Prompter::from_dir(model_dir)?;
        let adapter = adapter_dir
            .map(|dir| {
                LoraAdapter::from_dir(dir)
                    .with_context(|| format!("loading LoRA adapter {}", dir.display()))
            })
            .transpose()?;
        let plan = dtype::plan(dtype, device);
        if let Some(reason) = plan.reason {
            tracing::warn!(
                requested = dtype::name(plan.requested),
                computes = dtype::name(plan.computes),
                "{reason}"
            );
        }
        if matches!(device, Device::Cpu) {
            match super::mkl::get() {
                Ok(mkl) => tracing::info!(
                    library = %mkl.source,
                    native_bf16 = super::mkl::bf16().is_ok(),
                    "matrix products on the CPU through MKL"
                ),
                Err(why) if std::env::var_os("LKALERT_MKL").is_some() => {
                    tracing::warn!("LKALERT_MKL is set but MKL is not used: {why}")
                }
                Err(why) => tracing::info!("matrix products on the CPU by candle: {why}"),
            }
        }
        let (packed_before, bytes_before) = super::packed::packed_so_far();
        let model = Qwen2Vl::load(model_dir, adapter, plan.computes, device)?;
        let (packed, bytes) = super::packed::packed_so_far();
        if packed > packed_before {
            tracing::info!(
                weights = packed - packed_before,
                reserved_mib = (bytes - bytes_before) >> 20,
                "bf16 weights packed once for MKL's bf16 GEMM"
            );
        }
        let special = prompter.special();
        if special.image_pad != model.config.image_token_id {
            bail!(
                "the tokenizer's <|image_pad|> is {} but config.json has image_token_id {}",
                special.image_pad,
                model.config.image_token_id
            );
        }
        let mut stop = special.eos.clone();
        if !stop.contains(&special.im_end) {
            stop.push(special.im_end);
        }
        let tokens = DecodeTokens {
            stop,
            yes: special.yes,
            no: special.no,
        };
        Ok(Self {
            model,
            dtype: plan,
            processor,
            prompter,
            tokens,
        })
    }

    /// The dtype asked for and the one computed in.
    pub fn dtype(&self) -> DtypePlan {
        self.dtype
    }

    pub fn model(&self) -> &Qwen2Vl {
        &self.model
    }

    pub fn prompter(&self) -> &Prompter {
        &self.prompter
    }

    pub fn decode_tokens(&self) -> &DecodeTokens {
        &self.tokens
    }

    /// Preprocesses the images and renders + tokenises the user turn of `request`.
    pub fn prepare(&self, request: &Request) -> Result<PromptInput> {
        let mut pixel_values = Vec::new();
        let mut grids = Vec::new();
        let mut tokens_per_image = Vec::new();
        for (i, img) in request.images.iter().enumerate() {
            let processed = self
                .processor
                .preprocess(img)
                .with_context(|| format!("preprocessing image {i}"))?;
            pixel_values.extend_from_slice(&processed.pixel_values);
            tokens_per_image.push(self.processor.num_image_tokens(processed.grid_thw));
            grids.push(processed.grid_thw);
        }
        let rendered = self
            .prompter
            .render_user_turn(request.images.len(), &request.text)?;
        let input_ids = self.prompter.encode(&rendered, &tokens_per_image)?;
        Ok(PromptInput {
            input_ids,
            pixel_values,
            grids,
        })
    }

    /// Answers one request.
    pub fn generate(&self, request: &Request) -> Result<Generation> {
        self.generate_batch(std::slice::from_ref(request))
            .pop()
            .context("no result for the request")?
    }

    /// Answers several requests in one batched forward. A request that cannot be prepared
    /// (bad image, prompt too long…) gets its own error and the others still run.
    pub fn generate_batch(&self, requests: &[Request]) -> Vec<Result<Generation>> {
        self.generate_batch_while(requests, &|_| true)
    }

    /// [`Vlm::generate_batch`], dropping request `i` (answered [`Cancelled`]) once `wanted(i)`
    /// is false: it is asked before the batch starts and before every decoding step.
    pub fn generate_batch_while(
        &self,
        requests: &[Request],
        wanted: &dyn Fn(usize) -> bool,
    ) -> Vec<Result<Generation>> {
        let mut results: Vec<Option<Result<Generation>>> = Vec::with_capacity(requests.len());
        let mut prepared = Vec::new();
        for (i, request) in requests.iter().enumerate() {
            if !wanted(i) {
                results.push(Some(Err(Cancelled.into())));
                continue;
            }
            let started = Instant::now();
            match self.prepare(request).and_then(|p| self.check_fits(p)) {
                Ok(p) => {
                    prepared.push((i, p, started.elapsed()));
                    results.push(None);
                }
                Err(e) => results.push(Some(Err(e))),
            }
        }
        if !prepared.is_empty() {
            let prompts: Vec<PromptInput> = prepared.iter().map(|(_, p, _)| p.clone()).collect();
            let budgets: Vec<usize> = prepared
                .iter()
                .map(|(i, _, _)| requests[*i].max_new_tokens)
                .collect();
            let row_wanted = |row: usize| wanted(prepared[row].0);
            match greedy_batch_while(&self.model, &prompts, &budgets, &self.tokens, &row_wanted) {
                Ok((outputs, timings)) => {
                    for ((i, prompt, preprocess), out) in prepared.iter().zip(outputs) {
                        if out.cancelled {
                            results[*i] = Some(Err(Cancelled.into()));
                            continue;
                        }
                        results[*i] = Some(self.finish(
                            prompt,
                            out.token_ids,
                            out.yes_probability,
                            timings,
                            *preprocess,
                        ));
                    }
                }
                Err(e) => {
                    let message = format!("{e:#}");
                    for (i, _, _) in &prepared {
                        results[*i] =
                            Some(Err(anyhow::anyhow!("batched generation failed: {message}")));
                    }
                }
            }
        }
        results
            .into_iter()
            .map(|r| r.unwrap_or_else(|| Err(anyhow::anyhow!("the request was not run"))))
            .collect()
    }

    fn check_fits(&self, prompt: PromptInput) -> Result<PromptInput> {
        let context = self.model.max_context();
        if prompt.input_ids.len() > context {
            let image_token = self.model.config.image_token_id;
            return Err(PromptTooLong {
                tokens: prompt.input_ids.len(),
                image_tokens: prompt
                    .input_ids
                    .iter()
                    .filter(|&&t| t == image_token)
                    .count(),
                context,
            }
            .into());
        }
        Ok(prompt)
    }

    fn finish(
        &self,
        prompt: &PromptInput,
        token_ids: Vec<u32>,
        yes_probability: f64,
        timings: StageTimings,
        preprocess: Duration,
    ) -> Result<Generation> {
        Ok(Generation {
            text: self.prompter.decode(&token_ids)?,
            token_ids,
            yes_probability,
            prompt_tokens: prompt.input_ids.len(),
            timings: StageTimings {
                preprocess,
                ..timings
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The server shares one loaded model between its worker threads.
    #[test]
    fn vlm_can_be_shared_between_threads() {
        fn shareable<T: Send + Sync>() {}
        shareable::<Vlm>();
        shareable::<Request>();
        shareable::<Generation>();
    }
}
