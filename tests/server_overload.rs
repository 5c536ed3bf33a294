//! Overload, seen over HTTP with the controllable test pipeline: work that cannot be answered by
//! its deadline is refused at once (503 + Retry-After, before its frame is decoded), a cost
//! learnt too high cannot refuse everything for good, slow uploaders hold no queue place and
//! are bounded in memory, and a pool with no live worker refuses at once and fails `/healthz`.

mod server_support;

use std::time::Duration;

use lkalert::server::config::ServerConfig;
use serde_json::{json, Value};
use server_support::*;
use tokio::io::AsyncWriteExt;

fn one_worker() -> ServerConfig {
    ServerConfig {
        workers: 1,
        max_batch_size: 1,
        queue_capacity: 16,
        queue_high_water: 16,
        max_batch_items: 4,
        ..test_config()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn work_that_would_miss_its_deadline_is_refused_at_once() {
    let s = std::sync::Arc::new(TestServer::start(one_worker()).await);
    let sample = &samples(CLIP, 1)[0];
    // Teach the engine that a batch takes at least 400 ms (a sleep; a slower machine only
    // makes the estimate larger).
    *s.controls.batch_delay.lock().unwrap() = Duration::from_millis(400);
    let r = s.post_json("/v1/predict", &json_body(sample, "warm")).await;
    assert_eq!(r.status(), 200);

    // One running (held), two queued: a new request waits for ≥ 1.2 s of work.
    s.controls.hold();
    let send = |vehicle: &str| {
        let s = std::sync::Arc::clone(&s);
        let body = json_body(sample, vehicle);
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await.status().as_u16() })
    };
    let running = send("running");
    s.controls.wait_batches_started(2).await;
    let queued = [send("queued-1"), send("queued-2")];
    wait_until(|| s.server.state.engine.queue_occupancy() == 2).await;

    // Due in 500 ms: refused now. The frame is garbage: the 503 (not a 422) shows the refusal
    // came before decoding.
    let mut body = json_body(sample, "hopeless");
    body["deadline_ms"] = json!(500);
    body["frame"] = json!("!!! not even base64 !!!");
    let r = s.post_json("/v1/predict", &body).await;
    let retry_after: u64 = r.headers()["retry-after"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!(retry_after >= 1);
    let problem = expect_problem(r, 503, None).await;
    assert_eq!(problem["type"], "urn:lkalert:problem:overloaded");
    assert_eq!(problem["retry_after_s"], retry_after);

    // The same with time to spare is admitted.
    let mut patient = json_body(sample, "patient");
    patient["deadline_ms"] = json!(60_000);
    let patient = {
        let s = std::sync::Arc::clone(&s);
        tokio::spawn(async move { s.post_json("/v1/predict", &patient).await.status().as_u16() })
    };
    wait_until(|| s.server.state.engine.queue_occupancy() == 3).await;
    s.controls.release();
    assert_eq!(running.await.unwrap(), 200);
    for q in queued {
        assert_eq!(q.await.unwrap(), 200);
    }
    assert_eq!(patient.await.unwrap(), 200);
    let text = s.metrics().await;
    assert_eq!(
        metric(&text, "lkalert_refusals_total{reason=\"overloaded\"}"),
        1.0
    );
    assert_eq!(
        metric(&text, "lkalert_refusals_total{reason=\"invalid\"}"),
        0.0
    );
    // The hopeless request was never run.
    let run = s.controls.vehicles_run.lock().unwrap().clone();
    assert!(!run.contains(&Some("hopeless".into())), "{run:?}");
}

/// One request alone, from which the engine learns a batch's cost c; returns its round trip,
/// which is at least c.
async fn teach_cost(s: &TestServer, sample: &Sample) -> Duration {
    let started = std::time::Instant::now();
    let r = s.post_json("/v1/predict", &json_body(sample, "warm")).await;
    assert_eq!(r.status(), 200);
    started.elapsed()
}

/// With a latency factor, a request with all the time in the world is still refused once it
/// would wait more than that multiple of an idle service's time; one that would not is admitted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_latency_factor_refuses_long_waits_within_the_deadline() {
    let config = ServerConfig {
        max_latency_factor: 1.5,
        degraded: lkalert::server::degraded::DegradedMode::Never,
        ..one_worker()
    };
    let s = std::sync::Arc::new(TestServer::start(config).await);
    let sample = &samples(CLIP, 1)[0];
    *s.controls.batch_delay.lock().unwrap() = Duration::from_millis(300);
    let round_trip = teach_cost(&s, sample).await;
    let send = |vehicle: &str| {
        let s = std::sync::Arc::clone(&s);
        let mut body = json_body(sample, vehicle);
        body["deadline_ms"] = json!(60_000);
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await.status().as_u16() })
    };

    // One batch running (held) for longer than c, so nothing of it is expected to remain.
    s.controls.hold();
    let running = send("running");
    s.controls.wait_batches_started(2).await;
    tokio::time::sleep(round_trip * 2).await;
    // Nothing queued: expected in c, within 1.5 c: admitted.
    let second = send("second");
    wait_until(|| s.server.state.engine.queue_occupancy() == 1).await;
    // One batch ahead: expected in 2 c, over 1.5 c: refused, though its deadline is a minute.
    let mut body = json_body(sample, "third");
    body["deadline_ms"] = json!(60_000);
    let r = s.post_json("/v1/predict", &body).await;
    let problem = expect_problem(r, 503, None).await;
    assert_eq!(problem["type"], "urn:lkalert:problem:overloaded");
    let detail = problem["detail"].as_str().unwrap();
    assert!(detail.contains("latency target"), "{detail}");

    s.controls.release();
    assert_eq!(running.await.unwrap(), 200);
    assert_eq!(second.await.unwrap(), 200);
    let run = s.controls.vehicles_run.lock().unwrap().clone();
    assert!(!run.contains(&Some("third".into())), "{run:?}");
}

/// Where a batch costs the sum of its items, a queued request is not put in the batch of one
/// queued before it when that would delay the earlier one past the answer time it was
/// promised: it runs in the next batch.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_takes_in_only_what_keeps_its_promises() {
    let config = ServerConfig {
        max_batch_size: 4,
        ..one_worker()
    };
    let s = std::sync::Arc::new(TestServer::start(config).await);
    let sample = &samples(CLIP, 1)[0];
    // Each item takes c ≥ 500 ms, a batch of n about n·c.
    *s.controls.item_delay.lock().unwrap() = Duration::from_millis(500);
    let round_trip = teach_cost(&s, sample).await;
    let send = |vehicle: &str, deadline_ms: u64| {
        let s = std::sync::Arc::clone(&s);
        let mut body = json_body(sample, vehicle);
        body["deadline_ms"] = json!(deadline_ms);
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await.status().as_u16() })
    };

    // (round, batches started before it, the first request's deadline)
    for (round, before, first_deadline_ms) in [(0, 1, 1_100), (1, 4, 60_000)] {
        *s.controls.item_delay.lock().unwrap() = Duration::from_millis(500);
        // One batch running (held) for longer than c, so nothing of it is expected to remain.
        s.controls.hold();
        let running = send(&format!("running-{round}"), 60_000);
        s.controls.wait_batches_started(before + 1).await;
        tokio::time::sleep(round_trip * 2).await;
        // Expected in c; promised 80% of its deadline: 880 ms in round 0, 48 s in round 1.
        let first = send(&format!("first-{round}"), first_deadline_ms);
        wait_until(|| s.server.state.engine.queue_depth() == 1).await;
        let second = send(&format!("second-{round}"), 60_000);
        wait_until(|| s.server.state.engine.queue_depth() == 2).await;
        // From here the model is instant, so no answer nears its deadline; the batcher still
        // goes by the cost it learnt (c, and more from the held batch).
        *s.controls.item_delay.lock().unwrap() = Duration::ZERO;
        s.controls.release();
        for answer in [running, first, second] {
            assert_eq!(answer.await.unwrap(), 200);
        }
    }
    // Together the two would take 2c ≥ 1 s, past the first's 880 ms in round 0: they ran one
    // after the other. In round 1 they ran together.
    let sizes = s.controls.batch_sizes.lock().unwrap().clone();
    assert_eq!(sizes, [1, 1, 1, 1, 1, 2], "{sizes:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cost_learnt_too_high_does_not_refuse_for_good() {
    let s = TestServer::start(one_worker()).await;
    let sample = &samples(CLIP, 1)[0];
    // One slow batch (1.5 s) teaches a cost far above the next requests' 300 ms deadline.
    *s.controls.batch_delay.lock().unwrap() = Duration::from_millis(1500);
    let r = s.post_json("/v1/predict", &json_body(sample, "slow")).await;
    assert_eq!(r.status(), 200);
    // The model is fast again. An idle engine admits, and a worker with nothing else to do
    // runs the work even though the estimate says it will be late: it is answered, and each
    // answer brings the estimate down.
    *s.controls.batch_delay.lock().unwrap() = Duration::ZERO;
    for i in 0..3 {
        let mut body = json_body(sample, &format!("fast-{i}"));
        body["deadline_ms"] = json!(300);
        let r = s.post_json("/v1/predict", &body).await;
        assert_eq!(r.status(), 200, "request {i}: {}", r.text().await.unwrap());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_no_live_worker_requests_are_refused_at_once_and_healthz_fails() {
    let s = TestServer::start(one_worker()).await;
    let sample = &samples(CLIP, 1)[0];
    assert_eq!(
        s.client
            .get(s.url("/healthz"))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    // The pipeline panics and cannot be rebuilt: the only worker stops. A request queued behind
    // the failing one (its deadline a minute away) is answered at once, not left to time out.
    *s.controls.build_limit.lock().unwrap() = Some(1);
    s.controls.hold();
    let s = std::sync::Arc::new(s);
    let failing = {
        let (s, body) = (std::sync::Arc::clone(&s), json_body(sample, PANIC_VEHICLE));
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await })
    };
    s.controls.wait_batches_started(1).await;
    let behind = {
        let (s, body) = (std::sync::Arc::clone(&s), json_body(sample, "behind"));
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await })
    };
    wait_until(|| s.server.state.engine.queue_occupancy() == 1).await;
    s.controls.release();
    expect_problem(failing.await.unwrap(), 500, None).await;
    let problem = expect_problem(behind.await.unwrap(), 503, None).await;
    assert_eq!(problem["type"], "urn:lkalert:problem:no-workers");
    wait_until(|| s.server.state.engine.workers_alive() == 0).await;

    let r = s
        .post_json("/v1/predict", &json_body(sample, "after"))
        .await;
    assert!(r.headers().contains_key("retry-after"));
    let problem = expect_problem(r, 503, None).await;
    assert_eq!(problem["type"], "urn:lkalert:problem:no-workers");
    assert_eq!(
        s.client
            .get(s.url("/healthz"))
            .send()
            .await
            .unwrap()
            .status(),
        503
    );
    assert_eq!(
        s.client
            .get(s.url("/readyz"))
            .send()
            .await
            .unwrap()
            .status(),
        503
    );
    let text = s.metrics().await;
    assert_eq!(metric(&text, "lkalert_workers_alive"), 0.0);
    assert_eq!(
        metric(&text, "lkalert_refusals_total{reason=\"no_workers\"}"),
        2.0
    );
}

/// Opens a connection that declares a `len`-byte JSON body and sends only its first bytes.
async fn slow_upload(addr: std::net::SocketAddr, len: usize) -> tokio::net::TcpStream {
    let mut conn = tokio::net::TcpStream::connect(addr).await.unwrap();
    let head = format!(
        "POST /v1/predict HTTP/1.1\r\nhost: test\r\ncontent-type: application/json\r\ncontent-length: {len}\r\n\r\n{{\"frame\": \""
    );
    conn.write_all(head.as_bytes()).await.unwrap();
    conn
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_uploaders_hold_no_queue_place_and_delay_no_one() {
    let s = TestServer::start(ServerConfig {
        queue_capacity: 8,
        queue_high_water: 4,
        max_batch_items: 4,
        ..test_config()
    })
    .await;
    let sample = &samples(CLIP, 1)[0];
    // 100 clients, each in the middle of a 1 MB upload: more than the queue has places.
    let mut uploads = Vec::new();
    for _ in 0..100 {
        uploads.push(slow_upload(s.server.addr, 1 << 20).await);
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(s.server.state.engine.queue_occupancy(), 0);
    assert_eq!(
        s.client
            .get(s.url("/readyz"))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    for i in 0..3 {
        let r = s
            .post_json("/v1/predict", &json_body(sample, &format!("other-{i}")))
            .await;
        assert_eq!(r.status(), 200);
    }
    drop(uploads);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bodies_in_flight_are_bounded_in_memory() {
    let s = TestServer::start(ServerConfig {
        max_body_bytes: 1 << 20,
        max_inflight_body_bytes: 2 << 20,
        ..test_config()
    })
    .await;
    let sample = &samples(CLIP, 1)[0];
    let _a = slow_upload(s.server.addr, 1 << 20).await;
    let _b = slow_upload(s.server.addr, 1 << 20).await;
    // Both holds are taken once their requests reach the handler.
    wait_until(|| s.server.state.body_budget.available_bytes() == 0).await;
    let r = s
        .post_json("/v1/predict", &json_body(sample, "third"))
        .await;
    let problem = expect_problem(r, 503, None).await;
    assert_eq!(problem["type"], "urn:lkalert:problem:body-budget");
    drop(_a);
    // The budget comes back when a slow upload goes away.
    wait_until(|| s.server.state.body_budget.available_bytes() >= 1 << 20).await;
    let r = s
        .post_json("/v1/predict", &json_body(sample, "fourth"))
        .await;
    assert_eq!(r.status(), 200);
}

/// Work already running is dropped from its batch once nobody waits for it (its deadline passed,
/// or its client left), and the worker moves on. The test pipeline, like the real one between
/// decoding steps, asks which items are still wanted while it is held; without the drop, the
/// held batch would never end and the request behind it never run.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn running_work_nobody_waits_for_is_dropped_and_the_worker_moves_on() {
    let s = std::sync::Arc::new(TestServer::start(one_worker()).await);
    let sample = &samples(CLIP, 1)[0];
    s.controls
        .drop_unwanted
        .store(true, std::sync::atomic::Ordering::SeqCst);
    s.controls.hold();

    // Its deadline passes while it runs: 504, and it is dropped.
    let mut body = json_body(sample, "late");
    body["deadline_ms"] = json!(300);
    let r = s.post_json("/v1/predict", &body).await;
    let problem = expect_problem(r, 504, None).await;
    assert_eq!(problem["type"], "urn:lkalert:problem:deadline-exceeded");
    wait_until(|| {
        s.controls
            .items_dropped
            .load(std::sync::atomic::Ordering::SeqCst)
            == 1
    })
    .await;

    // Its client gives up while it runs (the HTTP request is dropped): dropped too.
    let mut body = json_body(sample, "gone");
    body["deadline_ms"] = json!(60_000);
    let gone = {
        let s = std::sync::Arc::clone(&s);
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await })
    };
    s.controls.wait_batches_started(2).await;
    gone.abort();
    wait_until(|| {
        s.controls
            .items_dropped
            .load(std::sync::atomic::Ordering::SeqCst)
            == 2
    })
    .await;

    // The worker is free again: the next request runs once the pipeline is released.
    let next = {
        let s = std::sync::Arc::clone(&s);
        let body = json_body(sample, "next");
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await.status().as_u16() })
    };
    s.controls.wait_batches_started(3).await;
    s.controls.release();
    assert_eq!(next.await.unwrap(), 200);
    let text = s.metrics().await;
    for (reason, n) in [("deadline", 1.0), ("client_gone", 1.0)] {
        let series = format!("lkalert_dropped_while_running_total{{reason=\"{reason}\"}}");
        assert_eq!(metric(&text, &series), n, "{series}");
    }
}

/// Invariant 3 of the engine's notes, end to end. A model slower than every deadline (the test
/// pipeline held: it never finishes, and drops what nobody waits for, as the real one does
/// between steps), a fresh server, 20 requests one after the other. Each batch cut short shows
/// that a batch takes at least as long as it ran; from then on a request that could not be
/// answered in time is refused at admission (503, or the CAN rule's answer at once), instead
/// of waiting its whole deadline. Only a few run: the first, probes now and then, and one that
/// arrives while the first is still being cut short.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_slower_than_every_deadline_is_answered_at_once_after_its_first_batch() {
    use lkalert::server::degraded::DegradedMode;
    for mode in [DegradedMode::Never, DegradedMode::WhenNeeded] {
        let s = TestServer::start(ServerConfig {
            degraded: mode,
            ..one_worker()
        })
        .await;
        let sample = &samples(CLIP, 1)[0];
        s.controls
            .drop_unwanted
            .store(true, std::sync::atomic::Ordering::SeqCst);
        s.controls.hold();
        let mut at_once = 0;
        for i in 0..20 {
            let mut body = json_body(sample, &format!("slow-{i}"));
            // Long beside the time a request takes to reach the model, so the time a batch
            // ran before being cut short is well over the 80 % of it admission may use.
            body["deadline_ms"] = json!(1_000);
            let r = s.post_json("/v1/predict", &body).await;
            let status = r.status().as_u16();
            let answer: Value = r.json().await.unwrap();
            // Refused at admission: 503 overloaded, or degraded for being overloaded.
            let refused = match mode {
                DegradedMode::Never => status == 503,
                _ => status == 200 && answer["degraded_reason"] == "overloaded",
            };
            if refused {
                at_once += 1;
            } else if mode == DegradedMode::Never {
                assert_eq!(status, 504, "request {i}: {answer}");
            } else {
                assert_eq!(answer["degraded_reason"], "late", "request {i}: {answer}");
            }
        }
        let started = s
            .controls
            .batches_started
            .load(std::sync::atomic::Ordering::SeqCst);
        assert!(at_once >= 15, "{mode:?}: {at_once} of 20 answered at once");
        assert!(started <= 5, "{mode:?}: {started} batches ran");
        // The operator sees why: what a batch was seen to take at least.
        let text = s.metrics().await;
        let bound = metric(&text, "lkalert_batch_cost_seconds{bound=\"lower_bound\"}");
        assert!(bound > 0.0, "{text}");
        assert!(
            metric(&text, "lkalert_batch_cost_seconds{bound=\"estimate\"}") >= bound,
            "{text}"
        );
        s.controls.release();
    }
}

/// Invariant 3 of the engine's notes, with a long deadline in between: a model slower than the
/// short deadlines (a 3B pack on a CPU) answers a request that can wait in full, and that must
/// not teach the engine to let the next short ones wait their whole deadline again. The batch
/// that ran to its end took longer than the cut-short one had run, so it confirms the bound.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_long_deadline_answered_in_full_keeps_short_ones_answered_at_once() {
    use lkalert::server::degraded::DegradedMode;
    let s = TestServer::start(ServerConfig {
        degraded: DegradedMode::Never,
        ..one_worker()
    })
    .await;
    let sample = &samples(CLIP, 1)[0];
    let short = |name: &str| {
        let mut body = json_body(sample, name);
        // Long beside the time a request takes to reach the model: the first is cut short
        // after about 1.98 s, well over the 1.6 s (80 %) admission may use.
        body["deadline_ms"] = json!(2_000);
        body
    };
    // The first short request on a fresh server runs and is cut short at its deadline.
    s.controls
        .drop_unwanted
        .store(true, std::sync::atomic::Ordering::SeqCst);
    s.controls.hold();
    let r = s.post_json("/v1/predict", &short("first")).await;
    assert_eq!(r.status(), 504, "{}", r.text().await.unwrap());
    // A request that can wait is answered in full, after longer than the cut one had run.
    s.controls.release();
    *s.controls.batch_delay.lock().unwrap() = Duration::from_millis(2_500);
    let mut long = json_body(sample, "long");
    long["deadline_ms"] = json!(60_000);
    let r = s.post_json("/v1/predict", &long).await;
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let started = s
        .controls
        .batches_started
        .load(std::sync::atomic::Ordering::SeqCst);
    // The next short ones are refused at admission (503), none runs.
    for i in 0..3 {
        let r = s
            .post_json("/v1/predict", &short(&format!("after-{i}")))
            .await;
        assert_eq!(r.status(), 503, "request {i}: {}", r.text().await.unwrap());
    }
    assert_eq!(
        s.controls
            .batches_started
            .load(std::sync::atomic::Ordering::SeqCst),
        started
    );
    let text = s.metrics().await;
    let bound = metric(&text, "lkalert_batch_cost_seconds{bound=\"lower_bound\"}");
    assert!(bound > 1.6, "{text}");
}
