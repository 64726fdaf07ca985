//! [`load_dataset`]: find the pose format of a dataset folder, read it, and validate every view
//! against its image.
//!
//! Detection order: a COLMAP model in `sparse/0/` then `sparse/` (`cameras.bin` before
//! `cameras.txt`), then `transforms.json`, then `transforms_train.json`.
//!
//! Invariants of a returned [`Dataset`]: at least one view; view names are unique and sorted;
//! every view's image exists under the root, has the camera's size (transforms without `w`/`h`
//! take the image's size) and has a readable header (fully decodes when
//! [`LoadOptions::decode_images`]); every pose is finite and a proper rotation. Views whose image
//! is missing become one entry each in [`Dataset::warnings`], or an error when
//! [`LoadOptions::strict`]. Every error names the file relative to the root and the place.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::colmap;
use super::imageops;
use super::transforms::{self, FrameCamera};
use super::types::{Dataset, Intrinsics, LoadOptions, Pose, PoseFormat, SceneError, View};

/// Pose files looked for, in order, when no COLMAP model is present.
pub const TRANSFORMS_FILES: &[&str] = &["transforms.json", "transforms_train.json"];

enum CameraSpec {
    Full(Intrinsics),
    Partial(FrameCamera),
}

/// A posed image before it is checked against the file system.
struct Candidate {
    /// Relative to `images/` (the [`View::name`]).
    name: String,
    /// Relative to the root.
    rel_path: String,
    exists: bool,
    camera: CameraSpec,
    pose: Pose,
    /// The pose file and the place in it ("byte 120", "frame 3").
    pose_file: String,
    location: String,
    frame_index: usize,
}

/// The name of an image relative to `images/`, given its path relative to the root.
fn name_from_rel(rel: &str) -> String {
    match rel.strip_prefix("images/") {
        Some(n) => n.to_string(),
        None => format!("../{rel}"),
    }
}

impl Dataset {
    /// The image file of `view`: `root/images/<name>`, with `..` folded lexically (views of
    /// Blender datasets live outside `images/` and have names such as `../train/r_0.png`).
    pub fn image_path(&self, view: &View) -> PathBuf {
        Self::image_path_in(&self.root, view)
    }

    /// [`Dataset::image_path`] for a dataset stored at `root`.
    pub fn image_path_in(root: &Path, view: &View) -> PathBuf {
        root.join(Self::image_rel_path(view))
    }

    /// The image's path relative to the dataset root, `..` folded (`images/0001.jpg`).
    pub fn image_rel_path(view: &View) -> String {
        let joined = format!("images/{}", view.name);
        transforms::normalize_rel(&joined).unwrap_or(joined)
    }

    /// Camera centres in world coordinates, in view order.
    pub fn camera_centers(&self) -> Vec<glam::DVec3> {
        self.views.iter().map(|v| v.pose.center()).collect()
    }

    /// Axis-aligned bounds (min, max) of the camera centres and the sparse points; `None` only
    /// for a dataset without views or points (which `load_dataset` never returns).
    pub fn bounds(&self) -> Option<(glam::DVec3, glam::DVec3)> {
        let mut it = self
            .camera_centers()
            .into_iter()
            .chain(self.points.iter().map(|p| glam::DVec3::from_array(p.xyz)));
        let first = it.next()?;
        Some(it.fold((first, first), |(lo, hi), p| (lo.min(p), hi.max(p))))
    }
}

/// Load and validate the dataset in `root`. See the module docs for what is checked.
pub fn load_dataset(root: &Path, opts: &LoadOptions) -> Result<Dataset, SceneError> {
    if !root.is_dir() {
        return Err(SceneError::Missing {
            file: root.display().to_string(),
            message: "dataset folder not found".into(),
        });
    }
    let mut warnings = Vec::new();
    let (format, pose_file, candidates, points) = if let Some((dir, binary)) =
        ["sparse/0", "sparse"]
            .iter()
            .find_map(|d| colmap::detect_model(root, d).map(|b| (*d, b)))
    {
        let (model, have_points) = colmap::read_model(root, dir)?;
        if !have_points {
            warnings.push(format!(
                "{dir}/points3D.{}: not found, dataset has no sparse points",
                if binary { "bin" } else { "txt" }
            ));
        }
        let img_file = format!("{dir}/images.{}", if binary { "bin" } else { "txt" });
        let cams: HashMap<u32, Intrinsics> =
            model.cameras.iter().map(|c| (c.id, c.intrinsics)).collect();
        let mut cands = Vec::with_capacity(model.images.len());
        for (i, im) in model.images.iter().enumerate() {
            let rel = transforms::normalize_rel(&format!("images/{}", im.name))
                .filter(|r| r.starts_with("images/"))
                .ok_or_else(|| {
                    SceneError::malformed(
                        &img_file,
                        &im.location,
                        format!("image name '{}' leaves the images/ folder", im.name),
                    )
                })?;
            cands.push(Candidate {
                name: name_from_rel(&rel),
                exists: root.join(&rel).is_file(),
                rel_path: rel,
                camera: CameraSpec::Full(cams[&im.camera_id]),
                pose: im.pose,
                pose_file: img_file.clone(),
                location: format!("{} (image {} '{}')", im.location, im.id, im.name),
                frame_index: i,
            });
        }
        let fmt = if binary {
            PoseFormat::ColmapBinary
        } else {
            PoseFormat::ColmapText
        };
        (fmt, img_file, cands, colmap::points_of(&model))
    } else if let Some(file) = TRANSFORMS_FILES.iter().find(|f| root.join(f).is_file()) {
        let data = colmap::read_file(root, file)?;
        let text = std::str::from_utf8(&data).map_err(|e| {
            SceneError::malformed(
                *file,
                format!("byte {}", e.valid_up_to()),
                "file is not valid UTF-8",
            )
        })?;
        let frames = transforms::parse_transforms(text, file)?;
        let json_dir = Path::new(file)
            .parent()
            .map(|p| p.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut cands = Vec::with_capacity(frames.len());
        for fr in frames {
            let (rel, exists) =
                transforms::resolve_file_path(root, &json_dir, &fr.file_path, file, fr.index)?;
            cands.push(Candidate {
                name: name_from_rel(&rel),
                rel_path: rel,
                exists,
                camera: CameraSpec::Partial(fr.camera),
                pose: fr.pose,
                pose_file: file.to_string(),
                location: format!("frame {} ('{}')", fr.index, fr.file_path),
                frame_index: fr.index,
            });
        }
        (PoseFormat::Transforms, file.to_string(), cands, Vec::new())
    } else {
        return Err(SceneError::Missing {
            file: ".".into(),
            message: "no pose file: expected sparse/0/cameras.{bin,txt}, sparse/cameras.{bin,txt}, transforms.json or transforms_train.json".into(),
        });
    };

    let named = candidates.len();
    let mut seen: HashMap<String, String> = HashMap::new();
    let mut views = Vec::with_capacity(candidates.len());
    for c in candidates {
        if let Some(first) = seen.insert(c.rel_path.clone(), c.location.clone()) {
            return Err(SceneError::malformed(
                &c.pose_file,
                &c.location,
                format!("image '{}' is named twice (first at {first})", c.rel_path),
            ));
        }
        if !c.exists {
            if opts.strict {
                return Err(SceneError::Missing {
                    file: c.rel_path,
                    message: format!(
                        "named by {} at {} but not found (strict mode)",
                        c.pose_file, c.location
                    ),
                });
            }
            warnings.push(format!(
                "{}: {}: image '{}' not found, view skipped",
                c.pose_file, c.location, c.rel_path
            ));
            continue;
        }
        let abs = root.join(&c.rel_path);
        let size = if opts.decode_images {
            let img = imageops::decode_image(&abs, &c.rel_path)?;
            (img.width(), img.height())
        } else {
            imageops::read_image_size(&abs, &c.rel_path)?
        };
        let intrinsics = match c.camera {
            CameraSpec::Full(k) => k,
            CameraSpec::Partial(fc) => fc.resolve(size, &c.pose_file, c.frame_index)?,
        };
        if (intrinsics.width, intrinsics.height) != size {
            return Err(SceneError::Invalid {
                file: c.rel_path,
                message: format!(
                    "image is {}x{} but its camera ({} at {}) is {}x{}",
                    size.0, size.1, c.pose_file, c.location, intrinsics.width, intrinsics.height
                ),
            });
        }
        views.push(View {
            name: c.name,
            intrinsics,
            pose: c.pose,
        });
    }
    if views.is_empty() {
        return Err(SceneError::Invalid {
            file: pose_file,
            message: format!(
                "no usable views: {named} image(s) named, none found under the dataset folder"
            ),
        });
    }
    views.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(Dataset {
        root: root.to_path_buf(),
        format,
        views,
        points,
        warnings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_path_and_bounds_follow_views_and_points() {
        assert_eq!(name_from_rel("images/a/b.jpg"), "a/b.jpg");
        assert_eq!(name_from_rel("train/r_0.png"), "../train/r_0.png");
        let ds = Dataset {
            root: PathBuf::from("/d"),
            format: PoseFormat::Transforms,
            views: vec![],
            points: vec![],
            warnings: vec![],
        };
        let k = Intrinsics {
            width: 1,
            height: 1,
            fx: 1.0,
            fy: 1.0,
            cx: 0.5,
            cy: 0.5,
            distortion: super::super::types::Distortion::None,
        };
        let pose = Pose {
            rotation: glam::DQuat::IDENTITY,
            translation: glam::DVec3::ZERO,
        };
        let v = View {
            name: "../train/r_0.png".into(),
            intrinsics: k,
            pose,
        };
        assert_eq!(ds.image_path(&v), PathBuf::from("/d/train/r_0.png"));
        let v = View {
            name: "x/y.jpg".into(),
            intrinsics: k,
            pose,
        };
        assert_eq!(ds.image_path(&v), PathBuf::from("/d/images/x/y.jpg"));
        assert_eq!(ds.bounds(), None);
        let mut ds = ds;
        let moved = Pose {
            rotation: glam::DQuat::IDENTITY,
            translation: glam::DVec3::new(-1.0, 2.0, -3.0),
        };
        ds.views = vec![
            View {
                pose: moved,
                ..v.clone()
            },
            v,
        ];
        ds.points = vec![super::super::types::Point3 {
            xyz: [5.0, -7.0, 0.5],
            rgb: [0; 3],
        }];
        let (lo, hi) = ds.bounds().unwrap();
        // Centres are -R^T t: (1, -2, 3) and the origin.
        assert_eq!(lo, glam::DVec3::new(0.0, -7.0, 0.0));
        assert_eq!(hi, glam::DVec3::new(5.0, 0.0, 3.0));
    }
}
