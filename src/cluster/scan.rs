//! An exact brute-force nearest-row search, for the follow stage's chunk searches when the
//! centres are few.
//!
//! The follow stage's join radius (2 T) holds most centres, so a k-d tree over a hundred or
//! two centres in 9-d prunes little and its searches cost about a scan. The scan is written
//! to run at the width of the machine's vectors: with `q = x − o` and `c′ = c − o` (o the
//! centres' mean, which keeps the numbers small), `‖q − c′‖² = ‖q‖² + ‖c′‖² − 2 q·c′`, and
//! for 16 queries at a time (one per vector lane) a pass down the centres computes
//! `‖c′‖² + q·(−2c′)`, one multiply-add per dimension, keeping the least, where it is and
//! the next least in registers. Nothing goes to memory between centres.
//!
//! Two passes compute the same thing:
//! - on x86-64 with AVX2 and FMA (checked at run time), two 8-lane vectors of queries against
//!   two centres a step (four independent chains of fused multiply-adds), the queries'
//!   columns held in registers, in a copy of the pass for each width up to 16 columns;
//! - elsewhere, and for wider rows, a portable pass of plain arrays that the compiler
//!   vectorises for the baseline target, a multiply and an add per dimension.
//!
//! The product distances are rounded differently from a scan's (and between the two
//! passes), so they only choose candidates: every centre whose product distance is within
//! twice a rounding bound of the row's smallest gets its distance computed exactly as
//! [`super::dist2`] does (the dimensions summed in order, in f32), and the answer is the
//! smallest of those, ties to the lower row index. The bound, `(4·dim + 16) · ε · (‖q‖² +
//! max ‖c′‖²)`, is about twice what the product, the shift and the scan's own rounding can add
//! up to (each is at most a few `dim·ε` of `‖q‖² + ‖c′‖²`), so a centre left out is farther
//! than the answer in the scan's own numbers too, and every answer equals
//! [`super::kdtree::KdTree::nearest_within`] over the same rows, whichever pass ran. Tests
//! check both passes against a scan on rows with ties, duplicates and large offsets.

use super::dist2;

/// Queries per unit of parallel work for the callers (a multiple of the 16 a pass serves).
pub const BLOCK: usize = 128;

/// Queries one pass down the centres serves.
const GROUP: usize = 16;

/// Widest rows whose query columns the AVX2 pass holds in registers.
#[cfg(target_arch = "x86_64")]
const VECTOR_DIM: usize = 16;

/// Which pass computes the product distances.
#[derive(Debug, Clone, Copy)]
enum Pass {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2(pulp::x86::V3),
}

impl Pass {
    /// The fastest pass this machine runs for rows of `dim` columns.
    fn detect(dim: usize) -> Pass {
        #[cfg(target_arch = "x86_64")]
        if dim <= VECTOR_DIM
            && let Some(simd) = pulp::x86::V3::try_new()
        {
            return Pass::Avx2(simd);
        }
        let _ = dim;
        Pass::Portable
    }
}

/// The rows (centres) of a search, shifted and scaled for the product.
#[derive(Debug, Clone)]
pub struct CentreScan<'a> {
    dim: usize,
    rows: &'a [f32],
    origin: Vec<f32>,
    /// `−2 c′_j` (the rows less `origin`, doubled and negated: exact), row-major.
    scaled: Vec<f32>,
    /// `‖c′_j‖²`.
    norm: Vec<f32>,
    max_norm: f32,
    pass: Pass,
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
        let mut scaled = vec![0.0f32; dim * k];
        let mut norm = vec![0.0f32; k];
        for ((r, sc), nj) in rows
            .chunks_exact(dim)
            .zip(scaled.chunks_exact_mut(dim))
            .zip(&mut norm)
        {
            let mut s = 0.0f32;
            for ((t, &v), &o) in sc.iter_mut().zip(r).zip(&origin) {
                let c = v - o;
                s += c * c;
                *t = -2.0 * c;
            }
            *nj = s;
        }
        let max_norm = norm.iter().copied().fold(0.0f32, f32::max);
        CentreScan {
            dim,
            rows,
            origin,
            scaled,
            norm,
            max_norm,
            pass: Pass::detect(dim),
        }
    }

    /// The same search through the portable pass (for tests of that pass on machines that
    /// would pick the other).
    #[cfg(test)]
    fn portable(mut self) -> CentreScan<'a> {
        self.pass = Pass::Portable;
        self
    }

    /// The rows searched.
    fn len(&self) -> usize {
        self.norm.len()
    }

    /// For every query row of `xs` (row-major, `dim` columns), the nearest row within squared
    /// distance `r2` (inclusive) as (row id, squared distance), ties to the lower id, or
    /// `None`: what a scan over the rows in index order answers. Appends to `out`.
    pub fn nearest_within(&self, xs: &[f32], r2: f32, out: &mut Vec<Option<(u32, f32)>>) {
        if self.len() == 0 || r2.is_nan() {
            out.extend(std::iter::repeat_n(None, xs.len() / self.dim));
            return;
        }
        match self.pass {
            Pass::Portable => self.search(xs, r2, out, PortableLowest),
            #[cfg(target_arch = "x86_64")]
            Pass::Avx2(simd) => pulp::Simd::vectorize(
                simd,
                Avx2Search {
                    scan: self,
                    simd,
                    xs,
                    r2,
                    out,
                },
            ),
        }
    }

    /// The search with `lowest` for the pass over the centres (inlined into its caller, so
    /// that under [`Avx2Search`] all of it is compiled for AVX2).
    #[inline(always)]
    fn search(
        &self,
        xs: &[f32],
        r2: f32,
        out: &mut Vec<Option<(u32, f32)>>,
        lowest: impl LowestPass,
    ) {
        let dim = self.dim;
        let tol_scale = (4 * dim + 16) as f32 * f32::EPSILON;
        // GROUP shifted queries by dimension (`q[d·GROUP + t]`), a short group padded with
        // zeros (whose answers are dropped).
        let mut q = vec![0.0f32; dim * GROUP];
        for group in xs.chunks(GROUP * dim) {
            let m = group.len() / dim;
            let mut qn = [0.0f32; GROUP];
            for (t, x) in group.chunks_exact(dim).enumerate() {
                let mut s = 0.0f32;
                for (d, (&xv, &o)) in x.iter().zip(&self.origin).enumerate() {
                    let v = xv - o;
                    q[d * GROUP + t] = v;
                    s += v * v;
                }
                qn[t] = s;
            }
            if m < GROUP {
                for qd in q.chunks_exact_mut(GROUP) {
                    qd[m..].fill(0.0);
                }
            }
            let lows = lowest.lowest(self, &q);
            for (t, x) in group.chunks_exact(dim).enumerate() {
                out.push(self.settle(x, &lows[t], &q, t, qn[t], r2, tol_scale));
            }
        }
    }

    /// The portable pass: [`Self::portable_lowest_half`] over each half of the group.
    fn portable_lowest(&self, q: &[f32]) -> [Lowest; GROUP] {
        let a = self.portable_lowest_half(q, 0);
        let b = self.portable_lowest_half(q, HALF);
        std::array::from_fn(|t| if t < HALF { a[t] } else { b[t - HALF] })
    }

    /// For the `HALF` queries `h..h + HALF` of a group, the least of `‖c′‖² + q·(−2c′)` over
    /// the centres (a product summed from zero, a multiply and an add per dimension, then
    /// `‖c′‖²` added), the first centre that has it, and the next least (equal to the least
    /// on a tie). The running values sit in arrays of `HALF` that the compiler keeps in
    /// vector registers.
    #[inline]
    fn portable_lowest_half(&self, q: &[f32], h: usize) -> [Lowest; HALF] {
        const L: usize = HALF;
        let dim = self.dim;
        let mut least = [f32::INFINITY; L];
        let mut second = [f32::INFINITY; L];
        let mut at = [0u32; L];
        for (j, (c, &cn)) in self.scaled.chunks_exact(dim).zip(&self.norm).enumerate() {
            let mut acc = [0.0f32; L];
            for (qd, &cd) in q.chunks_exact(GROUP).zip(c) {
                let qd: &[f32; L] = qd[h..h + L].try_into().expect("half a group");
                for t in 0..L {
                    acc[t] += qd[t] * cd;
                }
            }
            let j = j as u32;
            for t in 0..L {
                let v = acc[t] + cn;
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

    /// Query `t`'s product distance to centre `j`, rounded as the pass that chose the
    /// candidates rounds it.
    #[inline]
    fn product(&self, q: &[f32], t: usize, j: usize) -> f32 {
        let dim = self.dim;
        let c = &self.scaled[j * dim..(j + 1) * dim];
        let col = q.chunks_exact(GROUP).map(|qd| qd[t]);
        match self.pass {
            Pass::Portable => {
                col.zip(c).fold(0.0f32, |acc, (qv, &cv)| acc + qv * cv) + self.norm[j]
            }
            #[cfg(target_arch = "x86_64")]
            Pass::Avx2(_) => col
                .zip(c)
                .fold(self.norm[j], |acc, (qv, &cv)| qv.mul_add(cv, acc)),
        }
    }

    /// The exact answer for query `t` of the group `q` (the row `x`) from its least product
    /// distances (without `‖q‖²`), going back over the centres when the two least are close.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn settle(
        &self,
        x: &[f32],
        low: &Lowest,
        q: &[f32],
        t: usize,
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
            for j in 0..self.len() {
                if self.product(q, t, j) <= cut {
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

/// A pass down the centres for a group of queries (a trait rather than a closure, so that
/// its method is always inlined: a closure may not be, and then would not be compiled for
/// AVX2).
trait LowestPass {
    fn lowest(&self, scan: &CentreScan<'_>, q: &[f32]) -> [Lowest; GROUP];
}

struct PortableLowest;

impl LowestPass for PortableLowest {
    #[inline(always)]
    fn lowest(&self, scan: &CentreScan<'_>, q: &[f32]) -> [Lowest; GROUP] {
        scan.portable_lowest(q)
    }
}

#[cfg(target_arch = "x86_64")]
struct Avx2Lowest(pulp::x86::V3);

#[cfg(target_arch = "x86_64")]
impl LowestPass for Avx2Lowest {
    #[inline(always)]
    fn lowest(&self, scan: &CentreScan<'_>, q: &[f32]) -> [Lowest; GROUP] {
        avx2_lowest(self.0, scan, q)
    }
}

/// Queries a portable pass keeps in registers at once.
const HALF: usize = GROUP / 2;

/// [`CentreScan::nearest_within`] through the AVX2 pass, run by `pulp` in a function compiled
/// for AVX2 and FMA (into which the whole search is inlined).
#[cfg(target_arch = "x86_64")]
struct Avx2Search<'s, 'a, 'o> {
    scan: &'s CentreScan<'a>,
    simd: pulp::x86::V3,
    xs: &'s [f32],
    r2: f32,
    out: &'o mut Vec<Option<(u32, f32)>>,
}

#[cfg(target_arch = "x86_64")]
impl pulp::WithSimd for Avx2Search<'_, '_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let Avx2Search {
            scan,
            simd,
            xs,
            r2,
            out,
        } = self;
        scan.search(xs, r2, out, Avx2Lowest(simd));
    }
}

/// The AVX2 pass: for the 16 queries of `q`, two vectors of 8, the least of
/// `‖c′‖² + q·(−2c′)` over the centres (`‖c′‖²`, then one fused multiply-add per dimension),
/// the first centre that has it, and the next least (equal to the least on a tie). The
/// width is a constant of each copy ([`avx2_lowest_dim`]), so the dimensions unroll and the
/// pass has no branch but the one per step.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn avx2_lowest(simd: pulp::x86::V3, scan: &CentreScan<'_>, q: &[f32]) -> [Lowest; GROUP] {
    macro_rules! by_dim {
        ($($d:literal)*) => {
            match scan.dim {
                $($d => avx2_lowest_dim::<$d>(simd, scan, q),)*
                d => unreachable!("the AVX2 pass is for rows of at most {VECTOR_DIM} columns, not {d}"),
            }
        };
    }
    by_dim!(1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16)
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn avx2_lowest_dim<const D: usize>(
    simd: pulp::x86::V3,
    scan: &CentreScan<'_>,
    q: &[f32],
) -> [Lowest; GROUP] {
    use pulp::{Simd, f32x8};
    let zero = simd.splat_f32s(0.0);
    // The queries' columns, held in registers down the pass.
    let mut qa = [zero; D];
    let mut qb = [zero; D];
    for (d, qd) in q.chunks_exact(GROUP).enumerate().take(D) {
        let (lo, hi) = qd.split_at(8);
        qa[d] = pulp::cast::<[f32; 8], f32x8>(lo.try_into().expect("8 lanes"));
        qb[d] = pulp::cast::<[f32; 8], f32x8>(hi.try_into().expect("8 lanes"));
    }
    let mut lows_a = Lanes::new(simd);
    let mut lows_b = Lanes::new(simd);
    let (centres, _) = scan.scaled.as_chunks::<D>();
    // Two centres a step, their dimensions interleaved: four independent chains of
    // multiply-adds instead of two (two calls of one centre's chain measured slower).
    let k = centres.len();
    let mut j = 0;
    while j + 1 < k {
        let (c0, c1) = (&centres[j], &centres[j + 1]);
        let mut a0 = simd.splat_f32s(scan.norm[j]);
        let mut b0 = a0;
        let mut a1 = simd.splat_f32s(scan.norm[j + 1]);
        let mut b1 = a1;
        for d in 0..D {
            let (x0, x1) = (simd.splat_f32s(c0[d]), simd.splat_f32s(c1[d]));
            a0 = simd.mul_add_f32s(qa[d], x0, a0);
            b0 = simd.mul_add_f32s(qb[d], x0, b0);
            a1 = simd.mul_add_f32s(qa[d], x1, a1);
            b1 = simd.mul_add_f32s(qb[d], x1, b1);
        }
        lows_a.take(simd, a0, j as u32);
        lows_b.take(simd, b0, j as u32);
        lows_a.take(simd, a1, j as u32 + 1);
        lows_b.take(simd, b1, j as u32 + 1);
        j += 2;
    }
    if j < k {
        let c0 = &centres[j];
        let mut a0 = simd.splat_f32s(scan.norm[j]);
        let mut b0 = a0;
        for d in 0..D {
            let x0 = simd.splat_f32s(c0[d]);
            a0 = simd.mul_add_f32s(qa[d], x0, a0);
            b0 = simd.mul_add_f32s(qb[d], x0, b0);
        }
        lows_a.take(simd, a0, j as u32);
        lows_b.take(simd, b0, j as u32);
    }
    let (a, b) = (lows_a.lowest(), lows_b.lowest());
    std::array::from_fn(|t| if t < 8 { a[t] } else { b[t - 8] })
}

/// The running least, next least and first centre of the least for 8 queries, one per lane.
#[cfg(target_arch = "x86_64")]
struct Lanes {
    least: pulp::f32x8,
    second: pulp::f32x8,
    at: pulp::u32x8,
}

#[cfg(target_arch = "x86_64")]
impl Lanes {
    #[inline(always)]
    fn new(simd: pulp::x86::V3) -> Lanes {
        use pulp::Simd;
        let inf = simd.splat_f32s(f32::INFINITY);
        Lanes {
            least: inf,
            second: inf,
            at: simd.splat_u32s(0),
        }
    }

    /// Takes the product distances `v` of centre `j` (centres come in index order).
    #[inline(always)]
    fn take(&mut self, simd: pulp::x86::V3, v: pulp::f32x8, j: u32) {
        use pulp::Simd;
        let lt = simd.less_than_f32s(v, self.least);
        self.second = simd.min_f32s(self.second, simd.select_f32s(lt, self.least, v));
        self.at = simd.select_u32s(lt, simd.splat_u32s(j), self.at);
        self.least = simd.select_f32s(lt, v, self.least);
    }

    /// Each lane's [`Lowest`].
    #[inline(always)]
    fn lowest(self) -> [Lowest; 8] {
        let least: [f32; 8] = pulp::cast(self.least);
        let second: [f32; 8] = pulp::cast(self.second);
        let at: [u32; 8] = pulp::cast(self.at);
        std::array::from_fn(|t| Lowest {
            least: least[t],
            at: at[t] as usize,
            second: second[t],
        })
    }
}

/// A query's least product distance, at which centre (the first of equals), and the next
/// least (equal to the least on a tie).
#[derive(Debug, Clone, Copy)]
struct Lowest {
    least: f32,
    at: usize,
    second: f32,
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
            let portable = scan.clone().portable();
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
                let mut got_portable = Vec::new();
                portable.nearest_within(&xs, r2, &mut got_portable);
                assert_eq!(got_portable, got, "dim {dim} k {k}: the two passes");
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
        for scan in [scan.clone(), scan.portable()] {
            let mut got = Vec::new();
            scan.nearest_within(&xs, f32::INFINITY, &mut got);
            for (i, x) in xs.chunks_exact(3).enumerate() {
                assert_eq!(got[i], brute(&rows, 3, x, f32::INFINITY), "query {i}");
            }
        }
    }

    #[test]
    fn the_vector_pass_runs_where_the_machine_has_it() {
        let rows = vec![0.0f32; 9 * 4];
        let pass = CentreScan::new(&rows, 9).pass;
        #[cfg(target_arch = "x86_64")]
        {
            let has = std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma");
            assert_eq!(matches!(pass, Pass::Avx2(_)), has, "{pass:?}");
            // Rows wider than the registers hold take the portable pass.
            let wide = vec![0.0f32; 17 * 4];
            assert!(matches!(CentreScan::new(&wide, 17).pass, Pass::Portable));
        }
        #[cfg(not(target_arch = "x86_64"))]
        assert!(matches!(pass, Pass::Portable));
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
