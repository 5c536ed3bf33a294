//! The load generator against the embedded default model pack served in-process: short
//! bounded runs whose counts must add up and agree with the server's own /metrics.

use std::path::Path;
use std::sync::Arc;

use lkalert::pipeline::ModelFactory;
use lkalert::server::config::ServerConfig;
use lkalert::server::RunningServer;
use serde_json::Value;

const DATA: &str = "../../shared/data/openlka-failure-sample";

/// One worker running batches of one, and room for two waiting requests, so a burst of a few
/// requests overflows the queue.
async fn start_server() -> RunningServer {
    start_with(|c| c).await
}

async fn start_with(adjust: impl FnOnce(ServerConfig) -> ServerConfig) -> RunningServer {
    let config = ServerConfig {
        bind: "127.0.0.1:0".parse().unwrap(),
        workers: 1,
        threads_per_worker: 2,
        max_batch_size: 1,
        queue_capacity: 2,
        queue_high_water: 2,
        max_batch_items: 2,
        // A real model: deadlines far above any machine's time for these few frames, so the
        // counts below never depend on how fast the machine is.
        default_deadline_ms: 600_000,
        max_deadline_ms: 600_000,
        // Refusals as such (the degraded answers standing in for them are counted too, and
        // checked by the server's own tests).
        degraded: lkalert::server::degraded::DegradedMode::Never,
        ..ServerConfig::default()
    };
    let config = adjust(config);
    let pack = lkalert::pack::default_pack().unwrap();
    let device = candle_core::Device::Cpu;
    let factory = ModelFactory::load(&pack, &device, config.threads_per_worker).unwrap();
    RunningServer::start(config, Arc::new(factory), pack.prompt)
        .await
        .unwrap()
}

/// Runs the binary; returns its exit code, stdout, and the rows of `loadtest.json`.
async fn loadtest(server: &RunningServer, out: &Path, args: &[&str]) -> (i32, String, Vec<Value>) {
    let output = tokio::process::Command::new(env!("CARGO_BIN_EXE_lkalert-loadtest"))
        .args(["--target", &format!("http://{}", server.addr)])
        .args(["--data", DATA, "--max-frames", "8", "--arrival", "fixed"])
        .args(["--check-metrics", "--out", out.to_str().unwrap()])
        // Wait for every answer however slow the machine: `unfinished` must be 0.
        .args(["--drain-s", "900", "--timeout-s", "900"])
        .args(args)
        .output()
        .await
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&output.stderr);
    let rows = std::fs::read_to_string(out.join("loadtest.json"))
        .map(|t| serde_json::from_str(&t).unwrap())
        .unwrap_or_else(|e| panic!("no loadtest.json ({e}): {stdout}\n{stderr}"));
    (output.status.code().unwrap_or(-1), stdout, rows)
}

fn n(row: &Value, key: &str) -> u64 {
    row[key]
        .as_u64()
        .unwrap_or_else(|| panic!("{key} in {row}"))
}

/// Every scheduled request was sent or counted as not sent; every sent one has one outcome.
fn assert_counts_add_up(row: &Value, batch: u64) {
    assert_eq!(
        n(row, "scheduled"),
        n(row, "sent") + n(row, "not_sent_client_saturated"),
        "{row}"
    );
    let samples: u64 = [
        "samples_200",
        "samples_200_degraded",
        "samples_409",
        "samples_503",
        "samples_504",
        "samples_4xx",
        "samples_other",
        "samples_transport_error",
    ]
    .iter()
    .map(|k| n(row, k))
    .sum();
    assert_eq!(
        samples,
        (n(row, "sent") - n(row, "unfinished")) * batch,
        "{row}"
    );
    assert_eq!(n(row, "unfinished"), 0, "{row}");
    assert_eq!(row["metrics_agree"], true, "{row}");
    let checks = row["checks"].as_array().unwrap();
    assert!(
        checks.iter().any(|c| c["what"] == "samples processed"),
        "{row}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bounded_runs_add_up_and_agree_with_the_server_metrics() {
    let server = start_server().await;
    let dir = std::env::temp_dir().join(format!("lkalert-loadtest-{}", std::process::id()));

    // Steady: 1 request/s for 2.5 s = 3 requests, within what one worker keeps up with.
    let (code, stdout, rows) = loadtest(
        &server,
        &dir.join("steady"),
        &["--rate", "1", "--duration", "2.5"],
    )
    .await;
    assert_eq!(code, 0, "{stdout}");
    let steady = &rows[0];
    assert_eq!(n(steady, "scheduled"), 3, "{steady}");
    assert_eq!(n(steady, "not_sent_client_saturated"), 0);
    assert_counts_add_up(steady, 1);
    assert!(n(steady, "samples_200") >= 1, "{steady}");
    assert!(steady["p50_ms"].as_f64().unwrap() > 0.0);
    assert!(stdout.contains("/metrics check"), "{stdout}");

    // Burst: 8 requests within 1 ms, far less than one answer of any machine; one runs, two
    // wait, the rest are refused with 503.
    let (code, stdout, rows) = loadtest(
        &server,
        &dir.join("burst"),
        &["--rate", "10000", "--requests", "8"],
    )
    .await;
    assert_eq!(code, 0, "{stdout}");
    let burst = &rows[0];
    assert_counts_add_up(burst, 1);
    assert!(n(burst, "samples_503") >= 4, "{burst}");
    assert!(n(burst, "samples_200") >= 1, "{burst}");
    let refused = burst["checks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["what"] == "refusals answered 503")
        .unwrap();
    assert_eq!(
        refused["server_delta"].as_f64().unwrap() as u64,
        n(burst, "samples_503")
    );

    // Client saturation: with one call allowed in flight, the other arrivals of a burst are
    // counted as not sent. A sweep of two rates writes the chart.
    let (code, stdout, rows) = loadtest(
        &server,
        &dir.join("sweep"),
        &[
            "--sweep",
            "5000,10000",
            "--requests",
            "3",
            "--max-in-flight",
            "1",
        ],
    )
    .await;
    assert_eq!(code, 0, "{stdout}");
    assert_eq!(rows.len(), 2);
    for row in &rows {
        assert_counts_add_up(row, 1);
        assert_eq!(n(row, "sent"), 1, "{row}");
        assert_eq!(n(row, "not_sent_client_saturated"), 2, "{row}");
    }
    let svg = std::fs::read_to_string(dir.join("sweep/latency_vs_load.svg")).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.contains("offered load"),
        "{svg}"
    );
    let csv = std::fs::read_to_string(dir.join("sweep/loadtest.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");

    // Batch mode: one call of two frames on /v1/predict/batch.
    let (code, stdout, rows) = loadtest(
        &server,
        &dir.join("batch"),
        &["--batch", "2", "--requests", "1"],
    )
    .await;
    assert_eq!(code, 0, "{stdout}");
    assert_counts_add_up(&rows[0], 2);
    assert_eq!(n(&rows[0], "samples_200"), 2, "{}", rows[0]);

    server.shutdown();
    server.wait().await.unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--vehicles`: every frame of every stream has one outcome, the model's and the degraded
/// answers, superseded and stale frames agree with the server's counters, and staleness is
/// reported.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vehicle_streams_add_up_and_agree_with_the_server_metrics() {
    let server = start_with(|c| ServerConfig {
        degraded: lkalert::server::degraded::DegradedMode::WhenNeeded,
        queue_capacity: 8,
        queue_high_water: 8,
        ..c
    })
    .await;
    let dir = std::env::temp_dir().join(format!("lkalert-streams-{}", std::process::id()));
    let output = tokio::process::Command::new(env!("CARGO_BIN_EXE_lkalert-loadtest"))
        .args(["--target", &format!("http://{}", server.addr)])
        .args(["--data", DATA, "--max-frames", "4"])
        .args(["--vehicles", "3", "--hz", "4", "--duration", "1.5"])
        .args(["--check-metrics", "--out", dir.to_str().unwrap()])
        .args(["--drain-s", "900", "--timeout-s", "900"])
        .output()
        .await
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    assert_eq!(output.status.code(), Some(0), "{stdout}");
    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("streams.json")).unwrap()).unwrap();
    let r = &json["report"];
    // 3 vehicles × 6 frames (1.5 s at 4 Hz).
    assert_eq!(n(r, "frames_scheduled"), 18, "{r}");
    assert_eq!(n(r, "frames_sent") + n(r, "not_sent_client_saturated"), 18);
    assert_eq!(n(r, "unfinished"), 0, "{r}");
    let outcomes: u64 = r["outcomes"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(outcomes, n(r, "frames_sent"), "{r}");
    assert!(r["staleness_p95_ms"].as_f64().unwrap() > 0.0, "{r}");
    assert_eq!(json["metrics_agree"], true, "{json}");
    assert!(stdout.contains("staleness"), "{stdout}");
    server.shutdown();
    server.wait().await.unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
