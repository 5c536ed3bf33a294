//! `--vehicles N --hz H`: N independent vehicle streams, each sending its clip's frames in
//! order every 1/H s (open loop, staggered starts), with `vehicle_id` (`vehicle-<n>`) and the
//! frame's intended send time (unix seconds) as `timestamp`. What a fleet back end forwarding its vehicles looks like to the service.
//!
//! Staleness is what a vehicle cares about: at each instant, the age of its newest answered
//! frame (now minus that frame's send time; before its first answer, the time since its first
//! frame). It is sampled every 50 ms over the run for every vehicle and pooled.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use serde::Serialize;
use serde_json::Value;
use tokio::sync::Semaphore;

use crate::generator::StatusClass;

pub struct StreamPlan {
    pub target: String,
    pub vehicles: usize,
    pub hz: f64,
    pub duration: Duration,
    pub max_in_flight: usize,
    pub api_key: Option<String>,
    pub drain: Duration,
    pub client_timeout: Duration,
}

/// One frame's fate.
struct Frame {
    vehicle: usize,
    /// Intended send time, s after the start.
    sent_s: f64,
    /// When the answer arrived, s after the start (`None`: no answer).
    answered_s: Option<f64>,
    class: StatusClass,
    /// For a 409: its problem type (superseded or stale-frame).
    conflict: Option<String>,
    degraded_reason: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct StreamReport {
    pub vehicles: usize,
    pub hz: f64,
    pub duration_s: f64,
    pub frames_scheduled: usize,
    pub frames_sent: usize,
    pub not_sent_client_saturated: usize,
    pub unfinished: usize,
    /// Frames by outcome: model, degraded (by reason), superseded, stale, 503, 504, …
    pub outcomes: BTreeMap<String, usize>,
    /// Degraded share of the answered frames.
    pub degraded_share: f64,
    /// Age of each vehicle's newest answered frame, sampled every 50 ms, ms.
    pub staleness_p50_ms: f64,
    pub staleness_p95_ms: f64,
    pub staleness_max_ms: f64,
    /// Latency of answered frames from their intended send time, ms.
    pub answer_p50_ms: f64,
    pub answer_p99_ms: f64,
    /// Each vehicle's own figures.
    pub per_vehicle: Vec<VehicleFigures>,
}

#[derive(Debug, Clone, Serialize)]
pub struct VehicleFigures {
    pub vehicle: usize,
    pub frames: usize,
    pub model: usize,
    pub degraded: usize,
    pub staleness_p50_ms: f64,
    pub staleness_p95_ms: f64,
    pub staleness_max_ms: f64,
}

pub async fn run(
    plan: &StreamPlan,
    clips: &[Vec<Value>],
    client: &reqwest::Client,
) -> StreamReport {
    let url = format!("{}/v1/predict", plan.target);
    let period = 1.0 / plan.hz;
    // Every vehicle's send times, staggered evenly over one period.
    let mut schedule: Vec<(f64, usize, usize)> = Vec::new();
    for v in 0..plan.vehicles {
        let offset = period * v as f64 / plan.vehicles as f64;
        let mut k = 0;
        while offset + k as f64 * period < plan.duration.as_secs_f64() {
            schedule.push((offset + k as f64 * period, v, k));
            k += 1;
        }
    }
    schedule.sort_by(|a, b| a.0.total_cmp(&b.0));
    let permits = Arc::new(Semaphore::new(plan.max_in_flight));
    let start = Instant::now() + Duration::from_millis(20);
    // Timestamps on the wall clock, as a vehicle's would be: a later run's frames are newer
    // than an earlier run's for the same vehicle ids (the server remembers answered frames).
    let clock_start = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
        + 0.020;
    let mut tasks = Vec::with_capacity(schedule.len());
    let mut not_sent = 0;
    for &(t, v, k) in &schedule {
        let intended = start + Duration::from_secs_f64(t);
        tokio::time::sleep_until(intended.into()).await;
        let Ok(permit) = Arc::clone(&permits).try_acquire_owned() else {
            not_sent += 1;
            continue;
        };
        let clip = &clips[v % clips.len()];
        let mut body = clip[k % clip.len()].clone();
        body["vehicle_id"] = Value::from(format!("vehicle-{v}"));
        body["timestamp"] = Value::from(clock_start + t);
        let mut request = client.post(&url).timeout(plan.client_timeout).json(&body);
        if let Some(key) = &plan.api_key {
            request = request.bearer_auth(key);
        }
        tasks.push(tokio::spawn(async move {
            let frame = send(request, v, t, start).await;
            drop(permit);
            frame
        }));
    }
    let sent = tasks.len();
    let drain_until = Instant::now() + plan.drain;
    let mut frames = Vec::with_capacity(sent);
    let mut unfinished = 0;
    for task in tasks {
        match tokio::time::timeout_at(drain_until.into(), task).await {
            Ok(Ok(f)) => frames.push(f),
            _ => unfinished += 1,
        }
    }
    report(plan, schedule.len(), sent, not_sent, unfinished, &frames)
}

async fn send(
    request: reqwest::RequestBuilder,
    vehicle: usize,
    sent_s: f64,
    start: Instant,
) -> Frame {
    let mut frame = Frame {
        vehicle,
        sent_s,
        answered_s: None,
        class: StatusClass::Transport,
        conflict: None,
        degraded_reason: None,
    };
    let Ok(response) = request.send().await else {
        return frame;
    };
    let status = response.status().as_u16();
    let Ok(body) = response.bytes().await else {
        return frame;
    };
    let at = start.elapsed().as_secs_f64();
    let json: Option<Value> = serde_json::from_slice(&body).ok();
    frame.class = StatusClass::of_answer(status, json.as_ref());
    match frame.class {
        StatusClass::Ok | StatusClass::Degraded => frame.answered_s = Some(at),
        _ => {}
    }
    if let Some(j) = &json {
        frame.degraded_reason = j["degraded_reason"].as_str().map(str::to_string);
        if status == 409 {
            frame.conflict = j["type"]
                .as_str()
                .map(|t| t.trim_start_matches("urn:lkalert:problem:").to_string());
        }
    }
    frame
}

fn report(
    plan: &StreamPlan,
    scheduled: usize,
    sent: usize,
    not_sent: usize,
    unfinished: usize,
    frames: &[Frame],
) -> StreamReport {
    let mut outcomes = BTreeMap::new();
    let mut latency = Histogram::<u64>::new_with_bounds(1, 3_600_000, 3).expect("valid bounds");
    for f in frames {
        let key = match (f.class, &f.conflict, &f.degraded_reason) {
            (StatusClass::Degraded, _, Some(reason)) => format!("degraded ({reason})"),
            (StatusClass::Ok, _, _) => "model".to_string(),
            (StatusClass::Superseded, Some(kind), _) => kind.clone(),
            (class, _, _) => class.label().to_string(),
        };
        *outcomes.entry(key).or_insert(0) += 1;
        if let Some(at) = f.answered_s {
            latency.saturating_record((((at - f.sent_s) * 1000.0) as u64).max(1));
        }
    }
    let answered = frames.iter().filter(|f| f.answered_s.is_some()).count();
    let degraded = frames
        .iter()
        .filter(|f| f.class == StatusClass::Degraded)
        .count();
    let mut staleness = Histogram::<u64>::new_with_bounds(1, 3_600_000, 3).expect("valid bounds");
    let mut per_vehicle = Vec::new();
    for v in 0..plan.vehicles {
        let mine: Vec<&Frame> = frames.iter().filter(|f| f.vehicle == v).collect();
        let h = vehicle_staleness(plan, &mine);
        staleness.add(&h).expect("same bounds");
        let q = |q: f64| {
            if h.is_empty() {
                0.0
            } else {
                h.value_at_quantile(q) as f64
            }
        };
        per_vehicle.push(VehicleFigures {
            vehicle: v,
            frames: mine.len(),
            model: mine.iter().filter(|f| f.class == StatusClass::Ok).count(),
            degraded: mine
                .iter()
                .filter(|f| f.class == StatusClass::Degraded)
                .count(),
            staleness_p50_ms: q(0.5),
            staleness_p95_ms: q(0.95),
            staleness_max_ms: h.max() as f64,
        });
    }
    let q = |h: &Histogram<u64>, q: f64| {
        if h.is_empty() {
            0.0
        } else {
            h.value_at_quantile(q) as f64
        }
    };
    StreamReport {
        vehicles: plan.vehicles,
        hz: plan.hz,
        duration_s: plan.duration.as_secs_f64(),
        frames_scheduled: scheduled,
        frames_sent: sent,
        not_sent_client_saturated: not_sent,
        unfinished,
        outcomes,
        degraded_share: degraded as f64 / answered.max(1) as f64,
        staleness_p50_ms: q(&staleness, 0.5),
        staleness_p95_ms: q(&staleness, 0.95),
        staleness_max_ms: staleness.max() as f64,
        answer_p50_ms: q(&latency, 0.5),
        answer_p99_ms: q(&latency, 0.99),
        per_vehicle,
    }
}

/// Every 50 ms from a vehicle's first frame to the end of the schedule: the age of its newest
/// answered frame (ms), or the time since its first frame before any answer.
fn vehicle_staleness(plan: &StreamPlan, mine: &[&Frame]) -> Histogram<u64> {
    let mut h = Histogram::<u64>::new_with_bounds(1, 3_600_000, 3).expect("valid bounds");
    let end = plan.duration.as_secs_f64();
    let Some(first) = mine.iter().map(|f| f.sent_s).reduce(f64::min) else {
        return h;
    };
    // (answer time, send time of the answered frame), in answer order.
    let mut answers: Vec<(f64, f64)> = mine
        .iter()
        .filter_map(|f| f.answered_s.map(|at| (at, f.sent_s)))
        .collect();
    answers.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut newest: Option<f64> = None;
    let mut next = 0;
    let samples = ((end - first) / 0.05 + 1e-9).floor() as usize + 1;
    for i in 0..samples {
        let t = first + i as f64 * 0.05;
        while next < answers.len() && answers[next].0 <= t {
            newest = Some(newest.map_or(answers[next].1, |n: f64| n.max(answers[next].1)));
            next += 1;
        }
        let age = t - newest.unwrap_or(first);
        h.saturating_record(((age * 1000.0) as u64).max(1));
    }
    h
}

/// The server's counter deltas against the client's counts of the same frames.
pub fn compare(
    before: &crate::scrape::Scrape,
    after: &crate::scrape::Scrape,
    r: &StreamReport,
) -> Vec<crate::scrape::Check> {
    let delta =
        |name: &str, labels: &[(&str, &str)]| after.sum(name, labels) - before.sum(name, labels);
    let count = |key: &str| r.outcomes.get(key).copied().unwrap_or(0) as f64;
    let degraded: usize = r
        .outcomes
        .iter()
        .filter(|(k, _)| k.starts_with("degraded"))
        .map(|(_, n)| *n)
        .sum();
    let degraded = degraded as f64;
    [
        (
            "superseded frames",
            count("superseded"),
            delta("lkalert_stream_frames_total", &[("outcome", "superseded")]),
        ),
        (
            "stale frames",
            count("stale-frame"),
            delta("lkalert_stream_frames_total", &[("outcome", "stale")]),
        ),
        (
            "model answers",
            count("model"),
            delta("lkalert_answers_total", &[("path", "model")]),
        ),
        (
            "degraded answers",
            degraded,
            delta("lkalert_answers_total", &[("path", "can_rule")]),
        ),
    ]
    .into_iter()
    .map(|(what, want, got)| crate::scrape::Check::exact(what.to_string(), want, got))
    .collect()
}

pub fn print(r: &StreamReport) {
    println!(
        "{} vehicles at {} Hz for {:.0} s: {} frames scheduled, {} sent, {} not sent (client saturated), {} unanswered at drain",
        r.vehicles, r.hz, r.duration_s, r.frames_scheduled, r.frames_sent, r.not_sent_client_saturated, r.unfinished
    );
    let outcomes: Vec<String> = r.outcomes.iter().map(|(k, n)| format!("{k} {n}")).collect();
    println!("  outcomes: {}", outcomes.join(", "));
    println!(
        "  staleness (age of each vehicle's newest answered frame, sampled every 50 ms): p50 {:.0} ms, p95 {:.0} ms, max {:.0} ms",
        r.staleness_p50_ms, r.staleness_p95_ms, r.staleness_max_ms
    );
    println!(
        "  answers: p50 {:.0} ms, p99 {:.0} ms from the intended send; degraded share {:.1} %",
        r.answer_p50_ms,
        r.answer_p99_ms,
        100.0 * r.degraded_share
    );
    let mut worst: Vec<&VehicleFigures> = r.per_vehicle.iter().collect();
    worst.sort_by(|a, b| b.staleness_max_ms.total_cmp(&a.staleness_max_ms));
    let shown: Vec<String> = worst
        .iter()
        .take(3)
        .map(|v| {
            format!(
                "vehicle-{} (max {:.0} ms, p95 {:.0} ms; {} model, {} degraded of {})",
                v.vehicle, v.staleness_max_ms, v.staleness_p95_ms, v.model, v.degraded, v.frames
            )
        })
        .collect();
    println!("  stalest vehicles: {}", shown.join("; "));
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> StreamPlan {
        StreamPlan {
            target: String::new(),
            vehicles: 1,
            hz: 2.0,
            duration: Duration::from_secs(2),
            max_in_flight: 1,
            api_key: None,
            drain: Duration::ZERO,
            client_timeout: Duration::from_secs(1),
        }
    }

    fn frame(sent_s: f64, answered_s: Option<f64>) -> Frame {
        Frame {
            vehicle: 0,
            sent_s,
            answered_s,
            class: if answered_s.is_some() {
                StatusClass::Ok
            } else {
                StatusClass::Superseded
            },
            conflict: None,
            degraded_reason: None,
        }
    }

    #[test]
    fn staleness_is_the_age_of_the_newest_answered_frame() {
        // Frames at 0, 0.5, 1.0, 1.5; answered 0.2 s after sending, except 1.0 (superseded).
        let frames = [
            frame(0.0, Some(0.2)),
            frame(0.5, Some(0.7)),
            frame(1.0, None),
            frame(1.5, Some(1.7)),
        ];
        let refs: Vec<&Frame> = frames.iter().collect();
        let h = vehicle_staleness(&plan(), &refs);
        // 41 samples from 0 to 2 s. Ages: 0..0.2 since the first frame, then 0.2..0.7 since
        // frame 0, 0.2..1.2 since frame 0.5 (the superseded one answers nothing), 0.2..0.5.
        assert_eq!(h.len(), 41);
        assert!((h.max() as f64 - 1200.0).abs() <= 60.0, "{}", h.max());
        assert!(h.value_at_quantile(0.5) >= 300 && h.value_at_quantile(0.5) <= 600);
    }
}
