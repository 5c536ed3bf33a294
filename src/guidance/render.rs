//! The two guidance images the VLM reads, in two styles.
//!
//! - [`Style::Plain`]: the 512x256 mask (0 → black, lane → white) and instance image.
//! - [`Style::OpenLka`]: the dataset's figures, i.e. what the public test script shows through
//!   matplotlib at its defaults: 640x480 white, the 512x256 image drawn at 0.96875 scale into the
//!   box x ∈ [80, 576), y ∈ [118.4, 366.4), axes, ticks and labels. The static chrome comes from
//!   two renders of that figure made once by `tools/lanenet/render_chrome.py` (content all black
//!   and all white); their difference is each pixel's content weight, so a figure is
//!   `black + (white - black) / 255 * content`, with the content resampled by a Hann window
//!   (matplotlib's default "antialiased" interpolation for this slight downscale).
//!
//! The instance image is the public `minmax_scale` per embedding channel over the frame, cast to
//! uint8 by truncation, shown as RGB = channels (2, 1, 0).

use std::sync::OnceLock;

use anyhow::{bail, Context, Result};
use image::{codecs::jpeg::JpegEncoder, RgbImage};

use super::{Guidance, INPUT_HEIGHT, INPUT_WIDTH};

/// How guidance images are drawn.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Style {
    /// The OpenLKA dataset's 640x480 matplotlib figures (what fine-tuned LKAlert models saw).
    #[value(name = "openlka")]
    #[serde(rename = "openlka")]
    OpenLka,
    /// The bare 512x256 images.
    Plain,
}

/// `(binary image, instance image)` of one frame in `style`.
pub fn render(guidance: &Guidance, style: Style) -> Result<(RgbImage, RgbImage)> {
    let binary = binary_image(&guidance.binary)?;
    let instance = instance_image(&guidance.embedding, guidance.embedding_dims)?;
    Ok(match style {
        Style::Plain => (binary, instance),
        Style::OpenLka => (openlka_figure(&binary)?, openlka_figure(&instance)?),
    })
}

/// The 0/1 mask as matplotlib's auto-scaled grey map shows `mask * 255`: 0 black, 1 white.
pub fn binary_image(mask: &[u8]) -> Result<RgbImage> {
    if mask.len() != INPUT_WIDTH * INPUT_HEIGHT {
        bail!("render: mask has {} pixels, expected 512x256", mask.len());
    }
    let raw = mask
        .iter()
        .flat_map(|&m| [if m != 0 { 255 } else { 0 }; 3])
        .collect();
    Ok(RgbImage::from_raw(INPUT_WIDTH as u32, INPUT_HEIGHT as u32, raw).expect("size checked"))
}

/// Per-channel min–max to [0, 255] in float32 as `minmax_scale` does, truncated to uint8,
/// RGB = channels (2, 1, 0). A constant channel (NaN in the public code) is drawn as 0.
pub fn instance_image(embedding: &[f32], dims: usize) -> Result<RgbImage> {
    let n = INPUT_WIDTH * INPUT_HEIGHT;
    if dims < 3 || embedding.len() != n * dims {
        bail!(
            "render: embedding has {} values, expected 512x256x{dims} with at least 3 channels",
            embedding.len()
        );
    }
    let scaled: Vec<Vec<u8>> = (0..3)
        .map(|c| {
            let channel = || embedding.iter().skip(c).step_by(dims).copied();
            let (lo, hi) = channel().fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), v| {
                (l.min(v), h.max(v))
            });
            let range = hi - lo;
            channel()
                .map(|v| {
                    if range > 0.0 {
                        ((v - lo) * 255.0 / range) as u8
                    } else {
                        0
                    }
                })
                .collect()
        })
        .collect();
    let raw = (0..n)
        .flat_map(|i| [scaled[2][i], scaled[1][i], scaled[0][i]])
        .collect();
    Ok(RgbImage::from_raw(INPUT_WIDTH as u32, INPUT_HEIGHT as u32, raw).expect("size checked"))
}

const FIGURE_WIDTH: usize = 640;
const FIGURE_HEIGHT: usize = 480;
/// The axes box: left and top edges in figure pixels (top-left origin), and the image scale.
const BOX_LEFT: f64 = 80.0;
const BOX_TOP: f64 = 118.4;
const SCALE: f64 = 496.0 / 512.0;

/// Chrome renders and precomputed resampling taps, built once.
struct Figure {
    black: Vec<u8>,
    weight: Vec<f32>,
    columns: Vec<Taps>,
    rows: Vec<Taps>,
}

/// Source indices and normalised weights for one figure column or row (empty outside the box).
#[derive(Default, Clone)]
struct Taps {
    index: Vec<usize>,
    weight: Vec<f32>,
}

fn decode_rgb(png: &[u8], name: &str) -> Result<Vec<u8>> {
    let img = image::load_from_memory(png)
        .with_context(|| format!("decoding chrome {name}"))?
        .to_rgb8();
    if img.dimensions() != (FIGURE_WIDTH as u32, FIGURE_HEIGHT as u32) {
        bail!("chrome {name} is {:?}, expected 640x480", img.dimensions());
    }
    Ok(img.into_raw())
}

/// Hann-window taps for figure pixels `0..len` mapping onto `size` source pixels.
fn axis_taps(len: usize, origin: f64, size: usize) -> Vec<Taps> {
    // Downscaling widens the filter by 1 / SCALE in source pixels.
    let radius = 1.0 / SCALE;
    (0..len)
        .map(|p| {
            let src = (p as f64 + 0.5 - origin) / SCALE - 0.5;
            if src < -1.0 || src > size as f64 {
                return Taps::default();
            }
            let (lo, hi) = (
                (src - radius).ceil().max(0.0) as usize,
                ((src + radius).floor() as usize).min(size - 1),
            );
            let mut taps = Taps::default();
            for i in lo..=hi {
                let w = 0.5 + 0.5 * (std::f64::consts::PI * (i as f64 - src) * SCALE).cos();
                taps.index.push(i);
                taps.weight.push(w as f32);
            }
            let total: f32 = taps.weight.iter().sum();
            taps.weight.iter_mut().for_each(|w| *w /= total);
            taps
        })
        .collect()
}

fn figure() -> Result<&'static Figure> {
    static FIGURE: OnceLock<std::result::Result<Figure, String>> = OnceLock::new();
    let built = FIGURE.get_or_init(|| {
        let build = || -> Result<Figure> {
            let black = decode_rgb(include_bytes!("assets/openlka_chrome_black.png"), "black")?;
            let white = decode_rgb(include_bytes!("assets/openlka_chrome_white.png"), "white")?;
            let weight = black
                .iter()
                .zip(&white)
                .map(|(&b, &w)| (w as f32 - b as f32) / 255.0)
                .collect();
            let columns = axis_taps(FIGURE_WIDTH, BOX_LEFT, INPUT_WIDTH);
            let rows = axis_taps(FIGURE_HEIGHT, BOX_TOP, INPUT_HEIGHT);
            Ok(Figure {
                black,
                weight,
                columns,
                rows,
            })
        };
        build().map_err(|e| format!("{e:#}"))
    });
    built
        .as_ref()
        .map_err(|e| anyhow::anyhow!("OpenLKA figure chrome: {e}"))
}

/// Draws a 512x256 image into the OpenLKA figure (640x480).
pub fn openlka_figure(content: &RgbImage) -> Result<RgbImage> {
    if content.dimensions() != (INPUT_WIDTH as u32, INPUT_HEIGHT as u32) {
        bail!(
            "render: content is {:?}, expected 512x256",
            content.dimensions()
        );
    }
    let fig = figure()?;
    let mut out = fig.black.clone();
    let src = content.as_raw();
    // Horizontal pass over every source row once, then the vertical pass per figure row.
    let mut horizontal = vec![0f32; INPUT_HEIGHT * FIGURE_WIDTH * 3];
    for y in 0..INPUT_HEIGHT {
        for (x, taps) in fig.columns.iter().enumerate() {
            for (&i, &w) in taps.index.iter().zip(&taps.weight) {
                for c in 0..3 {
                    horizontal[(y * FIGURE_WIDTH + x) * 3 + c] +=
                        w * src[(y * INPUT_WIDTH + i) * 3 + c] as f32;
                }
            }
        }
    }
    for (y, taps) in fig.rows.iter().enumerate() {
        if taps.index.is_empty() {
            continue;
        }
        for x in 0..FIGURE_WIDTH {
            let p = (y * FIGURE_WIDTH + x) * 3;
            if fig.weight[p] == 0.0 && fig.weight[p + 1] == 0.0 && fig.weight[p + 2] == 0.0 {
                continue;
            }
            for c in 0..3 {
                let v: f32 = taps
                    .index
                    .iter()
                    .zip(&taps.weight)
                    .map(|(&i, &w)| w * horizontal[(i * FIGURE_WIDTH + x) * 3 + c])
                    .sum();
                out[p + c] = (fig.black[p + c] as f32 + fig.weight[p + c] * v)
                    .round()
                    .clamp(0.0, 255.0) as u8;
            }
        }
    }
    Ok(RgbImage::from_raw(FIGURE_WIDTH as u32, FIGURE_HEIGHT as u32, out).expect("figure size"))
}

/// JPEG at quality 75, as the dataset's figures were saved.
pub fn encode_jpeg_q75(img: &RgbImage) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    JpegEncoder::new_with_quality(&mut bytes, 75)
        .encode_image(img)
        .context("encoding JPEG")?;
    Ok(bytes)
}
