//! The public LaneNet's outputs as the OpenLKA sample stores them, read back: the teacher that
//! the project's own LaneNet weights are distilled from, and the yardstick they are scored by.
//!
//! The sample keeps, for each frame, the public LaneNet's binary mask and instance embedding as
//! 640x480 matplotlib figures (see [`super::render`], which draws the same figures): the 512x256
//! image scaled by 0.96875 into the axes box x ∈ [80, 576), y ∈ [118.4, 366.4), then saved as
//! JPEG. Reading a figure back samples the box at each mask pixel's centre, bilinearly (the
//! inverse of the box mapping); the binary figure is then thresholded at mid-grey. The round
//! trip (matplotlib's Hann resampling, JPEG) blurs edges by about a pixel, which is why
//! [`lane_f1`] scores masks with a pixel tolerance.
//!
//! The instance figure shows embedding channels (2, 1, 0) as RGB, each min–max scaled over the
//! frame. The post-process standardises each feature before clustering, which undoes any
//! per-channel affine scaling, so clustering the recovered colours finds the lanes the teacher's
//! first three channels separate ([`teacher_guidance`]).

use anyhow::{bail, Result};
use image::RgbImage;

use super::postprocess::PostprocessConfig;
use super::{Guidance, INPUT_HEIGHT, INPUT_WIDTH};

const FIGURE_WIDTH: u32 = 640;
const FIGURE_HEIGHT: u32 = 480;
const BOX_LEFT: f32 = 80.0;
const BOX_TOP: f32 = 118.4;
const SCALE: f32 = 496.0 / 512.0;

fn check_figure(figure: &RgbImage) -> Result<()> {
    if figure.dimensions() != (FIGURE_WIDTH, FIGURE_HEIGHT) {
        bail!(
            "an OpenLKA guidance figure is 640x480, this one is {:?}",
            figure.dimensions()
        );
    }
    Ok(())
}

/// The figure's box sampled at every 512x256 pixel centre: RGB, row-major, as f32 in [0, 255].
fn sample_box(figure: &RgbImage) -> Vec<[f32; 3]> {
    let (fw, fh) = (FIGURE_WIDTH as usize, FIGURE_HEIGHT as usize);
    let raw = figure.as_raw();
    let at = |x: usize, y: usize, c: usize| raw[(y * fw + x) * 3 + c] as f32;
    // Continuous figure coordinate of a mask pixel's centre, then pixel-index space (centres at
    // integer + 0.5), split into the two neighbours and their weights.
    let taps = |i: usize, origin: f32, len: usize| {
        let s = origin + SCALE * (i as f32 + 0.5) - 0.5;
        let lo = s.floor().clamp(0.0, (len - 1) as f32) as usize;
        let hi = (lo + 1).min(len - 1);
        (lo, hi, s - s.floor())
    };
    let columns: Vec<_> = (0..INPUT_WIDTH).map(|u| taps(u, BOX_LEFT, fw)).collect();
    let mut out = Vec::with_capacity(INPUT_WIDTH * INPUT_HEIGHT);
    for v in 0..INPUT_HEIGHT {
        let (y0, y1, fy) = taps(v, BOX_TOP, fh);
        for &(x0, x1, fx) in &columns {
            let mut px = [0f32; 3];
            for (c, p) in px.iter_mut().enumerate() {
                let top = at(x0, y0, c) * (1.0 - fx) + at(x1, y0, c) * fx;
                let bottom = at(x0, y1, c) * (1.0 - fx) + at(x1, y1, c) * fx;
                *p = top * (1.0 - fy) + bottom * fy;
            }
            out.push(px);
        }
    }
    out
}

/// The 512x256 image a figure shows, as an image (rounded to 8 bits).
pub fn recover_image(figure: &RgbImage) -> Result<RgbImage> {
    check_figure(figure)?;
    let raw = sample_box(figure)
        .iter()
        .flat_map(|p| p.map(|v| v.round().clamp(0.0, 255.0) as u8))
        .collect();
    Ok(RgbImage::from_raw(INPUT_WIDTH as u32, INPUT_HEIGHT as u32, raw).expect("512x256x3"))
}

/// The 0/1 lane mask (512x256, row-major) drawn in a binary figure.
pub fn recover_binary(figure: &RgbImage) -> Result<Vec<u8>> {
    check_figure(figure)?;
    Ok(sample_box(figure)
        .iter()
        .map(|p| u8::from((p[0] + p[1] + p[2]) / 3.0 > 127.0))
        .collect())
}

/// The embedding channels 0, 1, 2 drawn in an instance figure (HWC, 3 values per pixel, in the
/// figure's 0–255 scale).
pub fn recover_embedding(figure: &RgbImage) -> Result<Vec<f32>> {
    check_figure(figure)?;
    // Displayed RGB = channels (2, 1, 0).
    Ok(sample_box(figure)
        .iter()
        .flat_map(|p| [p[2], p[1], p[0]])
        .collect())
}

/// The teacher's guidance for a frame from its two figures: its mask, its first three
/// embedding channels, and the service's post-process over them (lane count, per-side numbers).
pub fn teacher_guidance(
    binary_figure: &RgbImage,
    instance_figure: &RgbImage,
    cfg: &PostprocessConfig,
) -> Result<Guidance> {
    Guidance::new(
        recover_binary(binary_figure)?,
        recover_embedding(instance_figure)?,
        3,
        cfg,
    )
}

/// Pixel precision, recall and F1 of a predicted 0/1 mask against a reference one, where a
/// pixel counts as matched when the other mask has a lane pixel within `tolerance` pixels
/// (Euclidean). Two empty masks agree (F1 1); one empty against a non-empty one scores 0.
pub fn lane_f1(
    predicted: &[u8],
    reference: &[u8],
    width: usize,
    height: usize,
    tolerance: usize,
) -> Result<MaskScore> {
    if predicted.len() != width * height || reference.len() != width * height {
        bail!("lane_f1: masks must both be {width}x{height}");
    }
    let near_reference = dilate_disc(reference, width, height, tolerance);
    let near_predicted = dilate_disc(predicted, width, height, tolerance);
    let count = |mask: &[u8]| mask.iter().filter(|&&m| m != 0).count();
    let matched = |mask: &[u8], near: &[u8]| {
        mask.iter()
            .zip(near)
            .filter(|(&m, &n)| m != 0 && n != 0)
            .count()
    };
    let (n_pred, n_ref) = (count(predicted), count(reference));
    let precision = ratio(matched(predicted, &near_reference), n_pred);
    let recall = ratio(matched(reference, &near_predicted), n_ref);
    let f1 = match (n_pred, n_ref) {
        (0, 0) => 1.0,
        _ if precision + recall == 0.0 => 0.0,
        _ => 2.0 * precision * recall / (precision + recall),
    };
    Ok(MaskScore {
        precision,
        recall,
        f1,
    })
}

/// The share of `masks` (0/1, all one size) that mark each pixel: a lane prior.
pub fn lane_prior(masks: &[&[u8]]) -> Result<Vec<f32>> {
    let Some(first) = masks.first() else {
        bail!("lane_prior: no masks");
    };
    let mut share = vec![0f32; first.len()];
    for mask in masks {
        if mask.len() != share.len() {
            bail!(
                "lane_prior: masks of {} and {} pixels",
                share.len(),
                mask.len()
            );
        }
        for (s, &m) in share.iter_mut().zip(mask.iter()) {
            *s += f32::from(u8::from(m != 0));
        }
    }
    let n = masks.len() as f32;
    share.iter_mut().for_each(|s| *s /= n);
    Ok(share)
}

/// The pixels whose share is at least `threshold`, as a 0/1 mask.
pub fn prior_mask(share: &[f32], threshold: f32) -> Vec<u8> {
    share.iter().map(|&s| u8::from(s >= threshold)).collect()
}

/// [`lane_f1`]'s result.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct MaskScore {
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 {
        1.0
    } else {
        a as f64 / b as f64
    }
}

/// Every pixel within Euclidean distance `radius` of a set pixel.
fn dilate_disc(mask: &[u8], width: usize, height: usize, radius: usize) -> Vec<u8> {
    let r = radius as isize;
    let offsets: Vec<(isize, isize)> = (-r..=r)
        .flat_map(|dy| (-r..=r).map(move |dx| (dx, dy)))
        .filter(|(dx, dy)| dx * dx + dy * dy <= r * r)
        .collect();
    let mut out = vec![0u8; mask.len()];
    for y in 0..height as isize {
        for x in 0..width as isize {
            if mask[(y * width as isize + x) as usize] == 0 {
                continue;
            }
            for &(dx, dy) in &offsets {
                let (nx, ny) = (x + dx, y + dy);
                if nx >= 0 && ny >= 0 && nx < width as isize && ny < height as isize {
                    out[(ny * width as isize + nx) as usize] = 1;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::guidance::render::{binary_image, encode_jpeg_q75, instance_image, openlka_figure};

    const W: usize = INPUT_WIDTH;
    const H: usize = INPUT_HEIGHT;

    /// Two slanted lane strokes, 8 px wide (over the public post-process's 1000 pixels a lane),
    /// like a road's left and right lines.
    fn lane_mask() -> Vec<u8> {
        let mut mask = vec![0u8; W * H];
        for y in 100..H {
            let t = (y - 100) as f32;
            for x0 in [200.0 - 0.8 * t, 300.0 + 0.8 * t] {
                for dx in 0..8 {
                    let x = x0 as isize + dx;
                    if (0..W as isize).contains(&x) {
                        mask[y * W + x as usize] = 1;
                    }
                }
            }
        }
        mask
    }

    fn jpeg_round_trip(img: &RgbImage) -> RgbImage {
        let bytes = encode_jpeg_q75(img).unwrap();
        image::load_from_memory(&bytes).unwrap().to_rgb8()
    }

    #[test]
    fn a_rendered_mask_is_recovered_within_the_figures_blur() {
        let mask = lane_mask();
        let figure = jpeg_round_trip(&openlka_figure(&binary_image(&mask).unwrap()).unwrap());
        let recovered = recover_binary(&figure).unwrap();
        let exact = mask.iter().zip(&recovered).filter(|(a, b)| a == b).count();
        assert!(
            exact as f64 / mask.len() as f64 > 0.995,
            "{exact} of {} pixels agree",
            mask.len()
        );
        let score = lane_f1(&recovered, &mask, W, H, 1).unwrap();
        assert!(score.f1 > 0.97, "{score:?}");
        // Without the 1-px tolerance the edges' blur shows.
        assert!(lane_f1(&recovered, &mask, W, H, 0).unwrap().f1 < score.f1);
    }

    #[test]
    fn the_teacher_lane_count_comes_from_the_recovered_colours() {
        let mask = lane_mask();
        // Two lanes with well separated embeddings, background elsewhere.
        let mut embedding = vec![0f32; W * H * 4];
        for (i, &m) in mask.iter().enumerate() {
            let left = (i % W) < W / 2;
            let e = match (m, left) {
                (0, _) => [0.0, 0.0, 0.0, 0.0],
                (_, true) => [4.0, -3.0, 2.0, 1.0],
                (_, false) => [-4.0, 3.0, -2.0, 1.0],
            };
            embedding[i * 4..i * 4 + 4].copy_from_slice(&e);
        }
        let binary = jpeg_round_trip(&openlka_figure(&binary_image(&mask).unwrap()).unwrap());
        let instance =
            jpeg_round_trip(&openlka_figure(&instance_image(&embedding, 4).unwrap()).unwrap());
        let teacher = teacher_guidance(&binary, &instance, &PostprocessConfig::default()).unwrap();
        assert_eq!(teacher.summary.lane_count, 2, "{:?}", teacher.summary);
        // One lane's colour everywhere: one lane.
        let same: Vec<f32> = (0..W * H)
            .flat_map(|i| {
                if mask[i] != 0 {
                    [4.0, -3.0, 2.0, 1.0]
                } else {
                    [0.0; 4]
                }
            })
            .collect();
        let instance =
            jpeg_round_trip(&openlka_figure(&instance_image(&same, 4).unwrap()).unwrap());
        let teacher = teacher_guidance(&binary, &instance, &PostprocessConfig::default()).unwrap();
        assert_eq!(teacher.summary.lane_count, 1, "{:?}", teacher.summary);
    }

    #[test]
    fn the_share_counts_marked_pixels_and_thresholds_inclusively() {
        let (a, b, c) = ([1u8, 0, 1, 0], [1u8, 1, 0, 0], [255u8, 0, 0, 0]);
        let share = lane_prior(&[&a, &b, &c]).unwrap();
        let third = 1.0 / 3.0;
        assert_eq!(share, vec![1.0, third, third, 0.0]);
        assert_eq!(prior_mask(&share, third), vec![1, 1, 1, 0]);
        assert_eq!(prior_mask(&share, 0.5), vec![1, 0, 0, 0]);
        assert!(lane_prior(&[&a, &[1u8, 0][..]]).is_err());
        assert!(lane_prior(&[]).is_err());
    }

    #[test]
    fn f1_tolerance_is_a_distance_in_pixels() {
        let mask = lane_mask();
        // The same strokes two pixels to the right.
        let mut shifted = vec![0u8; W * H];
        for y in 0..H {
            for x in 0..W - 2 {
                shifted[y * W + x + 2] = mask[y * W + x];
            }
        }
        assert_eq!(lane_f1(&mask, &mask, W, H, 0).unwrap().f1, 1.0);
        assert_eq!(lane_f1(&shifted, &mask, W, H, 2).unwrap().f1, 1.0);
        let strict = lane_f1(&shifted, &mask, W, H, 1).unwrap();
        assert!(strict.f1 < 0.9, "{strict:?}");
        let empty = vec![0u8; W * H];
        assert_eq!(lane_f1(&empty, &empty, W, H, 2).unwrap().f1, 1.0);
        let none = lane_f1(&empty, &mask, W, H, 2).unwrap();
        assert_eq!((none.recall, none.f1), (0.0, 0.0));
        assert!(lane_f1(&mask[1..], &mask, W, H, 2).is_err());
    }

    #[test]
    fn a_figure_of_another_size_is_refused() {
        let small = RgbImage::new(512, 256);
        assert!(recover_binary(&small).is_err());
        assert!(recover_image(&small).is_err());
        assert!(recover_embedding(&small).is_err());
    }
}
