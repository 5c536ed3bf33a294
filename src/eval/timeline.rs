//! The alert timeline of a clip as SVG (`lkalert replay --svg`, and per clip in `lkalert eval
//! --out`): each frame's probability, the smoothed probability, the on/off thresholds of the
//! alert, the labelled failure frames, and where the first alerts came.

use std::fmt::Write as _;

use serde::Serialize;

use crate::can::FRAME_PERIOD_S;

/// When a clip's first alerts came against its first labelled failure frame (`lkalert replay`,
/// and per clip in `lkalert eval`). Raw: the frames' own alerts; smoothed: the alert state of
/// the clip as one vehicle's stream (the server's, or in eval the same smoothing replayed: the
/// pack's settings, else a 1.5 s window and an off threshold 0.1 below on). Lead = failure −
/// alert: positive when the alert came that long before the failure (the paper's 1–3 s
/// horizon), negative after. `None` without a failure frame or without an alert.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct LeadTime {
    pub first_failure_t_s: Option<f64>,
    pub first_alert_t_s: Option<f64>,
    pub first_smoothed_alert_t_s: Option<f64>,
    pub lead_time_s: Option<f64>,
    pub smoothed_lead_time_s: Option<f64>,
}

impl LeadTime {
    /// From a timeline's frames, in any order.
    pub fn of(frames: &[TimelineFrame]) -> Self {
        let first = |keep: &dyn Fn(&TimelineFrame) -> bool| {
            frames
                .iter()
                .filter(|f| keep(f))
                .map(|f| f.t_s)
                .reduce(f64::min)
        };
        let first_failure = first(&|f| f.failure);
        let first_alert = first(&|f| f.alert == Some(true));
        let first_smoothed = first(&|f| f.stream_alert == Some(true));
        let lead = |alert: Option<f64>| Some(first_failure? - alert?);
        LeadTime {
            first_failure_t_s: first_failure,
            first_alert_t_s: first_alert,
            first_smoothed_alert_t_s: first_smoothed,
            lead_time_s: lead(first_alert),
            smoothed_lead_time_s: lead(first_smoothed),
        }
    }
}

/// One frame on the timeline.
#[derive(Debug, Clone, PartialEq)]
pub struct TimelineFrame {
    /// On the clip's (or the replay's) clock, s.
    pub t_s: f64,
    /// `None`: not answered (superseded, refused, failed).
    pub probability: Option<f64>,
    pub smoothed_probability: Option<f64>,
    pub alert: Option<bool>,
    pub stream_alert: Option<bool>,
    /// Answered by the CAN rule instead of the model.
    pub degraded: bool,
    /// A labelled failure frame.
    pub failure: bool,
}

const WIDTH: f64 = 900.0;
const HEIGHT: f64 = 380.0;
const LEFT: f64 = 60.0;
const RIGHT: f64 = 20.0;
const TOP: f64 = 40.0;
const BOTTOM: f64 = 70.0;

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The whole picture for `frames` (in any order).
pub fn svg(frames: &[TimelineFrame], on: f64, off: f64, title: &str) -> String {
    let end = frames
        .iter()
        .map(|f| f.t_s)
        .fold(0.0, f64::max)
        .max(FRAME_PERIOD_S)
        + FRAME_PERIOD_S;
    let plot_w = WIDTH - LEFT - RIGHT;
    let plot_h = HEIGHT - TOP - BOTTOM;
    let x = |t: f64| LEFT + t / end * plot_w;
    let y = |p: f64| TOP + (1.0 - p.clamp(0.0, 1.0)) * plot_h;
    let mut sorted: Vec<&TimelineFrame> = frames.iter().collect();
    sorted.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));

    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" viewBox="0 0 {WIDTH} {HEIGHT}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{LEFT}" y="20" font-size="14">{}</text>"#,
        escape(title)
    );
    // Labelled failure frames: one band per frame period.
    for f in sorted.iter().filter(|f| f.failure) {
        let _ = writeln!(
            s,
            r##"<rect x="{:.1}" y="{TOP}" width="{:.1}" height="{plot_h}" fill="#d62728" fill-opacity="0.15"/>"##,
            x(f.t_s - FRAME_PERIOD_S / 2.0).max(LEFT),
            plot_w * FRAME_PERIOD_S / end
        );
    }
    // Axes and ticks.
    let _ = writeln!(
        s,
        r#"<rect x="{LEFT}" y="{TOP}" width="{plot_w}" height="{plot_h}" fill="none" stroke="black"/>"#
    );
    for p in [0.0, 0.25, 0.5, 0.75, 1.0] {
        let _ = writeln!(
            s,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="end">{p:.2}</text>"#,
            LEFT - 6.0,
            y(p) + 4.0
        );
    }
    let step = if end > 30.0 { 5.0 } else { 1.0 };
    let mut t = 0.0;
    while t <= end {
        let _ = writeln!(
            s,
            r#"<line x1="{0:.1}" x2="{0:.1}" y1="{1:.1}" y2="{2:.1}" stroke="black"/><text x="{0:.1}" y="{3:.1}" text-anchor="middle">{t:.0}</text>"#,
            x(t),
            TOP + plot_h,
            TOP + plot_h + 5.0,
            TOP + plot_h + 18.0
        );
        t += step;
    }
    let _ = writeln!(
        s,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">clip time, s</text>"#,
        LEFT + plot_w / 2.0,
        TOP + plot_h + 34.0
    );
    // Thresholds.
    for (p, colour, label) in [(on, "#ff7f0e", "alert on"), (off, "#7f7f7f", "alert off")] {
        let _ = writeln!(
            s,
            r#"<line x1="{LEFT}" x2="{0:.1}" y1="{1:.1}" y2="{1:.1}" stroke="{colour}" stroke-dasharray="6 4"/><text x="{2:.1}" y="{3:.1}" fill="{colour}" text-anchor="end">{label} {p:.2}</text>"#,
            LEFT + plot_w,
            y(p),
            LEFT + plot_w - 4.0,
            y(p) - 4.0
        );
    }
    // The two curves, through the answered frames only.
    let curve = |value: &dyn Fn(&TimelineFrame) -> Option<f64>| -> String {
        sorted
            .iter()
            .filter_map(|f| value(f).map(|v| format!("{:.1},{:.1}", x(f.t_s), y(v))))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let _ = writeln!(
        s,
        r##"<polyline points="{}" fill="none" stroke="#1f77b4" stroke-width="1.5"/>"##,
        curve(&|f| f.probability)
    );
    let _ = writeln!(
        s,
        r##"<polyline points="{}" fill="none" stroke="#2ca02c" stroke-width="2.5"/>"##,
        curve(&|f| f.smoothed_probability)
    );
    for f in &sorted {
        match f.probability {
            // Hollow dots: the CAN rule answered (degraded).
            Some(p) => {
                let fill = if f.degraded { "white" } else { "#1f77b4" };
                let _ = writeln!(
                    s,
                    r##"<circle cx="{:.1}" cy="{:.1}" r="3" fill="{fill}" stroke="#1f77b4"/>"##,
                    x(f.t_s),
                    y(p)
                );
            }
            // Not answered (superseded, refused, late): a grey mark on the axis.
            None => {
                let _ = writeln!(
                    s,
                    r##"<text x="{:.1}" y="{:.1}" fill="#7f7f7f" text-anchor="middle">×</text>"##,
                    x(f.t_s),
                    TOP + plot_h - 3.0
                );
            }
        }
    }
    // First alerts.
    let first =
        |keep: &dyn Fn(&TimelineFrame) -> bool| sorted.iter().find(|f| keep(f)).map(|f| f.t_s);
    for (t, colour, label) in [
        (first(&|f| f.alert == Some(true)), "#1f77b4", "first alert"),
        (
            first(&|f| f.stream_alert == Some(true)),
            "#2ca02c",
            "first smoothed alert",
        ),
    ] {
        if let Some(t) = t {
            let _ = writeln!(
                s,
                r#"<line x1="{0:.1}" x2="{0:.1}" y1="{TOP}" y2="{1:.1}" stroke="{colour}" stroke-dasharray="2 3"/><text x="{2:.1}" y="{3:.1}" fill="{colour}">{label} {t:.1} s</text>"#,
                x(t),
                TOP + plot_h,
                x(t) + 3.0,
                if label == "first alert" {
                    TOP + 14.0
                } else {
                    TOP + 28.0
                }
            );
        }
    }
    // Legend.
    let legend_y = HEIGHT - 12.0;
    let _ = writeln!(
        s,
        r##"<line x1="{LEFT}" x2="{0}" y1="{1}" y2="{1}" stroke="#1f77b4" stroke-width="1.5"/><text x="{2}" y="{3}">frame probability (hollow: CAN rule)</text>"##,
        LEFT + 20.0,
        legend_y - 4.0,
        LEFT + 25.0,
        legend_y
    );
    let _ = writeln!(
        s,
        r##"<line x1="{0}" x2="{1}" y1="{2}" y2="{2}" stroke="#2ca02c" stroke-width="2.5"/><text x="{3}" y="{4}">smoothed probability</text>"##,
        LEFT + 280.0,
        LEFT + 300.0,
        legend_y - 4.0,
        LEFT + 305.0,
        legend_y
    );
    let _ = writeln!(
        s,
        r##"<rect x="{0}" y="{1}" width="14" height="10" fill="#d62728" fill-opacity="0.3"/><text x="{2}" y="{3}">labelled failure frame</text>"##,
        LEFT + 460.0,
        legend_y - 9.0,
        LEFT + 480.0,
        legend_y
    );
    s.push_str("</svg>\n");
    s
}
