//! The follow stage: every Gaussian joins the nearest centre in G = [w·I, XYZ] or starts a
//! new one.
//!
//! The centres are BIRCH's leaf subclusters (not the merged clusters of its global step): a
//! large object such as a floor is many subclusters chained together, and its far corners
//! are close to one of them even though they are far from the object's mean. Each centre
//! carries the cluster label it got from the global step.
//!
//! Gaussians are taken in index order, `chunk` at a time. Within a chunk the nearest centre
//! of every Gaussian is found in parallel; then, in order, a Gaussian under the join
//! threshold is added to its centre's running sum, and the others are grouped greedily into
//! new centres (the first one opens a centre, later ones join the nearest new centre under the
//! join threshold). Centres become the running means of their members after each chunk — the
//! paper's "after each assignment", batched so the search can run in parallel; the result
//! still does not depend on the thread count.
//!
//! Searches are sublinear in the number of centres ([`super::kdtree`]), and every one returns
//! what a scan over the centres in order would (the same squared distances, ties to the lower
//! index), so the index changes the cost, never the result. How each index stays valid while
//! centres move:
//! - the chunk's search runs against the alive centres' means as they are when the chunk
//!   begins, which is what the batched update means; a k-d tree is built over those means at
//!   the start of every chunk (a few thousand rows: about a millisecond), and it is exact for
//!   the whole chunk;
//! - the chunk's new centres move as Gaussians join them, and the merge step moves the centres
//!   that absorb one: both are searched with a [`super::kdtree::DriftIndex`], a tree over
//!   positions as they were plus each row's drift since, which bounds how far a moved centre
//!   can be and is rebuilt when a centre has drifted more than a quarter of the threshold;
//! - the final merge and the dissolution of tiny clusters build a tree over the final means.
//!
//! After each chunk, each centre the chunk opened is absorbed (sums added) by the nearest
//! existing centre when that is under the merge threshold; otherwise it stays as a new
//! cluster — searchable by later chunks only if at least two Gaussians opened it, so lone
//! outliers (noisy features) do not pile up as centres. At the end every surviving new
//! centre is merged (union–find, transitively) with every centre under the merge threshold,
//! and clusters smaller than `min_cluster_size` are dissolved into the nearest centre of a
//! larger one (an addition to the paper: noisy Gaussians would otherwise be singletons).
//!
//! Thresholds ([`FollowMode`]):
//! - `absolute` (default): join if ‖g − c‖ ≤ join·T (default 2), merge if ‖c − c′‖ ≤ merge·T
//!   (default 3), with T the BIRCH threshold. T is the RMS radius BIRCH allowed a subcluster,
//!   so a member can lie about 2 T from its centre; a new centre is by construction more than
//!   `join` from every centre, so `merge` must exceed `join` for regions the control points
//!   missed (flat interiors, when FPFH took the edges) to chain back to their object. The rule
//!   is the same for every chunk.
//! - `normalised` (the public code): the chunk × centres matrix of squared distances is
//!   min-max normalised and a Gaussian joins if its normalised minimum is ≤ join (0.1); the
//!   merge uses the new × all centre matrix normalised the same way (≤ 0.1). This makes the
//!   effective radius depend on what else is in the chunk (a chunk spanning the whole room
//!   has a loose one, a chunk inside one object a tight one), which is why it is not the
//!   default.

use rayon::prelude::*;

use super::birch::UnionFind;
use super::control::ControlResult;
use super::kdtree::{DriftIndex, KdTree};
use super::scan::{BLOCK, CentreScan};
use super::{FollowConfig, FollowMode, GSpace};

/// Most alive centres for which a chunk's searches scan them as a matrix product
/// ([`super::scan`]) rather than descend the k-d tree.
pub const SCAN_CENTRES: usize = 1024;

/// Labels after the follow stage (dense, `0..k`) and how many centres it opened.
#[derive(Debug, Clone)]
pub struct FollowResult {
    pub labels: Vec<u32>,
    pub n_new: usize,
    /// Centres opened by Gaussians no centre took (before the merge steps).
    pub n_opened: usize,
    /// Final centres, row-major in G-space, and the label of each.
    pub centres: Vec<f32>,
    pub centre_labels: Vec<u32>,
}

struct Centres {
    dim: usize,
    mean: Vec<f32>,
    sum: Vec<f64>,
    count: Vec<f64>,
}

impl Centres {
    fn len(&self) -> usize {
        self.count.len()
    }
    fn push(&mut self, x: &[f32]) -> usize {
        self.mean.extend_from_slice(x);
        self.sum.extend(x.iter().map(|&v| v as f64));
        self.count.push(1.0);
        self.len() - 1
    }
    fn add(&mut self, c: usize, x: &[f32]) {
        let d = self.dim;
        for (s, &v) in self.sum[c * d..(c + 1) * d].iter_mut().zip(x) {
            *s += v as f64;
        }
        self.count[c] += 1.0;
    }
    fn refresh(&mut self, c: usize) {
        let d = self.dim;
        let n = self.count[c];
        for k in 0..d {
            self.mean[c * d + k] = (self.sum[c * d + k] / n) as f32;
        }
    }
    fn row(&self, c: usize) -> &[f32] {
        &self.mean[c * self.dim..(c + 1) * self.dim]
    }
}

/// Threshold test on a squared distance: absolute (`d2 ≤ limit²`) or min-max normalised.
#[derive(Debug, Clone, Copy)]
enum Rule {
    Absolute(f32),
    Normalised { min: f32, span: f32, limit: f32 },
}

impl Rule {
    #[inline]
    fn ok(self, d2: f32) -> bool {
        match self {
            Rule::Absolute(l2) => d2 <= l2,
            Rule::Normalised { min, span, limit } => span <= 0.0 || (d2 - min) / span <= limit,
        }
    }
}

/// Runs the follow stage over every row of `g`.
// Centre ids index several parallel arrays (sums, counts, redirect); index loops keep them in step.
#[allow(clippy::needless_range_loop)]
pub fn follow(g: &GSpace, ctrl: &ControlResult, cfg: &FollowConfig) -> FollowResult {
    let dim = g.dim;
    let n = g.len();
    let t = ctrl.threshold;
    let k0 = ctrl.counts.len();
    let mut cs = Centres {
        dim,
        mean: ctrl.centres.clone(),
        sum: ctrl
            .centres
            .chunks_exact(dim)
            .zip(&ctrl.counts)
            .flat_map(|(row, &c)| row.iter().map(move |&v| v as f64 * c as f64))
            .collect(),
        count: ctrl.counts.iter().map(|&c| c as f64).collect(),
    };
    let (join, merge) = match cfg.mode {
        FollowMode::Absolute => (cfg.join.unwrap_or(2.0) * t, cfg.merge.unwrap_or(3.0) * t),
        FollowMode::Normalised => (cfg.join.unwrap_or(0.1), cfg.merge.unwrap_or(0.1)),
    };
    // `redirect[c]` is the centre that absorbed `c` (itself while alive).
    let mut redirect: Vec<usize> = (0..k0).collect();
    // Alive centres, and their means packed for the search.
    let mut alive: Vec<usize> = (0..k0).collect();
    let mut packed = cs.mean.clone();
    let mut assign = vec![0u32; n];
    let mut n_opened = 0usize;
    for start in (0..n).step_by(cfg.chunk) {
        let end = (start + cfg.chunk).min(n);
        let k_before = cs.len();
        // The index over the alive centres as they are when the chunk begins: every search
        // of this chunk is against these means, so the index is exact for the whole chunk.
        let tree = KdTree::new(&packed, dim);
        // The absolute rule only asks for a centre within the join radius, so the search is
        // bounded by it (the same answer whenever one is that near); the normalised rule
        // needs every Gaussian's nearest distance for the chunk's minimum.
        let bound = match cfg.mode {
            FollowMode::Absolute => join * join,
            FollowMode::Normalised => f32::INFINITY,
        };
        let found = |a: Option<(u32, f32)>| match a {
            Some((p, d)) => (p as usize, d),
            None => (usize::MAX, f32::INFINITY),
        };
        // Few centres: a scan as a matrix product (the tree prunes little among them); many:
        // the tree. Both give the scan's answers.
        let near: Vec<(usize, f32)> = if alive.len() <= SCAN_CENTRES {
            let scan = CentreScan::new(&packed, dim);
            g.data[start * dim..end * dim]
                .par_chunks(4 * BLOCK * dim)
                .flat_map_iter(|xs| {
                    let mut out = Vec::with_capacity(4 * BLOCK);
                    scan.nearest_within(xs, bound, &mut out);
                    out.into_iter().map(found)
                })
                .collect()
        } else {
            (start..end)
                .into_par_iter()
                .with_min_len(256)
                .map(|i| found(tree.nearest_within(g.row(i), bound)))
                .collect()
        };
        let rule = match cfg.mode {
            FollowMode::Absolute => Rule::Absolute(join * join),
            FollowMode::Normalised => {
                let min = near.iter().map(|x| x.1).fold(f32::INFINITY, f32::min);
                // The largest squared distance of the chunk × centres matrix: a tree over the
                // chunk's rows and a farthest search from every centre, each pruning with the
                // running maximum (exact: a max is a max, whatever the order).
                let chunk_tree = KdTree::new(&g.data[start * dim..end * dim], dim);
                let max = packed
                    .par_chunks(dim)
                    .with_min_len(16)
                    .fold(|| 0.0f32, |m, c| chunk_tree.farthest_at_least(c, m))
                    .reduce(|| 0.0, f32::max);
                Rule::Normalised {
                    min,
                    span: max - min,
                    limit: join,
                }
            }
        };
        // The join radius as a distance, to size how far an indexed centre may drift.
        let join_radius = match rule {
            Rule::Absolute(l2) => l2.sqrt(),
            Rule::Normalised { min, span, limit } => (min + limit * span).max(0.0).sqrt(),
        };
        // Centres alive at the chunk's start that a Gaussian joined (a flag each: no sort).
        let mut touched = vec![false; k_before];
        // This chunk's new centres, searched by their running means.
        let mut fresh = DriftIndex::new(&[], dim, 0.25 * join_radius);
        for (k, i) in (start..end).enumerate() {
            let x = g.row(i);
            let (pos, d2) = near[k];
            if pos != usize::MAX && rule.ok(d2) {
                let c = alive[pos];
                cs.add(c, x);
                assign[i] = c as u32;
                touched[c] = true;
                continue;
            }
            // Far from every centre alive when the chunk began: join or open a centre among
            // those opened in this chunk.
            match fresh.nearest(x) {
                Some((j, dj)) if rule.ok(dj) => {
                    let c = k_before + j;
                    cs.add(c, x);
                    cs.refresh(c);
                    fresh.update(j, cs.row(c));
                    assign[i] = c as u32;
                }
                _ => {
                    n_opened += 1;
                    assign[i] = cs.push(x) as u32;
                    fresh.push(x);
                    redirect.push(cs.len() - 1);
                }
            }
        }
        let joined = (0..k_before).filter(|&c| touched[c]);
        for c in joined.chain(k_before..cs.len()) {
            cs.refresh(c);
        }
        // Merge this chunk's new centres into a centre under the merge threshold (absorbing
        // its sums, so the number of centres stays small), else keep them as new clusters.
        // The search is against `packed`: the chunk-start means, except for the entries this
        // loop changes (a centre that absorbed one, a new centre made searchable), which the
        // drift index tracks over the chunk's tree.
        let merge_rule = match rule {
            Rule::Absolute(_) => Rule::Absolute(merge * merge),
            Rule::Normalised { min, span, .. } => Rule::Normalised {
                min,
                span,
                limit: merge,
            },
        };
        let merge_radius = match merge_rule {
            Rule::Absolute(l2) => l2.sqrt(),
            Rule::Normalised { min, span, limit } => (min + limit * span).max(0.0).sqrt(),
        };
        let mut index = DriftIndex::with_tree(tree, &packed, 0.25 * merge_radius);
        for c in k_before..cs.len() {
            let x = cs.row(c).to_vec();
            let (pos, d2) = index.nearest(&x).unwrap_or((usize::MAX, f32::INFINITY));
            if pos != usize::MAX && merge_rule.ok(d2) {
                let target = alive[pos];
                absorb(&mut cs, c, target);
                redirect[c] = target;
                let t_row = cs.row(target).to_vec();
                packed[pos * dim..(pos + 1) * dim].copy_from_slice(&t_row);
                index.update(pos, &t_row);
            } else if cs.count[c] >= 2.0 {
                alive.push(c);
                packed.extend_from_slice(&x);
                index.push(&x);
            }
            // A new centre that nothing else in its chunk joined and that is far from every
            // centre is an outlier (a noisy feature): it stays a cluster of its own but is not
            // searched by later Gaussians, so outliers cannot slow the stage down.
        }
        for (pos, &c) in alive.iter().enumerate() {
            packed[pos * dim..(pos + 1) * dim].copy_from_slice(cs.row(c));
        }
    }
    let k = cs.len();
    let n_new = alive.iter().filter(|&&c| c >= k0).count();
    // Labels: centres of one BIRCH cluster share one; absorbed centres take their target's.
    let mut uf = UnionFind::new(k);
    let mut first_of = vec![usize::MAX; ctrl.birch.n_clusters];
    for (s, &cl) in ctrl.birch.cluster_of_subcluster.iter().enumerate() {
        let f = &mut first_of[cl as usize];
        if *f == usize::MAX {
            *f = s;
        } else {
            uf.union(*f, s);
        }
    }
    for (c, &r) in redirect.iter().enumerate() {
        uf.union(c, r);
    }
    // Final pass: surviving new centres merge with any alive centre under the threshold,
    // found by radius searches over an index of the final alive means.
    let news: Vec<usize> = (0..alive.len()).filter(|&p| alive[p] >= k0).collect();
    let final_tree = KdTree::new(&packed, dim);
    let final_rule = match cfg.mode {
        FollowMode::Absolute => Rule::Absolute(merge * merge),
        FollowMode::Normalised => {
            // Min and max over the news × (alive − itself) matrix.
            let (min, max) = news
                .par_iter()
                .fold(
                    || (f32::INFINITY, 0.0f32),
                    |(lo, hi), &p| {
                        let x = &packed[p * dim..(p + 1) * dim];
                        let near = final_tree
                            .nearest_except(x, p as u32)
                            .map_or(f32::INFINITY, |(_, d)| d);
                        (lo.min(near), final_tree.farthest_at_least(x, hi))
                    },
                )
                .reduce(|| (f32::INFINITY, 0.0), |x, y| (x.0.min(y.0), x.1.max(y.1)));
            Rule::Normalised {
                min,
                span: max - min,
                limit: merge,
            }
        }
    };
    let radius2 = match final_rule {
        Rule::Absolute(l2) => l2,
        Rule::Normalised { span, .. } if span <= 0.0 => f32::INFINITY,
        Rule::Normalised { min, span, limit } => (min + limit * span) * (1.0 + 1e-5),
    };
    let pairs: Vec<(usize, usize)> = news
        .par_iter()
        .flat_map_iter(|&p| {
            let x = &packed[p * dim..(p + 1) * dim];
            let mut hits = Vec::new();
            final_tree.within(x, radius2, &mut hits);
            let alive = &alive;
            hits.into_iter()
                .filter(move |&(q, d)| q as usize != p && final_rule.ok(d))
                .map(move |(q, _)| (alive[p], alive[q as usize]))
        })
        .collect();
    for (a, b) in pairs {
        uf.union(a, b);
    }
    let centre_labels = uf.labels();
    let mut labels: Vec<u32> = assign.iter().map(|&c| centre_labels[c as usize]).collect();
    // Tiny clusters (noisy Gaussians that opened a centre of their own) are dissolved: their
    // Gaussians join the nearest centre of a cluster that is large enough.
    let min_size = cfg.min_cluster_size.unwrap_or_else(|| (n / 20_000).max(10));
    if min_size > 1 {
        let nl = centre_labels
            .iter()
            .map(|&l| l as usize + 1)
            .max()
            .unwrap_or(0);
        let mut size = vec![0usize; nl];
        labels.iter().for_each(|&l| size[l as usize] += 1);
        let keep: Vec<usize> = alive
            .iter()
            .copied()
            .filter(|&c| size[centre_labels[c] as usize] >= min_size)
            .collect();
        if !keep.is_empty() && size.iter().any(|&z| z > 0 && z < min_size) {
            let kp: Vec<f32> = keep.iter().flat_map(|&c| cs.row(c).to_vec()).collect();
            let keep_tree = KdTree::new(&kp, dim);
            labels
                .par_iter_mut()
                .enumerate()
                .with_min_len(1024)
                .for_each(|(i, l)| {
                    if size[*l as usize] < min_size {
                        let (pos, _) = keep_tree.nearest(g.row(i)).expect("keep is not empty");
                        *l = centre_labels[keep[pos as usize]];
                    }
                });
        }
    }
    FollowResult {
        labels,
        n_new,
        n_opened,
        centres: cs.mean,
        centre_labels,
    }
}

fn absorb(cs: &mut Centres, from: usize, into: usize) {
    let d = cs.dim;
    for k in 0..d {
        cs.sum[into * d + k] += cs.sum[from * d + k];
    }
    cs.count[into] += cs.count[from];
    cs.refresh(into);
}

#[cfg(test)]
mod tests {
    use super::super::birch::birch;
    use super::*;
    use rand::{Rng, SeedableRng};

    fn blobs(n: usize, seed: u64) -> (GSpace, Vec<u32>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let centres = [
            [0.0f32, 0.0, 0.0],
            [4.0, 0.0, 0.0],
            [0.0, 4.0, 0.0],
            [0.0, 0.0, 4.0],
        ];
        let mut data = Vec::new();
        let mut gt = Vec::new();
        for i in 0..n {
            let c = centres[i % 4];
            for a in c {
                data.push(a + rng.random::<f32>() - 0.5);
            }
            gt.push((i % 4) as u32);
        }
        (GSpace { dim: 3, data }, gt)
    }

    fn control_from(g: &GSpace, idx: &[usize], t: f32) -> ControlResult {
        let rows: Vec<f32> = idx.iter().flat_map(|&i| g.row(i).to_vec()).collect();
        let b = birch(&rows, g.dim, t as f64, 10, 10, Some(2.0 * t));
        ControlResult {
            control: idx.to_vec(),
            centres: b
                .subclusters
                .iter()
                .flat_map(|s| s.cf.centroid().into_iter().map(|v| v as f32))
                .collect(),
            counts: b.subclusters.iter().map(|s| s.cf.n).collect(),
            birch: b,
            threshold: t,
        }
    }

    fn same_partition(a: &[u32], b: &[u32]) -> bool {
        let mut m = std::collections::HashMap::new();
        let mut r = std::collections::HashMap::new();
        a.iter()
            .zip(b)
            .all(|(x, y)| *m.entry(x).or_insert(y) == y && *r.entry(y).or_insert(x) == x)
    }

    #[test]
    fn follow_assigns_separable_blobs_to_their_control_clusters() {
        let (g, gt) = blobs(4000, 1);
        // Control points from the first 200 Gaussians only.
        let ctrl = control_from(&g, &(0..200).collect::<Vec<_>>(), 0.4);
        assert_eq!(ctrl.birch.n_clusters, 4);
        let r = follow(&g, &ctrl, &FollowConfig::default());
        assert!(same_partition(&r.labels, &gt));
    }

    #[test]
    fn follow_opens_and_merges_new_clusters_for_an_unseen_blob() {
        let (g, gt) = blobs(4000, 2);
        // Control points only from blobs 0..3: blob 3 must be discovered by the follow stage,
        // as several new centres that merge into one cluster.
        let idx: Vec<usize> = (0..400).filter(|i| i % 4 != 3).collect();
        let ctrl = control_from(&g, &idx, 0.3);
        assert_eq!(ctrl.birch.n_clusters, 3);
        let r = follow(&g, &ctrl, &FollowConfig::default());
        assert!(r.n_new >= 1);
        assert!(same_partition(&r.labels, &gt), "four clusters");
    }

    #[test]
    fn follow_normalised_mode_separates_far_blobs() {
        let (g, gt) = blobs(4000, 3);
        let ctrl = control_from(&g, &(0..200).collect::<Vec<_>>(), 0.4);
        let cfg = FollowConfig {
            mode: FollowMode::Normalised,
            ..FollowConfig::default()
        };
        let r = follow(&g, &ctrl, &cfg);
        assert!(same_partition(&r.labels, &gt));
    }
}
