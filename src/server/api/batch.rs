//! `POST /v1/predict/batch`: many frames in one call, queued together when the queue can take
//! them all, else answered item by item as `/v1/predict` would answer each.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use axum::extract::{FromRequest, Multipart, Request, State};
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};

use super::middleware::RequestId;
use super::predict::{
    body_kind, degrade_unqueued, degraded_reason, fail, prepare_blocking, read_json_body, reserve,
    respond, submit, vehicle_header, with_vehicle_header, within_body_timeout, BodyKind,
};
use super::problem::{ApiError, Problem};
use super::types::*;
use crate::server::degraded::{DegradedMode, DegradedReason};
use crate::server::engine::{ms_between, Slot};
use crate::server::validation::{
    check_vehicle_id, parse_json, raw_from_json, raws_from_multipart_batch, RawItem,
};
use crate::server::AppState;

type AppStateRef = State<Arc<AppState>>;

#[utoipa::path(
    post,
    path = "/v1/predict/batch",
    tag = "predict",
    summary = "Predict for many frames in one call",
    description = "All items are queued together when the queue can take them all; when it cannot (full, or too slow for their deadlines), each item is answered as /v1/predict would answer it alone: queued if a place is left, else the CAN rule's degraded answer (`degraded: when_needed`) or its own 503 (`never`). Each item gets its own result: a prediction, or the problem it would have had on its own. `X-Vehicle-Id`, when sent, is the vehicle of every item (an item naming another is that item's 422).",
    params(("X-Vehicle-Id" = Option<String>, Header, description = "The vehicle of every item: taken as an item's `vehicle_id` when it gives none; an item naming another is that item's 422")),
    request_body(content((BatchRequest = "application/json"), (BatchMultipart = "multipart/form-data"))),
    responses(
        (status = 200, description = "One result per item, in order", body = BatchResponse),
        (status = 400, description = "The body cannot be parsed", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown API key", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "The body is over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Neither JSON nor multipart", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "No items, too many items, or an item that is not an object of the right shape (a field of the wrong type, a bound the schema states: an empty `frame`, `vehicle_id` over 128 characters, `deadline_ms` or `options.max_new_tokens` of 0, `deadline_ms` beyond int64)", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:invalid-field", "title": "A field is invalid", "status": 422, "detail": "40 items; at most 32 per call", "field": "items", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 503, description = "The service is shutting down, or too many bodies are in flight", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait before retrying"))),
    ),
    security((), ("bearer" = []))
)]
pub async fn predict_batch(
    State(state): AppStateRef,
    Extension(id): Extension<RequestId>,
    req: Request,
) -> Response {
    match predict_many(&state, id, req).await {
        Ok(answer) => Json(answer).into_response(),
        Err(e) => fail(&state, id, e),
    }
}

/// The bounds the OpenAPI schema itself states for an item (a non-empty `frame`, `vehicle_id`
/// ≤ 128 characters, `deadline_ms` from 1 to the int64 maximum, `options.max_new_tokens` ≥ 1): an item outside them is a
/// malformed call, refused whole like any other shape error. Bounds the schema cannot state
/// (the server's limits, decodable frames) are the item's own 422 inside the answer.
fn schema_bounds(
    frame_len: usize,
    vehicle_id: Option<&str>,
    deadline_ms: Option<u64>,
    options: &Option<PredictOptions>,
) -> Result<(), ApiError> {
    if frame_len == 0 {
        return Err(ApiError::invalid("frame", "the frame is empty"));
    }
    check_vehicle_id(vehicle_id)?;
    match deadline_ms {
        Some(0) => return Err(ApiError::invalid("deadline_ms", "must be at least 1")),
        // The schema's `int64`.
        Some(ms) if ms > i64::MAX as u64 => {
            return Err(ApiError::invalid(
                "deadline_ms",
                format!("must be at most {} (int64)", i64::MAX),
            ))
        }
        _ => {}
    }
    if options.as_ref().and_then(|o| o.max_new_tokens) == Some(0) {
        return Err(ApiError::invalid(
            "options.max_new_tokens",
            "must be at least 1",
        ));
    }
    Ok(())
}

/// [`schema_bounds`] of every item `(frame length, vehicle_id, deadline_ms, options)`; the
/// first outside them refuses the call, named by its index.
fn each_in_schema_bounds<'a>(
    items: impl Iterator<
        Item = (
            usize,
            Option<&'a str>,
            Option<u64>,
            &'a Option<PredictOptions>,
        ),
    >,
) -> Result<(), ApiError> {
    for (i, (frame, vehicle_id, deadline_ms, options)) in items.enumerate() {
        schema_bounds(frame, vehicle_id, deadline_ms, options).map_err(|e| e.in_item(i))?;
    }
    Ok(())
}

/// The items of a call, parsed but with their frames still encoded.
enum Parsed {
    Json(Vec<PredictRequest>),
    Multipart(Vec<RawItem>),
}

impl Parsed {
    fn len(&self) -> usize {
        match self {
            Parsed::Json(items) => items.len(),
            Parsed::Multipart(items) => items.len(),
        }
    }

    fn deadlines_ms(&self) -> Vec<Option<u64>> {
        match self {
            Parsed::Json(items) => items.iter().map(|i| i.deadline_ms).collect(),
            Parsed::Multipart(items) => items.iter().map(|i| i.deadline_ms).collect(),
        }
    }

    /// Base64-decodes the JSON frames (a bad one is its item's error).
    fn into_raws(self, max_image_bytes: usize) -> Vec<Result<RawItem, ApiError>> {
        match self {
            Parsed::Json(items) => items
                .into_iter()
                .map(|item| raw_from_json(item, max_image_bytes))
                .collect(),
            Parsed::Multipart(items) => items.into_iter().map(Ok).collect(),
        }
    }
}

/// What becomes of one item once the queue has been asked.
enum Plan {
    /// Queued with the call's shared places (`None`) or its own.
    Queue(Option<Slot>),
    /// Answered by the CAN rule now, without decoding its frame.
    Degrade(DegradedReason),
    Fail(ApiError),
}

type Pending = Pin<Box<dyn Future<Output = Result<PredictResponse, ApiError>> + Send>>;

async fn predict_many(
    state: &Arc<AppState>,
    id: RequestId,
    req: Request,
) -> Result<BatchResponse, ApiError> {
    let received = Instant::now();
    let vehicle = vehicle_header(req.headers())?;
    let body = state.body_budget.admit(req.headers())?;
    let max = state.config.max_batch_items;
    let max_image = state.config.max_image_bytes;
    let check_count = |n: usize| {
        if n == 0 || n > max {
            return Err(ApiError::invalid(
                "items",
                format!("{n} items; 1 to {max} per call"),
            ));
        }
        Ok(())
    };
    // The body is read first (holding no queue place), then the places are reserved, before
    // any frame is base64-decoded or decoded.
    let parsed = match body_kind(req.headers())? {
        BodyKind::Json => {
            let bytes =
                within_body_timeout(state, received, read_json_body(state, req.into_body()))
                    .await?;
            let batch: BatchRequest = parse_json(&bytes)?;
            check_count(batch.items.len())?;
            // What the schema itself bounds refuses the call, like any other shape error.
            each_in_schema_bounds(batch.items.iter().map(|item| {
                let id = item.vehicle_id.as_deref();
                (item.frame.len(), id, item.deadline_ms, &item.options)
            }))?;
            Parsed::Json(batch.items)
        }
        BodyKind::Multipart => {
            let read = async {
                let form =
                    Multipart::from_request(req, &())
                        .await
                        .map_err(|e| ApiError::Malformed {
                            detail: format!("malformed multipart body: {}", e.body_text()),
                        })?;
                raws_from_multipart_batch(form, max_image, max).await
            };
            let items = within_body_timeout(state, received, read).await?;
            check_count(items.len())?;
            each_in_schema_bounds(items.iter().map(|item| {
                let id = item.vehicle_id.as_deref();
                (item.frame.len(), id, item.deadline_ms, &item.options)
            }))?;
            Parsed::Multipart(items)
        }
    };
    let n = parsed.len();
    // An invalid deadline is that item's 422 later; here it counts as the default.
    let deadlines: Vec<Instant> = parsed
        .deadlines_ms()
        .into_iter()
        .map(|ms| {
            let budget = state
                .validator
                .deadline(ms)
                .or_else(|_| state.validator.deadline(None));
            received + budget.unwrap_or_default()
        })
        .collect();
    let latest = deadlines.iter().copied().max().unwrap_or(received);
    // All items are queued together when the queue can take them all; when it cannot (full,
    // or too slow for their deadlines), each item is answered as the single route would
    // answer it: queued if a place is left for it, else by the CAN rule (`when_needed`) or
    // with its own 503 (`never`). Refusals not about the model's time refuse the call.
    let mut shared = match reserve(state, n, latest) {
        Ok(slot) => Some(slot),
        Err(e) if degraded_reason(&e).is_some() => None,
        Err(e) => return Err(e),
    };
    let raws = parsed.into_raws(max_image);
    let mut plans = Vec::with_capacity(n);
    let mut to_prepare = Vec::new();
    let mut modes = Vec::with_capacity(n);
    let mut checked = Vec::with_capacity(n);
    for (i, raw) in raws.into_iter().enumerate() {
        let raw = match raw
            .and_then(|mut r| with_vehicle_header(&mut r, vehicle.as_deref()).map(|()| r))
        {
            Ok(raw) => raw,
            Err(e) => {
                modes.push(state.config.degraded);
                plans.push(Plan::Fail(e.in_item(i)));
                checked.push(None);
                continue;
            }
        };
        let mode = raw
            .options
            .as_ref()
            .and_then(|o| o.degraded)
            .unwrap_or(state.config.degraded);
        modes.push(mode);
        let plan = if shared.is_some() {
            Plan::Queue(None)
        } else if mode == DegradedMode::Always {
            Plan::Degrade(DegradedReason::Asked)
        } else {
            match reserve(state, 1, deadlines[i]) {
                Ok(slot) => Plan::Queue(Some(slot)),
                Err(e) => match (mode, degraded_reason(&e)) {
                    (DegradedMode::WhenNeeded, Some(reason)) => Plan::Degrade(reason),
                    _ => Plan::Fail(e.in_item(i)),
                },
            }
        };
        match plan {
            Plan::Queue(_) => {
                to_prepare.push((raw, uuid::Uuid::new_v4()));
                checked.push(None);
            }
            _ => checked.push(Some(raw)),
        }
        plans.push(plan);
    }
    let decode_started = Instant::now();
    let decoding = to_prepare.len();
    let mut prepared = prepare_blocking(state, to_prepare).await?.into_iter();
    // The body's bytes are gone once decoded; what waits now is bounded by the queue.
    drop(body);
    let decode_ms = ms_between(decode_started, Instant::now()) / decoding.max(1) as f64;

    let mut pending: Vec<Result<(uuid::Uuid, Pending), ApiError>> = Vec::with_capacity(n);
    for (i, (plan, raw)) in plans.into_iter().zip(checked).enumerate() {
        pending.push(match plan {
            Plan::Fail(e) => Err(e),
            Plan::Queue(own) => {
                let item = prepared
                    .next()
                    .expect("one prepared result per queued item");
                match item {
                    Err(e) => Err(e.in_item(i)),
                    Ok(p) => {
                        let mut own = own;
                        let slot = match (own.as_mut(), shared.as_mut()) {
                            (Some(slot), _) | (None, Some(slot)) => slot,
                            (None, None) => unreachable!("a queued item has a place"),
                        };
                        match submit(state, slot, p, received, modes[i]) {
                            Err(e) => Err(e.in_item(i)),
                            Ok((echo, answer)) => {
                                let rid = echo.request_id;
                                let state = Arc::clone(state);
                                let done: Pending = Box::pin(async move {
                                    let answered = answer.await?;
                                    Ok(respond(&state, echo, answered, decode_ms, received))
                                });
                                Ok((rid, done))
                            }
                        }
                    }
                }
            }
            Plan::Degrade(reason) => {
                let raw = raw.expect("a degraded item keeps its raw fields");
                degrade_item(state, raw, i, reason, received)
            }
        });
    }
    drop(shared);
    let results = futures::future::join_all(pending.into_iter().enumerate().map(
        |(index, p)| async move {
            let (request_id, result) = match p {
                Ok((rid, answer)) => (rid, answer.await),
                Err(e) => (id.0, Err(e)),
            };
            item_result(state, index, request_id, result)
        },
    ))
    .await;
    Ok(BatchResponse {
        request_id: id.0,
        results,
    })
}

/// An item answered by a rule without queueing it: its fields are checked (the frame's
/// header too) as the single route checks a degraded request's; the guidance tier answers it
/// when it can have the frame's masks in time, else the CAN rule at once.
fn degrade_item(
    state: &Arc<AppState>,
    raw: RawItem,
    index: usize,
    reason: DegradedReason,
    received: Instant,
) -> Result<(uuid::Uuid, Pending), ApiError> {
    let rid = uuid::Uuid::new_v4();
    let state = Arc::clone(state);
    let answered = async move {
        let (echo, answered, decode_ms) = degrade_unqueued(&state, raw, rid, reason, received, ())
            .await
            .map_err(|e| e.in_item(index))?;
        Ok(respond(&state, echo, answered, decode_ms, received))
    };
    Ok((rid, Box::pin(answered)))
}

fn item_result(
    state: &AppState,
    index: usize,
    request_id: uuid::Uuid,
    result: Result<PredictResponse, ApiError>,
) -> BatchItemResult {
    match result {
        Ok(prediction) => BatchItemResult {
            index,
            status: 200,
            prediction: Some(prediction),
            error: None,
        },
        Err(e) => {
            if let Some(why) = e.refusal() {
                state.metrics.refuse(why);
            }
            BatchItemResult {
                index,
                status: e.status().as_u16(),
                prediction: None,
                error: Some(e.to_problem(Some(request_id))),
            }
        }
    }
}
