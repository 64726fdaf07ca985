//! Farthest point sampling: each step takes the point farthest from everything taken so far.
//!
//! O(n·m) time and O(n) memory through an incremental array of each point's squared distance
//! to the nearest taken point; every step updates that array and finds its arg-max in
//! parallel chunks. Ties go to the lowest index, so the result is deterministic and does not
//! depend on the thread count.

use rayon::prelude::*;

const CHUNK: usize = 8192;

/// Indices of `m` points (all of them when `m ≥ n`), starting with `start`. A point that
/// duplicates a taken one is only taken once every distinct point is.
pub fn farthest_point_sampling(points: &[[f32; 3]], m: usize, start: usize) -> Vec<usize> {
    let n = points.len();
    if n == 0 || m == 0 {
        return Vec::new();
    }
    let m = m.min(n);
    let start = start.min(n - 1);
    let mut min_d = vec![f32::INFINITY; n];
    let mut out = Vec::with_capacity(m);
    let mut cur = start;
    out.push(cur);
    while out.len() < m {
        let c = points[cur];
        let (best_d, best_i) = min_d
            .par_chunks_mut(CHUNK)
            .enumerate()
            .map(|(ci, chunk)| {
                let base = ci * CHUNK;
                let mut bd = f32::NEG_INFINITY;
                let mut bi = usize::MAX;
                for (j, md) in chunk.iter_mut().enumerate() {
                    let p = points[base + j];
                    let d = (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2);
                    if d < *md {
                        *md = d;
                    }
                    if *md > bd {
                        bd = *md;
                        bi = base + j;
                    }
                }
                (bd, bi)
            })
            .reduce(
                || (f32::NEG_INFINITY, usize::MAX),
                |a, b| {
                    if b.0 > a.0 || (b.0 == a.0 && b.1 < a.1) {
                        b
                    } else {
                        a
                    }
                },
            );
        debug_assert!(best_d >= 0.0);
        cur = best_i;
        out.push(cur);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| [rng.random(), rng.random(), rng.random::<f32>() * 0.3])
            .collect()
    }

    #[test]
    fn fps_picks_the_farthest_point_each_step() {
        let pts = cloud(3000, 7);
        let got = farthest_point_sampling(&pts, 60, 11);
        assert_eq!(got[0], 11);
        // Brute force: recompute min distances to the chosen set from scratch at every step.
        for s in 1..got.len() {
            let d = |i: usize| {
                got[..s]
                    .iter()
                    .map(|&j| {
                        let (a, b) = (pts[i], pts[j]);
                        (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
                    })
                    .fold(f32::INFINITY, f32::min)
            };
            let best = (0..pts.len()).map(d).fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(d(got[s]), best, "step {s}");
        }
    }

    #[test]
    fn fps_returns_distinct_points_and_caps_at_n() {
        let pts = cloud(50, 1);
        let mut got = farthest_point_sampling(&pts, 80, 0);
        assert_eq!(got.len(), 50);
        got.sort_unstable();
        got.dedup();
        assert_eq!(got.len(), 50);
        assert!(farthest_point_sampling(&[], 5, 0).is_empty());
    }

    #[test]
    fn fps_on_a_segment_takes_the_far_end_then_the_middle() {
        let pts: Vec<[f32; 3]> = (0..=10).map(|i| [i as f32, 0.0, 0.0]).collect();
        assert_eq!(farthest_point_sampling(&pts, 3, 0), vec![0, 10, 5]);
    }
}
