//! What a run printed and wrote: the terminal report, JSON/CSV rows, the latency-vs-load SVG.

use std::path::Path;

use anyhow::{Context, Result};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use serde::Serialize;

use crate::generator::{RunResult, StatusClass};
use crate::scrape::Check;

/// One rate's numbers, as written to JSON and CSV.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub offered_rps: f64,
    pub batch: usize,
    pub scheduled: usize,
    pub sent: usize,
    pub not_sent_client_saturated: usize,
    pub unfinished: usize,
    /// Samples (= requests unless `batch` > 1) by outcome.
    /// Answered by the model.
    pub samples_200: usize,
    /// Answered by the server's CAN rule (degraded).
    pub samples_200_degraded: usize,
    pub samples_409: usize,
    pub samples_503: usize,
    pub samples_504: usize,
    pub samples_4xx: usize,
    pub samples_other: usize,
    pub samples_transport_error: usize,
    /// Of the transport errors, calls that could not connect (never reached the server).
    pub calls_not_connected: usize,
    /// Model answers per second.
    pub achieved_sps: f64,
    /// Answers per second, the degraded ones included.
    pub answered_sps: f64,
    pub elapsed_s: f64,
    /// Latency of the model's 200 answers from the intended send time, ms.
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// Mean batch the server ran during the run (from its `/metrics`).
    pub server_mean_batch: Option<f64>,
    pub metrics_checked: bool,
    pub metrics_agree: Option<bool>,
    pub checks: Vec<Check>,
}

impl Row {
    pub fn new(
        r: &RunResult,
        batch: usize,
        checks: Option<Vec<Check>>,
        server_mean_batch: Option<f64>,
    ) -> Self {
        let ms = |q: f64| {
            if r.latency_ok_us.is_empty() {
                0.0
            } else {
                r.latency_ok_us.value_at_quantile(q) as f64 / 1000.0
            }
        };
        let s = |c| r.samples_by_class(c);
        Row {
            offered_rps: r.rate,
            batch,
            scheduled: r.scheduled,
            sent: r.sent,
            not_sent_client_saturated: r.not_sent,
            unfinished: r.unfinished,
            samples_200: s(StatusClass::Ok),
            samples_200_degraded: s(StatusClass::Degraded),
            samples_409: s(StatusClass::Superseded),
            samples_503: s(StatusClass::Unavailable),
            samples_504: s(StatusClass::Timeout),
            samples_4xx: s(StatusClass::Client4xx),
            samples_other: s(StatusClass::Other),
            samples_transport_error: s(StatusClass::Transport),
            calls_not_connected: r.not_connected,
            achieved_sps: r.achieved_sps(),
            answered_sps: r.answered_sps(),
            elapsed_s: r.elapsed_s,
            p50_ms: ms(0.5),
            p90_ms: ms(0.9),
            p99_ms: ms(0.99),
            max_ms: r.latency_ok_us.max() as f64 / 1000.0,
            server_mean_batch,
            metrics_checked: checks.is_some(),
            metrics_agree: checks.as_ref().map(|c| c.iter().all(|c| c.ok)),
            checks: checks.unwrap_or_default(),
        }
    }
}

pub fn print_run(r: &RunResult, row: &Row, route: &str) {
    println!(
        "rate {:.2}/s on {route}: {} scheduled over {:.1} s, {} sent, {} not sent (client saturated), {} unanswered at drain",
        r.rate, r.scheduled, r.schedule_s, r.sent, r.not_sent, r.unfinished
    );
    let calls: Vec<String> = StatusClass::ALL
        .iter()
        .map(|c| format!("{} {}", c.label(), r.count(*c)))
        .collect();
    println!("  calls:   {}", calls.join(", "));
    if r.count(StatusClass::Transport) > 0 {
        println!(
            "  of the transport errors, {} could not connect (never reached the server)",
            r.not_connected
        );
    }
    if row.batch > 1 {
        let samples: Vec<String> = StatusClass::ALL
            .iter()
            .map(|c| format!("{} {}", c.label(), r.samples_by_class(*c)))
            .collect();
        println!("  samples: {}", samples.join(", "));
    }
    let latency = if r.latency_ok_us.is_empty() {
        "no 200 answers".to_string()
    } else {
        format!(
            "latency of 200s from intended send: p50 {:.0} ms, p90 {:.0} ms, p99 {:.0} ms, max {:.0} ms",
            row.p50_ms, row.p90_ms, row.p99_ms, row.max_ms
        )
    };
    println!(
        "  achieved {:.3} model samples/s ({:.3} answers/s with degraded) over {:.1} s; {latency}",
        row.achieved_sps, row.answered_sps, row.elapsed_s
    );
    if !r.latency_all_us.is_empty() {
        println!(
            "  every answer (any status): p50 {:.0} ms, p99 {:.0} ms{}",
            r.latency_all_us.value_at_quantile(0.5) as f64 / 1000.0,
            r.latency_all_us.value_at_quantile(0.99) as f64 / 1000.0,
            row.server_mean_batch
                .map(|b| format!("; server mean batch {b:.2}"))
                .unwrap_or_default()
        );
    }
    if !r.latency_refused_us.is_empty() {
        let q = |q: f64| r.latency_refused_us.value_at_quantile(q) as f64 / 1000.0;
        println!(
            "  503 refusals: p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
            q(0.5),
            q(0.99),
            r.latency_refused_us.max() as f64 / 1000.0
        );
    }
    if row.metrics_checked {
        println!("  /metrics check (server delta vs client counts):");
        for c in &row.checks {
            let expected = if c.expected_min == c.expected_max {
                format!("{}", c.expected_min)
            } else {
                format!("{}..{}", c.expected_min, c.expected_max)
            };
            println!(
                "    {:<36} expected {:>9}  server {:>6}  {}",
                c.what,
                expected,
                c.server_delta,
                if c.ok { "ok" } else { "MISMATCH" }
            );
        }
    }
}

pub fn write_json(path: &Path, rows: &[Row]) -> Result<()> {
    let text = serde_json::to_string_pretty(rows).expect("rows serialise");
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

pub fn write_csv(path: &Path, rows: &[Row]) -> Result<()> {
    let mut text = String::from(
        "offered_rps,batch,scheduled,sent,not_sent,unfinished,s200,s200_degraded,s409,s503,s504,s4xx,other,transport,achieved_sps,p50_ms,p90_ms,p99_ms,max_ms,server_mean_batch,metrics_agree\n",
    );
    for r in rows {
        text.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{:.4},{:.1},{:.1},{:.1},{:.1},{},{}\n",
            r.offered_rps,
            r.batch,
            r.scheduled,
            r.sent,
            r.not_sent_client_saturated,
            r.unfinished,
            r.samples_200,
            r.samples_200_degraded,
            r.samples_409,
            r.samples_503,
            r.samples_504,
            r.samples_4xx,
            r.samples_other,
            r.samples_transport_error,
            r.achieved_sps,
            r.p50_ms,
            r.p90_ms,
            r.p99_ms,
            r.max_ms,
            r.server_mean_batch
                .map(|b| format!("{b:.2}"))
                .unwrap_or_default(),
            r.metrics_agree.map(|b| b.to_string()).unwrap_or_default()
        ));
    }
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Reads one latency percentile of a row.
type Percentile = fn(&Row) -> f64;

/// p50/p90/p99 latency (left axis) and achieved samples/s (dots, right scale) against the
/// offered rate, drawn by hand on the SVG backend (no font files needed).
pub fn write_svg(path: &Path, rows: &[Row]) -> Result<()> {
    const W: i32 = 720;
    const H: i32 = 440;
    const L: i32 = 80;
    const R: i32 = 80;
    const T: i32 = 50;
    const B: i32 = 60;
    let x_max = rows
        .iter()
        .map(|r| r.offered_rps)
        .fold(0.0, f64::max)
        .max(1e-6)
        * 1.05;
    let y_max = rows.iter().map(|r| r.p99_ms).fold(0.0, f64::max).max(1.0) * 1.1;
    let s_max = rows
        .iter()
        .map(|r| r.achieved_sps)
        .fold(0.0, f64::max)
        .max(1e-6)
        * 1.1;
    let px = |x: f64| L + ((W - L - R) as f64 * x / x_max) as i32;
    let py = |y: f64, max: f64| H - B - ((H - T - B) as f64 * y / max) as i32;
    let root = SVGBackend::new(path, (W as u32, H as u32)).into_drawing_area();
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        root.fill(&WHITE)?;
        let text = |size: u32, h: HPos| {
            TextStyle::from(("sans-serif", size).into_font()).pos(Pos::new(h, VPos::Center))
        };
        root.draw(&Text::new(
            "latency (from intended send) vs offered load",
            (W / 2, 20),
            text(16, HPos::Center),
        ))?;
        let axes = vec![(L, T), (L, H - B), (W - R, H - B), (W - R, T)];
        root.draw(&PathElement::new(axes, BLACK))?;
        for i in 0..=5 {
            let f = i as f64 / 5.0;
            let (x, y) = (px(x_max * f), py(y_max * f, y_max));
            root.draw(&Text::new(
                format!("{:.2}", x_max * f),
                (x, H - B + 15),
                text(11, HPos::Center),
            ))?;
            root.draw(&Text::new(
                format!("{:.0}", y_max * f),
                (L - 8, y),
                text(11, HPos::Right),
            ))?;
            root.draw(&Text::new(
                format!("{:.2}", s_max * f),
                (W - R + 8, y),
                text(11, HPos::Left),
            ))?;
        }
        root.draw(&Text::new(
            "offered load, requests/s",
            (W / 2, H - 20),
            text(13, HPos::Center),
        ))?;
        root.draw(&Text::new(
            "latency, ms",
            (15, T - 20),
            text(13, HPos::Left),
        ))?;
        root.draw(&Text::new(
            "achieved samples/s (dots)",
            (W - 15, T - 20),
            text(13, HPos::Right),
        ))?;
        let lines: [(&str, Percentile, RGBColor); 3] = [
            ("p50", |r| r.p50_ms, BLUE),
            ("p90", |r| r.p90_ms, GREEN),
            ("p99", |r| r.p99_ms, RED),
        ];
        for (k, (name, value, colour)) in lines.iter().enumerate() {
            // A rate with no 200 answer has no latency to draw (its SPS dot sits at 0).
            let points: Vec<(i32, i32)> = rows
                .iter()
                .filter(|r| r.samples_200 > 0)
                .map(|r| (px(r.offered_rps), py(value(r), y_max)))
                .collect();
            root.draw(&PathElement::new(points.clone(), colour.stroke_width(2)))?;
            for p in points {
                root.draw(&Circle::new(p, 3, colour.filled()))?;
            }
            let ly = T + 15 + 18 * k as i32;
            root.draw(&PathElement::new(
                vec![(L + 15, ly), (L + 40, ly)],
                colour.stroke_width(2),
            ))?;
            root.draw(&Text::new(*name, (L + 46, ly), text(12, HPos::Left)))?;
        }
        for r in rows {
            root.draw(&Circle::new(
                (px(r.offered_rps), py(r.achieved_sps, s_max)),
                4,
                BLACK.filled(),
            ))?;
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))
}
