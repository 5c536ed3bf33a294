//! From request bodies to prepared model items: JSON or multipart parsing, then field checks.

use std::sync::Arc;
use std::time::Duration;

use base64::Engine as _;
use serde::de::DeserializeOwned;
use uuid::Uuid;

use super::image::{check_frame, decode_frame, ImageLimits};
use crate::can::{CanSnapshot, PromptTemplate};
use crate::model::{ItemOptions, ModelInfo, PreparedItem};
use crate::server::api::types::{PredictOptions, PredictRequest};
use crate::server::api::ApiError;
use crate::server::config::ServerConfig;

/// Longest accepted `vehicle_id`.
const MAX_VEHICLE_ID_LEN: usize = 128;

/// A `vehicle_id` is at most [`MAX_VEHICLE_ID_LEN`] characters (the schema's `maxLength`).
pub fn check_vehicle_id(id: Option<&str>) -> Result<(), ApiError> {
    match id {
        Some(id) if id.chars().count() > MAX_VEHICLE_ID_LEN => Err(ApiError::invalid(
            "vehicle_id",
            format!("longer than {MAX_VEHICLE_ID_LEN} characters"),
        )),
        _ => Ok(()),
    }
}

/// A request item whose frame is still encoded.
#[derive(Debug, Clone)]
pub struct RawItem {
    pub frame: Vec<u8>,
    pub can: CanSnapshot,
    pub vehicle_id: Option<String>,
    pub timestamp: Option<f64>,
    pub deadline_ms: Option<u64>,
    pub options: Option<PredictOptions>,
}

/// The fields of a request item other than its frame.
#[derive(Debug, Clone, Copy)]
pub struct Fields<'a> {
    pub can: &'a CanSnapshot,
    pub vehicle_id: Option<&'a str>,
    pub timestamp: Option<f64>,
    pub deadline_ms: Option<u64>,
    pub options: Option<&'a PredictOptions>,
}

/// Now, as unix seconds (the frames' time base).
pub fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// A prepared item with what the response echoes and the deadline it asked for.
pub struct Prepared {
    pub item: PreparedItem,
    pub timestamp: Option<f64>,
    pub deadline: Duration,
}

/// What validation needs to know about the server and the model.
pub struct Validator {
    pub limits: ImageLimits,
    pub default_deadline_ms: u64,
    pub max_deadline_ms: u64,
    pub default_max_new_tokens: usize,
    /// How far ahead of the server's clock a frame's `timestamp` may be.
    pub max_clock_ahead: Duration,
    pub model: ModelInfo,
    pub prompt: PromptTemplate,
}

impl Validator {
    pub fn new(cfg: &ServerConfig, model: ModelInfo, prompt: PromptTemplate) -> Self {
        Validator {
            limits: ImageLimits {
                max_bytes: cfg.max_image_bytes,
                max_width: cfg.max_image_width,
                max_height: cfg.max_image_height,
                max_pixels: cfg.max_image_pixels,
            },
            default_deadline_ms: cfg.default_deadline_ms,
            max_deadline_ms: cfg.max_deadline_ms,
            default_max_new_tokens: cfg.default_max_new_tokens.min(model.max_new_tokens_limit),
            max_clock_ahead: Duration::from_millis(cfg.max_clock_ahead_ms),
            model,
            prompt,
        }
    }

    /// Decodes the frame (CPU work: call off the async runtime) and checks every field.
    pub fn prepare(&self, raw: RawItem, request_id: Uuid) -> Result<Prepared, ApiError> {
        let (deadline, options) = self.check_fields(&raw)?;
        let prompt = self.prompt.render(&raw.can, options.guided).map_err(|e| {
            ApiError::invalid("can", format!("the prompt cannot be rendered: {e:#}"))
        })?;
        let frame = decode_frame(&raw.frame, &self.limits, "frame")?;
        Ok(Prepared {
            item: PreparedItem {
                request_id,
                frame: Arc::new(frame),
                can: raw.can,
                prompt,
                options,
                vehicle_id: raw.vehicle_id,
            },
            timestamp: raw.timestamp,
            deadline,
        })
    }

    /// Every check of [`Validator::prepare`] short of decoding the frame (its header is
    /// checked): what an answer that never looks at the frame (a degraded one) still needs.
    pub fn check(&self, raw: &RawItem) -> Result<(), ApiError> {
        self.check_fields(raw)?;
        check_frame(&raw.frame, &self.limits, "frame")?;
        Ok(())
    }

    /// The fields other than the frame; the deadline and the model options they give.
    pub fn check_fields(&self, raw: &RawItem) -> Result<(Duration, ItemOptions), ApiError> {
        self.check_request_fields(Fields {
            can: &raw.can,
            vehicle_id: raw.vehicle_id.as_deref(),
            timestamp: raw.timestamp,
            deadline_ms: raw.deadline_ms,
            options: raw.options.as_ref(),
        })
    }

    /// Every check of the fields other than the frame: cheap, so made before a request asks
    /// for a queue place, and a request that gets them wrong hears so (422) even from a
    /// service too busy to take it.
    pub fn check_request_fields(&self, f: Fields<'_>) -> Result<(Duration, ItemOptions), ApiError> {
        f.can
            .validate()
            .map_err(|e| ApiError::invalid(format!("can.{}", e.field), e.to_string()))?;
        check_vehicle_id(f.vehicle_id)?;
        if let Some(t) = f.timestamp {
            self.check_timestamp(t, unix_now())?;
        }
        let deadline = self.deadline(f.deadline_ms)?;
        let options = self.options(f.options.cloned().unwrap_or_default())?;
        Ok((deadline, options))
    }

    /// A frame's timestamp is unix seconds, and not from the future: one further ahead of the
    /// server's clock (`now`) than `max_clock_ahead` is refused, naming how far ahead. Such a
    /// stamp (milliseconds sent as seconds, a clock set wrong) would otherwise become its
    /// vehicle's newest frame and make every later one look late.
    pub fn check_timestamp(&self, t: f64, now: f64) -> Result<(), ApiError> {
        if !t.is_finite() {
            return Err(ApiError::invalid("timestamp", "not a finite number"));
        }
        let ahead = t - now;
        let limit = self.max_clock_ahead.as_secs_f64();
        if ahead > limit {
            return Err(ApiError::invalid(
                "timestamp",
                format!(
                    "{t} is {ahead:.3} s ahead of the server's clock ({now:.3}); at most {limit} s \
                     ahead is accepted (timestamps are unix seconds: milliseconds sent as seconds \
                     are 1000 times too large)"
                ),
            ));
        }
        Ok(())
    }

    /// The deadline a request asked for (or the default), checked against the limit.
    pub fn deadline(&self, asked_ms: Option<u64>) -> Result<Duration, ApiError> {
        let ms = asked_ms.unwrap_or(self.default_deadline_ms);
        if ms == 0 || ms > self.max_deadline_ms {
            return Err(ApiError::invalid(
                "deadline_ms",
                format!("{ms} is outside 1 to {}", self.max_deadline_ms),
            ));
        }
        Ok(Duration::from_millis(ms))
    }

    fn options(&self, asked: PredictOptions) -> Result<ItemOptions, ApiError> {
        let has_guidance = self.model.guidance.is_some();
        let guided = asked.guided.unwrap_or(self.model.guided);
        if guided && !has_guidance {
            return Err(ApiError::invalid(
                "options.guided",
                "this model pack has no LaneNet guidance",
            ));
        }
        let return_guidance = asked.return_guidance.unwrap_or(false);
        if return_guidance && !guided {
            return Err(ApiError::invalid(
                "options.return_guidance",
                "guidance images exist only for a guided request",
            ));
        }
        let limit = self.model.max_new_tokens_limit;
        let max_new_tokens = asked.max_new_tokens.unwrap_or(self.default_max_new_tokens);
        if max_new_tokens == 0 || max_new_tokens > limit {
            return Err(ApiError::invalid(
                "options.max_new_tokens",
                format!("{max_new_tokens} is outside 1 to {limit}"),
            ));
        }
        Ok(ItemOptions {
            guided,
            return_guidance,
            max_new_tokens,
        })
    }
}

/// Parses JSON, telling syntax errors (400) from wrong or missing fields (422, with the path).
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    let mut de = serde_json::Deserializer::from_slice(bytes);
    serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        match inner.classify() {
            serde_json::error::Category::Data => {
                let message = inner.to_string();
                ApiError::invalid(field_path(&path, &message), message)
            }
            _ => ApiError::Malformed {
                detail: format!("malformed JSON: {inner}"),
            },
        }
    })
}

/// serde reports a missing field at its parent's path (an unknown one at its own); name the
/// field itself.
fn field_path(path: &str, message: &str) -> String {
    let missing = message
        .strip_prefix("missing field `")
        .and_then(|rest| rest.split('`').next());
    match (path, missing) {
        (".", Some(name)) => name.to_string(),
        (parent, Some(name)) => format!("{parent}.{name}"),
        (path, None) => path.to_string(),
    }
}

/// The JSON body of one item, its frame base64-decoded (size checked before decoding).
/// Standard or URL-safe base64, padded or not, line-wrapped or not (MIME and PEM encoders wrap
/// at 76 or 64 characters): what clients' encoders produce.
fn decode_base64(encoded: &str) -> Result<Vec<u8>, base64::DecodeError> {
    use base64::alphabet::{STANDARD, URL_SAFE};
    use base64::engine::{DecodePaddingMode, GeneralPurpose, GeneralPurposeConfig};
    let config =
        GeneralPurposeConfig::new().with_decode_padding_mode(DecodePaddingMode::Indifferent);
    let compact: String;
    let text = if encoded.bytes().any(|b| b.is_ascii_whitespace()) {
        compact = encoded
            .chars()
            .filter(|c| !c.is_ascii_whitespace())
            .collect();
        compact.as_str()
    } else {
        encoded
    };
    let url_safe = text.bytes().any(|b| b == b'-' || b == b'_');
    let alphabet = if url_safe { &URL_SAFE } else { &STANDARD };
    GeneralPurpose::new(alphabet, config).decode(text)
}

pub fn raw_from_json(req: PredictRequest, max_image_bytes: usize) -> Result<RawItem, ApiError> {
    let encoded = strip_data_url(&req.frame);
    if encoded.is_empty() {
        return Err(ApiError::invalid("frame", "the frame is empty"));
    }
    // base64 grows 3 bytes to 4: refuse an oversized frame before decoding it.
    let symbols = encoded.bytes().filter(|b| !b.is_ascii_whitespace()).count();
    let decoded_len = symbols / 4 * 3;
    if decoded_len > max_image_bytes + 3 {
        return Err(ApiError::too_large(
            "frame",
            format!("the frame is about {decoded_len} bytes; the limit is {max_image_bytes}"),
        ));
    }
    let frame = decode_base64(encoded)
        .map_err(|e| ApiError::invalid("frame", format!("not valid base64: {e}")))?;
    Ok(RawItem {
        frame,
        can: req.can,
        vehicle_id: req.vehicle_id,
        timestamp: req.timestamp,
        deadline_ms: req.deadline_ms,
        options: req.options,
    })
}

fn strip_data_url(frame: &str) -> &str {
    let frame = frame.trim();
    match frame.strip_prefix("data:") {
        Some(rest) => rest.split_once(";base64,").map_or(frame, |(_, data)| data),
        None => frame,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_in_every_common_form_decodes() {
        let bytes: Vec<u8> = (0u8..=255).collect();
        use base64::engine::general_purpose::{
            STANDARD, STANDARD_NO_PAD, URL_SAFE, URL_SAFE_NO_PAD,
        };
        let standard = STANDARD.encode(&bytes);
        let wrapped: String = standard
            .as_bytes()
            .chunks(76)
            .map(|c| std::str::from_utf8(c).unwrap())
            .collect::<Vec<_>>()
            .join("\r\n");
        for text in [
            standard.clone(),
            STANDARD_NO_PAD.encode(&bytes),
            URL_SAFE.encode(&bytes),
            URL_SAFE_NO_PAD.encode(&bytes),
            wrapped,
        ] {
            assert_eq!(decode_base64(&text).unwrap(), bytes, "{text:.20}");
        }
        assert!(decode_base64("not base64 at all!").is_err());
    }

    #[test]
    fn json_errors_name_the_nested_field() {
        let mut body = serde_json::json!({"frame": "AAAA", "can": CanSnapshot::example()});
        body["can"].as_object_mut().unwrap().remove("vEgo");
        let err = parse_json::<PredictRequest>(body.to_string().as_bytes()).unwrap_err();
        assert!(
            matches!(&err, ApiError::Invalid { field, .. } if field == "can.vEgo"),
            "{err:?}"
        );

        body["can"] = serde_json::to_value(CanSnapshot::example()).unwrap();
        body["can"]["aEgo"] = "fast".into();
        let err = parse_json::<PredictRequest>(body.to_string().as_bytes()).unwrap_err();
        assert!(
            matches!(&err, ApiError::Invalid { field, .. } if field == "can.aEgo"),
            "{err:?}"
        );

        let err = parse_json::<PredictRequest>(br#"{"frame": "#).unwrap_err();
        assert!(matches!(err, ApiError::Malformed { .. }), "{err:?}");
        let err = parse_json::<PredictRequest>(br#"{"can": {}}"#).unwrap_err();
        assert!(
            matches!(&err, ApiError::Invalid { field, .. } if field.starts_with("can")),
            "{err:?}"
        );
    }

    #[test]
    fn base64_frames_are_size_checked_before_decoding() {
        let req = |frame: &str| PredictRequest {
            frame: frame.into(),
            can: CanSnapshot::example(),
            vehicle_id: None,
            timestamp: None,
            deadline_ms: None,
            options: None,
        };
        let raw = raw_from_json(req("data:image/png;base64,AAECAw=="), 100).unwrap();
        assert_eq!(raw.frame, vec![0, 1, 2, 3]);
        let err = raw_from_json(req(&"A".repeat(400)), 100).unwrap_err();
        assert!(matches!(err, ApiError::TooLarge { .. }), "{err:?}");
        let err = raw_from_json(req("not base64!"), 100).unwrap_err();
        assert!(
            matches!(&err, ApiError::Invalid { field, .. } if field == "frame"),
            "{err:?}"
        );
    }
}
