//! The baseline: OpenGaussian's two-level codebook, as plain k-means.
//!
//! Level 1: k-means with `k_coarse` centres on G = [w·I, XYZ]. Level 2: inside each coarse
//! cluster, k-means with `min(k_fine, size)` centres on the instance features alone. A
//! Gaussian's label is its (coarse, fine) pair. Both levels use k-means++ seeding from a
//! ChaCha8 generator seeded by `seed` (and the coarse index at level 2) and Lloyd rounds
//! until no label changes or `iterations` rounds; centroids are fitted on a seeded sample of
//! at most `fit_sample` points and then every point is assigned to its nearest centroid.
//! (OpenGaussian learns its codebook by gradient descent while training; the fixed point it
//! converges to is the k-means one, which is what this reproduces.) The number of clusters is
//! given, not found: that is the contrast with Control-Follow.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::{GSpace, KmeansConfig, dist2};

/// Nearest centroid of `x` among the rows of `cents` (stride `dim`).
fn nearest(x: &[f32], cents: &[f32], dim: usize) -> (u32, f32) {
    let mut best = (0u32, f32::INFINITY);
    for (c, row) in cents.chunks_exact(dim).enumerate() {
        let d = dist2(x, row);
        if d < best.1 {
            best = (c as u32, d);
        }
    }
    best
}

/// Columns `cols` of row `i` of `data` (stride `stride`).
fn sub<'a>(data: &'a [f32], stride: usize, cols: &std::ops::Range<usize>, i: usize) -> &'a [f32] {
    &data[i * stride + cols.start..i * stride + cols.end]
}

/// k-means on columns `cols` of the listed rows: returns `k' ≤ k` centroids (fewer when the
/// rows hold fewer distinct points), row-major.
pub fn kmeans(
    data: &[f32],
    stride: usize,
    cols: std::ops::Range<usize>,
    rows: &[usize],
    k: usize,
    iterations: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<f32> {
    let dim = cols.len();
    let n = rows.len();
    if n == 0 || k == 0 {
        return Vec::new();
    }
    let x = |r: usize| sub(data, stride, &cols, rows[r]);
    // k-means++: each next seed drawn with probability ∝ squared distance to the nearest seed.
    let mut cents: Vec<f32> = x(rng.random_range(0..n)).to_vec();
    let mut d2: Vec<f32> = (0..n).map(|r| dist2(x(r), &cents[..dim])).collect();
    while cents.len() / dim < k {
        let total: f64 = d2.iter().map(|&v| v as f64).sum();
        if total <= 0.0 {
            break;
        }
        let mut target = rng.random::<f64>() * total;
        let mut pick = n - 1;
        for (r, &v) in d2.iter().enumerate() {
            target -= v as f64;
            if target <= 0.0 && v > 0.0 {
                pick = r;
                break;
            }
        }
        let c = x(pick).to_vec();
        d2.par_iter_mut()
            .enumerate()
            .for_each(|(r, d)| *d = d.min(dist2(x(r), &c)));
        cents.extend_from_slice(&c);
    }
    let kk = cents.len() / dim;
    let mut labels = vec![u32::MAX; n];
    for _ in 0..iterations {
        let new: Vec<u32> = (0..n)
            .into_par_iter()
            .with_min_len(1024)
            .map(|r| nearest(x(r), &cents, dim).0)
            .collect();
        let changed = new != labels;
        labels = new;
        let mut sum = vec![0.0f64; kk * dim];
        let mut cnt = vec![0usize; kk];
        for (r, &l) in labels.iter().enumerate() {
            let l = l as usize;
            cnt[l] += 1;
            for (s, &v) in sum[l * dim..(l + 1) * dim].iter_mut().zip(x(r)) {
                *s += v as f64;
            }
        }
        for c in 0..kk {
            if cnt[c] > 0 {
                for j in 0..dim {
                    cents[c * dim + j] = (sum[c * dim + j] / cnt[c] as f64) as f32;
                }
            }
        }
        if !changed {
            break;
        }
    }
    cents
}

fn sample(rows: Vec<usize>, max: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    if max == 0 || rows.len() <= max {
        return rows;
    }
    let mut r = rows;
    // Partial Fisher–Yates: the first `max` entries become a uniform sample.
    for i in 0..max {
        let j = rng.random_range(i..r.len());
        r.swap(i, j);
    }
    r.truncate(max);
    r.sort_unstable();
    r
}

/// Two-level labels (coarse · k_fine + fine) for every row of `g`; `fd` feature columns
/// come first in each row.
pub fn two_level(g: &GSpace, fd: usize, cfg: &KmeansConfig, seed: u64) -> Vec<u32> {
    let n = g.len();
    let dim = g.dim;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let fit = sample((0..n).collect(), cfg.fit_sample, &mut rng);
    let coarse_c = kmeans(
        &g.data,
        dim,
        0..dim,
        &fit,
        cfg.k_coarse,
        cfg.iterations,
        &mut rng,
    );
    let coarse: Vec<u32> = (0..n)
        .into_par_iter()
        .with_min_len(1024)
        .map(|i| nearest(g.row(i), &coarse_c, dim).0)
        .collect();
    let kc = coarse_c.len() / dim;
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); kc];
    for (i, &c) in coarse.iter().enumerate() {
        members[c as usize].push(i);
    }
    let kf = cfg.k_fine as u32;
    let fine: Vec<Vec<(usize, u32)>> = members
        .into_par_iter()
        .enumerate()
        .map(|(c, m)| {
            let mut rng = ChaCha8Rng::seed_from_u64(
                seed ^ (0x9E37_79B9_7F4A_7C15u64.wrapping_mul(c as u64 + 1)),
            );
            let fit = sample(m.clone(), cfg.fit_sample, &mut rng);
            let cents = kmeans(
                &g.data,
                dim,
                0..fd,
                &fit,
                cfg.k_fine,
                cfg.iterations,
                &mut rng,
            );
            m.iter()
                .map(|&i| {
                    let f = &g.row(i)[..fd];
                    (i, c as u32 * kf + nearest(f, &cents, fd).0)
                })
                .collect()
        })
        .collect();
    let mut labels = vec![0u32; n];
    for (i, l) in fine.into_iter().flatten() {
        labels[i] = l;
    }
    labels
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kmeans_finds_separable_blobs() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let centres = [
            [0.0f32, 0.0],
            [10.0, 0.0],
            [0.0, 10.0],
            [10.0, 10.0],
            [5.0, 20.0],
        ];
        let mut data = Vec::new();
        for i in 0..5000 {
            let c = centres[i % 5];
            data.push(c[0] + rng.random::<f32>() - 0.5);
            data.push(c[1] + rng.random::<f32>() - 0.5);
        }
        let rows: Vec<usize> = (0..5000).collect();
        let cents = kmeans(
            &data,
            2,
            0..2,
            &rows,
            5,
            50,
            &mut ChaCha8Rng::seed_from_u64(1),
        );
        assert_eq!(cents.len(), 10);
        for c in centres {
            let (_, d) = nearest(&c, &cents, 2);
            assert!(d < 0.01, "centre {c:?} found (d² {d})");
        }
    }

    #[test]
    fn two_level_labels_split_coarse_clusters_by_feature() {
        // Two places × two feature values: coarse k = 2 separates places, fine k = 2 values.
        let mut data = Vec::new();
        for i in 0..400 {
            let f = if i % 2 == 0 { 0.0 } else { 1.0 };
            let x = if (i / 2) % 2 == 0 { 0.0 } else { 100.0 };
            data.extend_from_slice(&[f, x, 0.0, 0.0]);
        }
        let g = GSpace { dim: 4, data };
        let cfg = KmeansConfig {
            k_coarse: 2,
            k_fine: 2,
            ..KmeansConfig::default()
        };
        let l = two_level(&g, 1, &cfg, 3);
        let mut ids: Vec<u32> = l[..4].to_vec();
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids.len(), 4, "four (place, feature) groups");
        for i in 4..400 {
            assert_eq!(l[i], l[i % 4]);
        }
    }
}
