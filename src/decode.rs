//! Frames decoded exactly as the reference pipelines decode them.
//!
//! The VLM was fine-tuned on frames PIL decoded, and the public LaneNet reads frames with
//! OpenCV; both decode JPEG with libjpeg-turbo (accurate integer IDCT, fancy upsampling). The
//! `image` crate's own JPEG decoder differs from it by a few grey levels, enough to move mask
//! pixels and the alert probability, so JPEG goes through libjpeg-turbo's TurboJPEG API here
//! (linked statically; `tests/decode_jpeg.rs` holds it bit-exact to PIL and OpenCV on every
//! JPEG of the shared sample). PNG and everything else stay with the `image` crate.
//!
//! Size checks come first: [`jpeg_dimensions`] reads the header alone, so a caller can refuse
//! a small file that claims a huge image before any pixel buffer is allocated.

use std::ffi::{c_char, c_int, c_uchar, c_ulong, c_void, CStr};

use anyhow::{bail, Context, Result};
use image::{DynamicImage, RgbImage};

/// The TurboJPEG 2.x API (also in 3.x), as far as decoding to RGB needs it.
mod ffi {
    use super::*;

    pub type Handle = *mut c_void;
    /// `TJPF_RGB`: packed R, G, B bytes.
    pub const PIXEL_FORMAT_RGB: c_int = 0;
    /// `TJERR_WARNING`: the data had a recoverable problem; the image was decoded.
    pub const ERROR_WARNING: c_int = 0;
    /// `TJCS_CMYK`, `TJCS_YCCK`: four-channel JPEGs TurboJPEG cannot convert to RGB.
    pub const COLORSPACE_CMYK: c_int = 3;
    pub const COLORSPACE_YCCK: c_int = 4;

    #[link(name = "turbojpeg", kind = "static")]
    extern "C" {
        pub fn tjInitDecompress() -> Handle;
        pub fn tjDecompressHeader3(
            handle: Handle,
            jpeg: *const c_uchar,
            size: c_ulong,
            width: *mut c_int,
            height: *mut c_int,
            subsampling: *mut c_int,
            colorspace: *mut c_int,
        ) -> c_int;
        pub fn tjDecompress2(
            handle: Handle,
            jpeg: *const c_uchar,
            size: c_ulong,
            dst: *mut c_uchar,
            width: c_int,
            pitch: c_int,
            height: c_int,
            pixel_format: c_int,
            flags: c_int,
        ) -> c_int;
        pub fn tjGetErrorStr2(handle: Handle) -> *mut c_char;
        pub fn tjGetErrorCode(handle: Handle) -> c_int;
        pub fn tjDestroy(handle: Handle) -> c_int;
    }
}

/// One TurboJPEG decompressor, destroyed on drop.
struct Decompressor(ffi::Handle);

impl Decompressor {
    fn new() -> Result<Self> {
        // SAFETY: no arguments; a null result is checked.
        let handle = unsafe { ffi::tjInitDecompress() };
        if handle.is_null() {
            bail!("libjpeg-turbo: cannot create a decompressor");
        }
        Ok(Self(handle))
    }

    fn error(&self) -> String {
        // SAFETY: the handle is live; TurboJPEG returns a NUL-terminated string it owns.
        unsafe { CStr::from_ptr(ffi::tjGetErrorStr2(self.0)) }
            .to_string_lossy()
            .into_owned()
    }

    /// (width, height, colorspace) from the header.
    fn header(&self, jpeg: &[u8]) -> Result<(u32, u32, c_int)> {
        let (mut w, mut h, mut sub, mut cs) = (0, 0, 0, 0);
        // SAFETY: `jpeg` is a live slice of the length passed; the out-pointers are locals.
        let rc = unsafe {
            ffi::tjDecompressHeader3(
                self.0,
                jpeg.as_ptr(),
                jpeg.len() as c_ulong,
                &mut w,
                &mut h,
                &mut sub,
                &mut cs,
            )
        };
        if rc != 0 {
            bail!("the JPEG header cannot be read: {}", self.error());
        }
        Ok((w as u32, h as u32, cs))
    }
}

impl Drop for Decompressor {
    fn drop(&mut self) {
        // SAFETY: the handle came from tjInitDecompress and is destroyed once.
        unsafe { ffi::tjDestroy(self.0) };
    }
}

/// Whether `bytes` start like a JPEG (the SOI marker).
pub fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xFF, 0xD8, 0xFF])
}

/// A JPEG's width and height, from its header alone.
pub fn jpeg_dimensions(jpeg: &[u8]) -> Result<(u32, u32)> {
    let (w, h, _) = Decompressor::new()?.header(jpeg)?;
    Ok((w, h))
}

/// Decodes a JPEG to RGB as PIL's `Image.open(p).convert("RGB")` and OpenCV's `imread` (as
/// RGB) do, refusing an image of more than `max_pixels` before allocating it. Greyscale JPEGs
/// come out with R = G = B, as PIL's conversion gives. CMYK/YCCK JPEGs, which TurboJPEG does
/// not convert to RGB, fall back to the `image` crate.
pub fn decode_jpeg(jpeg: &[u8], max_pixels: u64) -> Result<RgbImage> {
    let decompressor = Decompressor::new()?;
    let (width, height, colorspace) = decompressor.header(jpeg)?;
    let pixels = u64::from(width) * u64::from(height);
    if width == 0 || height == 0 || pixels > max_pixels {
        bail!("the JPEG is {width}x{height}; at most {max_pixels} pixels are decoded");
    }
    if colorspace == ffi::COLORSPACE_CMYK || colorspace == ffi::COLORSPACE_YCCK {
        return Ok(
            image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)
                .context("the CMYK JPEG cannot be decoded")?
                .to_rgb8(),
        );
    }
    let mut rgb = vec![0u8; pixels as usize * 3];
    // SAFETY: `rgb` holds exactly width*height*3 bytes, the pitch TurboJPEG writes with
    // (pitch = width * 3, pixel format RGB); `jpeg` is a live slice of the length passed.
    let rc = unsafe {
        ffi::tjDecompress2(
            decompressor.0,
            jpeg.as_ptr(),
            jpeg.len() as c_ulong,
            rgb.as_mut_ptr(),
            width as c_int,
            (width * 3) as c_int,
            height as c_int,
            ffi::PIXEL_FORMAT_RGB,
            0,
        )
    };
    // A warning (say, stray bytes between markers) still decodes the image, and PIL and
    // OpenCV accept it too. (TurboJPEG 2.x reports a fatal error that follows a warning as a
    // warning too; the service refuses truncated uploads, the likely such case, before this.)
    // SAFETY: the handle is live.
    if rc != 0 && unsafe { ffi::tjGetErrorCode(decompressor.0) } != ffi::ERROR_WARNING {
        bail!("the JPEG cannot be decoded: {}", decompressor.error());
    }
    RgbImage::from_raw(width, height, rgb).context("JPEG buffer of the wrong size")
}

/// Any supported image, with no size limit (for files the operator chose: datasets, command
/// line arguments; the service checks sizes itself, header first): JPEG through libjpeg-turbo
/// (as RGB), the rest through `image` (keeping its channels, so callers see PNG alpha).
pub fn decode_image(bytes: &[u8]) -> Result<DynamicImage> {
    if is_jpeg(bytes) {
        return Ok(DynamicImage::ImageRgb8(decode_jpeg(bytes, u64::MAX)?));
    }
    Ok(image::load_from_memory(bytes)?)
}

/// [`decode_image`] of a file; errors name the file.
pub fn open_image(path: &std::path::Path) -> Result<DynamicImage> {
    std::fs::read(path)
        .map_err(anyhow::Error::from)
        .and_then(|bytes| decode_image(&bytes))
        .with_context(|| format!("reading image {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn encode_jpeg(img: &RgbImage) -> Vec<u8> {
        let mut out = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut out),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        out
    }

    #[test]
    fn reads_the_header_then_decodes() {
        let img = RgbImage::from_fn(33, 17, |x, y| image::Rgb([x as u8 * 7, y as u8 * 13, 90]));
        let jpeg = encode_jpeg(&img);
        assert!(is_jpeg(&jpeg));
        assert_eq!(jpeg_dimensions(&jpeg).unwrap(), (33, 17));
        let decoded = decode_jpeg(&jpeg, 33 * 17).unwrap();
        assert_eq!(decoded.dimensions(), (33, 17));
        // Lossy, but close to what was encoded.
        let worst = decoded
            .as_raw()
            .iter()
            .zip(img.as_raw())
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        assert!(worst < 40, "{worst}");
    }

    #[test]
    fn refuses_before_decoding_and_names_broken_data() {
        let jpeg = encode_jpeg(&RgbImage::new(40, 30));
        let err = format!("{:#}", decode_jpeg(&jpeg, 40 * 30 - 1).unwrap_err());
        assert!(err.contains("40x30"), "{err}");
        let err = format!(
            "{:#}",
            decode_jpeg(b"\xFF\xD8\xFFnot really", 100).unwrap_err()
        );
        assert!(err.contains("header"), "{err}");
        assert!(decode_image(b"neither").is_err());
    }
}
