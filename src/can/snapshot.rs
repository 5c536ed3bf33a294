//! One snapshot of the vehicle's CAN/openpilot signals, named as in the OpenLKA CSV header.
//!
//! Units and meanings follow openpilot's messages (`carState`, `controlsState`, `modelV2`).
//! The required fields are the ones the default prompt speaks of and that every OpenLKA row
//! carries; the optional ones are passed on to the prompt template when present.
//! Unknown fields are refused: a misspelt optional signal (`vego`) would otherwise be
//! dropped silently and the model would answer on less than the client believes it sent.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// A CAN value that is present but unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("CAN field `{field}`: {reason}")]
pub struct CanFieldError {
    /// The field name, as in the OpenLKA CSV header.
    pub field: &'static str,
    pub reason: String,
}

/// The vehicle's signals at the frame's time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!(CanSnapshot::example()))]
#[allow(non_snake_case)]
pub struct CanSnapshot {
    /// Ego speed, m/s (`carState.vEgo`), 0 to 90. Small negative values (to -1) from wheel-speed
    /// noise at standstill are accepted.
    pub vEgo: f64,
    /// Ego acceleration, m/s² (`carState.aEgo`), -20 to 20.
    pub aEgo: f64,
    /// Lateral (steering) control is active (`carControl.latActive`): LKA is steering.
    pub op_lat_enable: bool,
    /// Raw model probability of the left ego lane line (`modelV2.laneLineProbs[1]`), 0 to 1.
    pub op_lane_left_prob: f64,
    /// Raw model probability of the right ego lane line (`modelV2.laneLineProbs[2]`), 0 to 1.
    pub op_lane_right_prob: f64,
    /// Left lane-line probability as used by the lateral planner (attenuated), 0 to 1.
    pub op_ll_left_prob: f64,
    /// Right lane-line probability as used by the lateral planner (attenuated), 0 to 1.
    pub op_ll_right_prob: f64,
    /// Desired path curvature, 1/m (`controlsState.desiredCurvature`), -1 to 1.
    pub op_curvature_desired: f64,
    /// Steering sensor value from the CAN bus, raw vehicle units (scale unknown), |x| ≤ 100000.
    pub steer_angle_torque_sensor: f64,
    /// Steering torque from the CAN bus, raw vehicle units (scale unknown), |x| ≤ 100000.
    pub steer_torque: f64,
    /// Measured path curvature, 1/m, -1 to 1.
    #[serde(default)]
    pub op_curvature_actual: Option<f64>,
    /// Steering-wheel angle, degrees, -1080 to 1080.
    #[serde(default)]
    pub op_state_steer_angle: Option<f64>,
    /// Steering torque as reported by `carState`, car-specific units, |x| ≤ 100000.
    #[serde(default)]
    pub op_state_steer_torque: Option<f64>,
    /// Driver steering torque, raw vehicle units, |x| ≤ 100000.
    #[serde(default)]
    pub steer_torque_driver: Option<f64>,
    /// The driver overrides the steering (0 or 1).
    #[serde(default)]
    pub steer_override: Option<f64>,
    /// openpilot is engaged (`controlsState.enabled`).
    #[serde(default)]
    pub op_enable: Option<bool>,
    /// Lateral position of the left ego lane line, m (left is negative), -10 to 10.
    #[serde(default)]
    pub op_left_laneline: Option<f64>,
    /// Lateral position of the right ego lane line, m, -10 to 10.
    #[serde(default)]
    pub op_right_laneline: Option<f64>,
    /// Lateral offset of the lane centre, m (> 0: the car is left of centre), -10 to 10.
    #[serde(default)]
    pub LKA_error: Option<f64>,
    /// Lateral controller output, normalised, -1 to 1 (a small margin is accepted).
    #[serde(default)]
    pub latOutput: Option<f64>,
    /// Lane-change state: `off`, `preLaneChange`, `laneChangeStarting`, `laneChangeFinishing`.
    #[serde(default)]
    pub op_lane_change_state: Option<String>,
    /// A lead vehicle is tracked.
    #[serde(default)]
    pub has_lead: Option<bool>,
}

/// openpilot's lane-change states (`lateralPlan.laneChangeState`).
const LANE_CHANGE_STATES: [&str; 4] = [
    "off",
    "preLaneChange",
    "laneChangeStarting",
    "laneChangeFinishing",
];

impl CanSnapshot {
    /// Checks every value is finite and inside its plausible range; the error names the field.
    pub fn validate(&self) -> Result<(), CanFieldError> {
        let required = [
            ("vEgo", self.vEgo, -1.0, 90.0),
            ("aEgo", self.aEgo, -20.0, 20.0),
            ("op_lane_left_prob", self.op_lane_left_prob, 0.0, 1.0),
            ("op_lane_right_prob", self.op_lane_right_prob, 0.0, 1.0),
            ("op_ll_left_prob", self.op_ll_left_prob, 0.0, 1.0),
            ("op_ll_right_prob", self.op_ll_right_prob, 0.0, 1.0),
            ("op_curvature_desired", self.op_curvature_desired, -1.0, 1.0),
            (
                "steer_angle_torque_sensor",
                self.steer_angle_torque_sensor,
                -1e5,
                1e5,
            ),
            ("steer_torque", self.steer_torque, -1e5, 1e5),
        ];
        for (field, value, lo, hi) in required {
            check_range(field, value, lo, hi)?;
        }
        let optional = [
            ("op_curvature_actual", self.op_curvature_actual, -1.0, 1.0),
            (
                "op_state_steer_angle",
                self.op_state_steer_angle,
                -1080.0,
                1080.0,
            ),
            (
                "op_state_steer_torque",
                self.op_state_steer_torque,
                -1e5,
                1e5,
            ),
            ("steer_torque_driver", self.steer_torque_driver, -1e5, 1e5),
            ("steer_override", self.steer_override, 0.0, 1.0),
            ("op_left_laneline", self.op_left_laneline, -10.0, 10.0),
            ("op_right_laneline", self.op_right_laneline, -10.0, 10.0),
            ("LKA_error", self.LKA_error, -10.0, 10.0),
            ("latOutput", self.latOutput, -1.5, 1.5),
        ];
        for (field, value, lo, hi) in optional {
            if let Some(value) = value {
                check_range(field, value, lo, hi)?;
            }
        }
        if let Some(state) = &self.op_lane_change_state {
            if !LANE_CHANGE_STATES.contains(&state.as_str()) {
                return Err(CanFieldError {
                    field: "op_lane_change_state",
                    reason: format!("`{state}` is not one of {LANE_CHANGE_STATES:?}"),
                });
            }
        }
        Ok(())
    }

    /// A plausible snapshot with values in the ranges seen in OpenLKA, for documentation.
    pub fn example() -> Self {
        CanSnapshot {
            vEgo: 17.076,
            aEgo: -0.0408,
            op_lat_enable: true,
            op_lane_left_prob: 0.922,
            op_lane_right_prob: 0.991,
            op_ll_left_prob: 0.0047,
            op_ll_right_prob: 0.0022,
            op_curvature_desired: 0.0123,
            steer_angle_torque_sensor: 863.0,
            steer_torque: 23990.6,
            op_curvature_actual: Some(0.011),
            op_state_steer_angle: Some(-50.5),
            op_state_steer_torque: None,
            steer_torque_driver: None,
            steer_override: None,
            op_enable: None,
            op_left_laneline: Some(-2.575),
            op_right_laneline: Some(1.831),
            LKA_error: None,
            latOutput: None,
            op_lane_change_state: Some("off".into()),
            has_lead: None,
        }
    }
}

fn check_range(field: &'static str, value: f64, lo: f64, hi: f64) -> Result<(), CanFieldError> {
    if !value.is_finite() {
        return Err(CanFieldError {
            field,
            reason: format!("{value} is not a finite number"),
        });
    }
    if !(lo..=hi).contains(&value) {
        return Err(CanFieldError {
            field,
            reason: format!("{value} is outside the valid range {lo} to {hi}"),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn example_is_valid() {
        CanSnapshot::example().validate().unwrap();
    }

    #[test]
    fn out_of_range_and_non_finite_name_the_field() {
        let mut snap = CanSnapshot::example();
        snap.op_lane_left_prob = 1.5;
        let err = snap.validate().unwrap_err();
        assert_eq!(err.field, "op_lane_left_prob");
        assert!(err.reason.contains("outside"), "{err}");

        let mut snap = CanSnapshot::example();
        snap.op_state_steer_angle = Some(f64::NAN);
        assert_eq!(snap.validate().unwrap_err().field, "op_state_steer_angle");

        let mut snap = CanSnapshot::example();
        snap.op_lane_change_state = Some("sideways".into());
        assert_eq!(snap.validate().unwrap_err().field, "op_lane_change_state");
    }

    #[test]
    fn unknown_and_missing_fields_are_refused_by_name() {
        let mut json = serde_json::to_value(CanSnapshot::example()).unwrap();
        json["vego"] = 3.0.into();
        let err = serde_json::from_value::<CanSnapshot>(json).unwrap_err();
        assert!(err.to_string().contains("vego"), "{err}");

        let mut json = serde_json::to_value(CanSnapshot::example()).unwrap();
        json.as_object_mut().unwrap().remove("vEgo");
        let err = serde_json::from_value::<CanSnapshot>(json).unwrap_err();
        assert!(err.to_string().contains("vEgo"), "{err}");
    }
}
