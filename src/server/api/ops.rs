//! Operations routes: health, readiness, metrics, the OpenAPI document, the loaded model, and
//! the problem answers for unknown routes and methods.

use std::sync::Arc;

use axum::extract::State;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};

use super::middleware::RequestId;
use super::problem::{ApiError, Problem};
use super::types::*;
use crate::server::AppState;

type AppStateRef = State<Arc<AppState>>;

#[utoipa::path(
    get,
    path = "/healthz",
    tag = "operations",
    summary = "The process is alive and at least one model worker can run work",
    responses(
        (status = 200, description = "Alive", body = Health),
        (status = 503, description = "No model worker is alive: the process cannot answer and should be restarted", body = Problem, content_type = "application/problem+json",
            example = json!({"type": "urn:lkalert:problem:no-workers", "title": "No model worker is alive", "status": 503, "detail": "no model worker is alive", "retry_after_s": 1})),
    )
)]
pub async fn healthz(State(state): AppStateRef) -> Response {
    if state.engine.workers_alive() == 0 {
        let retry_after_s = state.config.retry_after_s;
        return ApiError::NoWorkers { retry_after_s }.into_response();
    }
    Json(Health {
        status: "ok".into(),
    })
    .into_response()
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
        streams: state.stream_settings(),
        guidance_tier: state.guidance_tier.as_ref().map(|t| GuidanceTierReport {
            threads: t.threads(),
            queue_capacity: crate::server::guidance_tier::QUEUE_CAPACITY,
            expected_ms: t.expected_ms(),
        }),
    })
}

pub async fn not_found(Extension(id): Extension<RequestId>) -> Response {
    ApiError::NotFound.into_response_for(id.0)
}

pub async fn method_not_allowed(Extension(id): Extension<RequestId>) -> Response {
    ApiError::MethodNotAllowed.into_response_for(id.0)
}
