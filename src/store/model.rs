//! Rows as the rest of the crate sees them.

use serde::{Deserialize, Serialize};

/// An axis-aligned box.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Aabb {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// Where a scene lives in space: camera centres, sparse points (robust: 1st–99th percentile),
/// their union, and the 3DGS "extent" (1.1 × the largest camera distance from the cameras' mean).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SceneBounds {
    pub cameras: Aabb,
    pub points: Option<Aabb>,
    pub scene: Aabb,
    pub extent: f64,
}

/// One camera model shared by `n_views` views.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct CameraSummary {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Distortion model name (`none`, `radial`, `open_cv`).
    pub distortion: String,
    pub n_views: u32,
}

/// Scene lifecycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SceneState {
    /// Input stored and validated.
    Uploaded,
    /// Images decoded, undistorted, pyramid stored, bounds known.
    Ingested,
}

impl SceneState {
    pub fn as_str(&self) -> &'static str {
        match self {
            SceneState::Uploaded => "uploaded",
            SceneState::Ingested => "ingested",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "uploaded" => SceneState::Uploaded,
            "ingested" => SceneState::Ingested,
            _ => return None,
        })
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SceneRecord {
    pub id: String,
    pub name: String,
    pub state: SceneState,
    /// `colmap_binary`, `colmap_text`, `transforms` or `gaussians`.
    pub format: String,
    pub n_views: u32,
    pub n_points: u64,
    pub n_gaussians: u64,
    pub bounds: Option<SceneBounds>,
    pub cameras: Vec<CameraSummary>,
    pub warnings: Vec<String>,
    pub input_bytes: u64,
    pub created_at_ms: i64,
    pub updated_at_ms: i64,
}

/// Job lifecycle: `queued → running → {succeeded, failed, cancelled}`; a running job whose
/// lease expires, or that failed transiently with attempts left, goes back to `queued`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    pub const ALL: [JobState; 5] =
        [JobState::Queued, JobState::Running, JobState::Succeeded, JobState::Failed, JobState::Cancelled];
    pub fn as_str(&self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        JobState::ALL.into_iter().find(|st| st.as_str() == s)
    }
    pub fn is_terminal(&self) -> bool {
        matches!(self, JobState::Succeeded | JobState::Failed | JobState::Cancelled)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct JobRecord {
    pub id: String,
    pub kind: String,
    pub scene_id: String,
    #[schema(value_type = Object)]
    pub params: serde_json::Value,
    pub state: JobState,
    pub attempts: u32,
    pub max_attempts: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lease_owner: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lease_expires_at_ms: Option<i64>,
    pub cancel_requested: bool,
    pub progress: f64,
    pub stage: String,
    pub message: String,
    #[schema(value_type = Object)]
    pub metrics: serde_json::Value,
    pub error: Option<String>,
    /// How many times a worker finished this job; at most 1 by construction.
    pub completions: u32,
    pub created_at_ms: i64,
    pub started_at_ms: Option<i64>,
    pub finished_at_ms: Option<i64>,
}

/// One progress event (also one SSE `data:` payload and one gRPC `JobEvent`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct JobEvent {
    pub job_id: String,
    pub seq: i64,
    pub state: JobState,
    pub progress: f64,
    pub stage: String,
    pub message: String,
    #[schema(value_type = Object)]
    pub metrics: serde_json::Value,
    pub at_ms: i64,
}

/// A progress report from a running job.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Progress {
    pub fraction: f64,
    pub stage: String,
    pub message: String,
    pub metrics: serde_json::Value,
}

/// How a job ended, from the worker's side.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Succeeded { metrics: serde_json::Value },
    /// A user error (bad params, bad data): no retry.
    Failed { error: String },
    /// A transient error: retried with backoff while attempts are left.
    Retry { error: String, backoff_ms: u64 },
    Cancelled,
    /// The daemon is shutting down: give the job back to the queue without using an attempt.
    Released,
}
