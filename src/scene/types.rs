//! The types every stage shares for cameras, views, datasets and Gaussian clouds.

use std::path::PathBuf;

/// Lens distortion models we read. Coefficients follow OpenCV / COLMAP naming.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "model", rename_all = "snake_case")]
pub enum Distortion {
    None,
    /// COLMAP SIMPLE_RADIAL / RADIAL: k1 (k2 = 0 for SIMPLE_RADIAL).
    Radial {
        k1: f64,
        k2: f64,
    },
    /// OpenCV / COLMAP OPENCV: k1 k2 p1 p2 (nerfstudio `k1 k2 p1 p2`).
    OpenCv {
        k1: f64,
        k2: f64,
        p1: f64,
        p2: f64,
    },
}

impl Distortion {
    pub fn is_none(&self) -> bool {
        match *self {
            Distortion::None => true,
            Distortion::Radial { k1, k2 } => k1 == 0.0 && k2 == 0.0,
            Distortion::OpenCv { k1, k2, p1, p2 } => {
                k1 == 0.0 && k2 == 0.0 && p1 == 0.0 && p2 == 0.0
            }
        }
    }
}

/// Pinhole intrinsics in pixels for an image of `width` × `height`, plus distortion.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Distortion,
}

/// A rigid world-to-camera transform in the OpenCV convention (x right, y down, z forward):
/// `p_cam = rotation * p_world + translation`. `rotation` is a unit quaternion.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pose {
    pub rotation: glam::DQuat,
    pub translation: glam::DVec3,
}

impl Pose {
    pub fn world_to_camera(&self) -> glam::DMat4 {
        glam::DMat4::from_rotation_translation(self.rotation, self.translation)
    }
    /// The camera centre in world coordinates.
    pub fn center(&self) -> glam::DVec3 {
        -(self.rotation.inverse() * self.translation)
    }
}

/// One posed image.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct View {
    /// Path of the image relative to the dataset's `images/` folder, with `/` separators.
    pub name: String,
    pub intrinsics: Intrinsics,
    pub pose: Pose,
}

/// A sparse point with colour (COLMAP `points3D`, or sampled surface points).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Point3 {
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
}

/// Which pose format a dataset came in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseFormat {
    ColmapBinary,
    ColmapText,
    Transforms,
}

/// A validated dataset: posed views whose images exist and decode, with optional sparse points.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Dataset {
    /// The folder holding `images/` and the pose files.
    pub root: PathBuf,
    pub format: PoseFormat,
    pub views: Vec<View>,
    pub points: Vec<Point3>,
    /// Non-fatal findings, e.g. frames naming images that are not there.
    pub warnings: Vec<String>,
}

/// Options for [`load_dataset`](crate::scene::load_dataset).
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// Refuse the dataset (instead of warning) when a pose names an image that is missing.
    pub strict: bool,
    /// Decode every image fully to prove it is readable (otherwise only headers are read).
    pub decode_images: bool,
}

/// What went wrong reading user input. `file` is relative to the dataset root where possible.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// The content of a file is malformed; `location` is a line, byte offset, field or frame.
    #[error("{file}: {location}: {message}")]
    Malformed {
        file: String,
        location: String,
        message: String,
    },
    /// A required file or folder is missing.
    #[error("{file}: missing: {message}")]
    Missing { file: String, message: String },
    /// The input is well formed but not acceptable (limits, inconsistent data).
    #[error("{file}: {message}")]
    Invalid { file: String, message: String },
    /// An I/O failure on our side (disk full, permissions): not the user's fault.
    #[error("i/o error on {file}: {source}")]
    Io {
        file: String,
        #[source]
        source: std::io::Error,
    },
}

impl SceneError {
    /// True when the error was caused by the input (a 4xx), false for our own failures.
    pub fn is_user_error(&self) -> bool {
        !matches!(self, SceneError::Io { .. })
    }
    pub fn malformed(
        file: impl Into<String>,
        location: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        SceneError::Malformed {
            file: file.into(),
            location: location.into(),
            message: message.into(),
        }
    }
}

/// Gaussians on the host, in the Inria 3DGS parameterisation (what the `.ply` stores):
/// log scales, unnormalised rotation quaternion (w, x, y, z), opacity logit, SH coefficients.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GaussianCloud {
    pub positions: Vec<[f32; 3]>,
    /// Normals as stored in the file (zeros when absent); unused by rendering.
    pub normals: Vec<[f32; 3]>,
    /// Degree-0 SH coefficient per colour channel (`f_dc_0..2`).
    pub sh_dc: Vec<[f32; 3]>,
    /// Higher-order SH, per Gaussian `3 * ((degree+1)^2 - 1)` values in the file's
    /// channel-major order (`f_rest_0..`: all R coefficients, then G, then B).
    pub sh_rest: Vec<f32>,
    pub sh_degree: u32,
    pub opacity_logits: Vec<f32>,
    pub log_scales: Vec<[f32; 3]>,
    pub rotations: Vec<[f32; 4]>,
    /// Optional per-Gaussian feature vectors, `feature_dim` values each (`feat_0..`).
    pub feature_dim: usize,
    pub features: Vec<f32>,
    /// Optional cluster id per Gaussian (`cluster_id`), empty when absent.
    pub cluster_ids: Vec<u32>,
}

impl GaussianCloud {
    pub fn len(&self) -> usize {
        self.positions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }
    /// Axis-aligned bounds of the positions, `None` for an empty cloud.
    pub fn bounds(&self) -> Option<([f32; 3], [f32; 3])> {
        let mut it = self.positions.iter();
        let first = *it.next()?;
        Some(it.fold((first, first), |(mut lo, mut hi), p| {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
            (lo, hi)
        }))
    }
}
