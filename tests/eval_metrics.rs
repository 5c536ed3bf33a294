//! The text metrics equal LLaMA-Factory's (nltk BLEU-4 over characters, rouge_chinese over
//! jieba tokens) on the pairs of `tests/fixtures/eval/metric_pairs.json`, written by
//! `tools/eval/make_metric_fixture.py` with the Python originals.

use lkalert::eval::metrics::TextScorer;
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    pairs: Vec<Pair>,
    mean: Scores,
}

#[derive(Deserialize)]
struct Pair {
    kind: String,
    hypothesis: String,
    reference: String,
    hypothesis_tokens: Vec<String>,
    reference_tokens: Vec<String>,
    #[serde(flatten)]
    scores: Scores,
}

#[derive(Deserialize, Debug, Clone, Copy)]
struct Scores {
    #[serde(rename = "bleu-4")]
    bleu_4: f64,
    #[serde(rename = "rouge-1")]
    rouge_1: f64,
    #[serde(rename = "rouge-2")]
    rouge_2: f64,
    #[serde(rename = "rouge-l")]
    rouge_l: f64,
}

const TOLERANCE: f64 = 0.01;

fn fixture() -> Fixture {
    let text = std::fs::read_to_string("tests/fixtures/eval/metric_pairs.json").unwrap();
    serde_json::from_str(&text).unwrap()
}

#[test]
fn jieba_tokens_match_python_jieba() {
    let scorer = TextScorer::new();
    for pair in fixture().pairs {
        assert_eq!(
            scorer.tokens(&pair.hypothesis),
            pair.hypothesis_tokens,
            "{}",
            pair.kind
        );
        assert_eq!(
            scorer.tokens(&pair.reference),
            pair.reference_tokens,
            "{}",
            pair.kind
        );
    }
}

#[test]
fn scores_match_llamafactory_on_every_pair_and_on_average() {
    let fixture = fixture();
    assert!(fixture.pairs.len() >= 50);
    let scorer = TextScorer::new();
    let mut sums = [0.0f64; 4];
    let mut failures = Vec::new();
    let mut max_diff = 0.0f64;
    for pair in &fixture.pairs {
        let got = scorer.score(&pair.hypothesis, &pair.reference);
        let want = pair.scores;
        let rows = [
            ("bleu-4", got.bleu_4, want.bleu_4),
            ("rouge-1", got.rouge_1, want.rouge_1),
            ("rouge-2", got.rouge_2, want.rouge_2),
            ("rouge-l", got.rouge_l, want.rouge_l),
        ];
        for (i, (name, g, w)) in rows.into_iter().enumerate() {
            sums[i] += g;
            max_diff = max_diff.max((g - w).abs());
            if (g - w).abs() > TOLERANCE {
                failures.push(format!(
                    "{} ({:?} vs {:?}): {name} {g} != {w}",
                    pair.kind, pair.hypothesis, pair.reference
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    eprintln!(
        "{} pairs, largest difference {max_diff:.2e}",
        fixture.pairs.len()
    );
    let n = fixture.pairs.len() as f64;
    let m = fixture.mean;
    for (got, want) in sums
        .iter()
        .map(|s| s / n)
        .zip([m.bleu_4, m.rouge_1, m.rouge_2, m.rouge_l])
    {
        assert!((got - want).abs() <= TOLERANCE, "mean {got} != {want}");
    }
}

#[test]
fn fixture_covers_the_required_kinds() {
    let kinds: Vec<String> = fixture().pairs.into_iter().map(|p| p.kind).collect();
    for needed in [
        "different reasons",
        "identical",
        "truncated hypothesis",
        "reordered words",
        "short answers",
        "empty hypothesis",
        "empty reference",
        "both empty",
        "punctuation",
        "Chinese",
        "numbers",
    ] {
        assert!(kinds.iter().any(|k| k == needed), "no `{needed}` pair");
    }
}
