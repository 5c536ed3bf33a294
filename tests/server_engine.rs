//! The engine seen over HTTP: a full queue answers 503 + Retry-After before decoding, a passed
//! deadline 504 without running the work, a model panic 500 with the batch's request ids while
//! the service stays ready, a client that goes away has its queued work cancelled, and a
//! shutdown under load answers every accepted request.

mod server_support;

use std::sync::atomic::Ordering;
use std::time::Duration;

use futures::future::join_all;
use lkalert::server::config::ServerConfig;
use serde_json::{json, Value};
use server_support::*;

/// One worker, batches of one: each request is its own batch, so holding the pipeline holds
/// exactly one request and queues the rest behind it.
fn one_at_a_time(queue_capacity: usize) -> ServerConfig {
    ServerConfig {
        workers: 1,
        max_batch_size: 1,
        queue_capacity,
        queue_high_water: queue_capacity,
        max_batch_items: queue_capacity.min(4),
        ..test_config()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_queue_refuses_with_503_and_retry_after_before_decoding() {
    let s = std::sync::Arc::new(TestServer::start(one_at_a_time(2)).await);
    let sample = &samples(CLIP, 1)[0];
    s.controls.hold();
    let send = |vehicle: &str| {
        let s = std::sync::Arc::clone(&s);
        let body = json_body(sample, vehicle);
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await.status().as_u16() })
    };
    let running = send("running");
    s.controls.wait_batches_started(1).await;
    let queued = [send("queued-1"), send("queued-2")];
    wait_until(|| s.server.state.engine.queue_occupancy() == 2).await;

    // Not ready at the high-water mark.
    let ready = s.client.get(s.url("/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), 503);

    // The frame is garbage: a 503 (not a 422) shows the refusal came before decoding.
    let mut body = json_body(sample, "refused");
    body["frame"] = json!("!!! not even base64 !!!");
    let r = s.post_json("/v1/predict", &body).await;
    assert_eq!(r.headers()["retry-after"], "1");
    let problem = expect_problem(r, 503, None).await;
    assert_eq!(problem["type"], "urn:lkalert:problem:queue-full");
    assert_eq!(problem["retry_after_s"], 1);
    // A field other than the frame that is invalid is told so, full queue or not.
    let mut body = json_body(sample, "invalid");
    body["can"]["op_lane_left_prob"] = json!(1.5);
    let r = s.post_json("/v1/predict", &body).await;
    expect_problem(r, 422, Some("can.op_lane_left_prob")).await;
    // A batch that does not fit: each item is answered as the single route would, here
    // (`degraded: never`) with its own 503.
    let r = s
        .post_json(
            "/v1/predict/batch",
            &json!({"items": [json_body(sample, "b1"), json_body(sample, "b2")]}),
        )
        .await;
    assert_eq!(r.status(), 200);
    let body: Value = r.json().await.unwrap();
    for item in body["results"].as_array().unwrap() {
        assert_eq!(item["status"], 503, "{item}");
        assert_eq!(item["error"]["type"], "urn:lkalert:problem:queue-full");
    }

    s.controls.release();
    assert_eq!(running.await.unwrap(), 200);
    for q in queued {
        assert_eq!(q.await.unwrap(), 200);
    }
    let text = s.metrics().await;
    assert_eq!(
        metric(&text, "lkalert_refusals_total{reason=\"queue_full\"}"),
        3.0
    );
    assert_eq!(
        metric(&text, "lkalert_refusals_total{reason=\"invalid\"}"),
        1.0
    );
    let run = s.controls.vehicles_run.lock().unwrap().clone();
    assert!(
        !run.iter().any(|v| v.as_deref() == Some("refused")),
        "{run:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn passed_deadline_answers_504_and_the_work_is_not_started() {
    let s = std::sync::Arc::new(TestServer::start(one_at_a_time(4)).await);
    let sample = &samples(CLIP, 1)[0];
    s.controls.hold();
    let blocker = {
        let s = std::sync::Arc::clone(&s);
        let body = json_body(sample, "blocker");
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await.status().as_u16() })
    };
    s.controls.wait_batches_started(1).await;
    let mut late = json_body(sample, "too-late");
    late["deadline_ms"] = json!(50);
    let started = std::time::Instant::now();
    let r = s.post_json("/v1/predict", &late).await;
    let waited = started.elapsed();
    let problem = expect_problem(r, 504, None).await;
    assert_eq!(problem["type"], "urn:lkalert:problem:deadline-exceeded");
    // Not before its deadline; and since the blocker is held until released below, an answer
    // at all proves it did not wait behind the running batch (no upper bound on wall time:
    // that would measure the machine).
    assert!(waited >= Duration::from_millis(50), "{waited:?}");

    s.controls.release();
    assert_eq!(blocker.await.unwrap(), 200);
    // Let the worker pop the expired job, then check it never reached the model.
    assert_eq!(
        s.post_json("/v1/predict", &json_body(sample, "after"))
            .await
            .status(),
        200
    );
    let run = s.controls.vehicles_run.lock().unwrap().clone();
    assert_eq!(run, vec![Some("blocker".into()), Some("after".into())]);
    let text = s.metrics().await;
    assert_eq!(
        metric(&text, "lkalert_refusals_total{reason=\"deadline\"}"),
        1.0
    );
    assert_eq!(metric(&text, "lkalert_samples_processed_total"), 2.0);
}

/// A batch that panics is run again item by item: the bystander is answered, only the item
/// that panics alone gets a 500, naming only itself; the worker rebuilds its pipeline after
/// each panic and keeps serving.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panicking_item_fails_alone_and_the_worker_rebuilds_its_pipeline() {
    let config = ServerConfig {
        workers: 1,
        max_wait_ms: 100,
        ..test_config()
    };
    let s = TestServer::start(config).await;
    let sample = &samples(CLIP, 1)[0];
    let items = vec![
        json_body(sample, "bystander"),
        json_body(sample, PANIC_VEHICLE),
    ];
    let r = s
        .post_json("/v1/predict/batch", &json!({ "items": items }))
        .await;
    assert_eq!(r.status(), 200);
    let body: Value = r.json().await.unwrap();
    let results = body["results"].as_array().unwrap();
    assert_eq!(results[0]["status"], 200, "{}", results[0]);
    assert_eq!(results[0]["prediction"]["vehicle_id"], "bystander");
    let failed = &results[1];
    assert_eq!(failed["status"], 500);
    assert_eq!(failed["error"]["type"], "urn:lkalert:problem:model-panic");
    assert_eq!(
        failed["error"]["batch_request_ids"],
        json!([failed["error"]["request_id"]])
    );
    // The two ran together first, then each alone.
    assert_eq!(*s.controls.batch_sizes.lock().unwrap(), vec![2, 1, 1]);

    // A single request that panics: 500 naming its own id.
    let r = s
        .post_json("/v1/predict", &json_body(sample, PANIC_VEHICLE))
        .await;
    let header_id = r.headers()["x-request-id"].to_str().unwrap().to_string();
    let problem = expect_problem(r, 500, None).await;
    assert_eq!(problem["batch_request_ids"], json!([header_id]));

    // The worker still serves, and the service is ready.
    assert_eq!(s.server.state.engine.workers_alive(), 1);
    assert_eq!(
        s.client
            .get(s.url("/readyz"))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    let r = s
        .post_json("/v1/predict", &json_body(sample, "after"))
        .await;
    assert_eq!(r.status(), 200);
    let text = s.metrics().await;
    // Three panics (the batch, the item alone, the single request), three rebuilds.
    assert_eq!(metric(&text, "lkalert_worker_restarts_total"), 3.0);
    assert_eq!(s.controls.pipelines_built.load(Ordering::SeqCst), 4);
    assert_eq!(metric(&text, "lkalert_workers_alive"), 1.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_that_goes_away_has_its_queued_work_cancelled() {
    let s = std::sync::Arc::new(TestServer::start(one_at_a_time(4)).await);
    let sample = &samples(CLIP, 1)[0];
    s.controls.hold();
    let blocker = {
        let s = std::sync::Arc::clone(&s);
        let body = json_body(sample, "blocker");
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await.status().as_u16() })
    };
    s.controls.wait_batches_started(1).await;
    let impatient = s
        .client
        .post(s.url("/v1/predict"))
        .json(&json_body(sample, "gone"))
        .timeout(Duration::from_millis(100))
        .send()
        .await;
    assert!(impatient.unwrap_err().is_timeout());
    // The server notices the closed connection and drops the handler (in flight: blocker only);
    // only then may the worker reach the queued job.
    wait_until(|| s.server.state.metrics.in_flight.get() == 1).await;
    s.controls.release();
    assert_eq!(blocker.await.unwrap(), 200);
    assert_eq!(
        s.post_json("/v1/predict", &json_body(sample, "after"))
            .await
            .status(),
        200
    );
    let run = s.controls.vehicles_run.lock().unwrap().clone();
    assert_eq!(run, vec![Some("blocker".into()), Some("after".into())]);
    let text = s.metrics().await;
    assert_eq!(
        metric(&text, "lkalert_refusals_total{reason=\"cancelled\"}"),
        1.0
    );
}

/// Invariant 5 of the engine's notes: a queued job whose client left, or whose deadline passed,
/// stops holding its queue place as soon as it dies, not when a worker pops it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dead_jobs_free_their_place_at_once() {
    let s = std::sync::Arc::new(TestServer::start(one_at_a_time(2)).await);
    let sample = &samples(CLIP, 1)[0];
    s.controls.hold();
    let send = |vehicle: &str, deadline_ms: u64| {
        let s = std::sync::Arc::clone(&s);
        let mut body = json_body(sample, vehicle);
        body["deadline_ms"] = json!(deadline_ms);
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await.status().as_u16() })
    };
    let blocker = send("blocker", 60_000);
    s.controls.wait_batches_started(1).await;
    let engine = &s.server.state.engine;

    // Its client leaves: once the server has dropped its handler, no place is held.
    let leaving = send("leaving", 60_000);
    // Queued, not only reserved: a client that leaves while its frame is still being decoded
    // never reaches the queue.
    wait_until(|| engine.queue_depth() == 1).await;
    leaving.abort();
    let _ = leaving.await;
    wait_until(|| s.server.state.metrics.in_flight.get() == 1).await;
    assert_eq!(engine.queue_occupancy(), 0);

    // Its deadline passes: answered 504, and no place is held either.
    let expiring = send("expiring", 300);
    assert_eq!(expiring.await.unwrap(), 504);
    assert_eq!(engine.queue_occupancy(), 0);
    assert_eq!(engine.queue_depth(), 0);

    // Both places are free for new work, which is run; the dead never are.
    let fresh = [send("fresh-1", 60_000), send("fresh-2", 60_000)];
    wait_until(|| engine.queue_depth() == 2).await;
    s.controls.release();
    assert_eq!(blocker.await.unwrap(), 200);
    for f in fresh {
        assert_eq!(f.await.unwrap(), 200);
    }
    // (The two fresh ones arrived together, in either order.)
    let mut run = s.controls.vehicles_run.lock().unwrap().clone();
    run.sort();
    let names = ["blocker", "fresh-1", "fresh-2"].map(|v| Some(v.to_string()));
    assert_eq!(run, names, "{run:?}");
    let text = s.metrics().await;
    for (reason, n) in [("cancelled", 1.0), ("deadline", 1.0), ("queue_full", 0.0)] {
        let series = format!("lkalert_refusals_total{{reason=\"{reason}\"}}");
        assert_eq!(metric(&text, &series), n, "{series}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_under_load_answers_every_accepted_request() {
    let config = ServerConfig {
        workers: 2,
        max_batch_size: 4,
        queue_capacity: 64,
        queue_high_water: 64,
        ..test_config()
    };
    let s = std::sync::Arc::new(TestServer::start(config).await);
    *s.controls.batch_delay.lock().unwrap() = Duration::from_millis(20);
    let samples = std::sync::Arc::new(samples(CLIP, 4));
    s.controls.hold();
    let requests: Vec<_> = (0..24)
        .map(|i| {
            let s = std::sync::Arc::clone(&s);
            let body = json_body(&samples[i % 4], &format!("load-{i}"));
            tokio::spawn(async move {
                let r = s.post_json("/v1/predict", &body).await;
                (r.status().as_u16(), r.json::<Value>().await.unwrap())
            })
        })
        .collect();
    // Every request is accepted: running (two held batches) or queued.
    let controls = std::sync::Arc::clone(&s.controls);
    let state = std::sync::Arc::clone(&s.server.state);
    wait_until(move || {
        let running: usize = controls.batch_sizes.lock().unwrap().iter().sum();
        running + state.engine.queue_occupancy() == 24
    })
    .await;

    s.server.shutdown();
    wait_until(|| !s.server.state.readiness().ready).await;
    assert_eq!(
        s.server.state.readiness().reason.as_deref(),
        Some("draining for shutdown")
    );
    s.controls.release();

    for (i, r) in join_all(requests).await.into_iter().enumerate() {
        let (status, body) = r.unwrap();
        assert_eq!(status, 200, "request {i}: {body}");
        check_prediction(&body, &samples[i % 4].can);
    }
    let s = std::sync::Arc::into_inner(s).expect("no other handle to the server");
    let addr = s.server.addr;
    tokio::time::timeout(Duration::from_secs(10), s.server.wait())
        .await
        .expect("shutdown finishes within the grace period")
        .unwrap();
    assert_eq!(s.controls.vehicles_run.lock().unwrap().len(), 24);
    assert_eq!(
        s.controls.batches_started.load(Ordering::SeqCst),
        s.controls.batch_sizes.lock().unwrap().len()
    );
    // The listener is closed.
    assert!(tokio::net::TcpStream::connect(addr).await.is_err());
}

/// A model that cannot load.
struct Unloadable;

impl lkalert::model::PipelineFactory for Unloadable {
    fn info(&self) -> lkalert::model::ModelInfo {
        TestFactory {
            controls: Default::default(),
        }
        .info()
    }

    fn build(&self, _worker: usize) -> anyhow::Result<Box<dyn lkalert::model::Pipeline>> {
        anyhow::bail!("weights file vlm/model.safetensors is truncated")
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pipeline_that_cannot_be_built_stops_the_start() {
    let err = lkalert::server::RunningServer::start(
        test_config(),
        std::sync::Arc::new(Unloadable),
        lkalert::can::PromptTemplate::default_template(),
    )
    .await
    .err()
    .expect("the server does not start");
    let err = format!("{err:#}");
    assert!(
        err.contains("worker 0") && err.contains("truncated"),
        "{err}"
    );
}

/// Releases a held pipeline when dropped, so a failing test cannot leave a worker stuck (the
/// runtime would wait for it forever).
struct ReleaseOnDrop(std::sync::Arc<Controls>);

impl Drop for ReleaseOnDrop {
    fn drop(&mut self) {
        self.0.release();
    }
}

/// A worker stuck in the model does not hold the shutdown past its grace period, nor the
/// process: the request it holds is answered 503 `shutting-down`, `wait` returns, and dropping
/// the runtime (what the binary does next) does not wait for the stuck worker.
#[test]
fn a_stuck_worker_neither_delays_the_shutdown_nor_keeps_the_runtime() {
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let config = ServerConfig {
        grace_period_s: 1,
        unready_before_close_ms: 0,
        ..one_at_a_time(4)
    };
    let s = runtime.block_on(TestServer::start(config));
    let _release = ReleaseOnDrop(std::sync::Arc::clone(&s.controls));
    let sample = &samples(CLIP, 1)[0];
    s.controls.hold();
    let (client, url, body) = (
        s.client.clone(),
        s.url("/v1/predict"),
        json_body(sample, "stuck"),
    );
    let stuck = runtime.spawn(async move {
        let r = client.post(url).json(&body).send().await.unwrap();
        (r.status().as_u16(), r.json::<Value>().await.unwrap())
    });
    runtime.block_on(s.controls.wait_batches_started(1));

    let started = std::time::Instant::now();
    s.server.shutdown();
    // The work is held until the test ends, so returning at all proves the server gave up on
    // it; the bound is only there so a hang fails the test instead of stalling it.
    runtime
        .block_on(async { tokio::time::timeout(Duration::from_secs(60), s.server.wait()).await })
        .expect("the server stops waiting after the grace period")
        .unwrap();
    let waited = started.elapsed();
    assert!(waited >= Duration::from_millis(800), "{waited:?}");
    let (status, problem) = runtime.block_on(stuck).unwrap();
    assert_eq!(status, 503, "{problem}");
    assert_eq!(problem["type"], "urn:lkalert:problem:shutting-down");

    // The pipeline is still held: dropping the runtime must not wait for it.
    let (dropped, done) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        drop(runtime);
        let _ = dropped.send(());
    });
    done.recv_timeout(Duration::from_secs(60))
        .expect("dropping the runtime waited for the stuck worker");
    assert!(
        s.controls.batches_started.load(Ordering::SeqCst) == 1,
        "nothing else ran"
    );
}

/// The shutdown's phases over HTTP, within one grace period: unready but still accepting, then
/// closed (new work refused), then, near the end of the grace period, whatever still waits is
/// answered 503 `shutting-down`, and the workers drop the rows nobody waits for and exit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_is_unready_first_and_answers_everything_within_the_grace_period() {
    let grace = Duration::from_secs(8);
    let config = ServerConfig {
        grace_period_s: grace.as_secs(),
        unready_before_close_ms: 1500,
        ..one_at_a_time(4)
    };
    let s = std::sync::Arc::new(TestServer::start(config).await);
    let _release = ReleaseOnDrop(std::sync::Arc::clone(&s.controls));
    let sample = &samples(CLIP, 1)[0];
    s.controls.drop_unwanted.store(true, Ordering::SeqCst);
    s.controls.hold();
    let send = |vehicle: &str| {
        let s = std::sync::Arc::clone(&s);
        let mut body = json_body(sample, vehicle);
        body["deadline_ms"] = json!(30_000);
        tokio::spawn(async move {
            let r = s.post_json("/v1/predict", &body).await;
            (r.status().as_u16(), r.json::<Value>().await.unwrap())
        })
    };
    let running = send("running");
    s.controls.wait_batches_started(1).await;

    let started = std::time::Instant::now();
    s.server.shutdown();
    wait_until(|| s.server.state.readiness().draining).await;
    let ready = s.client.get(s.url("/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), 503);
    // Unready, but still serving: this one is accepted and queued.
    let queued = send("queued-while-unready");
    wait_until(|| s.server.state.engine.queue_occupancy() == 1).await;
    assert!(
        started.elapsed() < Duration::from_millis(1500),
        "the unready phase ended before the request arrived; the machine is too slow for this test"
    );

    // Closed: new work is refused (or the connection is).
    wait_until(|| s.server.state.engine.is_closed()).await;
    let mut late = json_body(sample, "late");
    late["deadline_ms"] = json!(30_000);
    match s.client.post(s.url("/v1/predict")).json(&late).send().await {
        Ok(r) => {
            let problem = expect_problem(r, 503, None).await;
            assert_eq!(problem["type"], "urn:lkalert:problem:shutting-down");
        }
        Err(e) => assert!(e.is_connect(), "{e}"),
    }

    // The held work never finishes: near the end of the grace period both are answered 503.
    for (name, handle) in [("running", running), ("queued", queued)] {
        let (status, problem) = handle.await.unwrap();
        assert_eq!(status, 503, "{name}: {problem}");
        assert_eq!(problem["type"], "urn:lkalert:problem:shutting-down");
    }
    let s = std::sync::Arc::into_inner(s).expect("no other handle to the server");
    tokio::time::timeout(Duration::from_secs(60), s.server.wait())
        .await
        .expect("shutdown ends")
        .unwrap();
    let took = started.elapsed();
    // Bounded by the grace period (the timers), with a margin for a busy machine.
    assert!(took <= grace + Duration::from_secs(2), "{took:?}");
    assert!(
        took >= grace - grace / 5 - Duration::from_millis(100),
        "gave up early: {took:?}"
    );
    // The running row was dropped once its answer was given up on. The queued one is dropped
    // too: unstarted (its answer was given at the same moment), or, if the worker took it
    // before its handler let go, as soon as it is started.
    assert!(s.controls.items_dropped.load(Ordering::SeqCst) >= 1);
    wait_until(|| {
        s.controls.items_dropped.load(Ordering::SeqCst)
            == s.controls.batches_started.load(Ordering::SeqCst)
    })
    .await;
    assert!(s.controls.batches_started.load(Ordering::SeqCst) <= 2);
}

/// A model error's inner chain (here a file path) stays in the server's log: the 500 says
/// what failed and names the request id the log has the cause under, single or in a batch.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_error_does_not_show_its_internal_cause_to_the_client() {
    let s = TestServer::start(test_config()).await;
    let sample = &samples(CLIP, 1)[0];
    let r = s
        .post_json("/v1/predict", &json_body(sample, MODEL_ERROR_VEHICLE))
        .await;
    let problem = expect_problem(r, 500, None).await;
    assert_eq!(problem["type"], "urn:lkalert:problem:model-error");
    let detail = problem["detail"].as_str().unwrap();
    assert!(!detail.contains(MODEL_ERROR_SECRET), "{detail}");
    assert!(!detail.contains("permission denied"), "{detail}");
    assert!(
        detail.contains(problem["request_id"].as_str().unwrap()),
        "{detail}"
    );

    let items = vec![
        json_body(sample, "bystander"),
        json_body(sample, MODEL_ERROR_VEHICLE),
    ];
    let r = s
        .post_json("/v1/predict/batch", &json!({ "items": items }))
        .await;
    assert_eq!(r.status(), 200);
    let body: Value = r.json().await.unwrap();
    let results = body["results"].as_array().unwrap();
    assert_eq!(results[0]["status"], 200, "{}", results[0]);
    let failed = &results[1];
    assert_eq!(failed["status"], 500, "{failed}");
    assert_eq!(failed["error"]["type"], "urn:lkalert:problem:model-error");
    let detail = failed["error"]["detail"].as_str().unwrap();
    assert!(!detail.contains(MODEL_ERROR_SECRET), "{detail}");
}
