//! Cluster rows: the per-cluster summary of a scene's clustering.

use sqlx::Row;

use super::{Result, Store, StoreError, now_ms};

/// One cluster of a scene's Gaussians.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct ClusterRow {
    pub id: u32,
    pub size: u64,
    pub centre: [f32; 3],
    pub centre_feature: Vec<f32>,
    pub bbox_min: [f32; 3],
    pub bbox_max: [f32; 3],
}

fn parse<T: serde::de::DeserializeOwned>(col: &str, s: &str) -> Result<T> {
    serde_json::from_str(s).map_err(|e| StoreError::Corrupt {
        table: "clusters",
        message: format!("{col}: {e}"),
    })
}

fn js<T: serde::Serialize + ?Sized>(v: &T) -> String {
    serde_json::to_string(v).expect("cluster column serialises")
}

impl Store {
    /// Replaces the scene's clusters with `rows`, in one transaction.
    pub async fn replace_clusters(&self, scene_id: &str, rows: &[ClusterRow]) -> Result<()> {
        let mut tx = self.pool().begin().await?;
        super::scenes::require_scene(&mut tx, scene_id).await?;
        sqlx::query("DELETE FROM clusters WHERE scene_id = ?")
            .bind(scene_id)
            .execute(&mut *tx)
            .await?;
        let now = now_ms();
        for r in rows {
            sqlx::query(
                "INSERT INTO clusters (scene_id, id, size, centre, centre_feature, bbox_min, bbox_max, created_at) \
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            )
            .bind(scene_id)
            .bind(r.id as i64)
            .bind(r.size as i64)
            .bind(js(&r.centre))
            .bind(js(&r.centre_feature))
            .bind(js(&r.bbox_min))
            .bind(js(&r.bbox_max))
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// The scene's clusters by id (empty when it was never clustered).
    pub async fn scene_clusters(&self, scene_id: &str) -> Result<Vec<ClusterRow>> {
        let rows = sqlx::query(
            "SELECT id, size, centre, centre_feature, bbox_min, bbox_max FROM clusters WHERE scene_id = ? ORDER BY id",
        )
        .bind(scene_id)
        .fetch_all(self.pool())
        .await?;
        rows.iter()
            .map(|r| {
                Ok(ClusterRow {
                    id: r.try_get::<i64, _>("id")? as u32,
                    size: r.try_get::<i64, _>("size")? as u64,
                    centre: parse("centre", &r.try_get::<String, _>("centre")?)?,
                    centre_feature: parse(
                        "centre_feature",
                        &r.try_get::<String, _>("centre_feature")?,
                    )?,
                    bbox_min: parse("bbox_min", &r.try_get::<String, _>("bbox_min")?)?,
                    bbox_max: parse("bbox_max", &r.try_get::<String, _>("bbox_max")?)?,
                })
            })
            .collect()
    }
}
