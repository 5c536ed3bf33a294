//! The open-loop generator: arrivals follow a schedule fixed before the run, never the
//! answers, and latency counts from each request's *intended* send time. A slow server thus
//! shows up as latency (queueing included) instead of silently lowering the offered rate
//! (coordinated omission).

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use rand::{rngs::StdRng, Rng, SeedableRng};
use serde::Serialize;
use tokio::sync::Semaphore;

use crate::workload::Workload;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Arrival {
    /// Evenly spaced, 1/rate apart.
    Fixed,
    /// Exponential gaps with mean 1/rate (independent arrivals, like many vehicles).
    Poisson,
}

/// How a request (or a batch item) ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StatusClass {
    /// 200 from the model.
    Ok,
    /// 200 from the server's CAN rule (`"degraded": true`).
    Degraded,
    /// 409: a frame of a vehicle stream made worthless by a newer one (superseded, stale).
    Superseded,
    /// 503: refused (queue full, expected to miss its deadline, no worker, shutting down).
    Unavailable,
    /// 504: deadline exceeded.
    Timeout,
    Client4xx,
    Other,
    /// No HTTP answer (connection refused/reset, client timeout).
    Transport,
}

impl StatusClass {
    pub fn of(status: u16) -> Self {
        match status {
            200 => StatusClass::Ok,
            409 => StatusClass::Superseded,
            503 => StatusClass::Unavailable,
            504 => StatusClass::Timeout,
            400..=499 => StatusClass::Client4xx,
            _ => StatusClass::Other,
        }
    }

    /// The class of an answer with its JSON body (a prediction: model or degraded).
    pub fn of_answer(status: u16, prediction: Option<&serde_json::Value>) -> Self {
        match (Self::of(status), prediction) {
            (StatusClass::Ok, Some(p)) if p["degraded"] == true => StatusClass::Degraded,
            (class, _) => class,
        }
    }

    pub const ALL: [StatusClass; 8] = [
        StatusClass::Ok,
        StatusClass::Degraded,
        StatusClass::Superseded,
        StatusClass::Unavailable,
        StatusClass::Timeout,
        StatusClass::Client4xx,
        StatusClass::Other,
        StatusClass::Transport,
    ];

    pub fn label(self) -> &'static str {
        match self {
            StatusClass::Ok => "200",
            StatusClass::Degraded => "200 degraded",
            StatusClass::Superseded => "409",
            StatusClass::Unavailable => "503",
            StatusClass::Timeout => "504",
            StatusClass::Client4xx => "4xx",
            StatusClass::Other => "other",
            StatusClass::Transport => "transport error",
        }
    }
}

/// What to send and how.
pub struct Plan {
    pub target: String,
    pub rate: f64,
    pub arrival: Arrival,
    pub seed: u64,
    pub duration: Option<Duration>,
    pub requests: Option<usize>,
    pub max_in_flight: usize,
    /// Items per request; 1 posts `/v1/predict`, more post `/v1/predict/batch`.
    pub batch: usize,
    pub api_key: Option<String>,
    /// How long to wait for outstanding answers after the last send.
    pub drain: Duration,
    pub client_timeout: Duration,
}

impl Plan {
    pub fn route(&self) -> &'static str {
        if self.batch > 1 {
            "/v1/predict/batch"
        } else {
            "/v1/predict"
        }
    }
}

/// One answered call.
struct Outcome {
    status: Option<u16>,
    /// No connection could be made (the server was not accepting): the request never reached
    /// it, unlike a connection dropped with the request in flight.
    not_connected: bool,
    /// Class of each sample the call carried.
    items: Vec<StatusClass>,
    latency: Duration,
}

/// Counts and latencies of one run at one rate.
pub struct RunResult {
    pub rate: f64,
    pub scheduled: usize,
    pub sent: usize,
    /// Due while `max_in_flight` calls were outstanding: counted, never sent late.
    pub not_sent: usize,
    /// Calls by HTTP status (answered calls only).
    pub calls_by_code: BTreeMap<u16, usize>,
    pub calls_by_class: BTreeMap<StatusClass, usize>,
    pub samples_by: BTreeMap<StatusClass, usize>,
    pub samples_ok: usize,
    /// Calls whose answer did not arrive within the drain time (neither counted as answered).
    pub unfinished: usize,
    /// Transport errors where no connection could be made (the request never reached the
    /// server: e.g. its listener had closed).
    pub not_connected: usize,
    /// Latency of calls answered 200, µs, from their intended send time.
    pub latency_ok_us: Histogram<u64>,
    /// Latency of every answered call, µs.
    pub latency_all_us: Histogram<u64>,
    /// Latency of calls refused with 503, µs: a refusal should be fast.
    pub latency_refused_us: Histogram<u64>,
    /// First intended send to the last answer, s.
    pub elapsed_s: f64,
    /// First to last intended send, s.
    pub schedule_s: f64,
}

impl RunResult {
    pub fn count(&self, class: StatusClass) -> usize {
        self.calls_by_class.get(&class).copied().unwrap_or(0)
    }

    pub fn samples_by_class(&self, class: StatusClass) -> usize {
        self.samples_by.get(&class).copied().unwrap_or(0)
    }

    /// Answers given (the model's and degraded ones) per second.
    pub fn answered_sps(&self) -> f64 {
        (self.samples_ok + self.samples_by_class(StatusClass::Degraded)) as f64
            / self.elapsed_s.max(1e-9)
    }

    pub fn achieved_sps(&self) -> f64 {
        self.samples_ok as f64 / self.elapsed_s.max(1e-9)
    }
}

/// The intended send times, s after the start: fixed by the plan and the seed alone.
pub fn schedule(plan: &Plan) -> Vec<f64> {
    let mut rng = StdRng::seed_from_u64(plan.seed);
    let limit = plan
        .duration
        .map(|d| d.as_secs_f64())
        .unwrap_or(f64::INFINITY);
    let max = plan.requests.unwrap_or(usize::MAX);
    let mut times = Vec::new();
    let mut t = 0.0;
    while times.len() < max && t < limit {
        times.push(t);
        t += match plan.arrival {
            Arrival::Fixed => 1.0 / plan.rate,
            // Inverse-CDF sampling of Exp(rate); 1 - u keeps ln away from 0.
            Arrival::Poisson => -(1.0 - rng.random::<f64>()).ln() / plan.rate,
        };
    }
    times
}

pub async fn run(plan: &Plan, workload: &Workload, client: &reqwest::Client) -> RunResult {
    let times = schedule(plan);
    let url = format!("{}{}", plan.target, plan.route());
    let permits = Arc::new(Semaphore::new(plan.max_in_flight));
    // A short lead so the first intended time is not already in the past.
    let start = Instant::now() + Duration::from_millis(20);
    let mut tasks = Vec::with_capacity(times.len());
    let mut not_sent = 0;
    for (i, t) in times.iter().enumerate() {
        let intended = start + Duration::from_secs_f64(*t);
        tokio::time::sleep_until(intended.into()).await;
        let Ok(permit) = Arc::clone(&permits).try_acquire_owned() else {
            not_sent += 1;
            continue;
        };
        let body = if plan.batch > 1 {
            workload.batch(i, plan.batch)
        } else {
            workload.single(i)
        };
        let request = authorised(client.post(&url), plan.api_key.as_deref())
            .header("content-type", "application/json")
            .timeout(plan.client_timeout)
            .body(body);
        let batch = plan.batch;
        tasks.push(tokio::spawn(async move {
            let outcome = send(request, batch, intended).await;
            drop(permit);
            outcome
        }));
    }
    let sent = tasks.len();
    let drain_until = Instant::now() + plan.drain;
    let mut outcomes = Vec::with_capacity(sent);
    let mut unfinished = 0;
    for task in tasks {
        match tokio::time::timeout_at(drain_until.into(), task).await {
            Ok(Ok(o)) => outcomes.push(o),
            _ => unfinished += 1,
        }
    }
    let elapsed_s = start.elapsed().as_secs_f64();
    tally(plan, times, not_sent, unfinished, outcomes, elapsed_s)
}

fn authorised(request: reqwest::RequestBuilder, key: Option<&str>) -> reqwest::RequestBuilder {
    match key {
        Some(key) => request.bearer_auth(key),
        None => request,
    }
}

async fn send(request: reqwest::RequestBuilder, batch: usize, intended: Instant) -> Outcome {
    let transport = |latency, not_connected| Outcome {
        status: None,
        not_connected,
        items: vec![StatusClass::Transport; batch],
        latency,
    };
    let response = match request.send().await {
        Ok(r) => r,
        Err(e) => return transport(intended.elapsed(), e.is_connect()),
    };
    let status = response.status().as_u16();
    let body = response.bytes().await;
    let latency = intended.elapsed();
    let Ok(body) = body else {
        return transport(latency, false);
    };
    let call = StatusClass::of(status);
    let items = if batch > 1 && status == 200 {
        item_classes(&body, batch)
    } else if status == 200 {
        let parsed = serde_json::from_slice::<serde_json::Value>(&body).ok();
        vec![StatusClass::of_answer(status, parsed.as_ref()); batch]
    } else {
        vec![call; batch]
    };
    Outcome {
        status: Some(status),
        not_connected: false,
        items,
        latency,
    }
}

/// Each item's own status from a `BatchResponse`; an unreadable body counts as "other".
fn item_classes(body: &[u8], batch: usize) -> Vec<StatusClass> {
    let parsed: Option<Vec<StatusClass>> = serde_json::from_slice::<serde_json::Value>(body)
        .ok()
        .and_then(|v| {
            v["results"].as_array().map(|results| {
                results
                    .iter()
                    .map(|r| {
                        let status = r["status"].as_u64().unwrap_or(0) as u16;
                        StatusClass::of_answer(status, Some(&r["prediction"]))
                    })
                    .collect()
            })
        });
    match parsed {
        Some(items) if items.len() == batch => items,
        _ => vec![StatusClass::Other; batch],
    }
}

fn tally(
    plan: &Plan,
    times: Vec<f64>,
    not_sent: usize,
    unfinished: usize,
    outcomes: Vec<Outcome>,
    elapsed_s: f64,
) -> RunResult {
    let histogram =
        || Histogram::<u64>::new_with_bounds(1, 3_600_000_000, 3).expect("valid bounds");
    let mut r = RunResult {
        rate: plan.rate,
        scheduled: times.len(),
        sent: outcomes.len() + unfinished,
        not_sent,
        calls_by_code: BTreeMap::new(),
        calls_by_class: BTreeMap::new(),
        samples_by: BTreeMap::new(),
        samples_ok: 0,
        unfinished,
        not_connected: 0,
        latency_ok_us: histogram(),
        latency_all_us: histogram(),
        latency_refused_us: histogram(),
        elapsed_s,
        schedule_s: times.last().copied().unwrap_or(0.0),
    };
    for o in outcomes {
        r.not_connected += usize::from(o.not_connected);
        let us = (o.latency.as_micros() as u64).max(1);
        let class = match o.status {
            Some(code) => {
                *r.calls_by_code.entry(code).or_insert(0) += 1;
                r.latency_all_us.saturating_record(us);
                // A single request's class is its answer's (a 200 may be degraded).
                match o.items.as_slice() {
                    [only] => *only,
                    _ => StatusClass::of(code),
                }
            }
            None => StatusClass::Transport,
        };
        *r.calls_by_class.entry(class).or_insert(0) += 1;
        if class == StatusClass::Ok {
            r.latency_ok_us.saturating_record(us);
        }
        if class == StatusClass::Unavailable {
            r.latency_refused_us.saturating_record(us);
        }
        for item in o.items {
            *r.samples_by.entry(item).or_insert(0) += 1;
        }
    }
    r.samples_ok = r.samples_by_class(StatusClass::Ok);
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(arrival: Arrival, rate: f64) -> Plan {
        Plan {
            target: "http://127.0.0.1:1".into(),
            rate,
            arrival,
            seed: 7,
            duration: Some(Duration::from_secs(100)),
            requests: None,
            max_in_flight: 1,
            batch: 1,
            api_key: None,
            drain: Duration::ZERO,
            client_timeout: Duration::from_secs(1),
        }
    }

    #[test]
    fn fixed_arrivals_are_evenly_spaced_and_bounded() {
        let times = schedule(&plan(Arrival::Fixed, 4.0));
        assert_eq!(times.len(), 400);
        assert!((times[1] - 0.25).abs() < 1e-12);
        let mut p = plan(Arrival::Fixed, 4.0);
        p.requests = Some(3);
        assert_eq!(schedule(&p).len(), 3);
    }

    #[test]
    fn poisson_arrivals_have_the_asked_mean_rate_and_exponential_gaps() {
        let times = schedule(&plan(Arrival::Poisson, 50.0));
        // 100 s at 50/s: ~5000 arrivals, sd ~71.
        assert!((4700..5300).contains(&times.len()), "{}", times.len());
        let gaps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
        let mean = gaps.iter().sum::<f64>() / gaps.len() as f64;
        let var = gaps.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / gaps.len() as f64;
        // Exponential: sd equals the mean (a fixed schedule would have sd 0).
        assert!((var.sqrt() / mean - 1.0).abs() < 0.1, "{mean} {var}");
        assert_eq!(times, schedule(&plan(Arrival::Poisson, 50.0)), "seeded");
    }

    #[test]
    fn batch_items_take_their_own_status() {
        let body = br#"{"results":[{"status":200},{"status":503},{"status":200,"prediction":{"degraded":true}},{"status":409}]}"#;
        assert_eq!(
            item_classes(body, 4),
            vec![
                StatusClass::Ok,
                StatusClass::Unavailable,
                StatusClass::Degraded,
                StatusClass::Superseded
            ]
        );
        assert_eq!(item_classes(b"{}", 2), vec![StatusClass::Other; 2]);
    }
}
