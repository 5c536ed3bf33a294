//! Admission on the expected wait: a request that cannot be answered by its deadline is
//! refused at once (503 with a `Retry-After` from the backlog), before its frame is decoded,
//! instead of waiting in the queue for a 504 while it delays the work behind it.
//!
//! A second limit keeps latency short under sustained overload: with a latency factor `f`, a
//! request is admitted only when it is expected to be answered within `f` times what it would
//! take on an idle engine ([`AdmissionPolicy`]), or when no more than `f - 1` batches per
//! worker are ahead of it (the wait that target stands for, counted rather than estimated).
//! Without a factor, the queue may grow up to what still finishes by each deadline, and under
//! overload every accepted answer then comes close to its deadline.
//!
//! Each admitted request is promised its limit: it is expected to be answered within it. The
//! batcher keeps that promise: a later item joins a batch only if it breaks no promise (nor
//! deadline) the batch still keeps without it, else it runs in the next one; a batch holding an
//! item already late takes joiners that save time (`queue::within_promises`).
//!
//! The decision and the reservation are one step under the queue's lock
//! ([`super::queue::JobQueue::try_reserve_with`]): requests arriving together are each decided
//! on a backlog holding those decided before them.
//!
//! The estimate places a request behind everything queued now. The queue is earliest deadline
//! first, so later arrivals with nearer deadlines can still pass a request that had slack; if
//! that makes it late, the batcher answers it 504 without running it. The estimate is a mean,
//! too: the benchmark in BENCHMARKS.md ("Overload") counts the 504s that remain.

use std::time::Duration;

use super::cost::CostModel;

/// Share of a request's remaining budget its expected finish may use. The estimate is a mean:
/// admitting right up to the deadline would turn every slower-than-average batch into 504s
/// for the requests admitted last.
pub const BUDGET_SHARE: f64 = 0.8;

/// Limits on admission besides the deadline.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AdmissionPolicy {
    /// Admit only what is expected within this multiple of an idle engine's time for it.
    pub latency_factor: Option<f64>,
}

/// What is ahead of a new request.
#[derive(Debug, Clone, Default)]
pub struct Backlog {
    /// Items queued or reserved.
    pub queued: usize,
    /// Batches running now: `(items, time since they started)`.
    pub running: Vec<(usize, Duration)>,
    pub workers: usize,
    pub max_batch_size: usize,
}

/// The limit a refused request would have passed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Limit {
    /// The share of its deadline an estimate may use ([`BUDGET_SHARE`]).
    Deadline,
    /// The policy's latency target.
    LatencyTarget,
}

/// Why admission said no.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WouldMiss {
    /// When the request's last item would be answered.
    pub expected: Duration,
    /// The limit it would pass, from now.
    pub limit: Duration,
    pub kind: Limit,
    /// When the backlog ahead of it should have cleared.
    pub retry_after: Duration,
}

impl Backlog {
    /// Worker time needed before a request's items could start, spread over the workers.
    /// Also returns the size of the batch the item at `position` runs in.
    fn wait_before(&self, position: usize, cost: &CostModel) -> (Duration, f64) {
        let cost_of = |n| cost.batch_cost(n).unwrap_or_default();
        let running: Duration = self
            .running
            .iter()
            .map(|&(n, elapsed)| cost_of(n).saturating_sub(elapsed))
            .sum();
        // The queue ahead drains in batches of the size workers have recently been popping
        // (often less than the largest allowed), each at that size's cost.
        let batch =
            (cost.mean_batch_size().unwrap_or(1.0)).clamp(1.0, self.max_batch_size.max(1) as f64);
        let batches_ahead = (position as f64 / batch).floor();
        let queue = cost
            .batch_cost_f(batch)
            .unwrap_or_default()
            .mul_f64(batches_ahead);
        // The item's own batch is not only what is queued before it: later arrivals join it up
        // to the moment a worker pops it, so it is costed at the recent batch size too (at
        // least its own request's items).
        let own_batch = batch.max(position as f64 - batches_ahead * batch + 1.0);
        ((running + queue) / self.workers.max(1) as u32, own_batch)
    }

    /// Seconds until the backlog ahead has cleared: the `Retry-After` of a refusal.
    pub fn retry_after(&self, cost: &CostModel) -> Duration {
        self.wait_before(self.queued, cost).0
    }

    /// The expected time of `slots` items on an idle engine: their own batches, spread over
    /// the workers.
    pub fn idle_latency(&self, slots: usize, cost: &CostModel) -> Duration {
        let max = self.max_batch_size.max(1);
        let slots = slots.max(1);
        if slots <= max {
            return cost.batch_cost(slots).unwrap_or_default();
        }
        let rounds = slots.div_ceil(max).div_ceil(self.workers.max(1));
        cost.batch_cost(max).unwrap_or_default() * rounds as u32
    }

    /// An idle engine admits whatever the fit says: the fit may be stale, and only running
    /// work can correct it (so a cost once learnt too high cannot refuse everything for good).
    /// A lower bound is not an estimate but something seen: a batch of this size ran longer
    /// than the request's share of its deadline and still had not finished. Admitting would
    /// only make the request wait its whole deadline for nothing, so it is refused at once
    /// (degraded, or 503), but for a probe now and then ([`super::cost::PROBE_AFTER`]): the
    /// model may have become faster, and nothing else would show it.
    fn admit_idle(
        &self,
        slots: usize,
        by_deadline: Duration,
        limit: Duration,
        cost: &CostModel,
    ) -> Result<Duration, WouldMiss> {
        let own_batch = slots.clamp(1, self.max_batch_size.max(1));
        match cost.lower_bound(own_batch) {
            Some(bound) if cost.refuse_on_bound(bound, by_deadline) => Err(WouldMiss {
                expected: bound,
                limit: by_deadline,
                kind: Limit::Deadline,
                // Nothing is ahead: what a retry waits for is a batch's time at the least.
                retry_after: bound,
            }),
            _ => Ok(limit),
        }
    }

    /// Admits `slots` items that must be answered within `budget` (expected to finish within
    /// [`BUDGET_SHARE`] of it, and within the policy's latency target) and returns the limit
    /// they are promised, from now; or says when they would be answered. Before any batch has
    /// run (or been cut short) there is no estimate, and everything is admitted; an idle engine
    /// refuses only on what a cut-short batch showed ([`Backlog::admit_idle`]).
    pub fn admit(
        &self,
        slots: usize,
        budget: Duration,
        policy: AdmissionPolicy,
        cost: &CostModel,
    ) -> Result<Duration, WouldMiss> {
        let learnt = cost.batch_cost(1).is_some();
        let by_deadline = budget.mul_f64(BUDGET_SHARE);
        let target = (policy.latency_factor.filter(|_| learnt))
            .map(|f| self.idle_latency(slots, cost).mul_f64(f));
        let (limit, kind) = match target {
            Some(target) if target < by_deadline => (target, Limit::LatencyTarget),
            _ => (by_deadline, Limit::Deadline),
        };
        if !learnt {
            return Ok(limit);
        }
        if self.queued == 0 && self.running.is_empty() {
            return self.admit_idle(slots, by_deadline, limit, cost);
        }
        let last = self.queued + slots.max(1) - 1;
        let (wait, own_batch) = self.wait_before(last, cost);
        let expected = wait + cost.batch_cost_f(own_batch).unwrap_or_default();
        if expected <= limit {
            return Ok(limit);
        }
        // A target of f times the idle time means waiting for about f - 1 requests: one with
        // no more than that many ahead of it per worker (queued items and running batches,
        // counted alike: strict where queued items would share a batch) is admitted while its
        // deadline allows, whatever the estimate's noise says (else a request arriving just
        // after another, on a nearly idle service, is turned away about as often as not). It
        // is promised what it is expected to take.
        let ahead = self.queued + self.running.len();
        let allowed = policy.latency_factor.map_or(0, |f| {
            (f.floor() as usize).saturating_sub(1) * self.workers.max(1)
        });
        if kind == Limit::LatencyTarget && ahead <= allowed && expected <= by_deadline {
            return Ok(expected);
        }
        Err(WouldMiss {
            expected,
            limit,
            kind,
            retry_after: self.retry_after(cost),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A model that takes 1 s + 0.5 s per item, run recently in batches of 4 on average
    /// (the largest allowed below), so the queue ahead drains in full batches.
    fn cost() -> CostModel {
        let m = CostModel::new();
        for _ in 0..10 {
            for n in [2, 4, 6] {
                m.observe(n, Duration::from_secs_f64(1.0 + 0.5 * n as f64));
            }
        }
        m
    }

    fn backlog(queued: usize, running: Vec<(usize, Duration)>) -> Backlog {
        Backlog {
            queued,
            running,
            workers: 1,
            max_batch_size: 4,
        }
    }

    const NONE: AdmissionPolicy = AdmissionPolicy {
        latency_factor: None,
    };

    fn close(a: Duration, b_s: f64) -> bool {
        (a.as_secs_f64() - b_s).abs() < 1e-6
    }

    #[test]
    fn an_idle_engine_admits_even_a_hopeless_budget() {
        assert!(backlog(0, vec![])
            .admit(1, Duration::ZERO, NONE, &cost())
            .is_ok());
    }

    #[test]
    fn nothing_learnt_admits_everything() {
        let b = backlog(60, vec![(4, Duration::ZERO)]);
        assert!(b.admit(1, Duration::ZERO, NONE, &CostModel::new()).is_ok());
    }

    #[test]
    fn refuses_what_would_finish_after_its_deadline_and_says_when_to_retry() {
        let c = cost();
        // One batch of 4 running for 1 s (3 s expected: 2 s left), 5 queued: one full batch
        // of 4 (3 s) ahead, then our batch, which later arrivals fill to the usual 4 (3 s):
        // done in 8 s.
        let b = backlog(5, vec![(4, Duration::from_secs(1))]);
        let err = b.admit(1, Duration::from_secs(2), NONE, &c).unwrap_err();
        assert!(close(err.expected, 8.0), "{err:?}");
        // The backlog (2 s running + 5 queued: one full batch, 3 s) clears in 5 s.
        assert!(close(err.retry_after, 5.0), "{err:?}");
        // Admitted once the expected finish fits the budget's share.
        assert!(b
            .admit(1, Duration::from_secs_f64(8.0 / BUDGET_SHARE), NONE, &c)
            .is_ok());
        assert!(b.admit(1, Duration::from_secs(8), NONE, &c).is_err());
    }

    #[test]
    fn the_last_item_of_a_multi_item_request_decides() {
        let c = cost();
        let b = backlog(0, vec![(1, Duration::ZERO)]);
        // 1.5 s running, then 4 of our 6 items (3 s), then the other 2 in a batch that fills
        // to the usual 4 (3 s).
        let err = b.admit(6, Duration::from_secs(5), NONE, &c).unwrap_err();
        assert!(close(err.expected, 7.5), "{err:?}");
    }

    #[test]
    fn the_queue_drains_at_the_recent_batch_size() {
        // Batches of one recently: 5 queued take 5 × 1.5 s, not one full batch of 4 and one.
        let m = CostModel::new();
        for _ in 0..10 {
            m.observe(1, Duration::from_secs_f64(1.5));
        }
        let err = backlog(5, vec![])
            .admit(1, Duration::from_secs(1), NONE, &m)
            .unwrap_err();
        assert!(close(err.expected, 5.0 * 1.5 + 1.5), "{err:?}");
    }

    #[test]
    fn workers_share_the_backlog() {
        let c = cost();
        let mut b = backlog(8, vec![]);
        b.workers = 2;
        // Two full batches (6 s of work) over two workers, then our batch (3 s).
        let err = b.admit(1, Duration::from_secs(1), NONE, &c).unwrap_err();
        assert!(close(err.expected, 6.0), "{err:?}");
    }

    #[test]
    fn a_latency_factor_refuses_long_waits_well_before_the_deadline() {
        let c = cost(); // batches of 4 take 3 s: an idle engine answers one request in 1.5 s
        let policy = AdmissionPolicy {
            latency_factor: Some(2.0),
        };
        let minute = Duration::from_secs(60);
        // Behind a batch of 4 with 1 s to go and one item queued: 1 s + the queued item's
        // batch and ours (3 s each at the usual size of 4, one batch here) = 4 s > 2 × 1.5 s.
        let b = backlog(1, vec![(4, Duration::from_secs(2))]);
        let err = b.admit(1, minute, policy, &c).unwrap_err();
        assert_eq!(err.kind, Limit::LatencyTarget, "{err:?}");
        assert!(close(err.limit, 3.0) && close(err.expected, 4.0), "{err:?}");
        // With one batch ahead (the running one) it waits for about one request's worth, what
        // a factor of 2 stands for: admitted by its deadline (4 s ≤ 80% of a minute), and
        // promised those 4 s; not when the deadline is nearer.
        let next = backlog(0, vec![(4, Duration::from_secs(2))]);
        assert!(close(next.admit(1, minute, policy, &c).unwrap(), 4.0));
        let err = next
            .admit(1, Duration::from_secs(4), policy, &c)
            .unwrap_err();
        assert_eq!(err.kind, Limit::LatencyTarget, "{err:?}");
        // A factor of 3 allows two batches ahead, whatever the estimate: one running (3 s
        // left) and one queued gives 6 s > 4.5 s, admitted; a third batch ahead is refused.
        let three = AdmissionPolicy {
            latency_factor: Some(3.0),
        };
        let two_ahead = backlog(1, vec![(4, Duration::ZERO)]);
        assert!(close(two_ahead.admit(1, minute, three, &c).unwrap(), 6.0));
        let err = backlog(2, vec![(4, Duration::ZERO)])
            .admit(1, minute, three, &c)
            .unwrap_err();
        assert_eq!(err.kind, Limit::LatencyTarget, "{err:?}");
        // Two workers: twice the batches.
        let mut shared = backlog(2, vec![(4, Duration::ZERO), (4, Duration::ZERO)]);
        shared.workers = 2;
        assert!(shared.admit(1, minute, policy, &c).is_err());
        shared.queued = 0;
        assert!(shared.admit(1, minute, policy, &c).is_ok());
        // Without the factor the deadline alone decides, and a minute is plenty.
        assert!(b.admit(1, minute, NONE, &c).is_ok());
        // A looser factor admits it; an idle engine admits whatever the factor.
        let loose = AdmissionPolicy {
            latency_factor: Some(3.0),
        };
        assert!(b.admit(1, minute, loose, &c).is_ok());
        assert!(backlog(0, vec![]).admit(1, minute, policy, &c).is_ok());
        // When the deadline is the tighter limit, it is the one named.
        let err = b.admit(1, Duration::from_secs(2), policy, &c).unwrap_err();
        assert!(
            err.kind == Limit::Deadline && close(err.limit, 2.0 * BUDGET_SHARE),
            "{err:?}"
        );
    }

    #[test]
    fn what_is_admitted_is_promised_its_limit() {
        let c = cost();
        let minute = Duration::from_secs(60);
        let policy = AdmissionPolicy {
            latency_factor: Some(2.0),
        };
        // The latency target (2 × 1.5 s), or the deadline's share when that is nearer.
        let b = backlog(0, vec![]);
        assert!(close(b.admit(1, minute, policy, &c).unwrap(), 3.0));
        let budget = Duration::from_secs_f64(3.5);
        assert!(close(
            b.admit(1, budget, policy, &c).unwrap(),
            3.5 * BUDGET_SHARE
        ));
        assert!(close(
            b.admit(1, minute, NONE, &c).unwrap(),
            60.0 * BUDGET_SHARE
        ));
        // Idle, and before anything was learnt: the deadline's share.
        let ten = Duration::from_secs(10);
        assert!(close(
            backlog(0, vec![])
                .admit(1, ten, policy, &CostModel::new())
                .unwrap(),
            10.0 * BUDGET_SHARE
        ));
    }

    #[test]
    fn an_idle_engine_runs_a_large_request_in_rounds_of_full_batches() {
        let c = cost();
        let mut b = backlog(0, vec![]);
        assert!(close(b.idle_latency(3, &c), 2.5));
        // 10 items: three batches of up to 4 (3 s each) on one worker, two rounds on two.
        assert!(close(b.idle_latency(10, &c), 9.0));
        b.workers = 2;
        assert!(close(b.idle_latency(10, &c), 6.0));
    }

    /// Invariant "an idle engine refuses only on what it has seen": a fit learnt too high
    /// does not refuse an idle engine, a batch seen cut short past the budget does, but for
    /// a probe every `PROBE_AFTER` refusals.
    #[test]
    fn an_idle_engine_refuses_only_on_what_it_has_seen() {
        let c = CostModel::new();
        c.observe(1, Duration::from_secs(10));
        let budget = Duration::from_secs(1);
        assert!(backlog(0, vec![]).admit(1, budget, NONE, &c).is_ok());
        // A batch of one ran 900 ms without finishing: over 80 % of a 1 s budget.
        c.observe_cut_short(1, Duration::from_millis(900));
        c.observe(1, Duration::from_millis(10)); // …then one finished: the bound is gone
        assert!(backlog(0, vec![]).admit(1, budget, NONE, &c).is_ok());
        c.observe_cut_short(1, Duration::from_millis(900));
        let answers: Vec<bool> = (0..=crate::server::engine::cost::PROBE_AFTER)
            .map(|_| backlog(0, vec![]).admit(1, budget, NONE, &c).is_ok())
            .collect();
        let (probe, refused) = answers.split_last().unwrap();
        assert!(*probe && refused.iter().all(|ok| !ok), "{answers:?}");
        let err = backlog(0, vec![]).admit(1, budget, NONE, &c).unwrap_err();
        assert_eq!(err.kind, Limit::Deadline);
        assert!(
            close(err.expected, 0.9) && close(err.retry_after, 0.9),
            "{err:?}"
        );
        // A budget the bound fits in is admitted.
        assert!(backlog(0, vec![])
            .admit(1, Duration::from_secs(2), NONE, &c)
            .is_ok());
    }
}
