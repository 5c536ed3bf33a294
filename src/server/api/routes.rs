//! Route handlers. Each handler reserves its queue place first, so a full queue refuses the
//! request before its body is read or its frame decoded.

use std::sync::Arc;
use std::time::Instant;

use axum::body::{to_bytes, Body};
use axum::extract::{DefaultBodyLimit, FromRequest, Multipart, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Extension, Json, Router};
use base64::Engine as _;
use tokio::sync::oneshot;

use super::middleware::{self, RequestId};
use super::problem::{ApiError, Problem};
use super::types::*;
use crate::server::engine::{ms_between, JobOutput, JobResult, Refused, Slot};
use crate::server::validation::{
    parse_json, raw_from_json, raw_from_multipart, raws_from_multipart_batch, Prepared, RawItem,
};
use crate::server::AppState;

type AppStateRef = State<Arc<AppState>>;

pub fn router(state: Arc<AppState>) -> Router {
    Router::new()
        .route("/v1/predict", post(predict))
        .route("/predict", post(predict_alias))
        .route("/v1/predict/batch", post(predict_batch))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi_json))
        .route("/v1/model", get(model))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(state.config.max_body_bytes))
        .layer(axum::middleware::from_fn_with_state(
            Arc::clone(&state),
            middleware::auth,
        ))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(
            handler_panicked,
        ))
        .layer(axum::middleware::from_fn_with_state(
            Arc::clone(&state),
            middleware::metrics,
        ))
        .layer(axum::middleware::from_fn(middleware::request_id))
        .with_state(state)
}

/// A bug in a handler answers 500 as a problem document instead of dropping the connection.
fn handler_panicked(_: Box<dyn std::any::Any + Send + 'static>) -> Response {
    tracing::error!("a request handler panicked");
    ApiError::Model {
        detail: "internal error while handling the request".into(),
    }
    .into_response()
}

/// Answers an error, counting it as a refusal where it is one.
fn fail(state: &AppState, id: RequestId, e: ApiError) -> Response {
    if let Some(why) = e.refusal() {
        state.metrics.refuse(why);
    }
    if e == ApiError::DeadlineExceeded {
        state
            .metrics
            .refuse(crate::server::metrics::Refusal::Deadline);
    }
    e.into_response_for(id.0)
}

fn reserve(state: &AppState, slots: usize) -> Result<Slot, ApiError> {
    let retry_after_s = state.config.retry_after_s;
    state.engine.reserve(slots).map_err(|e| match e {
        Refused::Full => ApiError::QueueFull { retry_after_s },
        Refused::Closed => ApiError::ShuttingDown { retry_after_s },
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
    responses(
        (status = 200, description = "The model's answer", body = PredictResponse),
        (status = 400, description = "The body cannot be parsed", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:malformed-body", "title": "The body cannot be parsed", "status": 400, "detail": "malformed JSON: EOF while parsing an object at line 1 column 10", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 401, description = "Missing or unknown API key", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:unauthorized", "title": "Unauthorized", "status": 401, "detail": "missing or unknown API key", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 413, description = "Body, frame bytes or frame dimensions over the limits", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:too-large", "title": "Too large", "status": 413, "detail": "the frame is 100000x100000 pixels; the limits are 4096x4096 and 8847360 pixels", "field": "frame", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 415, description = "Neither JSON nor multipart", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:unsupported-media-type", "title": "Unsupported content type", "status": 415, "detail": "unsupported content type \"text/plain\"", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 422, description = "A field is missing or invalid: frame, CAN value, options, deadline", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:invalid-field", "title": "A field is invalid", "status": 422, "detail": "CAN field `op_lane_left_prob`: 1.5 is outside the valid range 0 to 1", "field": "can.op_lane_left_prob", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 500, description = "The model failed on this request's batch", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:model-panic", "title": "The model failed", "status": 500, "detail": "the model failed on this request's batch", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11", "batch_request_ids": ["7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11", "0b3c3c7e-5f0e-4b8e-9a7e-2f7c9d8e1a22"]})),
        (status = 503, description = "The queue is full, or the service is shutting down", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait before retrying")),
            example = json!({"type": "urn:lkalert:problem:queue-full", "title": "The queue is full", "status": 503, "detail": "the queue is full", "retry_after_s": 1, "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
        (status = 504, description = "The deadline passed before a worker could start the request", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:deadline-exceeded", "title": "Deadline exceeded", "status": 504, "detail": "the deadline passed before a worker could start this request", "request_id": "7f8c1e52-8a55-4c59-9d2b-3f1d8f0e9a11"})),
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
    let mut slot = reserve(state, 1)?;
    let raw = read_single(state, req).await?;
    let decode_started = Instant::now();
    let mut prepared = prepare_blocking(state, vec![(raw, id.0)]).await?;
    let prepared = prepared.remove(0)?;
    let decode_ms = ms_between(decode_started, Instant::now());
    let (echo, answer) = submit(state, &mut slot, prepared, received);
    drop(slot);
    let output = answer.await?;
    Ok(respond(state, echo, output, decode_ms, received))
}

/// What the response repeats from the request.
struct Echo {
    request_id: uuid::Uuid,
    vehicle_id: Option<String>,
    timestamp: Option<f64>,
}

/// Queues a prepared item; the returned future resolves to its answer or to 504 at its
/// deadline (dropping the receiver, which cancels the item if no worker has started it).
fn submit(
    state: &Arc<AppState>,
    slot: &mut Slot,
    prepared: Prepared,
    received: Instant,
) -> (
    Echo,
    impl std::future::Future<Output = Result<JobOutput, ApiError>>,
) {
    let echo = Echo {
        request_id: prepared.item.request_id,
        vehicle_id: prepared.item.vehicle_id.clone(),
        timestamp: prepared.timestamp,
    };
    let deadline = received + prepared.deadline;
    let answer = state.engine.submit(slot, prepared.item, deadline);
    (echo, wait_for(answer, deadline))
}

async fn wait_for(
    answer: oneshot::Receiver<JobResult>,
    deadline: Instant,
) -> Result<JobOutput, ApiError> {
    match tokio::time::timeout_at(deadline.into(), answer).await {
        Ok(Ok(result)) => result.map_err(ApiError::from),
        Ok(Err(_)) => Err(ApiError::Model {
            detail: "the worker stopped before answering".into(),
        }),
        Err(_) => Err(ApiError::DeadlineExceeded),
    }
}

fn respond(
    state: &AppState,
    echo: Echo,
    job: JobOutput,
    decode_ms: f64,
    received: Instant,
) -> PredictResponse {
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
        batch_size: job.batch_size,
        timings_ms: TimingsMs {
            queue: job.queue_ms,
            decode: decode_ms,
            guidance: out.timings.guidance,
            vision: out.timings.vision,
            prefill: out.timings.prefill,
            generate: out.timings.generate,
            total: ms_between(received, Instant::now()),
        },
    }
}

/// Decodes and validates items on the blocking pool (image decoding is CPU work).
async fn prepare_blocking(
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
    .map_err(|e| ApiError::Model {
        detail: format!("request decoding failed: {e}"),
    })
}

enum BodyKind {
    Json,
    Multipart,
}

fn body_kind(headers: &HeaderMap) -> Result<BodyKind, ApiError> {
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

async fn read_json_body(state: &AppState, body: Body) -> Result<axum::body::Bytes, ApiError> {
    let limit = state.config.max_body_bytes;
    to_bytes(body, limit).await.map_err(|e| {
        ApiError::too_large(
            "body",
            format!("the body exceeds {limit} bytes or could not be read: {e}"),
        )
    })
}

async fn read_single(state: &AppState, req: Request) -> Result<RawItem, ApiError> {
    let max_image = state.config.max_image_bytes;
    match body_kind(req.headers())? {
        BodyKind::Json => {
            let bytes = read_json_body(state, req.into_body()).await?;
            raw_from_json(parse_json::<PredictRequest>(&bytes)?, max_image)
        }
        BodyKind::Multipart => {
            let form =
                Multipart::from_request(req, &())
                    .await
                    .map_err(|e| ApiError::Malformed {
                        detail: format!("malformed multipart body: {}", e.body_text()),
                    })?;
            raw_from_multipart(form, max_image).await
        }
    }
}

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
        (status = 422, description = "No items, too many items, or an item that is not an object of the right shape", body = Problem, content_type = "application/problem+json",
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

async fn predict_many(
    state: &Arc<AppState>,
    id: RequestId,
    req: Request,
) -> Result<BatchResponse, ApiError> {
    let received = Instant::now();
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
    // JSON: the queue places are reserved before any frame is base64-decoded. Multipart: the
    // item count is known only once the form is read; frames are still not decoded.
    let (mut slot, raws): (Slot, Vec<Result<RawItem, ApiError>>) = match body_kind(req.headers())? {
        BodyKind::Json => {
            let bytes = read_json_body(state, req.into_body()).await?;
            let batch: BatchRequest = parse_json(&bytes)?;
            check_count(batch.items.len())?;
            let slot = reserve(state, batch.items.len())?;
            let raws = batch
                .items
                .into_iter()
                .enumerate()
                .map(|(i, item)| raw_from_json(item, max_image).map_err(|e| e.in_item(i)))
                .collect();
            (slot, raws)
        }
        BodyKind::Multipart => {
            let form =
                Multipart::from_request(req, &())
                    .await
                    .map_err(|e| ApiError::Malformed {
                        detail: format!("malformed multipart body: {}", e.body_text()),
                    })?;
            let items = raws_from_multipart_batch(form, max_image, max).await?;
            check_count(items.len())?;
            (
                reserve(state, items.len())?,
                items.into_iter().map(Ok).collect(),
            )
        }
    };
    let n = raws.len();
    let decode_started = Instant::now();
    // Decode the well-formed items together; an item's parse error stays at its index.
    let mut to_prepare = Vec::with_capacity(n);
    let raws: Vec<Result<(), ApiError>> = raws
        .into_iter()
        .map(|r| r.map(|raw| to_prepare.push((raw, uuid::Uuid::new_v4()))))
        .collect();
    let mut prepared = prepare_blocking(state, to_prepare).await?.into_iter();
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
                let (echo, answer) = submit(state, &mut slot, p, received);
                Ok((echo, answer))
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
            if e == ApiError::DeadlineExceeded {
                state
                    .metrics
                    .refuse(crate::server::metrics::Refusal::Deadline);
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

#[utoipa::path(
    get,
    path = "/healthz",
    tag = "operations",
    summary = "The process is alive",
    responses((status = 200, description = "Alive", body = Health))
)]
pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok".into(),
    })
}

#[utoipa::path(
    get,
    path = "/readyz",
    tag = "operations",
    summary = "The model is loaded, workers are up, the service is not draining and the queue is below its high-water mark",
    responses(
        (status = 200, description = "Ready", body = Readiness),
        (status = 503, description = "Not ready; `reason` says why", body = Readiness,
            example = json!({"ready": false, "draining": true, "workers_alive": 2, "workers": 2, "queue_occupancy": 3, "queue_high_water": 48, "reason": "draining for shutdown"})),
    )
)]
pub async fn readyz(State(state): AppStateRef) -> Response {
    let r = state.readiness();
    let status = if r.ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, Json(r)).into_response()
}

#[utoipa::path(
    get,
    path = "/metrics",
    tag = "operations",
    summary = "Prometheus metrics (text exposition format)",
    responses((status = 200, description = "Metrics", body = String, content_type = "text/plain; version=0.0.4",
        example = "lkalert_samples_processed_total 42\n"))
)]
pub async fn metrics(State(state): AppStateRef) -> Response {
    let mut response = state.metrics.render().into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4"),
    );
    response
}

#[utoipa::path(
    get,
    path = "/openapi.json",
    tag = "operations",
    summary = "This API's OpenAPI document",
    responses((status = 200, description = "OpenAPI 3.1 document", body = Object, content_type = "application/json"))
)]
pub async fn openapi_json() -> Response {
    let mut response = super::ApiDoc::json().into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    response
}

#[utoipa::path(
    get,
    path = "/v1/model",
    tag = "operations",
    summary = "What is loaded (backbone, dtype, adapter, guidance) and the limits it is served with",
    responses(
        (status = 200, description = "The loaded model", body = ModelReport),
        (status = 401, description = "Missing or unknown API key", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn model(State(state): AppStateRef) -> Json<ModelReport> {
    Json(ModelReport {
        model: state.model.clone(),
        limits: state.limits(),
    })
}

async fn not_found(Extension(id): Extension<RequestId>) -> Response {
    ApiError::NotFound.into_response_for(id.0)
}

async fn method_not_allowed(Extension(id): Extension<RequestId>) -> Response {
    ApiError::MethodNotAllowed.into_response_for(id.0)
}
