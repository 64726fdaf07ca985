//! Point geometry for edge-aware control points: voxel down-sampling, PCA normals over k
//! nearest neighbours, and Fast Point Feature Histograms (Rusu, Blodow & Beetz, ICRA 2009).
//!
//! For a pair (s, t) with normals n_s, n_t and d = (p_t − p_s)/‖p_t − p_s‖, the source is the
//! point whose normal is closer to the line through both (larger |n·d|). The Darboux frame is
//! u = n_s, v = u × d, w = u × v, and the pair features are α = v·n_t, φ = u·d,
//! θ = atan2(w·n_t, u·n_t). A point's SPFH holds 11 bins for each of α ∈ [−1, 1],
//! φ ∈ [−1, 1] and θ ∈ [−π, π] over its neighbours inside the radius (at most
//! `max_neighbours`, the nearest ones); FPFH(p) = SPFH(p) + (1/k) Σ_j SPFH(p_j) / ‖p − p_j‖.
//!
//! Normals are PCA normals (eigenvector of the smallest eigenvalue of the neighbourhood
//! covariance) oriented away from the cloud's centroid, which is rotation invariant. When a
//! normal is perpendicular to that direction (a plane through the centroid) its largest
//! component is made positive instead, so a plane still gets one consistent orientation.
//!
//! On a flat surface with consistent normals every pair gives α = φ = θ = 0, so the whole
//! mass of each sub-histogram lies in its centre bin (index 5). The edge score
//! ([`EdgeScore::FlatDistance`](super::EdgeScore)) is the L1 distance of the normalised FPFH
//! (each sub-histogram summing to 1) from that flat histogram: 0 on planes, growing with
//! curvature, largest at creases and corners.

use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::grid::CellGrid;
use super::{EdgeScore, FpfhConfig, distance_key, from_distance_key, keep_least_in_order};

pub const BINS: usize = 11;
pub const HIST: usize = 3 * BINS;
/// The bin that holds 0 for α, φ and θ.
pub const FLAT_BIN: usize = 5;

pub type Histogram = [f32; HIST];

/// Representatives of a voxel grid over `points[idx]`: per occupied voxel, the point nearest
/// the mean of the voxel's points (ties to the lower index), returned as indices into
/// `points`, in voxel order. The points' cells are computed in parallel, and each point's
/// slot is the rank of its cell in a bitset of the occupied cells (a map from voxel key to
/// slot when the grid is too large for a bitset), so there is no sort of the whole index;
/// each voxel's sum runs over its points in the order of `idx`.
pub fn voxel_downsample(points: &[[f32; 3]], idx: &[usize], voxel: f32) -> Vec<usize> {
    if idx.is_empty() {
        return Vec::new();
    }
    downsample_within(points, idx, bounds(points, idx), voxel, None)
}

/// The voxel edge (`voxel`, else [`auto_voxel`]'s) and [`voxel_downsample`]'s
/// representatives at it, with the points' bounding box found once for both.
pub fn voxel_grid(
    points: &[[f32; 3]],
    idx: &[usize],
    voxel: Option<f32>,
    max_points: usize,
) -> (f32, Vec<usize>) {
    if idx.is_empty() {
        return (voxel.unwrap_or(1.0), Vec::new());
    }
    let b = bounds(points, idx);
    // The automatic search's last count has the cells of the grid it settles on: the
    // representatives start from them.
    let (voxel, occupancy) = match voxel {
        Some(v) => (v, None),
        None => auto_voxel_within(points, idx, b, max_points),
    };
    (voxel, downsample_within(points, idx, b, voxel, occupancy))
}

/// [`voxel_downsample`] of a non-empty `idx` whose bounding box is `(lo, hi)`, from the
/// grid's [`Occupancy`] when a count at the same edge has it.
fn downsample_within(
    points: &[[f32; 3]],
    idx: &[usize],
    (lo, hi): Bounds,
    voxel: f32,
    occupancy: Option<Occupancy>,
) -> Vec<usize> {
    use rustc_hash::FxHashMap as HashMap;
    if let Some(dims) = dense_dims(lo, hi, voxel, idx.len()) {
        let occ = occupancy.unwrap_or_else(|| Occupancy::new(points, idx, lo, dims, voxel));
        return downsample_dense(points, idx, occ);
    }
    // A grid too large for a bitset: slots by a map from voxel key, in order of first
    // appearance, sorted by key at the end.
    let keys_of: Vec<u64> = idx
        .par_iter()
        .with_min_len(4096)
        .map(|&i| voxel_key(points[i], lo, voxel))
        .collect();
    let mut slot_of: HashMap<u64, u32> = HashMap::default();
    let mut keys: Vec<u64> = Vec::new();
    let mut slots: Vec<u32> = Vec::with_capacity(idx.len());
    for &key in &keys_of {
        let slot = slot_of.entry(key).or_insert_with(|| {
            keys.push(key);
            keys.len() as u32 - 1
        });
        slots.push(*slot);
    }
    let best = representatives(points, idx, &slots, keys.len());
    let mut order: Vec<u32> = (0..keys.len() as u32).collect();
    order.sort_unstable_by_key(|&s| keys[s as usize]);
    order.into_iter().map(|s| best[s as usize]).collect()
}

/// The cells of a grid small enough for a bitset ([`dense_dims`]): each point's cell index
/// (x major) and the bitset of the occupied cells.
#[derive(Debug, Clone)]
struct Occupancy {
    ids: Vec<u32>,
    bits: Vec<u64>,
}

impl Occupancy {
    /// The cells of `points[idx]` on the grid of `dims` cells of edge `voxel` from `lo`,
    /// marked in parallel (a bitset per fold job, or-ed).
    fn new(points: &[[f32; 3]], idx: &[usize], lo: [f32; 3], dims: [u64; 3], voxel: f32) -> Self {
        // At most BITSET_CELLS (2^27) cells: a cell's index fits in u32.
        let ids: Vec<u32> = idx
            .par_iter()
            .with_min_len(4096)
            .map(|&i| {
                let [x, y, z] = voxel_cell(points[i], lo, voxel);
                ((x * dims[1] + y) * dims[2] + z) as u32
            })
            .collect();
        let words = (dims[0] * dims[1] * dims[2]).div_ceil(64) as usize;
        let bits = ids
            .par_chunks(65_536)
            .fold(
                || vec![0u64; words],
                |mut bits, c| {
                    for &id in c {
                        bits[(id / 64) as usize] |= 1 << (id % 64);
                    }
                    bits
                },
            )
            .reduce_with(|mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x |= y);
                a
            })
            .unwrap_or_else(|| vec![0u64; words]);
        Occupancy { ids, bits }
    }

    /// Occupied cells.
    fn count(&self) -> usize {
        self.bits.iter().map(|w| w.count_ones() as usize).sum()
    }
}

/// The cells per axis of the grid of edge `voxel` over the box `(lo, hi)`, when it has at
/// most [`BITSET_CELLS`] cells and at most 64 a point (of `n`): a grid a bitset covers.
fn dense_dims(lo: [f32; 3], hi: [f32; 3], voxel: f32, n: usize) -> Option<[u64; 3]> {
    // The largest cell coordinate per axis is the upper corner's (the cells are monotone).
    let dims = voxel_cell(hi, lo, voxel).map(|c| c + 1);
    let cells = dims[0].saturating_mul(dims[1]).saturating_mul(dims[2]);
    (cells <= BITSET_CELLS && cells <= 64 * n as u64).then_some(dims)
}

/// [`downsample_within`] on a grid a bitset covers: a point's slot is the rank of its cell
/// among the occupied ones (a popcount below it), so the slots are already in voxel order
/// and there is neither a table per cell nor a sort.
fn downsample_dense(points: &[[f32; 3]], idx: &[usize], occ: Occupancy) -> Vec<usize> {
    let Occupancy { ids, bits } = occ;
    // Occupied cells before each word.
    let mut rank = Vec::with_capacity(bits.len());
    let mut occupied = 0u32;
    for w in &bits {
        rank.push(occupied);
        occupied += w.count_ones();
    }
    let slots: Vec<u32> = ids
        .par_iter()
        .with_min_len(4096)
        .map(|&id| {
            let w = (id / 64) as usize;
            rank[w] + (bits[w] & ((1u64 << (id % 64)) - 1)).count_ones()
        })
        .collect();
    representatives(points, idx, &slots, occupied as usize)
}

/// Per slot (`0..n_slots`, `slots[k]` that of `idx[k]`), the point nearest the mean of the
/// slot's points, ties to the lower index. Each slot's sum runs over its points in the order
/// of `idx`; the nearest point is a least (distance, index), exact in any order, so it is
/// found per block of points in parallel.
fn representatives(
    points: &[[f32; 3]],
    idx: &[usize],
    slots: &[u32],
    n_slots: usize,
) -> Vec<usize> {
    const CHUNK: usize = 65_536;
    let mut sums = vec![([0.0f64; 3], 0u32); n_slots];
    for (&i, &s) in idx.iter().zip(slots) {
        let (m, n) = &mut sums[s as usize];
        for a in 0..3 {
            m[a] += points[i][a] as f64;
        }
        *n += 1;
    }
    let means: Vec<[f32; 3]> = sums
        .iter()
        .map(|(m, n)| m.map(|v| (v / *n as f64) as f32))
        .collect();
    let none = (f32::INFINITY, usize::MAX);
    idx.par_chunks(CHUNK)
        .zip(slots.par_chunks(CHUNK))
        .fold(
            || vec![none; n_slots],
            |mut best, (ic, sc)| {
                for (&i, &s) in ic.iter().zip(sc) {
                    // Positions are finite, so (distance, index) is a total order.
                    let cand = (d2(points[i], means[s as usize]), i);
                    let b = &mut best[s as usize];
                    if cand < *b {
                        *b = cand;
                    }
                }
                best
            },
        )
        .reduce_with(|mut a, b| {
            a.iter_mut().zip(&b).for_each(|(x, &y)| {
                if y < *x {
                    *x = y;
                }
            });
            a
        })
        .expect("idx is not empty")
        .into_iter()
        .map(|b| b.1)
        .collect()
}

/// Number of occupied voxels of edge `voxel` over `points[idx]`. While the grid over the
/// points' bounding box has at most [`BITSET_CELLS`] cells, and at most 64 per point, one bit
/// per cell (a bitset per rayon fold job, or-ed); otherwise sets of voxel keys per chunk,
/// united. No sort either way.
pub fn voxel_count(points: &[[f32; 3]], idx: &[usize], voxel: f32) -> usize {
    if idx.is_empty() {
        return 0;
    }
    let (lo, hi) = bounds(points, idx);
    count_cells(points, idx, lo, hi, voxel).0
}

/// [`voxel_count`] with the bounding box of `points[idx]` given, and the grid's
/// [`Occupancy`] when a bitset covers it.
fn count_cells(
    points: &[[f32; 3]],
    idx: &[usize],
    lo: [f32; 3],
    hi: [f32; 3],
    voxel: f32,
) -> (usize, Option<Occupancy>) {
    use rustc_hash::FxHashSet as HashSet;
    if let Some(dims) = dense_dims(lo, hi, voxel, idx.len()) {
        let occ = Occupancy::new(points, idx, lo, dims, voxel);
        return (occ.count(), Some(occ));
    }
    let n = idx
        .par_chunks(16_384)
        .map(|c| {
            c.iter()
                .map(|&i| voxel_key(points[i], lo, voxel))
                .collect::<HashSet<u64>>()
        })
        .reduce(HashSet::default, |mut a, mut b| {
            if a.len() < b.len() {
                std::mem::swap(&mut a, &mut b);
            }
            a.extend(b);
            a
        })
        .len();
    (n, None)
}

/// Most cells of a grid [`voxel_count`] counts with a bitset (16 MiB of bits).
pub const BITSET_CELLS: u64 = 1 << 27;

/// The largest cell coordinate of a [`voxel_key`] (21 bits).
pub(crate) const CELL_MAX: u64 = (1 << 21) - 1;

/// A voxel edge leaving at most `max_points` occupied voxels (and not much fewer): starts
/// from the surface estimate diag/√max_points and grows by the square root of the excess.
pub fn auto_voxel(points: &[[f32; 3]], idx: &[usize], max_points: usize) -> f32 {
    if idx.len() <= 1 {
        return 1.0;
    }
    auto_voxel_within(points, idx, bounds(points, idx), max_points).0
}

/// [`auto_voxel`] for `idx` whose bounding box is `(lo, hi)`, with the [`Occupancy`] of
/// the count that settled it (when a bitset covers that grid).
fn auto_voxel_within(
    points: &[[f32; 3]],
    idx: &[usize],
    (lo, hi): Bounds,
    max_points: usize,
) -> (f32, Option<Occupancy>) {
    if idx.len() <= 1 {
        return (1.0, None);
    }
    let diag = d2(lo, hi).sqrt().max(1e-6);
    let mut v = diag / (max_points as f32).sqrt();
    for _ in 0..12 {
        let (c, occ) = count_cells(points, idx, lo, hi, v);
        if c <= max_points {
            return (v, occ);
        }
        v *= ((c as f32 / max_points as f32).sqrt() * 1.02).max(1.02);
    }
    (v, None)
}

/// A bounding box: lower and upper corner.
type Bounds = ([f32; 3], [f32; 3]);

/// The bounding box of `points[idx]`, in one parallel pass: a min and a max are exact in
/// any order, so the fold gives the serial value whatever the thread count.
fn bounds(points: &[[f32; 3]], idx: &[usize]) -> Bounds {
    let empty = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    let unite = |(lo, hi): Bounds, (lo2, hi2): Bounds| {
        (
            [0, 1, 2].map(|k| lo[k].min(lo2[k])),
            [0, 1, 2].map(|k| hi[k].max(hi2[k])),
        )
    };
    idx.par_iter()
        .with_min_len(1 << 15)
        .fold(|| empty, |b, &i| unite(b, (points[i], points[i])))
        .reduce(|| empty, unite)
}

/// The cell coordinates of `p` in the grid of edge `voxel` whose cell 0 starts at `lo`, each
/// clamped to `0..=CELL_MAX`.
pub(crate) fn voxel_cell(p: [f32; 3], lo: [f32; 3], voxel: f32) -> [u64; 3] {
    // For q ≥ 0 the truncating cast is the floor, and below 0 both give 0 (NaN too): the
    // value of `floor(q).max(0) as u64` without a call to `floorf` (baseline x86-64 has no
    // rounding instruction).
    //
    // The clamp runs in f32 (CELL_MAX is exact there) and the cast goes through u32, which
    // baseline x86-64 converts in one instruction, where a cast to u64 takes a branch or
    // several: the same cells either way.
    [0, 1, 2].map(|a| (((p[a] - lo[a]) / voxel).max(0.0).min(CELL_MAX as f32) as u32) as u64)
}

/// [`voxel_cell`] packed into one key, 21 bits a coordinate, x major.
pub(crate) fn voxel_key(p: [f32; 3], lo: [f32; 3], voxel: f32) -> u64 {
    let [x, y, z] = voxel_cell(p, lo, voxel);
    (x << 42) | (y << 21) | z
}

#[inline]
pub(crate) fn d2(a: [f32; 3], b: [f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

#[inline]
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn build_tree(points: &[[f32; 3]]) -> ImmutableKdTree<f32, 3> {
    ImmutableKdTree::new_from_slice(points).expect("a k-d tree over finite points")
}

/// Eigenvector of the smallest eigenvalue of a symmetric 3×3 matrix (cyclic Jacobi, f64).
// Index loops read as the textbook rotation formulas; iterator forms would hide that.
#[allow(clippy::needless_range_loop)]
pub fn smallest_eigenvector(m: [[f64; 3]; 3]) -> [f64; 3] {
    let mut a = m;
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _ in 0..32 {
        let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
        if off < 1e-30 {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q].abs() < 1e-300 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            // A ← Jᵀ A J with the rotation J in the (p, q) plane.
            for k in 0..3 {
                let (akp, akq) = (a[k][p], a[k][q]);
                a[k][p] = c * akp - s * akq;
                a[k][q] = s * akp + c * akq;
            }
            for k in 0..3 {
                let (apk, aqk) = (a[p][k], a[q][k]);
                a[p][k] = c * apk - s * aqk;
                a[q][k] = s * apk + c * aqk;
            }
            for row in v.iter_mut() {
                let (vp, vq) = (row[p], row[q]);
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let k = (0..3)
        .min_by(|&i, &j| a[i][i].total_cmp(&a[j][j]))
        .expect("three eigenvalues");
    [v[0][k], v[1][k], v[2][k]]
}

/// The oriented PCA normal of the points `members` (indices into `points`) around `p`;
/// `c` and `scale` are the cloud's centroid and radius (see the module documentation).
fn pca_normal(
    points: &[[f32; 3]],
    members: impl Iterator<Item = usize> + Clone,
    p: [f32; 3],
    c: [f32; 3],
    scale: f32,
) -> [f32; 3] {
    let mut mean = [0.0f64; 3];
    let mut cnt = 0usize;
    for m in members.clone() {
        let q = points[m];
        for a in 0..3 {
            mean[a] += q[a] as f64;
        }
        cnt += 1;
    }
    let cnt = cnt as f64;
    mean = mean.map(|v| v / cnt);
    let mut cov = [[0.0f64; 3]; 3];
    for m in members {
        let q = points[m];
        let d = [0, 1, 2].map(|a| q[a] as f64 - mean[a]);
        for i in 0..3 {
            for j in 0..3 {
                cov[i][j] += d[i] * d[j];
            }
        }
    }
    let e = smallest_eigenvector(cov);
    let mut n = [e[0] as f32, e[1] as f32, e[2] as f32];
    let len = dot(n, n).sqrt();
    if len > 0.0 {
        n = n.map(|v| v / len);
    }
    let out = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
    let s = dot(n, out);
    let flip = if s.abs() > 1e-3 * scale.max(1e-12) {
        s < 0.0
    } else {
        let big = (0..3)
            .max_by(|&i, &j| n[i].abs().total_cmp(&n[j].abs()))
            .expect("three axes");
        n[big] < 0.0
    };
    if flip { n.map(|v| -v) } else { n }
}

fn centroid_and_scale(points: &[[f32; 3]]) -> ([f32; 3], f32) {
    let c = centroid(points);
    let scale = points
        .iter()
        .map(|&p| d2(p, c))
        .fold(0.0f32, f32::max)
        .sqrt();
    (c, scale)
}

/// PCA normals over the `k` nearest neighbours (the point included), oriented as the module
/// documentation says.
pub fn estimate_normals(points: &[[f32; 3]], k: usize) -> Vec<[f32; 3]> {
    if points.is_empty() {
        return Vec::new();
    }
    let tree = build_tree(points);
    let k = NonZero::new(k.clamp(1, points.len())).expect("k ≥ 1");
    let (c, scale) = centroid_and_scale(points);
    points
        .par_iter()
        .map(|p| {
            let nn = tree
                .query(p)
                .nearest_n::<SquaredEuclidean<f32>>(k)
                .execute();
            pca_normal(points, nn.iter().map(|r| r.item as usize), *p, c, scale)
        })
        .collect()
}

/// The normals of [`estimate_normals`] (`k` nearest, the point included), taken from the
/// neighbour lists of [`radius_neighbours`] where they hold the `k − 1` nearest others
/// (lists are sorted by distance), so the FPFH stage and the normals share one neighbour
/// search; a point whose list is shorter (fewer than `k − 1` neighbours inside the radius,
/// or `k − 1` above the list cap) gets its own k-nearest query.
pub fn normals_from_neighbours(
    points: &[[f32; 3]],
    nbrs: &[Vec<(u32, f32)>],
    k: usize,
) -> Vec<[f32; 3]> {
    if points.is_empty() {
        return Vec::new();
    }
    let k = k.clamp(1, points.len());
    let (c, scale) = centroid_and_scale(points);
    let short = nbrs.iter().any(|l| l.len() + 1 < k);
    let tree = short.then(|| build_tree(points));
    let kk = NonZero::new(k).expect("k ≥ 1");
    points
        .par_iter()
        .zip(nbrs)
        .enumerate()
        .map(|(i, (p, list))| {
            if list.len() + 1 >= k {
                let members = std::iter::once(i).chain(list[..k - 1].iter().map(|e| e.0 as usize));
                pca_normal(points, members, *p, c, scale)
            } else {
                let nn = tree
                    .as_ref()
                    .expect("built for short lists")
                    .query(p)
                    .nearest_n::<SquaredEuclidean<f32>>(kk)
                    .execute();
                pca_normal(points, nn.iter().map(|r| r.item as usize), *p, c, scale)
            }
        })
        .collect()
}

fn centroid(points: &[[f32; 3]]) -> [f32; 3] {
    let mut s = [0.0f64; 3];
    for p in points {
        for a in 0..3 {
            s[a] += p[a] as f64;
        }
    }
    let n = points.len().max(1) as f64;
    s.map(|v| (v / n) as f32)
}

/// The (α, φ, θ) of a pair, with the source chosen as the module documentation says.
pub fn pair_features(ps: [f32; 3], ns: [f32; 3], pt: [f32; 3], nt: [f32; 3]) -> [f32; 3] {
    let mut dvec = [pt[0] - ps[0], pt[1] - ps[1], pt[2] - ps[2]];
    let len = dot(dvec, dvec).sqrt();
    if len == 0.0 {
        return [0.0; 3];
    }
    dvec = dvec.map(|v| v / len);
    let (u, nt, d) = if dot(ns, dvec).abs() >= dot(nt, dvec).abs() {
        (ns, nt, dvec)
    } else {
        (nt, ns, dvec.map(|v| -v))
    };
    let mut v = cross(u, d);
    let vl = dot(v, v).sqrt();
    if vl < 1e-12 {
        // d is along the normal: the frame's v is undefined; any perpendicular will do.
        v = if u[0].abs() < 0.9 {
            cross(u, [1.0, 0.0, 0.0])
        } else {
            cross(u, [0.0, 1.0, 0.0])
        };
        let l = dot(v, v).sqrt();
        v = v.map(|x| x / l);
    } else {
        v = v.map(|x| x / vl);
    }
    let w = cross(u, v);
    let alpha = dot(v, nt);
    let phi = dot(u, d);
    let theta = dot(w, nt).atan2(dot(u, nt));
    [alpha, phi, theta]
}

fn bin_of(x: f32, lo: f32, hi: f32) -> usize {
    // The truncating cast of the value clamped at 0 is `floor(b).max(0)` (as in
    // [`voxel_cell`]), without a call to `floorf`.
    let b = (x - lo) / (hi - lo) * BINS as f32;
    // Clamped in f32 and cast through u32 (one instruction) as `voxel_cell` does.
    b.max(0.0).min((BINS - 1) as f32) as u32 as usize
}

/// Neighbour lists inside `radius` (at most `max_nn` nearest, the point itself excluded),
/// with distances, sorted by distance (ties by index).
///
/// Search: the points are bucketed on a grid of cells of edge `radius` (sorted by cell, so a
/// cell is one contiguous run), and each point scans the 27 cells around its own; every point
/// inside the radius lies in one of them. On a voxel-downsampled surface a cell holds a few
/// dozen points, so this costs a few hundred distance evaluations per point and no tree
/// descent.
pub fn radius_neighbours(points: &[[f32; 3]], radius: f32, max_nn: usize) -> Vec<Vec<(u32, f32)>> {
    if points.is_empty() {
        return Vec::new();
    }
    let grid = CellGrid::new(points, radius);
    let r2 = radius * radius;
    points
        .par_iter()
        .enumerate()
        .with_min_len(256)
        .map_init(Vec::new, |cand: &mut Vec<u64>, (i, p)| {
            cand.clear();
            grid.for_each_near(*p, |j| {
                if j as usize != i {
                    let d = d2(*p, points[j as usize]);
                    if d <= r2 {
                        // Ordered by (distance, index) as an integer key.
                        cand.push(distance_key(d, j));
                    }
                }
            });
            keep_least_in_order(cand, max_nn);
            cand.iter()
                .map(|&key| {
                    let (d, j) = from_distance_key(key);
                    (j, d.sqrt())
                })
                .collect()
        })
        .collect()
}

/// Raw SPFH counts per point.
pub fn spfh(points: &[[f32; 3]], normals: &[[f32; 3]], nbrs: &[Vec<(u32, f32)>]) -> Vec<Histogram> {
    use std::f32::consts::PI;
    nbrs.par_iter()
        .enumerate()
        .map(|(i, list)| {
            let mut h = [0.0f32; HIST];
            for &(j, _) in list {
                let j = j as usize;
                let [a, f, t] = pair_features(points[i], normals[i], points[j], normals[j]);
                h[bin_of(a, -1.0, 1.0)] += 1.0;
                h[BINS + bin_of(f, -1.0, 1.0)] += 1.0;
                h[2 * BINS + bin_of(t, -PI, PI)] += 1.0;
            }
            h
        })
        .collect()
}

fn normalise(mut h: Histogram) -> Histogram {
    for s in 0..3 {
        let sum: f32 = h[s * BINS..(s + 1) * BINS].iter().sum();
        if sum > 0.0 {
            h[s * BINS..(s + 1) * BINS]
                .iter_mut()
                .for_each(|v| *v /= sum);
        }
    }
    h
}

/// FPFH per point. `normalised` gives each sub-histogram a sum of 1 (SPFHs are normalised
/// first, so a neighbour counts by its distance, not by how many neighbours it has); otherwise
/// raw SPFH counts are combined, which is what [`EdgeScore::Mass`] ranks.
pub fn fpfh_from_parts(
    spfh: &[Histogram],
    nbrs: &[Vec<(u32, f32)>],
    normalised: bool,
) -> Vec<Histogram> {
    let base: Vec<Histogram> = if normalised {
        spfh.par_iter().map(|&h| normalise(h)).collect()
    } else {
        spfh.to_vec()
    };
    nbrs.par_iter()
        .enumerate()
        .map(|(i, list)| {
            let mut h = base[i];
            if !list.is_empty() {
                let k = list.len() as f32;
                for &(j, d) in list {
                    if d <= 0.0 {
                        continue;
                    }
                    let wgt = 1.0 / (k * d);
                    for (o, &v) in h.iter_mut().zip(&base[j as usize]) {
                        *o += wgt * v;
                    }
                }
            }
            if normalised { normalise(h) } else { h }
        })
        .collect()
}

/// Normals (PCA over `normal_k`) and normalised FPFHs of a whole cloud.
pub fn fpfh(points: &[[f32; 3]], normal_k: usize, radius: f32, max_nn: usize) -> Vec<Histogram> {
    let nbrs = radius_neighbours(points, radius, max_nn);
    let normals = normals_from_neighbours(points, &nbrs, normal_k);
    let s = spfh(points, &normals, &nbrs);
    fpfh_from_parts(&s, &nbrs, true)
}

/// L1 distance of a normalised FPFH from the flat-surface histogram: 2·(3 − Σ centre bins).
pub fn flat_distance(h: &Histogram) -> f32 {
    2.0 * (3.0 - h[FLAT_BIN] - h[BINS + FLAT_BIN] - h[2 * BINS + FLAT_BIN]).max(0.0)
}

/// Seconds spent by the steps of [`edge_scores`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EdgeTimes {
    pub neighbours: f64,
    pub normals: f64,
    /// SPFH, FPFH and the score.
    pub fpfh: f64,
}

/// Edge scores of a cloud under the chosen rule. One radius search serves the normals and
/// the histograms.
pub fn edge_scores(points: &[[f32; 3]], cfg: &FpfhConfig, radius: f32) -> (Vec<f32>, EdgeTimes) {
    let mut times = EdgeTimes::default();
    let t = std::time::Instant::now();
    let nbrs = radius_neighbours(points, radius, cfg.max_neighbours);
    times.neighbours = t.elapsed().as_secs_f64();
    let t = std::time::Instant::now();
    let normals = normals_from_neighbours(points, &nbrs, cfg.normal_k);
    times.normals = t.elapsed().as_secs_f64();
    let t = std::time::Instant::now();
    let s = spfh(points, &normals, &nbrs);
    let scores = match cfg.score {
        EdgeScore::FlatDistance => fpfh_from_parts(&s, &nbrs, true)
            .iter()
            .map(flat_distance)
            .collect(),
        EdgeScore::Mass => fpfh_from_parts(&s, &nbrs, false)
            .iter()
            .map(|h| h.iter().sum())
            .collect(),
    };
    times.fpfh = t.elapsed().as_secs_f64();
    (scores, times)
}

/// What FPFH selection did.
#[derive(Debug, Clone)]
pub struct EdgeSelection {
    /// Chosen indices into the original point array, best score first.
    pub indices: Vec<usize>,
    pub voxel: f32,
    pub radius: f32,
    /// Points left after the voxel grid.
    pub n_voxels: usize,
    /// Seconds of the voxel grid (with the automatic voxel search).
    pub seconds_voxel: f64,
    pub times: EdgeTimes,
}

/// The `m` most edge-like of `points[candidates]` after voxel down-sampling.
pub fn select_edge_points(
    points: &[[f32; 3]],
    candidates: &[usize],
    m: usize,
    cfg: &FpfhConfig,
) -> EdgeSelection {
    let t = std::time::Instant::now();
    let (voxel, reps) = voxel_grid(points, candidates, cfg.voxel, cfg.max_points);
    let radius = cfg.radius.unwrap_or(5.0 * voxel);
    let seconds_voxel = t.elapsed().as_secs_f64();
    let sub: Vec<[f32; 3]> = reps.iter().map(|&i| points[i]).collect();
    let (scores, times) = edge_scores(&sub, cfg, radius);
    let mut order: Vec<usize> = (0..sub.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    order.truncate(m);
    EdgeSelection {
        indices: order.iter().map(|&k| reps[k]).collect(),
        voxel,
        radius,
        n_voxels: reps.len(),
        seconds_voxel,
        times,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grid over the surface of the axis-aligned cube [0, 1]³, `g` samples per edge.
    fn cube(g: usize) -> Vec<[f32; 3]> {
        let mut v = Vec::new();
        let t = |i: usize| i as f32 / (g - 1) as f32;
        for i in 0..g {
            for j in 0..g {
                for axis in 0..3 {
                    for side in [0.0, 1.0] {
                        let mut p = [t(i), t(j), t(i)];
                        p[axis] = side;
                        p[(axis + 1) % 3] = t(i);
                        p[(axis + 2) % 3] = t(j);
                        v.push(p);
                    }
                }
            }
        }
        // Edges and corners were generated by several faces: keep one copy.
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v.dedup();
        v
    }

    fn edge_distance(p: [f32; 3]) -> f32 {
        // Distance to the nearest cube edge for a point on the surface: the second smallest
        // distance to a face plane.
        let mut d: Vec<f32> = p.iter().map(|&c| c.min(1.0 - c)).collect();
        d.sort_by(|a, b| a.total_cmp(b));
        d[1]
    }

    #[test]
    fn bins_equal_the_floor_definition() {
        let by_floor = |x: f32, lo: f32, hi: f32| {
            let b = ((x - lo) / (hi - lo) * BINS as f32).floor();
            (b.max(0.0) as usize).min(BINS - 1)
        };
        let pi = std::f32::consts::PI;
        let mut xs: Vec<f32> = (-300..=300).map(|i| i as f32 / 250.0).collect();
        // Bin edges, just either side of them, beyond the range, and NaN.
        for k in 0..=BINS {
            let e = -1.0 + 2.0 * k as f32 / BINS as f32;
            xs.extend([e, e.next_up(), e.next_down()]);
        }
        xs.extend([-5.0, 5.0, -0.0, f32::NAN, pi, -pi]);
        for &x in &xs {
            assert_eq!(bin_of(x, -1.0, 1.0), by_floor(x, -1.0, 1.0), "x {x}");
            assert_eq!(bin_of(x * pi, -pi, pi), by_floor(x * pi, -pi, pi), "x {x}");
        }
    }

    #[test]
    fn voxel_cells_equal_the_floor_definition() {
        let by_floor = |p: [f32; 3], lo: [f32; 3], voxel: f32| {
            [0, 1, 2].map(|a| (((p[a] - lo[a]) / voxel).floor().max(0.0) as u64).min(CELL_MAX))
        };
        let lo = [-1.0f32, 0.0, 2.5];
        let voxel = 0.05f32;
        let mut vs: Vec<f32> = (-200..=200).map(|i| i as f32 * 0.013).collect();
        // Cell edges and either side of them, below the corner, at and past the largest cell,
        // infinities and NaN.
        for k in 0..40 {
            let e = k as f32 * voxel;
            vs.extend([e, e.next_up(), e.next_down()]);
        }
        let top = CELL_MAX as f32 * voxel;
        vs.extend([top, top.next_up(), top.next_down(), 2.0 * top, 1e30]);
        vs.extend([-1e30, f32::INFINITY, f32::NEG_INFINITY, f32::NAN, -0.0]);
        for &v in &vs {
            let p = [lo[0] + v, lo[1] + v, v];
            assert_eq!(voxel_cell(p, lo, voxel), by_floor(p, lo, voxel), "p {p:?}");
        }
    }

    #[test]
    fn smallest_eigenvector_of_a_diagonal_and_a_rotated_matrix() {
        let e = smallest_eigenvector([[3.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 2.0]]);
        assert!((e[1].abs() - 1.0).abs() < 1e-9);
        // Covariance of points on the plane x + y + z = 0.
        let n = [1.0 / 3f64.sqrt(); 3];
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = if i == j { 1.0 } else { 0.0 } - n[i] * n[j];
            }
        }
        let e = smallest_eigenvector(m);
        let c = e[0] * n[0] + e[1] * n[1] + e[2] * n[2];
        assert!((c.abs() - 1.0).abs() < 1e-9, "{e:?}");
    }

    #[test]
    fn fpfh_of_a_plane_sits_in_the_flat_bins() {
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                // A tilted plane, not through the origin.
                let (x, y) = (i as f32 * 0.05, j as f32 * 0.05);
                pts.push([x, y, 0.3 * x - 0.2 * y + 1.0]);
            }
        }
        let h = fpfh(&pts, 12, 0.16, 50);
        for (i, hist) in h.iter().enumerate() {
            for s in 0..3 {
                assert!(
                    hist[s * BINS + FLAT_BIN] > 0.999,
                    "point {i} sub-histogram {s}: {:?}",
                    &hist[s * BINS..(s + 1) * BINS]
                );
            }
            assert!(flat_distance(hist) < 1e-3);
        }
    }

    #[test]
    fn fpfh_edges_and_corners_of_a_cube_score_highest() {
        let pts = cube(26);
        let r = 0.1;
        let cfg = FpfhConfig {
            normal_k: 8,
            ..FpfhConfig::default()
        };
        let (scores, _) = edge_scores(&pts, &cfg, r);
        let far: Vec<f32> = (0..pts.len())
            .filter(|&i| edge_distance(pts[i]) > 2.5 * r)
            .map(|i| scores[i])
            .collect();
        assert!(!far.is_empty());
        assert!(far.iter().all(|&s| s < 1e-3), "face interiors are flat");
        let near: Vec<f32> = (0..pts.len())
            .filter(|&i| edge_distance(pts[i]) < 1e-6)
            .map(|i| scores[i])
            .collect();
        let min_near = near.iter().copied().fold(f32::INFINITY, f32::min);
        assert!(min_near > 0.5, "points on edges score high: {min_near}");
        // The top scorers are on or next to an edge.
        let mut order: Vec<usize> = (0..pts.len()).collect();
        order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
        for &i in &order[..near.len()] {
            assert!(edge_distance(pts[i]) <= 0.08, "{:?} {}", pts[i], scores[i]);
        }
        // Corners score at least as high as the median edge point.
        let corner: Vec<f32> = (0..pts.len())
            .filter(|&i| pts[i].iter().all(|&c| c == 0.0 || c == 1.0))
            .map(|i| scores[i])
            .collect();
        assert_eq!(corner.len(), 8);
        let mut ns = near.clone();
        ns.sort_by(|a, b| a.total_cmp(b));
        let median = ns[ns.len() / 2];
        assert!(
            corner.iter().all(|&c| c >= median * 0.9),
            "{corner:?} vs {median}"
        );
    }

    #[test]
    fn fpfh_is_invariant_to_rotating_the_cloud() {
        // Random samples, not a grid: a grid has equidistant neighbours, and which of them a
        // k-nearest query keeps would change with rounding under rotation.
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let pts: Vec<[f32; 3]> = (0..3000)
            .map(|_| {
                let mut p: [f32; 3] = [rng.random(), rng.random(), rng.random()];
                let axis = rng.random_range(0..3);
                p[axis] = if rng.random::<bool>() { 1.0 } else { 0.0 };
                p
            })
            .collect();
        let (s, c) = (0.7f32.sin(), 0.7f32.cos());
        let (s2, c2) = (1.1f32.sin(), 1.1f32.cos());
        let rot = |p: [f32; 3]| {
            let q = [c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]];
            [q[0], c2 * q[1] - s2 * q[2], s2 * q[1] + c2 * q[2]]
        };
        let rotated: Vec<[f32; 3]> = pts
            .iter()
            .map(|&p| rot(p))
            .map(|p| [p[0] + 3.0, p[1] - 1.0, p[2] + 0.5])
            .collect();
        let a = fpfh(&pts, 12, 0.15, 50);
        let b = fpfh(&rotated, 12, 0.15, 50);
        let mut worst = 0.0f32;
        for (ha, hb) in a.iter().zip(&b) {
            let l1: f32 = ha.iter().zip(hb).map(|(x, y)| (x - y).abs()).sum();
            worst = worst.max(l1);
        }
        // Bin edges can move a pair feature by one bin under float rounding; allow a little.
        let mean: f32 = a
            .iter()
            .zip(&b)
            .map(|(ha, hb)| ha.iter().zip(hb).map(|(x, y)| (x - y).abs()).sum::<f32>())
            .sum::<f32>()
            / a.len() as f32;
        assert!(mean < 0.01, "mean L1 {mean}, worst {worst}");
    }

    /// Random points on three faces of a box, with a few exact duplicates.
    fn box_faces(n: usize, seed: u64) -> Vec<[f32; 3]> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut pts: Vec<[f32; 3]> = (0..n)
            .map(|_| {
                let mut p: [f32; 3] = [rng.random(), rng.random(), rng.random()];
                p[rng.random_range(0..3)] = 0.0;
                p
            })
            .collect();
        for i in (0..n).step_by(97) {
            pts.push(pts[i]);
        }
        pts
    }

    #[test]
    fn radius_neighbours_equal_a_k_d_tree_search() {
        let pts = box_faces(4000, 11);
        let tree = build_tree(&pts);
        for &(radius, max_nn) in &[(0.05f32, 50usize), (0.1, 8), (0.3, 200)] {
            let got = radius_neighbours(&pts, radius, max_nn);
            for (i, list) in got.iter().enumerate() {
                // Every neighbour inside the radius, the nearest first, at most max_nn (the
                // tree gives the candidates, distances are recomputed as the search does).
                let mut all: Vec<(f32, u32)> = tree
                    .query(&pts[i])
                    .within::<SquaredEuclidean<f32>>(1.01 * radius * radius)
                    .execute()
                    .into_iter()
                    .filter(|r| r.item as usize != i)
                    .map(|r| (d2(pts[i], pts[r.item as usize]), r.item))
                    .filter(|e| e.0 <= radius * radius)
                    .collect();
                all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                all.truncate(max_nn);
                let want: Vec<(u32, f32)> = all.iter().map(|&(d, j)| (j, d.sqrt())).collect();
                assert_eq!(list, &want, "point {i}, radius {radius}");
            }
        }
        assert!(radius_neighbours(&[], 0.1, 5).is_empty());
    }

    #[test]
    fn normals_from_neighbours_equal_their_own_k_nearest_search() {
        let pts = box_faces(3000, 12);
        let k = 12;
        let want = estimate_normals(&pts, k);
        // Lists that hold the k − 1 nearest (most points), and lists too short for it (a tiny
        // radius): both must give the k-nearest normals.
        for radius in [0.2f32, 0.01] {
            let nbrs = radius_neighbours(&pts, radius, 50);
            let got = normals_from_neighbours(&pts, &nbrs, k);
            let mut same = 0;
            for (a, b) in got.iter().zip(&want) {
                if (0..3).all(|j| (a[j] - b[j]).abs() < 1e-5) {
                    same += 1;
                }
            }
            // Exact ties in distance may order neighbours differently: allow the duplicates.
            assert!(
                same + 40 >= pts.len(),
                "radius {radius}: {same} of {}",
                pts.len()
            );
        }
    }

    #[test]
    fn voxel_downsample_keeps_one_point_per_voxel() {
        let pts: Vec<[f32; 3]> = (0..1000)
            .map(|i| {
                [
                    (i % 10) as f32 * 0.01,
                    (i / 10 % 10) as f32 * 0.01,
                    (i / 100) as f32 * 0.01,
                ]
            })
            .collect();
        let all: Vec<usize> = (0..pts.len()).collect();
        assert_eq!(voxel_downsample(&pts, &all, 0.05).len(), 8);
        assert_eq!(voxel_count(&pts, &all, 0.05), 8);
        let v = auto_voxel(&pts, &all, 100);
        assert!(voxel_count(&pts, &all, v) <= 100);
    }

    /// Voxel representatives by sorting (key, index) pairs: the definition.
    fn downsample_by_sort(points: &[[f32; 3]], idx: &[usize], voxel: f32) -> Vec<usize> {
        let lo = bounds(points, idx).0;
        let mut keyed: Vec<(u64, usize)> = idx
            .iter()
            .map(|&i| (voxel_key(points[i], lo, voxel), i))
            .collect();
        keyed.sort_unstable();
        keyed
            .chunk_by(|a, b| a.0 == b.0)
            .map(|run| {
                let mut m = [0.0f64; 3];
                for &(_, i) in run {
                    (0..3).for_each(|a| m[a] += points[i][a] as f64);
                }
                let m = m.map(|v| (v / run.len() as f64) as f32);
                run.iter()
                    .map(|&(_, i)| (d2(points[i], m), i))
                    .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
                    .unwrap()
                    .1
            })
            .collect()
    }

    #[test]
    fn voxel_grid_counts_and_representatives_match_their_definition() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut pts: Vec<[f32; 3]> = (0..20_000)
            .map(|_| {
                [
                    rng.random::<f32>() * 3.0,
                    rng.random::<f32>() * 2.0,
                    rng.random::<f32>() * 0.1,
                ]
            })
            .collect();
        // Exact duplicates (ties for the representative) and points on cell borders.
        for i in 0..200 {
            pts.push(pts[i * 7]);
            pts.push([0.05 * (i % 20) as f32, 0.05 * (i / 20) as f32, 0.0]);
        }
        let all: Vec<usize> = (0..pts.len()).collect();
        let some: Vec<usize> = (0..pts.len()).filter(|i| i % 3 != 1).collect();
        for idx in [&all, &some] {
            for voxel in [0.05f32, 0.013, 0.3, 10.0] {
                let reps = voxel_downsample(&pts, idx, voxel);
                assert_eq!(reps, downsample_by_sort(&pts, idx, voxel), "voxel {voxel}");
                assert_eq!(voxel_grid(&pts, idx, Some(voxel), 1), (voxel, reps.clone()));
                assert_eq!(voxel_count(&pts, idx, voxel), reps.len(), "voxel {voxel}");
            }
        }
        // The automatic voxel through the shared bounding box: the same edge and points.
        for max_points in [50, 2_000, 100_000] {
            let v = auto_voxel(&pts, &all, max_points);
            assert_eq!(
                voxel_grid(&pts, &all, None, max_points),
                (v, voxel_downsample(&pts, &all, v))
            );
        }
        // A grid too large for the bitset (a far point stretches the box) counts by keys.
        let mut far = pts.clone();
        far.push([5.0e4, 5.0e4, 5.0e4]);
        let all: Vec<usize> = (0..far.len()).collect();
        let voxel = 0.05;
        let lo = bounds(&far, &all).0;
        let [x, y, _] = voxel_cell(far[far.len() - 1], lo, voxel);
        assert!(x * y > BITSET_CELLS);
        assert_eq!(
            voxel_count(&far, &all, voxel),
            downsample_by_sort(&far, &all, voxel).len()
        );
        assert_eq!(voxel_count(&far, &[], voxel), 0);
        assert!(voxel_downsample(&far, &[], voxel).is_empty());
    }
}
