//! An exact brute-force nearest-row search through a matrix product, for the follow stage's
//! chunk searches when the centres are few.
//!
//! The follow stage's join radius (2 T) holds most centres, so a k-d tree over a hundred or
//! two centres in 9-d prunes little and its searches cost about a scan. A scan written as a
//! matrix product does the same work at the machine's widest vectors: with `q = x − o` and
//! `c′ = c − o` (o the centres' mean, which keeps the numbers small),
//! `‖q − c′‖² = ‖q‖² + ‖c′‖² − 2 q·c′`, and the block of queries × centres of `‖c′‖² − 2 q·c′`
//! is one single-precision GEMM (`ndarray`'s, which picks its AVX2/FMA kernel at run time).
//!
//! The product's distances are rounded differently from a scan's, so they only choose
//! candidates: every centre whose product distance is within twice a rounding bound of the
//! row's smallest gets its distance computed exactly as [`super::dist2`] does (the dimensions
//! summed in order, in f32), and the answer is the smallest of those, ties to the lower row
//! index. The bound, `(4·dim + 16) · ε · (‖q‖² + max ‖c′‖²)`, is about twice what the
//! product, the shift and the scan's own rounding can add up to (each is at most a few `dim·ε`
//! of `‖q‖² + ‖c′‖²`), so a centre left out is farther than the answer in the scan's own numbers
//! too, and every answer equals [`super::kdtree::KdTree::nearest_within`] over the same rows.
//! A test checks that against a scan on rows with ties, duplicates and large offsets.

use ndarray::{ArrayView2, ArrayViewMut2, linalg::general_mat_mul};

use super::dist2;

/// Queries per matrix product: the product block (`BLOCK × k` floats) stays in cache.
pub const BLOCK: usize = 128;

/// The rows (centres) of a search, shifted and transposed for the product.
#[derive(Debug, Clone)]
pub struct CentreScan<'a> {
    dim: usize,
    rows: &'a [f32],
    origin: Vec<f32>,
    /// The rows less `origin`, row-major.
    shifted: Vec<f32>,
    /// `‖c′_j‖²`.
    norm: Vec<f32>,
    max_norm: f32,
}

impl<'a> CentreScan<'a> {
    /// A search over the rows of `rows` (row-major, `dim` columns).
    pub fn new(rows: &'a [f32], dim: usize) -> CentreScan<'a> {
        assert!(dim > 0 && rows.len().is_multiple_of(dim));
        let k = rows.len() / dim;
        let mut origin = vec![0.0f64; dim];
        for r in rows.chunks_exact(dim) {
            for (o, &v) in origin.iter_mut().zip(r) {
                *o += v as f64;
            }
        }
        let origin: Vec<f32> = origin
            .iter()
            .map(|&s| if k > 0 { (s / k as f64) as f32 } else { 0.0 })
            .collect();
        let mut shifted = vec![0.0f32; dim * k];
        let mut norm = vec![0.0f32; k];
        for ((r, sh), nj) in rows
            .chunks_exact(dim)
            .zip(shifted.chunks_exact_mut(dim))
            .zip(&mut norm)
        {
            let mut s = 0.0f32;
            for ((t, &v), &o) in sh.iter_mut().zip(r).zip(&origin) {
                *t = v - o;
                s += *t * *t;
            }
            *nj = s;
        }
        let max_norm = norm.iter().copied().fold(0.0f32, f32::max);
        CentreScan {
            dim,
            rows,
            origin,
            shifted,
            norm,
            max_norm,
        }
    }

    /// The rows searched.
    fn len(&self) -> usize {
        self.norm.len()
    }

    /// For every query row of `xs` (row-major, `dim` columns), the nearest row within squared
    /// distance `r2` (inclusive) as (row id, squared distance), ties to the lower id, or
    /// `None`: what a scan over the rows in index order answers. Appends to `out`.
    pub fn nearest_within(&self, xs: &[f32], r2: f32, out: &mut Vec<Option<(u32, f32)>>) {
        let dim = self.dim;
        let k = self.len();
        if k == 0 || r2.is_nan() {
            out.extend(std::iter::repeat_n(None, xs.len() / dim));
            return;
        }
        let tol_scale = (4 * dim + 16) as f32 * f32::EPSILON;
        let mut q = vec![0.0f32; BLOCK * dim];
        // Centres × queries, so that the pass below runs along contiguous queries.
        let mut prod = vec![0.0f32; k * BLOCK];
        let c = ArrayView2::from_shape((k, dim), &self.shifted).expect("shape");
        for block in xs.chunks(BLOCK * dim) {
            let m = block.len() / dim;
            let mut qn = [0.0f32; BLOCK];
            for (i, (x, qi)) in block
                .chunks_exact(dim)
                .zip(q.chunks_exact_mut(dim))
                .enumerate()
            {
                let mut s = 0.0f32;
                for ((v, &xv), &o) in qi.iter_mut().zip(x).zip(&self.origin) {
                    *v = xv - o;
                    s += *v * *v;
                }
                qn[i] = s;
            }
            let qa = ArrayView2::from_shape((m, dim), &q[..m * dim]).expect("shape");
            let p = &mut prod[..k * m];
            let mut pa = ArrayViewMut2::from_shape((k, m), &mut *p).expect("shape");
            // prod = −2 c′·q
            general_mat_mul(-2.0, &c, &qa.t(), 0.0, &mut pa);
            // Per query: the least of ‖c′‖² − 2 c′·q over the centres, where, and the next,
            // for LANES queries at a time (their running values stay in registers while the
            // pass runs down their columns).
            let mut lows = [Lowest::NONE; BLOCK];
            let full = m - m % LANES;
            for i0 in (0..full).step_by(LANES) {
                lows[i0..i0 + LANES].copy_from_slice(&lowest::<LANES>(p, m, i0, &self.norm));
            }
            for (i0, low) in lows.iter_mut().enumerate().take(m).skip(full) {
                *low = lowest::<1>(p, m, i0, &self.norm)[0];
            }
            for (i, x) in block.chunks_exact(dim).enumerate() {
                out.push(self.settle(x, &lows[i], i, m, p, qn[i], r2, tol_scale));
            }
        }
    }

    /// The exact answer for query `i` of a block of `m` from its least product distances
    /// (without `‖q‖²`), going back to its column of `prod` when the two least are close.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn settle(
        &self,
        x: &[f32],
        low: &Lowest,
        i: usize,
        m: usize,
        prod: &[f32],
        qn: f32,
        r2: f32,
        tol_scale: f32,
    ) -> Option<(u32, f32)> {
        // A relative bound, plus an absolute one for numbers near the subnormal range.
        let tol = tol_scale * (qn + self.max_norm + (qn + low.least).abs())
            + (4 * self.dim + 16) as f32 * f32::MIN_POSITIVE;
        if qn + low.least > r2 + 2.0 * tol {
            return None;
        }
        let cut = low.least + 2.0 * tol;
        let dim = self.dim;
        let exact = |j: usize| dist2(x, &self.rows[j * dim..(j + 1) * dim]);
        let best = if low.second > cut {
            // The usual case: one candidate.
            (low.at as u32, exact(low.at))
        } else {
            // The least (distance, index), as the tree and a scan rank them.
            let mut best = (u32::MAX, f32::INFINITY);
            for (j, &cn) in self.norm.iter().enumerate() {
                if prod[j * m + i] + cn <= cut {
                    let d = exact(j);
                    if best.0 == u32::MAX || d < best.1 {
                        best = (j as u32, d);
                    }
                }
            }
            best
        };
        (best.0 != u32::MAX && best.1 <= r2).then_some(best)
    }
}

/// Queries whose least product distances one pass of [`lowest`] keeps.
const LANES: usize = 8;

/// For the `L` queries `i0..i0 + L` of a block of `m` (columns of `prod`, centres × queries),
/// the least of `prod + ‖c′‖²` over the centres, the first centre that has it, and the next
/// least (equal to the least on a tie). The three run in arrays of `L` (registers) while
/// the pass runs down the queries' columns.
#[inline(always)]
fn lowest<const L: usize>(prod: &[f32], m: usize, i0: usize, norm: &[f32]) -> [Lowest; L] {
    let mut least = [f32::INFINITY; L];
    let mut second = [f32::INFINITY; L];
    let mut at = [0u32; L];
    for (j, &cn) in norm.iter().enumerate() {
        let row: &[f32; L] = prod[j * m + i0..j * m + i0 + L]
            .try_into()
            .expect("L columns");
        let j = j as u32;
        for t in 0..L {
            let v = row[t] + cn;
            let lt = v < least[t];
            let hi = if lt { least[t] } else { v };
            second[t] = if hi < second[t] { hi } else { second[t] };
            // A blend by mask, which vectorises (a select here becomes a branch).
            let mask = (lt as u32).wrapping_neg();
            at[t] = (j & mask) | (at[t] & !mask);
            least[t] = if lt { v } else { least[t] };
        }
    }
    std::array::from_fn(|t| Lowest {
        least: least[t],
        at: at[t] as usize,
        second: second[t],
    })
}

/// A query's least product distance, at which centre (the first of equals), and the next
/// least (equal to the least on a tie).
#[derive(Debug, Clone, Copy)]
struct Lowest {
    least: f32,
    at: usize,
    second: f32,
}

impl Lowest {
    /// Before any centre.
    const NONE: Lowest = Lowest {
        least: f32::INFINITY,
        at: 0,
        second: f32::INFINITY,
    };
}

#[cfg(test)]
mod tests {
    use super::super::kdtree::KdTree;
    use super::*;
    use rand::{Rng, SeedableRng};

    fn brute(rows: &[f32], dim: usize, x: &[f32], r2: f32) -> Option<(u32, f32)> {
        let mut best = (u32::MAX, f32::INFINITY);
        for (j, r) in rows.chunks_exact(dim).enumerate() {
            let d = dist2(x, r);
            if d < best.1 {
                best = (j as u32, d);
            }
        }
        (best.0 != u32::MAX && best.1 <= r2).then_some(best)
    }

    #[test]
    fn scan_answers_equal_a_scan_in_index_order() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for &(dim, k, offset) in &[
            (9usize, 108usize, 0.0f32),
            (3, 5, 1000.0),
            (19, 300, 50.0),
            (1, 1, 0.0),
        ] {
            // Centres on a coarse lattice (so distances tie), with duplicated rows, far from
            // the origin by `offset`.
            let mut rows: Vec<f32> = (0..k * dim)
                .map(|_| offset + rng.random_range(0..6) as f32 * 0.5)
                .collect();
            if k > 2 {
                let (a, b) = rows.split_at_mut(dim);
                b[..dim].copy_from_slice(a);
            }
            let scan = CentreScan::new(&rows, dim);
            let tree = KdTree::new(&rows, dim);
            let n = 1000;
            let xs: Vec<f32> = (0..n * dim)
                .map(|i| {
                    if i % 3 == 0 {
                        // queries on the lattice too: exact ties
                        offset + rng.random_range(0..6) as f32 * 0.5
                    } else {
                        offset + rng.random_range(-0.5f32..3.0)
                    }
                })
                .collect();
            for r2 in [f32::INFINITY, 0.5, 0.0] {
                let mut got = Vec::new();
                scan.nearest_within(&xs, r2, &mut got);
                assert_eq!(got.len(), n);
                for (i, x) in xs.chunks_exact(dim).enumerate() {
                    let want = brute(&rows, dim, x, r2);
                    assert_eq!(
                        got[i], want,
                        "dim {dim} k {k} offset {offset} r2 {r2} query {i}"
                    );
                    assert_eq!(tree.nearest_within(x, r2), want);
                }
            }
        }
    }

    #[test]
    fn scan_answers_equal_a_scan_near_the_subnormal_range() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let rows: Vec<f32> = (0..60)
            .map(|_| rng.random_range(-6e-23f32..6e-23))
            .collect();
        let scan = CentreScan::new(&rows, 3);
        let xs: Vec<f32> = (0..300)
            .map(|_| rng.random_range(-6e-23f32..6e-23))
            .collect();
        let mut got = Vec::new();
        scan.nearest_within(&xs, f32::INFINITY, &mut got);
        for (i, x) in xs.chunks_exact(3).enumerate() {
            assert_eq!(got[i], brute(&rows, 3, x, f32::INFINITY), "query {i}");
        }
    }

    #[test]
    fn scan_over_no_rows_finds_nothing() {
        let rows: Vec<f32> = Vec::new();
        let scan = CentreScan::new(&rows, 4);
        let mut got = Vec::new();
        scan.nearest_within(&[0.0; 8], f32::INFINITY, &mut got);
        assert_eq!(got, vec![None, None]);
    }
}
