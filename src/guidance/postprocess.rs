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
#[serde(default)]
pub struct PostprocessConfig {
    pub min_area: usize,
    pub dbscan_eps: f64,
    pub dbscan_min_samples: usize,
    /// Masks with more lane pixels than this are not clustered (lane count 0, every pixel
    /// noise, `clustering_skipped`): exact DBSCAN is superlinear and such masks are not lane
    /// images (the OpenLKA sample's largest has ~10k of 131k pixels).
    pub max_cluster_pixels: usize,
    /// Work DBSCAN may spend on one mask, in grid steps (a distance computed or a cell visited
    /// is one, a neighbour-cell lookup four; about 2.7 ns each on a 2-core 2.6 GHz Xeon). A mask
    /// that needs more is not clustered either (`clustering_skipped`): this bounds the
    /// post-process on every mask, whatever its shape, and the rule is deterministic (the
    /// work a mask needs does not depend on timing or threads).
    pub max_cluster_work: u64,
}

impl Default for PostprocessConfig {
    fn default() -> Self {
        Self {
            min_area: 100,
            dbscan_eps: 0.35,
            dbscan_min_samples: 1000,
            // Twice the sample's largest real mask.
            max_cluster_pixels: 20_000,
            max_cluster_work: DEFAULT_CLUSTER_WORK,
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
/// (`step` = width), over the in-image part of the window. Columns are done a whole row at a
/// time (the OR/AND of the rows in the window), so memory is read in order.
fn window_pass(
    src: &[u8],
    width: usize,
    height: usize,
    radius: usize,
    step: usize,
    grow: bool,
) -> Vec<u8> {
    let combine = |a: u8, b: u8| if grow { a | b } else { a & b };
    let mut out = vec![0u8; src.len()];
    if step == 1 {
        for (row, dst) in src.chunks_exact(width).zip(out.chunks_exact_mut(width)) {
            for (i, d) in dst.iter_mut().enumerate() {
                let (lo, hi) = (i.saturating_sub(radius), (i + radius).min(width - 1));
                *d = row[lo..=hi].iter().fold(row[i], |acc, &v| combine(acc, v));
            }
        }
    } else {
        for (y, dst) in out.chunks_exact_mut(width).enumerate() {
            let (lo, hi) = (y.saturating_sub(radius), (y + radius).min(height - 1));
            dst.copy_from_slice(&src[y * width..(y + 1) * width]);
            for row in src[lo * width..(hi + 1) * width].chunks_exact(width) {
                dst.iter_mut()
                    .zip(row)
                    .for_each(|(d, &v)| *d = combine(*d, v));
            }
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

/// [`PostprocessConfig::max_cluster_work`]'s default, about 30 ms on two cores: the OpenLKA
/// sample's own masks (the public LaneNet's outputs, up to ~10k lane pixels) need at most
/// 10.4M steps; a random network's 29k-pixel masks need 24M.
pub const DEFAULT_CLUSTER_WORK: u64 = 11_000_000;

/// Grid steps a hash lookup of a neighbour cell costs (a distance or a cell visit costs one):
/// measured, a lookup takes about four times as long.
const LOOKUP_STEPS: usize = 4;

/// A shared count of DBSCAN's remaining grid steps. Threads spend from it as they go and stop
/// once it is spent; whether it runs out depends only on the total, not on the order.
struct Budget(std::sync::atomic::AtomicI64);

impl Budget {
    fn new(steps: u64) -> Self {
        Self(std::sync::atomic::AtomicI64::new(
            steps.min(i64::MAX as u64) as i64,
        ))
    }

    /// Spends `steps`; false once the budget is spent.
    fn spend(&self, steps: usize) -> bool {
        use std::sync::atomic::Ordering::Relaxed;
        self.0.fetch_sub(steps as i64, Relaxed) - steps as i64 >= 0
    }

    fn spent(&self) -> bool {
        self.0.load(std::sync::atomic::Ordering::Relaxed) < 0
    }
}

/// DBSCAN with sklearn's semantics: a point is core when at least `min_samples` points
/// (itself included) lie within distance `eps` (inclusive); clusters are numbered in the order
/// of their lowest-index core point, and a border point joins the first cluster that reaches
/// it.
///
/// Exact, and fast where the public code's brute force is not:
/// 1. a coarse grid (cells of side `2·eps`) bounds every point's neighbour count from above by
///    the points of the few coarse cells its `eps`-box overlaps; a point whose bound is below
///    `min_samples` cannot be core (on a random network's masks that is every point, and the
///    whole clustering ends here);
/// 2. the remaining candidates are counted on a fine grid (cells of diagonal `eps`), where a
///    whole cell is within reach of a point, out of reach, or checked point by point; a fine
///    cell's neighbour list is built only when a point in it needs one;
/// 3. border points are looked for only near core points, and clusters grow from core points
///    over the cells not yet claimed.
pub fn dbscan(points: &[f32], dims: usize, eps: f64, min_samples: usize) -> Result<Vec<i32>> {
    Ok(dbscan_within(points, dims, eps, min_samples, u64::MAX)?.expect("an unbounded budget"))
}

/// [`dbscan`] with at most `max_work` grid steps (see [`PostprocessConfig::max_cluster_work`]);
/// `None` when the points need more.
pub fn dbscan_within(
    points: &[f32],
    dims: usize,
    eps: f64,
    min_samples: usize,
    max_work: u64,
) -> Result<Option<Vec<i32>>> {
    if dims == 0 || dims > MAX_DIMS || !points.len().is_multiple_of(dims) {
        bail!(
            "dbscan: {} values do not form points of 1..={MAX_DIMS} dims (got {dims})",
            points.len()
        );
    }
    if !(eps.is_finite() && eps > 0.0) {
        bail!("dbscan: eps must be a positive number, got {eps}");
    }
    let points: Vec<Point> = points
        .chunks_exact(dims)
        .map(|p| {
            let mut q = [0.0; MAX_DIMS];
            q.iter_mut().zip(p).for_each(|(q, &v)| *q = v as f64);
            q
        })
        .collect();
    let n = points.len();
    let mut labels = vec![NOISE; n];
    let eps2 = eps * eps;
    let budget = Budget::new(max_work);

    let everyone = vec![true; n];
    let coarse = CoarseGrid::new(&points, dims, eps, &everyone);
    let candidate = parallel(n, &|p| coarse.bound(&points[p]) >= min_samples);
    if !candidate.contains(&true) {
        return Ok(Some(labels));
    }
    let grid = Grid::new(&points, dims, eps, &budget);
    // A fine cell of diagonal eps holding min_samples points makes all of them core at once.
    let core = parallel(n, &|p| {
        candidate[p]
            && (grid.members[grid.cell_of[p]].len() >= min_samples
                || grid.count_within(&points, p, eps2, min_samples) >= min_samples)
    });
    if budget.spent() {
        return Ok(None);
    }
    if !core.contains(&true) {
        return Ok(Some(labels));
    }
    // A border point has a core point within eps, so its coarse box holds one.
    let near_core = CoarseGrid::new(&points, dims, eps, &core);
    let reachable = parallel(n, &|p| {
        core[p]
            || (near_core.bound(&points[p]) > 0 && grid.any_core_within(&points, &core, p, eps2))
    });
    if budget.spent() {
        return Ok(None);
    }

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
            for &cell in grid.neighbours(grid.cell_of[p]) {
                if pending[cell].is_empty() {
                    continue;
                }
                let reach = grid.reach(&points[p], cell, eps2);
                if reach == Reach::None {
                    continue;
                }
                if !budget.spend(1 + pending[cell].len()) {
                    return Ok(None);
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
    // A neighbour list the budget could not pay for came back empty and cut the expansion
    // short: then the labels are not DBSCAN's.
    if budget.spent() {
        return Ok(None);
    }
    Ok(Some(labels))
}

/// `f(0..n)` on the caller's rayon pool (per point, independent: most of DBSCAN's work; in
/// the service that is the worker's own pool, so it never competes with another stage).
fn parallel(n: usize, f: &(dyn Fn(usize) -> bool + Sync)) -> Vec<bool> {
    use rayon::prelude::*;
    (0..n).into_par_iter().with_min_len(512).map(f).collect()
}

const MAX_DIMS: usize = 4;
type Point = [f64; MAX_DIMS];
type Key = [i64; MAX_DIMS];

fn distance2(a: &Point, b: &Point) -> f64 {
    let mut sum = 0.0;
    for i in 0..MAX_DIMS {
        let d = a[i] - b[i];
        sum += d * d;
    }
    sum
}

/// A fast hasher for grid keys (std's SipHash costs more than the distance tests it saves).
#[derive(Default)]
struct KeyHasher(u64);

impl std::hash::Hasher for KeyHasher {
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut word = [0u8; 8];
            word[..chunk.len()].copy_from_slice(chunk);
            self.0 = (self.0.rotate_left(5) ^ u64::from_le_bytes(word))
                .wrapping_mul(0x517c_c1b7_2722_0a95);
        }
    }

    fn finish(&self) -> u64 {
        self.0
    }
}

type KeyMap<V> = HashMap<Key, V, std::hash::BuildHasherDefault<KeyHasher>>;

fn key_of(p: &Point, side: f64) -> Key {
    p.map(|v| (v / side).floor() as i64)
}

/// Counts of (some) points in cubic cells of side `2·eps`: a point's `eps`-box spans at most
/// two of them per axis, so summing those cells bounds how many points lie within `eps`.
struct CoarseGrid {
    side: f64,
    eps: f64,
    dims: usize,
    counts: KeyMap<usize>,
}

impl CoarseGrid {
    /// Counts the points where `include` is true.
    fn new(points: &[Point], dims: usize, eps: f64, include: &[bool]) -> Self {
        let side = 2.0 * eps;
        let mut counts = KeyMap::default();
        for (p, _) in points.iter().zip(include).filter(|(_, &i)| i) {
            *counts.entry(key_of(p, side)).or_insert(0) += 1;
        }
        Self {
            side,
            eps,
            dims,
            counts,
        }
    }

    /// Counted points in the coarse cells that `p`'s `eps`-box overlaps: at least the number
    /// within `eps` of `p`.
    fn bound(&self, p: &Point) -> usize {
        // A hair wider than eps, so rounding at a cell boundary cannot drop a neighbour.
        let reach = self.eps * (1.0 + 1e-9);
        let (mut lo, mut hi) = (key_of(p, self.side), key_of(p, self.side));
        for axis in 0..self.dims {
            lo[axis] = ((p[axis] - reach) / self.side).floor() as i64;
            hi[axis] = ((p[axis] + reach) / self.side).floor() as i64;
        }
        let mut key = lo;
        let mut total = 0;
        // Odometer over the box of cells lo..=hi in the first `dims` axes.
        loop {
            total += self.counts.get(&key).copied().unwrap_or(0);
            let mut axis = 0;
            loop {
                if axis == self.dims {
                    return total;
                }
                if key[axis] < hi[axis] {
                    key[axis] += 1;
                    break;
                }
                key[axis] = lo[axis];
                axis += 1;
            }
        }
    }
}

#[derive(PartialEq)]
enum Reach {
    None,
    Some,
    All,
}

/// Points bucketed into cubic cells of diagonal `eps`. Each cell's list of cells that hold
/// points within `eps` of it (box distance) is built on first use. Every step is paid from a
/// [`Budget`]; once it is spent, the answers are cut short (and the caller discards them).
struct Grid<'b> {
    budget: &'b Budget,
    side: f64,
    keys: Vec<Key>,
    index: KeyMap<usize>,
    cell_of: Vec<usize>,
    members: Vec<Vec<u32>>,
    /// Each cell's points, copied next to each other in cell order (`member_points[c]` is
    /// `members[c]`'s coordinates): the distance loops then read memory in order.
    member_points: Vec<Vec<Point>>,
    /// Key offsets whose cell box lies within eps of the origin cell's box.
    offsets: Vec<Key>,
    neighbours: Vec<std::sync::OnceLock<Vec<usize>>>,
}

impl<'b> Grid<'b> {
    fn new(points: &[Point], dims: usize, eps: f64, budget: &'b Budget) -> Self {
        let side = eps / (dims as f64).sqrt();
        let mut index = KeyMap::default();
        let (mut members, mut keys): (Vec<Vec<u32>>, Vec<Key>) = (vec![], vec![]);
        let cell_of = points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let key = key_of(p, side);
                let cell = *index.entry(key).or_insert_with(|| {
                    members.push(Vec::new());
                    keys.push(key);
                    members.len() - 1
                });
                members[cell].push(i as u32);
                cell
            })
            .collect();
        let neighbours = (0..keys.len())
            .map(|_| std::sync::OnceLock::new())
            .collect();
        let member_points = members
            .iter()
            .map(|m| m.iter().map(|&q| points[q as usize]).collect())
            .collect();
        Self {
            budget,
            side,
            offsets: neighbour_offsets(dims, side, eps * eps),
            keys,
            index,
            cell_of,
            members,
            member_points,
            neighbours,
        }
    }

    /// The occupied cells whose boxes lie within eps of `cell`'s box (itself included).
    fn neighbours(&self, cell: usize) -> &[usize] {
        self.neighbours[cell].get_or_init(|| {
            if !self.budget.spend(LOOKUP_STEPS * self.offsets.len()) {
                return Vec::new();
            }
            let key = self.keys[cell];
            self.offsets
                .iter()
                .filter_map(|o| {
                    let mut k = key;
                    k.iter_mut().zip(o).for_each(|(k, o)| *k += o);
                    self.index.get(&k).copied()
                })
                .collect()
        })
    }

    /// Whether none, some or all of `cell`'s box lies within `eps` of `p`.
    #[inline]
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
        if self.budget.spent() {
            return false;
        }
        let mut steps = 0;
        let found = self.neighbours(self.cell_of[p]).iter().any(|&cell| {
            steps += 1;
            match self.reach(&points[p], cell, eps2) {
                Reach::None => false,
                Reach::All => self.members[cell].iter().any(|&q| core[q as usize]),
                Reach::Some => self.members[cell]
                    .iter()
                    .zip(&self.member_points[cell])
                    .any(|(&q, at)| {
                        steps += 1;
                        core[q as usize] && distance2(&points[p], at) <= eps2
                    }),
            }
        });
        self.budget.spend(steps) && found
    }

    /// Points within `eps` of point `p` (itself included), counting stops at `enough`.
    /// Stops early, too, once the cells left cannot bring the count to `enough`.
    fn count_within(&self, points: &[Point], p: usize, eps2: f64, enough: usize) -> usize {
        if self.budget.spent() {
            return 0;
        }
        let cells = self.neighbours(self.cell_of[p]);
        let mut left: usize = cells.iter().map(|&c| self.members[c].len()).sum();
        let (mut count, mut steps) = (0, cells.len());
        for &cell in cells {
            if count >= enough || count + left < enough {
                break;
            }
            let members = &self.member_points[cell];
            left -= members.len();
            count += match self.reach(&points[p], cell, eps2) {
                Reach::None => 0,
                Reach::All => members.len(),
                Reach::Some => {
                    steps += members.len();
                    let here = &points[p];
                    members
                        .iter()
                        .filter(|at| distance2(here, at) <= eps2)
                        .count()
                }
            };
        }
        if self.budget.spend(steps) {
            count
        } else {
            0
        }
    }
}

/// Squared gap between the boxes of two cells of side `side` (0 when they touch).
fn box_gap2(a: &Key, b: &Key, side: f64) -> f64 {
    (0..MAX_DIMS)
        .map(|d| ((a[d] - b[d]).abs() - 1).max(0) as f64 * side)
        .map(|g| g * g)
        .sum()
}

/// Every key offset (in the first `dims` axes) whose cell box lies within `eps` of the origin
/// cell's box.
fn neighbour_offsets(dims: usize, side: f64, eps2: f64) -> Vec<Key> {
    // A gap of (|o| - 1) * side <= eps on one axis bounds |o|.
    let reach = (eps2.sqrt() / side).ceil() as i64 + 1;
    let span = 2 * reach + 1;
    let total = (span as usize).pow(dims as u32);
    let mut offsets: Vec<Key> = (0..total)
        .map(|mut i| {
            let mut o = [0i64; MAX_DIMS];
            for axis in o.iter_mut().take(dims) {
                *axis = (i % span as usize) as i64 - reach;
                i /= span as usize;
            }
            o
        })
        .filter(|o| box_gap2(o, &[0; MAX_DIMS], side) <= eps2)
        .collect();
    // Nearest cells first: a count that stops at `min_samples` stops sooner.
    offsets.sort_by(|a, b| {
        box_gap2(a, &[0; MAX_DIMS], side).total_cmp(&box_gap2(b, &[0; MAX_DIMS], side))
    });
    offsets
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

impl Clustering {
    /// Lanes found: clusters `0..n` in [`Self::labels`].
    pub fn lane_count(&self) -> usize {
        self.labels
            .iter()
            .copied()
            .max()
            .map_or(0, |m| (m + 1).max(0) as usize)
    }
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
    let mut skipped = lane.len() > cfg.max_cluster_pixels;
    if skipped {
        lane.iter().for_each(|&i| labels[i] = NOISE);
    } else if !lane.is_empty() {
        let feats: Vec<f32> = lane
            .iter()
            .flat_map(|&i| embedding[i * dims..(i + 1) * dims].iter().copied())
            .collect();
        let clusters = dbscan_within(
            &standardise(&feats, dims),
            dims,
            cfg.dbscan_eps,
            cfg.dbscan_min_samples,
            cfg.max_cluster_work,
        )?;
        match clusters {
            Some(clusters) => lane.iter().zip(clusters).for_each(|(&i, c)| labels[i] = c),
            None => {
                skipped = true;
                lane.iter().for_each(|&i| labels[i] = NOISE);
            }
        }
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
    let n_clusters = clustering.lane_count();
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

#[cfg(test)]
mod tests {
    use super::*;

    /// sklearn's DBSCAN by brute force: core points by counting every pair, clusters grown
    /// from core points in index order, a border point taken by the first cluster to reach it.
    fn brute_force(points: &[f32], dims: usize, eps: f64, min_samples: usize) -> Vec<i32> {
        let n = points.len() / dims;
        let p = |i: usize| &points[i * dims..(i + 1) * dims];
        let within = |a: usize, b: usize| {
            let d2: f64 = p(a)
                .iter()
                .zip(p(b))
                .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
                .sum();
            d2 <= eps * eps
        };
        let core: Vec<bool> = (0..n)
            .map(|a| (0..n).filter(|&b| within(a, b)).count() >= min_samples)
            .collect();
        let mut labels = vec![NOISE; n];
        let mut cluster = 0;
        for seed in 0..n {
            if labels[seed] != NOISE || !core[seed] {
                continue;
            }
            labels[seed] = cluster;
            let mut stack = vec![seed];
            while let Some(a) = stack.pop() {
                for b in 0..n {
                    if labels[b] == NOISE && within(a, b) {
                        labels[b] = cluster;
                        if core[b] {
                            stack.push(b);
                        }
                    }
                }
            }
            cluster += 1;
        }
        labels
    }

    #[test]
    fn grid_dbscan_equals_brute_force() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut uniform = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        // Blobs of different spread plus uniform background, in 2 and 4 dimensions, with
        // thresholds from "everything core" to "nothing core".
        for dims in [2usize, 4] {
            let mut points = Vec::new();
            for blob in 0..4 {
                let centre: Vec<f64> = (0..dims).map(|_| uniform() * 4.0).collect();
                let spread = 0.1 + 0.15 * blob as f64;
                for _ in 0..150 {
                    points.extend(
                        centre
                            .iter()
                            .map(|c| (c + (uniform() - 0.5) * spread) as f32),
                    );
                }
            }
            for _ in 0..200 {
                points.extend((0..dims).map(|_| (uniform() * 4.0) as f32));
            }
            for (eps, min_samples) in [(0.35, 10), (0.35, 60), (0.2, 30), (0.5, 150), (0.35, 2000)]
            {
                let got = dbscan(&points, dims, eps, min_samples).unwrap();
                let want = brute_force(&points, dims, eps, min_samples);
                assert_eq!(got, want, "dims {dims} eps {eps} min_samples {min_samples}");
            }
            // A budget either suffices (the same labels) or not (none), the same every run,
            // wherever it runs out (during counting, the border search or the expansion).
            let exact = dbscan(&points, dims, 0.35, 60).unwrap();
            let mut budget = 500u64;
            let (mut refused, mut answered) = (0, 0);
            while budget < 50_000_000 {
                match dbscan_within(&points, dims, 0.35, 60, budget).unwrap() {
                    None => refused += 1,
                    Some(labels) => {
                        assert_eq!(labels, exact, "budget {budget}");
                        answered += 1;
                    }
                }
                budget = budget * 5 / 4;
            }
            assert!(refused > 0 && answered > 0);
            for _ in 0..3 {
                assert_eq!(dbscan_within(&points, dims, 0.35, 60, 1000).unwrap(), None);
                assert_eq!(
                    dbscan_within(&points, dims, 0.35, 60, 50_000_000).unwrap(),
                    Some(exact.clone())
                );
            }
        }
    }
}
