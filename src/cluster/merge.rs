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

use rayon::prelude::*;

use super::kdtree::KdTree;
use super::{MergeConfig, distance_key, from_distance_key, keep_least_in_order};

/// Merged labels, dense `0..k` in order of first appearance.
pub fn merge(
    positions: &[[f32; 3]],
    features: &[f32],
    dim: usize,
    labels: &[u32],
    cfg: &MergeConfig,
) -> Vec<u32> {
    merge_with(&contact_graph(positions, cfg), features, dim, labels, cfg)
}

/// [`merge`] with the contact graph of the same positions and config already searched (it
/// does not depend on the labels, so the pipeline searches it alongside the earlier stages).
pub fn merge_with(
    graph: &ContactGraph,
    features: &[f32],
    dim: usize,
    labels: &[u32],
    cfg: &MergeConfig,
) -> Vec<u32> {
    let n = labels.len();
    let k = labels.iter().map(|&l| l as usize + 1).max().unwrap_or(0);
    if k < 2 || n < 2 {
        return densify(labels);
    }
    assert_eq!(graph.n, n, "a contact graph of other positions");
    let contacts = contact_counts(graph, labels);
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

/// Per-label [`Sums`] of `features` (rows of `dim`).
fn cluster_stats(features: &[f32], dim: usize, labels: &[u32], k: usize) -> Vec<Sums> {
    // The widths in use get sums with the width fixed at compile time (arrays, unrolled
    // loops); the same additions in the same order as `Sums::push`, so the same figures.
    match dim {
        3 => cluster_stats_by::<FixedSums<3, 6>>(features, dim, labels, k),
        6 => cluster_stats_by::<FixedSums<6, 21>>(features, dim, labels, k),
        8 => cluster_stats_by::<FixedSums<8, 36>>(features, dim, labels, k),
        16 => cluster_stats_by::<FixedSums<16, 136>>(features, dim, labels, k),
        _ => cluster_stats_by::<Sums>(features, dim, labels, k),
    }
}

/// What [`cluster_stats`] accumulates per label and chunk.
trait Accumulate: Clone + Send {
    fn new(dim: usize) -> Self;
    fn push(&mut self, f: &[f32]);
    fn into_sums(self) -> Sums;
}

impl Accumulate for Sums {
    fn new(dim: usize) -> Self {
        Sums::new(dim)
    }
    fn push(&mut self, f: &[f32]) {
        Sums::push(self, f)
    }
    fn into_sums(self) -> Sums {
        self
    }
}

/// [`Sums`] of width `D` in arrays (`T = D(D + 1)/2` outer-product sums).
#[derive(Debug, Clone, Copy)]
struct FixedSums<const D: usize, const T: usize> {
    n: f64,
    s: [f64; D],
    ss: [f64; T],
}

impl<const D: usize, const T: usize> Accumulate for FixedSums<D, T> {
    fn new(dim: usize) -> Self {
        assert!(
            dim == D && T == D * (D + 1) / 2,
            "FixedSums<{D}, {T}> for width {dim}"
        );
        FixedSums {
            n: 0.0,
            s: [0.0; D],
            ss: [0.0; T],
        }
    }
    #[inline]
    fn push(&mut self, f: &[f32]) {
        let f: &[f32; D] = f.try_into().expect("a row of the sums' width");
        self.n += 1.0;
        let mut t = 0;
        for i in 0..D {
            let fi = f[i] as f64;
            self.s[i] += fi;
            for &fj in &f[i..] {
                self.ss[t] += fi * fj as f64;
                t += 1;
            }
        }
    }
    fn into_sums(self) -> Sums {
        Sums {
            n: self.n,
            s: self.s.to_vec(),
            ss: self.ss.to_vec(),
        }
    }
}

/// [`cluster_stats`] with the accumulator `A`.
fn cluster_stats_by<A: Accumulate>(
    features: &[f32],
    dim: usize,
    labels: &[u32],
    k: usize,
) -> Vec<Sums> {
    const CHUNK: usize = 16_384;
    // Per chunk, the sums of each label present, in index order; the chunks' sums are then
    // added chunk by chunk in order, so the figures do not depend on the thread count.
    // Few labels: a slot per label (no map lookup per Gaussian), while a chunk's slots
    // take at most 2 MiB.
    let dense = k.saturating_mul(std::mem::size_of::<Option<A>>()) <= 2 << 20;
    labels
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(c, ls)| {
            let mut slots: Vec<Option<A>> = if dense { vec![None; k] } else { Vec::new() };
            let mut map: HashMap<u32, A> = HashMap::default();
            for (r, &l) in ls.iter().enumerate() {
                let i = c * CHUNK + r;
                let sums = if dense {
                    slots[l as usize].get_or_insert_with(|| A::new(dim))
                } else {
                    map.entry(l).or_insert_with(|| A::new(dim))
                };
                sums.push(&features[i * dim..(i + 1) * dim]);
            }
            let mut part: Vec<(u32, Sums)> = if dense {
                slots
                    .into_iter()
                    .enumerate()
                    .filter_map(|(l, s)| s.map(|s| (l as u32, s.into_sums())))
                    .collect()
            } else {
                map.into_iter().map(|(l, s)| (l, s.into_sums())).collect()
            };
            part.sort_unstable_by_key(|p| p.0);
            part
        })
        .collect::<Vec<_>>()
        .into_iter()
        .fold(vec![Sums::new(dim); k], |mut acc, part| {
            for (l, sums) in part {
                acc[l as usize].add(&sums);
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

/// Contacts between clusters: (lower label, higher label) → count, one per sampled
/// Gaussian's neighbour in the graph that carries another label.
fn contact_counts(graph: &ContactGraph, labels: &[u32]) -> HashMap<(u32, u32), u64> {
    let stride = graph.stride;
    let label = |s: usize| labels[s * stride];
    let mut out: HashMap<(u32, u32), u64> = HashMap::default();
    for (i, nbrs) in graph.found.iter().enumerate() {
        let li = label(i);
        for &j in nbrs {
            let lj = label(j as usize);
            if lj != li {
                *out.entry((li.min(lj), li.max(lj))).or_insert(0) += 1;
            }
        }
    }
    out
}

/// The sample's neighbours within the contact radius, found before any label is known.
#[derive(Debug, Clone)]
pub struct ContactGraph {
    /// Gaussians the graph was searched on.
    n: usize,
    /// Sample `s` is Gaussian `s · stride`.
    stride: usize,
    /// Per sample, its neighbours (sample indices) within the radius.
    found: Vec<Vec<u32>>,
}

/// The contact graph is a k-nearest-neighbour graph over an evenly strided sample of at most
/// `max_queries` Gaussians (all of them below that count): each sampled Gaussian looks up its
/// `neighbours` nearest among the sample. Searching the sample rather than the whole cloud
/// keeps the cost at O(m log m) for m samples whatever the cloud's size and density (a scan
/// packs a near wall with far more points per cell than a far one); the sample is a thinner
/// copy of the same surfaces, so the default radius (3 × the sample's median nearest-neighbour
/// distance) scales with it, and two clusters that touch still meet along their border.
///
/// Only neighbours within the radius count, so the searches run in the project's k-d tree
/// ([`super::kdtree`]) in two passes: each sample's nearest other one (for the default
/// radius), then a radius search whose `neighbours` least by (distance, index) are the
/// neighbours of a k-nearest search that lie within the radius.
pub fn contact_graph(positions: &[[f32; 3]], cfg: &MergeConfig) -> ContactGraph {
    let n = positions.len();
    let stride = n.div_ceil(cfg.max_queries.max(1)).max(1);
    let sample: Vec<[f32; 3]> = positions.iter().step_by(stride).copied().collect();
    let m = sample.len();
    let k = cfg.neighbours.min(m.saturating_sub(1));
    if k == 0 {
        return ContactGraph {
            n,
            stride,
            found: Vec::new(),
        };
    }
    let flat: Vec<f32> = sample.iter().flatten().copied().collect();
    let tree = KdTree::new(&flat, 3);
    let row = |i: usize| &flat[i * 3..i * 3 + 3];
    // The default radius: 3 × the median distance from a sample to its nearest other one.
    let radius = cfg.radius.unwrap_or_else(|| {
        let mut nn: Vec<f32> = (0..m)
            .into_par_iter()
            .with_min_len(256)
            .filter_map(|i| tree.nearest_except(row(i), i as u32).map(|(_, d)| d.sqrt()))
            .collect();
        if nn.is_empty() {
            return 0.0;
        }
        let mid = nn.len() / 2;
        let (_, med, _) = nn.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
        3.0 * *med
    });
    // The `k` nearest other samples by (distance, index), of those within the radius: a
    // radius search (a hair wider, so that rounding cannot drop a neighbour at the radius),
    // then the `k` least. These are the neighbours of a k-nearest search that lie within
    // the radius, the only ones that count.
    let reach2 = radius * radius * (1.0 + 1e-5) + f32::MIN_POSITIVE;
    let found: Vec<Vec<u32>> = (0..m)
        .into_par_iter()
        .with_min_len(256)
        .map_init(
            || (Vec::new(), Vec::new()),
            |(hits, keys): &mut (Vec<(u32, f32)>, Vec<u64>), i| {
                tree.within_unordered(row(i), reach2, hits);
                // Ordered by (distance, index) as integer keys.
                keys.clear();
                keys.extend(
                    hits.iter()
                        .filter(|&&(j, _)| j as usize != i)
                        .map(|&(j, d)| distance_key(d, j)),
                );
                keep_least_in_order(keys, k);
                keys.iter()
                    .map(|&key| from_distance_key(key))
                    .filter(|&(d, _)| d.sqrt() <= radius)
                    .map(|(_, j)| j)
                    .collect()
            },
        )
        .collect();
    ContactGraph { n, stride, found }
}

/// Dense relabelling `0..k` in order of first appearance (a table over the label values
/// while they are few, else a map).
fn densify(labels: &[u32]) -> Vec<u32> {
    let k = labels.iter().map(|&l| l as usize + 1).max().unwrap_or(0);
    if k <= 4 * labels.len() + 1024 {
        let mut table = vec![u32::MAX; k];
        let mut next = 0u32;
        return labels
            .iter()
            .map(|&l| {
                let t = &mut table[l as usize];
                if *t == u32::MAX {
                    *t = next;
                    next += 1;
                }
                *t
            })
            .collect();
    }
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
    fn fixed_width_sums_equal_the_general_ones() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        // Over two chunks, so that the chunk sums are added too; the last case has labels
        // enough that its chunks' slots give way to maps.
        for (dim, k) in [
            (3usize, 5usize),
            (6, 40),
            (8, 3),
            (16, 7),
            (5, 4),
            (6, 30_000),
        ] {
            let n = 40_000;
            let feats: Vec<f32> = (0..n * dim).map(|_| rng.random_range(-2.0..2.0)).collect();
            let labels: Vec<u32> = (0..n).map(|_| rng.random_range(0..k as u32)).collect();
            let got = cluster_stats(&feats, dim, &labels, k);
            let want = cluster_stats_by::<Sums>(&feats, dim, &labels, k);
            assert_eq!(got.len(), want.len());
            for (l, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_eq!(g.n, w.n, "dim {dim} label {l}");
                assert_eq!(g.s, w.s, "dim {dim} label {l}");
                assert_eq!(g.ss, w.ss, "dim {dim} label {l}");
            }
        }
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
        let contacts = contact_counts(&contact_graph(&pos, &sampled), &labels);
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
