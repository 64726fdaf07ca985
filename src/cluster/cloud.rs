//! Clustering a trained Gaussian cloud: the glue between [`crate::scene::GaussianCloud`] (with
//! its instance features or its colours and, optionally, the Control statistic) and
//! [`super::cluster`], shared by the `cluster` job, the CLI and the ablation.
//!
//! The feature vectors are chosen by [`ClusterConfig::features`]: the instance features
//! (`feat_*`) or the base colour of each Gaussian ([`colour_features`]), so a cloud trained
//! without masks can be clustered too. The G-space weight needs no extra scale for colour: `w`
//! defaults to the ratio of the position and feature spreads, which a constant factor on the
//! features cancels (docs/clustering.md, "Features").

use std::borrow::Cow;

use super::{ClusterConfig, ClusterError, ClusterInput, Clustering, FeatureChoice, FeatureSource};
use crate::scene::GaussianCloud;

/// Clusters `cloud` on the features `cfg.features` picks ([`feature_source`]) and its
/// positions; `grad_norm` is the per-Gaussian mean feature-gradient norm of the Control stage
/// (`None` or empty: every Gaussian is stable). Returns the clustering; the caller writes
/// `labels` into `cloud.cluster_ids` if it keeps them.
pub fn cluster_cloud(
    cloud: &GaussianCloud,
    grad_norm: Option<&[f32]>,
    cfg: &ClusterConfig,
) -> Result<Clustering, ClusterError> {
    let (features, dim) = features_of(cloud, cfg.features)?;
    super::cluster(&input_of(cloud, grad_norm, &features, dim), cfg)
}

/// `clustering` of `cloud` relabelled by the consensus stage over `views`
/// ([`super::apply_consensus`]; a no-op when `cfg.consensus` disables it); the clusters' mean
/// features are taken from the features `cfg.features` picks, as [`cluster_cloud`] does.
pub fn consensus_cloud(
    cloud: &GaussianCloud,
    grad_norm: Option<&[f32]>,
    clustering: Clustering,
    views: &[super::consensus::ConsensusView],
    cfg: &ClusterConfig,
) -> Result<Clustering, ClusterError> {
    let (features, dim) = features_of(cloud, cfg.features)?;
    super::apply_consensus(
        &input_of(cloud, grad_norm, &features, dim),
        clustering,
        views,
        &cfg.consensus,
    )
}

/// The features `choice` picks for `cloud`: `auto` takes the instance features when the cloud
/// has any and the colour otherwise; `instance` refuses a cloud without them.
pub fn feature_source(
    cloud: &GaussianCloud,
    choice: FeatureChoice,
) -> Result<FeatureSource, ClusterError> {
    let has = cloud.feature_dim > 0;
    match choice {
        FeatureChoice::Auto if has => Ok(FeatureSource::Instance),
        FeatureChoice::Auto | FeatureChoice::Colour => Ok(FeatureSource::Colour),
        FeatureChoice::Instance if has => Ok(FeatureSource::Instance),
        FeatureChoice::Instance => Err(ClusterError::NoInstanceFeatures),
    }
}

/// The base colour of every Gaussian as a 3-d feature, row-major: per channel
/// `0.5 + C0 · dc` (the degree-0 SH term, the colour seen from every direction alike), clamped
/// to [0, 1].
pub fn colour_features(cloud: &GaussianCloud) -> Vec<f32> {
    let c0 = crate::splat::sh::SH_C0 as f32;
    cloud
        .sh_dc
        .iter()
        .flat_map(|dc| dc.map(|d| (0.5 + c0 * d).clamp(0.0, 1.0)))
        .collect()
}

fn features_of(
    cloud: &GaussianCloud,
    choice: FeatureChoice,
) -> Result<(Cow<'_, [f32]>, usize), ClusterError> {
    Ok(match feature_source(cloud, choice)? {
        FeatureSource::Instance => (Cow::Borrowed(cloud.features.as_slice()), cloud.feature_dim),
        FeatureSource::Colour => (Cow::Owned(colour_features(cloud)), 3),
    })
}

fn input_of<'a>(
    cloud: &'a GaussianCloud,
    grad_norm: Option<&'a [f32]>,
    features: &'a [f32],
    feature_dim: usize,
) -> ClusterInput<'a> {
    ClusterInput {
        positions: &cloud.positions,
        features,
        feature_dim,
        grad_norm: grad_norm.filter(|g| !g.is_empty()),
    }
}

/// The views of the consensus stage: every dataset view `masks` has masks for, its camera at
/// the downscale `cfg.max_side` asks for, the surface depth of `cloud` rendered there (the
/// depth where the transmittance falls below `cfg.surface_transmittance`), and the
/// mask map at `cfg.mask_level` (clamped to the view's coarsest) resampled to that size.
/// Views without masks are left out (and not rendered). The Gaussians are uploaded once, without their features
/// or higher SH bands (depth and alpha do not depend on them).
pub fn consensus_views(
    ctx: &crate::splat::GpuContext,
    cloud: &GaussianCloud,
    dataset: &crate::scene::Dataset,
    masks: &dyn crate::perceive::masks::MaskSource,
    cfg: &super::consensus::ConsensusConfig,
) -> Result<Vec<super::consensus::ConsensusView>, crate::splat::SplatError> {
    use crate::splat::SplatError;
    use crate::splat::camera::Camera;
    // Masks first, so that only views with masks are rendered.
    let mut cams: Vec<Camera> = Vec::new();
    let mut maps: Vec<Vec<i32>> = Vec::new();
    for (i, v) in dataset.views.iter().enumerate() {
        let bad = |e: crate::perceive::PerceiveError| SplatError::Masks {
            view: v.name.clone(),
            message: e.to_string(),
        };
        let Some(p) = masks.masks(i).map_err(bad)? else {
            continue;
        };
        let cam = Camera::from_view(v, cfg.downscale(v.intrinsics.width, v.intrinsics.height));
        let mut vm = crate::perceive::masks::ViewMasks::from_perception(&p, cam.width, cam.height)
            .map_err(bad)?;
        let level = (cfg.mask_level as usize).min(vm.levels.len() - 1);
        maps.push(vm.levels.swap_remove(level));
        cams.push(cam);
    }
    let depths =
        crate::splat::render::render_surface_depths(ctx, cloud, &cams, cfg.surface_transmittance)?;
    Ok(cams
        .iter()
        .zip(depths)
        .zip(maps)
        .map(
            |((&camera, depth), masks)| super::consensus::ConsensusView {
                camera,
                depth,
                masks,
            },
        )
        .collect())
}

/// The Control statistic at `path` (a 1-D `.npy`, as `splat::features::save_grad_norm`
/// writes it), or `None` when the file does not exist; its length must be `n`.
pub fn read_grad_norm(path: &std::path::Path, n: usize) -> Result<Option<Vec<f32>>, String> {
    if !path.is_file() {
        return Ok(None);
    }
    let g = crate::util::npy::read_npy(path)
        .map_err(|e| e.to_string())?
        .to_f32();
    if g.len() != n {
        return Err(format!(
            "{}: {} values for {n} Gaussians",
            path.display(),
            g.len()
        ));
    }
    Ok(Some(g))
}

/// `base` with the keys of a JSON object laid over it, recursively (nested sections merge key
/// by key); errors name the offending key path.
pub fn merge_config(
    base: &ClusterConfig,
    params: &serde_json::Value,
) -> Result<ClusterConfig, String> {
    let cfg: ClusterConfig = crate::util::json::overlay_json(base, params)?;
    cfg.validate().map_err(|e| format!("params: {e}"))?;
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn params_merge_key_by_key_and_refuse_unknown_keys() {
        let base = ClusterConfig::default();
        let cfg = merge_config(&base, &serde_json::json!({"method": "kmeans"})).unwrap();
        assert_eq!(cfg.method, super::super::Method::Kmeans);
        assert_eq!(cfg.control_points, base.control_points);
        let cfg = merge_config(&base, &serde_json::json!({"kmeans": {"k_coarse": 7}})).unwrap();
        assert_eq!(cfg.kmeans.k_coarse, 7);
        assert_eq!(
            cfg.kmeans.k_fine, base.kmeans.k_fine,
            "siblings keep their value"
        );
        let err = merge_config(&base, &serde_json::json!({"mehtod": "kmeans"})).unwrap_err();
        assert!(err.contains("mehtod"), "{err}");
        let err = merge_config(&base, &serde_json::json!({"method": "magic"})).unwrap_err();
        assert!(err.contains("magic"), "{err}");
        let err = merge_config(&base, &serde_json::json!({"kmeans": {"k_coarse": 0}})).unwrap_err();
        assert!(err.contains("kmeans.k_coarse"), "{err}");
        assert!(merge_config(&base, &serde_json::json!([1])).is_err());
        let err = merge_config(&base, &serde_json::json!({"features": "rgb"})).unwrap_err();
        assert!(err.contains("features") && err.contains("rgb"), "{err}");
        for (v, want) in [
            ("auto", FeatureChoice::Auto),
            ("instance", FeatureChoice::Instance),
            ("colour", FeatureChoice::Colour),
        ] {
            let cfg = merge_config(&base, &serde_json::json!({ "features": v })).unwrap();
            assert_eq!(cfg.features, want);
        }
        assert_eq!(base.features, FeatureChoice::Auto, "auto by default");
    }

    /// A cloud of `n` Gaussians in two colour groups far apart in colour, interleaved on one
    /// grid in space, with `feature_dim` instance features (0 = none), all alike.
    fn two_colour_cloud(n: usize, feature_dim: usize) -> GaussianCloud {
        let c0 = crate::splat::sh::SH_C0 as f32;
        let dc = |rgb: [f32; 3]| rgb.map(|c| (c - 0.5) / c0);
        let mut cloud = GaussianCloud {
            feature_dim,
            ..Default::default()
        };
        for i in 0..n {
            let red = i % 2 == 0;
            let (x, y) = ((i / 2 % 20) as f32 * 0.01, (i / 40) as f32 * 0.01);
            cloud
                .positions
                .push([x + if red { 0.0 } else { 0.005 }, y, 0.0]);
            cloud.normals.push([0.0; 3]);
            cloud.sh_dc.push(dc(if red {
                [0.9, 0.1, 0.1]
            } else {
                [0.1, 0.2, 0.9]
            }));
            cloud.opacity_logits.push(2.0);
            cloud.log_scales.push([-5.0; 3]);
            cloud.rotations.push([1.0, 0.0, 0.0, 0.0]);
            for k in 0..feature_dim {
                cloud.features.push(if k == 0 { 1.0 } else { 0.0 });
            }
        }
        cloud
    }

    #[test]
    fn colour_features_are_the_clamped_dc_colour() {
        let c0 = 0.282_094_79_f32;
        let cloud = GaussianCloud {
            positions: vec![[0.0; 3]; 2],
            sh_dc: vec![[0.0, 1.0, -1.0], [10.0, -10.0, 0.5]],
            ..Default::default()
        };
        let f = colour_features(&cloud);
        let want = [0.5, 0.5 + c0, 0.5 - c0, 1.0, 0.0, 0.5 + 0.5 * c0];
        assert_eq!(f.len(), 6);
        for (got, want) in f.iter().zip(want) {
            assert!((got - want).abs() < 1e-6, "{f:?}");
        }
    }

    #[test]
    fn auto_picks_instance_features_when_present_and_colour_otherwise() {
        let bare = two_colour_cloud(8, 0);
        let with = two_colour_cloud(8, 4);
        assert_eq!(
            feature_source(&bare, FeatureChoice::Auto),
            Ok(FeatureSource::Colour)
        );
        assert_eq!(
            feature_source(&with, FeatureChoice::Auto),
            Ok(FeatureSource::Instance)
        );
        assert_eq!(
            feature_source(&with, FeatureChoice::Colour),
            Ok(FeatureSource::Colour)
        );
        assert_eq!(
            feature_source(&with, FeatureChoice::Instance),
            Ok(FeatureSource::Instance)
        );
    }

    #[test]
    fn instance_refuses_a_cloud_without_features() {
        let bare = two_colour_cloud(8, 0);
        let cfg = ClusterConfig {
            features: FeatureChoice::Instance,
            ..ClusterConfig::default()
        };
        assert_eq!(
            cluster_cloud(&bare, None, &cfg).unwrap_err(),
            ClusterError::NoInstanceFeatures
        );
    }

    #[test]
    fn colour_clustering_of_a_bare_cloud_separates_the_colours() {
        let cloud = two_colour_cloud(800, 0);
        let c = cluster_cloud(&cloud, None, &ClusterConfig::default()).unwrap();
        assert_eq!(c.labels.len(), cloud.len());
        // The two colour groups never share a cluster, and the centres are colours.
        for cl in &c.clusters {
            assert_eq!(cl.centre_feature.len(), 3);
        }
        let red: std::collections::BTreeSet<u32> = c.labels.iter().step_by(2).copied().collect();
        let blue: std::collections::BTreeSet<u32> =
            c.labels.iter().skip(1).step_by(2).copied().collect();
        assert!(red.is_disjoint(&blue), "{red:?} {blue:?}");
    }

    #[test]
    fn overlay_reaches_nested_sections_of_any_config() {
        use crate::splat::features::InstanceConfig;
        let base = InstanceConfig::default();
        use crate::util::json::overlay_json;
        let cfg: InstanceConfig = overlay_json(
            &base,
            &serde_json::json!({"feature_init": 0.05, "loss": {"smooth_weight": 1.0}}),
        )
        .unwrap();
        assert_eq!(cfg.feature_init, 0.05);
        assert_eq!(cfg.loss.smooth_weight, 1.0);
        assert_eq!(cfg.loss.contrast_weight, base.loss.contrast_weight);
        assert_eq!(cfg.feature_from, base.feature_from);
        let err =
            overlay_json(&base, &serde_json::json!({"loss": {"smoth_weight": 1.0}})).unwrap_err();
        assert!(err.contains("smoth_weight"), "{err}");
        let merge = merge_config(
            &ClusterConfig::public_code(),
            &serde_json::json!({"merge": {"enabled": true, "separation": 1.5}}),
        )
        .unwrap();
        assert!(merge.merge.enabled);
        assert_eq!(merge.merge.separation, 1.5);
        assert_eq!(merge.follow, ClusterConfig::public_code().follow);
    }
}
