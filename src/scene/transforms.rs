//! `transforms.json` in the nerfstudio / instant-ngp / Blender dialects: reader and writer.
//!
//! Intrinsics come from `fl_x fl_y cx cy w h` or from `camera_angle_x` (+ optional
//! `camera_angle_y`), with OpenCV distortion `k1 k2 p1 p2`; every one of them may be overridden
//! per frame. `transform_matrix` is camera-to-world in OpenGL axes (x right, y up, z backwards)
//! and is converted here, once, to the crate's OpenCV world-to-camera [`Pose`]
//! (`R_w2c = (R_c2w · diag(1, -1, -1))ᵀ`, `t = -R_w2c · centre`).
//!
//! Invariants: every field has the right JSON type or the file is refused naming the frame
//! index and the field; every rotation block is orthonormal with determinant +1 within
//! [`ROTATION_TOLERANCE`]; frames keep their file order. `file_path` is relative to the json's
//! folder, may start with `./` and may lack an extension (Blender); paths that are absolute or
//! climb out of the dataset root are refused. Keys we do not use (`aabb_scale`, `sharpness`,
//! `scale`, `offset`, `applied_transform`, ...) are ignored.

use std::path::Path;

use glam::{DMat3, DQuat, DVec3};
use serde_json::{Map, Value};

use super::types::{Dataset, Distortion, Intrinsics, Pose, SceneError};

/// Largest deviation of `RᵀR` from identity, and of `det R` from 1, that is accepted.
pub const ROTATION_TOLERANCE: f64 = 1e-3;

/// Intrinsics of one frame as far as the file gives them; completed by [`Self::resolve`] once
/// the image size is known (files without `w`/`h` take the image's size).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameCamera {
    pub width: Option<u32>,
    pub height: Option<u32>,
    pub fl_x: Option<f64>,
    pub fl_y: Option<f64>,
    pub cx: Option<f64>,
    pub cy: Option<f64>,
    pub camera_angle_x: Option<f64>,
    pub camera_angle_y: Option<f64>,
    pub distortion: Distortion,
}

/// One frame: where its image is (as written), its intrinsics and its pose.
#[derive(Debug, Clone, PartialEq)]
pub struct TransformsFrame {
    /// Index in the `frames` array.
    pub index: usize,
    pub file_path: String,
    pub camera: FrameCamera,
    /// World-to-camera, OpenCV axes.
    pub pose: Pose,
}

impl Default for FrameCamera {
    fn default() -> Self {
        FrameCamera {
            width: None,
            height: None,
            fl_x: None,
            fl_y: None,
            cx: None,
            cy: None,
            camera_angle_x: None,
            camera_angle_y: None,
            distortion: Distortion::None,
        }
    }
}

impl FrameCamera {
    /// Complete the intrinsics for an image of `image_size`. `file`/`index` locate errors.
    pub fn resolve(
        &self,
        image_size: (u32, u32),
        file: &str,
        index: usize,
    ) -> Result<Intrinsics, SceneError> {
        let loc = format!("frame {index}");
        let width = self.width.unwrap_or(image_size.0);
        let height = self.height.unwrap_or(image_size.1);
        let fx = match (self.fl_x, self.camera_angle_x) {
            (Some(f), _) => f,
            (None, Some(a)) => 0.5 * width as f64 / (0.5 * a).tan(),
            (None, None) => {
                return Err(SceneError::malformed(
                    file,
                    loc,
                    "no focal length: give fl_x or camera_angle_x",
                ));
            }
        };
        let fy = match (self.fl_y, self.camera_angle_y) {
            (Some(f), _) => f,
            (None, Some(a)) => 0.5 * height as f64 / (0.5 * a).tan(),
            (None, None) => fx,
        };
        if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
            return Err(SceneError::malformed(
                file,
                loc,
                format!("focal length must be positive and finite, got fl_x={fx} fl_y={fy}"),
            ));
        }
        Ok(Intrinsics {
            width,
            height,
            fx,
            fy,
            cx: self.cx.unwrap_or(width as f64 / 2.0),
            cy: self.cy.unwrap_or(height as f64 / 2.0),
            distortion: self.distortion,
        })
    }
}

/// Field access with type errors that name the frame (or the top level) and the field.
struct Fields<'a> {
    obj: &'a Map<String, Value>,
    file: &'a str,
    place: String,
}

impl Fields<'_> {
    fn err(&self, field: &str, message: impl std::fmt::Display) -> SceneError {
        SceneError::malformed(
            self.file,
            format!("{}, field '{field}'", self.place),
            message.to_string(),
        )
    }

    fn number(&self, key: &str) -> Result<Option<f64>, SceneError> {
        match self.obj.get(key) {
            None => Ok(None),
            Some(Value::Number(n)) => match n.as_f64() {
                Some(v) if v.is_finite() => Ok(Some(v)),
                _ => Err(self.err(key, format!("number {n} is not a finite float"))),
            },
            Some(v) => Err(self.err(key, format!("expected a number, found {}", type_name(v)))),
        }
    }

    fn size(&self, key: &str) -> Result<Option<u32>, SceneError> {
        match self.number(key)? {
            None => Ok(None),
            Some(v) if (1.0..=65536.0).contains(&v) && v.fract() == 0.0 => Ok(Some(v as u32)),
            Some(v) => Err(self.err(
                key,
                format!("image size {v} is not a positive whole number of pixels"),
            )),
        }
    }

    fn string(&self, key: &str) -> Result<Option<&str>, SceneError> {
        match self.obj.get(key) {
            None => Ok(None),
            Some(Value::String(s)) => Ok(Some(s)),
            Some(v) => Err(self.err(key, format!("expected a string, found {}", type_name(v)))),
        }
    }

    fn boolean(&self, key: &str) -> Result<Option<bool>, SceneError> {
        match self.obj.get(key) {
            None => Ok(None),
            Some(Value::Bool(b)) => Ok(Some(*b)),
            Some(v) => Err(self.err(
                key,
                format!("expected true or false, found {}", type_name(v)),
            )),
        }
    }

    /// Read every intrinsic key present here on top of `base`.
    fn camera(&self, base: &FrameCamera) -> Result<FrameCamera, SceneError> {
        if let Some(m) = self.string("camera_model")?
            && !matches!(
                m,
                "OPENCV" | "PINHOLE" | "SIMPLE_PINHOLE" | "SIMPLE_RADIAL" | "RADIAL"
            )
        {
            return Err(self.err(
                "camera_model",
                format!("camera model '{m}' is not supported (OPENCV or PINHOLE)"),
            ));
        }
        if self.boolean("is_fisheye")? == Some(true) {
            return Err(self.err("is_fisheye", "fisheye cameras are not supported"));
        }
        for k in ["k3", "k4"] {
            if let Some(v) = self.number(k)?
                && v != 0.0
            {
                return Err(self.err(
                    k,
                    format!("{k}={v}: only k1 k2 p1 p2 distortion is supported"),
                ));
            }
        }
        let mut c = *base;
        macro_rules! over {
            ($($f:ident),*) => { $( if let Some(v) = self.number(stringify!($f))? { c.$f = Some(v); } )* };
        }
        over!(fl_x, fl_y, cx, cy, camera_angle_x, camera_angle_y);
        if let Some(w) = self.size("w")? {
            c.width = Some(w);
        }
        if let Some(h) = self.size("h")? {
            c.height = Some(h);
        }
        let (mut k1, mut k2, mut p1, mut p2) = match base.distortion {
            Distortion::None => (0.0, 0.0, 0.0, 0.0),
            Distortion::Radial { k1, k2 } => (k1, k2, 0.0, 0.0),
            Distortion::OpenCv { k1, k2, p1, p2 } => (k1, k2, p1, p2),
        };
        let mut any = false;
        for (key, slot) in [
            ("k1", &mut k1),
            ("k2", &mut k2),
            ("p1", &mut p1),
            ("p2", &mut p2),
        ] {
            if let Some(v) = self.number(key)? {
                *slot = v;
                any = true;
            }
        }
        if any {
            c.distortion = if k1 == 0.0 && k2 == 0.0 && p1 == 0.0 && p2 == 0.0 {
                Distortion::None
            } else {
                Distortion::OpenCv { k1, k2, p1, p2 }
            };
        }
        Ok(c)
    }
}

fn type_name(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// Convert an OpenGL camera-to-world matrix (rows) into an OpenCV world-to-camera pose, checking
/// that the rotation block is proper.
pub fn pose_from_c2w_opengl(
    m: &[[f64; 4]; 4],
    fail: &dyn Fn(String) -> SceneError,
) -> Result<Pose, SceneError> {
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err(fail("transform_matrix has a non-finite entry".into()));
    }
    let bottom = m[3];
    if (bottom[0].abs() + bottom[1].abs() + bottom[2].abs() + (bottom[3] - 1.0).abs())
        > ROTATION_TOLERANCE
    {
        return Err(fail(format!(
            "transform_matrix bottom row is {bottom:?}, not [0, 0, 0, 1]"
        )));
    }
    // glam matrices are column-major: column j = (m[0][j], m[1][j], m[2][j]).
    let col = |j: usize| DVec3::new(m[0][j], m[1][j], m[2][j]);
    let r_c2w_gl = DMat3::from_cols(col(0), col(1), col(2));
    let centre = col(3);
    let rtr = r_c2w_gl.transpose() * r_c2w_gl;
    let mut dev = 0.0f64;
    for j in 0..3 {
        let e = rtr.col(j) - DMat3::IDENTITY.col(j);
        dev = dev.max(e.abs().max_element());
    }
    let det = r_c2w_gl.determinant();
    if dev > ROTATION_TOLERANCE || (det - 1.0).abs() > ROTATION_TOLERANCE {
        return Err(fail(format!(
            "rotation block of transform_matrix is not a rotation (max |RᵀR − I| = {dev:.3e}, det = {det:.6}; tolerance {ROTATION_TOLERANCE})"
        )));
    }
    // OpenGL camera axes (x right, y up, z back) to OpenCV (x right, y down, z forward).
    let r_c2w_cv = DMat3::from_cols(r_c2w_gl.col(0), -r_c2w_gl.col(1), -r_c2w_gl.col(2));
    let r_w2c = r_c2w_cv.transpose();
    let rotation = DQuat::from_mat3(&r_w2c).normalize();
    let translation = -(rotation * centre);
    Ok(Pose {
        rotation,
        translation,
    })
}

/// The inverse of [`pose_from_c2w_opengl`]: rows of the OpenGL camera-to-world matrix.
pub fn c2w_opengl_from_pose(pose: &Pose) -> [[f64; 4]; 4] {
    let r_c2w_cv = DMat3::from_quat(pose.rotation).transpose();
    let c = pose.center();
    let gl = DMat3::from_cols(r_c2w_cv.col(0), -r_c2w_cv.col(1), -r_c2w_cv.col(2));
    let mut out = [[0.0; 4]; 4];
    for (i, row) in out.iter_mut().enumerate().take(3) {
        for (j, r) in row.iter_mut().take(3).enumerate() {
            *r = gl.col(j)[i];
        }
        row[3] = c[i];
    }
    out[3] = [0.0, 0.0, 0.0, 1.0];
    out
}

fn read_matrix(f: &Fields<'_>) -> Result<[[f64; 4]; 4], SceneError> {
    let key = "transform_matrix";
    let rows = match f.obj.get(key) {
        None => return Err(f.err(key, "missing")),
        Some(Value::Array(rows)) => rows,
        Some(v) => {
            return Err(f.err(
                key,
                format!("expected a 4x4 array of numbers, found {}", type_name(v)),
            ));
        }
    };
    if rows.len() != 4 && rows.len() != 3 {
        return Err(f.err(key, format!("expected 4 rows (or 3), found {}", rows.len())));
    }
    let mut m = [
        [0.0, 0.0, 0.0, 0.0],
        [0.0; 4],
        [0.0; 4],
        [0.0, 0.0, 0.0, 1.0],
    ];
    for (i, row) in rows.iter().enumerate() {
        let Value::Array(vals) = row else {
            return Err(f.err(
                key,
                format!(
                    "row {i} is {}, expected an array of 4 numbers",
                    type_name(row)
                ),
            ));
        };
        if vals.len() != 4 {
            return Err(f.err(
                key,
                format!("row {i} has {} entries, expected 4", vals.len()),
            ));
        }
        for (j, v) in vals.iter().enumerate() {
            m[i][j] = v.as_f64().ok_or_else(|| {
                f.err(
                    key,
                    format!("entry [{i}][{j}] is {}, expected a number", type_name(v)),
                )
            })?;
        }
    }
    Ok(m)
}

/// Parse a `transforms.json` text. `file` is the name used in errors.
pub fn parse_transforms(text: &str, file: &str) -> Result<Vec<TransformsFrame>, SceneError> {
    let root: Value = serde_json::from_str(text).map_err(|e| {
        SceneError::malformed(
            file,
            format!("line {} column {}", e.line(), e.column()),
            format!("invalid JSON: {e}"),
        )
    })?;
    let Value::Object(top) = &root else {
        return Err(SceneError::malformed(
            file,
            "top level",
            format!("expected a JSON object, found {}", type_name(&root)),
        ));
    };
    let top_fields = Fields {
        obj: top,
        file,
        place: "top level".into(),
    };
    let base = top_fields.camera(&FrameCamera::default())?;
    let frames = match top.get("frames") {
        None => return Err(top_fields.err("frames", "missing")),
        Some(Value::Array(a)) => a,
        Some(v) => {
            return Err(top_fields.err(
                "frames",
                format!("expected an array, found {}", type_name(v)),
            ));
        }
    };
    let mut out = Vec::with_capacity(frames.len());
    for (index, fr) in frames.iter().enumerate() {
        let Value::Object(obj) = fr else {
            return Err(SceneError::malformed(
                file,
                format!("frame {index}"),
                format!("expected an object, found {}", type_name(fr)),
            ));
        };
        let f = Fields {
            obj,
            file,
            place: format!("frame {index}"),
        };
        let file_path = f
            .string("file_path")?
            .ok_or_else(|| f.err("file_path", "missing"))?
            .to_string();
        let camera = f.camera(&base)?;
        let m = read_matrix(&f)?;
        let pose = pose_from_c2w_opengl(&m, &|msg| f.err("transform_matrix", msg))?;
        out.push(TransformsFrame {
            index,
            file_path,
            camera,
            pose,
        });
    }
    Ok(out)
}

/// Normalise a relative path lexically (`.` dropped, `..` folded). `None` when it is absolute or
/// climbs above its start.
pub(crate) fn normalize_rel(path: &str) -> Option<String> {
    if path.starts_with('/') || path.starts_with('\\') || path.get(1..2) == Some(":") {
        return None;
    }
    let mut parts: Vec<&str> = Vec::new();
    for c in path.split(['/', '\\']) {
        match c {
            "" | "." => {}
            ".." => {
                parts.pop()?;
            }
            c => parts.push(c),
        }
    }
    if parts.is_empty() {
        return None;
    }
    Some(parts.join("/"))
}

/// Extensions tried, in order, for a `file_path` without one (Blender writes `./train/r_0`).
pub const GUESSED_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg", "PNG", "JPG", "JPEG"];

/// Resolve a frame's `file_path` against the json's folder `json_dir` (relative to `root`).
/// Returns the image path relative to `root` (with `/`), and whether the file exists.
pub(crate) fn resolve_file_path(
    root: &Path,
    json_dir: &str,
    file_path: &str,
    file: &str,
    index: usize,
) -> Result<(String, bool), SceneError> {
    let joined = if json_dir.is_empty() {
        file_path.to_string()
    } else {
        format!("{json_dir}/{file_path}")
    };
    let rel = normalize_rel(&joined).ok_or_else(|| {
        SceneError::malformed(
            file,
            format!("frame {index}, field 'file_path'"),
            format!("'{file_path}' is absolute, empty or leaves the dataset folder"),
        )
    })?;
    if root.join(&rel).is_file() {
        return Ok((rel, true));
    }
    for ext in GUESSED_EXTENSIONS {
        let cand = format!("{rel}.{ext}");
        if root.join(&cand).is_file() {
            return Ok((cand, true));
        }
    }
    Ok((rel, false))
}

/// Write `path` as a nerfstudio-style `transforms.json`: shared intrinsics at the top level
/// when every view has the same ones, else per frame; `file_path` is `images/<name>`, so the
/// file belongs in the dataset root.
pub fn write_transforms(path: &Path, dataset: &Dataset) -> Result<(), SceneError> {
    fn put_camera(obj: &mut Map<String, Value>, k: &Intrinsics) {
        let num = |v: f64| Value::from(v);
        obj.insert(
            "camera_model".into(),
            Value::from(if k.distortion.is_none() {
                "PINHOLE"
            } else {
                "OPENCV"
            }),
        );
        obj.insert("fl_x".into(), num(k.fx));
        obj.insert("fl_y".into(), num(k.fy));
        obj.insert("cx".into(), num(k.cx));
        obj.insert("cy".into(), num(k.cy));
        obj.insert("w".into(), Value::from(k.width));
        obj.insert("h".into(), Value::from(k.height));
        let (k1, k2, p1, p2) = match k.distortion {
            Distortion::None => (0.0, 0.0, 0.0, 0.0),
            Distortion::Radial { k1, k2 } => (k1, k2, 0.0, 0.0),
            Distortion::OpenCv { k1, k2, p1, p2 } => (k1, k2, p1, p2),
        };
        for (key, v) in [("k1", k1), ("k2", k2), ("p1", p1), ("p2", p2)] {
            obj.insert(key.into(), num(v));
        }
    }
    let shared = dataset
        .views
        .first()
        .map(|v| v.intrinsics)
        .filter(|k0| dataset.views.iter().all(|v| v.intrinsics == *k0));
    let mut top = Map::new();
    if let Some(k) = &shared {
        put_camera(&mut top, k);
    }
    let frames: Vec<Value> = dataset
        .views
        .iter()
        .map(|v| {
            let mut f = Map::new();
            let fp = normalize_rel(&format!("images/{}", v.name))
                .unwrap_or_else(|| format!("images/{}", v.name));
            f.insert("file_path".into(), Value::from(fp));
            if shared.is_none() {
                put_camera(&mut f, &v.intrinsics);
            }
            let m = c2w_opengl_from_pose(&v.pose);
            f.insert(
                "transform_matrix".into(),
                Value::from(m.iter().map(|r| r.to_vec()).collect::<Vec<_>>()),
            );
            Value::Object(f)
        })
        .collect();
    top.insert("frames".into(), Value::Array(frames));
    let text =
        serde_json::to_string_pretty(&Value::Object(top)).expect("a JSON value always serialises");
    std::fs::write(path, text).map_err(|source| SceneError::Io {
        file: path.display().to_string(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const IDENTITY_GL: &str = "[[1,0,0,1],[0,1,0,2],[0,0,1,3],[0,0,0,1]]";

    fn doc(frame_extra: &str, top_extra: &str) -> String {
        format!(
            r#"{{"fl_x": 100, "w": 64, "h": 48{top_extra}, "frames": [{{"file_path": "./images/a.png", "transform_matrix": {IDENTITY_GL}{frame_extra}}}]}}"#
        )
    }

    #[test]
    fn identity_opengl_camera_becomes_flipped_opencv_pose() {
        let fr = parse_transforms(&doc("", ""), "transforms.json").unwrap();
        let p = fr[0].pose;
        // An OpenGL camera at (1,2,3) looking down -z: in OpenCV terms it looks along world -z
        // with image-down = world -y.
        assert!((p.center() - DVec3::new(1.0, 2.0, 3.0)).length() < 1e-12);
        let fwd = p.rotation.inverse() * DVec3::Z;
        let down = p.rotation.inverse() * DVec3::Y;
        assert!((fwd - DVec3::new(0.0, 0.0, -1.0)).length() < 1e-12);
        assert!((down - DVec3::new(0.0, -1.0, 0.0)).length() < 1e-12);
        // A point in front of the camera has positive depth.
        let pc = p.rotation * DVec3::new(1.0, 2.0, 0.0) + p.translation;
        assert!(pc.z > 0.0);
    }

    #[test]
    fn c2w_round_trips_through_pose() {
        let q = DQuat::from_euler(glam::EulerRot::XYZ, 0.3, -1.1, 2.0);
        let pose = Pose {
            rotation: q,
            translation: DVec3::new(0.4, -2.0, 5.0),
        };
        let m = c2w_opengl_from_pose(&pose);
        let back = pose_from_c2w_opengl(&m, &|m| SceneError::malformed("x", "y", m)).unwrap();
        assert!(back.rotation.dot(q).abs() > 1.0 - 1e-12);
        assert!((back.translation - pose.translation).length() < 1e-12);
    }

    #[test]
    fn intrinsics_resolve_from_angles_defaults_and_overrides() {
        let text = r#"{"camera_angle_x": 1.0, "k1": 0.1, "frames": [
            {"file_path": "a", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]},
            {"file_path": "b", "fl_x": 50, "cx": 10, "w": 40, "h": 30, "p2": 0.5,
             "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,0]]}]}"#;
        let fr = parse_transforms(text, "t.json").unwrap();
        let k0 = fr[0].camera.resolve((800, 600), "t.json", 0).unwrap();
        assert_eq!((k0.width, k0.height), (800, 600));
        assert!((k0.fx - 400.0 / 0.5f64.tan()).abs() < 1e-9);
        assert_eq!(k0.fy, k0.fx);
        assert_eq!((k0.cx, k0.cy), (400.0, 300.0));
        assert_eq!(
            k0.distortion,
            Distortion::OpenCv {
                k1: 0.1,
                k2: 0.0,
                p1: 0.0,
                p2: 0.0
            }
        );
        let k1 = fr[1].camera.resolve((40, 30), "t.json", 1).unwrap();
        assert_eq!((k1.fx, k1.cx, k1.cy, k1.width), (50.0, 10.0, 15.0, 40));
        assert_eq!(
            k1.distortion,
            Distortion::OpenCv {
                k1: 0.1,
                k2: 0.0,
                p1: 0.0,
                p2: 0.5
            }
        );
        let none = parse_transforms(
            r#"{"frames":[{"file_path":"a","transform_matrix":[[1,0,0,0],[0,1,0,0],[0,0,1,0]]}]}"#,
            "t.json",
        )
        .unwrap();
        let e = none[0]
            .camera
            .resolve((4, 4), "t.json", 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("frame 0") && e.contains("fl_x"), "{e}");
    }

    #[test]
    fn wrong_field_types_name_frame_and_field() {
        let cases = [
            (doc(r#", "fl_x": "100""#, ""), "frame 0, field 'fl_x'"),
            (doc("", r#", "w": 64.5"#), "top level, field 'w'"),
            (doc(r#", "file_path": 3"#, ""), "field 'file_path'"),
            (doc(r#", "k1": null"#, ""), "field 'k1'"),
            (doc("", r#", "camera_model": "OPENCV_FISHEYE""#), "camera_model"),
            (doc("", r#", "k3": 0.2"#), "k3"),
            (r#"{"frames": {}}"#.to_string(), "field 'frames'"),
            (r#"[1]"#.to_string(), "top level"),
            (r#"{"frames": [1]}"#.to_string(), "frame 0"),
            (r#"{"frames": [{"file_path": "a", "transform_matrix": [[1,0,0],[0,1,0],[0,0,1]]}]}"#.to_string(), "row 0 has 3"),
            (r#"{"frames": [{"file_path": "a", "transform_matrix": [[1,0,0,"x"],[0,1,0,0],[0,0,1,0]]}]}"#.to_string(), "entry [0][3]"),
            (r#"{"frames": [{"file_path": "a"}]}"#.to_string(), "transform_matrix"),
            ("{\"frames\": [\n,]}".to_string(), "line 2"),
        ];
        for (text, want) in cases {
            let e = parse_transforms(&text, "transforms.json").unwrap_err();
            assert!(e.is_user_error());
            let s = e.to_string();
            assert!(
                s.contains("transforms.json") && s.contains(want),
                "{s} lacks {want}"
            );
        }
    }

    #[test]
    fn improper_rotations_are_refused() {
        let scaled = r#"{"fl_x":1,"frames":[{"file_path":"a","transform_matrix":[[1.1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}"#;
        let e = parse_transforms(scaled, "t.json").unwrap_err().to_string();
        assert!(e.contains("frame 0") && e.contains("not a rotation"), "{e}");
        let mirror = r#"{"fl_x":1,"frames":[{"file_path":"a","transform_matrix":[[-1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}"#;
        let e = parse_transforms(mirror, "t.json").unwrap_err().to_string();
        assert!(e.contains("det = -1"), "{e}");
        let two = r#"{"fl_x":1,"frames":[{"file_path":"a","transform_matrix":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]},{"file_path":"b","transform_matrix":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0.5,0,1]]}]}"#;
        let e = parse_transforms(two, "t.json").unwrap_err().to_string();
        assert!(e.contains("frame 1") && e.contains("bottom row"), "{e}");
    }

    #[test]
    fn normalize_rel_folds_dots_and_refuses_escapes() {
        assert_eq!(
            normalize_rel("./images/a.jpg").as_deref(),
            Some("images/a.jpg")
        );
        assert_eq!(
            normalize_rel("images/../train/r_0").as_deref(),
            Some("train/r_0")
        );
        assert_eq!(normalize_rel("../x"), None);
        assert_eq!(normalize_rel("/etc/passwd"), None);
        assert_eq!(normalize_rel("C:/x"), None);
        assert_eq!(normalize_rel("."), None);
    }
}
