//! Merge: join touching clusters whose instance features are not separated.
//!
//! The follow stage measures distances on G = [w·I, XYZ], so a large object (a floor, a wall,
//! a sofa) whose extent is many times the BIRCH threshold ends up in several clusters, each
//! holding one stretch of it. Under the Hungarian one-to-one matching of instance mIoU only
//! one of those pieces counts, so this over-segmentation costs more than any other error.
//! The pieces of one object share one feature distribution (the smoothing loss pulled every
//! Gaussian of one mask towards one mean), while two different objects that touch differ by
//! the contrastive margin. So the rule, the mirror image of [`super::refine`]'s split test:
//!
//! 1. Contact graph: over an evenly strided sample of at most `max_queries` Gaussians, each
//!    sampled Gaussian looks up its `neighbours` nearest in the sample (XYZ); a neighbour
//!    within `radius` (default: 3 × the sample's median nearest-neighbour distance) carrying
//!    another label is one contact between the two clusters. Pairs with at least
//!    `min_contacts` contacts touch.
//! 2. Separation of two clusters A, B: the distance between their mean features divided by
//!    the pooled standard deviation of their features along the line joining the means
//!    (`sqrt((n_A σ_A² + n_B σ_B²) / (n_A + n_B))`, σ² = dᵀΣd / |d|² from each cluster's
//!    feature covariance Σ). It is scale-free, like the split test.
//! 3. Greedy agglomeration: merge the touching pair of least separation while it is below
//!    `separation`; the merged cluster's sums (count, feature sum, feature outer-product sum —
//!    additive like BIRCH's CF entries) and contacts are the sums of its parts, and the test
//!    goes on with them.
//!
//! The result depends only on the input and the config: per-thread contact maps are summed in
//! a fixed order and ties break by the lower label pair.

use rustc_hash::FxHashMap as HashMap;
use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::MergeConfig;

/// Merged labels, dense `0..k` in order of first appearance.
pub fn merge(
    positions: &[[f32; 3]],
    features: &[f32],
    dim: usize,
    labels: &[u32],
    cfg: &MergeConfig,
) -> Vec<u32> {
    let n = positions.len();
    let k = labels.iter().map(|&l| l as usize + 1).max().unwrap_or(0);
    if k < 2 || n < 2 {
        return densify(labels);
    }
    let contacts = contact_counts(positions, labels, cfg);
    let mut stats = cluster_stats(features, dim, labels, k);
    // Adjacency: per cluster, its touching clusters with (contact count, separation). The
    // separation of a pair is cached and recomputed only when one side absorbs another.
    let mut adj: Vec<HashMap<u32, (u64, f64)>> = vec![HashMap::default(); k];
    for (&(a, b), &c) in &contacts {
        let s = separation(&stats[a as usize], &stats[b as usize]);
        adj[a as usize].insert(b, (c, s));
        adj[b as usize].insert(a, (c, s));
    }
    // owner[l] == l while cluster l is alive; a merged cluster points at its absorber.
    let mut owner: Vec<u32> = (0..k as u32).collect();
    loop {
        let mut best: Option<(f64, u32, u32)> = None;
        for (a, edges) in adj.iter().enumerate() {
            for (&b, &(c, s)) in edges {
                if (b as usize) <= a || c < cfg.min_contacts as u64 {
                    continue;
                }
                let better = match best {
                    None => true,
                    Some((bs, ba, bb)) => s < bs || (s == bs && (a as u32, b) < (ba, bb)),
                };
                if better {
                    best = Some((s, a as u32, b));
                }
            }
        }
        let Some((s, a, b)) = best else { break };
        if s >= cfg.separation as f64 {
            break;
        }
        // Fold b into a: sums, then contacts, then the separations of a's edges.
        let (a, b) = (a as usize, b as usize);
        let sb = std::mem::take(&mut stats[b]);
        stats[a].add(&sb);
        owner[b] = a as u32;
        let nb = std::mem::take(&mut adj[b]);
        adj[a].remove(&(b as u32));
        for (c, (cnt, _)) in nb {
            if c as usize != a {
                adj[c as usize].remove(&(b as u32));
                adj[a].entry(c).or_insert((0, 0.0)).0 += cnt;
            }
        }
        let neighbours: Vec<(u32, u64)> = adj[a].iter().map(|(&c, &(n, _))| (c, n)).collect();
        for (c, cnt) in neighbours {
            let s = separation(&stats[a], &stats[c as usize]);
            adj[a].insert(c, (cnt, s));
            adj[c as usize].insert(a as u32, (cnt, s));
        }
    }
    // Resolve chains (a merged cluster's owner may itself have been merged later).
    let root = |mut l: u32| {
        while owner[l as usize] != l {
            l = owner[l as usize];
        }
        l
    };
    let merged: Vec<u32> = labels.iter().map(|&l| root(l)).collect();
    densify(&merged)
}

/// Per-cluster additive feature sums.
#[derive(Debug, Clone, Default)]
struct Sums {
    n: f64,
    s: Vec<f64>,
    /// Upper-triangular outer-product sums, row-major (i ≤ j).
    ss: Vec<f64>,
}

impl Sums {
    fn new(dim: usize) -> Sums {
        Sums {
            n: 0.0,
            s: vec![0.0; dim],
            ss: vec![0.0; dim * (dim + 1) / 2],
        }
    }
    fn push(&mut self, f: &[f32]) {
        self.n += 1.0;
        let mut t = 0;
        for (i, &fi) in f.iter().enumerate() {
            self.s[i] += fi as f64;
            for &fj in &f[i..] {
                self.ss[t] += fi as f64 * fj as f64;
                t += 1;
            }
        }
    }
    fn add(&mut self, o: &Sums) {
        self.n += o.n;
        self.s.iter_mut().zip(&o.s).for_each(|(a, b)| *a += b);
        self.ss.iter_mut().zip(&o.ss).for_each(|(a, b)| *a += b);
    }
    fn mean(&self) -> Vec<f64> {
        self.s.iter().map(|v| v / self.n.max(1.0)).collect()
    }
    /// Variance of the features along the unit direction `u`.
    fn var_along(&self, u: &[f64], mean: &[f64]) -> f64 {
        let n = self.n.max(1.0);
        let dim = u.len();
        let mut q = 0.0;
        let mut t = 0;
        for i in 0..dim {
            for j in i..dim {
                let cov = self.ss[t] / n - mean[i] * mean[j];
                let w = if i == j { 1.0 } else { 2.0 };
                q += w * u[i] * u[j] * cov;
                t += 1;
            }
        }
        q.max(0.0)
    }
}

fn cluster_stats(features: &[f32], dim: usize, labels: &[u32], k: usize) -> Vec<Sums> {
    const CHUNK: usize = 16_384;
    labels
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(c, ls)| {
            let mut part: HashMap<u32, Sums> = HashMap::default();
            for (r, &l) in ls.iter().enumerate() {
                let i = c * CHUNK + r;
                part.entry(l)
                    .or_insert_with(|| Sums::new(dim))
                    .push(&features[i * dim..(i + 1) * dim]);
            }
            part
        })
        .collect::<Vec<_>>()
        .into_iter()
        .fold(vec![Sums::new(dim); k], |mut acc, part| {
            let mut keys: Vec<u32> = part.keys().copied().collect();
            keys.sort_unstable();
            for l in keys {
                acc[l as usize].add(&part[&l]);
            }
            acc
        })
}

/// Mean gap in pooled standard deviations along the line joining the means.
fn separation(a: &Sums, b: &Sums) -> f64 {
    let (ma, mb) = (a.mean(), b.mean());
    let d: Vec<f64> = ma.iter().zip(&mb).map(|(x, y)| x - y).collect();
    let len = d.iter().map(|v| v * v).sum::<f64>().sqrt();
    if len < 1e-12 {
        return 0.0;
    }
    let u: Vec<f64> = d.iter().map(|v| v / len).collect();
    let pooled = (a.n * a.var_along(&u, &ma) + b.n * b.var_along(&u, &mb)) / (a.n + b.n);
    len / pooled.sqrt().max(1e-12)
}

/// Contacts between clusters: (lower label, higher label) → count.
///
/// The contact graph is a k-nearest-neighbour graph over an evenly strided sample of at most
/// `max_queries` Gaussians (all of them below that count): each sampled Gaussian looks up its
/// `neighbours` nearest among the sample. Searching the sample rather than the whole cloud
/// keeps the cost at O(m log m) for m samples whatever the cloud's size and density (a scan
/// packs a near wall with far more points per cell than a far one); the sample is a thinner
/// copy of the same surfaces, so the default radius (3 × the sample's median nearest-neighbour
/// distance) scales with it, and two clusters that touch still meet along their border.
fn contact_counts(
    positions: &[[f32; 3]],
    labels: &[u32],
    cfg: &MergeConfig,
) -> HashMap<(u32, u32), u64> {
    let n = positions.len();
    let stride = n.div_ceil(cfg.max_queries.max(1)).max(1);
    let sample: Vec<[f32; 3]> = positions.iter().step_by(stride).copied().collect();
    let m = sample.len();
    let k = cfg.neighbours.min(m.saturating_sub(1));
    if k == 0 {
        return HashMap::default();
    }
    let tree: ImmutableKdTree<f32, 3> =
        ImmutableKdTree::new_from_slice(&sample).expect("a k-d tree over finite points");
    let kq = NonZero::new(k + 1).expect("k + 1 ≥ 1");
    // Neighbours of every sample (itself excluded) by increasing (distance, index).
    let found: Vec<Vec<(u32, f32)>> = sample
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let mut all: Vec<(f32, u32)> = tree
                .query(p)
                .nearest_n::<SquaredEuclidean<f32>>(kq)
                .execute()
                .into_iter()
                .filter(|r| r.item as usize != i)
                .map(|r| (super::fpfh::d2(*p, sample[r.item as usize]), r.item))
                .collect();
            all.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            all.truncate(k);
            all.iter().map(|&(d, j)| (j, d.sqrt())).collect()
        })
        .collect();
    let radius = cfg.radius.unwrap_or_else(|| {
        let mut nn: Vec<f32> = found
            .iter()
            .filter_map(|v| v.first().map(|&(_, d)| d))
            .collect();
        if nn.is_empty() {
            return 0.0;
        }
        let mid = nn.len() / 2;
        let (_, med, _) = nn.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
        3.0 * *med
    });
    let label = |s: usize| labels[s * stride];
    let mut out: HashMap<(u32, u32), u64> = HashMap::default();
    for (i, nbrs) in found.iter().enumerate() {
        let li = label(i);
        for &(j, d) in nbrs {
            let lj = label(j as usize);
            if lj != li && d <= radius {
                *out.entry((li.min(lj), li.max(lj))).or_insert(0) += 1;
            }
        }
    }
    out
}

/// Dense relabelling `0..k` in order of first appearance.
fn densify(labels: &[u32]) -> Vec<u32> {
    let mut map: HashMap<u32, u32> = HashMap::default();
    labels
        .iter()
        .map(|&l| {
            let next = map.len() as u32;
            *map.entry(l).or_insert(next)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn cfg() -> MergeConfig {
        MergeConfig {
            enabled: true,
            ..MergeConfig::default()
        }
    }

    /// A strip of points along x with a feature per point; labels split it into pieces.
    fn strip(n: usize, feature: impl Fn(f32) -> [f32; 2], seed: u64) -> (Vec<[f32; 3]>, Vec<f32>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut pos = Vec::new();
        let mut feat = Vec::new();
        for i in 0..n {
            let x = i as f32 / n as f32 * 4.0;
            pos.push([x, rng.random_range(0.0..0.1), 0.0]);
            let f = feature(x);
            feat.push(f[0] + rng.random_range(-0.05..0.05));
            feat.push(f[1] + rng.random_range(-0.05..0.05));
        }
        (pos, feat)
    }

    #[test]
    fn pieces_of_one_object_merge_and_two_objects_stay_apart() {
        // x < 2: object A (feature (1, 0)); x ≥ 2: object B (feature (0, 1)). The follow
        // stage cut each into two pieces at x = 1 and x = 3.
        let (pos, feat) = strip(4000, |x| if x < 2.0 { [1.0, 0.0] } else { [0.0, 1.0] }, 1);
        let labels: Vec<u32> = pos.iter().map(|p| (p[0] as u32).min(3)).collect();
        let out = merge(&pos, &feat, 2, &labels, &cfg());
        for (i, p) in pos.iter().enumerate() {
            let want = if p[0] < 2.0 { 0 } else { 1 };
            assert_eq!(out[i], want, "point {i} at x = {}", p[0]);
        }
    }

    #[test]
    fn contacts_from_a_sample_of_a_larger_cloud_give_the_same_merge() {
        // The strip of the first test with 20,000 points, contacts from 1,000 of them.
        let (pos, feat) = strip(20_000, |x| if x < 2.0 { [1.0, 0.0] } else { [0.0, 1.0] }, 5);
        let labels: Vec<u32> = pos.iter().map(|p| (p[0] as u32).min(3)).collect();
        let sampled = MergeConfig {
            max_queries: 1_000,
            ..cfg()
        };
        let contacts = contact_counts(&pos, &labels, &sampled);
        // Only neighbouring pieces touch: 0–1, 1–2, 2–3.
        let mut pairs: Vec<(u32, u32)> = contacts.keys().copied().collect();
        pairs.sort_unstable();
        assert_eq!(pairs, vec![(0, 1), (1, 2), (2, 3)], "{contacts:?}");
        let out = merge(&pos, &feat, 2, &labels, &sampled);
        assert_eq!(out, merge(&pos, &feat, 2, &labels, &cfg()));
        assert!(
            out.iter()
                .zip(&pos)
                .all(|(&l, p)| l == u32::from(p[0] >= 2.0))
        );
    }

    #[test]
    fn separated_pieces_do_not_merge_however_similar() {
        // Two pieces of identical features, 1 m apart: no contact, no merge.
        let (mut pos, feat) = strip(2000, |_| [1.0, 0.0], 2);
        for p in pos.iter_mut() {
            if p[0] >= 2.0 {
                p[0] += 1.0;
            }
        }
        let labels: Vec<u32> = pos.iter().map(|p| u32::from(p[0] >= 2.0)).collect();
        let out = merge(&pos, &feat, 2, &labels, &cfg());
        assert_eq!(out, labels);
    }

    #[test]
    fn merging_is_transitive_over_a_chain_and_labels_are_dense() {
        let (pos, feat) = strip(3000, |_| [0.5, 0.5], 3);
        // Five pieces with gaps in the label numbers.
        let labels: Vec<u32> = pos.iter().map(|p| 7 * (p[0] as u32).min(4)).collect();
        let out = merge(&pos, &feat, 2, &labels, &cfg());
        assert!(out.iter().all(|&l| l == 0), "one object");
        // Disabled threshold (0): nothing merges, labels are only made dense.
        let none = merge(
            &pos,
            &feat,
            2,
            &labels,
            &MergeConfig {
                separation: 0.0,
                ..cfg()
            },
        );
        let want: Vec<u32> = labels.iter().map(|&l| l / 7).collect();
        assert_eq!(none, want);
    }

    #[test]
    fn separation_is_scale_free_and_symmetric() {
        let mut a = Sums::new(2);
        let mut b = Sums::new(2);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        for _ in 0..500 {
            a.push(&[rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)]);
            b.push(&[
                3.0 + rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ]);
        }
        let s = separation(&a, &b);
        // Uniform(-1, 1) has σ = 1/√3: a gap of 3 is 3√3 ≈ 5.2 σ.
        assert!((s - 3.0 * 3f64.sqrt()).abs() < 0.3, "{s}");
        assert!((separation(&b, &a) - s).abs() < 1e-9);
        let (mut a10, mut b10) = (Sums::new(2), Sums::new(2));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        for _ in 0..500 {
            a10.push(&[
                10.0 * rng.random_range(-1.0..1.0),
                10.0 * rng.random_range(-1.0..1.0),
            ]);
            b10.push(&[
                30.0 + 10.0 * rng.random_range(-1.0..1.0),
                10.0 * rng.random_range(-1.0..1.0),
            ]);
        }
        assert!((separation(&a10, &b10) - s).abs() < 1e-6 * s);
    }
}
