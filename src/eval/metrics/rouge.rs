//! ROUGE-1, ROUGE-2 and ROUGE-L F-scores as `rouge_chinese.Rouge().get_scores(hyp, ref)` computes
//! them on space-joined tokens.
//!
//! What rouge_chinese does, and this module repeats:
//! - each side is cut into sentences after `。！？?` (and runs of six `.` or two `…`) unless a
//!   closing quote follows; each sentence has its whitespace runs collapsed to one space, and
//!   the words are the sentences' space-separated pieces, all sentences flattened;
//! - ROUGE-N counts *distinct* n-grams (its default `exclusive=True` uses sets), n-grams run
//!   across sentence boundaries, and `f = 2·p·r / (p + r + 1e-8)`;
//! - ROUGE-L is its "summary level" variant, which in rouge_chinese is the LCS of the two
//!   flattened word sequences, with the same F formula.

use std::collections::HashSet;
use std::sync::LazyLock;

use regex::Regex;

/// F-scores in 0 to 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RougeScores {
    pub rouge_1: f64,
    pub rouge_2: f64,
    pub rouge_l: f64,
}

impl RougeScores {
    pub const ZERO: RougeScores = RougeScores {
        rouge_1: 0.0,
        rouge_2: 0.0,
        rouge_l: 0.0,
    };
}

/// Scores of a hypothesis against a reference, each the space-joined tokens of one text.
/// Both should hold a non-space character (rouge_chinese raises otherwise); an empty side
/// scores 0 here.
pub fn rouge_scores(hypothesis: &str, reference: &str) -> RougeScores {
    let hyp = words(hypothesis);
    let reference = words(reference);
    if hyp.is_empty() || reference.is_empty() {
        return RougeScores::ZERO;
    }
    RougeScores {
        rouge_1: rouge_n(&hyp, &reference, 1),
        rouge_2: rouge_n(&hyp, &reference, 2),
        rouge_l: rouge_l(&hyp, &reference),
    }
}

/// The word sequence rouge_chinese scores: sentences cut, whitespace collapsed, flattened.
/// A whitespace-only sentence contributes one empty word, as `"".split(" ")` does in Python.
fn words(text: &str) -> Vec<String> {
    let mut words = Vec::new();
    for sentence in cut_sentences(text).iter().filter(|s| !s.is_empty()) {
        let collapsed = py_split_whitespace(sentence).collect::<Vec<_>>().join(" ");
        words.extend(collapsed.split(' ').map(str::to_owned));
    }
    words
}

static SENTENCE_ENDS: LazyLock<[Regex; 4]> = LazyLock::new(|| {
    [
        r"([。！？\?])([^”’])",
        r"(\.{6})([^”’])",
        r"(…{2})([^”’])",
        r"([。！？\?][”’])([^，。！？\?])",
    ]
    .map(|p| Regex::new(p).expect("sentence-end pattern compiles"))
});

/// rouge_chinese's `cut_sent`: a newline after each sentence end, trailing space dropped,
/// split on newlines.
fn cut_sentences(text: &str) -> Vec<String> {
    let mut para = text.to_string();
    for pattern in SENTENCE_ENDS.iter() {
        para = pattern.replace_all(&para, "${1}\n${2}").into_owned();
    }
    para.trim_end_matches(py_is_space)
        .split('\n')
        .map(str::to_owned)
        .collect()
}

/// Python's `str.isspace` for one character: Unicode White_Space plus the ASCII separators
/// U+001C to U+001F, which Python also treats as whitespace.
pub(crate) fn py_is_space(c: char) -> bool {
    c.is_whitespace() || ('\u{1c}'..='\u{1f}').contains(&c)
}

/// Python's `str.split()` with no argument.
fn py_split_whitespace(text: &str) -> impl Iterator<Item = &str> {
    text.split(py_is_space).filter(|w| !w.is_empty())
}

fn rouge_n(hyp: &[String], reference: &[String], n: usize) -> f64 {
    let hyp_grams = distinct_ngrams(hyp, n);
    let ref_grams = distinct_ngrams(reference, n);
    let overlap = hyp_grams.intersection(&ref_grams).count();
    f_score(overlap, hyp_grams.len(), ref_grams.len())
}

fn distinct_ngrams(words: &[String], n: usize) -> HashSet<&[String]> {
    if words.len() < n {
        return HashSet::new();
    }
    words.windows(n).collect()
}

fn rouge_l(hyp: &[String], reference: &[String]) -> f64 {
    f_score(lcs_len(reference, hyp), hyp.len(), reference.len())
}

/// Length of the longest common subsequence, one DP row at a time.
fn lcs_len(x: &[String], y: &[String]) -> usize {
    let mut prev = vec![0usize; y.len() + 1];
    let mut row = vec![0usize; y.len() + 1];
    for xi in x {
        for (j, yj) in y.iter().enumerate() {
            row[j + 1] = if xi == yj {
                prev[j] + 1
            } else {
                prev[j + 1].max(row[j])
            };
        }
        std::mem::swap(&mut prev, &mut row);
    }
    prev[y.len()]
}

/// rouge_chinese's F: precision and recall are 0 when their denominator is 0, and the
/// harmonic mean carries its 1e-8 guard.
fn f_score(overlap: usize, hyp_count: usize, ref_count: usize) -> f64 {
    let ratio = |d: usize| {
        if d == 0 {
            0.0
        } else {
            overlap as f64 / d as f64
        }
    };
    let (p, r) = (ratio(hyp_count), ratio(ref_count));
    2.0 * ((p * r) / (p + r + 1e-8))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sentences_are_cut_after_question_marks_but_not_periods() {
        assert_eq!(cut_sentences("a ? b . c"), vec!["a ?", " b . c"]);
        assert_eq!(cut_sentences("好 。 ” x"), vec!["好 。", " ” x"]);
        assert_eq!(cut_sentences("x  \n"), vec!["x"]);
    }

    #[test]
    fn lcs_and_distinct_ngrams() {
        let w = |s: &str| s.split(' ').map(str::to_owned).collect::<Vec<_>>();
        assert_eq!(lcs_len(&w("a b c d"), &w("a c d b")), 3);
        // "the the the" has one distinct unigram, matched once.
        let s = rouge_scores("the the the", "the cat");
        let (p, r) = (1.0, 0.5);
        assert!((s.rouge_1 - 2.0 * p * r / (p + r + 1e-8)).abs() < 1e-12);
    }
}
