//! The degraded answer: a rule on the CAN/openpilot signals alone, for when the model's answer
//! cannot be had in time (or at all). It is what a driver-assist engineer would check first;
//! it is not the trained model, and every answer made with it says so.
//!
//! Four risks, each 0 to 1, rising linearly between the two bounds given:
//!
//! | risk | signal | 0 at | 1 at |
//! |---|---|---|---|
//! | lane-line confidence | min(`op_lane_left_prob`, `op_lane_right_prob`) | 0.6 | 0.2 |
//! | curve | lateral acceleration `vEgo`² · \|`op_curvature_desired`\|, m/s² | 1.5 | 3.0 |
//! | off-centre | \|`LKA_error`\|, m (when sent) | 0.3 | 0.8 |
//! | steering saturation | \|`latOutput`\| (when sent) | 0.7 | 1.0 |
//!
//! The probability is the largest risk (any one of them can make lane keeping fail). The
//! explanation names every risk at or above one half, largest first, with the numbers that
//! raised it; lateral acceleration is bounded near 3 m/s² for lane keeping systems (ISO
//! 11270), and openpilot plans with lane lines it is less than about half sure of only weakly.

use super::CanSnapshot;

/// One risk the rule found, with the numbers behind it.
#[derive(Debug, Clone, PartialEq)]
pub struct Risk {
    /// 0 to 1.
    pub level: f32,
    pub reason: String,
}

/// What a rule makes of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Assessment {
    /// The largest risk, 0 to 1.
    pub probability: f32,
    /// The risks at or above one half, largest first.
    pub risks: Vec<Risk>,
    /// The rule that made it, as the explanation names it.
    pub by: &'static str,
}

impl Assessment {
    /// Keeps the largest risk as the probability, then the risks at or above one half, largest
    /// first.
    pub fn from_risks(mut risks: Vec<Risk>, by: &'static str) -> Self {
        let probability = risks.iter().map(|r| r.level).fold(0.0, f32::max);
        risks.retain(|r| r.level >= 0.5);
        risks.sort_by(|a, b| b.level.total_cmp(&a.level));
        Assessment {
            probability,
            risks,
            by,
        }
    }

    /// The risks as one sentence, `None` when there is none.
    pub fn explanation(&self) -> Option<String> {
        (!self.risks.is_empty()).then(|| {
            let parts: Vec<&str> = self.risks.iter().map(|r| r.reason.as_str()).collect();
            format!(
                "{} ({}; the model did not answer).",
                parts.join("; "),
                self.by
            )
        })
    }
}

/// How the CAN rule names itself in its explanations.
pub const CAN_RULE: &str = "CAN rule";

/// 0 at `zero`, 1 at `one`, linear between (either direction), clamped.
pub fn ramp(value: f64, zero: f64, one: f64) -> f32 {
    ((value - zero) / (one - zero)).clamp(0.0, 1.0) as f32
}

pub fn assess(can: &CanSnapshot) -> Assessment {
    Assessment::from_risks(risks(can), CAN_RULE)
}

/// Every risk of the table above, whatever its level.
pub fn risks(can: &CanSnapshot) -> Vec<Risk> {
    let mut risks = Vec::new();
    let lane = can.op_lane_left_prob.min(can.op_lane_right_prob);
    risks.push(Risk {
        level: ramp(lane, 0.6, 0.2),
        reason: format!(
            "Low lane-line confidence - openpilot sees the left line at {:.2} and the right at {:.2}",
            can.op_lane_left_prob, can.op_lane_right_prob
        ),
    });
    let speed = can.vEgo.max(0.0);
    let lateral = speed * speed * can.op_curvature_desired.abs();
    risks.push(Risk {
        level: ramp(lateral, 1.5, 3.0),
        reason: format!(
            "Sharp curve - {lateral:.1} m/s² lateral acceleration (curvature {:.4} 1/m at {speed:.1} m/s)",
            can.op_curvature_desired
        ),
    });
    if let Some(offset) = can.LKA_error {
        risks.push(Risk {
            level: ramp(offset.abs(), 0.3, 0.8),
            reason: format!("Off-centre - {:.2} m from the lane centre", offset.abs()),
        });
    }
    if let Some(output) = can.latOutput {
        risks.push(Risk {
            level: ramp(output.abs(), 0.7, 1.0),
            reason: format!("Steering near saturation - lateral output {output:.2}"),
        });
    }
    risks
}

/// A snapshot no rule finds a risk in (for tests of the rules).
#[cfg(test)]
pub(crate) fn calm_snapshot() -> CanSnapshot {
    CanSnapshot {
        vEgo: 20.0,
        op_lane_left_prob: 0.95,
        op_lane_right_prob: 0.9,
        op_curvature_desired: 0.0005,
        LKA_error: Some(0.05),
        latOutput: Some(0.1),
        ..CanSnapshot::example()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn calm() -> CanSnapshot {
        calm_snapshot()
    }

    #[test]
    fn a_calm_snapshot_has_no_risk() {
        let a = assess(&calm());
        assert_eq!(a.probability, 0.0);
        assert!(a.risks.is_empty());
        assert_eq!(a.explanation(), None);
    }

    #[test]
    fn each_signal_raises_its_own_risk_and_names_its_numbers() {
        let cases: [(CanSnapshot, &str, f32); 4] = [
            (
                CanSnapshot {
                    op_lane_right_prob: 0.3,
                    ..calm()
                },
                "right at 0.30",
                0.75,
            ),
            (
                // 20² · 0.006 = 2.4 m/s².
                CanSnapshot {
                    op_curvature_desired: -0.006,
                    ..calm()
                },
                "2.4 m/s²",
                0.6,
            ),
            (
                CanSnapshot {
                    LKA_error: Some(-0.7),
                    ..calm()
                },
                "0.70 m from the lane centre",
                0.8,
            ),
            (
                CanSnapshot {
                    latOutput: Some(1.0),
                    ..calm()
                },
                "lateral output 1.00",
                1.0,
            ),
        ];
        for (can, words, level) in cases {
            let a = assess(&can);
            assert!((a.probability - level).abs() < 1e-5, "{a:?}");
            assert_eq!(a.risks.len(), 1, "{a:?}");
            let text = a.explanation().unwrap();
            assert!(text.contains(words), "{text}");
            assert!(text.contains("CAN rule"), "{text}");
        }
    }

    #[test]
    fn the_largest_risk_is_the_probability_and_comes_first() {
        let can = CanSnapshot {
            op_lane_left_prob: 0.1,
            latOutput: Some(0.88),
            ..calm()
        };
        let a = assess(&can);
        assert_eq!(a.probability, 1.0);
        assert_eq!(a.risks.len(), 2);
        assert!(a.risks[0].reason.starts_with("Low lane-line"));
        assert!(a.risks[1].reason.starts_with("Steering"));
        // Without the optional signals only the required ones count.
        let bare = CanSnapshot {
            LKA_error: None,
            latOutput: None,
            ..calm()
        };
        assert_eq!(assess(&bare).probability, 0.0);
    }
}
