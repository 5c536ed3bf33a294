//! `multipart/form-data` bodies. A single request has the parts `frame` (file), `can` (JSON
//! text) and optional `vehicle_id`, `timestamp`, `deadline_ms`, `options` (JSON text). A batch
//! names the same parts per item: `items[0].frame`, `items[0].can`, `items[1].frame`, …

use std::collections::BTreeMap;

use axum::extract::multipart::{Field, MultipartError};
use axum::extract::Multipart;

use super::request::{parse_json, RawItem};
use crate::can::CanSnapshot;
use crate::server::api::types::PredictOptions;
use crate::server::api::ApiError;

const PART_NAMES: &str = "frame, can, vehicle_id, timestamp, deadline_ms, options";

/// The parts of one item as they arrive.
#[derive(Default)]
struct PartialItem {
    frame: Option<Vec<u8>>,
    can: Option<CanSnapshot>,
    vehicle_id: Option<String>,
    timestamp: Option<f64>,
    deadline_ms: Option<u64>,
    options: Option<PredictOptions>,
}

impl PartialItem {
    /// `prefix` is `""` for a single request, `items[3].` in a batch.
    fn finish(self, prefix: &str) -> Result<RawItem, ApiError> {
        let missing = |part: &str| {
            ApiError::invalid(
                format!("{prefix}{part}"),
                format!("the `{prefix}{part}` part is missing"),
            )
        };
        Ok(RawItem {
            frame: self.frame.ok_or_else(|| missing("frame"))?,
            can: self.can.ok_or_else(|| missing("can"))?,
            vehicle_id: self.vehicle_id,
            timestamp: self.timestamp,
            deadline_ms: self.deadline_ms,
            options: self.options,
        })
    }

    async fn read(
        &mut self,
        part: Field<'_>,
        name: &str,
        prefix: &str,
        max_image_bytes: usize,
    ) -> Result<(), ApiError> {
        let field = format!("{prefix}{name}");
        match name {
            "frame" => self.frame = Some(read_frame(part, &field, max_image_bytes).await?),
            "can" => {
                let text = part.bytes().await.map_err(malformed)?;
                self.can = Some(parse_json(&text).map_err(|e| under(e, &field))?);
            }
            "options" => {
                let text = part.bytes().await.map_err(malformed)?;
                self.options = Some(parse_json(&text).map_err(|e| under(e, &field))?);
            }
            "vehicle_id" => self.vehicle_id = Some(part.text().await.map_err(malformed)?),
            "timestamp" => self.timestamp = Some(number(part, &field).await?),
            "deadline_ms" => self.deadline_ms = Some(number(part, &field).await?),
            _ => {
                return Err(ApiError::invalid(
                    field,
                    format!("unknown part; expected {PART_NAMES}"),
                ))
            }
        }
        Ok(())
    }
}

/// Reads the frame in chunks, so an oversized one is refused without buffering it all.
async fn read_frame(
    mut part: Field<'_>,
    field: &str,
    max_image_bytes: usize,
) -> Result<Vec<u8>, ApiError> {
    let mut bytes = Vec::new();
    while let Some(chunk) = part.chunk().await.map_err(malformed)? {
        bytes.extend_from_slice(&chunk);
        if bytes.len() > max_image_bytes {
            return Err(ApiError::too_large(
                field,
                format!("the frame exceeds the limit of {max_image_bytes} bytes"),
            ));
        }
    }
    Ok(bytes)
}

async fn number<T: std::str::FromStr>(part: Field<'_>, field: &str) -> Result<T, ApiError> {
    let text = part.text().await.map_err(malformed)?;
    text.trim()
        .parse()
        .map_err(|_| ApiError::invalid(field, format!("{text:?} is not a valid number")))
}

fn malformed(e: MultipartError) -> ApiError {
    if e.status() == axum::http::StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large("body", e.body_text())
    } else {
        ApiError::Malformed {
            detail: format!("malformed multipart body: {}", e.body_text()),
        }
    }
}

/// A field error inside a JSON part, named from the form's root (`items[1].can.vEgo`).
fn under(e: ApiError, part: &str) -> ApiError {
    match e {
        ApiError::Invalid { field, detail } => ApiError::invalid(format!("{part}.{field}"), detail),
        ApiError::Malformed { detail } => ApiError::invalid(part, detail),
        other => other,
    }
}

/// One item from a single-request form.
pub async fn raw_from_multipart(
    mut form: Multipart,
    max_image_bytes: usize,
) -> Result<RawItem, ApiError> {
    let mut item = PartialItem::default();
    while let Some(part) = form.next_field().await.map_err(malformed)? {
        let name = part.name().unwrap_or_default().to_string();
        item.read(part, &name, "", max_image_bytes).await?;
    }
    item.finish("")
}

/// The items of a batch form, in index order; indices must run 0, 1, … without gaps.
pub async fn raws_from_multipart_batch(
    mut form: Multipart,
    max_image_bytes: usize,
    max_items: usize,
) -> Result<Vec<RawItem>, ApiError> {
    let mut items: BTreeMap<usize, PartialItem> = BTreeMap::new();
    while let Some(part) = form.next_field().await.map_err(malformed)? {
        let name = part.name().unwrap_or_default().to_string();
        let (index, part_name) = split_item_name(&name).ok_or_else(|| {
            ApiError::invalid(
                name.clone(),
                format!("batch parts are named items[N].<part>, <part> one of {PART_NAMES}"),
            )
        })?;
        if index >= max_items {
            return Err(ApiError::invalid(
                "items",
                format!("item index {index}; at most {max_items} items per call"),
            ));
        }
        let prefix = format!("items[{index}].");
        let item = items.entry(index).or_default();
        item.read(part, part_name, &prefix, max_image_bytes).await?;
    }
    items
        .into_iter()
        .enumerate()
        .map(|(expected, (index, item))| {
            if index != expected {
                return Err(ApiError::invalid(
                    format!("items[{expected}]"),
                    "missing: item indices must run 0, 1, 2, …",
                ));
            }
            item.finish(&format!("items[{index}]."))
        })
        .collect()
}

/// `items[12].can` → `(12, "can")`.
fn split_item_name(name: &str) -> Option<(usize, &str)> {
    let rest = name.strip_prefix("items[")?;
    let (index, part) = rest.split_once("].")?;
    Some((index.parse().ok()?, part))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batch_part_names_split_into_index_and_part() {
        assert_eq!(split_item_name("items[12].can"), Some((12, "can")));
        assert_eq!(split_item_name("items[x].can"), None);
        assert_eq!(split_item_name("frame"), None);
    }
}
