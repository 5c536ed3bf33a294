//! The committed `openapi/openapi.json` is what the code generates. To rewrite it after an API
//! change: `LKALERT_UPDATE_OPENAPI=1 cargo test --test server_openapi`.

use lkalert::server::api::ApiDoc;
use serde_json::Value;

const COMMITTED: &str = "openapi/openapi.json";

#[test]
fn committed_openapi_matches_the_code() {
    let generated = ApiDoc::json();
    if std::env::var_os("LKALERT_UPDATE_OPENAPI").is_some() {
        std::fs::create_dir_all("openapi").unwrap();
        std::fs::write(COMMITTED, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(COMMITTED)
        .expect("openapi/openapi.json is committed; generate it with LKALERT_UPDATE_OPENAPI=1");
    assert!(
        committed == generated,
        "openapi/openapi.json differs from the generated document; \
         rerun with LKALERT_UPDATE_OPENAPI=1 and commit the result"
    );
}

#[test]
fn every_operation_documents_its_answers_and_errors() {
    let doc: Value = serde_json::from_str(&ApiDoc::json()).unwrap();
    let paths = doc["paths"].as_object().unwrap();
    for route in [
        "/v1/predict",
        "/predict",
        "/v1/predict/batch",
        "/v1/model",
        "/healthz",
        "/readyz",
        "/metrics",
        "/openapi.json",
    ] {
        let ops = paths
            .get(route)
            .unwrap_or_else(|| panic!("{route} is documented"));
        for (method, op) in ops.as_object().unwrap() {
            let responses = op["responses"].as_object().unwrap();
            assert!(responses.contains_key("200"), "{method} {route}: 200");
            for (status, response) in responses {
                assert!(
                    response["content"].is_object(),
                    "{method} {route} {status}: content"
                );
                if status.starts_with('4') || (status.starts_with('5') && route != "/readyz") {
                    assert!(
                        response["content"]["application/problem+json"].is_object(),
                        "{method} {route} {status} is a problem document"
                    );
                }
            }
        }
    }
    let predict = &paths["/v1/predict"]["post"];
    for status in ["400", "401", "413", "415", "422", "500", "503", "504"] {
        let r = &predict["responses"][status];
        assert!(
            r["content"]["application/problem+json"]["example"].is_object(),
            "example for {status}"
        );
    }
    assert!(predict["responses"]["503"]["headers"]["Retry-After"].is_object());
    let body = &predict["requestBody"]["content"];
    assert!(body["application/json"].is_object() && body["multipart/form-data"].is_object());
    let schemas = doc["components"]["schemas"].as_object().unwrap();
    for schema in [
        "PredictRequest",
        "PredictResponse",
        "Problem",
        "CanSnapshot",
    ] {
        assert!(
            schemas[schema]["example"].is_object(),
            "{schema} has an example"
        );
    }
    assert!(doc["components"]["securitySchemes"]["bearer"].is_object());
}
