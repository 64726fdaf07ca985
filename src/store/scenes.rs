//! Scene, view and blob rows.

use sqlx::Row;
use sqlx::sqlite::SqliteRow;

use super::{Result, SceneBounds, SceneRecord, SceneState, Store, StoreError, io_err, now_ms};
use crate::scene::View;

/// A blob row: a file under the scene's folder.
#[derive(Debug, Clone, PartialEq)]
pub struct BlobRow {
    pub kind: String,
    pub path: String,
    pub bytes: u64,
}

fn json<T: serde::de::DeserializeOwned>(table: &'static str, col: &str, s: &str) -> Result<T> {
    serde_json::from_str(s).map_err(|e| StoreError::Corrupt {
        table,
        message: format!("{col}: {e}"),
    })
}

fn scene_from_row(r: &SqliteRow) -> Result<SceneRecord> {
    let state: String = r.try_get("state")?;
    let bounds: Option<String> = r.try_get("bounds")?;
    Ok(SceneRecord {
        id: r.try_get("id")?,
        name: r.try_get("name")?,
        state: SceneState::parse(&state).ok_or_else(|| StoreError::Corrupt {
            table: "scenes",
            message: format!("state {state}"),
        })?,
        format: r.try_get("format")?,
        n_views: r.try_get::<i64, _>("n_views")? as u32,
        n_points: r.try_get::<i64, _>("n_points")? as u64,
        n_gaussians: r.try_get::<i64, _>("n_gaussians")? as u64,
        bounds: bounds
            .map(|b| json::<SceneBounds>("scenes", "bounds", &b))
            .transpose()?,
        cameras: json("scenes", "cameras", &r.try_get::<String, _>("cameras")?)?,
        warnings: json("scenes", "warnings", &r.try_get::<String, _>("warnings")?)?,
        input_bytes: r.try_get::<i64, _>("input_bytes")? as u64,
        created_at_ms: r.try_get("created_at")?,
        updated_at_ms: r.try_get("updated_at")?,
    })
}

impl Store {
    /// Moves a fully written staging folder into place as the scene's folder and inserts the
    /// scene, its views and its blobs in one transaction. On any failure nothing remains.
    pub async fn create_scene(
        &self,
        scene: &SceneRecord,
        views: &[View],
        staged: &std::path::Path,
        blobs: &[BlobRow],
    ) -> Result<()> {
        let dest = self.scene_dir(&scene.id);
        std::fs::rename(staged, &dest).map_err(io_err(&dest))?;
        let res = self.insert_scene_rows(scene, views, blobs).await;
        if res.is_err() {
            let _ = std::fs::remove_dir_all(&dest);
        }
        res
    }

    async fn insert_scene_rows(
        &self,
        scene: &SceneRecord,
        views: &[View],
        blobs: &[BlobRow],
    ) -> Result<()> {
        let mut tx = self.pool().begin().await?;
        sqlx::query(
            "INSERT INTO scenes (id, name, state, format, n_views, n_points, n_gaussians, bounds, cameras,
                                 warnings, input_bytes, created_at, updated_at)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&scene.id)
        .bind(&scene.name)
        .bind(scene.state.as_str())
        .bind(&scene.format)
        .bind(scene.n_views as i64)
        .bind(scene.n_points as i64)
        .bind(scene.n_gaussians as i64)
        .bind(scene.bounds.map(|b| serde_json::to_string(&b).expect("bounds serialise")))
        .bind(serde_json::to_string(&scene.cameras).expect("cameras serialise"))
        .bind(serde_json::to_string(&scene.warnings).expect("warnings serialise"))
        .bind(scene.input_bytes as i64)
        .bind(scene.created_at_ms)
        .bind(scene.updated_at_ms)
        .execute(&mut *tx)
        .await?;
        for (i, v) in views.iter().enumerate() {
            sqlx::query(
                "INSERT INTO views (scene_id, idx, name, intrinsics, pose) VALUES (?, ?, ?, ?, ?)",
            )
            .bind(&scene.id)
            .bind(i as i64)
            .bind(&v.name)
            .bind(serde_json::to_string(&v.intrinsics).expect("intrinsics serialise"))
            .bind(serde_json::to_string(&v.pose).expect("pose serialise"))
            .execute(&mut *tx)
            .await?;
        }
        insert_blobs(&mut tx, &scene.id, blobs).await?;
        tx.commit().await?;
        Ok(())
    }

    pub async fn list_scenes(&self) -> Result<Vec<SceneRecord>> {
        let rows = sqlx::query("SELECT * FROM scenes ORDER BY created_at, id")
            .fetch_all(self.pool())
            .await?;
        rows.iter().map(scene_from_row).collect()
    }

    pub async fn get_scene(&self, id: &str) -> Result<SceneRecord> {
        let row = sqlx::query("SELECT * FROM scenes WHERE id = ?")
            .bind(id)
            .fetch_optional(self.pool())
            .await?;
        match row {
            Some(r) => scene_from_row(&r),
            None => Err(StoreError::NotFound {
                what: "scene",
                id: id.into(),
            }),
        }
    }

    pub async fn scene_views(&self, id: &str) -> Result<Vec<View>> {
        let rows =
            sqlx::query("SELECT name, intrinsics, pose FROM views WHERE scene_id = ? ORDER BY idx")
                .bind(id)
                .fetch_all(self.pool())
                .await?;
        rows.iter()
            .map(|r| {
                Ok(View {
                    name: r.try_get("name")?,
                    intrinsics: json(
                        "views",
                        "intrinsics",
                        &r.try_get::<String, _>("intrinsics")?,
                    )?,
                    pose: json("views", "pose", &r.try_get::<String, _>("pose")?)?,
                })
            })
            .collect()
    }

    pub async fn scene_blobs(&self, id: &str) -> Result<Vec<BlobRow>> {
        let rows =
            sqlx::query("SELECT kind, path, bytes FROM blobs WHERE scene_id = ? ORDER BY path")
                .bind(id)
                .fetch_all(self.pool())
                .await?;
        rows.iter()
            .map(|r| {
                Ok(BlobRow {
                    kind: r.try_get("kind")?,
                    path: r.try_get("path")?,
                    bytes: r.try_get::<i64, _>("bytes")? as u64,
                })
            })
            .collect()
    }

    /// Deletes the scene's rows (views, blobs, jobs and their events cascade) in one
    /// transaction, then its folder. A crash between the two leaves an orphan folder that the
    /// next start-up removes.
    pub async fn delete_scene(&self, id: &str) -> Result<()> {
        let res = sqlx::query("DELETE FROM scenes WHERE id = ?")
            .bind(id)
            .execute(self.pool())
            .await?;
        if res.rows_affected() == 0 {
            return Err(StoreError::NotFound {
                what: "scene",
                id: id.into(),
            });
        }
        let dir = self.scene_dir(id);
        if dir.exists() {
            // Rename first so a half-removed folder never sits under a live-looking name.
            let trash = self.data_dir().join("tmp").join(format!("deleted-{id}"));
            std::fs::rename(&dir, &trash).map_err(io_err(&dir))?;
            std::fs::remove_dir_all(&trash).map_err(io_err(&trash))?;
        }
        Ok(())
    }

    /// Marks a scene ingested with its bounds and records the blobs the ingest wrote.
    pub async fn finish_ingest(
        &self,
        id: &str,
        bounds: &SceneBounds,
        blobs: &[BlobRow],
    ) -> Result<()> {
        let mut tx = self.pool().begin().await?;
        let res = sqlx::query(
            "UPDATE scenes SET state = 'ingested', bounds = ?, updated_at = ? WHERE id = ?",
        )
        .bind(serde_json::to_string(bounds).expect("bounds serialise"))
        .bind(now_ms())
        .bind(id)
        .execute(&mut *tx)
        .await?;
        if res.rows_affected() == 0 {
            return Err(StoreError::NotFound {
                what: "scene",
                id: id.into(),
            });
        }
        sqlx::query("DELETE FROM blobs WHERE scene_id = ? AND kind = 'pyramid'")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        insert_blobs(&mut tx, id, blobs).await?;
        tx.commit().await?;
        Ok(())
    }

    /// Replaces every blob row of `kind` for the scene with `blobs` (the files are already in
    /// place), in one transaction.
    pub async fn replace_blobs(&self, id: &str, kind: &str, blobs: &[BlobRow]) -> Result<()> {
        let mut tx = self.pool().begin().await?;
        require_scene(&mut tx, id).await?;
        sqlx::query("DELETE FROM blobs WHERE scene_id = ? AND kind = ?")
            .bind(id)
            .bind(kind)
            .execute(&mut *tx)
            .await?;
        insert_blobs(&mut tx, id, blobs).await?;
        tx.commit().await?;
        Ok(())
    }

    /// Records a scene's Gaussians file (already renamed into place) and its count.
    pub async fn set_gaussians(
        &self,
        id: &str,
        n_gaussians: u64,
        blob: &BlobRow,
        bounds: Option<&SceneBounds>,
    ) -> Result<()> {
        let mut tx = self.pool().begin().await?;
        let res = sqlx::query(
            "UPDATE scenes SET n_gaussians = ?, bounds = COALESCE(bounds, ?), updated_at = ? WHERE id = ?",
        )
        .bind(n_gaussians as i64)
        .bind(bounds.map(|b| serde_json::to_string(b).expect("bounds serialise")))
        .bind(now_ms())
        .bind(id)
        .execute(&mut *tx)
        .await?;
        if res.rows_affected() == 0 {
            return Err(StoreError::NotFound {
                what: "scene",
                id: id.into(),
            });
        }
        sqlx::query("DELETE FROM blobs WHERE scene_id = ? AND path = ?")
            .bind(id)
            .bind(&blob.path)
            .execute(&mut *tx)
            .await?;
        insert_blobs(&mut tx, id, std::slice::from_ref(blob)).await?;
        tx.commit().await?;
        Ok(())
    }
}

/// `NotFound` unless the scene exists (inside the caller's transaction).
pub(super) async fn require_scene(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    id: &str,
) -> Result<()> {
    let exists = sqlx::query("SELECT 1 FROM scenes WHERE id = ?")
        .bind(id)
        .fetch_optional(&mut **tx)
        .await?;
    if exists.is_none() {
        return Err(StoreError::NotFound {
            what: "scene",
            id: id.into(),
        });
    }
    Ok(())
}

async fn insert_blobs(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    scene_id: &str,
    blobs: &[BlobRow],
) -> Result<()> {
    let now = now_ms();
    for b in blobs {
        sqlx::query(
            "INSERT INTO blobs (scene_id, kind, path, bytes, created_at) VALUES (?, ?, ?, ?, ?)",
        )
        .bind(scene_id)
        .bind(&b.kind)
        .bind(&b.path)
        .bind(b.bytes as i64)
        .bind(now)
        .execute(&mut **tx)
        .await?;
    }
    Ok(())
}
