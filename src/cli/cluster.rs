//! `gaussiangraph cluster PLY`: the `cluster` job's clustering (instance features or colour, as
//! the config's `features` key picks) on a Gaussian file, offline, with
//! the consensus stage over a daemon scene folder's views and masks when `--scene` is given.

use super::CliResult;
use crate::cluster::ClusterConfig;
use crate::cluster::cloud::{
    cluster_cloud, consensus_cloud, consensus_views, merge_config, read_grad_norm,
};

/// `gaussiangraph cluster PLY`: cluster a Gaussian file offline with the job's function.
#[derive(Debug, clap::Args)]
pub struct ClusterArgs {
    /// Inria .ply, clustered on its instance features (`feat_*`) or its colours, as the
    /// config's `features` key picks (default `auto`: the instance features when present).
    pub ply: std::path::PathBuf,
    /// Output .ply: the input with `cluster_id` set.
    #[arg(long, default_value = "clustered.ply")]
    pub out: std::path::PathBuf,
    /// The Control statistic (default: `<stem>.grad_norm.npy` beside the input, if present).
    #[arg(long)]
    pub grad_norm: Option<std::path::PathBuf>,
    /// A partial `ClusterConfig` as JSON, e.g. `{"sampling": "fps"}`.
    #[arg(long)]
    pub config: Option<String>,
    /// Start from the public code's settings (`ClusterConfig::public_code()`).
    #[arg(long)]
    pub public_code: bool,
    /// A scene folder of the daemon (`<data>/scenes/<id>`, with `input/` and the `perceive`
    /// job's `perception/`): run the consensus stage over its views and masks.
    #[arg(long)]
    pub scene: Option<std::path::PathBuf>,
    /// Adapter index for the consensus stage's depth renders.
    #[arg(long)]
    pub adapter: Option<usize>,
}

pub fn cluster(args: ClusterArgs) -> CliResult {
    let mut cloud = crate::scene::read_ply_file(&args.ply)?;
    let grad_path = args
        .grad_norm
        .clone()
        .unwrap_or_else(|| crate::scene::folder::grad_norm_path(&args.ply));
    let grad = read_grad_norm(&grad_path, cloud.len())?;
    if grad.is_none() && args.grad_norm.is_some() {
        return Err(format!("{}: not found", grad_path.display()).into());
    }
    let base = if args.public_code {
        ClusterConfig::public_code()
    } else {
        ClusterConfig::default()
    };
    let cfg = match &args.config {
        Some(j) => {
            let v: serde_json::Value =
                serde_json::from_str(j).map_err(|e| format!("--config: {e}"))?;
            merge_config(&base, &v).map_err(|e| format!("--config: {e}"))?
        }
        None => base,
    };
    // The consensus stage's inputs are checked before clustering.
    let dataset = match &args.scene {
        Some(dir) => {
            if !cfg.consensus.enabled {
                return Err("--scene: the consensus stage is disabled in the config".into());
            }
            Some(crate::jobs::load_scene_input(dir)?)
        }
        None => None,
    };
    let masks = match (&args.scene, &dataset) {
        (Some(dir), Some(ds)) => Some(
            crate::jobs::perceive::StoredMasks::open(dir, ds)?.ok_or_else(|| {
                format!(
                    "{}: no perception/index.json (run a perceive job first)",
                    dir.display()
                )
            })?,
        ),
        _ => None,
    };
    let features = crate::cluster::cloud::feature_source(&cloud, cfg.features)?;
    let mut c = cluster_cloud(&cloud, grad.as_deref(), &cfg)?;
    if let (Some(ds), Some(masks)) = (&dataset, &masks) {
        let ctx = crate::splat::GpuContext::new(args.adapter)?;
        let views = consensus_views(&ctx, &cloud, ds, masks, &cfg.consensus)?;
        if views.is_empty() {
            return Err(format!(
                "--scene: no view of {} has masks in its perception results",
                ds.root.display()
            )
            .into());
        }
        c = consensus_cloud(&cloud, grad.as_deref(), c, &views, &cfg)?;
    }
    cloud.cluster_ids = c.labels.clone();
    crate::scene::write_ply_file(&args.out, &cloud)?;
    println!("{}", serde_json::to_string(&c.stats)?);
    eprintln!(
        "{} Gaussians → {} clusters ({} features, {}); wrote {}",
        cloud.len(),
        c.clusters.len(),
        features.as_str(),
        if grad.is_some() {
            "with the Control statistic"
        } else {
            "all Gaussians stable"
        },
        args.out.display()
    );
    Ok(())
}
