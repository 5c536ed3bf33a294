use std::sync::Mutex;

use super::*;

const SMOOTH: Smoothing = Smoothing {
    window_s: 1.5,
    on: 0.6,
    off: 0.4,
};

/// A queue where every frame stays queued until withdrawn: (key, request id).
#[derive(Default)]
struct FakeQueue {
    queued: Mutex<Vec<(u64, Uuid)>>,
    withdrawn: Mutex<Vec<(Uuid, JobError)>>,
}

impl FakeQueue {
    fn start(&self, id: Uuid) {
        self.queued.lock().unwrap().retain(|q| q.1 != id);
    }
}

/// The place every withdrawn frame had.
fn place() -> Instant {
    static PLACE: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
    *PLACE.get_or_init(Instant::now)
}

impl Withdraw for FakeQueue {
    fn withdraw(&self, key: u64, why: JobError) -> Option<Instant> {
        let mut q = self.queued.lock().unwrap();
        let at = q.iter().position(|q| q.0 == key)?;
        let (_, request_id) = q.remove(at);
        self.withdrawn.lock().unwrap().push((request_id, why));
        Some(place())
    }
}

fn streams(max_vehicles: usize, idle: Duration) -> Arc<Streams> {
    Arc::new(Streams::new(
        SMOOTH,
        max_vehicles,
        idle,
        Arc::new(Metrics::new(8)),
    ))
}

fn frame(vehicle: &str, timestamp: f64) -> StreamFrame {
    StreamFrame {
        vehicle: vehicle.into(),
        timestamp,
        request_id: Uuid::new_v4(),
    }
}

fn enter(s: &Arc<Streams>, q: &FakeQueue, f: &StreamFrame) -> Result<Ticket, StreamRefusal> {
    enter_at(s, q, f).map(|(_, t)| t)
}

/// Also returns the place `submit` was handed.
fn enter_at(
    s: &Arc<Streams>,
    q: &FakeQueue,
    f: &StreamFrame,
) -> Result<(Option<Instant>, Ticket), StreamRefusal> {
    s.enter(f.clone(), q, |place, key| {
        q.queued.lock().unwrap().push((key, f.request_id));
        place
    })
}

#[test]
fn a_newer_frame_supersedes_the_queued_one() {
    let (s, q) = (streams(10, Duration::from_secs(60)), FakeQueue::default());
    let old = frame("v", 1.0);
    let _old_ticket = enter(&s, &q, &old).unwrap();
    let new = frame("v", 1.5);
    let (inherited, _new_ticket) = enter_at(&s, &q, &new).unwrap();
    // The new frame takes the old one's place in the queue.
    assert_eq!(inherited, Some(place()));
    let withdrawn = q.withdrawn.lock().unwrap().clone();
    assert_eq!(
        withdrawn,
        [(
            old.request_id,
            JobError::Superseded {
                by: new.request_id,
                timestamp: 1.5
            }
        )]
    );
    // Another vehicle's frames are not touched.
    let _other = enter(&s, &q, &frame("w", 0.5)).unwrap();
    assert_eq!(q.withdrawn.lock().unwrap().len(), 1);
}

#[test]
fn a_started_frame_runs_on_and_the_newer_one_waits_behind_it() {
    let (s, q) = (streams(10, Duration::from_secs(60)), FakeQueue::default());
    let old = frame("v", 1.0);
    let old_ticket = enter(&s, &q, &old).unwrap();
    q.start(old.request_id);
    let new = frame("v", 1.5);
    let (inherited, new_ticket) = enter_at(&s, &q, &new).unwrap();
    assert!(q.withdrawn.lock().unwrap().is_empty());
    assert_eq!(inherited, None, "nothing to inherit from a started frame");
    // The old one's answer arrives first; the newer one still waits and is then answered.
    old_ticket.answered(0.2);
    let later = new_ticket.answered(0.4);
    assert_eq!(later.frames, 2);
}

#[test]
fn older_frames_are_refused_and_equal_timestamps_resend() {
    let (s, q) = (streams(10, Duration::from_secs(60)), FakeQueue::default());
    let waiting = frame("v", 2.0);
    let waiting_ticket = enter(&s, &q, &waiting).unwrap();
    // Older than the waiting one: superseded at once, by it.
    let err = enter(&s, &q, &frame("v", 1.0)).err().unwrap();
    assert_eq!(
        err,
        StreamRefusal::Superseded {
            by: waiting.request_id,
            timestamp: 2.0
        }
    );
    q.start(waiting.request_id);
    waiting_ticket.answered(0.9);
    // Older than the newest answered: stale.
    let err = enter(&s, &q, &frame("v", 1.9)).err().unwrap();
    assert_eq!(
        err,
        StreamRefusal::Stale {
            newest_answered: 2.0
        }
    );
    // The same timestamp again (a resend) is taken, and counts once in the smoothing.
    let resend = enter(&s, &q, &frame("v", 2.0)).unwrap();
    assert_eq!(resend.answered(0.5).frames, 1);
}

#[test]
fn a_frame_that_ends_without_an_answer_stops_waiting() {
    let (s, q) = (streams(10, Duration::from_secs(60)), FakeQueue::default());
    let first = frame("v", 3.0);
    let ticket = enter(&s, &q, &first).unwrap();
    q.start(first.request_id);
    drop(ticket); // 504, error, or the client left
                  // An older frame is now neither superseded by it nor stale (nothing was answered).
    let older = enter(&s, &q, &frame("v", 2.0));
    assert!(older.is_ok());
}

#[test]
fn state_is_bounded_by_the_cap_and_idle_expiry() {
    let s = streams(1000, Duration::from_secs(3600));
    let q = FakeQueue::default();
    for i in 0..5000 {
        let t = enter(&s, &q, &frame(&format!("veh-{i}"), 1.0)).unwrap();
        q.start(t.frame().request_id);
        t.answered(0.3);
        assert!(s.len() <= 1000);
    }
    let m = &s.metrics;
    assert!(m.streams_expired.with_label_values(&["capacity"]).get() >= 4000);
    assert_eq!(m.streams_active.get() as usize, s.len());
    // The most recent vehicle survives eviction; one of the first does not.
    assert!(s.lock().vehicles.contains_key("veh-4999"));
    assert!(!s.lock().vehicles.contains_key("veh-0"));

    // Idle vehicles are forgotten (expiry 0: every vehicle is idle at once).
    let s = streams(1000, Duration::ZERO);
    let t = enter(&s, &q, &frame("a", 1.0)).unwrap();
    q.start(t.frame().request_id);
    t.answered(0.3);
    let _b = enter(&s, &q, &frame("b", 1.0)).unwrap();
    assert!(!s.lock().vehicles.contains_key("a"));
    assert_eq!(
        s.metrics.streams_expired.with_label_values(&["idle"]).get(),
        1
    );
}

#[test]
fn a_request_id_used_twice_does_not_confuse_the_streams() {
    let (s, q) = (streams(10, Duration::from_secs(60)), FakeQueue::default());
    let first = frame("v", 1.0);
    let first_ticket = enter(&s, &q, &first).unwrap();
    // A client reusing its request id for the next frame.
    let again = StreamFrame {
        timestamp: 1.5,
        ..first.clone()
    };
    let again_ticket = enter(&s, &q, &again).unwrap();
    assert_eq!(q.withdrawn.lock().unwrap().len(), 1);
    // The withdrawn frame's ticket ends without an answer: the newer frame still waits, so an
    // older frame is superseded by it.
    drop(first_ticket);
    let err = enter(&s, &q, &frame("v", 1.2)).err().unwrap();
    assert!(matches!(err, StreamRefusal::Superseded { timestamp, .. } if timestamp == 1.5));
    drop(again_ticket);
}
