//! Per-vehicle streams: the newest frame of a vehicle wins, and its answers are smoothed.
//!
//! A fleet back end forwards each vehicle's frames as they come (2 Hz); an answer about a frame
//! that a newer frame of the same vehicle has replaced is worth nothing, and computing it delays
//! everyone. So, for requests that name a `vehicle_id` (those without one are independent, as
//! before), keyed by the frame's `timestamp` (arrival time when it gives none):
//!
//! - a frame entering the queue while an older frame of its vehicle still waits there takes
//!   its place: the older one is answered at once, 409 `superseded`, and never computed (one
//!   that a worker has already started runs to its end);
//! - a frame older than one still waiting, or older than the newest answered one, is refused
//!   the same way (409 `superseded` / `stale-frame`) before it is queued;
//! - each answer carries the vehicle's smoothed probability and alert state
//!   ([`crate::model::smoothing::Smoother`]).
//!
//! State is bounded: at most `max_vehicles` vehicles, each with at most
//! [`crate::model::smoothing::MAX_FRAMES`] frames; a vehicle not heard from for `idle` is forgotten, and at the
//! cap the least recently seen go first. Both are counted in metrics.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use uuid::Uuid;

use crate::model::smoothing::Smoother;
pub use crate::model::smoothing::{Smoothed, Smoothing};
use crate::server::engine::{Engine, JobError};
use crate::server::metrics::Metrics;

/// Why a frame of a stream was not queued.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum StreamRefusal {
    /// A newer frame of the vehicle is already waiting.
    #[error("a newer frame of this vehicle (timestamp {timestamp}) is already waiting")]
    Superseded { by: Uuid, timestamp: f64 },
    /// A newer frame of the vehicle has already been answered.
    #[error("this vehicle's frame at {newest_answered} has already been answered")]
    Stale { newest_answered: f64 },
}

/// Where a frame stands in its vehicle's stream.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamFrame {
    pub vehicle: String,
    pub timestamp: f64,
    pub request_id: Uuid,
}

struct Waiting {
    timestamp: f64,
    request_id: Uuid,
    /// The server's key of the queued job (request ids come from clients, need not be unique).
    key: u64,
}

/// What takes a queued frame back out: the engine (a fake in tests).
pub trait Withdraw {
    /// Answers the queued job of `key` with `why` and returns its place in the queue; `None`
    /// if it is no longer queued.
    fn withdraw(&self, key: u64, why: JobError) -> Option<Instant>;
}

impl Withdraw for Engine {
    fn withdraw(&self, key: u64, why: JobError) -> Option<Instant> {
        Engine::withdraw(self, key, why)
    }
}

/// A frame entered in its stream. Dropped without [`Ticket::answered`] (refused later, late,
/// failed, or its client left), the frame stops waiting.
pub struct Ticket {
    streams: Arc<Streams>,
    frame: StreamFrame,
    key: u64,
    answered: bool,
}

impl Ticket {
    pub fn frame(&self) -> &StreamFrame {
        &self.frame
    }

    /// Records the frame's answer; the vehicle's smoothed state after it.
    pub fn answered(mut self, probability: f32) -> Smoothed {
        self.answered = true;
        self.streams.answered(&self.frame, self.key, probability)
    }
}

impl Drop for Ticket {
    fn drop(&mut self) {
        if !self.answered {
            self.streams.left(&self.frame, self.key);
        }
    }
}

#[derive(Default)]
struct Vehicle {
    last_seen: Option<Instant>,
    /// The newest frame queued and not yet answered.
    waiting: Option<Waiting>,
    newest_answered: Option<f64>,
    smoother: Smoother,
}

struct Registry {
    vehicles: HashMap<String, Vehicle>,
    last_sweep: Instant,
}

pub struct Streams {
    registry: Mutex<Registry>,
    /// Keys for the frames entered.
    next_key: std::sync::atomic::AtomicU64,
    smoothing: Smoothing,
    max_vehicles: usize,
    idle: Duration,
    metrics: Arc<Metrics>,
}

impl Streams {
    pub fn new(
        smoothing: Smoothing,
        max_vehicles: usize,
        idle: Duration,
        metrics: Arc<Metrics>,
    ) -> Self {
        Streams {
            registry: Mutex::new(Registry {
                vehicles: HashMap::new(),
                last_sweep: Instant::now(),
            }),
            next_key: std::sync::atomic::AtomicU64::new(0),
            smoothing,
            max_vehicles: max_vehicles.max(1),
            idle,
            metrics,
        }
    }

    pub fn smoothing(&self) -> Smoothing {
        self.smoothing
    }

    // Every update under the lock is complete before the next can start; a panic elsewhere
    // cannot leave a half-written vehicle, so a poisoned lock is still usable.
    fn lock(&self) -> MutexGuard<'_, Registry> {
        self.registry.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Vehicles with state.
    pub fn len(&self) -> usize {
        self.lock().vehicles.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Enters `frame` in its stream and, if it may be queued, calls `submit` (which queues it)
    /// under the stream's lock, so a newer frame arriving at the same moment finds it queued.
    /// An older frame of the vehicle still queued is answered `Superseded` through `queue`,
    /// and its place in the queue is handed to `submit`: the vehicle keeps its place in line
    /// (otherwise each replacement, due later, would go to the back, and a vehicle sending
    /// faster than the queue drains could be passed over again and again). `submit` also gets
    /// the key to queue the frame's job under, which `queue.withdraw` finds it by.
    pub fn enter<R>(
        self: &Arc<Self>,
        frame: StreamFrame,
        queue: &dyn Withdraw,
        submit: impl FnOnce(Option<Instant>, u64) -> R,
    ) -> Result<(R, Ticket), StreamRefusal> {
        let key = self
            .next_key
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let mut r = self.lock();
        self.maybe_sweep(&mut r);
        if !r.vehicles.contains_key(&frame.vehicle) {
            self.make_room(&mut r);
        }
        let vehicle = r.vehicles.entry(frame.vehicle.clone()).or_default();
        vehicle.last_seen = Some(Instant::now());
        if let Some(newest) = vehicle.newest_answered {
            if frame.timestamp < newest {
                self.publish(&r);
                drop(r);
                self.count("stale");
                return Err(StreamRefusal::Stale {
                    newest_answered: newest,
                });
            }
        }
        let mut place = None;
        if let Some(w) = &vehicle.waiting {
            // Equal timestamps: the later arrival wins (a resend replaces the original).
            if frame.timestamp < w.timestamp {
                let refusal = StreamRefusal::Superseded {
                    by: w.request_id,
                    timestamp: w.timestamp,
                };
                self.publish(&r);
                drop(r);
                self.count("superseded");
                return Err(refusal);
            }
            let why = JobError::Superseded {
                by: frame.request_id,
                timestamp: frame.timestamp,
            };
            // None when a worker already started it: it runs to its end.
            place = queue.withdraw(w.key, why);
            if place.is_some() {
                self.count("superseded");
            }
        }
        vehicle.waiting = Some(Waiting {
            timestamp: frame.timestamp,
            request_id: frame.request_id,
            key,
        });
        let submitted = submit(place, key);
        self.publish(&r);
        drop(r);
        self.count("entered");
        let ticket = Ticket {
            streams: Arc::clone(self),
            frame,
            key,
            answered: false,
        };
        Ok((submitted, ticket))
    }

    /// Records the answer to `frame` and returns its vehicle's smoothed state.
    fn answered(&self, frame: &StreamFrame, key: u64, probability: f32) -> Smoothed {
        let mut r = self.lock();
        if !r.vehicles.contains_key(&frame.vehicle) {
            // Forgotten while the frame ran (idle expiry or the cap): starts afresh.
            self.make_room(&mut r);
        }
        let vehicle = r.vehicles.entry(frame.vehicle.clone()).or_default();
        vehicle.last_seen = Some(Instant::now());
        if vehicle.waiting.as_ref().is_some_and(|w| w.key == key) {
            vehicle.waiting = None;
        }
        vehicle.newest_answered = Some(
            vehicle
                .newest_answered
                .map_or(frame.timestamp, |t| t.max(frame.timestamp)),
        );
        let smoothed = vehicle
            .smoother
            .add(&self.smoothing, frame.timestamp, probability);
        self.publish(&r);
        smoothed
    }

    /// `frame` ended without an answer (refused, late, failed): it no longer waits.
    fn left(&self, frame: &StreamFrame, key: u64) {
        let mut r = self.lock();
        if let Some(vehicle) = r.vehicles.get_mut(&frame.vehicle) {
            if vehicle.waiting.as_ref().is_some_and(|w| w.key == key) {
                vehicle.waiting = None;
            }
        }
    }

    fn count(&self, outcome: &str) {
        self.metrics
            .stream_frames
            .with_label_values(&[outcome])
            .inc();
    }

    fn publish(&self, r: &Registry) {
        self.metrics.streams_active.set(r.vehicles.len() as i64);
    }

    /// Forgets idle vehicles, at most every `idle / 4` (and every 10 s at most).
    fn maybe_sweep(&self, r: &mut Registry) {
        let every = (self.idle / 4).min(Duration::from_secs(10));
        if r.last_sweep.elapsed() < every {
            return;
        }
        r.last_sweep = Instant::now();
        self.expire_idle(r);
    }

    fn expire_idle(&self, r: &mut Registry) {
        let idle = self.idle;
        let before = r.vehicles.len();
        r.vehicles
            .retain(|_, v| v.waiting.is_some() || v.last_seen.is_none_or(|t| t.elapsed() < idle));
        let expired = before - r.vehicles.len();
        if expired > 0 {
            self.metrics
                .streams_expired
                .with_label_values(&["idle"])
                .inc_by(expired as u64);
        }
    }

    /// Makes room for one more vehicle: idle ones first, then the least recently seen
    /// sixteenth of the rest (so a stream of new ids at the cap costs one scan per sixteenth).
    fn make_room(&self, r: &mut Registry) {
        if r.vehicles.len() < self.max_vehicles {
            return;
        }
        self.expire_idle(r);
        if r.vehicles.len() < self.max_vehicles {
            return;
        }
        // Vehicles with a frame waiting go last (their frame could no longer be superseded).
        let mut by_age: Vec<((bool, Option<Instant>), String)> = r
            .vehicles
            .iter()
            .map(|(k, v)| ((v.waiting.is_some(), v.last_seen), k.clone()))
            .collect();
        let evict = (by_age.len() / 16).max(1);
        by_age.select_nth_unstable_by_key(evict - 1, |(seen, _)| *seen);
        for (_, key) in &by_age[..evict] {
            r.vehicles.remove(key);
        }
        self.metrics
            .streams_expired
            .with_label_values(&["capacity"])
            .inc_by(evict as u64);
    }
}

#[cfg(test)]
mod tests;
