//! Sentence BLEU-4 over characters, as nltk's `sentence_bleu([list(reference)], list(hypothesis),
//! smoothing_function=SmoothingFunction().method3)` computes it (the default weights
//! 0.25 × 4, one reference).
//!
//! The parts, each as nltk defines it:
//! - modified precision of order n: hypothesis n-gram counts clipped by the reference's, over
//!   the number of hypothesis n-grams (at least 1, so a hypothesis shorter than n gives 0/1);
//! - no unigram match at all gives 0 before any smoothing;
//! - method 3 (NIST geometric smoothing): the k-th order with no match (k = 1, 2, …) counts
//!   as `1 / (2^k · denominator)`;
//! - brevity penalty 1 when the hypothesis is longer than the reference, 0 when it is empty,
//!   else `exp(1 - r / h)`.

use std::collections::HashMap;

const MAX_ORDER: usize = 4;

/// BLEU-4 of `hypothesis` against `reference`, characters as tokens, in 0 to 1.
pub fn sentence_bleu_chars(hypothesis: &str, reference: &str) -> f64 {
    let hyp: Vec<char> = hypothesis.chars().collect();
    let reference: Vec<char> = reference.chars().collect();
    sentence_bleu(&hyp, &reference)
}

/// BLEU-4 of one tokenised hypothesis against one tokenised reference, in 0 to 1.
pub fn sentence_bleu<T: Eq + std::hash::Hash>(hyp: &[T], reference: &[T]) -> f64 {
    let precisions: Vec<(usize, usize)> = (1..=MAX_ORDER)
        .map(|n| modified_precision(hyp, reference, n))
        .collect();
    if precisions[0].0 == 0 {
        return 0.0;
    }
    let mut zero_orders_seen = 0;
    let log_sum: f64 = precisions
        .iter()
        .map(|&(matches, total)| {
            let p = if matches == 0 {
                zero_orders_seen += 1;
                1.0 / (2f64.powi(zero_orders_seen) * total as f64)
            } else {
                matches as f64 / total as f64
            };
            p.ln() / MAX_ORDER as f64
        })
        .sum();
    brevity_penalty(reference.len(), hyp.len()) * log_sum.exp()
}

/// (clipped matches, hypothesis n-gram count at least 1) for order `n`.
fn modified_precision<T: Eq + std::hash::Hash>(
    hyp: &[T],
    reference: &[T],
    n: usize,
) -> (usize, usize) {
    let hyp_counts = ngram_counts(hyp, n);
    let ref_counts = ngram_counts(reference, n);
    let matches = hyp_counts
        .iter()
        .map(|(gram, &count)| count.min(ref_counts.get(gram).copied().unwrap_or(0)))
        .sum();
    let total = hyp_counts.values().sum::<usize>().max(1);
    (matches, total)
}

fn ngram_counts<T: Eq + std::hash::Hash>(tokens: &[T], n: usize) -> HashMap<&[T], usize> {
    let mut counts = HashMap::new();
    if tokens.len() >= n {
        for gram in tokens.windows(n) {
            *counts.entry(gram).or_insert(0) += 1;
        }
    }
    counts
}

fn brevity_penalty(reference_len: usize, hyp_len: usize) -> f64 {
    if hyp_len > reference_len {
        1.0
    } else if hyp_len == 0 {
        0.0
    } else {
        (1.0 - reference_len as f64 / hyp_len as f64).exp()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_text_scores_one_and_empty_sides_score_zero() {
        assert!((sentence_bleu_chars("lane lines", "lane lines") - 1.0).abs() < 1e-12);
        assert_eq!(sentence_bleu_chars("", "lane"), 0.0);
        assert_eq!(sentence_bleu_chars("lane", ""), 0.0);
        assert_eq!(sentence_bleu_chars("xyz", "abc"), 0.0);
    }

    #[test]
    fn short_hypothesis_uses_geometric_smoothing() {
        // "ab" vs "ab": p1 = 2/2, p2 = 1/1, p3 = 1/(2·1), p4 = 1/(4·1), brevity penalty 1.
        let expected = (0.25 * (0.5f64.ln() + 0.25f64.ln())).exp();
        assert!((sentence_bleu_chars("ab", "ab") - expected).abs() < 1e-12);
    }
}
