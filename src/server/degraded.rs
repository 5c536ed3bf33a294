//! Degraded answers: when the model's answer cannot be had in time (or at all), the service
//! answers from the CAN signals alone ([`crate::can::risk`]), marked `degraded: true` with the
//! reason, instead of refusing (503), timing out (504) or failing (500). A request chooses with
//! `options.degraded`; the server's `--degraded` is the default.

use std::time::Duration;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// When a request may be answered by the CAN rule instead of the model.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, ToSchema, clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum DegradedMode {
    /// Never: refusals are 503, late answers 504, model failures 500.
    Never,
    /// When the model's answer cannot be had by the deadline: the expected wait is too long or
    /// the queue is full, no model worker is alive, the deadline is about to pass while the
    /// request waits or runs, or the model failed on it.
    #[default]
    WhenNeeded,
    /// Always: the rule answers at once; the model is not run.
    Always,
}

/// Why an answer is degraded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum DegradedReason {
    /// The expected wait would have missed the deadline.
    Overloaded,
    /// The queue was full.
    QueueFull,
    /// No model worker was alive.
    NoWorkers,
    /// The deadline was about to pass before the model's answer.
    Late,
    /// The model failed on this request.
    ModelFailure,
    /// The request asked for it (`options.degraded = "always"`).
    Asked,
}

impl DegradedReason {
    pub fn label(self) -> &'static str {
        match self {
            DegradedReason::Overloaded => "overloaded",
            DegradedReason::QueueFull => "queue_full",
            DegradedReason::NoWorkers => "no_workers",
            DegradedReason::Late => "late",
            DegradedReason::ModelFailure => "model_failure",
            DegradedReason::Asked => "asked",
        }
    }
}

/// How long before its deadline a waiting request gives up on the model and answers degraded:
/// a tenth of its budget, between 2 and 25 ms (the degraded answer itself takes microseconds;
/// the margin covers writing the response), and never more than half the budget.
pub fn margin(budget: Duration) -> Duration {
    (budget / 10)
        .clamp(Duration::from_millis(2), Duration::from_millis(25))
        .min(budget / 2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_margin_is_a_tenth_of_the_budget_within_bounds() {
        assert_eq!(
            margin(Duration::from_millis(2000)),
            Duration::from_millis(25)
        );
        assert_eq!(
            margin(Duration::from_millis(100)),
            Duration::from_millis(10)
        );
        assert_eq!(margin(Duration::from_millis(5)), Duration::from_millis(2));
    }
}
