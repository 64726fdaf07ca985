//! The clustering ablation in the shape of the paper's Table 4: on a synthetic scene with exact
//! ground truth, train 3D Gaussians with instance features from the oracle's masks, cluster
//! them with the k-means baseline, Control-Follow + FPFH and Control-Follow + FPS, and score
//! each against the GT objects (instance mIoU over Gaussians).
//!
//! Scoring: every Gaussian takes the instance id of the nearest GT surface point
//! (`gt_points.ply`) when that point is within `label_radius`; farther Gaussians (floaters)
//! are left out of every count. mIoU is [`crate::eval::metrics::instance_quality`]'s
//! (Hungarian one-to-one matching, unmatched GT objects score 0); Acc@0.5 is the share of GT
//! objects whose matched cluster has IoU ≥ 0.5.

use std::path::{Path, PathBuf};
use std::time::Instant;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use crate::cluster::cloud::cluster_cloud;
use crate::cluster::consensus::{ConsensusConfig, ConsensusView};
use crate::cluster::{ClusterConfig, Method, Sampling};
use crate::scene::GaussianCloud;

/// GT instance id of Gaussians too far from every GT surface point.
pub const UNLABELLED: u32 = u32::MAX;

/// The Gaussians the RGB phase of the ablation starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RgbInit {
    /// The surface splats (`surface_splats`), one per sparse point.
    Splats,
    /// 3DGS's initialisation of the sparse points (`reconstruct`'s).
    Points,
}

impl std::str::FromStr for RgbInit {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "splats" => Ok(RgbInit::Splats),
            "points" => Ok(RgbInit::Points),
            other => Err(format!("`{other}`: expected `splats` or `points`")),
        }
    }
}

/// How the ablation trains the Gaussians it clusters: an RGB phase, then the instance-feature
/// phase with the geometry frozen. `Default` is the measured recipe (see `docs/clustering.md`).
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureRecipe {
    /// RGB iterations before the feature phase.
    pub rgb_iterations: u32,
    /// What the RGB phase starts from.
    pub rgb_init: RgbInit,
    /// Last densification iteration of the RGB phase (`None`: none from `splats`, the whole
    /// phase from `points`).
    pub densify_until: Option<u32>,
    /// Surface splat scale as a multiple of the RMS distance to the 3 nearest points.
    pub splat_scale: f32,
    /// Surface splat opacity, in (0, 1).
    pub splat_opacity: f32,
    /// Surface splat extent along the normal as a fraction of its in-surface extent, in (0, 1].
    pub splat_flatness: f32,
    /// Instance-feature iterations; the Control statistic is collected over their second half.
    pub feature_iterations: u32,
    /// Instance-feature channels (at most `splat::layout::MAX_FEATURES`).
    pub feature_dim: usize,
    /// Image scale 1/N for training.
    pub downscale: u32,
    /// Adam learning rate of the instance features.
    pub feature_lr: f32,
    /// A partial `InstanceConfig` laid over the feature phase's.
    pub instance: Option<serde_json::Value>,
    pub seed: u64,
}

impl Default for FeatureRecipe {
    fn default() -> Self {
        FeatureRecipe {
            rgb_iterations: 300,
            rgb_init: RgbInit::Splats,
            densify_until: None,
            splat_scale: 0.5,
            splat_opacity: 0.88,
            splat_flatness: 1.0,
            feature_iterations: 600,
            feature_dim: crate::splat::features::DEFAULT_FEATURE_DIM,
            downscale: 2,
            feature_lr: 0.01,
            instance: None,
            seed: 0,
        }
    }
}

impl FeatureRecipe {
    /// Refuses values no run can use: `Err((field, message))`.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if !(self.splat_scale > 0.0 && self.splat_scale.is_finite()) {
            return Err(("splat_scale", format!("{} must be > 0", self.splat_scale)));
        }
        if !(self.splat_opacity > 0.0 && self.splat_opacity < 1.0) {
            return Err((
                "splat_opacity",
                format!("{} must be in (0, 1)", self.splat_opacity),
            ));
        }
        if !(self.splat_flatness > 0.0 && self.splat_flatness <= 1.0) {
            return Err((
                "splat_flatness",
                format!("{} must be in (0, 1]", self.splat_flatness),
            ));
        }
        if !(1..=crate::splat::layout::MAX_FEATURES).contains(&self.feature_dim) {
            return Err((
                "feature_dim",
                format!(
                    "{} must be in 1..={}",
                    self.feature_dim,
                    crate::splat::layout::MAX_FEATURES
                ),
            ));
        }
        if self.feature_iterations < 2 {
            return Err(("feature_iterations", "must be at least 2".into()));
        }
        Ok(())
    }
}

/// Everything one ablation run reads.
#[derive(Debug, Clone)]
pub struct AblationOptions {
    /// A folder written by `gaussiangraph synth`.
    pub gt: PathBuf,
    /// Reuse these Gaussians (and the statistic beside them) instead of training.
    pub gaussians: Option<PathBuf>,
    /// Start the feature phase from these Gaussians' geometry and colour.
    pub init: Option<PathBuf>,
    /// Where to write the trained Gaussians (`features.ply` + `features.grad_norm.npy`).
    pub out: Option<PathBuf>,
    pub recipe: FeatureRecipe,
    /// Oracle noise (`None`: exact masks).
    pub noise: Option<crate::eval::oracle::OracleNoise>,
    /// A Gaussian farther than this (metres) from every GT surface point is not scored.
    pub label_radius: f32,
    /// A partial `ClusterConfig` laid over every row's config.
    pub cluster_config: Option<serde_json::Value>,
    /// Adapter index for training and the consensus renders.
    pub adapter: Option<usize>,
}

/// One row of the table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct AblationRow {
    pub method: String,
    pub miou: f64,
    pub acc50: f64,
    pub purity: f64,
    pub n_clusters: usize,
    pub n_gt: usize,
    pub seconds: f64,
    pub n_gaussians: usize,
    pub n_scored: usize,
}

/// The merge stage of the "+ merge" rows: on, at separation 3 (best of 2, 2.5, 3 and 4 on
/// the trained `room` features; 4 chains the room into 6 clusters).
pub fn ablation_merge() -> crate::cluster::MergeConfig {
    crate::cluster::MergeConfig {
        enabled: true,
        separation: 3.0,
        ..Default::default()
    }
}

/// The compared configurations: (row name, config), each with `overlay` (a partial
/// `ClusterConfig`, JSON) laid over it.
pub fn methods(
    seed: u64,
    overlay: Option<&serde_json::Value>,
) -> Result<Vec<(&'static str, ClusterConfig)>, String> {
    let off = ConsensusConfig {
        enabled: false,
        ..ConsensusConfig::default()
    };
    let on = ConsensusConfig::default();
    let base = ClusterConfig {
        seed,
        consensus: off.clone(),
        ..ClusterConfig::paper()
    };
    let kmeans = ClusterConfig {
        method: Method::Kmeans,
        ..base.clone()
    };
    let public = |sampling: Sampling, merge: bool, consensus: &ConsensusConfig| ClusterConfig {
        seed,
        sampling,
        merge: if merge {
            ablation_merge()
        } else {
            ClusterConfig::public_code().merge
        },
        consensus: consensus.clone(),
        ..ClusterConfig::public_code()
    };
    let defaults = |consensus: &ConsensusConfig| ClusterConfig {
        seed,
        consensus: consensus.clone(),
        ..ClusterConfig::default()
    };
    let rows = vec![
        ("k-means codebook (OpenGaussian)", kmeans.clone()),
        (
            "Control-Follow + FPFH, paper",
            ClusterConfig {
                sampling: Sampling::Fpfh,
                ..base.clone()
            },
        ),
        (
            "Control-Follow + FPS, paper",
            ClusterConfig {
                sampling: Sampling::Fps,
                ..base.clone()
            },
        ),
        (
            "Control-Follow + FPFH, public-code settings",
            public(Sampling::Fpfh, false, &off),
        ),
        (
            "Control-Follow + FPS, public-code settings",
            public(Sampling::Fps, false, &off),
        ),
        (
            "Control-Follow + FPFH, public-code settings + merge",
            public(Sampling::Fpfh, true, &off),
        ),
        (
            "Control-Follow + FPS, public-code settings + merge",
            public(Sampling::Fps, true, &off),
        ),
        ("Control-Follow, defaults without consensus", defaults(&off)),
        (
            "k-means codebook + consensus",
            ClusterConfig {
                consensus: on.clone(),
                ..kmeans
            },
        ),
        (
            "Control-Follow + FPFH, public-code settings + consensus",
            public(Sampling::Fpfh, false, &on),
        ),
        (
            "Control-Follow + FPS, public-code settings + consensus",
            public(Sampling::Fps, false, &on),
        ),
        (
            "Control-Follow, defaults",
            defaults(&ClusterConfig::default().consensus),
        ),
    ];
    rows.into_iter()
        .map(|(name, cfg)| match overlay {
            Some(v) => crate::cluster::cloud::merge_config(&cfg, v).map(|c| (name, c)),
            None => Ok((name, cfg)),
        })
        .collect()
}

/// GT instance per Gaussian: the nearest GT point's, or [`UNLABELLED`] beyond `radius`.
pub fn label_gaussians(
    gaussians: &[[f32; 3]],
    gt_points: &[[f32; 3]],
    gt_instances: &[u32],
    radius: f32,
) -> Vec<u32> {
    if gt_points.is_empty() {
        return vec![UNLABELLED; gaussians.len()];
    }
    let tree: ImmutableKdTree<f32, 3> =
        ImmutableKdTree::new_from_slice(gt_points).expect("finite GT points");
    let r2 = radius * radius;
    gaussians
        .iter()
        .map(|p| {
            let nn = tree
                .query(p)
                .nearest_n::<SquaredEuclidean<f32>>(std::num::NonZero::<usize>::MIN)
                .execute();
            match nn.first() {
                Some(n) if n.distance <= r2 => gt_instances[n.item as usize],
                _ => UNLABELLED,
            }
        })
        .collect()
}

/// Scores one clustering against the GT labels.
pub fn score(
    method: &str,
    gt: &[u32],
    labels: &[u32],
    seconds: f64,
) -> Result<AblationRow, crate::eval::EvalError> {
    let q = crate::eval::metrics::instance_quality(gt, labels, Some(UNLABELLED))?;
    let acc50 = if q.n_gt == 0 {
        0.0
    } else {
        q.matches.iter().filter(|m| m.2 >= 0.5).count() as f64 / q.n_gt as f64
    };
    Ok(AblationRow {
        method: method.to_string(),
        miou: q.miou,
        acc50,
        purity: q.purity,
        n_clusters: labels
            .iter()
            .copied()
            .max()
            .map(|m| m as usize + 1)
            .unwrap_or(0),
        n_gt: q.n_gt,
        seconds,
        n_gaussians: labels.len(),
        n_scored: gt.iter().filter(|&&g| g != UNLABELLED).count(),
    })
}

type BoxError = Box<dyn std::error::Error + Send + Sync>;

fn read_cloud(path: &Path) -> Result<(GaussianCloud, Option<Vec<f32>>), BoxError> {
    let cloud = crate::scene::read_ply_file(path)?;
    let grad = crate::cluster::cloud::read_grad_norm(
        &crate::scene::folder::grad_norm_path(path),
        cloud.len(),
    )?;
    Ok((cloud, grad))
}

/// Opaque splats on the sparse surface points: in-surface scale `scale` × the 3-NN RMS
/// distance (3DGS's initialisation is 1×), `flatness` × that along the surface normal (PCA
/// over 8 neighbours; 1 = isotropic), opacity `opacity`, colour from the points, no higher SH.
pub fn surface_splats(
    points: &[crate::scene::Point3],
    scale: f32,
    opacity: f32,
    flatness: f32,
) -> GaussianCloud {
    let xyz: Vec<[f32; 3]> = points.iter().map(|p| p.xyz.map(|v| v as f32)).collect();
    let d2 = crate::splat::densify::knn_mean_sq_dist(&xyz, 3);
    let rotations = if flatness == 1.0 {
        vec![[1.0, 0.0, 0.0, 0.0]; xyz.len()]
    } else {
        // The splat's third axis along the normal.
        crate::cluster::fpfh::estimate_normals(&xyz, 8)
            .iter()
            .map(|nm| {
                let q = glam::Quat::from_rotation_arc(glam::Vec3::Z, glam::Vec3::from(*nm));
                [q.w, q.x, q.y, q.z]
            })
            .collect()
    };
    let n = xyz.len();
    // SH degree-0 basis constant.
    const C0: f32 = 0.282_094_8;
    GaussianCloud {
        positions: xyz,
        normals: vec![[0.0; 3]; n],
        sh_dc: points
            .iter()
            .map(|p| p.rgb.map(|c| (c as f32 / 255.0 - 0.5) / C0))
            .collect(),
        sh_rest: Vec::new(),
        sh_degree: 0,
        opacity_logits: vec![(opacity / (1.0 - opacity)).ln(); n],
        log_scales: d2
            .iter()
            .map(|d| {
                let s = (scale * d.max(1e-14).sqrt()).ln();
                [s, s, s + flatness.ln()]
            })
            .collect(),
        rotations,
        feature_dim: 0,
        features: Vec::new(),
        cluster_ids: Vec::new(),
    }
}

/// Trains RGB then instance features on the synthetic scene with the oracle's masks.
/// `init` replaces the recipe's starting Gaussians (their features are dropped and drawn
/// afresh); `out_dir` is a folder to write `features.ply` and its statistic to. Returns the
/// trained Gaussians and the Control statistic (mean gradient norm per Gaussian).
pub fn train_features(
    recipe: &FeatureRecipe,
    ctx: &crate::splat::GpuContext,
    ds: &crate::scene::Dataset,
    masks: &dyn crate::perceive::masks::MaskSource,
    init: Option<&Path>,
    out_dir: Option<&Path>,
) -> Result<(GaussianCloud, Option<Vec<f32>>), BoxError> {
    use crate::splat::features::InstanceConfig;
    let (from, total) = (
        recipe.rgb_iterations,
        recipe.rgb_iterations + recipe.feature_iterations,
    );
    let mut instance = InstanceConfig {
        feature_from: from,
        grad_norm_from: from + recipe.feature_iterations / 2,
        grad_norm_until: total,
        ..InstanceConfig::default()
    };
    if let Some(v) = &recipe.instance {
        instance =
            crate::util::json::overlay_json(&instance, v).map_err(|e| format!("instance: {e}"))?;
    }
    let cfg = crate::splat::train::TrainConfig {
        iterations: total,
        downscale: recipe.downscale,
        sh_degree: 1,
        feature_dim: recipe.feature_dim,
        feature_lr: recipe.feature_lr,
        densify_until: recipe
            .densify_until
            .unwrap_or(match recipe.rgb_init {
                RgbInit::Splats => 0,
                RgbInit::Points => from,
            })
            .min(from),
        seed: recipe.seed,
        instance,
        ..Default::default()
    };
    let init = if let Some(path) = init {
        let mut cloud = crate::scene::read_ply_file(path)?;
        cloud.feature_dim = 0;
        cloud.features.clear();
        cloud.cluster_ids.clear();
        Some(crate::splat::train::Init::Cloud(cloud))
    } else {
        (recipe.rgb_iterations == 0 || recipe.rgb_init == RgbInit::Splats).then(|| {
            crate::splat::train::Init::Cloud(surface_splats(
                &ds.points,
                recipe.splat_scale,
                recipe.splat_opacity,
                recipe.splat_flatness,
            ))
        })
    };
    eprintln!(
        "training on {}: {} views at 1/{}, {} RGB + {} feature iterations",
        ctx.adapter_name(),
        ds.views.len(),
        recipe.downscale,
        recipe.rgb_iterations,
        recipe.feature_iterations
    );
    let t = Instant::now();
    let mut last = Instant::now();
    let out = crate::splat::features::train_features(ctx, ds, masks, init, &cfg, &mut |p| {
        if last.elapsed().as_secs() >= 30 || p.iteration == p.total {
            last = Instant::now();
            eprintln!(
                "  it {}/{} loss {:.4} psnr {:.2} gaussians {}",
                p.iteration, p.total, p.loss, p.psnr, p.n_gaussians
            );
        }
        true
    })?;
    eprintln!(
        "trained in {:.0} s: {} Gaussians, held-out PSNR {}",
        t.elapsed().as_secs_f64(),
        out.train.n_gaussians,
        out.train
            .test_psnr
            .map(|v| format!("{v:.2} dB"))
            .unwrap_or("-".into())
    );
    if let Some(dir) = out_dir {
        let ply = dir.join("features.ply");
        crate::scene::write_ply_file(&ply, &out.train.cloud)?;
        if let Some(g) = &out.grad_norm {
            crate::splat::features::save_grad_norm(&crate::scene::folder::grad_norm_path(&ply), g)?;
        }
        eprintln!("wrote {}", ply.display());
    }
    let grad = out.grad_norm.map(|g| g.mean);
    Ok((out.train.cloud, grad))
}

/// The ablation: trains (or reads) the Gaussians, then clusters and scores them with every
/// row of [`methods`]. `on_row` sees each row as soon as it is scored; the rows are returned
/// in [`methods`]'s order.
pub fn run(
    opts: &AblationOptions,
    on_row: &mut dyn FnMut(&AblationRow),
) -> Result<Vec<AblationRow>, BoxError> {
    if let Err((field, msg)) = opts.recipe.validate() {
        return Err(format!("{field}: {msg}").into());
    }
    let methods = methods(opts.recipe.seed, opts.cluster_config.as_ref())
        .map_err(|e| format!("cluster_config: {e}"))?;
    let ds = crate::scene::load_dataset(&opts.gt, &crate::scene::LoadOptions::default())?;
    let noise = opts
        .noise
        .clone()
        .unwrap_or_else(crate::eval::oracle::OracleNoise::none);
    let oracle = crate::eval::oracle::Oracle::from_dir(
        &opts.gt,
        &crate::perceive::masks::ConstantEmbedder,
        noise,
        opts.recipe.seed,
    )?;
    let masks = crate::perceive::masks::PerceptionMasks::new(&oracle, &ds);
    // The GPU, for training and the consensus stage's depth renders, opened on first use.
    let gpu = std::cell::OnceCell::new();
    let ctx = || -> Result<&crate::splat::GpuContext, BoxError> {
        if gpu.get().is_none() {
            let _ = gpu.set(crate::splat::GpuContext::new(opts.adapter)?);
        }
        Ok(gpu.get().expect("opened"))
    };
    let (cloud, grad) = match &opts.gaussians {
        Some(p) => read_cloud(p)?,
        None => train_features(
            &opts.recipe,
            ctx()?,
            &ds,
            &masks,
            opts.init.as_deref(),
            opts.out.as_deref(),
        )?,
    };
    if cloud.feature_dim == 0 {
        eprintln!(
            "the Gaussians have no instance features (feat_*): the methods cluster on colour unless their features key says \"instance\""
        );
    }
    let gt_pts = crate::eval::labels::load_label_ply(&opts.gt.join("gt_points.ply"))?;
    let instances = gt_pts
        .instances
        .ok_or("gt_points.ply has no instance property")?;
    let gt = label_gaussians(
        &cloud.positions,
        &gt_pts.positions,
        &instances,
        opts.label_radius,
    );
    let mut rows = Vec::new();
    // The consensus views, rendered once per (max_side, mask level, transmittance) asked for.
    let mut views: Option<(ConsensusConfig, Vec<ConsensusView>)> = None;
    for (name, cfg) in methods {
        let cc = &cfg.consensus;
        if cc.enabled {
            let same = |a: &ConsensusConfig| {
                (a.max_side, a.mask_level, a.surface_transmittance)
                    == (cc.max_side, cc.mask_level, cc.surface_transmittance)
            };
            if !views.as_ref().is_some_and(|(a, _)| same(a)) {
                let tv = Instant::now();
                let v = crate::cluster::cloud::consensus_views(ctx()?, &cloud, &ds, &masks, cc)?;
                eprintln!(
                    "consensus: {} views rendered in {:.1} s",
                    v.len(),
                    tv.elapsed().as_secs_f64()
                );
                views = Some((cc.clone(), v));
            }
        }
        // Seconds: clustering and relabelling; the depth renders are reported apart.
        let t = Instant::now();
        let mut c = cluster_cloud(&cloud, grad.as_deref(), &cfg)?;
        if cc.enabled {
            let v = views.as_ref().map(|(_, v)| v.as_slice()).unwrap_or(&[]);
            c = crate::cluster::cloud::consensus_cloud(&cloud, grad.as_deref(), c, v, &cfg)?;
        }
        let row = score(name, &gt, &c.labels, t.elapsed().as_secs_f64())?;
        on_row(&row);
        rows.push(row);
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn surface_splats_are_discs_in_the_surface_with_the_given_size_and_opacity() {
        // A 6 × 6 grid at 0.1 m on a tilted plane with normal n.
        let n = glam::Vec3::new(0.0, 0.6, 0.8);
        let (u, v) = (glam::Vec3::X, n.cross(glam::Vec3::X));
        let points: Vec<crate::scene::Point3> = (0..36)
            .map(|i| {
                let p = 0.1 * ((i % 6) as f32 * u + (i / 6) as f32 * v);
                crate::scene::Point3 {
                    xyz: p.to_array().map(|c| c as f64),
                    rgb: [200, 100, 50],
                }
            })
            .collect();
        let c = surface_splats(&points, 0.5, 0.9, 0.1);
        assert_eq!(c.len(), 36);
        for i in 0..36 {
            let s = c.log_scales[i].map(f32::exp);
            // RMS distance to the 3 nearest grid points: between 0.1 and √2·0.1.
            assert!((0.049..=0.0708).contains(&s[0]) && s[0] == s[1], "{s:?}");
            assert!((s[2] - 0.1 * s[0]).abs() < 1e-6, "{s:?}");
            let o = 1.0 / (1.0 + (-c.opacity_logits[i]).exp());
            assert!((o - 0.9).abs() < 1e-5);
            let [w, x, y, z] = c.rotations[i];
            let axis = glam::Quat::from_xyzw(x, y, z, w) * glam::Vec3::Z;
            assert!(
                axis.dot(n).abs() > 0.999,
                "splat {i}: thin axis {axis} against {n}"
            );
        }
        let ball = surface_splats(&points, 0.5, 0.9, 1.0);
        assert!(ball.rotations.iter().all(|q| *q == [1.0, 0.0, 0.0, 0.0]));
        assert!(ball.log_scales.iter().all(|s| s[0] == s[2]));
    }

    #[test]
    fn gaussians_take_the_nearest_gt_instance_within_the_radius() {
        let gt = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let inst = [7, 9];
        let g = [[0.05, 0.0, 0.0], [0.9, 0.0, 0.0], [0.5, 3.0, 0.0]];
        assert_eq!(label_gaussians(&g, &gt, &inst, 0.2), vec![7, 9, UNLABELLED]);
    }

    #[test]
    fn score_counts_matches_at_half_iou_and_skips_unlabelled() {
        // GT objects 1 (4 points) and 2 (2 points); cluster 0 covers 1 exactly, cluster 1
        // holds one point of 2 and one unlabelled point.
        let gt = [1, 1, 1, 1, 2, 2, UNLABELLED];
        let pred = [0, 0, 0, 0, 1, 0, 1];
        let r = score("x", &gt, &pred, 0.0).unwrap();
        assert_eq!(r.n_gt, 2);
        assert_eq!(r.n_scored, 6);
        // IoU(1, c0) = 4/5, IoU(2, c1) = 1/2.
        assert!((r.miou - (0.8 + 0.5) / 2.0).abs() < 1e-9, "{}", r.miou);
        assert!((r.acc50 - 1.0).abs() < 1e-9);
    }
}
