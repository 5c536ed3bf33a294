//! `POST /v1/predict/batch`: many frames in one call, queued together or refused together.

use std::sync::Arc;
use std::time::Instant;

use axum::extract::{FromRequest, Multipart, Request, State};
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};

use super::middleware::RequestId;
use super::predict::{
    body_kind, fail, prepare_blocking, read_json_body, reserve, respond, submit,
    within_body_timeout, BodyKind,
};
use super::problem::{ApiError, Problem};
use super::types::*;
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
    description = "All items are queued together or the call is refused (503). Each item gets its own result: a prediction, or the problem it would have had on its own.",
    request_body(content((BatchRequest = "application/json"), (BatchMultipart = "multipart/form-data"))),
    responses(
        (status = 200, description = "One result per item, in order", body = BatchResponse),
        (status = 400, description = "The body cannot be parsed", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown API key", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "The body is over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Neither JSON nor multipart", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "No items, too many items, or an item that is not an object of the right shape (a field of the wrong type, a bound the schema states: an empty `frame`, `vehicle_id` over 128 characters, `deadline_ms` or `options.max_new_tokens` of 0, `deadline_ms` beyond int64)", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:invalid-field", "title": "A field is invalid", "status": 422, "detail": "40 items; at most 32 per call", "field": "items", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 503, description = "The queue cannot take all items, or the service is shutting down", body = Problem, content_type = "application/problem+json",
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

async fn predict_many(
    state: &Arc<AppState>,
    id: RequestId,
    req: Request,
) -> Result<BatchResponse, ApiError> {
    let received = Instant::now();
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
    // The body is read first (holding no queue place), then the places are reserved for the
    // latest deadline among the items, before any frame is base64-decoded or decoded.
    let latest = |asked: &mut dyn Iterator<Item = Option<u64>>| -> Result<Instant, ApiError> {
        let mut latest = received;
        for ms in asked {
            // An invalid deadline is that item's 422 later; here it counts as the default.
            let budget = state
                .validator
                .deadline(ms)
                .or_else(|_| state.validator.deadline(None));
            latest = latest.max(received + budget.unwrap_or_default());
        }
        Ok(latest)
    };
    let (mut slot, raws): (Slot, Vec<Result<RawItem, ApiError>>) = match body_kind(req.headers())? {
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
            let deadline = latest(&mut batch.items.iter().map(|i| i.deadline_ms))?;
            let slot = reserve(state, batch.items.len(), deadline)?;
            let raws = batch
                .items
                .into_iter()
                // Errors get their `items[i].` prefix once, below, with every other item error.
                .map(|item| raw_from_json(item, max_image))
                .collect();
            (slot, raws)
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
            let deadline = latest(&mut items.iter().map(|i| i.deadline_ms))?;
            (
                reserve(state, items.len(), deadline)?,
                items.into_iter().map(Ok).collect(),
            )
        }
    };
    let n = raws.len();
    let decode_started = Instant::now();
    // Decode the well-formed items together; an item's parse error stays at its index.
    let mut to_prepare = Vec::with_capacity(n);
    let modes: Vec<_> = raws
        .iter()
        .map(|r| {
            r.as_ref()
                .ok()
                .and_then(|raw| raw.options.as_ref()?.degraded)
        })
        .collect();
    let raws: Vec<Result<(), ApiError>> = raws
        .into_iter()
        .map(|r| r.map(|raw| to_prepare.push((raw, uuid::Uuid::new_v4()))))
        .collect();
    let mut prepared = prepare_blocking(state, to_prepare).await?.into_iter();
    // The body's bytes are gone once decoded; what waits now is bounded by the queue.
    drop(body);
    let decode_ms = ms_between(decode_started, Instant::now()) / n as f64;

    let mut pending = Vec::with_capacity(n);
    for (i, raw) in raws.into_iter().enumerate() {
        let item = match raw {
            Ok(_) => prepared
                .next()
                .expect("one prepared result per parsed item"),
            Err(e) => Err(e),
        };
        pending.push(match item {
            Ok(p) => {
                let mode = modes[i].unwrap_or(state.config.degraded);
                submit(state, &mut slot, p, received, mode).map_err(|e| e.in_item(i))
            }
            Err(e) => Err(e.in_item(i)),
        });
    }
    drop(slot);
    let results = futures::future::join_all(pending.into_iter().enumerate().map(
        |(index, p)| async move {
            let (request_id, result) = match p {
                Ok((echo, answer)) => {
                    let rid = echo.request_id;
                    (
                        rid,
                        answer
                            .await
                            .map(|job| respond(state, echo, job, decode_ms, received)),
                    )
                }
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
