//! The control stage: stable points → `m` control points → BIRCH → initial clusters.
//!
//! Stable points (paper eq. 2) are the Gaussians whose mean instance-feature gradient norm is
//! below ε: an absolute ε when `stable.epsilon` is set, otherwise ε is the `stable.quantile`
//! of the norms (scale-free; `≤` so that quantile 1 keeps everything). Without gradient norms
//! every Gaussian is stable. Should an absolute ε leave nothing, the `m` calmest Gaussians
//! are used instead, so the stage always has points to work with.
//!
//! Control points: [`super::fpfh::select_edge_points`] (the most edge-like points after a
//! voxel grid) or farthest point sampling on the voxel grid of the stable points. FPS runs
//! on the voxel representatives rather than on every stable Gaussian because it costs
//! O(n·m): on a 1M cloud with m = 5000 that would be 5·10⁹ distance updates, while the grid
//! (at most `fpfh.max_points` cells) changes the picks only at the voxel scale.
//!
//! BIRCH then runs on the control points' G-space rows in sampling order.

use std::time::Instant;

use super::birch::{BirchResult, birch};
use super::{
    ClusterConfig, ClusterInput, ClusterStats, FpfhCandidates, GSpace, GlobalStep, Sampling,
    StableConfig, fpfh, fps, mean_std,
};

/// What the control stage hands to the follow stage.
#[derive(Debug, Clone)]
pub struct ControlResult {
    /// Gaussian indices of the control points, in the order BIRCH saw them.
    pub control: Vec<usize>,
    pub birch: BirchResult,
    /// The BIRCH threshold T in G-space.
    pub threshold: f32,
    /// Subcluster centroids, row-major in G-space.
    pub centres: Vec<f32>,
    /// Control points per subcluster.
    pub counts: Vec<usize>,
}

/// Indices of the stable Gaussians.
pub fn stable_indices(grad: Option<&[f32]>, cfg: &StableConfig, n: usize, m: usize) -> Vec<usize> {
    let Some(g) = grad else {
        return (0..n).collect();
    };
    let stable: Vec<usize> = match cfg.epsilon {
        Some(eps) => (0..n).filter(|&i| g[i] < eps).collect(),
        None => {
            let eps = quantile(g, cfg.quantile);
            (0..n).filter(|&i| g[i] <= eps).collect()
        }
    };
    if !stable.is_empty() {
        return stable;
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| g[a].total_cmp(&g[b]).then(a.cmp(&b)));
    order.truncate(m.max(1));
    order.sort_unstable();
    order
}

/// The `q` quantile (nearest rank) of `v`.
pub fn quantile(v: &[f32], q: f32) -> f32 {
    let mut c = v.to_vec();
    let k = ((q as f64 * c.len() as f64 - 1e-6).ceil() as usize).clamp(1, c.len()) - 1;
    let (_, x, _) = c.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *x
}

/// Control points and what drawing them cost.
#[derive(Debug, Clone, Default)]
pub struct ControlPoints {
    pub indices: Vec<usize>,
    /// Points on the voxel grid the sampling ran on.
    pub n_voxels: usize,
    /// Seconds of the voxel grid (the automatic voxel search included).
    pub seconds_voxel: f64,
    /// FPFH's steps (zero for FPS).
    pub edge_times: fpfh::EdgeTimes,
}

/// Control points by the configured sampling.
pub fn control_points(
    input: &ClusterInput<'_>,
    stable: &[usize],
    cfg: &ClusterConfig,
) -> ControlPoints {
    let m = cfg.control_points;
    match cfg.sampling {
        Sampling::Fpfh => {
            let all: Vec<usize>;
            let cands = match cfg.fpfh.candidates {
                FpfhCandidates::Stable => stable,
                FpfhCandidates::All => {
                    all = (0..input.len()).collect();
                    &all
                }
            };
            let sel = fpfh::select_edge_points(input.positions, cands, m, &cfg.fpfh);
            ControlPoints {
                indices: sel.indices,
                n_voxels: sel.n_voxels,
                seconds_voxel: sel.seconds_voxel,
                edge_times: sel.times,
            }
        }
        Sampling::Fps => {
            let t = Instant::now();
            let (_, reps) =
                fpfh::voxel_grid(input.positions, stable, cfg.fpfh.voxel, cfg.fpfh.max_points);
            let seconds_voxel = t.elapsed().as_secs_f64();
            let pts: Vec<[f32; 3]> = reps.iter().map(|&i| input.positions[i]).collect();
            let start = (cfg.seed % pts.len().max(1) as u64) as usize;
            let indices = fps::farthest_point_sampling(&pts, m, start)
                .into_iter()
                .map(|k| reps[k])
                .collect();
            ControlPoints {
                indices,
                n_voxels: reps.len(),
                seconds_voxel,
                edge_times: Default::default(),
            }
        }
    }
}

/// Runs the control stage and records its counts and times in `stats`.
pub fn control_stage(
    input: &ClusterInput<'_>,
    g: &GSpace,
    cfg: &ClusterConfig,
    stats: &mut ClusterStats,
) -> ControlResult {
    let t = Instant::now();
    let stable = stable_indices(
        input.grad_norm,
        &cfg.stable,
        input.len(),
        cfg.control_points,
    );
    stats.n_stable = stable.len();
    stats.seconds_stable = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let cp = control_points(input, &stable, cfg);
    let control = cp.indices;
    stats.n_control = control.len();
    stats.n_voxels = cp.n_voxels;
    stats.seconds_voxel = cp.seconds_voxel;
    stats.seconds_neighbours = cp.edge_times.neighbours;
    stats.seconds_normals = cp.edge_times.normals;
    stats.seconds_fpfh = cp.edge_times.fpfh;
    stats.seconds_sample = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let dim = g.dim;
    let fd = dim - 3;
    let rows: Vec<f32> = control
        .iter()
        .flat_map(|&i| g.row(i).iter().copied())
        .collect();
    let threshold = cfg.birch.threshold.unwrap_or_else(|| {
        let sf = mean_std(&rows, dim, 0..fd, None);
        let sx = mean_std(&rows, dim, fd..dim, None);
        let t = cfg.birch.threshold_scale as f64 * (sf + sx) / 2.0;
        if t > 0.0 { t as f32 } else { 1e-6 }
    });
    let b = cfg.birch.branching_factor;
    let run = |t: f32| {
        let global = match cfg.birch.global {
            GlobalStep::None => None,
            GlobalStep::SingleLink => Some(cfg.birch.global_scale * t),
        };
        birch(
            &rows,
            dim,
            t as f64,
            b,
            cfg.birch.leaf_capacity.unwrap_or(b),
            global,
        )
    };
    let mut threshold = threshold;
    let mut result = run(threshold);
    let mut runs = 1;
    // Too many subclusters: a coarser T until BIRCH leaves at most the bound (each run is a
    // pass over the control points only). 40 runs raise T up to 1.25^39 ≈ 6,000-fold, which
    // leaves a single subcluster on any input BIRCH's first T came from.
    if let Some(cap) = cfg.birch.max_subclusters {
        while result.subclusters.len() > cap && runs < 40 {
            threshold *= 1.25;
            result = run(threshold);
            runs += 1;
        }
    }
    let centres: Vec<f32> = result
        .subclusters
        .iter()
        .flat_map(|s| s.cf.centroid().into_iter().map(|v| v as f32))
        .collect();
    let counts = result.subclusters.iter().map(|s| s.cf.n).collect();
    stats.n_subclusters = result.subclusters.len();
    stats.n_initial_clusters = result.n_clusters;
    stats.birch_threshold = threshold;
    stats.n_birch_runs = runs;
    stats.seconds_birch = t.elapsed().as_secs_f64();
    stats.seconds_birch_global = result.seconds_global;
    ControlResult {
        control,
        birch: result,
        threshold,
        centres,
        counts,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stable_points_by_epsilon_and_by_quantile() {
        let g = [0.1f32, 0.5, 0.2, 0.9, 0.3];
        let abs = StableConfig {
            epsilon: Some(0.25),
            quantile: 0.5,
        };
        assert_eq!(stable_indices(Some(&g), &abs, 5, 10), vec![0, 2]);
        let q = StableConfig {
            epsilon: None,
            quantile: 0.6,
        };
        assert_eq!(stable_indices(Some(&g), &q, 5, 10), vec![0, 2, 4]);
        let all = StableConfig {
            epsilon: None,
            quantile: 1.0,
        };
        assert_eq!(stable_indices(Some(&g), &all, 5, 10).len(), 5);
        assert_eq!(stable_indices(None, &q, 5, 10).len(), 5);
        // Nothing below ε: fall back to the calmest m.
        let none = StableConfig {
            epsilon: Some(0.01),
            quantile: 0.5,
        };
        assert_eq!(stable_indices(Some(&g), &none, 5, 2), vec![0, 2]);
    }
}
