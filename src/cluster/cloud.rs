//! Clustering a trained Gaussian cloud: the glue between [`crate::scene::GaussianCloud`] (with
//! its instance features and, optionally, the Control statistic) and [`super::cluster`], shared
//! by the `cluster` job, the CLI and the ablation.

use super::{ClusterConfig, ClusterError, ClusterInput, Clustering};
use crate::scene::GaussianCloud;

/// Clusters `cloud` on its instance features and positions; `grad_norm` is the per-Gaussian
/// mean feature-gradient norm of the Control stage (`None` or empty: every Gaussian is stable).
/// Returns the clustering; the caller writes `labels` into `cloud.cluster_ids` if it keeps them.
pub fn cluster_cloud(
    cloud: &GaussianCloud,
    grad_norm: Option<&[f32]>,
    cfg: &ClusterConfig,
) -> Result<Clustering, ClusterError> {
    let grad_norm = grad_norm.filter(|g| !g.is_empty());
    super::cluster(
        &ClusterInput {
            positions: &cloud.positions,
            features: &cloud.features,
            feature_dim: cloud.feature_dim,
            grad_norm,
        },
        cfg,
    )
}

/// `base` with the keys of a JSON object laid over it, recursively (nested sections merge key
/// by key); errors name the offending key path.
pub fn merge_config(
    base: &ClusterConfig,
    params: &serde_json::Value,
) -> Result<ClusterConfig, String> {
    fn overlay(
        dst: &mut serde_json::Value,
        src: &serde_json::Value,
        path: &str,
    ) -> Result<(), String> {
        let (Some(d), Some(s)) = (dst.as_object_mut(), src.as_object()) else {
            *dst = src.clone();
            return Ok(());
        };
        for (k, v) in s {
            let p = if path.is_empty() {
                k.clone()
            } else {
                format!("{path}.{k}")
            };
            match d.get_mut(k) {
                Some(slot) if slot.is_object() && v.is_object() => overlay(slot, v, &p)?,
                Some(slot) => *slot = v.clone(),
                None => {
                    // Optional fields serialise as null, so they exist; a truly unknown key
                    // is refused by serde below with its name.
                    d.insert(k.clone(), v.clone());
                }
            }
        }
        Ok(())
    }
    if !params.is_object() {
        return Err("params must be a JSON object".into());
    }
    let mut merged = serde_json::to_value(base).map_err(|e| e.to_string())?;
    overlay(&mut merged, params, "")?;
    let cfg: ClusterConfig = serde_json::from_value(merged).map_err(|e| format!("params: {e}"))?;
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
    }
}
