//! The public LaneNet post-process (`lanenet_postprocess.py`) and the per-side numbers the
//! server reports: close the mask with a 5x5 ellipse, drop 8-connected components of at most
//! `min_area` pixels, standardise the embedding of the remaining pixels (sklearn
//! `StandardScaler`) and cluster it with DBSCAN (`eps`, `min_samples` from the public
//! `config/tusimple_lanenet.yaml`). Each cluster is one lane.

use std::collections::HashMap;

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// `POSTPROCESS` of the public config (and `postprocess`'s `min_area_threshold` default).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PostprocessConfig {
    pub min_area: usize,
    pub dbscan_eps: f64,
    pub dbscan_min_samples: usize,
}

impl Default for PostprocessConfig {
    fn default() -> Self {
        Self { min_area: 100, dbscan_eps: 0.35, dbscan_min_samples: 1000 }
    }
}

/// OpenCV's `getStructuringElement(MORPH_ELLIPSE, (5, 5))`.
const ELLIPSE_5: [[bool; 5]; 5] = {
    const O: bool = false;
    const X: bool = true;
    [[O, O, X, O, O], [X, X, X, X, X], [X, X, X, X, X], [X, X, X, X, X], [O, O, X, O, O]]
};

/// Dilation (`want = true`) or erosion (`want = false`) of a 0/1 mask with the 5x5 ellipse.
/// Pixels outside the image are ignored, like OpenCV's default border for morphology.
fn morph(mask: &[u8], width: usize, height: usize, want: bool) -> Vec<u8> {
    let mut out = vec![0u8; mask.len()];
    for y in 0..height {
        for x in 0..width {
            let mut hit = !want;
            'kernel: for (ky, row) in ELLIPSE_5.iter().enumerate() {
                let sy = y as isize + ky as isize - 2;
                if sy < 0 || sy >= height as isize {
                    continue;
                }
                for (kx, &on) in row.iter().enumerate() {
                    let sx = x as isize + kx as isize - 2;
                    if !on || sx < 0 || sx >= width as isize {
                        continue;
                    }
                    if (mask[sy as usize * width + sx as usize] != 0) == want {
                        hit = want;
                        break 'kernel;
                    }
                }
            }
            out[y * width + x] = hit as u8;
        }
    }
    out
}

/// `cv2.morphologyEx(MORPH_CLOSE)` with the 5x5 ellipse: dilate, then erode.
pub fn close(mask: &[u8], width: usize, height: usize) -> Vec<u8> {
    morph(&morph(mask, width, height, true), width, height, false)
}

/// Zeroes every 8-connected foreground component of at most `min_area` pixels.
pub fn remove_small_components(mask: &[u8], width: usize, height: usize, min_area: usize) -> Vec<u8> {
    let mut out = mask.to_vec();
    let mut seen = vec![false; mask.len()];
    let mut component = Vec::new();
    for start in 0..mask.len() {
        if mask[start] == 0 || seen[start] {
            continue;
        }
        component.clear();
        component.push(start);
        seen[start] = true;
        let mut next = 0;
        while next < component.len() {
            let (x, y) = ((component[next] % width) as isize, (component[next] / width) as isize);
            next += 1;
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= width as isize || ny >= height as isize {
                        continue;
                    }
                    let n = ny as usize * width + nx as usize;
                    if mask[n] != 0 && !seen[n] {
                        seen[n] = true;
                        component.push(n);
                    }
                }
            }
        }
        if component.len() <= min_area {
            component.iter().for_each(|&p| out[p] = 0);
        }
    }
    out
}

/// sklearn `StandardScaler().fit_transform` on float32 rows: float64 statistics (population
/// variance, zero scale → 1), and the two in-place float32 steps `x -= mean; x /= scale`.
pub fn standardise(features: &[f32], dims: usize) -> Vec<f32> {
    let n = features.len() / dims;
    let mut out = features.to_vec();
    for d in 0..dims {
        let column = || features.iter().skip(d).step_by(dims).map(|&v| v as f64);
        let mean = column().sum::<f64>() / n as f64;
        let var = column().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
        let scale = if var.sqrt() < 10.0 * f64::EPSILON { 1.0 } else { var.sqrt() };
        for v in out.iter_mut().skip(d).step_by(dims) {
            let centred = (*v as f64 - mean) as f32;
            *v = (centred as f64 / scale) as f32;
        }
    }
    out
}

/// Label of a DBSCAN noise point.
pub const NOISE: i32 = -1;

/// DBSCAN with sklearn's semantics: a point is core when at least `min_samples` points
/// (itself included) lie within distance `eps` (inclusive); clusters are numbered in the order
/// of their lowest-index core point, and a border point joins the first cluster that reaches
/// it. Uses a grid of side `eps` so that neighbours are searched in the 3^d adjacent cells.
pub fn dbscan(points: &[f32], dims: usize, eps: f64, min_samples: usize) -> Result<Vec<i32>> {
    if dims == 0 || dims > MAX_DIMS || points.len() % dims != 0 {
        bail!("dbscan: {} values do not form points of 1..={MAX_DIMS} dims (got {dims})", points.len());
    }
    let grid = Grid::new(points, dims, eps);
    let n = points.len() / dims;
    let eps2 = eps * eps;
    let within = |a: usize, b: usize| {
        let (pa, pb) = (&points[a * dims..(a + 1) * dims], &points[b * dims..(b + 1) * dims]);
        pa.iter().zip(pb).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum::<f64>() <= eps2
    };
    let core: Vec<bool> = (0..n)
        .map(|p| {
            let mut count = 0;
            for &cell in &grid.neighbours[grid.cell_of[p]] {
                for &q in &grid.members[cell] {
                    if within(p, q as usize) {
                        count += 1;
                        if count >= min_samples {
                            return true;
                        }
                    }
                }
            }
            false
        })
        .collect();

    let mut labels = vec![NOISE; n];
    let mut unlabeled: Vec<usize> = grid.members.iter().map(|m| m.len()).collect();
    let mut stack = Vec::new();
    let mut cluster = 0;
    for seed in 0..n {
        if labels[seed] != NOISE || !core[seed] {
            continue;
        }
        labels[seed] = cluster;
        unlabeled[grid.cell_of[seed]] -= 1;
        stack.push(seed);
        while let Some(p) = stack.pop() {
            for &cell in &grid.neighbours[grid.cell_of[p]] {
                // Most cells of a dense lane are finished early: skip them without distances.
                if unlabeled[cell] == 0 {
                    continue;
                }
                for &q in &grid.members[cell] {
                    let q = q as usize;
                    if labels[q] == NOISE && within(p, q) {
                        labels[q] = cluster;
                        unlabeled[cell] -= 1;
                        if core[q] {
                            stack.push(q);
                        }
                    }
                }
            }
        }
        cluster += 1;
    }
    Ok(labels)
}

const MAX_DIMS: usize = 8;

/// Points bucketed into cubic cells of side `eps`, with each cell's occupied neighbour cells.
struct Grid {
    cell_of: Vec<usize>,
    members: Vec<Vec<u32>>,
    neighbours: Vec<Vec<usize>>,
}

impl Grid {
    fn new(points: &[f32], dims: usize, eps: f64) -> Self {
        let key_of = |p: &[f32]| {
            let mut key = [0i32; MAX_DIMS];
            for (k, &v) in key.iter_mut().zip(p) {
                *k = (v as f64 / eps).floor() as i32;
            }
            key
        };
        let mut index: HashMap<[i32; MAX_DIMS], usize> = HashMap::new();
        let mut members: Vec<Vec<u32>> = Vec::new();
        let mut keys = Vec::new();
        let cell_of = points
            .chunks_exact(dims)
            .enumerate()
            .map(|(i, p)| {
                let key = key_of(p);
                let cell = *index.entry(key).or_insert_with(|| {
                    members.push(Vec::new());
                    keys.push(key);
                    members.len() - 1
                });
                members[cell].push(i as u32);
                cell
            })
            .collect();
        let offsets = 3usize.pow(dims as u32);
        let neighbours = keys
            .iter()
            .map(|key| {
                (0..offsets)
                    .filter_map(|o| {
                        let mut k = *key;
                        let mut rest = o;
                        for slot in k.iter_mut().take(dims) {
                            *slot += (rest % 3) as i32 - 1;
                            rest /= 3;
                        }
                        index.get(&k).copied()
                    })
                    .collect()
            })
            .collect();
        Self { cell_of, members, neighbours }
    }
}

/// One lane (DBSCAN cluster) in the 512x256 mask.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Lane {
    pub pixels: usize,
    /// Mean x of the lane's pixels in the lower half of the image (nearest the car), as a
    /// fraction of the width; `None` when the lane does not reach the lower half.
    pub near_x: Option<f32>,
}

/// Numbers the server reports for one frame.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LaneSummary {
    /// Clusters found by DBSCAN (lanes).
    pub lane_count: usize,
    /// Lane pixels after the close and the small-component removal.
    pub lane_pixels: usize,
    /// Lane pixels clustered as DBSCAN noise.
    pub noise_pixels: usize,
    /// Fraction of the left / right image half covered by (cleaned) lane pixels.
    pub coverage_left: f32,
    pub coverage_right: f32,
    /// Distance from the image centre to the nearest lane on each side, as a fraction of the
    /// width (from `Lane::near_x`); `None` when no lane lies on that side.
    pub nearest_left_offset: Option<f32>,
    pub nearest_right_offset: Option<f32>,
    pub lanes: Vec<Lane>,
}

/// The cleaned mask (0/1) and per-pixel lane labels (`-2` not a lane pixel, `-1` noise, `k`).
pub struct Clustering {
    pub cleaned: Vec<u8>,
    pub labels: Vec<i32>,
}

/// Not a lane pixel, in [`Clustering::labels`].
pub const BACKGROUND: i32 = -2;

/// Runs the public post-process on a 0/1 argmax mask and its HWC embedding.
pub fn cluster_lanes(
    binary: &[u8],
    embedding: &[f32],
    dims: usize,
    width: usize,
    height: usize,
    cfg: &PostprocessConfig,
) -> Result<Clustering> {
    if binary.len() != width * height || embedding.len() != binary.len() * dims {
        bail!("post-process: mask {} and embedding {} do not match {width}x{height}x{dims}", binary.len(), embedding.len());
    }
    let cleaned = remove_small_components(&close(binary, width, height), width, height, cfg.min_area);
    let lane: Vec<usize> = (0..cleaned.len()).filter(|&i| cleaned[i] != 0).collect();
    let mut labels = vec![BACKGROUND; cleaned.len()];
    if !lane.is_empty() {
        let feats: Vec<f32> = lane.iter().flat_map(|&i| embedding[i * dims..(i + 1) * dims].iter().copied()).collect();
        let clusters = dbscan(&standardise(&feats, dims), dims, cfg.dbscan_eps, cfg.dbscan_min_samples)?;
        lane.iter().zip(clusters).for_each(|(&i, c)| labels[i] = c);
    }
    Ok(Clustering { cleaned, labels })
}

/// Lane count and per-side numbers from a clustering.
pub fn summarise(clustering: &Clustering, width: usize, height: usize) -> LaneSummary {
    let half = width / 2;
    let n_clusters = clustering.labels.iter().copied().max().map_or(0, |m| (m + 1).max(0) as usize);
    let mut pixels = vec![0usize; n_clusters];
    let mut near = vec![(0f64, 0usize); n_clusters];
    let (mut left, mut right, mut noise) = (0usize, 0usize, 0usize);
    for (i, &label) in clustering.labels.iter().enumerate() {
        if label == BACKGROUND {
            continue;
        }
        let (x, y) = (i % width, i / width);
        if x < half {
            left += 1;
        } else {
            right += 1;
        }
        if label == NOISE {
            noise += 1;
            continue;
        }
        pixels[label as usize] += 1;
        if y >= height / 2 {
            near[label as usize].0 += x as f64 + 0.5;
            near[label as usize].1 += 1;
        }
    }
    let lanes: Vec<Lane> = (0..n_clusters)
        .map(|k| Lane {
            pixels: pixels[k],
            near_x: (near[k].1 > 0).then(|| (near[k].0 / near[k].1 as f64 / width as f64) as f32),
        })
        .collect();
    let offsets = |on_left: bool| {
        lanes
            .iter()
            .filter_map(|l| l.near_x)
            .filter(|&x| (x < 0.5) == on_left)
            .map(|x| (x - 0.5).abs())
            .reduce(f32::min)
    };
    let half_area = (half * height) as f32;
    LaneSummary {
        lane_count: n_clusters,
        lane_pixels: left + right,
        noise_pixels: noise,
        coverage_left: left as f32 / half_area,
        coverage_right: right as f32 / ((width - half) * height) as f32,
        nearest_left_offset: offsets(true),
        nearest_right_offset: offsets(false),
        lanes,
    }
}
