//! The Qwen2-VL image processor (also used by Qwen2.5-VL), equal to transformers'
//! `Qwen2VLImageProcessorPil`: convert to RGB → `smart_resize` → PIL bicubic resize on the uint8
//! image → rescale → normalise → temporal duplication → patch flattening.
//!
//! The PIL backend is the reference because it is reproducible to the bit; transformers' default
//! torchvision backend resamples differently (about one grey level on some pixels).

use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use image::{DynamicImage, RgbImage};
use serde::Deserialize;

/// OPENAI_CLIP mean/std, the transformers class defaults (and the hub values), written as
/// transformers writes them; like numpy, we round them to f32.
#[allow(clippy::excessive_precision)]
const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
#[allow(clippy::excessive_precision)]
const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];
/// PIL's `Image.BICUBIC`, the only resampling filter the Qwen2-VL processor uses.
const PIL_BICUBIC: u32 = 3;
/// Above this aspect ratio `smart_resize` refuses the image (transformers raises ValueError).
const MAX_ASPECT_RATIO: f64 = 200.0;

/// `preprocessor_config.json` as transformers reads it. Missing fields take the
/// `Qwen2VLImageProcessor` class defaults, which is what transformers would use.
#[derive(Debug, Clone, PartialEq)]
pub struct PreprocessorConfig {
    pub min_pixels: usize,
    pub max_pixels: usize,
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub merge_size: usize,
    pub image_mean: [f32; 3],
    pub image_std: [f32; 3],
    pub rescale_factor: f64,
    pub do_resize: bool,
    pub do_rescale: bool,
    pub do_normalize: bool,
    pub do_convert_rgb: bool,
}

/// The file's own shape: every field optional, `size` as the transformers 5 dict.
#[derive(Debug, Default, Deserialize)]
struct RawPreprocessorConfig {
    min_pixels: Option<usize>,
    max_pixels: Option<usize>,
    size: Option<SizeDict>,
    patch_size: Option<usize>,
    temporal_patch_size: Option<usize>,
    merge_size: Option<usize>,
    image_mean: Option<Vec<f64>>,
    image_std: Option<Vec<f64>>,
    rescale_factor: Option<f64>,
    resample: Option<u32>,
    do_resize: Option<bool>,
    do_rescale: Option<bool>,
    do_normalize: Option<bool>,
    do_convert_rgb: Option<bool>,
}

#[derive(Debug, Default, Deserialize)]
struct SizeDict {
    shortest_edge: Option<usize>,
    longest_edge: Option<usize>,
    min_pixels: Option<usize>,
    max_pixels: Option<usize>,
}

impl Default for PreprocessorConfig {
    fn default() -> Self {
        Self {
            min_pixels: 56 * 56,
            max_pixels: 28 * 28 * 1280,
            patch_size: 14,
            temporal_patch_size: 2,
            merge_size: 2,
            image_mean: CLIP_MEAN,
            image_std: CLIP_STD,
            rescale_factor: 1.0 / 255.0,
            do_resize: true,
            do_rescale: true,
            do_normalize: true,
            do_convert_rgb: true,
        }
    }
}

/// The processor file transformers 5 writes: sub-processor settings nested by name.
pub const PROCESSOR_CONFIG: &str = "processor_config.json";
/// The image processor's own file (transformers 4.x, and 5.x checkpoints saved the old way).
pub const PREPROCESSOR_CONFIG: &str = "preprocessor_config.json";

impl PreprocessorConfig {
    /// The image processor settings of a checkpoint directory, in transformers 5's order:
    /// the `image_processor` object of `processor_config.json` when there is one (what
    /// `processor.save_pretrained` writes from 5.0 on; it wins over any other file), else
    /// `preprocessor_config.json` (transformers 4.x and LLaMA-Factory exports on it). Given a
    /// file, reads that file, either layout.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        if !path.is_dir() {
            return Self::from_config_file(path);
        }
        let processor = path.join(PROCESSOR_CONFIG);
        if processor.is_file() {
            let text = std::fs::read_to_string(&processor)
                .with_context(|| format!("reading {}", processor.display()))?;
            let value: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("malformed JSON in {}", processor.display()))?;
            if let Some(nested) = value.get("image_processor") {
                return Self::from_value(nested.clone()).with_context(|| {
                    format!("parsing `image_processor` of {}", processor.display())
                });
            }
        }
        let legacy = path.join(PREPROCESSOR_CONFIG);
        if !legacy.is_file() {
            bail!(
                "no image processor config in {}: expected {PROCESSOR_CONFIG} with an \
                 `image_processor` entry, or {PREPROCESSOR_CONFIG}",
                path.display()
            );
        }
        Self::from_config_file(&legacy)
    }

    /// One file: `preprocessor_config.json`, or a `processor_config.json` (its nested
    /// `image_processor`).
    fn from_config_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading image processor config {}", path.display()))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("malformed JSON in {}", path.display()))?;
        let value = match value.get("image_processor") {
            Some(nested) => nested.clone(),
            None if path.file_name().is_some_and(|n| n == PROCESSOR_CONFIG) => {
                bail!("{} has no `image_processor` entry", path.display())
            }
            None => value,
        };
        Self::from_value(value).with_context(|| format!("parsing {}", path.display()))
    }

    fn from_value(value: serde_json::Value) -> Result<Self> {
        let raw: RawPreprocessorConfig =
            serde_json::from_value(value).context("malformed image processor config")?;
        Self::from_raw(raw)
    }

    pub fn from_json(text: &str) -> Result<Self> {
        let raw: RawPreprocessorConfig =
            serde_json::from_str(text).context("malformed preprocessor_config.json")?;
        Self::from_raw(raw)
    }

    fn from_raw(raw: RawPreprocessorConfig) -> Result<Self> {
        let defaults = Self::default();
        // transformers 5: `size` (or the class default) first, then top-level
        // `min_pixels`/`max_pixels` override it.
        let size = raw.size.unwrap_or_default();
        let min_pixels = raw
            .min_pixels
            .or(size.shortest_edge)
            .or(size.min_pixels)
            .unwrap_or(defaults.min_pixels);
        let max_pixels = raw
            .max_pixels
            .or(size.longest_edge)
            .or(size.max_pixels)
            .unwrap_or(defaults.max_pixels);
        if let Some(resample) = raw.resample {
            ensure!(
                resample == PIL_BICUBIC,
                "preprocessor_config.json: resample {resample} is not supported (only 3, bicubic)"
            );
        }
        let cfg = Self {
            min_pixels,
            max_pixels,
            patch_size: raw.patch_size.unwrap_or(defaults.patch_size),
            temporal_patch_size: raw
                .temporal_patch_size
                .unwrap_or(defaults.temporal_patch_size),
            merge_size: raw.merge_size.unwrap_or(defaults.merge_size),
            image_mean: per_channel("image_mean", raw.image_mean)?.unwrap_or(defaults.image_mean),
            image_std: per_channel("image_std", raw.image_std)?.unwrap_or(defaults.image_std),
            rescale_factor: raw.rescale_factor.unwrap_or(defaults.rescale_factor),
            do_resize: raw.do_resize.unwrap_or(true),
            do_rescale: raw.do_rescale.unwrap_or(true),
            do_normalize: raw.do_normalize.unwrap_or(true),
            do_convert_rgb: raw.do_convert_rgb.unwrap_or(true),
        };
        cfg.validate()?;
        Ok(cfg)
    }

    fn validate(&self) -> Result<()> {
        ensure!(
            self.patch_size > 0 && self.merge_size > 0 && self.temporal_patch_size > 0,
            "preprocessor_config.json: patch_size, merge_size and temporal_patch_size must be positive"
        );
        ensure!(
            self.min_pixels <= self.max_pixels,
            "preprocessor_config.json: min_pixels {} > max_pixels {}",
            self.min_pixels,
            self.max_pixels
        );
        ensure!(
            self.image_std.iter().all(|s| *s != 0.0),
            "preprocessor_config.json: image_std has a zero"
        );
        Ok(())
    }

    /// Side of one LLM token in pixels: `patch_size * merge_size` (28 for Qwen2-VL).
    pub fn factor(&self) -> usize {
        self.patch_size * self.merge_size
    }
}

fn per_channel(name: &str, values: Option<Vec<f64>>) -> Result<Option<[f32; 3]>> {
    let Some(values) = values else {
        return Ok(None);
    };
    // numpy casts the Python floats to float32 before using them.
    match values.as_slice() {
        [a, b, c] => Ok(Some([*a as f32, *b as f32, *c as f32])),
        [a] => Ok(Some([*a as f32; 3])),
        _ => bail!(
            "preprocessor_config.json: {name} must have 3 values, got {}",
            values.len()
        ),
    }
}

/// The target `(height, width)`: multiples of `factor`, area within `[min_pixels, max_pixels]`,
/// aspect ratio kept as well as possible. Same arithmetic as transformers (Python floats, and
/// Python's `round`, which rounds half to even).
pub fn smart_resize(
    height: usize,
    width: usize,
    factor: usize,
    min_pixels: usize,
    max_pixels: usize,
) -> Result<(usize, usize)> {
    ensure!(
        height > 0 && width > 0,
        "image has zero size ({width}x{height})"
    );
    let (h, w, f) = (height as f64, width as f64, factor as f64);
    let ratio = h.max(w) / h.min(w);
    ensure!(
        ratio <= MAX_ASPECT_RATIO,
        "absolute aspect ratio must be at most {MAX_ASPECT_RATIO}, got {ratio} ({width}x{height})"
    );
    let mut h_bar = (h / f).round_ties_even() * f;
    let mut w_bar = (w / f).round_ties_even() * f;
    if h_bar * w_bar > max_pixels as f64 {
        let beta = (h * w / max_pixels as f64).sqrt();
        h_bar = f.max((h / beta / f).floor() * f);
        w_bar = f.max((w / beta / f).floor() * f);
    } else if h_bar * w_bar < min_pixels as f64 {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        h_bar = (h * beta / f).ceil() * f;
        w_bar = (w * beta / f).ceil() * f;
    }
    Ok((h_bar as usize, w_bar as usize))
}

/// One image, ready for the vision tower.
#[derive(Debug, Clone)]
pub struct ProcessedImage {
    /// `(grid_t * grid_h * grid_w, C * T * P * P)` row-major: rows in spatial-merge-block order,
    /// columns `[c][t][py][px]` (the Conv3d weight layout).
    pub pixel_values: Vec<f32>,
    /// `[grid_t, grid_h, grid_w]` in patches.
    pub grid_thw: [usize; 3],
}

impl ProcessedImage {
    /// Length of one `pixel_values` row.
    pub fn row_len(&self) -> usize {
        self.pixel_values.len() / self.num_patches().max(1)
    }

    pub fn num_patches(&self) -> usize {
        self.grid_thw.iter().product()
    }
}

#[derive(Debug, Clone)]
pub struct ImageProcessor {
    cfg: PreprocessorConfig,
}

impl ImageProcessor {
    pub fn new(cfg: PreprocessorConfig) -> Self {
        Self { cfg }
    }

    /// The processor of a checkpoint directory (see [`PreprocessorConfig::from_file`]).
    pub fn from_dir(dir: impl AsRef<Path>) -> Result<Self> {
        Ok(Self::new(PreprocessorConfig::from_file(dir)?))
    }

    pub fn config(&self) -> &PreprocessorConfig {
        &self.cfg
    }

    /// LLM tokens for one image: `t * h * w / merge²`.
    pub fn num_image_tokens(&self, grid_thw: [usize; 3]) -> usize {
        grid_thw.iter().product::<usize>() / (self.cfg.merge_size * self.cfg.merge_size)
    }

    /// The size `preprocess` resizes an image of `height x width` to.
    pub fn target_size(&self, height: usize, width: usize) -> Result<(usize, usize)> {
        if !self.cfg.do_resize {
            let f = self.cfg.factor();
            ensure!(
                height > 0 && width > 0,
                "image has zero size ({width}x{height})"
            );
            ensure!(
                height.is_multiple_of(f) && width.is_multiple_of(f),
                "do_resize is false but the image ({width}x{height}) is not a multiple of {f}"
            );
            return Ok((height, width));
        }
        smart_resize(
            height,
            width,
            self.cfg.factor(),
            self.cfg.min_pixels,
            self.cfg.max_pixels,
        )
    }

    /// The uint8 RGB image after conversion and resize, before rescale/normalise.
    pub fn resize(&self, img: &DynamicImage) -> Result<RgbImage> {
        let (height, width) = (img.height() as usize, img.width() as usize);
        let (target_h, target_w) = self.target_size(height, width)?;
        let rgb = to_rgb(img, self.cfg.do_convert_rgb)?;
        Ok(resize_bicubic(&rgb, target_w, target_h))
    }

    pub fn preprocess(&self, img: &DynamicImage) -> Result<ProcessedImage> {
        let resized = self.resize(img)?;
        self.patchify(&resized)
    }

    /// Rescale, normalise and flatten an image already at its target size (both sides multiples
    /// of `patch_size * merge_size`, as `resize` returns them).
    pub fn patchify(&self, img: &RgbImage) -> Result<ProcessedImage> {
        let cfg = &self.cfg;
        let (p, m, t) = (cfg.patch_size, cfg.merge_size, cfg.temporal_patch_size);
        let (width, height) = (img.width() as usize, img.height() as usize);
        let f = cfg.factor();
        ensure!(
            width > 0 && height > 0 && width.is_multiple_of(f) && height.is_multiple_of(f),
            "cannot patchify a {width}x{height} image: both sides must be positive multiples of {f}"
        );
        let (grid_h, grid_w) = (height / p, width / p);
        let table = self.normalisation_table();
        let pixels = img.as_raw();
        let row_len = 3 * t * p * p;
        let mut out = vec![0f32; grid_h * grid_w * row_len];
        let mut rows = out.chunks_exact_mut(row_len);
        // Rows: merge blocks in raster order, then the m×m patches inside a block. Columns:
        // [c][t][py][px]; the temporal slices are copies (one image is one frame, repeated to
        // fill temporal_patch_size).
        for bh in 0..grid_h / m {
            for bw in 0..grid_w / m {
                for ih in 0..m {
                    for iw in 0..m {
                        let (y0, x0) = ((bh * m + ih) * p, (bw * m + iw) * p);
                        let dst = rows.next().expect("one row per patch");
                        let slice = p * p;
                        for c in 0..3 {
                            let first = &mut dst[c * t * slice..(c * t + 1) * slice];
                            for (py, line) in first.chunks_exact_mut(p).enumerate() {
                                let src = ((y0 + py) * width + x0) * 3 + c;
                                for (px, v) in line.iter_mut().enumerate() {
                                    *v = table[c][pixels[src + px * 3] as usize];
                                }
                            }
                            for ti in 1..t {
                                let (done, rest) = dst.split_at_mut((c * t + ti) * slice);
                                rest[..slice]
                                    .copy_from_slice(&done[c * t * slice..(c * t + 1) * slice]);
                            }
                        }
                    }
                }
            }
        }
        Ok(ProcessedImage {
            pixel_values: out,
            grid_thw: [1, grid_h, grid_w],
        })
    }

    /// The normalised value of every uint8 level, per channel, computed as transformers does:
    /// `f32(u8 as f64 * rescale_factor)`, then `(x - mean) / std` in f32.
    fn normalisation_table(&self) -> [[f32; 256]; 3] {
        let cfg = &self.cfg;
        let mut table = [[0f32; 256]; 3];
        for (c, row) in table.iter_mut().enumerate() {
            for (v, out) in row.iter_mut().enumerate() {
                let mut x = if cfg.do_rescale {
                    (v as f64 * cfg.rescale_factor) as f32
                } else {
                    v as f32
                };
                if cfg.do_normalize {
                    x = (x - cfg.image_mean[c]) / cfg.image_std[c];
                }
                *out = x;
            }
        }
        table
    }
}

/// Decodes an image file's bytes (JPEG as PIL decodes it, see [`crate::decode`]); `what` names
/// it in the error.
pub fn decode_image(bytes: &[u8], what: &str) -> Result<DynamicImage> {
    let img = crate::decode::decode_image(bytes)
        .with_context(|| format!("cannot decode image {what}"))?;
    ensure!(
        img.width() > 0 && img.height() > 0,
        "image {what} has zero size ({}x{})",
        img.width(),
        img.height()
    );
    Ok(img)
}

pub fn open_image(path: impl AsRef<Path>) -> Result<DynamicImage> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).with_context(|| format!("reading image {}", path.display()))?;
    decode_image(&bytes, &path.display().to_string())
}

/// RGB uint8 as transformers 5 makes it: an alpha channel is composited onto white.
fn to_rgb(img: &DynamicImage, convert: bool) -> Result<RgbImage> {
    ensure!(
        img.width() > 0 && img.height() > 0,
        "image has zero size ({}x{})",
        img.width(),
        img.height()
    );
    if !img.color().has_alpha() {
        return Ok(img.to_rgb8());
    }
    ensure!(
        convert,
        "image has an alpha channel and do_convert_rgb is false"
    );
    let rgba = img.to_rgba8();
    let mut out = RgbImage::new(rgba.width(), rgba.height());
    for (o, s) in out.pixels_mut().zip(rgba.pixels()) {
        let a = s.0[3] as u32;
        for c in 0..3 {
            o.0[c] = over_white(s.0[c] as u32, a);
        }
    }
    Ok(out)
}

/// PIL `alpha_composite(white, src)` for one channel: `(src*a + 255*(255-a) + 128) / 255` with
/// PIL's shift-divide. Over an opaque white background PIL's SIMD and scalar paths give the same
/// result for every (value, alpha) pair, and so does this.
fn over_white(value: u32, alpha: u32) -> u8 {
    let v = value * alpha + 255 * (255 - alpha) + 128;
    ((v + (v >> 8)) >> 8) as u8
}

// --------------------------------------------------------------------------------------------
// PIL's separable bicubic resample (libImaging/Resample.c), 8 bits per channel.
// --------------------------------------------------------------------------------------------

/// Fixed-point bits of the 8-bit path: 32 - 8 - 2, leaving room for the negative lobes.
const PRECISION_BITS: u32 = 22;

/// Keys' cubic convolution with a = -0.5, PIL's `BICUBIC`.
fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// For each output position: the first input index and its fixed-point weights.
struct Coefficients {
    starts: Vec<usize>,
    weights: Vec<Vec<i32>>,
}

fn coefficients(in_size: usize, out_size: usize) -> Coefficients {
    const SUPPORT: f64 = 2.0;
    let scale = in_size as f64 / out_size as f64;
    // Downscaling widens the filter, so every input pixel contributes (antialiasing).
    let filter_scale = scale.max(1.0);
    let support = SUPPORT * filter_scale;
    let mut starts = Vec::with_capacity(out_size);
    let mut weights = Vec::with_capacity(out_size);
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        // C's (int) truncates toward zero; the values are clamped right after.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let raw: Vec<f64> = (xmin..xmax)
            .map(|x| bicubic((x as f64 - center + 0.5) / filter_scale))
            .collect();
        let total: f64 = raw.iter().sum();
        let fixed = raw
            .iter()
            .map(|w| {
                let w = if total != 0.0 { w / total } else { *w };
                to_fixed(w)
            })
            .collect();
        starts.push(xmin);
        weights.push(fixed);
    }
    Coefficients { starts, weights }
}

fn to_fixed(w: f64) -> i32 {
    let scaled = w * (1u32 << PRECISION_BITS) as f64;
    if w < 0.0 {
        (scaled - 0.5) as i32
    } else {
        (scaled + 0.5) as i32
    }
}

/// The accumulators start at one half, so the final shift rounds.
const HALF: i32 = 1 << (PRECISION_BITS - 1);

/// Drops the fixed-point fraction and clips to 0..=255.
fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// `PIL.Image.resize((width, height), BICUBIC)` on an RGB uint8 image, bit for bit. Two separable
/// passes, each rounding to uint8; a pass whose size is unchanged is skipped, and an unchanged
/// image is copied.
pub fn resize_bicubic(img: &RgbImage, width: usize, height: usize) -> RgbImage {
    let (in_w, in_h) = (img.width() as usize, img.height() as usize);
    let horizontal = |im: &RgbImage| {
        if im.width() as usize == width {
            im.clone()
        } else {
            resample_horizontal(im, width)
        }
    };
    let vertical = |im: &RgbImage| {
        if im.height() as usize == height {
            im.clone()
        } else {
            resample_vertical(im, height)
        }
    };
    // The intermediate image is rounded to uint8, so the pass order changes the result. Pillow
    // 13 (the reference) runs the vertical pass first when it shrinks the height by more than
    // twice what the horizontal pass takes off the width, and horizontally first otherwise (as
    // Pillow <= 12 always does). Rule measured against Pillow 13.0.0 on random sizes, including
    // the boundary, with no mismatch.
    let shrinks_height_more =
        height < in_h && (in_h - height) as i64 > 2 * (in_w as i64 - width as i64);
    if shrinks_height_more {
        horizontal(&vertical(img))
    } else {
        vertical(&horizontal(img))
    }
}

fn resample_horizontal(img: &RgbImage, width: usize) -> RgbImage {
    let (in_w, rows) = (img.width() as usize, img.height() as usize);
    let coeffs = coefficients(in_w, width);
    let mut out = vec![0u8; rows * width * 3];
    for (src_row, out_row) in img
        .as_raw()
        .chunks_exact(in_w * 3)
        .zip(out.chunks_exact_mut(width * 3))
    {
        for (xx, px) in out_row.chunks_exact_mut(3).enumerate() {
            let (start, weights) = (coeffs.starts[xx], &coeffs.weights[xx]);
            let taps = &src_row[start * 3..(start + weights.len()) * 3];
            let mut acc = [HALF; 3];
            for (tap, &w) in taps.chunks_exact(3).zip(weights) {
                for c in 0..3 {
                    acc[c] += tap[c] as i32 * w;
                }
            }
            for c in 0..3 {
                px[c] = clip8(acc[c]);
            }
        }
    }
    RgbImage::from_raw(width as u32, rows as u32, out).expect("buffer size matches the image size")
}

fn resample_vertical(img: &RgbImage, height: usize) -> RgbImage {
    let (cols, in_h) = (img.width() as usize, img.height() as usize);
    let coeffs = coefficients(in_h, height);
    let src = img.as_raw();
    let line = cols * 3;
    let mut out = vec![0u8; height * line];
    // Whole input rows times one weight each, accumulated: same integer sums as PIL's
    // per-pixel loop, in memory order.
    let mut acc = vec![0i32; line];
    for (yy, out_row) in out.chunks_exact_mut(line).enumerate() {
        let (start, weights) = (coeffs.starts[yy], &coeffs.weights[yy]);
        acc.fill(HALF);
        for (k, &w) in weights.iter().enumerate() {
            let row = &src[(start + k) * line..(start + k + 1) * line];
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += v as i32 * w;
            }
        }
        for (o, &a) in out_row.iter_mut().zip(&acc) {
            *o = clip8(a);
        }
    }
    RgbImage::from_raw(cols as u32, height as u32, out).expect("buffer size matches the image size")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smart_resize_matches_transformers() {
        let hub_max = 16384 * 28 * 28;
        // Banker's rounding: round(1.5) = 2, round(2.5) = 2, round(3.5) = 4.
        assert_eq!(smart_resize(42, 70, 28, 3136, hub_max).unwrap(), (56, 56));
        assert_eq!(smart_resize(70, 98, 28, 3136, hub_max).unwrap(), (56, 112));
        // min_pixels branch fixes a zero height (no max(factor, ·) there).
        assert_eq!(
            smart_resize(10, 2000, 28, 3136, hub_max).unwrap(),
            (28, 812)
        );
        assert_eq!(
            smart_resize(1080, 1920, 28, 3136, hub_max).unwrap(),
            (1092, 1932)
        );
        // max_pixels branch with the class default.
        assert_eq!(
            smart_resize(1080, 1920, 28, 3136, 1003520).unwrap(),
            (728, 1316)
        );
    }

    #[test]
    fn smart_resize_rejects_bad_sizes() {
        let err = smart_resize(10, 2001, 28, 3136, 1003520).unwrap_err();
        assert!(err.to_string().contains("aspect ratio"), "{err}");
        assert!(smart_resize(0, 10, 28, 3136, 1003520).is_err());
    }

    #[test]
    fn config_size_dict_and_overrides() {
        let cfg = PreprocessorConfig::from_json(
            r#"{"size": {"shortest_edge": 100, "longest_edge": 5000}, "max_pixels": 9000}"#,
        )
        .unwrap();
        assert_eq!((cfg.min_pixels, cfg.max_pixels), (100, 9000));
        let cfg = PreprocessorConfig::from_json("{}").unwrap();
        assert_eq!(cfg, PreprocessorConfig::default());
        assert!(PreprocessorConfig::from_json(r#"{"image_mean": [0.5, 0.5]}"#).is_err());
        assert!(PreprocessorConfig::from_json(r#"{"resample": 2}"#).is_err());
        assert!(PreprocessorConfig::from_json("not json").is_err());
    }

    #[test]
    fn bicubic_weights_sum_to_one_in_fixed_point() {
        for (i, o) in [(526, 196), (330, 112), (84, 168), (5, 3)] {
            let c = coefficients(i, o);
            for w in &c.weights {
                let sum: i64 = w.iter().map(|&x| x as i64).sum();
                assert!(
                    (sum - (1 << PRECISION_BITS)).abs() <= w.len() as i64,
                    "{i}->{o}: {sum}"
                );
            }
        }
    }

    #[test]
    fn over_white_endpoints() {
        assert_eq!(over_white(0, 0), 255);
        assert_eq!(over_white(17, 255), 17);
        assert_eq!(over_white(0, 128), 127);
    }
}
