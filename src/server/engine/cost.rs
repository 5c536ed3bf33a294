//! How long a batch of `n` items takes: `a + b·n`, fitted to recent batches.
//!
//! Admission control and the batcher both need the model's time ahead of the work: admission
//! to refuse at once what cannot finish by its deadline, the batcher to skip work that cannot.
//! A batch has a fixed part (the vision tower and decoder passes, which batching shares) and a
//! per-item part, so the fit is linear in the batch size, by least squares over every batch
//! that ran (whatever its outcome), older batches weighing less. An observation far above the
//! current estimate (a first batch paying for warm-up, a machine stalled for a moment) is
//! capped, so one outlier cannot lock the service into refusing everything.

use std::sync::Mutex;
use std::time::Duration;

/// Weight left to the past at each new batch.
const DECAY: f64 = 0.8;
/// An observation counts as at most this many times the current estimate.
const OUTLIER_CAP: f64 = 3.0;
/// Below this spread of batch sizes the slope cannot be fitted: the cost is taken as
/// proportional to the batch size instead.
const MIN_SIZE_VARIANCE: f64 = 0.2;

#[derive(Debug, Default, Clone, Copy)]
struct Sums {
    w: f64,
    n: f64,
    t: f64,
    nn: f64,
    nt: f64,
}

#[derive(Debug, Default)]
pub struct CostModel {
    sums: Mutex<Sums>,
}

impl CostModel {
    pub fn new() -> Self {
        Self::default()
    }

    /// Folds in a batch of `n` items that took `elapsed`.
    pub fn observe(&self, n: usize, elapsed: Duration) {
        if n == 0 {
            return;
        }
        let mut s = self.sums.lock().unwrap_or_else(|e| e.into_inner());
        let n = n as f64;
        let mut t = elapsed.as_secs_f64();
        if let Some(expected) = estimate(&s, n) {
            t = t.min(OUTLIER_CAP * expected.max(1e-3));
        }
        s.w = DECAY * s.w + 1.0;
        s.n = DECAY * s.n + n;
        s.t = DECAY * s.t + t;
        s.nn = DECAY * s.nn + n * n;
        s.nt = DECAY * s.nt + n * t;
    }

    /// The expected time of a batch of `n`; `None` before any batch has run.
    pub fn batch_cost(&self, n: usize) -> Option<Duration> {
        self.batch_cost_f(n.max(1) as f64)
    }

    /// [`CostModel::batch_cost`] for a fractional (mean) batch size.
    pub fn batch_cost_f(&self, n: f64) -> Option<Duration> {
        let s = *self.sums.lock().unwrap_or_else(|e| e.into_inner());
        estimate(&s, n.max(1.0)).map(Duration::from_secs_f64)
    }

    /// The recent mean batch size (weighted like the fit); `None` before any batch has run.
    pub fn mean_batch_size(&self) -> Option<f64> {
        let s = *self.sums.lock().unwrap_or_else(|e| e.into_inner());
        (s.w > 0.0).then(|| s.n / s.w)
    }
}

fn estimate(s: &Sums, n: f64) -> Option<f64> {
    if s.w <= 0.0 {
        return None;
    }
    let (mean_n, mean_t) = (s.n / s.w, s.t / s.w);
    let var_n = s.nn / s.w - mean_n * mean_n;
    let (a, b) = if var_n >= MIN_SIZE_VARIANCE {
        let b = ((s.nt / s.w - mean_n * mean_t) / var_n).max(0.0);
        ((mean_t - b * mean_n).max(0.0), b)
    } else {
        (0.0, mean_t / mean_n)
    };
    Some((a + b * n).max(0.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn secs(d: Option<Duration>) -> f64 {
        d.unwrap().as_secs_f64()
    }

    #[test]
    fn knows_nothing_before_the_first_batch() {
        assert_eq!(CostModel::new().batch_cost(1), None);
    }

    #[test]
    fn fits_a_fixed_and_a_per_item_part() {
        let m = CostModel::new();
        for _ in 0..10 {
            for n in [1, 4, 8] {
                m.observe(n, Duration::from_secs_f64(0.5 + 0.25 * n as f64));
            }
        }
        assert!((secs(m.batch_cost(1)) - 0.75).abs() < 1e-6);
        assert!((secs(m.batch_cost(8)) - 2.5).abs() < 1e-6);
    }

    #[test]
    fn one_batch_size_gives_a_proportional_cost() {
        let m = CostModel::new();
        m.observe(4, Duration::from_secs(2));
        assert!((secs(m.batch_cost(4)) - 2.0).abs() < 1e-9);
        assert!((secs(m.batch_cost(2)) - 1.0).abs() < 1e-9);
    }

    #[test]
    fn a_slow_first_batch_is_forgotten() {
        let m = CostModel::new();
        m.observe(1, Duration::from_secs(60)); // warm-up
        for _ in 0..3 {
            m.observe(1, Duration::from_millis(100));
        }
        // Each later batch is capped relative to the estimate, and the old one decays: after
        // 20 batches at 100 ms the estimate is near 100 ms again.
        for _ in 0..20 {
            m.observe(1, Duration::from_millis(100));
        }
        assert!(secs(m.batch_cost(1)) < 0.7, "{:?}", m.batch_cost(1));
    }

    #[test]
    fn an_outlier_moves_the_estimate_by_a_bounded_amount() {
        let m = CostModel::new();
        for _ in 0..20 {
            m.observe(1, Duration::from_millis(100));
        }
        m.observe(1, Duration::from_secs(100));
        // Capped at 3× the estimate, weighted ~1/5: the estimate at most ~1.4× its old value.
        assert!(secs(m.batch_cost(1)) < 0.15, "{:?}", m.batch_cost(1));
    }
}
