//! What happens to a popped batch before the model sees it: work whose deadline has passed, or
//! is nearer than the model's expected time for the batch, is answered 504 without being
//! started, and work nobody waits for any more (the client went away) is dropped. Expiry is
//! checked first: the request's own deadline timer also drops the receiver, and that case is a
//! deadline, not a cancellation.
//!
//! One exception keeps the estimate honest: when nothing else is waiting, work that is still
//! within its deadline runs even if the estimate says it will be late. The worker would be idle
//! otherwise, and only a batch that runs can show that the estimate has become too high.

use std::time::{Duration, Instant};

use super::job::Job;

/// A popped batch, sorted by what to do with each job.
#[derive(Default)]
pub struct Triage {
    pub run: Vec<Job>,
    pub expired: Vec<Job>,
    /// Dropped because the client went away (not those the server answered otherwise).
    pub abandoned: usize,
}

/// Sorts `jobs` at `now`; a job whose deadline is within `batch_cost` (the model's expected
/// time for this batch) could not be answered in time and counts as expired, unless
/// `nothing_else_waits` and its deadline has not passed yet (see the module notes).
pub fn triage(
    jobs: Vec<Job>,
    now: Instant,
    batch_cost: Duration,
    nothing_else_waits: bool,
) -> Triage {
    let mut t = Triage::default();
    let mut hopeful = Vec::new();
    for job in jobs {
        if job.deadline <= now {
            t.expired.push(job);
        } else if job.is_abandoned() {
            t.abandoned += usize::from(!job.settled.is_answered_otherwise());
        } else if job.deadline <= now + batch_cost {
            hopeful.push(job);
        } else {
            t.run.push(job);
        }
    }
    if t.run.is_empty() && nothing_else_waits {
        t.run = hopeful;
    } else {
        t.expired.extend(hopeful);
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_item;
    use std::time::Duration;
    use tokio::sync::oneshot;

    fn job(deadline: Instant) -> (Job, oneshot::Receiver<super::super::job::JobResult>) {
        let (reply, rx) = oneshot::channel();
        let job = Job {
            item: test_item(),
            key: None,
            settled: Default::default(),
            deadline,
            place: deadline,
            enqueued: Instant::now(),
            promised: None,
            reply,
        };
        (job, rx)
    }

    #[test]
    fn sorts_live_expired_and_abandoned_jobs() {
        let now = Instant::now();
        let later = now + Duration::from_secs(1);
        let (live, _rx1) = job(later);
        let (expired, _rx2) = job(now);
        let (abandoned, rx3) = job(later);
        drop(rx3);
        let t = triage(vec![live, expired, abandoned], now, Duration::ZERO, false);
        assert_eq!((t.run.len(), t.expired.len(), t.abandoned), (1, 1, 1));
    }

    /// Invariant 9 of the engine's notes.
    #[test]
    fn no_work_starts_that_cannot_end_by_its_deadline() {
        let now = Instant::now();
        let (soon, _rx1) = job(now + Duration::from_millis(300));
        let (later, _rx2) = job(now + Duration::from_secs(2));
        let t = triage(vec![soon, later], now, Duration::from_millis(500), true);
        assert_eq!((t.run.len(), t.expired.len()), (1, 1));
        assert!(t.run[0].deadline > now + Duration::from_secs(1));
    }

    #[test]
    fn an_otherwise_idle_worker_still_tries_work_the_estimate_gives_up_on() {
        let now = Instant::now();
        let (soon, _rx1) = job(now + Duration::from_millis(300));
        let (gone, _rx2) = job(now);
        let t = triage(vec![soon, gone], now, Duration::from_secs(5), true);
        assert_eq!((t.run.len(), t.expired.len()), (1, 1));
        // With other work waiting, the worker's time goes to that instead.
        let (soon, _rx3) = job(now + Duration::from_millis(300));
        let t = triage(vec![soon], now, Duration::from_secs(5), false);
        assert_eq!((t.run.len(), t.expired.len()), (0, 1));
    }
}
