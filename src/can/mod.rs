//! The vehicle's CAN/openpilot signals at a frame's time: the typed snapshot, the OpenLKA clip
//! reader that takes snapshots from a clip's CSV, the prompt template that turns a snapshot
//! into the model's text, and the rule that answers from the signals alone ([`risk`]) when the
//! model cannot.

mod clip;
mod prompt;
pub mod risk;
mod snapshot;

pub use clip::{Clip, ClipCsv, FRAME_PERIOD_S};
pub use prompt::{PromptTemplate, DEFAULT_TEMPLATE};
pub use snapshot::{CanFieldError, CanSnapshot};
