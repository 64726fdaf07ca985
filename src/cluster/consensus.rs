//! Consensus: relabel Gaussians by the 2D masks they are seen in, across views.
//!
//! The earlier stages see only the instance features and positions. Two kinds of error survive
//! them (measured on the synthetic `room`, see the README's ablation): Gaussians behind a small
//! object that were trained on the front object's mask through gaps between splats, and so
//! carry its feature (a "halo" joined to the wrong cluster), and large objects cut into several
//! clusters whose features drifted apart across views. Both are visible in the masks the
//! features were trained from: a Gaussian that is actually seen lies inside the mask of its own
//! object in every view that sees it, and one mask covers the whole visible part of an object.
//!
//! The stage, given each view's camera, the surface depth rendered from the trained Gaussians
//! and the mask-id map at one level (the object level, as in training):
//! 1. Visibility, once: Gaussian `g` is seen in view `v` at pixel `p` when its centre projects
//!    into the image at `p`, in front of the camera, inside a mask, and its camera depth `z`
//!    is within `depth_tolerance × d` of the rendered surface depth `d` at `p`. A hidden
//!    Gaussian casts no vote. `d` is the camera z of the splat at which the pixel's
//!    transmittance first falls below `surface_transmittance` (0.6), not the expected depth:
//!    the expected depth blends a front object into what is behind it and lies 1–3 % in front
//!    of the Gaussians it should match (measured on the trained `room`), and a threshold
//!    above the median's ½ puts the surface at the first splat a ray meets rather than inside
//!    a stack of translucent ones.
//! 2. Joins, once (`join_share`, optional): for each view, every cluster with at least
//!    `min_seen` seen Gaussians has a dominant mask (the one most of them are seen in). Two
//!    clusters are joined when, among the views where both have one (at least `min_views`),
//!    the dominant masks are the same in at least `join_share` of them: pieces of one object
//!    seen whole. The defaults (0.8, 10, 3) are strict: at (0.5, 5, 2) the small, noisy
//!    clusters of the k-means codebook are joined to their neighbours (0.85 → 0.68 mIoU on
//!    `room`), while from 3 views up the result hardly depends on the values.
//! 3. Each round: every mask `(v, m)` takes the label most of its seen Gaussians carry (ties:
//!    the lower label) when that label holds at least `min_share` of them, and when at least
//!    `focus` (0.4) of that label's Gaussians seen in view `v` lie in `m`; every seen Gaussian
//!    of that mask casts one vote for it. The focus gate keeps an impure cluster (one spread
//!    over several objects' masks in a view) from taking over every mask it dominates: without
//!    it the paper-default clustering of the `cluster` job's test scene, 8 impure clusters,
//!    ended as one. Every seen Gaussian then takes the label with most votes, its own label
//!    counting half a vote more (so ties keep it); Gaussians seen nowhere are left to step 5.
//! 4. Rounds repeat until no label changes or `rounds` is reached.
//! 5. Fill (`fill_neighbours`, 8; 0 = off): a Gaussian seen in no view (under furniture,
//!    inside an object, behind everything) takes the most common label of its
//!    `fill_neighbours` nearest seen Gaussians in XYZ (ties: the lower label). Its features
//!    were trained, if at all, through the gaps of what hides it, so its neighbours' verdict
//!    is the better guess: on the trained rooms of the README's ablation about 3–5 % of the
//!    Gaussians are visible in no view, and filling them adds 0–0.8 points of instance mIoU
//!    to the Control-Follow rows and 0.8–2.5 to the k-means one.
//!
//! A label can only spread to Gaussians that share masks with it, so the stage merges the
//! pieces of one object and moves halos to the object they are seen on, but never splits a
//! cluster and never joins two objects that no mask joins. Cost: one depth render per view
//! plus O(seen pairs · log) per round. The result depends only on the inputs and the config:
//! every count is a sum over a fixed order and every tie breaks by the lower label.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::ClusterError;
use crate::splat::camera::Camera;

/// The consensus stage's settings (`cluster.consensus`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConsensusConfig {
    /// Run the stage where views and masks are at hand (the `cluster` job of a scene with
    /// perception results, `eval clusters`, `cluster --scene`). Without them it is skipped
    /// and the stats say so (`consensus_views` 0).
    pub enabled: bool,
    /// A Gaussian is seen when `|z − d| ≤ depth_tolerance · d` (relative, so scale-free).
    pub depth_tolerance: f32,
    /// A pixel's surface is the splat at which its transmittance first falls below this
    /// (½ = the median depth); pixels where it never does have no surface. In (0, 1).
    pub surface_transmittance: f32,
    /// Mask level (clamped to each view's coarsest), as `instance.mask_level` in training.
    pub mask_level: u32,
    /// A mask votes only when its majority label holds at least this share of its seen
    /// Gaussians (0 = always).
    pub min_share: f32,
    /// … and when at least this share of that label's Gaussians seen in the view lie in the
    /// mask. A cluster spread over several masks of one view holds several objects; letting
    /// it vote would spread it further (0 = always).
    pub focus: f32,
    /// At most this many rounds.
    pub rounds: u32,
    /// Before the rounds, join two clusters when, over the views that see at least
    /// `min_seen` Gaussians of each, their seen Gaussians lie mostly in one and the same mask
    /// in at least this share of those views (and in at least `min_views` of them); `None`
    /// skips this step.
    pub join_share: Option<f32>,
    pub min_seen: usize,
    pub min_views: u32,
    /// Gaussians seen in no view take the most common label of this many nearest seen ones
    /// (0 = they keep theirs).
    pub fill_neighbours: usize,
    /// Views are rendered at 1/N with the smallest N that keeps the longer side at most this.
    pub max_side: u32,
}

impl Default for ConsensusConfig {
    fn default() -> Self {
        ConsensusConfig {
            enabled: true,
            depth_tolerance: 0.03,
            surface_transmittance: 0.6,
            mask_level: 1,
            min_share: 0.0,
            focus: 0.4,
            rounds: 10,
            join_share: Some(0.8),
            min_seen: 10,
            min_views: 3,
            fill_neighbours: 8,
            max_side: 640,
        }
    }
}

impl ConsensusConfig {
    pub fn validate(&self) -> Result<(), ClusterError> {
        let bad = |field: &'static str, message: &str| {
            Err(ClusterError::Config {
                field,
                message: message.into(),
            })
        };
        if !(self.depth_tolerance.is_finite() && self.depth_tolerance > 0.0) {
            return bad("consensus.depth_tolerance", "must be a positive number");
        }
        if !(self.surface_transmittance > 0.0 && self.surface_transmittance < 1.0) {
            return bad("consensus.surface_transmittance", "must lie in (0, 1)");
        }
        if !(0.0..=1.0).contains(&self.min_share) {
            return bad("consensus.min_share", "must lie in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.focus) {
            return bad("consensus.focus", "must lie in [0, 1]");
        }
        if self.join_share.is_some_and(|s| !(s > 0.0 && s <= 1.0)) {
            return bad("consensus.join_share", "must lie in (0, 1]");
        }
        if self.min_seen == 0 {
            return bad("consensus.min_seen", "must be at least 1");
        }
        if self.min_views == 0 {
            return bad("consensus.min_views", "must be at least 1");
        }
        if self.rounds == 0 {
            return bad("consensus.rounds", "must be at least 1");
        }
        if self.max_side == 0 {
            return bad("consensus.max_side", "must be at least 1");
        }
        Ok(())
    }

    /// The downscale that brings a `width × height` image's longer side to `max_side` or less.
    pub fn downscale(&self, width: u32, height: u32) -> u32 {
        width.max(height).div_ceil(self.max_side).max(1)
    }
}

/// One view as the stage reads it: the camera, and per pixel of its image the surface depth
/// (`NaN` = no surface) and the mask id (−1 = no mask).
#[derive(Debug, Clone, PartialEq)]
pub struct ConsensusView {
    pub camera: Camera,
    pub depth: Vec<f32>,
    pub masks: Vec<i32>,
}

/// What the stage did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ConsensusStats {
    pub views: usize,
    /// Gaussians seen in at least one view.
    pub seen: usize,
    /// Mean number of views a seen Gaussian is seen in.
    pub mean_views_per_seen: f64,
    /// Gaussians whose final label differs from their input label.
    pub changed: usize,
    pub rounds: u32,
    /// Cluster pairs joined before the rounds.
    pub joins: usize,
    /// Gaussians seen nowhere that took their seen neighbours' label.
    pub filled: usize,
}

/// The most common value of a sorted sequence and its count (ties: the first, i.e. the lower
/// value); `None` when empty.
fn mode(sorted: impl IntoIterator<Item = u32>) -> Option<(u32, usize)> {
    let mut best: Option<(u32, usize)> = None;
    let mut run = (0, 0);
    for v in sorted {
        run = if run.1 > 0 && run.0 == v {
            (v, run.1 + 1)
        } else {
            (v, 1)
        };
        if best.is_none_or(|b| run.1 > b.1) {
            best = Some(run);
        }
    }
    best
}

/// (Gaussian, mask id) pairs of one view, sorted by mask id then Gaussian.
fn seen_in_view(positions: &[[f32; 3]], view: &ConsensusView, tol: f32) -> Vec<(u32, u32)> {
    let mut out: Vec<(u32, u32)> = positions
        .par_iter()
        .enumerate()
        .filter_map(|(g, &p)| {
            let px = view.camera.surface_pixel(p, &view.depth, tol)?;
            let m = view.masks[px];
            (m >= 0).then_some((m as u32, g as u32))
        })
        .collect();
    out.par_sort_unstable();
    out.iter().map(|&(m, g)| (g, m)).collect()
}

/// The majority label of each mask run in `pairs` (sorted by mask): for every pair, the label
/// its mask votes for, or `u32::MAX` when the mask does not vote.
fn mask_votes(pairs: &[(u32, u32)], labels: &[u32], min_share: f32, focus: f32) -> Vec<u32> {
    let mut out = vec![u32::MAX; pairs.len()];
    // Seen Gaussians per label in this view.
    let mut per_label: Vec<u32> = pairs.iter().map(|&(g, _)| labels[g as usize]).collect();
    per_label.sort_unstable();
    let in_view =
        |l: u32| per_label.partition_point(|&x| x <= l) - per_label.partition_point(|&x| x < l);
    let mut start = 0;
    let mut counts: Vec<u32> = Vec::new();
    for mask in pairs.chunk_by(|a, b| a.1 == b.1) {
        counts.clear();
        counts.extend(mask.iter().map(|&(g, _)| labels[g as usize]));
        counts.sort_unstable();
        let (best, best_n) = mode(counts.iter().copied()).expect("a run is never empty");
        if best_n as f32 >= min_share * mask.len() as f32
            && best_n as f32 >= focus * in_view(best) as f32
        {
            out[start..start + mask.len()].fill(best);
        }
        start += mask.len();
    }
    out
}

/// Step 2 of the module doc's list, before the rounds: clusters that share a mask in most of
/// the views that see both are joined (union–find; each group takes its lowest label).
/// Returns the labels and the number of joins.
fn join_by_masks(
    seen: &[Vec<(u32, u32)>],
    labels: &[u32],
    share: f32,
    min_seen: usize,
    min_views: u32,
) -> (Vec<u32>, usize) {
    use std::collections::BTreeMap;
    // Per view: every well-seen cluster's dominant mask; then per pair (co-seen, same mask).
    let per_view: Vec<Vec<(u32, u32)>> = seen
        .par_iter()
        .map(|pairs| {
            let mut lm: Vec<(u32, u32)> = pairs
                .iter()
                .map(|&(g, m)| (labels[g as usize], m))
                .collect();
            lm.sort_unstable();
            lm.chunk_by(|a, b| a.0 == b.0)
                .filter(|run| run.len() >= min_seen)
                .map(|run| {
                    let (mask, _) = mode(run.iter().map(|p| p.1)).expect("a run is never empty");
                    (run[0].0, mask)
                })
                .collect::<Vec<_>>()
        })
        .collect();
    // Candidate pairs: those sharing a dominant mask in some view (few), with that count;
    // then, per candidate, the views that see both (each view's list is sorted by label).
    let mut pairs: BTreeMap<(u32, u32), (u32, u32)> = BTreeMap::new();
    for dominant in &per_view {
        let mut by_mask: Vec<(u32, u32)> = dominant.iter().map(|&(l, m)| (m, l)).collect();
        by_mask.sort_unstable();
        for group in by_mask.chunk_by(|a, b| a.0 == b.0) {
            for (a, &(_, la)) in group.iter().enumerate() {
                for &(_, lb) in &group[a + 1..] {
                    pairs.entry((la, lb)).or_default().1 += 1;
                }
            }
        }
    }
    let has = |d: &[(u32, u32)], l: u32| d.binary_search_by_key(&l, |p| p.0).is_ok();
    for (&(a, b), e) in pairs.iter_mut() {
        e.0 = per_view.iter().filter(|d| has(d, a) && has(d, b)).count() as u32;
    }
    let k = labels.iter().map(|&l| l as usize + 1).max().unwrap_or(0);
    let mut parent: Vec<u32> = (0..k as u32).collect();
    fn root(parent: &mut [u32], mut x: u32) -> u32 {
        while parent[x as usize] != x {
            parent[x as usize] = parent[parent[x as usize] as usize];
            x = parent[x as usize];
        }
        x
    }
    let mut joins = 0;
    for (&(a, b), &(co, same)) in &pairs {
        if co >= min_views && same as f32 >= share * co as f32 {
            let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
            if ra != rb {
                parent[ra.max(rb) as usize] = ra.min(rb);
                joins += 1;
            }
        }
    }
    let out = labels.iter().map(|&l| root(&mut parent, l)).collect();
    (out, joins)
}

/// Step 5: the most common label among the `k` nearest `seen` Gaussians of each `unseen` one
/// (ties: the lower label).
fn fill_unseen(
    positions: &[[f32; 3]],
    labels: &[u32],
    seen: &[usize],
    unseen: &[usize],
    k: usize,
) -> Vec<u32> {
    use kiddo::{ImmutableKdTree, SquaredEuclidean};
    let pts: Vec<[f32; 3]> = seen.iter().map(|&g| positions[g]).collect();
    let tree: ImmutableKdTree<f32, 3> =
        ImmutableKdTree::new_from_slice(&pts).expect("a k-d tree over the seen Gaussians");
    let kq = std::num::NonZero::new(k.min(seen.len())).expect("k ≥ 1 and a seen Gaussian");
    unseen
        .par_iter()
        .map(|&g| {
            let mut near: Vec<u32> = tree
                .query(&positions[g])
                .nearest_n::<SquaredEuclidean<f32>>(kq)
                .execute()
                .into_iter()
                .map(|r| labels[seen[r.item as usize]])
                .collect();
            near.sort_unstable();
            mode(near).map_or(labels[g], |(l, _)| l)
        })
        .collect()
}

/// Relabels `labels` (one per position) by mask consensus over `views`. Returns the new labels
/// (the same label values, some Gaussians moved to another) and what was done.
pub fn relabel(
    positions: &[[f32; 3]],
    labels: &[u32],
    views: &[ConsensusView],
    cfg: &ConsensusConfig,
) -> Result<(Vec<u32>, ConsensusStats), ClusterError> {
    cfg.validate()?;
    if labels.len() != positions.len() {
        return Err(ClusterError::Config {
            field: "consensus",
            message: format!("{} labels for {} Gaussians", labels.len(), positions.len()),
        });
    }
    for (i, v) in views.iter().enumerate() {
        let hw = v.camera.width as usize * v.camera.height as usize;
        if v.depth.len() != hw || v.masks.len() != hw {
            return Err(ClusterError::Config {
                field: "consensus",
                message: format!(
                    "view {i}: {} depths and {} mask ids for a {}×{} camera",
                    v.depth.len(),
                    v.masks.len(),
                    v.camera.width,
                    v.camera.height
                ),
            });
        }
    }
    let seen: Vec<Vec<(u32, u32)>> = views
        .iter()
        .map(|v| seen_in_view(positions, v, cfg.depth_tolerance))
        .collect();
    let mut n_views = vec![0u32; positions.len()];
    for s in &seen {
        for &(g, _) in s {
            n_views[g as usize] += 1;
        }
    }
    let n_seen = n_views.iter().filter(|&&n| n > 0).count();
    let mut stats = ConsensusStats {
        views: views.len(),
        seen: n_seen,
        mean_views_per_seen: if n_seen == 0 {
            0.0
        } else {
            n_views.iter().map(|&n| n as f64).sum::<f64>() / n_seen as f64
        },
        ..Default::default()
    };
    let mut cur = labels.to_vec();
    if let Some(share) = cfg.join_share {
        let (joined, n) = join_by_masks(&seen, &cur, share, cfg.min_seen, cfg.min_views);
        cur = joined;
        stats.joins = n;
    }
    for _ in 0..cfg.rounds {
        stats.rounds += 1;
        // (Gaussian, voted label) over every view, then counted per Gaussian.
        let mut votes: Vec<(u32, u32)> = seen
            .par_iter()
            .flat_map_iter(|pairs| {
                let v = mask_votes(pairs, &cur, cfg.min_share, cfg.focus);
                pairs
                    .iter()
                    .zip(v)
                    .filter(|&(_, l)| l != u32::MAX)
                    .map(|(&(g, _), l)| (g, l))
                    .collect::<Vec<_>>()
            })
            .collect();
        votes.par_sort_unstable();
        let mut next = cur.clone();
        for of_g in votes.chunk_by(|a, b| a.0 == b.0) {
            let g = of_g[0].0 as usize;
            let own = cur[g];
            // Doubled counts, so the own label's half vote stays an integer.
            let (mut best, mut best_n) = (own, 1usize);
            for run in of_g.chunk_by(|a, b| a.1 == b.1) {
                let l = run[0].1;
                let n = 2 * run.len() + usize::from(l == own);
                // Labels come in increasing order, so among equal counts the lower one stays;
                // the own label's count is odd and every other's even, so it never ties.
                if n > best_n {
                    (best, best_n) = (l, n);
                }
            }
            next[g] = best;
        }
        let changed = next.iter().zip(&cur).filter(|(a, b)| a != b).count();
        cur = next;
        if changed == 0 {
            break;
        }
    }
    if cfg.fill_neighbours > 0 && n_seen > 0 && n_seen < positions.len() {
        let unseen: Vec<usize> = (0..positions.len()).filter(|&g| n_views[g] == 0).collect();
        let seen_idx: Vec<usize> = (0..positions.len()).filter(|&g| n_views[g] > 0).collect();
        let filled = fill_unseen(positions, &cur, &seen_idx, &unseen, cfg.fill_neighbours);
        for (&g, l) in unseen.iter().zip(filled) {
            stats.filled += usize::from(cur[g] != l);
            cur[g] = l;
        }
    }
    stats.changed = cur.iter().zip(labels).filter(|(a, b)| a != b).count();
    Ok((cur, stats))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use glam::{DMat3, DVec3};

    /// A camera at the origin looking down +z, `w × h` pixels, focal `w`.
    fn camera(w: u32, h: u32, translation: DVec3) -> Camera {
        Camera {
            width: w,
            height: h,
            fx: w as f64,
            fy: w as f64,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
            rotation: DMat3::IDENTITY,
            translation,
        }
    }

    /// A view from `camera(w, h, shift)` onto a flat surface at z = 2 with these mask ids.
    pub(crate) fn flat_view(w: u32, h: u32, shift: DVec3, masks: Vec<i32>) -> ConsensusView {
        ConsensusView {
            camera: camera(w, h, shift),
            depth: vec![2.0; (w * h) as usize],
            masks,
        }
    }

    /// Pixel of a world point for `camera(w, h, 0)`.
    fn pixel(w: u32, h: u32, p: [f32; 3]) -> usize {
        let u = w as f32 * p[0] / p[2] + w as f32 / 2.0;
        let v = w as f32 * p[1] / p[2] + h as f32 / 2.0;
        v as usize * w as usize + u as usize
    }

    #[test]
    fn a_split_object_seen_in_one_mask_joins_its_majority() {
        // Ten Gaussians on a plane at z = 2, labels 0 (six) and 1 (four), all in mask 3.
        let (w, h) = (40, 20);
        let positions: Vec<[f32; 3]> = (0..10)
            .map(|i| [-0.4 + 0.08 * i as f32, 0.0, 2.0])
            .collect();
        let labels = vec![0, 0, 0, 0, 0, 0, 1, 1, 1, 1];
        let view = flat_view(w, h, DVec3::ZERO, vec![3; (w * h) as usize]);
        let (out, st) = relabel(&positions, &labels, &[view], &ConsensusConfig::default()).unwrap();
        assert_eq!(out, vec![0; 10]);
        assert_eq!((st.views, st.seen, st.changed), (1, 10, 4));
        assert!((st.mean_views_per_seen - 1.0).abs() < 1e-12);
    }

    #[test]
    fn hidden_gaussians_do_not_vote_and_are_filled_from_seen_neighbours() {
        // Gaussians 0..4 on the surface at z = 2 (label 0), Gaussian 5 behind it at z = 3
        // with label 1, projecting into the same mask.
        let (w, h) = (40, 20);
        let mut positions: Vec<[f32; 3]> =
            (0..5).map(|i| [-0.2 + 0.1 * i as f32, 0.0, 2.0]).collect();
        positions.push([0.0, 0.0, 3.0]);
        let labels = vec![0, 0, 0, 0, 0, 1];
        let view = flat_view(w, h, DVec3::ZERO, vec![0; (w * h) as usize]);
        let keep = ConsensusConfig {
            fill_neighbours: 0,
            ..Default::default()
        };
        let (out, st) = relabel(&positions, &labels, std::slice::from_ref(&view), &keep).unwrap();
        assert_eq!(out, labels);
        assert_eq!((st.seen, st.changed), (5, 0));
        // With the fill, the hidden Gaussian takes the label of its seen neighbours.
        let (out, st) = relabel(&positions, &labels, &[view], &ConsensusConfig::default()).unwrap();
        assert_eq!(out, vec![0; 6]);
        assert_eq!((st.filled, st.changed), (1, 1));
    }

    #[test]
    fn a_halo_follows_the_object_it_is_seen_on() {
        // Two masks: left half mask 0 (object A, label 0), right half mask 1 (object B,
        // label 1). Gaussian 6 sits on B's surface but carries A's label (a halo); it is seen
        // in B's mask in two views, so it moves to label 1. Points outside every mask and
        // points behind the surface change nothing.
        let (w, h) = (40, 20);
        let mut positions = Vec::new();
        let mut labels = Vec::new();
        for i in 0..3 {
            positions.push([-0.3 + 0.05 * i as f32, 0.0, 2.0]);
            labels.push(0);
            positions.push([0.2 + 0.05 * i as f32, 0.0, 2.0]);
            labels.push(1);
        }
        positions.push([0.35, 0.02, 2.0]);
        labels.push(0);
        let masks: Vec<i32> = (0..w * h).map(|p| ((p % w) >= w / 2) as i32).collect();
        // A sideways shift small enough to keep every point in its half.
        let view = |dx: f64| flat_view(w, h, DVec3::new(dx, 0.0, 0.0), masks.clone());
        let views = [view(0.0), view(0.01)];
        let (out, st) = relabel(&positions, &labels, &views, &ConsensusConfig::default()).unwrap();
        let mut want = labels.clone();
        want[6] = 1;
        assert_eq!(out, want);
        assert_eq!(st.changed, 1);
        assert!((st.mean_views_per_seen - 2.0).abs() < 1e-12);
        assert!(pixel(w, h, positions[6]) % w as usize >= w as usize / 2);
    }

    #[test]
    fn labels_spread_only_through_shared_masks_over_rounds() {
        // A chain a–b–c seen in two views. First, view 1's mask holds {a0, a1, a2, b0}
        // (labels 0,0,0,1) and view 2's {b0, c0, c1} (1,2,2). Round 1: b0 gets one vote for 0
        // and one for 2 and none for its own 1: the tie goes to the lower label, 0. Round 2:
        // b0 has a vote for 0 plus its own half, so nothing changes. b1, seen nowhere, keeps 1.
        // Second, view 2's mask holds {b0, b1, c0} (1,1,2): c0 moves to 1, b0 keeps 1 (a vote
        // for 0 against a vote for 1 plus its own half), c1, seen nowhere, keeps 2.
        let (w, h) = (60, 10);
        // A third of a pixel off the pixel edges, so f32 and f64 projections agree.
        let positions: Vec<[f32; 3]> = (0..7).map(|i| [-0.59 + 0.2 * i as f32, 0.0, 2.0]).collect();
        let px: Vec<usize> = positions.iter().map(|&p| pixel(w, h, p)).collect();
        let mk = |members: &[usize], id: i32| {
            let mut m = vec![-1; (w * h) as usize];
            for &g in members {
                m[px[g]] = id;
            }
            flat_view(w, h, DVec3::ZERO, m)
        };
        // Gaussians: 0,1,2 = a (label 0), 3 = b0, 4 = b1 (label 1), 5, 6 = c (label 2).
        let labels = vec![0, 0, 0, 1, 1, 2, 2];
        // Without the fill, so the unseen keep their labels.
        let cfg = ConsensusConfig {
            fill_neighbours: 0,
            ..Default::default()
        };
        let views = [mk(&[0, 1, 2, 3], 0), mk(&[3, 5, 6], 1)];
        let (out, st) = relabel(&positions, &labels, &views, &cfg).unwrap();
        assert_eq!(out, vec![0, 0, 0, 0, 1, 2, 2]);
        assert_eq!((st.rounds, st.changed, st.seen), (2, 1, 6));
        let views = [mk(&[0, 1, 2, 3], 0), mk(&[3, 4, 5], 1)];
        let (out, _) = relabel(&positions, &labels, &views, &cfg).unwrap();
        assert_eq!(out, vec![0, 0, 0, 1, 1, 1, 2]);
        // min_share 0.9: no mask has a 90 % majority, nothing votes, nothing moves.
        let strict = ConsensusConfig {
            min_share: 0.9,
            ..cfg.clone()
        };
        let (out, st) = relabel(&positions, &labels, &views, &strict).unwrap();
        assert_eq!((out, st.changed), (labels.clone(), 0));
    }

    #[test]
    fn clusters_sharing_a_mask_in_most_views_are_joined_and_others_not() {
        // Labels 0 and 1: two pieces of one object, in one mask in all 3 views. Label 2: another
        // object, in its own mask in every view. Label 3: seen in 3 views, in the 0/1 mask in
        // only 2 of them (share 2/3 < 0.8). Every cluster has 10 Gaussians seen per view.
        let (w, h) = (100, 10);
        let positions: Vec<[f32; 3]> = (0..40)
            .map(|i| [-0.894 + 0.045 * i as f32, 0.0, 2.0])
            .collect();
        let labels: Vec<u32> = (0..40).map(|i| i / 10).collect();
        let px: Vec<usize> = positions.iter().map(|&p| pixel(w, h, p)).collect();
        let view = |three_in_a: bool| {
            let mut m = vec![-1; (w * h) as usize];
            for (g, &l) in labels.iter().enumerate() {
                m[px[g]] = match l {
                    0 | 1 => 0,
                    2 => 1,
                    _ if three_in_a => 0,
                    _ => 2,
                };
            }
            flat_view(w, h, DVec3::ZERO, m)
        };
        let views = [view(true), view(true), view(false)];
        let only_joins = ConsensusConfig {
            rounds: 1,
            ..Default::default()
        };
        let (seen, _) = (0..views.len()).fold((Vec::new(), ()), |(mut v, _), i| {
            v.push(seen_in_view(&positions, &views[i], 0.03));
            (v, ())
        });
        let (joined, n) = join_by_masks(&seen, &labels, 0.8, 10, 3);
        assert_eq!(n, 1);
        assert!(joined[..20].iter().all(|&l| l == 0), "{joined:?}");
        assert!(joined[20..30].iter().all(|&l| l == 2));
        assert!(joined[30..].iter().all(|&l| l == 3));
        // At share 0.6 cluster 3 joins too; at min_views 4 nothing does.
        assert_eq!(join_by_masks(&seen, &labels, 0.6, 10, 3).1, 2);
        assert_eq!(join_by_masks(&seen, &labels, 0.8, 10, 4).1, 0);
        // With fewer than min_seen Gaussians seen per cluster nothing counts.
        assert_eq!(join_by_masks(&seen, &labels, 0.8, 11, 3).1, 0);
        let (_, st) = relabel(&positions, &labels, &views, &only_joins).unwrap();
        assert_eq!(st.joins, 1);
    }

    #[test]
    fn a_cluster_spread_over_several_masks_does_not_take_them_over() {
        // Label 0 holds 6 Gaussians in mask 0 and 6 in mask 1 (two objects); label 1 holds 4
        // in mask 0, label 2 holds 4 in mask 1. Label 0 is the majority of both masks, but only
        // half of its seen Gaussians lie in either: at focus 0.6 neither mask votes and nothing
        // moves; at focus 0 it swallows labels 1 and 2.
        let (w, h) = (100, 10);
        let positions: Vec<[f32; 3]> = (0..20)
            .map(|i| [-0.894 + 0.09 * i as f32, 0.0, 2.0])
            .collect();
        let labels: Vec<u32> = (0..20)
            .map(|i| match i {
                0..6 | 10..16 => 0,
                6..10 => 1,
                _ => 2,
            })
            .collect();
        let masks: Vec<i32> = (0..w * h).map(|p| ((p % w) >= w / 2) as i32).collect();
        let view = flat_view(w, h, DVec3::ZERO, masks);
        let cfg = |focus: f32| ConsensusConfig {
            focus,
            join_share: None,
            ..Default::default()
        };
        let views = std::slice::from_ref(&view);
        let (out, _) = relabel(&positions, &labels, views, &cfg(0.0)).unwrap();
        assert_eq!(out, vec![0; 20]);
        let (out, st) = relabel(&positions, &labels, views, &cfg(0.6)).unwrap();
        assert_eq!(
            out, labels,
            "nothing votes for 0; the pure masks' majority is 0"
        );
        assert_eq!(st.changed, 0);
    }

    #[test]
    fn surface_depth_keeps_positive_depths_and_marks_the_rest_missing() {
        let d = crate::splat::render::surface_depth(&[2.0, 0.0, 0.5]);
        assert_eq!((d[0], d[2]), (2.0, 0.5));
        assert!(d[1].is_nan());
    }

    #[test]
    fn bad_config_and_lengths_are_refused() {
        let cfg = ConsensusConfig {
            depth_tolerance: 0.0,
            ..Default::default()
        };
        let e = relabel(&[[0.0; 3]], &[0], &[], &cfg).unwrap_err();
        assert!(e.to_string().contains("consensus.depth_tolerance"), "{e}");
        let e = relabel(&[[0.0; 3]], &[0, 1], &[], &ConsensusConfig::default()).unwrap_err();
        assert!(e.to_string().contains("2 labels for 1 Gaussians"), "{e}");
        let short = ConsensusView {
            camera: camera(4, 2, DVec3::ZERO),
            depth: vec![1.0; 8],
            masks: vec![0; 7],
        };
        let e = relabel(&[[0.0; 3]], &[0], &[short], &ConsensusConfig::default()).unwrap_err();
        assert!(
            e.to_string().contains("view 0: 8 depths and 7 mask ids"),
            "{e}"
        );
        for (cfg, key) in [
            (
                ConsensusConfig {
                    rounds: 0,
                    ..Default::default()
                },
                "consensus.rounds",
            ),
            (
                ConsensusConfig {
                    min_share: 1.5,
                    ..Default::default()
                },
                "consensus.min_share",
            ),
            (
                ConsensusConfig {
                    max_side: 0,
                    ..Default::default()
                },
                "consensus.max_side",
            ),
        ] {
            assert!(cfg.validate().unwrap_err().to_string().contains(key));
        }
        assert_eq!(ConsensusConfig::default().downscale(1920, 1080), 3);
        assert_eq!(ConsensusConfig::default().downscale(320, 240), 1);
    }
}
