//! COLMAP sparse models: readers for `cameras`, `images` and `points3D` in both the binary
//! (`.bin`) and the text (`.txt`) format, and a text writer.
//!
//! Supported camera models: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV; every other
//! COLMAP model is refused by name. COLMAP poses are already world-to-camera in OpenCV axes, so
//! they become [`Pose`]s unchanged apart from normalising the quaternion.
//!
//! Invariants: every count read from a binary file is checked against the bytes that remain
//! before anything is allocated from it; records must fill the file exactly (no trailing bytes);
//! every number is finite; quaternions have norm 1 within [`QUAT_NORM_TOLERANCE`] (small drift is
//! normalised away, anything further off is refused); every error names the file and the byte
//! offset or line plus the field.

use std::fmt::Write as _;
use std::path::Path;

use glam::{DQuat, DVec3};

use super::bytes::ByteReader;
use super::types::{Dataset, Distortion, Intrinsics, Point3, Pose, SceneError};

/// How far a stored quaternion's norm may be from 1 before the pose is refused.
pub const QUAT_NORM_TOLERANCE: f64 = 1e-3;

/// Longest image name accepted in `images.bin`.
const MAX_NAME_LEN: usize = 4096;

/// Largest image side accepted (pixels); guards against garbage sizes.
pub const MAX_IMAGE_SIDE: u64 = 1 << 16;

/// A COLMAP camera with its id.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapCamera {
    pub id: u32,
    pub intrinsics: Intrinsics,
    /// Where the camera was defined (`byte N` or `line N`), for later error messages.
    pub location: String,
}

/// A COLMAP image record (its 2D keypoints are counted and skipped).
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapImage {
    pub id: u32,
    pub camera_id: u32,
    pub name: String,
    pub pose: Pose,
    pub num_points2d: usize,
    pub location: String,
}

/// A COLMAP 3D point with the ids of the images that observe it.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapPoint {
    pub id: u64,
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub error: f64,
    pub track_images: Vec<u32>,
    pub location: String,
}

/// The three files of a sparse model.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ColmapModel {
    pub cameras: Vec<ColmapCamera>,
    pub images: Vec<ColmapImage>,
    pub points: Vec<ColmapPoint>,
}

/// COLMAP's camera model ids and parameter counts (from COLMAP's `camera_models.h`).
const MODELS: &[(i32, &str, usize)] = &[
    (0, "SIMPLE_PINHOLE", 3),
    (1, "PINHOLE", 4),
    (2, "SIMPLE_RADIAL", 4),
    (3, "RADIAL", 5),
    (4, "OPENCV", 8),
    (5, "OPENCV_FISHEYE", 8),
    (6, "FULL_OPENCV", 12),
    (7, "FOV", 5),
    (8, "SIMPLE_RADIAL_FISHEYE", 4),
    (9, "RADIAL_FISHEYE", 5),
    (10, "THIN_PRISM_FISHEYE", 12),
    (11, "RAD_TAN_THIN_PRISM_FISHEYE", 16),
];

/// Models this crate can use (ids 0..=4).
fn is_supported(model_id: i32) -> bool {
    (0..=4).contains(&model_id)
}

/// Build intrinsics from a supported model's parameters. `fail` turns a message into the
/// caller's located error.
fn intrinsics_from_params(
    model_id: i32,
    width: u64,
    height: u64,
    p: &[f64],
    fail: &dyn Fn(String) -> SceneError,
) -> Result<Intrinsics, SceneError> {
    if width == 0 || height == 0 || width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
        return Err(fail(format!(
            "image size {width}x{height} is out of range (1..={MAX_IMAGE_SIDE})"
        )));
    }
    if let Some(bad) = p.iter().find(|v| !v.is_finite()) {
        return Err(fail(format!("camera parameter {bad} is not finite")));
    }
    let (fx, fy, cx, cy, distortion) = match model_id {
        0 => (p[0], p[0], p[1], p[2], Distortion::None),
        1 => (p[0], p[1], p[2], p[3], Distortion::None),
        2 => (
            p[0],
            p[0],
            p[1],
            p[2],
            Distortion::Radial { k1: p[3], k2: 0.0 },
        ),
        3 => (
            p[0],
            p[0],
            p[1],
            p[2],
            Distortion::Radial { k1: p[3], k2: p[4] },
        ),
        4 => (
            p[0],
            p[1],
            p[2],
            p[3],
            Distortion::OpenCv {
                k1: p[4],
                k2: p[5],
                p1: p[6],
                p2: p[7],
            },
        ),
        _ => unreachable!("caller checked the model is supported"),
    };
    if fx <= 0.0 || fy <= 0.0 {
        return Err(fail(format!(
            "focal length must be positive, got fx={fx} fy={fy}"
        )));
    }
    Ok(Intrinsics {
        width: width as u32,
        height: height as u32,
        fx,
        fy,
        cx,
        cy,
        distortion,
    })
}

/// Validate and normalise a COLMAP quaternion (w, x, y, z) plus translation into a pose.
fn pose_from_qt(
    q: [f64; 4],
    t: [f64; 3],
    fail: &dyn Fn(String) -> SceneError,
) -> Result<Pose, SceneError> {
    if q.iter().chain(t.iter()).any(|v| !v.is_finite()) {
        return Err(fail(format!("pose is not finite: q={q:?} t={t:?}")));
    }
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > QUAT_NORM_TOLERANCE {
        return Err(fail(format!(
            "rotation quaternion has norm {norm}, not a rotation (allowed drift {QUAT_NORM_TOLERANCE})"
        )));
    }
    let rotation = DQuat::from_xyzw(q[1] / norm, q[2] / norm, q[3] / norm, q[0] / norm);
    Ok(Pose {
        rotation,
        translation: DVec3::from_array(t),
    })
}

/// Parse `cameras.bin`.
pub fn read_cameras_bin(data: &[u8], file: &str) -> Result<Vec<ColmapCamera>, SceneError> {
    let mut r = ByteReader::new(data, file);
    // Smallest record: id, model, width, height, 3 params.
    let n = r.count("num_cameras", 4 + 4 + 8 + 8 + 3 * 8)?;
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let at = r.pos();
        let id = r.u32(&format!("camera {i} camera_id"))?;
        let model_at = r.pos();
        let model_id = r.i32(&format!("camera {id} model_id"))?;
        let width = r.u64(&format!("camera {id} width"))?;
        let height = r.u64(&format!("camera {id} height"))?;
        let Some(&(_, name, nparams)) = MODELS.iter().find(|m| m.0 == model_id) else {
            return Err(r.error_at(
                model_at,
                &format!("camera {id} model_id"),
                format!("unknown camera model id {model_id}"),
            ));
        };
        if !is_supported(model_id) {
            return Err(r.error_at(
                model_at,
                &format!("camera {id} model"),
                format!("camera model {name} is not supported (use SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL or OPENCV)"),
            ));
        }
        let mut params = [0.0f64; 8];
        for (k, p) in params.iter_mut().take(nparams).enumerate() {
            *p = r.f64(&format!("camera {id} params[{k}]"))?;
        }
        let loc = format!("byte {at} (camera {id})");
        let intrinsics =
            intrinsics_from_params(model_id, width, height, &params[..nparams], &|m| {
                SceneError::malformed(file, loc.clone(), m)
            })?;
        out.push(ColmapCamera {
            id,
            intrinsics,
            location: format!("byte {at}"),
        });
    }
    r.expect_end("after the last camera")?;
    Ok(out)
}

/// Parse `images.bin` (2D keypoints are skipped after a bounds check).
pub fn read_images_bin(data: &[u8], file: &str) -> Result<Vec<ColmapImage>, SceneError> {
    let mut r = ByteReader::new(data, file);
    // Smallest record: id, q (4 f64), t (3 f64), camera id, empty name + NUL, num points2D.
    let n = r.count("num_reg_images", 4 + 7 * 8 + 4 + 1 + 8)?;
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let at = r.pos();
        let id = r.u32(&format!("image {i} image_id"))?;
        let mut q = [0.0; 4];
        for (k, v) in q.iter_mut().enumerate() {
            *v = r.f64(&format!("image {id} qvec[{k}]"))?;
        }
        let mut t = [0.0; 3];
        for (k, v) in t.iter_mut().enumerate() {
            *v = r.f64(&format!("image {id} tvec[{k}]"))?;
        }
        let camera_id = r.u32(&format!("image {id} camera_id"))?;
        let name = r
            .cstr(&format!("image {id} name"), MAX_NAME_LEN)?
            .to_string();
        let np = r.count(&format!("image {id} num_points2D"), 24)?;
        r.take(np * 24, &format!("image {id} points2D"))?;
        let loc = format!("byte {at} (image {id} '{name}')");
        let pose = pose_from_qt(q, t, &|m| SceneError::malformed(file, loc.clone(), m))?;
        if name.is_empty() {
            return Err(SceneError::malformed(file, loc, "empty image name"));
        }
        out.push(ColmapImage {
            id,
            camera_id,
            name,
            pose,
            num_points2d: np,
            location: format!("byte {at}"),
        });
    }
    r.expect_end("after the last image")?;
    Ok(out)
}

/// Parse `points3D.bin`.
pub fn read_points3d_bin(data: &[u8], file: &str) -> Result<Vec<ColmapPoint>, SceneError> {
    let mut r = ByteReader::new(data, file);
    let n = r.count("num_points3D", 8 + 24 + 3 + 8 + 8)?;
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let at = r.pos();
        let id = r.u64(&format!("point {i} point3D_id"))?;
        let mut xyz = [0.0; 3];
        for (k, v) in xyz.iter_mut().enumerate() {
            *v = r.finite_f64(&format!("point {id} xyz[{k}]"))?;
        }
        let mut rgb = [0u8; 3];
        for (k, v) in rgb.iter_mut().enumerate() {
            *v = r.u8(&format!("point {id} rgb[{k}]"))?;
        }
        let error = r.f64(&format!("point {id} error"))?;
        let tl = r.count(&format!("point {id} track_length"), 8)?;
        let mut track_images = Vec::with_capacity(tl);
        for k in 0..tl {
            track_images.push(r.u32(&format!("point {id} track[{k}].image_id"))?);
            r.u32(&format!("point {id} track[{k}].point2D_idx"))?;
        }
        out.push(ColmapPoint {
            id,
            xyz,
            rgb,
            error,
            track_images,
            location: format!("byte {at}"),
        });
    }
    r.expect_end("after the last point")?;
    Ok(out)
}

/// Meaningful lines of a COLMAP text file: (1-based line number, content), comments and blank
/// lines dropped.
fn content_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

/// Parse one whitespace token as `T`, naming the line and field on failure.
fn tok<T: std::str::FromStr>(
    toks: &[&str],
    idx: usize,
    file: &str,
    line: usize,
    field: &str,
) -> Result<T, SceneError>
where
    T::Err: std::fmt::Display,
{
    let Some(s) = toks.get(idx) else {
        return Err(SceneError::malformed(
            file,
            format!("line {line}"),
            format!("missing field {field}"),
        ));
    };
    s.parse::<T>().map_err(|e| {
        SceneError::malformed(
            file,
            format!("line {line}"),
            format!("field {field}: cannot parse '{s}': {e}"),
        )
    })
}

/// Parse `cameras.txt`: `CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]`.
pub fn read_cameras_txt(text: &str, file: &str) -> Result<Vec<ColmapCamera>, SceneError> {
    let mut out = Vec::new();
    for (line, l) in content_lines(text) {
        let toks: Vec<&str> = l.split_whitespace().collect();
        let id: u32 = tok(&toks, 0, file, line, "CAMERA_ID")?;
        let model = *toks.get(1).ok_or_else(|| {
            SceneError::malformed(file, format!("line {line}"), "missing field MODEL")
        })?;
        let Some(&(model_id, name, nparams)) = MODELS.iter().find(|m| m.1 == model) else {
            return Err(SceneError::malformed(
                file,
                format!("line {line}"),
                format!("field MODEL: unknown camera model '{model}'"),
            ));
        };
        if !is_supported(model_id) {
            return Err(SceneError::malformed(
                file,
                format!("line {line}"),
                format!(
                    "camera model {name} is not supported (use SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL or OPENCV)"
                ),
            ));
        }
        let width: u64 = tok(&toks, 2, file, line, "WIDTH")?;
        let height: u64 = tok(&toks, 3, file, line, "HEIGHT")?;
        if toks.len() != 4 + nparams {
            return Err(SceneError::malformed(
                file,
                format!("line {line}"),
                format!(
                    "model {name} takes {nparams} parameters, found {}",
                    toks.len().saturating_sub(4)
                ),
            ));
        }
        let mut params = [0.0f64; 8];
        for (k, p) in params.iter_mut().take(nparams).enumerate() {
            *p = tok(&toks, 4 + k, file, line, &format!("PARAMS[{k}]"))?;
        }
        let intrinsics =
            intrinsics_from_params(model_id, width, height, &params[..nparams], &|m| {
                SceneError::malformed(file, format!("line {line}"), m)
            })?;
        out.push(ColmapCamera {
            id,
            intrinsics,
            location: format!("line {line}"),
        });
    }
    Ok(out)
}

/// Parse `images.txt`: two lines per image, `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` and
/// the (possibly empty) `POINTS2D[] as (X, Y, POINT3D_ID)` line.
pub fn read_images_txt(text: &str, file: &str) -> Result<Vec<ColmapImage>, SceneError> {
    let mut out = Vec::new();
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim()));
    while let Some((line, l)) = lines.next() {
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let toks: Vec<&str> = l.split_whitespace().collect();
        let id: u32 = tok(&toks, 0, file, line, "IMAGE_ID")?;
        let mut q = [0.0; 4];
        for (k, (v, f)) in q.iter_mut().zip(["QW", "QX", "QY", "QZ"]).enumerate() {
            *v = tok(&toks, 1 + k, file, line, f)?;
        }
        let mut t = [0.0; 3];
        for (k, (v, f)) in t.iter_mut().zip(["TX", "TY", "TZ"]).enumerate() {
            *v = tok(&toks, 5 + k, file, line, f)?;
        }
        let camera_id: u32 = tok(&toks, 8, file, line, "CAMERA_ID")?;
        let name: String = tok(&toks, 9, file, line, "NAME")?;
        if toks.len() > 10 {
            return Err(SceneError::malformed(
                file,
                format!("line {line}"),
                format!(
                    "{} fields after NAME (names may not contain spaces)",
                    toks.len() - 10
                ),
            ));
        }
        let pose = pose_from_qt(q, t, &|m| {
            SceneError::malformed(file, format!("line {line} (image {id})"), m)
        })?;
        // The keypoint line always follows (COLMAP writes it even when empty).
        let num_points2d = match lines.next() {
            None => 0,
            Some((pline, pl)) => {
                let n = pl.split_whitespace().count();
                if !n.is_multiple_of(3) {
                    return Err(SceneError::malformed(
                        file,
                        format!("line {pline}"),
                        format!("POINTS2D of image {id} has {n} values, not a multiple of 3"),
                    ));
                }
                n / 3
            }
        };
        out.push(ColmapImage {
            id,
            camera_id,
            name,
            pose,
            num_points2d,
            location: format!("line {line}"),
        });
    }
    Ok(out)
}

/// Parse `points3D.txt`: `POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX)`.
pub fn read_points3d_txt(text: &str, file: &str) -> Result<Vec<ColmapPoint>, SceneError> {
    let mut out = Vec::new();
    for (line, l) in content_lines(text) {
        let toks: Vec<&str> = l.split_whitespace().collect();
        let id: u64 = tok(&toks, 0, file, line, "POINT3D_ID")?;
        let mut xyz = [0.0; 3];
        for (k, (v, f)) in xyz.iter_mut().zip(["X", "Y", "Z"]).enumerate() {
            let x: f64 = tok(&toks, 1 + k, file, line, f)?;
            *v = x;
            if !x.is_finite() {
                return Err(SceneError::malformed(
                    file,
                    format!("line {line}"),
                    format!("field {f} is not finite"),
                ));
            }
        }
        let mut rgb = [0u8; 3];
        for (k, (v, f)) in rgb.iter_mut().zip(["R", "G", "B"]).enumerate() {
            *v = tok(&toks, 4 + k, file, line, f)?;
        }
        let error: f64 = tok(&toks, 7, file, line, "ERROR")?;
        let rest = toks.len().saturating_sub(8);
        if !rest.is_multiple_of(2) {
            return Err(SceneError::malformed(
                file,
                format!("line {line}"),
                format!("TRACK has {rest} values, not (IMAGE_ID, POINT2D_IDX) pairs"),
            ));
        }
        let mut track_images = Vec::with_capacity(rest / 2);
        for k in 0..rest / 2 {
            track_images.push(tok(
                &toks,
                8 + 2 * k,
                file,
                line,
                &format!("TRACK[{k}].IMAGE_ID"),
            )?);
            let _: u32 = tok(
                &toks,
                9 + 2 * k,
                file,
                line,
                &format!("TRACK[{k}].POINT2D_IDX"),
            )?;
        }
        out.push(ColmapPoint {
            id,
            xyz,
            rgb,
            error,
            track_images,
            location: format!("line {line}"),
        });
    }
    Ok(out)
}

/// Read a file of the model, mapping "not found" to [`SceneError::Missing`].
pub(crate) fn read_file(root: &Path, rel: &str) -> Result<Vec<u8>, SceneError> {
    std::fs::read(root.join(rel)).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => SceneError::Missing {
            file: rel.into(),
            message: "file not found".into(),
        },
        _ => SceneError::Io {
            file: rel.into(),
            source: e,
        },
    })
}

fn utf8<'a>(data: &'a [u8], rel: &str) -> Result<&'a str, SceneError> {
    std::str::from_utf8(data).map_err(|e| {
        SceneError::malformed(
            rel,
            format!("byte {}", e.valid_up_to()),
            "text file is not valid UTF-8",
        )
    })
}

/// Whether a sparse-model folder (relative to `root`) holds a binary or a text model, if any.
pub(crate) fn detect_model(root: &Path, dir: &str) -> Option<bool> {
    if root.join(dir).join("cameras.bin").is_file() {
        Some(true)
    } else if root.join(dir).join("cameras.txt").is_file() {
        Some(false)
    } else {
        None
    }
}

/// Read a model from `root/dir`. Each file is taken as `.bin` when present, else `.txt`.
/// `points3D` is optional: without it `points` is empty and `Ok((model, false))` says so.
pub fn read_model(root: &Path, dir: &str) -> Result<(ColmapModel, bool), SceneError> {
    let pick = |stem: &str| -> (String, bool) {
        let bin = format!("{dir}/{stem}.bin");
        if root.join(&bin).is_file() {
            (bin, true)
        } else {
            (format!("{dir}/{stem}.txt"), false)
        }
    };
    let (cam_file, cam_bin) = pick("cameras");
    let data = read_file(root, &cam_file)?;
    let cameras = if cam_bin {
        read_cameras_bin(&data, &cam_file)?
    } else {
        read_cameras_txt(utf8(&data, &cam_file)?, &cam_file)?
    };
    let (img_file, img_bin) = pick("images");
    let data = read_file(root, &img_file)?;
    let images = if img_bin {
        read_images_bin(&data, &img_file)?
    } else {
        read_images_txt(utf8(&data, &img_file)?, &img_file)?
    };
    let (pt_file, pt_bin) = pick("points3D");
    let (points, have_points) = match read_file(root, &pt_file) {
        Ok(data) => {
            let p = if pt_bin {
                read_points3d_bin(&data, &pt_file)?
            } else {
                read_points3d_txt(utf8(&data, &pt_file)?, &pt_file)?
            };
            (p, true)
        }
        Err(SceneError::Missing { .. }) => (Vec::new(), false),
        Err(e) => return Err(e),
    };
    let model = ColmapModel {
        cameras,
        images,
        points,
    };
    model.validate(&cam_file, &img_file, &pt_file)?;
    Ok((model, have_points))
}

impl ColmapModel {
    /// Cross-file checks: unique camera and image ids, unique image names, images naming known
    /// cameras, points naming known images.
    pub fn validate(
        &self,
        cam_file: &str,
        img_file: &str,
        pt_file: &str,
    ) -> Result<(), SceneError> {
        use std::collections::{HashMap, HashSet};
        let mut cams = HashSet::new();
        for c in &self.cameras {
            if !cams.insert(c.id) {
                return Err(SceneError::malformed(
                    cam_file,
                    &c.location,
                    format!("duplicate camera id {}", c.id),
                ));
            }
        }
        let mut ids = HashSet::new();
        let mut names: HashMap<&str, &str> = HashMap::new();
        for im in &self.images {
            if !ids.insert(im.id) {
                return Err(SceneError::malformed(
                    img_file,
                    &im.location,
                    format!("duplicate image id {}", im.id),
                ));
            }
            if let Some(first) = names.insert(&im.name, &im.location) {
                return Err(SceneError::malformed(
                    img_file,
                    &im.location,
                    format!("duplicate image name '{}' (first at {first})", im.name),
                ));
            }
            if !cams.contains(&im.camera_id) {
                return Err(SceneError::malformed(
                    img_file,
                    &im.location,
                    format!(
                        "image {} '{}' names unknown camera id {}",
                        im.id, im.name, im.camera_id
                    ),
                ));
            }
        }
        let mut pids = HashSet::new();
        for p in &self.points {
            if !pids.insert(p.id) {
                return Err(SceneError::malformed(
                    pt_file,
                    &p.location,
                    format!("duplicate point id {}", p.id),
                ));
            }
            if let Some(bad) = p.track_images.iter().find(|i| !ids.contains(i)) {
                return Err(SceneError::malformed(
                    pt_file,
                    &p.location,
                    format!("point {} is observed by unknown image id {bad}", p.id),
                ));
            }
        }
        Ok(())
    }
}

/// COLMAP model name and parameters for our intrinsics (inverse of `intrinsics_from_params`).
fn model_params(k: &Intrinsics) -> (&'static str, Vec<f64>) {
    match k.distortion {
        Distortion::None => ("PINHOLE", vec![k.fx, k.fy, k.cx, k.cy]),
        Distortion::Radial { k1, k2 } if k.fx == k.fy => ("RADIAL", vec![k.fx, k.cx, k.cy, k1, k2]),
        Distortion::Radial { k1, k2 } => ("OPENCV", vec![k.fx, k.fy, k.cx, k.cy, k1, k2, 0.0, 0.0]),
        Distortion::OpenCv { k1, k2, p1, p2 } => {
            ("OPENCV", vec![k.fx, k.fy, k.cx, k.cy, k1, k2, p1, p2])
        }
    }
}

/// Write `dir/{cameras,images,points3D}.txt` in COLMAP's text format. Identical intrinsics share
/// one camera; image ids follow the view order from 1; points get empty tracks (a [`Dataset`]
/// keeps no 2D observations) and error 0. Numbers use Rust's shortest round-trip formatting, so
/// reading the files back gives the same values.
pub fn write_colmap_text(dir: &Path, dataset: &Dataset) -> Result<(), SceneError> {
    let io = |file: &str| {
        let file = dir.join(file).display().to_string();
        move |source| SceneError::Io { file, source }
    };
    std::fs::create_dir_all(dir).map_err(io(""))?;
    let mut cams: Vec<Intrinsics> = Vec::new();
    let mut cam_of_view = Vec::with_capacity(dataset.views.len());
    for v in &dataset.views {
        let id = match cams.iter().position(|c| *c == v.intrinsics) {
            Some(i) => i,
            None => {
                cams.push(v.intrinsics);
                cams.len() - 1
            }
        };
        cam_of_view.push(id + 1);
    }
    let mut s = String::from(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n",
    );
    let _ = writeln!(s, "# Number of cameras: {}", cams.len());
    for (i, c) in cams.iter().enumerate() {
        let (model, params) = model_params(c);
        let _ = write!(s, "{} {model} {} {}", i + 1, c.width, c.height);
        for p in params {
            let _ = write!(s, " {p:?}");
        }
        s.push('\n');
    }
    std::fs::write(dir.join("cameras.txt"), s).map_err(io("cameras.txt"))?;

    let mut s = String::from(
        "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    let _ = writeln!(
        s,
        "# Number of images: {}, mean observations per image: 0",
        dataset.views.len()
    );
    for (i, (v, cam)) in dataset.views.iter().zip(&cam_of_view).enumerate() {
        let q = v.pose.rotation;
        let t = v.pose.translation;
        let _ = writeln!(
            s,
            "{} {:?} {:?} {:?} {:?} {:?} {:?} {:?} {cam} {}\n",
            i + 1,
            q.w,
            q.x,
            q.y,
            q.z,
            t.x,
            t.y,
            t.z,
            v.name
        );
    }
    std::fs::write(dir.join("images.txt"), s).map_err(io("images.txt"))?;

    let mut s = String::from(
        "# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n",
    );
    let _ = writeln!(
        s,
        "# Number of points: {}, mean track length: 0",
        dataset.points.len()
    );
    for (i, p) in dataset.points.iter().enumerate() {
        let _ = writeln!(
            s,
            "{} {:?} {:?} {:?} {} {} {} 0",
            i + 1,
            p.xyz[0],
            p.xyz[1],
            p.xyz[2],
            p.rgb[0],
            p.rgb[1],
            p.rgb[2]
        );
    }
    std::fs::write(dir.join("points3D.txt"), s).map_err(io("points3D.txt"))?;
    Ok(())
}

/// Sparse points of a model as [`Point3`]s.
pub(crate) fn points_of(model: &ColmapModel) -> Vec<Point3> {
    model
        .points
        .iter()
        .map(|p| Point3 {
            xyz: p.xyz,
            rgb: p.rgb,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam_bin(model: i32, params: &[f64]) -> Vec<u8> {
        let mut b = 1u64.to_le_bytes().to_vec();
        b.extend(7u32.to_le_bytes());
        b.extend(model.to_le_bytes());
        b.extend(640u64.to_le_bytes());
        b.extend(480u64.to_le_bytes());
        for p in params {
            b.extend(p.to_le_bytes());
        }
        b
    }

    fn image_bin(q: [f64; 4], name: &str, npts: u64) -> Vec<u8> {
        let mut b = 1u64.to_le_bytes().to_vec();
        b.extend(3u32.to_le_bytes());
        for v in q.iter().chain([0.5, -1.0, 2.0].iter()) {
            b.extend(v.to_le_bytes());
        }
        b.extend(7u32.to_le_bytes());
        b.extend(name.as_bytes());
        b.push(0);
        b.extend(npts.to_le_bytes());
        for k in 0..npts {
            b.extend((k as f64).to_le_bytes());
            b.extend((k as f64).to_le_bytes());
            b.extend((-1i64).to_le_bytes());
        }
        b
    }

    #[test]
    fn cameras_bin_reads_every_supported_model() {
        let cases: [(i32, Vec<f64>, Distortion); 5] = [
            (0, vec![500.0, 320.0, 240.0], Distortion::None),
            (1, vec![500.0, 510.0, 320.0, 240.0], Distortion::None),
            (
                2,
                vec![500.0, 320.0, 240.0, 0.1],
                Distortion::Radial { k1: 0.1, k2: 0.0 },
            ),
            (
                3,
                vec![500.0, 320.0, 240.0, 0.1, -0.2],
                Distortion::Radial { k1: 0.1, k2: -0.2 },
            ),
            (
                4,
                vec![500.0, 510.0, 320.0, 240.0, 0.1, -0.2, 0.01, 0.02],
                Distortion::OpenCv {
                    k1: 0.1,
                    k2: -0.2,
                    p1: 0.01,
                    p2: 0.02,
                },
            ),
        ];
        for (model, params, dist) in cases {
            let cams = read_cameras_bin(&cam_bin(model, &params), "cameras.bin").unwrap();
            assert_eq!(cams.len(), 1);
            let k = cams[0].intrinsics;
            assert_eq!((cams[0].id, k.width, k.height), (7, 640, 480));
            assert_eq!(k.fx, 500.0);
            assert_eq!(k.cx, 320.0);
            assert_eq!(k.distortion, dist);
        }
    }

    #[test]
    fn cameras_bin_refuses_unsupported_model_by_name() {
        let e = read_cameras_bin(&cam_bin(5, &[1.0; 8]), "sparse/0/cameras.bin")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("OPENCV_FISHEYE") && e.contains("sparse/0/cameras.bin"),
            "{e}"
        );
        let e = read_cameras_bin(&cam_bin(99, &[1.0; 8]), "c.bin")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown camera model id 99"), "{e}");
    }

    #[test]
    fn cameras_bin_refuses_truncation_trailing_bytes_and_bad_focal() {
        let good = cam_bin(1, &[500.0, 510.0, 320.0, 240.0]);
        for cut in [0, 4, 8, 20, good.len() - 1] {
            let e = read_cameras_bin(&good[..cut], "c.bin").unwrap_err();
            assert!(e.is_user_error());
            assert!(
                e.to_string().contains("truncated") || e.to_string().contains("count"),
                "{e}"
            );
        }
        let mut long = good.clone();
        long.push(0);
        assert!(
            read_cameras_bin(&long, "c.bin")
                .unwrap_err()
                .to_string()
                .contains("trailing")
        );
        let e = read_cameras_bin(&cam_bin(1, &[-1.0, 510.0, 320.0, 240.0]), "c.bin")
            .unwrap_err()
            .to_string();
        assert!(e.contains("focal"), "{e}");
        let e = read_cameras_bin(&cam_bin(1, &[f64::NAN, 510.0, 320.0, 240.0]), "c.bin")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not finite"), "{e}");
    }

    #[test]
    fn images_bin_normalises_small_drift_and_refuses_far_off_quaternions() {
        let s = 1.0 + 1e-5;
        let ims =
            read_images_bin(&image_bin([s, 0.0, 0.0, 0.0], "a.jpg", 2), "images.bin").unwrap();
        assert_eq!(ims[0].name, "a.jpg");
        assert_eq!(ims[0].num_points2d, 2);
        assert!((ims[0].pose.rotation.length() - 1.0).abs() < 1e-12);
        assert_eq!(ims[0].pose.translation, DVec3::new(0.5, -1.0, 2.0));
        let e = read_images_bin(&image_bin([0.5, 0.0, 0.0, 0.0], "a.jpg", 0), "images.bin")
            .unwrap_err()
            .to_string();
        assert!(e.contains("norm") && e.contains("a.jpg"), "{e}");
        let e = read_images_bin(
            &image_bin([f64::NAN, 0.0, 0.0, 0.0], "a.jpg", 0),
            "images.bin",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("not finite"), "{e}");
    }

    #[test]
    fn images_bin_refuses_absurd_point_count() {
        let mut b = image_bin([1.0, 0.0, 0.0, 0.0], "a.jpg", 0);
        let n = b.len();
        b[n - 8..].copy_from_slice(&(u64::MAX / 2).to_le_bytes());
        let e = read_images_bin(&b, "images.bin").unwrap_err().to_string();
        assert!(e.contains("num_points2D") && e.contains("count"), "{e}");
    }

    #[test]
    fn text_readers_parse_colmap_lines_and_name_bad_lines() {
        let cams = "# comment\n1 OPENCV 640 480 500 510 320 240 0.1 0.2 0.01 0.02\n\n2 PINHOLE 10 20 5 5 5 10\n";
        let c = read_cameras_txt(cams, "cameras.txt").unwrap();
        assert_eq!(c.len(), 2);
        assert_eq!(c[1].intrinsics.height, 20);
        let e = read_cameras_txt("1 PINHOLE 10 20 5 5 5\n", "cameras.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 1") && e.contains("4 parameters"), "{e}");
        let e = read_cameras_txt("1 FOV 10 20 5 5 5 10 1\n", "cameras.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("FOV") && e.contains("not supported"), "{e}");
        let e = read_cameras_txt("1 PINHOLE ten 20 5 5 5 10\n", "cameras.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("WIDTH") && e.contains("'ten'"), "{e}");

        let ims = "# h\n1 1 0 0 0 0 0 0 1 a.jpg\n1.0 2.0 -1 3 4 5\n2 1 0 0 0 1 1 1 1 b.jpg\n\n";
        let i = read_images_txt(ims, "images.txt").unwrap();
        assert_eq!(i.len(), 2);
        assert_eq!(i[0].num_points2d, 2);
        assert_eq!(i[1].num_points2d, 0);
        assert_eq!(i[1].location, "line 4");
        let e = read_images_txt("1 1 0 0 0 0 0 0 1 a.jpg\n1.0 2.0\n", "images.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2") && e.contains("multiple of 3"), "{e}");
        let e = read_images_txt("1 1 0 0 0 0 0 0 1 a b.jpg\n\n", "images.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("spaces"), "{e}");

        let pts = "1 0.5 1.5 2.5 255 0 10 0.7 1 0 2 5\n";
        let p = read_points3d_txt(pts, "points3D.txt").unwrap();
        assert_eq!(p[0].track_images, vec![1, 2]);
        assert_eq!(p[0].rgb, [255, 0, 10]);
        let e = read_points3d_txt("1 0.5 1.5 2.5 256 0 10 0.7\n", "points3D.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("field R"), "{e}");
        let e = read_points3d_txt("1 0.5 1.5 2.5 1 0 10 0.7 1\n", "points3D.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("TRACK"), "{e}");
    }

    #[test]
    fn validate_refuses_unknown_camera_duplicate_names_and_unknown_track_images() {
        let cams = read_cameras_txt("1 PINHOLE 10 20 5 5 5 10\n", "cameras.txt").unwrap();
        let ims = read_images_txt("1 1 0 0 0 0 0 0 2 a.jpg\n\n", "images.txt").unwrap();
        let m = ColmapModel {
            cameras: cams.clone(),
            images: ims,
            points: vec![],
        };
        let e = m
            .validate("cameras.txt", "images.txt", "points3D.txt")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("images.txt") && e.contains("unknown camera id 2"),
            "{e}"
        );
        let ims = read_images_txt(
            "1 1 0 0 0 0 0 0 1 a.jpg\n\n2 1 0 0 0 0 0 0 1 a.jpg\n\n",
            "images.txt",
        )
        .unwrap();
        let m = ColmapModel {
            cameras: cams.clone(),
            images: ims.clone(),
            points: vec![],
        };
        let e = m
            .validate("cameras.txt", "images.txt", "points3D.txt")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("duplicate image name 'a.jpg'") && e.contains("line 3"),
            "{e}"
        );
        let ims = vec![ims[0].clone()];
        let pts = read_points3d_txt("1 0 0 0 1 1 1 0 9 0\n", "points3D.txt").unwrap();
        let m = ColmapModel {
            cameras: cams,
            images: ims,
            points: pts,
        };
        let e = m
            .validate("cameras.txt", "images.txt", "points3D.txt")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("points3D.txt") && e.contains("unknown image id 9"),
            "{e}"
        );
    }
}
