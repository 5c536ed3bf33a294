//! How long a batch of `n` items takes: `a + b·n`, fitted to recent batches, and never less
//! than what a batch cut short was seen to run.
//!
//! Admission control and the batcher both need the model's time ahead of the work: admission
//! to refuse at once what cannot finish by its deadline, the batcher to skip work that cannot.
//! A batch has a fixed part (the vision tower and decoder passes, which batching shares) and a
//! per-item part, so the fit is linear in the batch size, by least squares over every batch
//! that ran to its end (whatever its outcome), older batches weighing less. An observation far
//! above the current estimate (a first batch paying for warm-up, a machine stalled for a
//! moment) is capped, so one outlier cannot lock the service into refusing everything.
//!
//! A batch cut short (nobody waited for it any more) did not show its cost, only that the cost
//! is at least the time it ran: a censored observation. Left out, a model slower than every
//! deadline never teaches anything: every request is admitted, waits its whole deadline, and
//! the worker computes for nobody. Folded into the fit as if complete, it would drag the fit
//! down (it is an underestimate by construction). So it is kept apart, as a lower bound: the
//! longest a batch of at most `n` items ran cut short since the last batch that ran to its end.
//! The estimate of `n` is the larger of the fit and that bound. A batch that runs to its end
//! faster than a bound it falls under clears that bound (the model has become faster); one
//! that takes longer confirms it, and the bound stays. Clearing it then would undo what was
//! learnt: on a model slower than every short deadline, one request with a long deadline
//! answered in full would let the next short ones wait their whole deadline again.

use std::sync::Mutex;
use std::time::Duration;

/// Weight left to the past at each new batch.
const DECAY: f64 = 0.8;
/// An observation counts as at most this many times the current estimate.
const OUTLIER_CAP: f64 = 3.0;
/// Below this spread of batch sizes the slope cannot be fitted: the cost is taken as
/// proportional to the batch size instead.
const MIN_SIZE_VARIANCE: f64 = 0.2;
/// An idle engine refused on a lower bound alone admits the request after this many such
/// refusals in a row, as a probe: only a batch that runs can show that the model has become
/// faster, so a bound never refuses everything for good.
pub const PROBE_AFTER: u32 = 8;

#[derive(Debug, Default, Clone, Copy)]
struct Sums {
    w: f64,
    n: f64,
    t: f64,
    nn: f64,
    nt: f64,
}

#[derive(Debug, Default)]
struct State {
    sums: Sums,
    /// `(n, t)`: a batch of `n` was cut short after running `t` seconds, so any batch of `n`
    /// or more costs at least `t`. None dominates another (smaller `n` and larger `t`).
    bounds: Vec<(usize, f64)>,
    /// Refusals on a lower bound alone since the last probe (see [`PROBE_AFTER`]).
    refused_on_bound: u32,
}

impl State {
    fn lower_bound(&self, n: f64) -> Option<f64> {
        (self.bounds.iter())
            .filter(|&&(m, _)| m as f64 <= n)
            .map(|&(_, t)| t)
            .reduce(f64::max)
    }

    fn estimate(&self, n: f64) -> Option<f64> {
        match (fit(&self.sums, n), self.lower_bound(n)) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        }
    }
}

#[derive(Debug, Default)]
pub struct CostModel {
    state: Mutex<State>,
}

impl CostModel {
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Folds in a batch of `n` items that ran to its end in `elapsed`.
    pub fn observe(&self, n: usize, elapsed: Duration) {
        if n == 0 {
            return;
        }
        let mut st = self.lock();
        // A batch of `n` that ended in `elapsed` refutes every bound it falls under (a bound
        // for at most `n` items) that is longer than it took: the raw time, not the capped one.
        let took = elapsed.as_secs_f64();
        st.bounds.retain(|&(m, u)| m > n || u <= took);
        st.refused_on_bound = 0;
        let n = n as f64;
        let mut t = took;
        if let Some(expected) = fit(&st.sums, n) {
            t = t.min(OUTLIER_CAP * expected.max(1e-3));
        }
        let s = &mut st.sums;
        s.w = DECAY * s.w + 1.0;
        s.n = DECAY * s.n + n;
        s.t = DECAY * s.t + t;
        s.nn = DECAY * s.nn + n * n;
        s.nt = DECAY * s.nt + n * t;
    }

    /// Records a batch of `n` items cut short after `elapsed`: its cost is at least that.
    pub fn observe_cut_short(&self, n: usize, elapsed: Duration) {
        if n == 0 {
            return;
        }
        let t = elapsed.as_secs_f64();
        let mut st = self.lock();
        if st.bounds.iter().any(|&(m, u)| m <= n && u >= t) {
            return; // already known
        }
        st.bounds.retain(|&(m, u)| !(m >= n && u <= t));
        st.bounds.push((n, t));
    }

    /// The longest a batch of at most `n` items ran cut short, unless a batch of its size or
    /// larger has since run to its end in less time; `None` when there is no such batch.
    pub fn lower_bound(&self, n: usize) -> Option<Duration> {
        (self.lock().lower_bound(n.max(1) as f64)).map(Duration::from_secs_f64)
    }

    /// Whether an idle engine refuses a request on the lower bound: true while `bound`
    /// exceeds `limit`, except every [`PROBE_AFTER`]-th time in a row (a probe).
    pub fn refuse_on_bound(&self, bound: Duration, limit: Duration) -> bool {
        if bound <= limit {
            return false;
        }
        let mut st = self.lock();
        if st.refused_on_bound >= PROBE_AFTER {
            st.refused_on_bound = 0;
            return false;
        }
        st.refused_on_bound += 1;
        true
    }

    /// The expected time of a batch of `n`; `None` before any batch has run.
    pub fn batch_cost(&self, n: usize) -> Option<Duration> {
        self.batch_cost_f(n.max(1) as f64)
    }

    /// [`CostModel::batch_cost`] for a fractional (mean) batch size.
    pub fn batch_cost_f(&self, n: f64) -> Option<Duration> {
        (self.lock().estimate(n.max(1.0))).map(Duration::from_secs_f64)
    }

    /// The recent mean batch size of the batches that ran to their end (weighted like the
    /// fit); `None` before any did.
    pub fn mean_batch_size(&self) -> Option<f64> {
        let s = self.lock().sums;
        (s.w > 0.0).then(|| s.n / s.w)
    }
}

fn fit(s: &Sums, n: f64) -> Option<f64> {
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

    /// Invariant "the estimate never falls below what a cut-short batch ran".
    #[test]
    fn a_cut_short_batch_teaches_a_lower_bound() {
        let m = CostModel::new();
        // Nothing finished yet: the bound alone is the estimate, for its size and larger.
        m.observe_cut_short(2, Duration::from_millis(300));
        assert_eq!(m.batch_cost(1), None);
        assert!((secs(m.batch_cost(2)) - 0.3).abs() < 1e-9);
        assert!((secs(m.batch_cost(4)) - 0.3).abs() < 1e-9);
        // A shorter cut says nothing new; a longer one of fewer items raises the bound.
        m.observe_cut_short(2, Duration::from_millis(100));
        m.observe_cut_short(1, Duration::from_millis(500));
        assert!((secs(m.batch_cost(1)) - 0.5).abs() < 1e-9);
        assert!((secs(m.batch_cost(2)) - 0.5).abs() < 1e-9);
        assert_eq!(m.lower_bound(1), Some(Duration::from_millis(500)));
        // Above a fit that says less, the bound wins.
        let m = CostModel::new();
        m.observe(1, Duration::from_millis(100));
        m.observe_cut_short(1, Duration::from_secs(2));
        assert!((secs(m.batch_cost(1)) - 2.0).abs() < 1e-9);
    }

    #[test]
    fn a_batch_run_to_its_end_faster_than_a_bound_clears_it() {
        let m = CostModel::new();
        m.observe_cut_short(1, Duration::from_secs(2));
        m.observe(1, Duration::from_millis(100));
        assert_eq!(m.lower_bound(1), None);
        assert!((secs(m.batch_cost(1)) - 0.1).abs() < 1e-9);
        // A smaller batch that ended quickly says nothing about a larger batch's bound.
        m.observe_cut_short(4, Duration::from_secs(2));
        m.observe(2, Duration::from_millis(100));
        assert_eq!(m.lower_bound(4), Some(Duration::from_secs(2)));
        m.observe(4, Duration::from_millis(300));
        assert_eq!(m.lower_bound(4), None);
    }

    #[test]
    fn a_batch_run_to_its_end_slower_than_a_bound_confirms_it() {
        // A 3B model on a CPU: the first request (2 s deadline) is cut short at 1.97 s, the
        // next (a long deadline) runs its 160 s. The bound holds: what a short deadline gets
        // is still decided on what was seen.
        let m = CostModel::new();
        m.observe_cut_short(1, Duration::from_millis(1970));
        m.observe(1, Duration::from_secs(160));
        assert_eq!(m.lower_bound(1), Some(Duration::from_millis(1970)));
        assert!((secs(m.batch_cost(1)) - 160.0).abs() < 1e-9);
    }

    #[test]
    fn a_bound_refuses_but_lets_a_probe_through_now_and_then() {
        let m = CostModel::new();
        let (bound, limit) = (Duration::from_secs(1), Duration::from_millis(500));
        assert!(!m.refuse_on_bound(limit, limit), "within the limit");
        let refused = (0..2 * (PROBE_AFTER + 1))
            .filter(|_| m.refuse_on_bound(bound, limit))
            .count();
        assert_eq!(refused, 2 * PROBE_AFTER as usize);
    }
}
