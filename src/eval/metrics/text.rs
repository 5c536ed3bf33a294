//! The text metrics of one answer, exactly as LLaMA-Factory's `ComputeSimilarity` reports
//! `predict_bleu-4` and `predict_rouge-*`:
//! - BLEU-4 over characters (see [`super::bleu`]);
//! - ROUGE-1/2/L F over jieba tokens (`jieba.cut`, accurate mode with the HMM for unknown
//!   words, the default dictionary), joined by spaces for rouge_chinese (see [`super::rouge`]);
//! - all three ROUGE scores are 0 when either side has no non-space token;
//! - each score ×100, rounded to 4 decimals, before averaging over samples.

use std::sync::LazyLock;

use jieba_rs::Jieba;
use regex::Regex;
use serde::{Deserialize, Serialize};

use super::bleu::sentence_bleu_chars;
use super::rouge::{py_is_space, rouge_scores, RougeScores};

/// One sample's text scores, ×100.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TextScores {
    #[serde(rename = "bleu-4")]
    pub bleu_4: f64,
    #[serde(rename = "rouge-1")]
    pub rouge_1: f64,
    #[serde(rename = "rouge-2")]
    pub rouge_2: f64,
    #[serde(rename = "rouge-l")]
    pub rouge_l: f64,
}

/// Holds the jieba dictionary (loading it takes a moment: make one and reuse it).
pub struct TextScorer {
    jieba: Jieba,
}

impl Default for TextScorer {
    fn default() -> Self {
        Self::new()
    }
}

impl TextScorer {
    pub fn new() -> Self {
        TextScorer {
            jieba: Jieba::new(),
        }
    }

    /// `jieba.cut(text)` with its defaults (HMM on), as jieba 0.42 cuts it.
    ///
    /// jieba-rs differs in one place: for a non-Chinese run outside the dictionary it keeps
    /// `[A-Za-z0-9]+([._-][A-Za-z0-9]+)*%?` together (`Pavement-Laneline`), where jieba's
    /// `finalseg` splits on `[a-zA-Z0-9]+(?:\.\d+)?%?` (`Pavement`, `-`, `Laneline`). Such
    /// tokens are split again the Python way.
    pub fn tokens<'a>(&self, text: &'a str) -> Vec<&'a str> {
        let mut tokens = Vec::new();
        for token in self.jieba.cut(text, true) {
            let word = token.word;
            if JOINED_RUN.is_match(word) && !self.jieba.has_word(word) {
                split_like_finalseg(word, &mut tokens);
            } else {
                tokens.push(word);
            }
        }
        tokens
    }

    /// Scores the model's text against the reference text.
    pub fn score(&self, prediction: &str, reference: &str) -> TextScores {
        let hyp = self.tokens(prediction).join(" ");
        let reference_joined = self.tokens(reference).join(" ");
        let rouge = if has_token(&hyp) && has_token(&reference_joined) {
            rouge_scores(&hyp, &reference_joined)
        } else {
            RougeScores::ZERO
        };
        TextScores {
            bleu_4: percent(sentence_bleu_chars(prediction, reference)),
            rouge_1: percent(rouge.rouge_1),
            rouge_2: percent(rouge.rouge_2),
            rouge_l: percent(rouge.rouge_l),
        }
    }
}

/// A run jieba-rs joins across `.`, `_` or `-` and jieba would not.
static JOINED_RUN: LazyLock<Regex> = LazyLock::new(|| {
    Regex::new(r"^[A-Za-z0-9]+(?:[._-][A-Za-z0-9]+)+%?$").expect("pattern compiles")
});

/// jieba's `finalseg` skip pattern.
static FINALSEG_SKIP: LazyLock<Regex> =
    LazyLock::new(|| Regex::new(r"[a-zA-Z0-9]+(?:\.[0-9]+)?%?").expect("pattern compiles"));

/// `[x for x in re.split(FINALSEG_SKIP, word) if x]`: the matches and the gaps between them.
fn split_like_finalseg<'a>(word: &'a str, out: &mut Vec<&'a str>) {
    let mut end = 0;
    for m in FINALSEG_SKIP.find_iter(word) {
        if m.start() > end {
            out.push(&word[end..m.start()]);
        }
        out.push(m.as_str());
        end = m.end();
    }
    if end < word.len() {
        out.push(&word[end..]);
    }
}

/// `len(text.split()) > 0` in Python.
fn has_token(text: &str) -> bool {
    text.chars().any(|c| !py_is_space(c))
}

/// ×100 rounded to 4 decimals, as LLaMA-Factory stores each sample's score.
fn percent(x: f64) -> f64 {
    (x * 100.0 * 1e4).round() / 1e4
}
