//! Refinement: split a cluster that holds several objects, on the instance features alone.
//!
//! Rule: run 2-means on the cluster's features (seeded by the point farthest from the mean
//! and the point farthest from that one; Lloyd to convergence, at most 20 rounds). Project
//! every feature on the line through the two centres and measure the gap between the centres
//! in pooled within-side standard deviations along that line. Split when the gap is at least
//! `separation` (default 4) and each side keeps at least `min_points` Gaussians and
//! `min_fraction` of the cluster; then refine each side again, up to `max_depth` levels.
//!
//! Why this rule: clusters that hold two objects are made by the geometric half of G (the
//! objects touch, a cup on a table); their features still differ, because the contrastive loss
//! pushed the two masks' features apart. A single object's features form one mode, and
//! 2-means on one mode yields a gap of about 2.7 σ for a Gaussian and 3.5 σ for a uniform
//! spread, so a threshold of 4 does not cut a unimodal cluster, while two objects whose
//! features are several noise widths apart are separated. The test is scale-free (a ratio),
//! so it needs no knowledge of the feature norm. Connected components with a gap threshold
//! would need an absolute distance and a neighbour search in feature space; the 2-means
//! projection costs two passes per round and handles any number of objects by recursion.
//!
//! The 2-means is fitted on at most 4,096 evenly strided members of a cluster and then
//! applied to all of them, so the cost per level stays linear and small.

use rayon::prelude::*;

use super::RefineConfig;

const FIT_MAX: usize = 4_096;

/// Splits clusters of `labels` as the module documentation says; returns dense labels in
/// order of first appearance of the refined clusters.
pub fn refine(
    features: &[f32],
    dim: usize,
    labels: &[u32],
    cfg: &RefineConfig,
    _seed: u64,
) -> Vec<u32> {
    let k = labels.iter().map(|&l| l as usize + 1).max().unwrap_or(0);
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); k];
    for (i, &l) in labels.iter().enumerate() {
        members[l as usize].push(i as u32);
    }
    let pieces: Vec<Vec<Vec<u32>>> = members
        .into_par_iter()
        .map(|m| {
            let mut out = Vec::new();
            split_rec(features, dim, m, cfg, 0, &mut out);
            out
        })
        .collect();
    let mut out = vec![0u32; labels.len()];
    let mut first: Vec<(u32, Vec<u32>)> = pieces
        .into_iter()
        .flatten()
        .filter(|p| !p.is_empty())
        .map(|p| (p[0], p))
        .collect();
    first.sort_by_key(|(f, _)| *f);
    for (new, (_, p)) in first.into_iter().enumerate() {
        for i in p {
            out[i as usize] = new as u32;
        }
    }
    out
}

fn split_rec(
    features: &[f32],
    dim: usize,
    idx: Vec<u32>,
    cfg: &RefineConfig,
    depth: u32,
    out: &mut Vec<Vec<u32>>,
) {
    let n = idx.len();
    let min_side = cfg
        .min_points
        .max((cfg.min_fraction as f64 * n as f64).ceil() as usize)
        .max(1);
    if depth >= cfg.max_depth || n < 2 * min_side {
        out.push(idx);
        return;
    }
    match two_means_split(features, dim, &idx, cfg.separation as f64, min_side) {
        Some((a, b)) => {
            split_rec(features, dim, a, cfg, depth + 1, out);
            split_rec(features, dim, b, cfg, depth + 1, out);
        }
        None => out.push(idx),
    }
}

fn row(features: &[f32], dim: usize, i: u32) -> &[f32] {
    &features[i as usize * dim..(i as usize + 1) * dim]
}

fn d2(a: &[f32], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| (x as f64 - y).powi(2)).sum()
}

/// The 2-means split of `idx` and its gap ratio, when it passes the test.
fn two_means_split(
    features: &[f32],
    dim: usize,
    idx: &[u32],
    separation: f64,
    min_side: usize,
) -> Option<(Vec<u32>, Vec<u32>)> {
    let stride = idx.len().div_ceil(FIT_MAX).max(1);
    let fit: Vec<u32> = idx.iter().step_by(stride).copied().collect();
    let (c0, c1, gap) = two_means(features, dim, &fit)?;
    if gap < separation {
        return None;
    }
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for &i in idx {
        let r = row(features, dim, i);
        if d2(r, &c0) <= d2(r, &c1) {
            a.push(i);
        } else {
            b.push(i);
        }
    }
    if a.len() < min_side || b.len() < min_side {
        return None;
    }
    Some((a, b))
}

/// Two centres and the gap between them in pooled standard deviations along their line.
pub fn two_means(features: &[f32], dim: usize, idx: &[u32]) -> Option<(Vec<f64>, Vec<f64>, f64)> {
    if idx.len() < 2 || dim == 0 {
        return None;
    }
    // The fit's rows gathered once, in f64 (exact), so the rounds run over contiguous memory.
    let mut rows = Vec::with_capacity(idx.len() * dim);
    for &i in idx {
        rows.extend(row(features, dim, i).iter().map(|&v| v as f64));
    }
    // The feature widths in use get a copy of the fit with the width fixed at compile time
    // (unrolled loops); any other width runs the same code with the width at run time.
    match dim {
        3 => fit::<3>(&rows, dim),
        6 => fit::<6>(&rows, dim),
        8 => fit::<8>(&rows, dim),
        16 => fit::<16>(&rows, dim),
        _ => fit::<0>(&rows, dim),
    }
}

/// Squared distance, summed over the dimensions in order.
#[inline(always)]
fn d2_rows(a: &[f64], b: &[f64]) -> f64 {
    let mut s = 0.0;
    for (&x, &y) in a.iter().zip(b) {
        let t = x - y;
        s += t * t;
    }
    s
}

/// The side test of a Lloyd round as a plane: a row `r` is nearer `c1` than `c0`
/// (‖r − c1‖² < ‖r − c0‖²) when `r·w > h`, with `w = c1 − c0` and `h = (‖c1‖² − ‖c0‖²) / 2`:
/// one dot product a row instead of two distances, the same side except for a row within
/// rounding of the bisector.
fn bisector(c0: &[f64], c1: &[f64]) -> (Vec<f64>, f64) {
    let w = c1.iter().zip(c0).map(|(a, b)| a - b).collect();
    (w, 0.5 * (dot_rows(c1, c1) - dot_rows(c0, c0)))
}

/// Dot product, summed over the dimensions in order.
#[inline(always)]
fn dot_rows(a: &[f64], b: &[f64]) -> f64 {
    let mut s = 0.0;
    for (&x, &y) in a.iter().zip(b) {
        s += x * y;
    }
    s
}

/// [`two_means`] on gathered rows (`rows.len() / dim` of them, in the order of `idx`, which
/// is increasing): seeds, Lloyd rounds and the gap ratio. `D` is the width when it is
/// fixed at compile time, else 0 and `dim` gives it.
///
/// The first round sums each side's rows; later rounds add and subtract the rows that
/// changed side. Those sums can differ from a fresh sum in the last bits (f64 sums of f32
/// features, a relative 10⁻¹⁶ a step), which moves a side test only for a row that close
/// to the bisector.
fn fit<const D: usize>(rows: &[f64], dim: usize) -> Option<(Vec<f64>, Vec<f64>, f64)> {
    let dim = if D > 0 { D } else { dim };
    let n = rows.len() / dim;
    let rows = &rows[..n * dim];
    let mut mean = vec![0.0f64; dim];
    for r in rows.chunks_exact(dim) {
        for (m, &v) in mean.iter_mut().zip(r) {
            *m += v;
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    // The row farthest from `from`; ties to the first.
    let far = |from: &[f64]| {
        let mut best = (0usize, f64::NEG_INFINITY);
        for (k, r) in rows.chunks_exact(dim).enumerate() {
            let d = d2_rows(r, from);
            if d > best.1 {
                best = (k, d);
            }
        }
        best.0
    };
    let row_of = |k: usize| &rows[k * dim..(k + 1) * dim];
    let mut c0 = row_of(far(&mean)).to_vec();
    let s1 = far(&c0);
    let mut c1 = row_of(s1).to_vec();
    if d2_rows(row_of(s1), &c0) == 0.0 {
        return None; // all features equal
    }
    // The rows by dimension, so that a round's projections r·w run across rows (vectorised),
    // each summed over the dimensions in order as `dot_rows` sums it: the same values.
    let cols: Vec<f64> = (0..dim)
        .flat_map(|k| rows.chunks_exact(dim).map(move |r| r[k]))
        .collect();
    let mut proj = vec![0.0f64; n];
    let mut side = vec![false; n];
    let (mut s0, mut s1) = (vec![0.0f64; dim], vec![0.0f64; dim]);
    let (mut n0, mut n1) = (0usize, 0usize);
    for round in 0..20 {
        let (w, h) = bisector(&c0, &c1);
        proj.fill(0.0);
        for (k, &wk) in w[..dim].iter().enumerate() {
            for (p, &x) in proj.iter_mut().zip(&cols[k * n..(k + 1) * n]) {
                *p += x * wk;
            }
        }
        let mut changed = false;
        if round == 0 {
            // The sides' sums, in row order.
            for ((r, sd), &p) in rows.chunks_exact(dim).zip(side.iter_mut()).zip(&proj) {
                *sd = p > h;
                let (s, cnt) = if *sd {
                    (&mut s1, &mut n1)
                } else {
                    (&mut s0, &mut n0)
                };
                for (a, &v) in s.iter_mut().zip(r) {
                    *a += v;
                }
                *cnt += 1;
            }
        } else {
            // Later rounds move the rows that changed side from one sum to the other: after
            // the first rounds a few rows near the bisector, not the whole fit.
            for (i, (sd, &p)) in side.iter_mut().zip(&proj).enumerate() {
                let b = p > h;
                if b == *sd {
                    continue;
                }
                changed = true;
                *sd = b;
                let (to, from) = if b {
                    (&mut s1, &mut s0)
                } else {
                    (&mut s0, &mut s1)
                };
                for ((t, f), &v) in to.iter_mut().zip(from.iter_mut()).zip(&rows[i * dim..]) {
                    *t += v;
                    *f -= v;
                }
                if b {
                    (n1, n0) = (n1 + 1, n0 - 1);
                } else {
                    (n0, n1) = (n0 + 1, n1 - 1);
                }
            }
        }
        if n0 == 0 || n1 == 0 {
            return None;
        }
        c0 = s0.iter().map(|v| v / n0 as f64).collect();
        c1 = s1.iter().map(|v| v / n1 as f64).collect();
        if !changed && round > 0 {
            break;
        }
    }
    let diff: Vec<f64> = c1.iter().zip(&c0).map(|(a, b)| a - b).collect();
    let gap = diff.iter().map(|v| v * v).sum::<f64>().sqrt();
    if gap == 0.0 {
        return None;
    }
    let u: Vec<f64> = diff.iter().map(|v| v / gap).collect();
    let mut ss = 0.0;
    for (r, &sd) in rows.chunks_exact(dim).zip(&side) {
        let c = if sd { &c1 } else { &c0 };
        let mut p = 0.0;
        for ((&x, &m), &d) in r.iter().zip(c).zip(&u) {
            p += (x - m) * d;
        }
        ss += p * p;
    }
    let sigma = (ss / n as f64).sqrt();
    let ratio = if sigma > 0.0 {
        gap / sigma
    } else {
        f64::INFINITY
    };
    Some((c0, c1, ratio))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// A standard normal draw (Box–Muller).
    fn normal(rng: &mut impl rand::Rng) -> f32 {
        let u1: f64 = rng.random::<f64>().max(1e-300);
        let u2: f64 = rng.random();
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    }

    fn feats(modes: &[[f32; 3]], per: usize, sigma: f32, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut v = Vec::new();
        for m in modes {
            for _ in 0..per {
                for &c in m {
                    v.push(c + sigma * normal(&mut rng));
                }
            }
        }
        v
    }

    #[test]
    fn the_bisector_test_picks_the_nearer_centre() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        for dim in [1usize, 3, 6, 16] {
            for _ in 0..200 {
                let mut draw = || {
                    (0..dim)
                        .map(|_| 4.0 * normal(&mut rng) as f64)
                        .collect::<Vec<_>>()
                };
                let (c0, c1, r) = (draw(), draw(), draw());
                let (w, h) = bisector(&c0, &c1);
                let (d0, d1) = (d2_rows(&r, &c0), d2_rows(&r, &c1));
                if (d0 - d1).abs() > 1e-9 * (d0 + d1) {
                    assert_eq!(dot_rows(&r, &w) > h, d1 < d0, "dim {dim}");
                }
            }
        }
    }

    #[test]
    fn refine_splits_a_cluster_of_three_feature_modes() {
        let f = feats(
            &[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            500,
            0.05,
            1,
        );
        let labels = vec![0u32; 1500];
        let out = refine(&f, 3, &labels, &RefineConfig::default(), 0);
        for m in 0..3 {
            let l = out[m * 500];
            assert!(
                out[m * 500..(m + 1) * 500].iter().all(|&x| x == l),
                "mode {m} kept whole"
            );
        }
        assert_ne!(out[0], out[500]);
        assert_ne!(out[500], out[1000]);
        assert_ne!(out[0], out[1000]);
    }

    #[test]
    fn refine_leaves_a_unimodal_cluster_alone() {
        let f = feats(&[[0.3, -0.2, 0.5]], 3000, 0.1, 2);
        let labels: Vec<u32> = (0..3000).map(|i| (i / 1500) as u32).collect();
        let out = refine(&f, 3, &labels, &RefineConfig::default(), 0);
        assert_eq!(out, labels);
    }

    #[test]
    fn refine_respects_min_points() {
        // 990 + 10: the small mode is below min_points (20), so no split.
        let mut f = feats(&[[1.0, 0.0, 0.0]], 990, 0.05, 3);
        f.extend(feats(&[[0.0, 1.0, 0.0]], 10, 0.05, 4));
        let out = refine(&f, 3, &[0u32; 1000], &RefineConfig::default(), 0);
        assert!(out.iter().all(|&l| l == 0));
    }
}
