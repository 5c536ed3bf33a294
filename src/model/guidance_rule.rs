//! The guidance rule: the answer when the VLM cannot be had by the deadline but LaneNet can
//! (the service's guidance tier, `answered_by: "guidance_rule"`). It reads the lane masks'
//! numbers ([`GuidanceSummary`]) beside the CAN signals: every risk of the CAN rule
//! ([`crate::can::risk`]), plus three the masks show, each 0 to 1:
//!
//! | risk | from the masks | 0 at | 1 at |
//! |---|---|---|---|
//! | lane line missing | no lane on a side of the near half (`nearest_*_offset` absent) | — | 0.75 for one side, 1 for both |
//! | faint line | lane pixels' share of that half (`coverage_*`), where a lane was found | 0.02 | 0.005 |
//! | close to a line | the nearest lane's distance from the centre column (`nearest_*_offset`), fraction of the width | 0.10 | 0.03 |
//!
//! As in the CAN rule, the probability is the largest risk, and the explanation names every
//! risk at or above one half, largest first, with the numbers that raised it. A mask that was
//! not clustered (`clustered: false`: far more lane pixels than any lane image has) says
//! nothing reliable about lanes, so then only the CAN risks count.
//!
//! Why these signals: the LKAlert paper's failure reasons are mostly about the lane lines
//! (faded or missing markings, lines the system loses in curves, drifting towards a line),
//! which the masks show and the CAN signals only hint at through openpilot's own lane-line
//! confidence. The bounds were chosen before the rule was first scored, from what the public
//! LaneNet's masks of the OpenLKA sample show (`lkalert lanenet rules --frames-out`): where its
//! post-process finds a lane on a side, that lane covers 4–8 % of its half of the 512x256 mask
//! (10th to 90th percentile) and sits 0.24–0.48 of the width from the centre, so a found line
//! covering under 2 % is thin, and one within a tenth of the width of the centre is under the
//! vehicle. On about half of those frames the post-process (DBSCAN, `min_samples` 1000) finds
//! no lane at all; the explanation then gives the share of the mask LaneNet marked, so a
//! reader can tell an empty mask from scattered marks.

use crate::can::risk::{self, ramp, Assessment, Risk};
use crate::can::CanSnapshot;

use super::GuidanceSummary;

/// How the guidance rule names itself in its explanations.
pub const GUIDANCE_RULE: &str = "guidance rule: LaneNet masks and CAN signals";

/// Coverage of a half at which a found line counts as faint (risk 0), and as all but gone (1).
const FAINT_AT: (f64, f64) = (0.02, 0.005);
/// Distance of the nearest lane from the centre column, fraction of the width: risk 0, risk 1.
const CLOSE_AT: (f64, f64) = (0.10, 0.03);

/// One side of the vehicle, as the masks see it.
struct Side {
    name: &'static str,
    coverage: f32,
    offset: Option<f32>,
}

/// The guidance rule on a frame's masks and its CAN snapshot.
pub fn assess(summary: &GuidanceSummary, can: &CanSnapshot) -> Assessment {
    let mut risks = risk::risks(can);
    if summary.clustered {
        risks.extend(mask_risks(summary));
    }
    Assessment::from_risks(risks, GUIDANCE_RULE)
}

/// The risks the masks show (for a clustered mask).
fn mask_risks(s: &GuidanceSummary) -> Vec<Risk> {
    let sides = [
        Side {
            name: "left",
            coverage: s.coverage_left,
            offset: s.nearest_left_offset,
        },
        Side {
            name: "right",
            coverage: s.coverage_right,
            offset: s.nearest_right_offset,
        },
    ];
    let mut risks = Vec::new();
    let missing: Vec<&Side> = sides.iter().filter(|side| side.offset.is_none()).collect();
    match missing.as_slice() {
        [] => {}
        [side] => risks.push(Risk {
            level: 0.75,
            reason: format!(
                "Missing lane line - LaneNet finds no {} line near the vehicle ({} lane{} found)",
                side.name,
                s.lane_count,
                if s.lane_count == 1 { "" } else { "s" }
            ),
        }),
        _ => risks.push(Risk {
            level: 1.0,
            reason: format!(
                "No lane lines - LaneNet finds none near the vehicle ({:.1} % of the frame marked)",
                100.0 * s.lane_pixel_fraction
            ),
        }),
    }
    for side in &sides {
        let Some(offset) = side.offset else { continue };
        risks.push(Risk {
            level: ramp(f64::from(side.coverage), FAINT_AT.0, FAINT_AT.1),
            reason: format!(
                "Faint lane line - the {} line covers {:.2} % of its half of the mask",
                side.name,
                100.0 * side.coverage
            ),
        });
        risks.push(Risk {
            level: ramp(f64::from(offset), CLOSE_AT.0, CLOSE_AT.1),
            reason: format!(
                "Close to the {} line - {:.2} of the frame width from the centre",
                side.name, offset
            ),
        });
    }
    risks
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two clear lines well apart, and a calm snapshot: no risk.
    fn clear() -> (GuidanceSummary, CanSnapshot) {
        let summary = GuidanceSummary {
            lane_pixel_fraction: 0.02,
            lane_count: 2,
            clustered: true,
            coverage_left: 0.05,
            coverage_right: 0.06,
            nearest_left_offset: Some(0.22),
            nearest_right_offset: Some(0.2),
            mask_width: 512,
            mask_height: 256,
        };
        (summary, crate::can::risk::calm_snapshot())
    }

    #[test]
    fn clear_lines_and_calm_signals_have_no_risk() {
        let (s, can) = clear();
        let a = assess(&s, &can);
        assert_eq!(a.probability, 0.0);
        assert_eq!(a.explanation(), None);
    }

    #[test]
    fn each_mask_signal_raises_its_own_risk_and_names_its_numbers() {
        let (base, can) = clear();
        let cases = [
            (
                GuidanceSummary {
                    nearest_left_offset: None,
                    lane_count: 1,
                    ..base.clone()
                },
                0.75,
                "no left line near the vehicle (1 lane found)",
            ),
            (
                GuidanceSummary {
                    nearest_left_offset: None,
                    nearest_right_offset: None,
                    lane_count: 0,
                    ..base.clone()
                },
                1.0,
                "No lane lines - LaneNet finds none near the vehicle (2.0 % of the frame marked)",
            ),
            (
                GuidanceSummary {
                    coverage_right: 0.0125,
                    ..base.clone()
                },
                0.5,
                "the right line covers 1.25 % of its half",
            ),
            (
                GuidanceSummary {
                    nearest_right_offset: Some(0.03),
                    ..base.clone()
                },
                1.0,
                "Close to the right line - 0.03 of the frame width",
            ),
        ];
        for (summary, level, text) in cases {
            let a = assess(&summary, &can);
            assert!((a.probability - level).abs() < 1e-6, "{a:?}");
            let explanation = a.explanation().unwrap();
            assert!(explanation.contains(text), "{explanation}");
            assert!(explanation.ends_with(&format!("({GUIDANCE_RULE}; the model did not answer).")));
        }
    }

    #[test]
    fn the_can_risks_still_count_and_the_largest_risk_wins() {
        let (mut s, mut can) = clear();
        can.op_lane_right_prob = 0.2; // the CAN rule's lane-line risk at 1
        s.nearest_left_offset = None; // a mask risk at 0.75
        let a = assess(&s, &can);
        assert_eq!(a.probability, 1.0);
        assert_eq!(a.risks.len(), 2);
        assert!(a.risks[0].reason.starts_with("Low lane-line confidence"));
        assert!(a.risks[1].reason.starts_with("Missing lane line"));
        // Never below the CAN rule alone: the masks only add risks.
        assert!(a.probability >= risk::assess(&can).probability);
    }

    #[test]
    fn an_unclustered_mask_adds_nothing() {
        let (mut s, can) = clear();
        s.clustered = false;
        s.lane_count = 0;
        s.nearest_left_offset = None;
        s.nearest_right_offset = None;
        let a = assess(&s, &can);
        assert_eq!(a.probability, risk::assess(&can).probability);
        assert_eq!(a.by, GUIDANCE_RULE);
    }
}
