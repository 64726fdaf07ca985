//! The `cluster` job: Control-Follow (or the k-means baseline) over the scene's Gaussians and
//! their instance features or colours, with [`crate::cluster::cloud::cluster_cloud`] (the function the
//! CLI and the ablation call).
//!
//! Parameters are a partial [`ClusterConfig`] (`{"method": "kmeans"}`, `{"sampling": "fps"}`,
//! `{"follow": {"join": 0.5}}`), laid over the daemon's `[cluster]` settings key by key.
//!
//! Input: `scenes/<id>/gaussians.ply`, clustered on its instance features (a `reconstruct` job
//! with `instance_masks`, or an uploaded PLY with `feat_*`) or on the Gaussians' base colour, as
//! the `features` key picks (`auto`: the instance features when the file has them; the result's
//! `"features"` says which were used), and, when present,
//! `gaussians.grad_norm.npy` (the Control statistic; without it every Gaussian counts as
//! stable). Output: the cluster id of every Gaussian written into `gaussians.ply`
//! (`cluster_id`, replaced atomically) and one `clusters` row per cluster (size, centre, mean
//! feature, box), replaced in one transaction. Re-running replaces both; nothing else changes,
//! so a job that is interrupted simply runs again.

use std::time::Instant;

use super::{JobContext, JobError, JobKind};
use crate::cluster::cloud::{cluster_cloud, merge_config};
use crate::cluster::{ClusterConfig, FeatureSource};
use crate::store::{BlobRow, ClusterRow, Store};

pub struct ClusterJob;

/// The consensus stage over the scene's views and stored masks: `Ok(None)` when it ran,
/// `Ok(Some(why))` when the scene or the machine lacks what it needs (images, perception
/// results, a view with masks, a GPU adapter for the depth renders).
fn consensus(
    ctx: &JobContext,
    cloud: &crate::scene::GaussianCloud,
    grad_norm: Option<&[f32]>,
    cfg: &ClusterConfig,
    clustering: &mut crate::cluster::Clustering,
) -> Result<Option<String>, JobError> {
    let folder = ctx.scene_folder();
    let scene_dir = folder.root();
    if !folder.input().is_dir() {
        return Ok(Some(
            "the scene has no images (it was uploaded as Gaussians)".into(),
        ));
    }
    let dataset = super::load_scene_input(scene_dir).map_err(|e| JobError::User(e.to_string()))?;
    let Some(masks) = super::perceive::StoredMasks::open(scene_dir, &dataset)
        .map_err(|e| JobError::User(e.to_string()))?
    else {
        return Ok(Some("the scene has no perception results".into()));
    };
    if !ctx.has_gpu() {
        return Ok(Some(
            "no GPU adapter for the depth renders (install a Vulkan driver, e.g. Mesa's lavapipe)"
                .into(),
        ));
    }
    ctx.progress(
        0.6,
        "consensus",
        format!("rendering depth in {} views", dataset.views.len()),
        serde_json::Value::Null,
    );
    let gpu = ctx.gpu()?;
    let views =
        crate::cluster::cloud::consensus_views(&gpu, cloud, &dataset, &masks, &cfg.consensus)
            .map_err(|e| match e {
                crate::splat::SplatError::Masks { .. }
                | crate::splat::SplatError::InvalidInput { .. } => JobError::User(e.to_string()),
                e => JobError::Transient(e.to_string()),
            })?;
    ctx.check()?;
    if views.is_empty() {
        return Ok(Some(
            "no view of the scene has masks in its perception results".into(),
        ));
    }
    *clustering = crate::cluster::cloud::consensus_cloud(
        cloud,
        grad_norm,
        std::mem::take(clustering),
        &views,
        cfg,
    )
    .map_err(|e| JobError::User(e.to_string()))?;
    Ok(None)
}

impl JobKind for ClusterJob {
    fn name(&self) -> &'static str {
        "cluster"
    }

    fn validate_params(&self, params: &serde_json::Value) -> Result<(), String> {
        merge_config(&ClusterConfig::default(), params).map(|_| ())
    }

    fn run(&self, ctx: &JobContext) -> Result<serde_json::Value, JobError> {
        let started = Instant::now();
        let scene_id = ctx.job.scene_id.clone();
        let cfg = merge_config(&ctx.settings.cluster, &ctx.job.params).map_err(JobError::User)?;
        let folder = ctx.scene_folder();
        let ply_path = folder.gaussians();
        let bytes = std::fs::read(&ply_path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                JobError::User(
                    "the scene has no Gaussians yet; run a reconstruct job (with instance_masks) first"
                        .into(),
                )
            } else {
                JobError::Transient(format!("reading gaussians.ply: {e}"))
            }
        })?;
        let mut cloud = crate::scene::read_ply(&bytes, crate::scene::folder::GAUSSIANS_REL)
            .map_err(|e| JobError::User(e.to_string()))?;
        let features = crate::cluster::cloud::feature_source(&cloud, cfg.features).map_err(|_| {
            JobError::User(
                "gaussians.ply has no instance features (feat_*) and the cluster features are \"instance\"; train them with a reconstruct job with \"instance_masks\": true, or cluster on colour (\"features\": \"auto\" or \"colour\")"
                    .into(),
            )
        })?;
        let grad_norm = crate::cluster::cloud::read_grad_norm(&folder.grad_norm(), cloud.len())
            .map_err(JobError::User)?;
        ctx.progress(
            0.05,
            "cluster",
            format!(
                "{} Gaussians, {}, {}",
                cloud.len(),
                match features {
                    FeatureSource::Instance =>
                        format!("{} instance feature channels", cloud.feature_dim),
                    FeatureSource::Colour => "colour features".to_string(),
                },
                if grad_norm.is_some() {
                    "with the Control statistic"
                } else {
                    "no Control statistic (all Gaussians stable)"
                }
            ),
            serde_json::Value::Null,
        );
        ctx.check()?;
        let mut clustering = cluster_cloud(&cloud, grad_norm.as_deref(), &cfg)
            .map_err(|e| JobError::User(e.to_string()))?;
        ctx.check()?;
        let consensus_skipped = if cfg.consensus.enabled {
            consensus(ctx, &cloud, grad_norm.as_deref(), &cfg, &mut clustering)?
        } else {
            Some("disabled".to_string())
        };
        ctx.check()?;
        ctx.progress(0.9, "store", "writing cluster ids", serde_json::Value::Null);
        cloud.cluster_ids = clustering.labels.clone();
        let out = crate::scene::try_write_ply(&cloud)
            .map_err(|e| JobError::Transient(format!("encoding the Gaussians: {e}")))?;
        Store::write_atomic(&ply_path, &out).map_err(|e| JobError::Transient(e.to_string()))?;
        let rows: Vec<ClusterRow> = clustering
            .clusters
            .iter()
            .map(|c| ClusterRow {
                id: c.id,
                size: c.size as u64,
                centre: c.centre_xyz,
                centre_feature: c.centre_feature.clone(),
                bbox_min: c.bbox_min,
                bbox_max: c.bbox_max,
            })
            .collect();
        ctx.block_on(async {
            ctx.store
                .set_gaussians(
                    &scene_id,
                    cloud.len() as u64,
                    &BlobRow {
                        kind: "gaussians".into(),
                        path: crate::scene::folder::GAUSSIANS_REL.into(),
                        bytes: out.len() as u64,
                    },
                    None,
                )
                .await?;
            ctx.store.replace_clusters(&scene_id, &rows).await
        })
        .map_err(|e| JobError::Transient(e.to_string()))?;
        Ok(serde_json::json!({
            "method": cfg.method,
            "sampling": cfg.sampling,
            "features": features,
            "n_gaussians": cloud.len(),
            "n_clusters": rows.len(),
            "largest_cluster": rows.first().map(|r| r.size).unwrap_or(0),
            "grad_norm": grad_norm.is_some(),
            "consensus_skipped": consensus_skipped,
            "stats": clustering.stats,
            "seconds": started.elapsed().as_secs_f64(),
        }))
    }
}
