//! Yes/No classification counts and the paper's Accuracy, Precision, Recall and F1, with
//! "Yes" (an LKA failure is coming) as the positive class.

use serde::Serialize;

/// Counts of (reference, prediction) pairs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct ConfusionMatrix {
    pub true_positive: usize,
    pub false_positive: usize,
    pub true_negative: usize,
    pub false_negative: usize,
}

impl ConfusionMatrix {
    pub fn add(&mut self, label_yes: bool, predicted_yes: bool) {
        match (label_yes, predicted_yes) {
            (true, true) => self.true_positive += 1,
            (false, true) => self.false_positive += 1,
            (false, false) => self.true_negative += 1,
            (true, false) => self.false_negative += 1,
        }
    }

    pub fn total(&self) -> usize {
        self.true_positive + self.false_positive + self.true_negative + self.false_negative
    }

    /// The four ratios, in 0 to 1. A ratio whose denominator is 0 is 0 (scikit-learn's
    /// `zero_division=0`), so a set without positives reports recall 0, not NaN.
    pub fn metrics(&self) -> ClassMetrics {
        let ratio = |num: usize, den: usize| {
            if den == 0 {
                0.0
            } else {
                num as f64 / den as f64
            }
        };
        let precision = ratio(self.true_positive, self.true_positive + self.false_positive);
        let recall = ratio(self.true_positive, self.true_positive + self.false_negative);
        let f1 = if precision + recall == 0.0 {
            0.0
        } else {
            2.0 * precision * recall / (precision + recall)
        };
        ClassMetrics {
            accuracy: ratio(self.true_positive + self.true_negative, self.total()),
            precision,
            recall,
            f1,
        }
    }
}

/// Accuracy, Precision, Recall and F1 in 0 to 1.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ClassMetrics {
    pub accuracy: f64,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ratios_from_counts() {
        let mut m = ConfusionMatrix::default();
        // 3 TP, 1 FP, 4 TN, 2 FN.
        for (label, pred, n) in [
            (true, true, 3),
            (false, true, 1),
            (false, false, 4),
            (true, false, 2),
        ] {
            for _ in 0..n {
                m.add(label, pred);
            }
        }
        let r = m.metrics();
        assert_eq!(m.total(), 10);
        assert!((r.accuracy - 0.7).abs() < 1e-12);
        assert!((r.precision - 0.75).abs() < 1e-12);
        assert!((r.recall - 0.6).abs() < 1e-12);
        assert!((r.f1 - 2.0 * 0.75 * 0.6 / 1.35).abs() < 1e-12);
        assert_eq!(
            ConfusionMatrix::default().metrics(),
            ClassMetrics::default()
        );
    }
}
