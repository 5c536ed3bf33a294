//! Degraded answers over HTTP with the controllable test pipeline: when the model's answer
//! cannot be had in time (expected wait, deadline about to pass, model failure) or the request
//! asks for it, the CAN rule answers, marked `degraded` with the reason, instead of 503, 504
//! or 500; invalid input is still a 4xx, and `degraded: "never"` keeps the refusals.

mod server_support;

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use lkalert::can::risk::assess;
use lkalert::server::config::ServerConfig;
use lkalert::server::degraded::DegradedMode;
use serde_json::{json, Value};
use server_support::*;

fn one_worker() -> ServerConfig {
    ServerConfig {
        workers: 1,
        max_batch_size: 1,
        queue_capacity: 8,
        queue_high_water: 8,
        max_batch_items: 4,
        degraded: DegradedMode::WhenNeeded,
        ..test_config()
    }
}

/// A degraded answer for `sample`, checked against the rule; returns the body.
async fn expect_degraded(r: reqwest::Response, sample: &Sample, reason: &str) -> Value {
    assert_eq!(r.status(), 200);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["degraded"], true, "{body}");
    assert_eq!(body["degraded_reason"], reason, "{body}");
    assert_eq!(body["answered_by"], "can_rule");
    assert_eq!(body["batch_size"], 0);
    assert!(body["guidance"].is_null());
    let rule = assess(&sample.can);
    let p = body["probability"].as_f64().unwrap() as f32;
    assert!((p - rule.probability).abs() < 1e-6, "{p} vs {rule:?}");
    assert_eq!(body["alert"], rule.probability >= THRESHOLD);
    match rule.explanation().filter(|_| rule.probability >= THRESHOLD) {
        Some(text) => assert_eq!(body["raw_text"], format!("Yes. {text}")),
        None => assert_eq!(body["raw_text"], "No."),
    }
    body
}

/// A frame whose CAN snapshot makes the rule alert (low right lane-line confidence).
fn risky(sample: &Sample, vehicle: &str) -> (Value, Sample) {
    let mut can = sample.can.clone();
    can.op_lane_right_prob = 0.25;
    let risky = Sample {
        frame_jpeg: sample.frame_jpeg.clone(),
        can,
    };
    (json_body(&risky, vehicle), risky)
}

type Status = tokio::task::JoinHandle<u16>;

/// Teaches the engine that a batch takes at least 400 ms (one answered by the model), then
/// holds the worker on one request with two more queued: 1.2 s of work ahead of the next.
/// Returns the running request and the queued ones.
async fn busy_for_1200_ms(s: &Arc<TestServer>, sample: &Sample) -> (Status, [Status; 2]) {
    busy_for_three_batches(s, sample, Duration::from_millis(400)).await
}

/// [`busy_for_1200_ms`] with batches of `batch`: three of them ahead of the next request.
async fn busy_for_three_batches(
    s: &Arc<TestServer>,
    sample: &Sample,
    batch: Duration,
) -> (Status, [Status; 2]) {
    *s.controls.batch_delay.lock().unwrap() = batch;
    let r = s.post_json("/v1/predict", &json_body(sample, "warm")).await;
    assert_eq!(r.status(), 200);
    let warm: Value = r.json().await.unwrap();
    assert_eq!(
        (warm["degraded"].clone(), warm["answered_by"].clone()),
        (json!(false), json!("model"))
    );
    s.controls.hold();
    let send = |vehicle: &str| {
        let s = Arc::clone(s);
        let body = json_body(sample, vehicle);
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await.status().as_u16() })
    };
    let running = send("running");
    s.controls.wait_batches_started(2).await;
    let queued = [send("queued-1"), send("queued-2")];
    wait_until(|| s.server.state.engine.queue_occupancy() == 2).await;
    (running, queued)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_and_a_request_that_asks_get_the_can_rule_at_once() {
    let s = Arc::new(TestServer::start(one_worker()).await);
    let sample = &samples(CLIP, 1)[0];
    let (running, queued) = busy_for_1200_ms(&s, sample).await;

    // Due in 500 ms behind 1.2 s of work: the CAN rule answers now.
    let (mut body, risky) = risky(sample, "hopeless");
    body["deadline_ms"] = json!(500);
    let answer = expect_degraded(
        s.post_json("/v1/predict", &body).await,
        &risky,
        "overloaded",
    )
    .await;
    assert_eq!(answer["alert"], true);
    assert!(answer["explanation"]
        .as_str()
        .unwrap()
        .contains("right at 0.25"));
    // The rule still checks what it is given: a frame that is no image, a CAN value out of
    // range.
    let mut bad_frame = body.clone();
    bad_frame["frame"] = json!("bm90IGFuIGltYWdl");
    let r = s.post_json("/v1/predict", &bad_frame).await;
    expect_problem(r, 422, Some("frame")).await;
    let mut bad_can = body.clone();
    bad_can["can"]["vEgo"] = json!(500.0);
    let r = s.post_json("/v1/predict", &bad_can).await;
    expect_problem(r, 422, Some("can.vEgo")).await;
    // `never` keeps the refusal.
    let mut refuse = body.clone();
    refuse["options"] = json!({"degraded": "never"});
    let r = s.post_json("/v1/predict", &refuse).await;
    let problem = expect_problem(r, 503, None).await;
    assert_eq!(problem["type"], "urn:lkalert:problem:overloaded");
    // `always`: answered by the rule without waiting, even with time to spare.
    let mut asked = json_body(sample, "asked");
    asked["options"] = json!({"degraded": "always"});
    asked["deadline_ms"] = json!(60_000);
    expect_degraded(s.post_json("/v1/predict", &asked).await, sample, "asked").await;

    s.controls.release();
    assert_eq!(running.await.unwrap(), 200);
    for q in queued {
        assert_eq!(q.await.unwrap(), 200);
    }
    let run = s.controls.vehicles_run.lock().unwrap().clone();
    for never_run in ["hopeless", "asked"] {
        assert!(!run.contains(&Some(never_run.into())), "{run:?}");
    }
    let text = s.metrics().await;
    for (series, n) in [
        ("lkalert_degraded_total{reason=\"overloaded\"}", 1.0),
        ("lkalert_degraded_total{reason=\"asked\"}", 1.0),
        ("lkalert_answers_total{path=\"can_rule\"}", 2.0),
        ("lkalert_answers_total{path=\"model\"}", 4.0),
        ("lkalert_refusals_total{reason=\"overloaded\"}", 1.0),
    ] {
        assert_eq!(metric(&text, series), n, "{series}");
    }
}

/// Work that cannot finish in time is answered by the rule just before its deadline instead of
/// 504, and the pipeline drops it from its batch.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn work_about_to_miss_its_deadline_is_answered_degraded_instead_of_504() {
    let s = TestServer::start(one_worker()).await;
    let sample = &samples(CLIP, 1)[0];
    s.controls.drop_unwanted.store(true, Ordering::SeqCst);
    s.controls.hold();
    let mut body = json_body(sample, "late");
    body["deadline_ms"] = json!(400);
    let answer = expect_degraded(s.post_json("/v1/predict", &body).await, sample, "late").await;
    assert!(answer["timings_ms"]["queue"].as_f64().unwrap() > 0.0);
    wait_until(|| s.controls.items_dropped.load(Ordering::SeqCst) == 1).await;
    s.controls.release();
    let text = s.metrics().await;
    assert_eq!(
        metric(&text, "lkalert_degraded_total{reason=\"late\"}"),
        1.0
    );
    assert_eq!(
        metric(&text, "lkalert_refusals_total{reason=\"deadline\"}"),
        0.0
    );
}

/// The model failing on an item (here: panicking on it, alone) gives that item the rule's
/// answer instead of 500.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_failure_is_answered_degraded_instead_of_500() {
    let s = TestServer::start(one_worker()).await;
    let sample = &samples(CLIP, 1)[0];
    let r = s
        .post_json("/v1/predict", &json_body(sample, PANIC_VEHICLE))
        .await;
    expect_degraded(r, sample, "model_failure").await;
    // The CAN rule's, since this factory has no guidance tier (`the_guidance_tier_answers_…`
    // has one).
    assert!(s.get_json("/v1/model").await["guidance_tier"].is_null());
    // The next request is the model's again.
    let r = s
        .post_json("/v1/predict", &json_body(sample, "after"))
        .await;
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["answered_by"], "model", "{body}");
    check_prediction(&body, &sample.can);
}

/// In a batch call each item is answered on its own path; a degraded answer counts in its
/// vehicle's stream like any other.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batch_items_choose_their_own_path_and_degraded_answers_count_in_streams() {
    let s = TestServer::start(one_worker()).await;
    let sample = &samples(CLIP, 1)[0];
    let mut first = json_body(sample, "veh");
    first["timestamp"] = json!(1.0);
    first["options"] = json!({"degraded": "always"});
    let mut second = json_body(sample, "other");
    second["timestamp"] = json!(1.0);
    let r = s
        .post_json("/v1/predict/batch", &json!({"items": [first, second]}))
        .await;
    assert_eq!(r.status(), 200);
    let batch: Value = r.json().await.unwrap();
    let results = batch["results"].as_array().unwrap();
    assert_eq!(
        results[0]["prediction"]["answered_by"], "can_rule",
        "{batch}"
    );
    assert_eq!(results[1]["prediction"]["answered_by"], "model", "{batch}");
    assert_eq!(results[0]["prediction"]["stream"]["frames_in_window"], 1);

    // The degraded frame was answered: an older frame of its vehicle is now stale.
    let mut older = json_body(sample, "veh");
    older["timestamp"] = json!(0.5);
    let r = s.post_json("/v1/predict", &older).await;
    let problem = expect_problem(r, 409, None).await;
    assert_eq!(problem["type"], "urn:lkalert:problem:stale-frame");
}

/// A batch the queue cannot take whole is answered item by item as the single route would:
/// the CAN rule for an item that allows it, its own 503 for one that says `never`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_that_cannot_be_queued_whole_is_answered_item_by_item() {
    let s = Arc::new(TestServer::start(one_worker()).await);
    let sample = &samples(CLIP, 1)[0];
    let (running, queued) = busy_for_1200_ms(&s, sample).await;

    // Due in 500 ms behind 1.2 s of work.
    let (mut allows, risky) = risky(sample, "allows");
    allows["deadline_ms"] = json!(500);
    let mut never = json_body(sample, "never");
    never["deadline_ms"] = json!(500);
    never["options"] = json!({"degraded": "never"});
    let r = s
        .post_json("/v1/predict/batch", &json!({"items": [allows, never]}))
        .await;
    assert_eq!(r.status(), 200);
    let batch: Value = r.json().await.unwrap();
    let results = batch["results"].as_array().unwrap();
    assert_eq!(results[0]["status"], 200, "{batch}");
    let answer = &results[0]["prediction"];
    assert_eq!(answer["degraded_reason"], "overloaded", "{batch}");
    assert_eq!(answer["answered_by"], "can_rule");
    let rule = assess(&risky.can);
    assert!((answer["probability"].as_f64().unwrap() as f32 - rule.probability).abs() < 1e-6);
    assert_eq!(results[1]["status"], 503, "{batch}");
    assert_eq!(
        results[1]["error"]["type"],
        "urn:lkalert:problem:overloaded"
    );

    s.controls.release();
    assert_eq!(running.await.unwrap(), 200);
    for q in queued {
        assert_eq!(q.await.unwrap(), 200);
    }
    // Neither item was computed.
    let run = s.controls.vehicles_run.lock().unwrap().clone();
    assert!(
        !run.iter()
            .any(|v| matches!(v.as_deref(), Some("allows" | "never"))),
        "{run:?}"
    );
}

/// The model's output counts as a sample (and an alert) only when it reaches a requester:
/// not for a request the CAN rule already answered, nor for one whose client left, though the
/// model ran both to their end.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn outputs_nobody_receives_are_not_counted_as_samples_or_alerts() {
    let s = Arc::new(TestServer::start(one_worker()).await);
    let sample = &samples(CLIP, 1)[0];
    // Held and not dropped: the pipeline finishes every item, wanted or not.
    s.controls.hold();
    let (mut late, _) = risky(sample, "late");
    late["deadline_ms"] = json!(400);
    expect_degraded(
        s.post_json("/v1/predict", &late).await,
        &risky(sample, "late").1,
        "late",
    )
    .await;
    s.controls.release();
    // Finished before holding again, or the pipeline could stay held on it.
    wait_until(|| s.controls.batches_finished.load(Ordering::SeqCst) == 1).await;

    s.controls.hold();
    let gone = {
        let s = Arc::clone(&s);
        let body = risky(sample, "gone").0;
        tokio::spawn(async move { s.post_json("/v1/predict", &body).await })
    };
    s.controls.wait_batches_started(2).await;
    gone.abort();
    let _ = gone.await;
    // The server dropped the handler: nobody waits for the running item any more.
    wait_until(|| s.server.state.metrics.in_flight.get() == 0).await;
    s.controls.release();

    // One worker: once this one is answered, both earlier items have left the model.
    let r = s
        .post_json("/v1/predict", &risky(sample, "delivered").0)
        .await;
    assert_eq!(r.status(), 200);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["answered_by"], "model", "{body}");
    assert_eq!(s.controls.batches_started.load(Ordering::SeqCst), 3);
    let text = s.metrics().await;
    for (series, n) in [
        ("lkalert_samples_processed_total", 1.0),
        ("lkalert_alerts_total{outcome=\"alert\"}", 1.0),
        ("lkalert_alerts_total{outcome=\"no_alert\"}", 0.0),
        ("lkalert_answers_total{path=\"model\"}", 1.0),
        ("lkalert_answers_total{path=\"can_rule\"}", 1.0),
    ] {
        assert_eq!(metric(&text, series), n, "{series}");
    }
}

/// What the test tier's LaneNet "sees": one lane, on the right; none on the left.
fn left_line_missing() -> lkalert::model::GuidanceSummary {
    lkalert::model::GuidanceSummary {
        lane_pixel_fraction: 0.01,
        lane_count: 1,
        clustered: true,
        coverage_left: 0.0,
        coverage_right: 0.05,
        nearest_left_offset: None,
        nearest_right_offset: Some(0.2),
        mask_width: 512,
        mask_height: 256,
    }
}

/// With a guidance tier, a guided request the model cannot answer in time is answered by the
/// guidance rule from the tier's masks and its CAN signals (an unguided one, or one asking for
/// `always`, still by the CAN rule at once); the model failing on an item early leaves the
/// tier time for it too. `/v1/model` reports the tier's estimate.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_guidance_tier_answers_guided_requests_the_model_cannot_in_time() {
    let tier = left_line_missing();
    let s = Arc::new(TestServer::start_with_tier(one_worker(), tier.clone()).await);
    // A calm snapshot: whatever alerts comes from the masks.
    let real = &samples(CLIP, 1)[0];
    let mut can = real.can.clone();
    (
        can.op_curvature_desired,
        can.op_lane_left_prob,
        can.op_lane_right_prob,
    ) = (1e-4, 0.9, 0.9);
    (can.LKA_error, can.latOutput) = (Some(0.0), Some(0.0));
    let sample = &Sample {
        frame_jpeg: real.frame_jpeg.clone(),
        can,
    };
    assert_eq!(assess(&sample.can).probability, 0.0);
    // Batches of 2 s, one running and two queued: 6 s of work ahead of a request due in 4 s,
    // which leaves the tier far more than it needs.
    let (running, queued) = busy_for_three_batches(&s, sample, Duration::from_millis(2000)).await;

    let mut body = json_body(sample, "overloaded");
    body["deadline_ms"] = json!(4000);
    let r = s.post_json("/v1/predict", &body).await;
    assert_eq!(r.status(), 200);
    let answer: Value = r.json().await.unwrap();
    assert_eq!(answer["answered_by"], "guidance_rule", "{answer}");
    assert_eq!(answer["degraded"], true);
    assert_eq!(answer["degraded_reason"], "overloaded");
    assert_eq!(answer["batch_size"], 0);
    assert_eq!(answer["guidance"]["lane_count"], 1);
    assert!(answer["guidance"]["nearest_left_offset"].is_null());
    let rule = lkalert::model::guidance_rule::assess(&tier, &sample.can);
    assert_eq!(
        rule.probability, 0.75,
        "the missing left line decides: {rule:?}"
    );
    let p = answer["probability"].as_f64().unwrap() as f32;
    assert!((p - rule.probability).abs() < 1e-6, "{p} vs {rule:?}");
    assert_eq!(answer["alert"], true);
    assert_eq!(
        answer["raw_text"],
        format!("Yes. {}", rule.explanation().unwrap())
    );
    assert!(answer["explanation"]
        .as_str()
        .unwrap()
        .contains("no left line near the vehicle"));
    assert_eq!(
        s.controls.tier_runs.load(Ordering::SeqCst),
        2,
        "the warm-up and the frame"
    );

    // Unguided, or asking for `always`: the CAN rule, and the tier never sees the frame.
    let mut unguided = body.clone();
    unguided["options"] = json!({"guided": false});
    expect_degraded(
        s.post_json("/v1/predict", &unguided).await,
        sample,
        "overloaded",
    )
    .await;
    let mut asked = json_body(sample, "asked");
    asked["options"] = json!({"degraded": "always"});
    expect_degraded(s.post_json("/v1/predict", &asked).await, sample, "asked").await;
    assert_eq!(s.controls.tier_runs.load(Ordering::SeqCst), 2);
    // An invalid frame is still a 422, also on the tier's path.
    let mut bad_frame = body.clone();
    bad_frame["frame"] = json!("bm90IGFuIGltYWdl");
    expect_problem(
        s.post_json("/v1/predict", &bad_frame).await,
        422,
        Some("frame"),
    )
    .await;

    // A batch call the queue cannot take: each item through the tier as a single request,
    // a bad item's error naming its place in the call.
    let mut bad = body.clone();
    bad["frame"] = json!("bm90IGFuIGltYWdl");
    let r = s
        .post_json("/v1/predict/batch", &json!({"items": [body.clone(), bad]}))
        .await;
    let batch: Value = r.json().await.unwrap();
    let results = batch["results"].as_array().unwrap();
    assert_eq!(
        results[0]["prediction"]["answered_by"], "guidance_rule",
        "{batch}"
    );
    assert_eq!(results[1]["status"], 422, "{batch}");
    assert_eq!(results[1]["error"]["field"], "items[1].frame", "{batch}");

    let model = s.get_json("/v1/model").await;
    assert_eq!(model["guidance_tier"]["threads"], 1, "{model}");
    assert!(model["guidance_tier"]["expected_ms"].as_f64().unwrap() >= 0.0);

    s.controls.release();
    assert_eq!(running.await.unwrap(), 200);
    for q in queued {
        assert_eq!(q.await.unwrap(), 200);
    }
    // The model failing on an item early: the tier answers it, with the failure as reason.
    *s.controls.batch_delay.lock().unwrap() = Duration::ZERO;
    let r = s
        .post_json("/v1/predict", &json_body(sample, PANIC_VEHICLE))
        .await;
    let failed: Value = r.json().await.unwrap();
    assert_eq!(
        (
            failed["answered_by"].clone(),
            failed["degraded_reason"].clone()
        ),
        (json!("guidance_rule"), json!("model_failure")),
        "{failed}"
    );
    let text = s.metrics().await;
    for (series, n) in [
        ("lkalert_answers_total{path=\"guidance_rule\"}", 3.0),
        ("lkalert_answers_total{path=\"can_rule\"}", 2.0),
        (
            "lkalert_stage_duration_seconds_count{stage=\"guidance_tier\"}",
            3.0,
        ),
    ] {
        assert_eq!(metric(&text, series), n, "{series}");
    }
}

/// A guided request the model still holds when only the guidance tier's time is left before
/// its deadline is given to the tier as well, and answered by the guidance rule (reason
/// `late`) before the deadline; the model's batch then drops it. The tier here takes 1.5 s a
/// frame (learnt from its warm-up), so the hedge starts about 3 s before the give-up and has
/// 1.5 s to spare.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_late_model_is_stood_in_for_by_the_guidance_rule() {
    let controls = Controls::default();
    *controls.tier_summary.lock().unwrap() = Some(left_line_missing());
    *controls.tier_delay.lock().unwrap() = Duration::from_millis(1500);
    let s = TestServer::start_with(one_worker(), controls).await;
    // Learnt from the warm-up before the server started.
    let tier = s.server.state.guidance_tier.as_ref().unwrap();
    assert!(tier.expected_ms().unwrap() >= 1500.0);
    let sample = &samples(CLIP, 1)[0];
    s.controls.drop_unwanted.store(true, Ordering::SeqCst);
    s.controls.hold();
    let mut body = json_body(sample, "late");
    body["deadline_ms"] = json!(8000);
    let r = s.post_json("/v1/predict", &body).await;
    let answer: Value = r.json().await.unwrap();
    assert_eq!(answer["answered_by"], "guidance_rule", "{answer}");
    assert_eq!(answer["degraded_reason"], "late");
    assert!(answer["timings_ms"]["total"].as_f64().unwrap() < 8000.0);
    assert!(answer["timings_ms"]["guidance"].as_f64().unwrap() >= 1500.0);
    assert_eq!(
        s.controls.tier_runs.load(Ordering::SeqCst),
        2,
        "warm-up and the hedge"
    );
    wait_until(|| s.controls.items_dropped.load(Ordering::SeqCst) == 1).await;
    s.controls.release();
}
