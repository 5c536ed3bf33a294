//! The real binary on the embedded default model pack, over HTTP: real OpenLKA frames with
//! their CSV snapshots run through LaneNet and the VLM; answers are checked against the
//! committed OpenAPI schema and against the same pipeline run in-process; SIGTERM under load
//! answers every accepted request and exits cleanly.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use base64::Engine;
use image::RgbImage;
use lkalert::model::{ItemOptions, PipelineFactory, PreparedItem};
use lkalert::pipeline::ModelFactory;
use serde_json::{json, Value};

mod server_support;
use server_support::{real_model_flags, samples, Sample, CLIP, REAL_MODEL_DEADLINE_MS};

/// `lkalert serve` on a free loopback port, with deadlines far above any machine's time;
/// killed when dropped.
struct Server {
    child: Child,
    base: String,
}

impl Server {
    fn start(extra: &[&str]) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_lkalert"))
            .args(["serve", "--bind", "127.0.0.1:0", "--log-json", "true"])
            .args(real_model_flags())
            .args(extra)
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the lkalert binary starts");
        // The server logs its bound address; read log lines until it does.
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Ok(v) = serde_json::from_str::<Value>(&line) {
                    if let Some(addr) = v["fields"]["addr"].as_str() {
                        let _ = tx.send(addr.to_string());
                    }
                }
            }
        });
        let addr = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the server logs its address");
        Server {
            child,
            base: format!("http://{addr}"),
        }
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn terminate(&self) {
        let status = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(status.success());
    }

    /// Waits for the process to exit; `None` if it is still running after `limit`.
    fn wait(&mut self, limit: Duration) -> Option<std::process::ExitStatus> {
        let started = Instant::now();
        while started.elapsed() < limit {
            if let Some(status) = self.child.try_wait().unwrap() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        None
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The shared request body, with a deadline far above any machine's time for the real pipeline.
async fn metrics_text(client: &reqwest::Client, server: &Server) -> String {
    let r = client.get(server.url("/metrics")).send().await.unwrap();
    r.text().await.unwrap()
}

/// A request for `s` from a vehicle of its own (frames of one vehicle would supersede each
/// other: `server_streams.rs` tests that).
fn json_body(s: &Sample) -> Value {
    static VEHICLES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = VEHICLES.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    let mut body = server_support::json_body(s, &format!("e2e-{n}"));
    body["deadline_ms"] = json!(REAL_MODEL_DEADLINE_MS);
    body
}

/// Checks `value` against schema `name` of the committed OpenAPI document: required fields
/// present, no undocumented fields, and the JSON types the schema names.
fn check_schema(value: &Value, name: &str) {
    let doc: Value =
        serde_json::from_str(&std::fs::read_to_string("openapi/openapi.json").unwrap()).unwrap();
    check_against(value, &doc["components"]["schemas"][name], &doc, name);
}

fn check_against(value: &Value, schema: &Value, doc: &Value, path: &str) {
    if let Some(r) = schema["$ref"].as_str() {
        let name = r.trim_start_matches("#/components/schemas/");
        return check_against(value, &doc["components"]["schemas"][name], doc, path);
    }
    if let Some(parts) = schema["allOf"].as_array() {
        // `#[serde(flatten)]`: one object with the fields of every part.
        let mut merged = json!({"type": "object", "properties": {}, "required": []});
        for part in parts {
            let part = resolve(part, doc);
            for (k, v) in part["properties"].as_object().into_iter().flatten() {
                merged["properties"][k] = v.clone();
            }
            for r in part["required"].as_array().into_iter().flatten() {
                merged["required"].as_array_mut().unwrap().push(r.clone());
            }
        }
        return check_against(value, &merged, doc, path);
    }
    for key in ["oneOf", "anyOf"] {
        if let Some(options) = schema[key].as_array() {
            if value.is_null() && options.iter().any(|o| o["type"] == "null") {
                return;
            }
            let option = options
                .iter()
                .find(|o| o["type"] != "null")
                .expect("a non-null option");
            return check_against(value, option, doc, path);
        }
    }
    let types: Vec<&str> = match &schema["type"] {
        Value::String(t) => vec![t.as_str()],
        Value::Array(ts) => ts.iter().filter_map(Value::as_str).collect(),
        _ => vec![],
    };
    if value.is_null() {
        assert!(types.contains(&"null"), "{path} is null but not nullable");
        return;
    }
    let actual = match value {
        Value::Bool(_) => "boolean",
        Value::Number(n) if n.is_u64() || n.is_i64() => "integer",
        Value::Number(_) => "number",
        Value::String(_) => "string",
        Value::Array(_) => "array",
        Value::Object(_) => "object",
        Value::Null => unreachable!(),
    };
    if !types.is_empty() {
        let ok = types.contains(&actual) || (actual == "integer" && types.contains(&"number"));
        assert!(ok, "{path}: {actual} where the schema says {types:?}");
    }
    if let Value::Object(fields) = value {
        let props = schema["properties"].as_object().expect("documented fields");
        for key in fields.keys() {
            assert!(props.contains_key(key), "{path}.{key} is not in the schema");
        }
        for required in schema["required"].as_array().into_iter().flatten() {
            let key = required.as_str().unwrap();
            assert!(fields.contains_key(key), "{path}.{key} is required");
        }
        for (key, v) in fields {
            check_against(v, &props[key], doc, &format!("{path}.{key}"));
        }
    }
}

fn resolve<'a>(schema: &'a Value, doc: &'a Value) -> &'a Value {
    match schema["$ref"].as_str() {
        Some(r) => resolve(
            &doc["components"]["schemas"][r.trim_start_matches("#/components/schemas/")],
            doc,
        ),
        None => schema,
    }
}

/// The same frames through the same pipeline, in-process: what the server must answer.
fn expected_in_process(samples: &[Sample]) -> Vec<(f32, String)> {
    let pack = lkalert::pack::default_pack().unwrap();
    let factory = ModelFactory::load(&pack, &candle_core::Device::Cpu, 1).unwrap();
    let mut pipeline = factory.build(0).unwrap();
    let max_new_tokens = factory.info().max_new_tokens_limit;
    samples
        .iter()
        .map(|s| {
            // Decoded as the server decodes it (libjpeg-turbo).
            let frame: RgbImage = lkalert::decode::decode_jpeg(&s.frame_jpeg, u64::MAX).unwrap();
            let item = PreparedItem {
                request_id: uuid::Uuid::new_v4(),
                frame: Arc::new(frame),
                can: s.can.clone(),
                prompt: pack.prompt.render(&s.can, true).unwrap(),
                options: ItemOptions {
                    guided: true,
                    return_guidance: false,
                    max_new_tokens,
                },
                vehicle_id: None,
            };
            let out = pipeline
                .run_batch(&[item], lkalert::model::Wanted::all())
                .pop()
                .unwrap()
                .unwrap();
            (out.probability, out.raw_text)
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn real_frames_through_the_embedded_default_pack() {
    let server = Server::start(&["--workers", "1", "--max-batch-size", "4"]);
    let client = reqwest::Client::new();
    let samples = samples(CLIP, 3);

    let model: Value = client
        .get(server.url("/v1/model"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(model["model"]["untrained"], true, "{model}");
    assert_eq!(model["model"]["guided"], true, "{model}");
    // Its LaneNet is random: the guidance tier stays off unless asked for (`auto`).
    assert!(model["model"]["guidance"]
        .as_str()
        .unwrap()
        .starts_with("random:"));
    assert!(model["guidance_tier"].is_null(), "{model}");
    assert!(model["model"]["backbone"]
        .as_str()
        .unwrap()
        .starts_with("Qwen2.5-VL"));

    // JSON, with the guidance images.
    let mut body = json_body(&samples[0]);
    body["options"] = json!({"return_guidance": true});
    let r = client
        .post(server.url("/v1/predict"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let first: Value = r.json().await.unwrap();
    check_schema(&first, "PredictResponse");
    assert_eq!(first["model"]["untrained"], true);
    let g = &first["guidance"];
    assert_eq!(
        (g["mask_width"].as_u64(), g["mask_height"].as_u64()),
        (Some(512), Some(256))
    );
    for key in ["binary_png", "instance_png"] {
        let png = base64::engine::general_purpose::STANDARD
            .decode(g[key].as_str().unwrap())
            .unwrap();
        let img = image::load_from_memory(&png).unwrap();
        // The dataset's figure form, which the fine-tuned models were trained to read.
        assert_eq!((img.width(), img.height()), (640, 480), "{key}");
    }
    let t = &first["timings_ms"];
    assert!(t["guidance"].as_f64().unwrap() > 0.0);
    assert!(t["total"].as_f64().unwrap() >= t["guidance"].as_f64().unwrap());

    // Multipart.
    let form = reqwest::multipart::Form::new()
        .part(
            "frame",
            reqwest::multipart::Part::bytes(samples[1].frame_jpeg.clone()).file_name("frame.jpg"),
        )
        .text("can", serde_json::to_string(&samples[1].can).unwrap())
        .text("deadline_ms", REAL_MODEL_DEADLINE_MS.to_string());
    let r = client
        .post(server.url("/predict"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let second: Value = r.json().await.unwrap();
    check_schema(&second, "PredictResponse");

    // A batch call.
    let items: Vec<Value> = samples.iter().map(json_body).collect();
    let r = client
        .post(server.url("/v1/predict/batch"))
        .json(&json!({ "items": items }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let batch: Value = r.json().await.unwrap();
    check_schema(&batch, "BatchResponse");
    let results = batch["results"].as_array().unwrap();
    assert_eq!(results.len(), 3);

    // Every answer is what the pipeline computes in-process for the same frame and snapshot.
    let expected = expected_in_process(&samples);
    let answers = [&first, &second];
    for (i, (p, text)) in expected.iter().enumerate() {
        let batched = &results[i]["prediction"];
        assert_eq!(results[i]["status"], 200);
        for got in answers.get(i).into_iter().copied().chain([batched]) {
            let prob = got["probability"].as_f64().unwrap() as f32;
            assert!((prob - p).abs() < 1e-4, "frame {i}: {prob} vs {p}");
            assert_eq!(got["raw_text"].as_str().unwrap(), text, "frame {i}");
            assert_eq!(got["alert"].as_bool().unwrap(), *p >= 0.5);
        }
    }

    // The server counted what was sent.
    let metrics = metrics_text(&client, &server).await;
    let processed = metrics
        .lines()
        .find_map(|l| l.strip_prefix("lkalert_samples_processed_total "))
        .expect("samples counter");
    assert_eq!(processed.trim(), "5", "{metrics}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_under_load_answers_every_accepted_request() {
    let mut server = Server::start(&[
        "--workers",
        "1",
        "--max-batch-size",
        "2",
        // Far above the time the five requests take on any machine: the drain must finish
        // them all, however slow.
        "--grace-period-s",
        "900",
    ]);
    let client = reqwest::Client::new();
    let sample = &samples(CLIP, 1)[0];
    let sent = 5;
    let mut handles = Vec::new();
    for _ in 0..sent {
        let (client, url, body) = (client.clone(), server.url("/v1/predict"), json_body(sample));
        handles.push(tokio::spawn(async move {
            let r = client.post(url).json(&body).send().await?;
            Ok::<u16, reqwest::Error>(r.status().as_u16())
        }));
    }
    // Wait until the server holds all of them (the scrape itself is one more in flight).
    let started = Instant::now();
    loop {
        let m = client.get(server.url("/metrics")).send().await.unwrap();
        let text = m.text().await.unwrap();
        let in_flight: f64 = text
            .lines()
            .find_map(|l| l.strip_prefix("lkalert_in_flight_requests "))
            .map_or(0.0, |v| v.trim().parse().unwrap());
        if in_flight as usize > sent {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(300),
            "requests never arrived"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    server.terminate();
    for h in handles {
        assert_eq!(
            h.await.unwrap().unwrap(),
            200,
            "an accepted request was dropped"
        );
    }
    let status = tokio::task::spawn_blocking(move || {
        // Every answer is in, so only the exit itself is waited for.
        let status = server.wait(Duration::from_secs(120));
        (status, server)
    })
    .await
    .unwrap();
    let exit = status.0.expect("the server exits after draining");
    assert!(exit.success(), "exit status {exit}");
}

/// A vehicle stream through the binary and the embedded default pack: each answer carries the
/// vehicle's smoothed probability, and a frame older than an answered one is refused 409.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_vehicle_stream_through_the_binary() {
    let server = Server::start(&["--workers", "1"]);
    let client = reqwest::Client::new();
    let samples = samples(CLIP, 2);
    let send = |sample: &Sample, timestamp: f64| {
        let mut body = server_support::json_body(sample, "stream-veh");
        body["deadline_ms"] = json!(REAL_MODEL_DEADLINE_MS);
        body["timestamp"] = json!(timestamp);
        client.post(server.url("/v1/predict")).json(&body).send()
    };
    let r = send(&samples[0], 10.0).await.unwrap();
    assert_eq!(r.status(), 200);
    let first: Value = r.json().await.unwrap();
    check_schema(&first, "PredictResponse");
    let p0 = first["probability"].as_f64().unwrap();
    assert_eq!(first["stream"]["frames_in_window"], 1);
    assert!((first["stream"]["smoothed_probability"].as_f64().unwrap() - p0).abs() < 1e-6);

    let r = send(&samples[1], 10.5).await.unwrap();
    assert_eq!(r.status(), 200);
    let second: Value = r.json().await.unwrap();
    let p1 = second["probability"].as_f64().unwrap();
    assert_eq!(second["stream"]["frames_in_window"], 2);
    let mean = second["stream"]["smoothed_probability"].as_f64().unwrap();
    assert!(
        (mean - (p0 + p1) / 2.0).abs() < 1e-6,
        "{mean} vs {p0}, {p1}"
    );

    let r = send(&samples[0], 10.2).await.unwrap();
    assert_eq!(r.status(), 409);
    let problem: Value = r.json().await.unwrap();
    assert_eq!(problem["type"], "urn:lkalert:problem:stale-frame");
    assert_eq!(problem["newer_timestamp"], 10.5);
    check_schema(&problem, "Problem");

    let metrics = metrics_text(&client, &server).await;
    for (series, want) in [
        ("lkalert_stream_frames_total{outcome=\"entered\"}", 2.0),
        ("lkalert_stream_frames_total{outcome=\"stale\"}", 1.0),
        ("lkalert_streams_active", 1.0),
    ] {
        assert_eq!(server_support::metric(&metrics, series), want, "{series}");
    }
}

/// A degraded answer through the binary: a request asking for it is answered by the CAN rule,
/// without the model.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_degraded_answer_through_the_binary() {
    let server = Server::start(&["--workers", "1"]);
    let client = reqwest::Client::new();
    let sample = &samples(CLIP, 1)[0];
    let mut body = json_body(sample);
    body["options"] = json!({"degraded": "always"});
    let r = client
        .post(server.url("/v1/predict"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let answer: Value = r.json().await.unwrap();
    check_schema(&answer, "PredictResponse");
    assert_eq!(answer["degraded"], true);
    assert_eq!(answer["degraded_reason"], "asked");
    assert_eq!(answer["answered_by"], "can_rule");
    let rule = lkalert::can::risk::assess(&sample.can);
    assert!((answer["probability"].as_f64().unwrap() as f32 - rule.probability).abs() < 1e-6);
    let metrics = metrics_text(&client, &server).await;
    assert_eq!(
        server_support::metric(&metrics, "lkalert_degraded_total{reason=\"asked\"}"),
        1.0
    );
    assert_eq!(
        server_support::metric(&metrics, "lkalert_samples_processed_total"),
        0.0
    );
}
