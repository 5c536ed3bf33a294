//! Frame decoding with limits checked in order of cost: encoded size, then the pixel
//! dimensions read from the header alone, and only then the full decode (itself bounded by an
//! allocation limit). A small file that claims a huge image is refused after reading its header.

use std::io::Cursor;

use image::{ImageFormat, ImageReader, RgbImage};

use crate::server::api::ApiError;

#[derive(Debug, Clone, Copy)]
pub struct ImageLimits {
    pub max_bytes: usize,
    pub max_width: u32,
    pub max_height: u32,
    pub max_pixels: u64,
}

/// What the header of an acceptable frame says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameHeader {
    pub format: ImageFormat,
    pub width: u32,
    pub height: u32,
}

/// Checks a frame as far as its header: size, JPEG or PNG, not truncated (JPEG), dimensions
/// within the limits. What a degraded answer, which never decodes the frame, still checks.
pub fn check_frame(
    bytes: &[u8],
    limits: &ImageLimits,
    field: &str,
) -> Result<FrameHeader, ApiError> {
    if bytes.is_empty() {
        return Err(ApiError::invalid(field, "the frame is empty"));
    }
    if bytes.len() > limits.max_bytes {
        return Err(ApiError::too_large(
            field,
            format!(
                "the frame is {} bytes; the limit is {}",
                bytes.len(),
                limits.max_bytes
            ),
        ));
    }
    let format = match image::guess_format(bytes) {
        Ok(f @ (ImageFormat::Jpeg | ImageFormat::Png)) => f,
        Ok(other) => {
            return Err(ApiError::invalid(
                field,
                format!("{other:?} frames are not accepted; send JPEG or PNG"),
            ))
        }
        Err(_) => {
            return Err(ApiError::invalid(
                field,
                "the frame is not a JPEG or PNG image",
            ))
        }
    };
    let (width, height) = if format == ImageFormat::Jpeg {
        if !has_jpeg_end(bytes) {
            // The JPEG decoder fills a truncated scan with grey and succeeds; a cut-off upload
            // would then be judged on half a frame.
            return Err(ApiError::invalid(
                field,
                "the JPEG is truncated (no end-of-image marker)",
            ));
        }
        // libjpeg-turbo, as PIL and OpenCV decode it (crate::decode): header first.
        crate::decode::jpeg_dimensions(bytes)
            .map_err(|e| ApiError::invalid(field, format!("{e:#}")))?
    } else {
        ImageReader::with_format(Cursor::new(bytes), format)
            .into_dimensions()
            .map_err(|e| {
                ApiError::invalid(field, format!("the frame header cannot be read: {e}"))
            })?
    };
    check_dimensions(width, height, limits, field)?;
    Ok(FrameHeader {
        format,
        width,
        height,
    })
}

/// Decodes a JPEG or PNG frame to RGB; errors name `field`.
pub fn decode_frame(bytes: &[u8], limits: &ImageLimits, field: &str) -> Result<RgbImage, ApiError> {
    let FrameHeader {
        format,
        width,
        height,
    } = check_frame(bytes, limits, field)?;
    if format == ImageFormat::Jpeg {
        let pixels = u64::from(width) * u64::from(height);
        return crate::decode::decode_jpeg(bytes, pixels)
            .map_err(|e| ApiError::invalid(field, format!("the frame cannot be decoded: {e:#}")));
    }
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    let mut decode_limits = image::Limits::default();
    decode_limits.max_image_width = Some(limits.max_width);
    decode_limits.max_image_height = Some(limits.max_height);
    // RGBA at 16 bits per channel is the widest a JPEG/PNG decodes to.
    decode_limits.max_alloc = Some(u64::from(width) * u64::from(height) * 8 + (1 << 20));
    reader.limits(decode_limits);
    let image = reader
        .decode()
        .map_err(|e| ApiError::invalid(field, format!("the frame cannot be decoded: {e}")))?;
    Ok(image.to_rgb8())
}

/// JPEG ends with the EOI marker FF D9; a few bytes of padding after it are tolerated.
fn has_jpeg_end(bytes: &[u8]) -> bool {
    let tail = &bytes[bytes.len().saturating_sub(32)..];
    tail.windows(2).any(|w| w == [0xFF, 0xD9])
}

fn check_dimensions(
    width: u32,
    height: u32,
    limits: &ImageLimits,
    field: &str,
) -> Result<(), ApiError> {
    let pixels = u64::from(width) * u64::from(height);
    if width == 0 || height == 0 {
        return Err(ApiError::invalid(
            field,
            format!("the frame is {width}x{height}"),
        ));
    }
    // The VLM's image processor refuses frames this elongated (Qwen2-VL's `smart_resize`).
    let (long, short) = (width.max(height), width.min(height));
    if long > 200 * short {
        return Err(ApiError::invalid(
            field,
            format!("the frame is {width}x{height}: its aspect ratio is over 200"),
        ));
    }
    if width > limits.max_width || height > limits.max_height || pixels > limits.max_pixels {
        return Err(ApiError::too_large(
            field,
            format!(
                "the frame is {width}x{height} = {pixels} pixels; the limits are {}x{} and {} pixels",
                limits.max_width, limits.max_height, limits.max_pixels
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: ImageLimits = ImageLimits {
        max_bytes: 1 << 20,
        max_width: 1000,
        max_height: 1000,
        max_pixels: 500_000,
    };

    fn png(width: u32, height: u32) -> Vec<u8> {
        let mut out = Vec::new();
        RgbImage::from_pixel(width, height, image::Rgb([10, 200, 30]))
            .write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
            .unwrap();
        out
    }

    /// CRC-32 (IEEE) as PNG chunks use it, bit by bit.
    fn crc32(data: &[u8]) -> u32 {
        let mut crc = !0u32;
        for &byte in data {
            crc ^= u32::from(byte);
            for _ in 0..8 {
                crc = if crc & 1 == 1 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }

    #[test]
    fn decodes_a_real_openlka_frame() {
        let bytes = std::fs::read(
            "../shared/data/openlka-failure-sample/CHEVROLET_SILVERADO/dc7716b32bf25574/0000006c--f420f7aa12/1--2/frame_0000.jpg",
        )
        .unwrap();
        let img = decode_frame(&bytes, &LIMITS, "frame").unwrap();
        assert_eq!(img.dimensions(), (526, 330));
    }

    #[test]
    fn refuses_a_decompression_bomb_from_its_header() {
        // A PNG header claiming 100000x100000 pixels, with no pixel data behind it: the
        // dimensions check must refuse it without attempting the 30 GB decode.
        let mut bomb = png(1, 1);
        bomb[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        bomb[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        // IHDR's CRC covers its type and data (bytes 12..29); fix it so the header is valid.
        let crc = crc32(&bomb[12..29]);
        bomb[29..33].copy_from_slice(&crc.to_be_bytes());
        let err = decode_frame(&bomb, &LIMITS, "frame").unwrap_err();
        assert!(matches!(err, ApiError::TooLarge { .. }), "{err:?}");
        assert!(err.to_string().contains("100000x100000"), "{err}");
    }

    #[test]
    fn refuses_a_frame_too_elongated_for_the_vlm() {
        let err = decode_frame(&png(201, 1), &LIMITS, "frame").unwrap_err();
        assert!(matches!(err, ApiError::Invalid { .. }), "{err:?}");
        assert!(err.to_string().contains("aspect ratio"), "{err}");
        assert!(decode_frame(&png(200, 1), &LIMITS, "frame").is_ok());
    }

    #[test]
    fn refuses_big_small_empty_and_foreign_frames() {
        let err = decode_frame(&png(900, 900), &LIMITS, "frame").unwrap_err();
        assert!(err.to_string().contains("810000"), "{err}");
        let small = ImageLimits {
            max_bytes: 10,
            ..LIMITS
        };
        assert!(matches!(
            decode_frame(&png(8, 8), &small, "frame").unwrap_err(),
            ApiError::TooLarge { .. }
        ));
        assert!(matches!(
            decode_frame(b"", &LIMITS, "frame").unwrap_err(),
            ApiError::Invalid { .. }
        ));
        let gif = b"GIF89a\x01\x00\x01\x00\x00\x00\x00;";
        assert!(decode_frame(gif, &LIMITS, "frame")
            .unwrap_err()
            .to_string()
            .contains("Gif"));
        let mut truncated = png(64, 64);
        truncated.truncate(60);
        let err = decode_frame(&truncated, &LIMITS, "frame").unwrap_err();
        assert!(matches!(err, ApiError::Invalid { .. }), "{err:?}");
    }
}
