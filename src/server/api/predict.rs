//! `POST /v1/predict` (and `/predict`): one frame. The handler reads the body (bounded in time
//! and in memory, holding no queue place: see [`super::body`]), then asks the engine for a
//! queue place with the request's deadline, so a full queue or an expected wait past the
//! deadline refuses the request before its frame is decoded. The helpers here are shared with
//! the batch route.

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};
use base64::Engine as _;
use tokio::sync::oneshot;

use super::middleware::RequestId;
use super::problem::{ApiError, Problem};
use super::types::*;
use crate::can::risk::Assessment;
use crate::can::CanSnapshot;
use crate::server::degraded::{DegradedMode, DegradedReason};
use crate::server::engine::{ms_between, JobOutput, JobResult, Limit, Refused, Slot};
use crate::server::guidance_tier::Guided;
use crate::server::streams::StreamFrame;
use crate::server::validation::{
    parse_json, raw_from_json, raw_from_multipart, unix_now, Fields, Prepared, RawItem,
};
use crate::server::AppState;

type AppStateRef = State<Arc<AppState>>;

/// Answers an error, counting it as a refusal where it is one.
pub(super) fn fail(state: &AppState, id: RequestId, e: ApiError) -> Response {
    if let Some(why) = e.refusal() {
        state.metrics.refuse(why);
    }
    e.into_response_for(id.0)
}

/// A queue place for `slots` items due at `deadline`, or the 503 that says why not.
pub(super) fn reserve(state: &AppState, slots: usize, deadline: Instant) -> Result<Slot, ApiError> {
    let floor = state.config.retry_after_s;
    // Whole seconds, at least the configured minimum.
    let secs = |d: Duration| floor.max(d.as_secs_f64().ceil() as u64);
    let ms = |d: Duration| d.as_millis() as u64;
    state.engine.reserve(slots, deadline).map_err(|e| match e {
        Refused::Full { retry_after } => ApiError::QueueFull {
            retry_after_s: secs(retry_after),
        },
        Refused::Closed => ApiError::ShuttingDown {
            retry_after_s: floor,
        },
        Refused::NoWorkers => ApiError::NoWorkers {
            retry_after_s: floor,
        },
        Refused::WouldMiss(miss) => ApiError::Overloaded {
            retry_after_s: secs(miss.retry_after),
            expected_ms: ms(miss.expected),
            limit_ms: ms(miss.limit),
            limit: match miss.kind {
                Limit::LatencyTarget => "the service's latency target",
                Limit::Deadline => "the share of the deadline an estimate may use",
            },
        },
    })
}

#[utoipa::path(
    post,
    path = "/v1/predict",
    tag = "predict",
    summary = "Predict whether LKA fails within the alert horizon, for one frame",
    request_body(
        description = "A frame and its CAN snapshot, as JSON (frame in base64) or multipart/form-data",
        content(
            (PredictRequest = "application/json"),
            (PredictMultipart = "multipart/form-data")
        )
    ),
    params(
        ("X-Vehicle-Id" = Option<String>, Header, description = "The vehicle the frame is from: the key a load balancer hashes on to keep a vehicle's frames on one replica (its stream lives there). Taken as `vehicle_id` when the body gives none; when both are given they must be equal (else 422)"),
    ),
    responses(
        (status = 200, description = "The answer: the model's, or, when the model's cannot be had by the deadline (or the request asks for it), the CAN rule's, marked `degraded` (see `options.degraded`)", body = PredictResponse,
            headers(("X-Lkalert-Replica" = String, description = "The replica that answered (`--replica-id`, default its host name); every answer carries it"))),
        (status = 400, description = "The body cannot be parsed", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:malformed-body", "title": "The body cannot be parsed", "status": 400, "detail": "malformed JSON: EOF while parsing an object at line 1 column 10", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 401, description = "Missing or unknown API key", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:unauthorized", "title": "Unauthorized", "status": 401, "detail": "missing or unknown API key", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 409, description = "A frame of a vehicle stream (`vehicle_id` given) that is worth nothing any more: a newer frame of the same vehicle replaced it before it was computed (`superseded`, with `superseded_by` and `newer_timestamp`), or one newer than it, by less than the smoothing window, was already answered (`stale-frame`; a frame further back is refused too, and when the vehicle's next frame continues its clock, that one starts a new stream). Nothing to retry: send the vehicle's newest frame", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:superseded", "title": "A newer frame of the vehicle replaced this one", "status": 409, "detail": "a newer frame of this vehicle (timestamp 1714956176.92) replaced this one before it was computed", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11", "superseded_by": "0b3c3c7e-5f0e-4b8e-9a7e-2f7c9d8e1a22", "newer_timestamp": 1714956176.92})),
        (status = 413, description = "Body, frame bytes or frame dimensions over the limits", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:too-large", "title": "Too large", "status": 413, "detail": "the frame is 100000x100000 pixels; the limits are 4096x4096 and 8847360 pixels", "field": "frame", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 415, description = "Neither JSON nor multipart", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:unsupported-media-type", "title": "Unsupported content type", "status": 415, "detail": "unsupported content type \"text/plain\"", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 422, description = "A field is missing or invalid: frame, CAN value, options, deadline, a `timestamp` ahead of the server's clock by more than `max_clock_ahead_ms`, a body `vehicle_id` that differs from `X-Vehicle-Id`", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:invalid-field", "title": "A field is invalid", "status": 422, "detail": "CAN field `op_lane_left_prob`: 1.5 is outside the valid range 0 to 1", "field": "can.op_lane_left_prob", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 500, description = "The model failed on this request, run alone (with `degraded: never`; otherwise the CAN rule answers)", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:model-panic", "title": "The model failed", "status": 500, "detail": "the model failed on this request's batch", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11", "batch_request_ids": ["7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11", "0b3c3c7e-5f0e-4b8e-9a7e-2f7c9d8e1a22"]})),
        (status = 503, description = "Refused: the service is shutting down, too many bodies are in flight, or (with `degraded: never`) the queue is full, the expected wait would miss the deadline or the latency target (`--max-latency-factor`), or no worker is alive", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait before retrying")),
            example = json!({"type": "urn:lkalert:problem:queue-full", "title": "The queue is full", "status": 503, "detail": "the queue is full", "retry_after_s": 1, "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 504, description = "The deadline passed before the answer was ready (with `degraded: never`; otherwise the CAN rule answers just before it); work not started by then is never started", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:deadline-exceeded", "title": "Deadline exceeded", "status": 504, "detail": "the deadline passed before the answer was ready (work not started by then is never started)", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
    ),
    security((), ("bearer" = []))
)]
pub async fn predict(
    State(state): AppStateRef,
    Extension(id): Extension<RequestId>,
    req: Request,
) -> Response {
    match predict_one(&state, id, req).await {
        Ok(answer) => Json(answer).into_response(),
        Err(e) => fail(&state, id, e),
    }
}

/// `/predict`: the same as `/v1/predict`.
#[utoipa::path(
    post,
    path = "/predict",
    tag = "predict",
    summary = "Alias of /v1/predict",
    params(("X-Vehicle-Id" = Option<String>, Header, description = "As for /v1/predict")),
    request_body(content((PredictRequest = "application/json"), (PredictMultipart = "multipart/form-data"))),
    responses(
        (status = 200, description = "The model's answer", body = PredictResponse),
        (status = "4XX", description = "Invalid request, as for /v1/predict", body = Problem, content_type = "application/problem+json"),
        (status = "5XX", description = "Refused or failed, as for /v1/predict", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn predict_alias(state: AppStateRef, id: Extension<RequestId>, req: Request) -> Response {
    predict(state, id, req).await
}

async fn predict_one(
    state: &Arc<AppState>,
    id: RequestId,
    req: Request,
) -> Result<PredictResponse, ApiError> {
    let received = Instant::now();
    let vehicle = vehicle_header(req.headers())?;
    let body = state.body_budget.admit(req.headers())?;
    let incoming = within_body_timeout(state, received, read_single(state, req)).await?;
    // The fields other than the frame are checked before asking for a queue place (422 even
    // from a busy service); the frame only once a place is had.
    let (budget, _) = state
        .validator
        .check_request_fields(incoming.fields(vehicle.as_deref()))?;
    let deadline = received + budget;
    let mode = incoming.degraded_mode().unwrap_or(state.config.degraded);
    // A request the model cannot answer in time (or that asks not to wait for it) is answered
    // by the CAN rule now, without decoding its frame (its header is still checked).
    let admitted = match mode {
        DegradedMode::Always => Err(DegradedReason::Asked),
        _ => match reserve(state, 1, deadline) {
            Ok(slot) => Ok(slot),
            Err(e) => match (mode, degraded_reason(&e)) {
                (DegradedMode::WhenNeeded, Some(reason)) => Err(reason),
                _ => return Err(e),
            },
        },
    };
    let mut raw = incoming.into_raw(state.config.max_image_bytes)?;
    with_vehicle_header(&mut raw, vehicle.as_deref())?;
    let mut slot = match admitted {
        Ok(slot) => slot,
        Err(reason) => {
            let (echo, answered, decode_ms) =
                degrade_unqueued(state, raw, id.0, reason, received, body).await?;
            return Ok(respond(state, echo, answered, decode_ms, received));
        }
    };
    let decode_started = Instant::now();
    let mut prepared = prepare_blocking(state, vec![(raw, id.0)]).await?;
    // The body's bytes are gone once decoded; what waits now is bounded by the queue.
    drop(body);
    let prepared = prepared.remove(0)?;
    let decode_ms = ms_between(decode_started, Instant::now());
    let (echo, answer) = submit(state, &mut slot, prepared, received, mode)?;
    drop(slot);
    let output = answer.await?;
    Ok(respond(state, echo, output, decode_ms, received))
}

/// The `X-Vehicle-Id` header, if sent and not empty (a balancer keeps a vehicle's frames on
/// one replica by it).
pub(super) fn vehicle_header(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(value) = headers.get(&super::middleware::VEHICLE_ID_HEADER) else {
        return Ok(None);
    };
    let id = value.to_str().map_err(|_| {
        ApiError::invalid("vehicle_id", "the X-Vehicle-Id header is not visible ASCII")
    })?;
    // An empty header names no vehicle (it would otherwise join every such client's frames
    // into one stream).
    let id = id.trim();
    Ok((!id.is_empty()).then(|| id.to_string()))
}

/// Gives an item the header's vehicle when its body names none; when both name one they
/// must agree (a balancer routed the frame by the header, the stream is keyed by the body).
pub(super) fn with_vehicle_header(raw: &mut RawItem, header: Option<&str>) -> Result<(), ApiError> {
    match (header, raw.vehicle_id.as_deref()) {
        (None, _) => Ok(()),
        (Some(h), None) => {
            raw.vehicle_id = Some(h.to_string());
            Ok(())
        }
        (Some(h), Some(body)) if h == body => Ok(()),
        (Some(h), Some(body)) => Err(ApiError::invalid(
            "vehicle_id",
            format!("the body's vehicle_id {body:?} differs from the X-Vehicle-Id header {h:?}"),
        )),
    }
}

/// The degraded answer a refusal turns into (under `when_needed`); `None` for refusals that
/// are not about the model's time (shutting down, too many bodies in flight).
pub(super) fn degraded_reason(e: &ApiError) -> Option<DegradedReason> {
    match e {
        ApiError::Overloaded { .. } => Some(DegradedReason::Overloaded),
        ApiError::QueueFull { .. } => Some(DegradedReason::QueueFull),
        ApiError::NoWorkers { .. } => Some(DegradedReason::NoWorkers),
        _ => None,
    }
}

/// What the response repeats from the request.
pub(super) struct Echo {
    pub(super) request_id: uuid::Uuid,
    pub(super) vehicle_id: Option<String>,
    pub(super) timestamp: Option<f64>,
}

impl Echo {
    fn stream_frame(&self) -> Option<StreamFrame> {
        self.vehicle_id.as_ref().map(|vehicle| StreamFrame {
            vehicle: vehicle.clone(),
            timestamp: self.timestamp.unwrap_or_else(unix_now),
            request_id: self.request_id,
        })
    }
}

/// Who answered.
pub(super) enum Answer {
    Model(JobOutput),
    /// A rule, after `waited_ms` waiting for the model: the guidance rule when `guided` holds
    /// LaneNet's numbers for the frame, else the CAN rule.
    Degraded {
        reason: DegradedReason,
        assessment: Assessment,
        waited_ms: f64,
        guided: Option<Guided>,
    },
}

impl Answer {
    fn degraded(reason: DegradedReason, can: &CanSnapshot, waited_ms: f64) -> Self {
        Answer::Degraded {
            reason,
            assessment: crate::can::risk::assess(can),
            waited_ms,
            guided: None,
        }
    }

    fn guided(reason: DegradedReason, can: &CanSnapshot, guided: Guided, waited_ms: f64) -> Self {
        Answer::Degraded {
            reason,
            assessment: crate::model::guidance_rule::assess(&guided.summary, can),
            waited_ms,
            guided: Some(guided),
        }
    }

    fn probability(&self) -> f32 {
        match self {
            Answer::Model(job) => job.output.probability,
            Answer::Degraded { assessment, .. } => assessment.probability,
        }
    }
}

/// An answer, with the vehicle's stream state after it.
pub(super) struct Answered {
    answer: Answer,
    stream: Option<StreamReport>,
}

/// Records `probability` as the ticket's frame's answer; the report of its vehicle's stream
/// after it (`None`: the frame counted in no stream, see [`Ticket::answered`]).
///
/// [`Ticket::answered`]: crate::server::streams::Ticket::answered
fn stream_report(ticket: crate::server::streams::Ticket, probability: f32) -> Option<StreamReport> {
    let restarted = ticket.restarted();
    ticket.answered(probability).map(|s| StreamReport {
        smoothed_probability: s.probability,
        alert: s.alert,
        frames_in_window: s.frames,
        restarted,
    })
}

/// A degraded answer now, without the model; the frame still counts in its vehicle's stream
/// (it is answered), so an older frame still queued is superseded and a stale one refused.
pub(super) fn degrade_now(
    state: &Arc<AppState>,
    echo: &Echo,
    can: &CanSnapshot,
    reason: DegradedReason,
    waited_ms: f64,
) -> Result<Answered, ApiError> {
    let answer = Answer::degraded(reason, can, waited_ms);
    let stream = match echo.stream_frame() {
        None => None,
        Some(frame) => {
            let ((), ticket) = state.streams.enter(frame, &state.engine, |_, _| ())?;
            stream_report(ticket, answer.probability())
        }
    };
    Ok(Answered { answer, stream })
}

/// When a request the model will not answer gives up waiting for a rule: its margin before
/// its deadline (the rule's answer still has to be written).
fn give_up_time(received: Instant, budget: Duration) -> Instant {
    let margin = crate::server::degraded::margin(budget);
    (received + budget).checked_sub(margin).unwrap_or(received)
}

type Masks = oneshot::Receiver<crate::server::guidance_tier::GuidedResult>;

/// The numbers the tier sent for a frame; `None` (the failure logged) when it failed on it,
/// skipped it (its give-up passed while it waited) or stopped (shutdown) before running it.
fn masks_of(
    got: Result<crate::server::guidance_tier::GuidedResult, oneshot::error::RecvError>,
) -> Option<Guided> {
    match got {
        Ok(Ok(guided)) => Some(guided),
        Ok(Err(e)) => {
            tracing::warn!(error = %e, "the guidance tier failed on a frame");
            None
        }
        Err(_) => None,
    }
}

/// A rule's answer for a frame the model will not answer: the guidance rule's when the
/// guidance tier has the frame's masks by `give_up` (`pending`, when the tier has the frame
/// already; else the frame is given to it now, if it can take it), else the CAN rule's (at
/// once when the tier cannot take the frame, or `frame` is `None`: the request is unguided).
async fn rule_answer(
    state: &AppState,
    frame: Option<Arc<image::RgbImage>>,
    pending: Option<Masks>,
    can: &CanSnapshot,
    reason: DegradedReason,
    give_up: Instant,
    received: Instant,
) -> Answer {
    let waited = || ms_between(received, Instant::now());
    let tier = state.guidance_tier.as_ref();
    let masks = pending.or_else(|| {
        frame
            .zip(tier)
            .and_then(|(f, tier)| tier.submit(f, give_up))
    });
    if let Some(masks) = masks {
        tokio::select! {
            got = masks => if let Some(guided) = masks_of(got) {
                return Answer::guided(reason, can, guided, waited());
            },
            // Dropping the receiver tells the tier nobody waits for the frame any more.
            () = tokio::time::sleep_until(give_up.into()) => {}
        }
    }
    Answer::degraded(reason, can, waited())
}

/// A degraded answer for a request that was never queued (refused by the engine, or asking
/// for `always`): the guidance rule's when the request is guided and the guidance tier has a
/// place for it in time (only then is its frame decoded, and `body`, the request body's
/// permit, is released once it is), else the CAN rule's now. The frame counts in its
/// vehicle's stream either way. Returns the time spent decoding, ms.
pub(super) async fn degrade_unqueued<B>(
    state: &Arc<AppState>,
    raw: RawItem,
    request_id: uuid::Uuid,
    reason: DegradedReason,
    received: Instant,
    body: B,
) -> Result<(Echo, Answered, f64), ApiError> {
    let (budget, options) = state.validator.check_fields(&raw)?;
    let give_up = give_up_time(received, budget);
    let echo = Echo {
        request_id,
        vehicle_id: raw.vehicle_id.clone(),
        timestamp: raw.timestamp,
    };
    // `always` asks for an answer at once, which the tier's few tenths of a second are not.
    let place = (reason != DegradedReason::Asked && options.guided)
        .then(|| state.guidance_tier.as_ref()?.reserve(give_up))
        .flatten();
    let Some(place) = place else {
        state.validator.check(&raw)?;
        drop(body);
        let answered = degrade_now(state, &echo, &raw.can, reason, 0.0)?;
        return Ok((echo, answered, 0.0));
    };
    let decode_started = Instant::now();
    let prepared = prepare_blocking(state, vec![(raw, request_id)])
        .await?
        .remove(0)?;
    drop(body);
    let decode_ms = ms_between(decode_started, Instant::now());
    // Entered as a frame answered at once would be: a newer frame of the vehicle arriving
    // while LaneNet runs does not supersede this one (there is nothing queued to withdraw);
    // both are answered, and the stream takes each by its timestamp.
    let ticket = match echo.stream_frame() {
        None => None,
        Some(frame) => Some(state.streams.enter(frame, &state.engine, |_, _| ())?.1),
    };
    let item = prepared.item;
    let masks = place.submit(Arc::clone(&item.frame));
    let answer = rule_answer(
        state,
        None,
        Some(masks),
        &item.can,
        reason,
        give_up,
        received,
    )
    .await;
    let stream = ticket.and_then(|t| stream_report(t, answer.probability()));
    Ok((echo, Answered { answer, stream }, decode_ms))
}

/// Queues a prepared item (through its vehicle's stream when it names one: 409 when a newer
/// frame of the vehicle makes it worthless); the returned future resolves to its answer or to
/// 504 at its deadline (dropping the receiver, which cancels the item if no worker has
/// started it, and drops it from its batch if one has). Under `when_needed`, the answer is
/// the CAN rule's instead when the deadline is about to pass, the model fails on the item, or
/// no worker is left; under `always` the item is not queued at all.
pub(super) fn submit(
    state: &Arc<AppState>,
    slot: &mut Slot,
    prepared: Prepared,
    received: Instant,
    mode: DegradedMode,
) -> Result<
    (
        Echo,
        impl std::future::Future<Output = Result<Answered, ApiError>>,
    ),
    ApiError,
> {
    let echo = Echo {
        request_id: prepared.item.request_id,
        vehicle_id: prepared.item.vehicle_id.clone(),
        timestamp: prepared.timestamp,
    };
    let deadline = received + prepared.deadline;
    // `Err`: answered by the rule already (`always`), nothing queued.
    let queued = if mode == DegradedMode::Always {
        let can = &prepared.item.can;
        Err(degrade_now(state, &echo, can, DegradedReason::Asked, 0.0)?)
    } else {
        let can = prepared.item.can.clone();
        // What the guidance tier would need, should the model fail on the item.
        let frame = (prepared.item.options.guided).then(|| Arc::clone(&prepared.item.frame));
        let can = (can, frame);
        let item = prepared.item;
        Ok(match echo.stream_frame() {
            None => (
                state.engine.submit(slot, item, deadline, None, None),
                None,
                can,
            ),
            Some(frame) => {
                let (submitted, ticket) =
                    state.streams.enter(frame, &state.engine, |place, key| {
                        state.engine.submit(slot, item, deadline, place, Some(key))
                    })?;
                (submitted, Some(ticket), can)
            }
        })
    };
    let state = Arc::clone(state);
    let answered = async move {
        let ((mut receiver, settle), ticket, (can, frame)) = match queued {
            Ok(queued) => queued,
            Err(answered) => return Ok(answered),
        };
        let waited = || ms_between(received, Instant::now());
        let result = if mode == DegradedMode::WhenNeeded {
            // Give up on the model just before the deadline, leaving time to write the answer.
            let give_up = give_up_time(received, prepared.deadline);
            // A guided frame still unanswered when only the guidance tier's time (twice its
            // mean, for its noise, and a little for the hand-over) is left before the give-up
            // goes to the tier as well, so a late model is stood in for by the guidance rule
            // rather than the CAN rule.
            let hedge = frame.as_ref().and_then(|_| {
                let tier_ms = state.guidance_tier.as_ref()?.expected_ms()?;
                give_up.checked_sub(Duration::from_secs_f64((2.0 * tier_ms + 20.0) / 1e3))
            });
            // The tier's frame: `None` not given, `Some(None)` refused or failed, `Some(Some)`
            // being computed; its numbers, once they came.
            let mut masks: Option<Option<Masks>> = None;
            let mut ready = None;
            let model = wait_for(&state, &mut receiver, deadline);
            tokio::pin!(model);
            loop {
                tokio::select! {
                    answered = &mut model => break match answered {
                        Ok(job) => Ok(Answer::Model(job)),
                        // The model failed early, or no worker is left: the masks, if they
                        // came; else the guidance tier may still have time for the frame.
                        Err(e) => match model_miss(&e) {
                            Some(reason) => Ok(match ready.take() {
                                Some(g) => Answer::guided(reason, &can, g, waited()),
                                None => {
                                    let pending = masks.flatten();
                                    rule_answer(&state, frame, pending, &can, reason, give_up, received)
                                        .await
                                }
                            }),
                            None => Err(e),
                        },
                    },
                    () = sleep_until_some(hedge), if masks.is_none() && hedge.is_some() => {
                        let tier = state.guidance_tier.as_ref().expect("a hedge needs the tier");
                        let frame = frame.clone().expect("a hedge needs the frame");
                        masks = Some(tier.submit(frame, give_up));
                    }
                    // Kept, not answered: the model may still answer before the give-up.
                    got = recv_some(&mut masks) => {
                        masks = Some(None);
                        ready = masks_of(got);
                    }
                    // The model did not answer in time: the masks if they came, else the CAN
                    // rule (no time is left for LaneNet).
                    () = tokio::time::sleep_until(give_up.into()) => break Ok(match ready.take() {
                        Some(g) => Answer::guided(DegradedReason::Late, &can, g, waited()),
                        None => Answer::degraded(DegradedReason::Late, &can, waited()),
                    }),
                }
            }
        } else {
            wait_for(&state, &mut receiver, deadline)
                .await
                .map(Answer::Model)
        };
        // Answered otherwise than by the model (degraded, shutting down): say so before the
        // receiver goes, so the worker that drops the job does not count a client that left.
        if matches!(
            result,
            Ok(Answer::Degraded { .. }) | Err(ApiError::ShuttingDown { .. })
        ) {
            settle.answered_otherwise();
        }
        drop(receiver);
        let answer = result?;
        let stream = ticket.and_then(|t| stream_report(t, answer.probability()));
        Ok(Answered { answer, stream })
    };
    Ok((echo, answered))
}

/// Sleeps until `at`; forever when `None`.
async fn sleep_until_some(at: Option<Instant>) {
    match at {
        Some(at) => tokio::time::sleep_until(at.into()).await,
        None => std::future::pending().await,
    }
}

/// The guidance tier's answer for a frame given to it; pending forever when none was.
async fn recv_some(
    masks: &mut Option<Option<Masks>>,
) -> Result<crate::server::guidance_tier::GuidedResult, oneshot::error::RecvError> {
    match masks {
        Some(Some(receiver)) => receiver.await,
        _ => std::future::pending().await,
    }
}

/// Why the model's answer did not come, when a degraded one can stand in for it.
fn model_miss(e: &ApiError) -> Option<DegradedReason> {
    match e {
        ApiError::DeadlineExceeded => Some(DegradedReason::Late),
        ApiError::Model { .. } | ApiError::WorkerPanic { .. } => Some(DegradedReason::ModelFailure),
        ApiError::NoWorkers { .. } => Some(DegradedReason::NoWorkers),
        _ => None,
    }
}

/// The answer, or 504 at the deadline, or 503 when a shutdown gives up on waiting.
pub(super) async fn wait_for(
    state: &AppState,
    answer: &mut oneshot::Receiver<JobResult>,
    deadline: Instant,
) -> Result<JobOutput, ApiError> {
    tokio::select! {
        answered = tokio::time::timeout_at(deadline.into(), answer) => match answered {
            Ok(Ok(result)) => result.map_err(ApiError::from),
            Ok(Err(_)) => Err(ApiError::Model {
                detail: "the worker stopped before answering".into(),
            }),
            Err(_) => Err(ApiError::DeadlineExceeded),
        },
        () = state.given_up() => Err(ApiError::ShuttingDown {
            retry_after_s: state.config.retry_after_s,
        }),
    }
}

pub(super) fn respond(
    state: &AppState,
    echo: Echo,
    answered: Answered,
    decode_ms: f64,
    received: Instant,
) -> PredictResponse {
    let Answered { answer, stream } = answered;
    let total = ms_between(received, Instant::now());
    let job = match answer {
        Answer::Model(job) => job,
        Answer::Degraded {
            reason,
            assessment,
            waited_ms,
            guided,
        } => {
            let path = match guided {
                Some(_) => AnswerPath::GuidanceRule,
                None => AnswerPath::CanRule,
            };
            state
                .metrics
                .answers
                .with_label_values(&[path.label()])
                .inc();
            if decode_ms > 0.0 {
                state.metrics.observe_stage("decode", decode_ms);
            }
            state
                .metrics
                .degraded
                .with_label_values(&[reason.label()])
                .inc();
            let alert = assessment.probability >= state.model.alert_threshold;
            let explanation = assessment.explanation().filter(|_| alert);
            let raw_text = match (alert, &explanation) {
                (true, Some(reason)) => format!("Yes. {reason}"),
                (true, None) => "Yes.".to_string(),
                (false, _) => "No.".to_string(),
            };
            return PredictResponse {
                request_id: echo.request_id,
                vehicle_id: echo.vehicle_id,
                timestamp: echo.timestamp,
                alert,
                probability: assessment.probability,
                explanation,
                raw_text,
                guidance: guided.as_ref().map(|g| GuidanceReport {
                    summary: g.summary.clone(),
                    binary_png: None,
                    instance_png: None,
                }),
                model: ModelRef::from(&state.model),
                answered_by: path,
                degraded: true,
                degraded_reason: Some(reason),
                batch_size: 0,
                timings_ms: TimingsMs {
                    queue: (waited_ms - guided.as_ref().map_or(0.0, |g| g.ms)).max(0.0),
                    decode: decode_ms,
                    guidance: guided.as_ref().map_or(0.0, |g| g.ms),
                    total,
                    ..TimingsMs::default()
                },
                stream,
            };
        }
    };
    state.metrics.model_answered(job.output.alert);
    // Only frames that were decoded: a CAN rule's answer's frame never is (the guidance
    // rule's frames are counted above).
    state.metrics.observe_stage("decode", decode_ms);
    let out = job.output;
    let b64 =
        |png: Option<Vec<u8>>| png.map(|p| base64::engine::general_purpose::STANDARD.encode(p));
    let guidance = out.guidance.map(|g| GuidanceReport {
        summary: g.summary,
        binary_png: b64(g.binary_png),
        instance_png: b64(g.instance_png),
    });
    PredictResponse {
        request_id: echo.request_id,
        vehicle_id: echo.vehicle_id,
        timestamp: echo.timestamp,
        alert: out.alert,
        probability: out.probability,
        explanation: out.explanation,
        raw_text: out.raw_text,
        guidance,
        model: ModelRef::from(&state.model),
        answered_by: AnswerPath::Model,
        degraded: false,
        degraded_reason: None,
        batch_size: job.batch_size,
        timings_ms: TimingsMs {
            queue: job.queue_ms,
            decode: decode_ms,
            guidance: out.timings.guidance,
            vision: out.timings.vision,
            prefill: out.timings.prefill,
            generate: out.timings.generate,
            total,
        },
        stream,
    }
}

/// Decodes and validates items on the blocking pool (image decoding is CPU work).
pub(super) async fn prepare_blocking(
    state: &Arc<AppState>,
    raws: Vec<(RawItem, uuid::Uuid)>,
) -> Result<Vec<Result<Prepared, ApiError>>, ApiError> {
    let state = Arc::clone(state);
    tokio::task::spawn_blocking(move || {
        raws.into_iter()
            .map(|(raw, id)| state.validator.prepare(raw, id))
            .collect()
    })
    .await
    .map_err(|e| {
        tracing::error!(error = %e, "decoding the request failed");
        ApiError::Model {
            detail: format!("request decoding failed: {e}"),
        }
    })
}

pub(super) enum BodyKind {
    Json,
    Multipart,
}

pub(super) fn body_kind(headers: &HeaderMap) -> Result<BodyKind, ApiError> {
    let found = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let mime = found
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    if mime == "application/json" || mime.ends_with("+json") {
        Ok(BodyKind::Json)
    } else if mime == "multipart/form-data" {
        Ok(BodyKind::Multipart)
    } else {
        Err(ApiError::UnsupportedMediaType {
            found: if found.is_empty() {
                "(none)".into()
            } else {
                found.into()
            },
        })
    }
}

/// Bounds the time a request may take to send its body (see [`super::body::within`]).
pub(super) async fn within_body_timeout<T>(
    state: &AppState,
    received: Instant,
    read: impl std::future::Future<Output = Result<T, ApiError>>,
) -> Result<T, ApiError> {
    let limit = Duration::from_millis(state.config.max_deadline_ms);
    super::body::within(limit, received, read).await
}

pub(super) async fn read_json_body(
    state: &AppState,
    body: Body,
) -> Result<axum::body::Bytes, ApiError> {
    super::body::read_to_limit(body, state.config.max_body_bytes).await
}

/// A request body, read and parsed but with its frame still encoded (JSON: base64).
pub(super) enum Incoming {
    Json(Box<PredictRequest>),
    Multipart(Box<RawItem>),
}

impl Incoming {
    /// The fields other than the frame, with the vehicle the header names when the body
    /// names none.
    pub(super) fn fields<'a>(&'a self, header_vehicle: Option<&'a str>) -> Fields<'a> {
        let (can, vehicle, timestamp, deadline_ms, options) = match self {
            Incoming::Json(r) => (
                &r.can,
                &r.vehicle_id,
                r.timestamp,
                r.deadline_ms,
                &r.options,
            ),
            Incoming::Multipart(r) => (
                &r.can,
                &r.vehicle_id,
                r.timestamp,
                r.deadline_ms,
                &r.options,
            ),
        };
        Fields {
            can,
            vehicle_id: vehicle.as_deref().or(header_vehicle),
            timestamp,
            deadline_ms,
            options: options.as_ref(),
        }
    }

    pub(super) fn degraded_mode(&self) -> Option<DegradedMode> {
        let options = match self {
            Incoming::Json(r) => r.options.as_ref(),
            Incoming::Multipart(r) => r.options.as_ref(),
        };
        options.and_then(|o| o.degraded)
    }

    pub(super) fn into_raw(self, max_image_bytes: usize) -> Result<RawItem, ApiError> {
        match self {
            Incoming::Json(r) => raw_from_json(*r, max_image_bytes),
            Incoming::Multipart(r) => Ok(*r),
        }
    }
}

pub(super) async fn read_single(state: &AppState, req: Request) -> Result<Incoming, ApiError> {
    let max_image = state.config.max_image_bytes;
    match body_kind(req.headers())? {
        BodyKind::Json => {
            let bytes = read_json_body(state, req.into_body()).await?;
            Ok(Incoming::Json(Box::new(parse_json::<PredictRequest>(
                &bytes,
            )?)))
        }
        BodyKind::Multipart => {
            let form =
                Multipart::from_request(req, &())
                    .await
                    .map_err(|e| ApiError::Malformed {
                        detail: format!("malformed multipart body: {}", e.body_text()),
                    })?;
            let raw = raw_from_multipart(form, max_image).await?;
            Ok(Incoming::Multipart(Box::new(raw)))
        }
    }
}
