//! Batched greedy decoding: all prompts prefilled in one forward, then stepped together, each
//! row stopping on its own at a stop token or its `max_new_tokens`. The alert probability
//! P(Yes) / (P(Yes) + P(No)) is read at the first generated position.

use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use candle_core::{Tensor, D};

use super::cancel::StillWanted;
use super::model::{PromptInput, Qwen2Vl};

/// Token ids that end a generation, and the two answer tokens of the alert probability.
#[derive(Debug, Clone)]
pub struct DecodeTokens {
    /// eos / `<|im_end|>`: generation stops after emitting one (it is kept in the output).
    pub stop: Vec<u32>,
    pub yes: u32,
    pub no: u32,
}

/// Wall time of each stage of one batch.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimings {
    /// Image preprocessing and prompt rendering/tokenising.
    pub preprocess: Duration,
    /// The vision tower.
    pub vision: Duration,
    /// The decoder over the prompt tokens (the first forward, without the vision tower).
    pub prefill: Duration,
    /// All decoding steps after the first token.
    pub generate: Duration,
    /// Decoding steps run (the batch's longest generation minus one).
    pub decode_steps: usize,
}

/// What greedy decoding produced for one prompt.
#[derive(Debug, Clone, PartialEq)]
pub struct GreedyOutput {
    pub token_ids: Vec<u32>,
    /// P(Yes) / (P(Yes) + P(No)) at the first generated position.
    pub yes_probability: f64,
    /// f32 logits at the last prompt position (the ones the first token is chosen from).
    pub first_logits: Vec<f32>,
    /// The row was dropped before it finished because it was no longer wanted: `token_ids`
    /// is only the start of its answer.
    pub cancelled: bool,
}

/// The id with the largest logit; the first one on ties, like `torch.argmax` (and candle's
/// `argmax`, which the decoding steps use on the device).
fn argmax(logits: &[f32]) -> u32 {
    let mut best = 0;
    for (i, &v) in logits.iter().enumerate() {
        if v > logits[best] {
            best = i;
        }
    }
    best as u32
}

/// softmax(l)[yes] / (softmax(l)[yes] + softmax(l)[no]) = sigmoid(l_yes - l_no).
pub fn yes_probability(logits: &[f32], yes: u32, no: u32) -> f64 {
    let diff = logits[yes as usize] as f64 - logits[no as usize] as f64;
    1.0 / (1.0 + (-diff).exp())
}

/// Greedy decoding of `prompts` in one batch; `max_new_tokens[i]` caps row `i`.
pub fn greedy_batch(
    model: &Qwen2Vl,
    prompts: &[PromptInput],
    max_new_tokens: &[usize],
    tokens: &DecodeTokens,
) -> Result<(Vec<GreedyOutput>, StageTimings)> {
    greedy_batch_while(model, prompts, max_new_tokens, tokens, &|_| true)
}

/// [`greedy_batch`], asking `wanted(row)` before every decoding step: a row no longer wanted
/// leaves the batch (its KV cache rows are dropped, so the steps after it get cheaper) and is
/// returned `cancelled`. The rows that stay compute exactly what they would have. The vision
/// tower and the prompt forward, which compute the rows together, stop before their next layer
/// once no row is wanted: every row is then returned `cancelled`, with no tokens.
pub fn greedy_batch_while(
    model: &Qwen2Vl,
    prompts: &[PromptInput],
    max_new_tokens: &[usize],
    tokens: &DecodeTokens,
    wanted: &dyn Fn(usize) -> bool,
) -> Result<(Vec<GreedyOutput>, StageTimings)> {
    if prompts.len() != max_new_tokens.len() {
        bail!(
            "{} prompts but {} max_new_tokens",
            prompts.len(),
            max_new_tokens.len()
        );
    }
    let vocab = model.config.text.vocab_size;
    for id in [tokens.yes, tokens.no] {
        if id as usize >= vocab {
            bail!("answer token id {id} is outside the vocabulary of {vocab}");
        }
    }
    // Never run past the model's context.
    let limits: Vec<usize> = prompts
        .iter()
        .zip(max_new_tokens)
        .map(|(p, &n)| n.min(model.max_context().saturating_sub(p.input_ids.len())))
        .collect();

    let started = Instant::now();
    let go_on = StillWanted::new(prompts.len(), wanted);
    let max_new = limits.iter().copied().max().unwrap_or(0);
    let Some(prefilled) = model.prefill_while(prompts, max_new, go_on)? else {
        let outputs = prompts
            .iter()
            .map(|_| GreedyOutput {
                token_ids: Vec::new(),
                // Never read: a cancelled row has no answer.
                yes_probability: f64::NAN,
                first_logits: Vec::new(),
                cancelled: true,
            })
            .collect();
        let timings = StageTimings {
            prefill: started.elapsed(),
            ..Default::default()
        };
        return Ok((outputs, timings));
    };
    let first_logits = rows_of(&prefilled.logits)?;
    let mut timings = StageTimings {
        vision: prefilled.vision_time,
        prefill: started.elapsed().saturating_sub(prefilled.vision_time),
        ..Default::default()
    };

    let mut outputs: Vec<GreedyOutput> = first_logits
        .into_iter()
        .map(|logits| GreedyOutput {
            token_ids: Vec::new(),
            yes_probability: yes_probability(&logits, tokens.yes, tokens.no),
            first_logits: logits,
            cancelled: false,
        })
        .collect();
    let mut cache = prefilled.cache;
    let mut next_positions = prefilled.next_positions;
    // Rows still generating, in cache order, and the token each picked from its last logits.
    let mut active: Vec<usize> = (0..prompts.len()).collect();
    let mut picked: Vec<u32> = outputs.iter().map(|o| argmax(&o.first_logits)).collect();

    let decode_started = Instant::now();
    loop {
        let mut keep = Vec::new();
        let mut step_tokens = Vec::new();
        for (slot, &row) in active.iter().enumerate() {
            if outputs[row].token_ids.len() >= limits[row] {
                continue;
            }
            let token = picked[slot];
            outputs[row].token_ids.push(token);
            let finished =
                tokens.stop.contains(&token) || outputs[row].token_ids.len() >= limits[row];
            if !finished && !wanted(row) {
                outputs[row].cancelled = true;
                continue;
            }
            if !finished {
                keep.push(slot);
                step_tokens.push(token);
            }
        }
        if keep.is_empty() {
            break;
        }
        if keep.len() != active.len() {
            cache.retain_rows(&keep)?;
            active = keep.iter().map(|&slot| active[slot]).collect();
        }
        let positions: Vec<i64> = active.iter().map(|&row| next_positions[row]).collect();
        for &row in &active {
            next_positions[row] += 1;
        }
        let logits = model.decode_step(&step_tokens, &positions, &mut cache)?;
        // The choice is made where the logits are: only the ids come back to the host.
        picked = logits.argmax(D::Minus1)?.to_vec1::<u32>()?;
        timings.decode_steps += 1;
    }
    timings.generate = decode_started.elapsed();
    Ok((outputs, timings))
}

fn rows_of(logits: &Tensor) -> Result<Vec<Vec<f32>>> {
    Ok(logits.to_dtype(candle_core::DType::F32)?.to_vec2::<f32>()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn argmax_takes_first_maximum() {
        assert_eq!(argmax(&[0.0, 2.0, 2.0, -1.0]), 1);
    }

    #[test]
    fn yes_probability_is_two_way_softmax() {
        let p = yes_probability(&[1.0, 3.0, 0.5], 1, 2);
        let (a, b) = (3f64.exp(), 0.5f64.exp());
        assert!((p - a / (a + b)).abs() < 1e-12);
    }
}
