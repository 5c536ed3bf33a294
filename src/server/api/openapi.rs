//! The OpenAPI document, generated from the handlers and types. The committed copy in
//! `openapi/openapi.json` is checked against it by `tests/server_openapi.rs`; regenerate it
//! with `LKALERT_UPDATE_OPENAPI=1 cargo test --test server_openapi`.

use utoipa::openapi::security::{Http, HttpAuthScheme, SecurityScheme};
use utoipa::{Modify, OpenApi};

use super::problem::Problem;
use super::types::*;
use super::{batch, ops, predict};
use crate::can::CanSnapshot;
use crate::model::{GuidanceSummary, ModelInfo};

#[derive(OpenApi)]
#[openapi(
    info(
        title = "lkalert",
        description = "Warns 1–3 s ahead that Lane Keeping Assist is about to fail, and says why, from one dash-cam frame and the vehicle's CAN/openpilot signals. Every error is an RFC 9457 problem document (application/problem+json)."
    ),
    paths(
        predict::predict,
        predict::predict_alias,
        batch::predict_batch,
        ops::model,
        ops::healthz,
        ops::readyz,
        ops::metrics,
        ops::openapi_json,
    ),
    components(schemas(
        PredictRequest,
        PredictMultipart,
        PredictOptions,
        CanSnapshot,
        BatchRequest,
        BatchMultipart,
        PredictResponse,
        BatchResponse,
        BatchItemResult,
        GuidanceReport,
        GuidanceSummary,
        ModelRef,
        TimingsMs,
        ModelReport,
        ModelInfo,
        Limits,
        Health,
        Readiness,
        Problem,
    )),
    modifiers(&BearerKeys),
    tags(
        (name = "predict", description = "LKA failure alerts"),
        (name = "operations", description = "Health, readiness, metrics, model and API description"),
    )
)]
pub struct ApiDoc;

struct BearerKeys;

impl Modify for BearerKeys {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(Http::new(HttpAuthScheme::Bearer)),
        );
    }
}

impl ApiDoc {
    /// The document as pretty JSON with a trailing newline, exactly as committed.
    pub fn json() -> String {
        let mut doc =
            serde_json::to_value(ApiDoc::openapi()).expect("the OpenAPI document serialises");
        exact_encodings(&mut doc);
        let mut text = serde_json::to_string_pretty(&doc).expect("a JSON value serialises");
        text.push('\n');
        text
    }
}

/// What the derive cannot say, so that a client generated from the document sends what the
/// service accepts: the JSON `frame` is non-empty base64 of a JPEG or PNG (`contentEncoding`),
/// the forms' `can` and `options` parts are JSON text (multipart `encoding`), and a form has
/// no parts but its own (the service answers an unknown part 422).
fn exact_encodings(doc: &mut serde_json::Value) {
    use serde_json::json;
    if let Some(frame) = doc.pointer_mut("/components/schemas/PredictRequest/properties/frame") {
        frame["contentEncoding"] = json!("base64");
        frame["contentMediaType"] = json!("image/jpeg");
        frame["minLength"] = json!(1);
    }
    if let Some(form) = doc.pointer_mut("/components/schemas/PredictMultipart") {
        form["additionalProperties"] = json!(false);
        form["properties"]["frame"]["minLength"] = json!(1);
    }
    if let Some(form) = doc.pointer_mut("/components/schemas/BatchMultipart") {
        form["patternProperties"] = json!({
            r"^items\[[0-9]+\]\.(frame|can|vehicle_id|timestamp|deadline_ms|options)$": {}
        });
        form["additionalProperties"] = json!(false);
        form["properties"]["items[0].frame"]["minLength"] = json!(1);
    }
    let batch = "/paths/~1v1~1predict~1batch/post/requestBody/content/multipart~1form-data";
    if let Some(form) = doc.pointer_mut(batch) {
        form["encoding"] = json!({
            "items[0].frame": {"contentType": "image/jpeg, image/png"},
            "items[0].can": {"contentType": "application/json"},
            "items[1].frame": {"contentType": "image/jpeg, image/png"},
            "items[1].can": {"contentType": "application/json"},
        });
    }
    for route in ["/v1/predict", "/predict"] {
        let pointer = format!(
            "/paths/{}/post/requestBody/content/multipart~1form-data",
            route.replace('/', "~1")
        );
        if let Some(form) = doc.pointer_mut(&pointer) {
            form["encoding"] = json!({
                "frame": {"contentType": "image/jpeg, image/png"},
                "can": {"contentType": "application/json"},
                "options": {"contentType": "application/json"},
            });
        }
    }
}
