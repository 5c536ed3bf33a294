//! The guidance tier: when the VLM's answer cannot be had by the deadline but LaneNet's masks
//! can (0.2-0.3 s a frame on one thread of a 2-core CPU, against minutes for a full-size VLM
//! there), a
//! degraded request is answered by the guidance rule ([`crate::model::guidance_rule`]: the
//! masks and the CAN signals together) instead of the CAN rule alone.
//!
//! LaneNet runs here on threads of its own, beside the model workers, with a short queue of
//! its own. A frame is taken only when the work ahead of it, at the mean time LaneNet has
//! taken so far, ends before the request gives up on it; else the CAN rule answers at once,
//! without decoding the frame. The tier learns the mean on a blank frame as the server starts
//! (no request pays for that probe); without a mean (its warm-up failed) it takes one frame
//! at a time. A task whose requester left, or whose give-up time passed while
//! it waited, is skipped, never run.

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Instant;

use image::RgbImage;
use tokio::sync::oneshot;

use crate::model::{GuidanceRunner, GuidanceSummary, ItemError};
use crate::server::metrics::Metrics;

/// Frames the tier's queue holds at most, waiting or running (admission by time usually
/// refuses well before).
pub const QUEUE_CAPACITY: usize = 8;

/// Weight of the newest run in the tier's mean run time.
const MEAN_WEIGHT: f64 = 0.2;

/// LaneNet's numbers for one frame, and how long they took to compute.
#[derive(Debug, Clone, PartialEq)]
pub struct Guided {
    pub summary: GuidanceSummary,
    pub ms: f64,
}

pub type GuidedResult = Result<Guided, ItemError>;

struct Task {
    frame: Arc<RgbImage>,
    give_up: Instant,
    reply: oneshot::Sender<GuidedResult>,
}

#[derive(Default)]
struct State {
    waiting: VecDeque<Task>,
    running: bool,
    /// Places held by requests still decoding their frame ([`TierPlace`]).
    reserved: usize,
    /// Mean LaneNet time per frame, ms; `None` before the first run.
    mean_ms: Option<f64>,
    closed: bool,
}

impl State {
    /// Whether a frame queued now would be done by `give_up`, and there is room for it. Frames
    /// nobody waits for any more are dropped first: they will not run, so they are not ahead.
    fn can_take(&mut self, now: Instant, give_up: Instant) -> bool {
        self.waiting.retain(|t| !t.reply.is_closed());
        let ahead = self.waiting.len() + usize::from(self.running) + self.reserved;
        if self.closed || ahead >= QUEUE_CAPACITY {
            return false;
        }
        match self.mean_ms {
            // Unknown cost: one frame at a time, the probe.
            None => ahead == 0 && now < give_up,
            Some(mean) => {
                let expected = std::time::Duration::from_secs_f64(mean * (ahead + 1) as f64 / 1e3);
                now.checked_add(expected)
                    .is_some_and(|done| done <= give_up)
            }
        }
    }
}

struct Shared {
    state: Mutex<State>,
    wake: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // The lock guards plain data changed in single steps: a panic elsewhere leaves it
        // consistent, so a poisoned lock is taken as it is.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// LaneNet on its own threads, answering frames the VLM cannot answer in time.
pub struct GuidanceTier {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    threads: usize,
}

impl GuidanceTier {
    /// Starts the tier's thread around `runner` (which computes on `threads` threads). With
    /// `warm_up`, the runner first runs that frame here, before this returns, so the tier
    /// knows LaneNet's time before the server takes its first request.
    pub fn start(
        mut runner: Box<dyn GuidanceRunner>,
        threads: usize,
        metrics: Arc<Metrics>,
        warm_up: Option<RgbImage>,
    ) -> anyhow::Result<Self> {
        let shared = Arc::new(Shared {
            state: Mutex::new(State::default()),
            wake: Condvar::new(),
        });
        if let Some(frame) = warm_up {
            let (result, ms) = run(runner.as_mut(), &frame);
            if let Err(e) = &result {
                tracing::warn!(error = %e, "the guidance tier's warm-up failed");
            }
            finish(&shared, result.is_ok(), ms);
        }
        let thread = std::thread::Builder::new()
            .name("lkalert-guidance-tier".into())
            .spawn({
                let shared = Arc::clone(&shared);
                move || serve(&shared, runner, &metrics)
            })?;
        Ok(GuidanceTier {
            shared,
            thread: Some(thread),
            threads,
        })
    }

    /// A place for a frame due by `give_up`, taken before the frame is decoded (so a burst
    /// of requests cannot all decode frames the tier will not take); `None` when it could not
    /// be done in time.
    pub fn reserve(&self, give_up: Instant) -> Option<TierPlace> {
        let mut state = self.shared.lock();
        if !state.can_take(Instant::now(), give_up) {
            return None;
        }
        state.reserved += 1;
        Some(TierPlace {
            shared: Arc::clone(&self.shared),
            give_up,
            held: true,
        })
    }

    /// Queues `frame` when it can be done by `give_up`; the receiver gets its numbers.
    /// `None`: it cannot, and nothing was queued.
    pub fn submit(
        &self,
        frame: Arc<RgbImage>,
        give_up: Instant,
    ) -> Option<oneshot::Receiver<GuidedResult>> {
        Some(self.reserve(give_up)?.submit(frame))
    }

    /// LaneNet's mean time per frame so far, ms (`None` before its first run).
    pub fn expected_ms(&self) -> Option<f64> {
        self.shared.lock().mean_ms
    }

    pub fn threads(&self) -> usize {
        self.threads
    }
}

/// A place in the tier's queue, held while the request decodes its frame; dropped unused, it
/// is freed.
pub struct TierPlace {
    shared: Arc<Shared>,
    give_up: Instant,
    held: bool,
}

impl TierPlace {
    /// Queues the frame in this place; the receiver gets its numbers (or closes, when the
    /// tier stopped meanwhile).
    pub fn submit(mut self, frame: Arc<RgbImage>) -> oneshot::Receiver<GuidedResult> {
        let (reply, answer) = oneshot::channel();
        let mut state = self.shared.lock();
        state.reserved -= 1;
        self.held = false;
        if !state.closed {
            state.waiting.push_back(Task {
                frame,
                give_up: self.give_up,
                reply,
            });
        }
        drop(state);
        self.shared.wake.notify_one();
        answer
    }
}

impl Drop for TierPlace {
    fn drop(&mut self) {
        if self.held {
            self.shared.lock().reserved -= 1;
        }
    }
}

impl Drop for GuidanceTier {
    /// Stops the thread after its current frame; frames still waiting are dropped, so their
    /// requests fall back to the CAN rule.
    fn drop(&mut self) {
        let waiting = {
            let mut state = self.shared.lock();
            state.closed = true;
            std::mem::take(&mut state.waiting)
        };
        drop(waiting);
        self.shared.wake.notify_all();
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// The frame the tier learns LaneNet's time on before any request: blank, at a common
/// dash-cam size, so the resize to LaneNet's input is counted (the network's time does not
/// depend on what the frame shows; the post-process's DBSCAN, a few ms on a lane image, is not
/// counted until real frames come).
pub fn warm_up_frame() -> RgbImage {
    RgbImage::new(1280, 720)
}

/// Runs `runner` on `frame`, a panic becoming the frame's error; returns its time too, ms.
fn run(runner: &mut dyn GuidanceRunner, frame: &RgbImage) -> (GuidedResult, f64) {
    let started = Instant::now();
    let result = catch_unwind(AssertUnwindSafe(|| runner.summarise(frame)))
        .unwrap_or_else(|_| Err(ItemError::Model("LaneNet panicked on the frame".into())));
    let ms = started.elapsed().as_secs_f64() * 1e3;
    (result.map(|summary| Guided { summary, ms }), ms)
}

/// Ends a run: nothing runs any more, and a successful run's time joins the mean.
fn finish(shared: &Shared, ok: bool, ms: f64) {
    let mut state = shared.lock();
    state.running = false;
    if ok {
        state.mean_ms = Some(match state.mean_ms {
            None => ms,
            Some(mean) => mean + MEAN_WEIGHT * (ms - mean),
        });
    }
}

/// The tier's thread: waiting frames in arrival order until the tier is dropped.
fn serve(shared: &Shared, mut runner: Box<dyn GuidanceRunner>, metrics: &Metrics) {
    loop {
        let task = {
            let mut state = shared.lock();
            loop {
                if state.closed {
                    return;
                }
                match state.waiting.pop_front() {
                    // Nobody waits for it, or it would come too late: skipped, not run.
                    Some(t) if t.reply.is_closed() || Instant::now() >= t.give_up => continue,
                    Some(t) => {
                        state.running = true;
                        break t;
                    }
                    None => {
                        state = shared.wake.wait(state).unwrap_or_else(|e| e.into_inner());
                    }
                }
            }
        };
        let (result, ms) = run(runner.as_mut(), &task.frame);
        finish(shared, result.is_ok(), ms);
        metrics.observe_stage("guidance_tier", ms);
        let _ = task.reply.send(result);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::time::Duration;

    fn summary() -> GuidanceSummary {
        GuidanceSummary {
            lane_pixel_fraction: 0.02,
            lane_count: 2,
            clustered: true,
            coverage_left: 0.01,
            coverage_right: 0.01,
            nearest_left_offset: Some(0.2),
            nearest_right_offset: Some(0.2),
            mask_width: 512,
            mask_height: 256,
        }
    }

    /// Takes frames only while the gate is open; counts the frames it ran.
    struct Gated {
        open: Arc<(Mutex<bool>, Condvar)>,
        ran: Arc<AtomicUsize>,
        panic_on: Option<u32>,
    }

    impl GuidanceRunner for Gated {
        fn summarise(&mut self, frame: &RgbImage) -> Result<GuidanceSummary, ItemError> {
            let (lock, cv) = &*self.open;
            let mut open = lock.lock().unwrap();
            while !*open {
                open = cv.wait(open).unwrap();
            }
            drop(open);
            self.ran.fetch_add(1, Ordering::SeqCst);
            if Some(frame.width()) == self.panic_on {
                panic!("the test runner panics on this frame");
            }
            Ok(summary())
        }
    }

    struct Harness {
        tier: GuidanceTier,
        open: Arc<(Mutex<bool>, Condvar)>,
        ran: Arc<AtomicUsize>,
    }

    impl Harness {
        fn new(open: bool, panic_on: Option<u32>) -> Self {
            Self::with_warm_up(open, panic_on, None)
        }

        fn with_warm_up(open: bool, panic_on: Option<u32>, warm_up: Option<RgbImage>) -> Self {
            let gate = Arc::new((Mutex::new(open), Condvar::new()));
            let ran = Arc::new(AtomicUsize::new(0));
            let runner = Gated {
                open: Arc::clone(&gate),
                ran: Arc::clone(&ran),
                panic_on,
            };
            let metrics = Arc::new(Metrics::new(1));
            Harness {
                tier: GuidanceTier::start(Box::new(runner), 1, metrics, warm_up).unwrap(),
                open: gate,
                ran,
            }
        }

        /// The tier's answer for a frame `width` pixels wide, due far ahead.
        fn answer(&self, width: u32) -> GuidedResult {
            let frame = frame(width);
            self.tier
                .submit(frame, far())
                .unwrap()
                .blocking_recv()
                .unwrap()
        }

        fn open(&self) {
            *self.open.0.lock().unwrap() = true;
            self.open.1.notify_all();
        }
    }

    fn frame(width: u32) -> Arc<RgbImage> {
        Arc::new(RgbImage::new(width, 4))
    }

    fn far() -> Instant {
        Instant::now() + Duration::from_secs(600)
    }

    #[test]
    fn before_its_first_run_the_tier_takes_one_frame_at_a_time() {
        let h = Harness::new(false, None);
        let first = h
            .tier
            .submit(frame(4), far())
            .expect("an idle tier takes the probe");
        assert!(
            h.tier.submit(frame(4), far()).is_none(),
            "cost unknown: no second frame"
        );
        h.open();
        let got = first.blocking_recv().unwrap().unwrap();
        assert_eq!(got.summary, summary());
        assert!(h.tier.expected_ms().is_some());
        assert_eq!(h.ran.load(Ordering::SeqCst), 1);
    }

    #[test]
    fn the_warm_up_teaches_the_mean_before_the_tier_takes_any_frame() {
        let h = Harness::with_warm_up(true, None, Some(warm_up_frame()));
        assert!(
            h.tier.expected_ms().is_some(),
            "learnt before start returned"
        );
        assert_eq!(h.ran.load(Ordering::SeqCst), 1);
        let r = h.tier.submit(frame(4), far()).expect("a known, short mean");
        assert!(r.blocking_recv().unwrap().is_ok());
    }

    #[test]
    fn a_frame_that_cannot_be_done_by_its_give_up_time_is_not_taken() {
        let h = Harness::new(true, None);
        h.answer(4).unwrap();
        // Now the mean is known (microseconds): a give-up time already past is refused, a
        // far one taken.
        assert!(h.tier.submit(frame(4), Instant::now()).is_none());
        assert!(h.tier.reserve(Instant::now()).is_none());
        assert!(h.tier.reserve(far()).is_some());
        // A mean of a minute refuses a give-up time a second away.
        h.tier.shared.lock().mean_ms = Some(60_000.0);
        assert!(h
            .tier
            .submit(frame(4), Instant::now() + Duration::from_secs(1))
            .is_none());
        assert!(h
            .tier
            .submit(frame(4), Instant::now() + Duration::from_secs(90))
            .is_some());
    }

    #[test]
    fn the_queue_is_bounded() {
        let h = Harness::new(false, None);
        h.tier.shared.lock().mean_ms = Some(1.0);
        let taken: Vec<_> = (0..QUEUE_CAPACITY + 3)
            .filter_map(|_| h.tier.submit(frame(4), far()))
            .collect();
        assert_eq!(taken.len(), QUEUE_CAPACITY);
        h.open();
        for r in taken {
            assert!(r.blocking_recv().unwrap().is_ok());
        }
    }

    #[test]
    fn a_place_held_while_decoding_counts_ahead_and_is_freed_when_dropped() {
        let h = Harness::new(true, None);
        h.tier.shared.lock().mean_ms = Some(1000.0);
        let soon = || Instant::now() + Duration::from_millis(1500);
        let place = h.tier.reserve(soon()).expect("one second of work fits");
        assert!(
            h.tier.reserve(soon()).is_none(),
            "a second would end after 2 s"
        );
        drop(place);
        let place = h.tier.reserve(soon()).expect("the place was freed");
        assert!(place.submit(frame(4)).blocking_recv().unwrap().is_ok());
        assert_eq!(h.tier.shared.lock().reserved, 0);
    }

    #[test]
    fn frames_nobody_waits_for_are_not_counted_ahead() {
        let mut state = State {
            mean_ms: Some(1000.0),
            ..State::default()
        };
        let mut receivers = Vec::new();
        for _ in 0..3 {
            let (reply, answer) = oneshot::channel();
            state.waiting.push_back(Task {
                frame: frame(4),
                give_up: far(),
                reply,
            });
            receivers.push(answer);
        }
        let now = Instant::now();
        let give_up = now + Duration::from_millis(3500);
        // Three ahead and the new one: 4 s, past the give-up.
        assert!(!state.can_take(now, give_up));
        // One of them abandoned: 3 s, in time, and the abandoned one is gone from the queue.
        drop(receivers.remove(1));
        assert!(state.can_take(now, give_up));
        assert_eq!(state.waiting.len(), 2);
    }

    #[test]
    fn frames_nobody_waits_for_are_skipped_not_run() {
        let h = Harness::new(false, None);
        h.tier.shared.lock().mean_ms = Some(1.0);
        let kept = h.tier.submit(frame(4), far()).unwrap();
        let left = h.tier.submit(frame(4), far()).unwrap();
        let last = h.tier.submit(frame(4), far()).unwrap();
        drop(left);
        h.open();
        assert!(kept.blocking_recv().unwrap().is_ok());
        assert!(last.blocking_recv().unwrap().is_ok());
        assert_eq!(h.ran.load(Ordering::SeqCst), 2);
    }

    #[test]
    fn a_panic_is_an_error_for_that_frame_and_the_tier_goes_on() {
        let h = Harness::new(true, Some(7));
        let bad = h.answer(7);
        assert!(matches!(bad, Err(ItemError::Model(_))), "{bad:?}");
        assert!(h.answer(4).is_ok());
    }

    #[test]
    fn dropping_the_tier_answers_what_waits_and_stops_its_thread() {
        let h = Harness::new(false, None);
        h.tier.shared.lock().mean_ms = Some(1.0);
        let waiting = h.tier.submit(frame(4), far()).unwrap();
        let Harness { tier, open, .. } = h;
        // The first frame may already be in the runner: open the gate as the tier goes.
        let opener = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            *open.0.lock().unwrap() = true;
            open.1.notify_all();
        });
        drop(tier);
        opener.join().unwrap();
        // Either run before the drop or dropped unrun: answered or closed, never left hanging.
        let _ = waiting.blocking_recv();
    }
}
