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
    /// Masks with more lane pixels than this are not clustered (lane count 0, every pixel
    /// noise, `clustering_skipped`): exact DBSCAN is superlinear and such masks are not lane
    /// images (the OpenLKA sample's largest has ~10k of 131k pixels).
    pub max_cluster_pixels: usize,
}

impl Default for PostprocessConfig {
    fn default() -> Self {
        Self {
            min_area: 100,
            dbscan_eps: 0.35,
            dbscan_min_samples: 1000,
            max_cluster_pixels: 30_000,
        }
    }
}

/// Dilation (`grow = true`) or erosion of a 0/1 mask with OpenCV's 5x5 ellipse
/// (`getStructuringElement(MORPH_ELLIPSE, (5, 5))`):
///
/// ```text
/// . . X . .
/// X X X X X
/// X X X X X
/// X X X X X
/// . . X . .
/// ```
///
/// That is a 5x3 rectangle plus a 1x5 column, both separable. Pixels outside the image are
/// ignored, like OpenCV's default border for morphology.
fn morph(mask: &[u8], width: usize, height: usize, grow: bool) -> Vec<u8> {
    let rect = window_pass(
        &window_pass(mask, width, height, 2, 1, grow),
        width,
        height,
        1,
        width,
        grow,
    );
    let column = window_pass(mask, width, height, 2, width, grow);
    rect.iter()
        .zip(&column)
        .map(|(&a, &b)| if grow { a | b } else { a & b })
        .collect()
}

/// OR (`grow`) or AND of the 0/1 values within `radius` along rows (`step` 1) or columns
/// (`step` = width), over the in-image part of the window, via running sums.
fn window_pass(
    src: &[u8],
    width: usize,
    height: usize,
    radius: usize,
    step: usize,
    grow: bool,
) -> Vec<u8> {
    let (lines, len, line_step) = if step == 1 {
        (height, width, width)
    } else {
        (width, height, 1)
    };
    let mut out = vec![0u8; src.len()];
    let mut prefix = vec![0u32; len + 1];
    for line in 0..lines {
        let base = line * line_step;
        for i in 0..len {
            prefix[i + 1] = prefix[i] + src[base + i * step] as u32;
        }
        for i in 0..len {
            let (lo, hi) = (i.saturating_sub(radius), (i + radius).min(len - 1));
            let ones = prefix[hi + 1] - prefix[lo];
            let hit = if grow {
                ones > 0
            } else {
                ones as usize == hi - lo + 1
            };
            out[base + i * step] = hit as u8;
        }
    }
    out
}

/// `cv2.morphologyEx(MORPH_CLOSE)` with the 5x5 ellipse: dilate, then erode.
pub fn close(mask: &[u8], width: usize, height: usize) -> Vec<u8> {
    let binary: Vec<u8> = mask.iter().map(|&m| (m != 0) as u8).collect();
    morph(&morph(&binary, width, height, true), width, height, false)
}

/// Zeroes every 8-connected foreground component of at most `min_area` pixels.
pub fn remove_small_components(
    mask: &[u8],
    width: usize,
    height: usize,
    min_area: usize,
) -> Vec<u8> {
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
            let (x, y) = (
                (component[next] % width) as isize,
                (component[next] / width) as isize,
            );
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
        let scale = if var.sqrt() < 10.0 * f64::EPSILON {
            1.0
        } else {
            var.sqrt()
        };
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
/// it. Points are bucketed in a grid whose cells have diagonal `eps`, so a whole cell is either
/// within reach of a point, out of reach, or checked point by point.
pub fn dbscan(points: &[f32], dims: usize, eps: f64, min_samples: usize) -> Result<Vec<i32>> {
    if dims == 0 || dims > MAX_DIMS || !points.len().is_multiple_of(dims) {
        bail!(
            "dbscan: {} values do not form points of 1..={MAX_DIMS} dims (got {dims})",
            points.len()
        );
    }
    let points: Vec<Point> = points
        .chunks_exact(dims)
        .map(|p| {
            let mut q = [0.0; MAX_DIMS];
            q.iter_mut().zip(p).for_each(|(q, &v)| *q = v as f64);
            q
        })
        .collect();
    let grid = Grid::new(&points, dims, eps);
    let n = points.len();
    let eps2 = eps * eps;
    // Per point, independent and most of the work, so split across threads: whether it is core
    // (a cell of diagonal eps holding min_samples points makes all of them core at once) and,
    // for the others, whether any core point can reach them (border) or none (noise).
    let parallel = |f: &(dyn Fn(usize) -> bool + Sync)| -> Vec<bool> {
        let threads = std::thread::available_parallelism()
            .map_or(1, |t| t.get())
            .min(8);
        let chunk = n.div_ceil(threads).max(1);
        std::thread::scope(|scope| {
            let jobs: Vec<_> = (0..n)
                .step_by(chunk)
                .map(|start| {
                    scope.spawn(move || (start..(start + chunk).min(n)).map(f).collect::<Vec<_>>())
                })
                .collect();
            jobs.into_iter()
                .flat_map(|j| j.join().expect("DBSCAN worker panicked"))
                .collect()
        })
    };
    let core = parallel(&|p| {
        grid.members[grid.cell_of[p]].len() >= min_samples
            || grid.count_within(&points, p, eps2, min_samples) >= min_samples
    });
    let reachable = parallel(&|p| core[p] || grid.any_core_within(&points, &core, p, eps2));

    let mut labels = vec![NOISE; n];
    // Per cell, the points no cluster has claimed yet that some cluster will: expansion only
    // ever looks at these, so noise is never revisited.
    let mut pending: Vec<Vec<u32>> = grid
        .members
        .iter()
        .map(|m| {
            m.iter()
                .copied()
                .filter(|&q| reachable[q as usize])
                .collect()
        })
        .collect();
    let mut stack = Vec::new();
    let mut cluster = 0;
    for seed in 0..n {
        if labels[seed] != NOISE || !core[seed] {
            continue;
        }
        labels[seed] = cluster;
        pending[grid.cell_of[seed]].retain(|&q| q as usize != seed);
        stack.push(seed);
        while let Some(p) = stack.pop() {
            for &cell in &grid.neighbours[grid.cell_of[p]] {
                if pending[cell].is_empty() {
                    continue;
                }
                let reach = grid.reach(&points[p], cell, eps2);
                if reach == Reach::None {
                    continue;
                }
                pending[cell].retain(|&q| {
                    let q = q as usize;
                    if reach == Reach::Some && distance2(&points[p], &points[q]) > eps2 {
                        return true;
                    }
                    labels[q] = cluster;
                    if core[q] {
                        stack.push(q);
                    }
                    false
                });
            }
        }
        cluster += 1;
    }
    Ok(labels)
}

const MAX_DIMS: usize = 4;
type Point = [f64; MAX_DIMS];

fn distance2(a: &Point, b: &Point) -> f64 {
    let mut sum = 0.0;
    for i in 0..MAX_DIMS {
        let d = a[i] - b[i];
        sum += d * d;
    }
    sum
}

#[derive(PartialEq)]
enum Reach {
    None,
    Some,
    All,
}

/// Points bucketed into cubic cells of diagonal `eps`, with each cell's list of cells that
/// hold points within `eps` of it (box distance).
struct Grid {
    side: f64,
    keys: Vec<[i64; MAX_DIMS]>,
    cell_of: Vec<usize>,
    members: Vec<Vec<u32>>,
    neighbours: Vec<Vec<usize>>,
}

impl Grid {
    fn new(points: &[Point], dims: usize, eps: f64) -> Self {
        let side = eps / (dims as f64).sqrt();
        let mut index: HashMap<[i64; MAX_DIMS], usize> = HashMap::new();
        let (mut members, mut keys): (Vec<Vec<u32>>, Vec<[i64; MAX_DIMS]>) = (vec![], vec![]);
        let cell_of = points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let key = p.map(|v| (v / side).floor() as i64);
                let cell = *index.entry(key).or_insert_with(|| {
                    members.push(Vec::new());
                    keys.push(key);
                    members.len() - 1
                });
                members[cell].push(i as u32);
                cell
            })
            .collect();
        // Two cells can hold points within eps when their boxes are: at most
        // ceil(sqrt(d)) cells apart per axis and the gap between the boxes is <= eps.
        let eps2 = eps * eps;
        let neighbours = keys
            .iter()
            .map(|a| {
                (0..keys.len())
                    .filter(|&j| {
                        let gap2: f64 = (0..MAX_DIMS)
                            .map(|d| ((a[d] - keys[j][d]).abs() - 1).max(0) as f64 * side)
                            .map(|g| g * g)
                            .sum();
                        gap2 <= eps2
                    })
                    .collect()
            })
            .collect();
        Self {
            side,
            keys,
            cell_of,
            members,
            neighbours,
        }
    }

    /// Whether none, some or all of `cell`'s box lies within `eps` of `p`.
    fn reach(&self, p: &Point, cell: usize, eps2: f64) -> Reach {
        let (mut near, mut far) = (0.0, 0.0);
        for (&v, &key) in p.iter().zip(&self.keys[cell]) {
            let lo = key as f64 * self.side;
            let hi = lo + self.side;
            let gap = (lo - v).max(v - hi).max(0.0);
            let span = (v - lo).max(hi - v);
            near += gap * gap;
            far += span * span;
        }
        if near > eps2 {
            Reach::None
        } else if far <= eps2 {
            Reach::All
        } else {
            Reach::Some
        }
    }

    /// Whether a core point lies within `eps` of point `p`.
    fn any_core_within(&self, points: &[Point], core: &[bool], p: usize, eps2: f64) -> bool {
        self.neighbours[self.cell_of[p]].iter().any(|&cell| {
            match self.reach(&points[p], cell, eps2) {
                Reach::None => false,
                Reach::All => self.members[cell].iter().any(|&q| core[q as usize]),
                Reach::Some => self.members[cell].iter().any(|&q| {
                    core[q as usize] && distance2(&points[p], &points[q as usize]) <= eps2
                }),
            }
        })
    }

    /// Points within `eps` of point `p` (itself included), counting stops at `enough`.
    fn count_within(&self, points: &[Point], p: usize, eps2: f64, enough: usize) -> usize {
        let mut count = 0;
        for &cell in &self.neighbours[self.cell_of[p]] {
            count += match self.reach(&points[p], cell, eps2) {
                Reach::None => 0,
                Reach::All => self.members[cell].len(),
                Reach::Some => self.members[cell]
                    .iter()
                    .filter(|&&q| distance2(&points[p], &points[q as usize]) <= eps2)
                    .count(),
            };
            if count >= enough {
                break;
            }
        }
        count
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
    /// The mask had more than `max_cluster_pixels` lane pixels and was not clustered.
    pub clustering_skipped: bool,
}

/// The cleaned mask (0/1) and per-pixel lane labels (`-2` not a lane pixel, `-1` noise, `k`).
pub struct Clustering {
    pub cleaned: Vec<u8>,
    pub labels: Vec<i32>,
    /// See [`PostprocessConfig::max_cluster_pixels`].
    pub skipped: bool,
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
        bail!(
            "post-process: mask {} and embedding {} do not match {width}x{height}x{dims}",
            binary.len(),
            embedding.len()
        );
    }
    let cleaned =
        remove_small_components(&close(binary, width, height), width, height, cfg.min_area);
    let lane: Vec<usize> = (0..cleaned.len()).filter(|&i| cleaned[i] != 0).collect();
    let mut labels = vec![BACKGROUND; cleaned.len()];
    let skipped = lane.len() > cfg.max_cluster_pixels;
    if skipped {
        lane.iter().for_each(|&i| labels[i] = NOISE);
    } else if !lane.is_empty() {
        let feats: Vec<f32> = lane
            .iter()
            .flat_map(|&i| embedding[i * dims..(i + 1) * dims].iter().copied())
            .collect();
        let clusters = dbscan(
            &standardise(&feats, dims),
            dims,
            cfg.dbscan_eps,
            cfg.dbscan_min_samples,
        )?;
        lane.iter().zip(clusters).for_each(|(&i, c)| labels[i] = c);
    }
    Ok(Clustering {
        cleaned,
        labels,
        skipped,
    })
}

/// Lane count and per-side numbers from a clustering.
pub fn summarise(clustering: &Clustering, width: usize, height: usize) -> LaneSummary {
    let half = width / 2;
    let n_clusters = clustering
        .labels
        .iter()
        .copied()
        .max()
        .map_or(0, |m| (m + 1).max(0) as usize);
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
        clustering_skipped: clustering.skipped,
    }
}
