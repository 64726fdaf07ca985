//! The CPU ray tracer and the camera path. One primary ray through each pixel centre gives the
//! colour (Lambert from a ceiling point light with a hard shadow, an ambient and a camera
//! fill term, a Blinn–Phong highlight, procedural textures), the z-depth and the object and
//! part ids of the first surface hit. It shares no code with the splat engine.
//!
//! Invariants: pixel `(x, y)` looks along the ray through image point `(x + 0.5, y + 0.5)`
//! (COLMAP's convention: the top-left pixel's centre is at (0.5, 0.5)); the camera is a
//! distortion-free pinhole in the OpenCV frame (x right, y down, z forward); depth is the
//! camera-space z of the hit, 0 where the ray leaves the room; id 0 means no hit; output is a
//! pure function of the scene and the view, so any thread split gives the same bytes.

use glam::{DMat3, DQuat, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::scene::{Accel, ObjectKind, SynthScene};
use crate::scene::{Distortion, Intrinsics, Pose, View};

/// One rendered view.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// sRGB, 3 bytes per pixel, row-major.
    pub rgb: Vec<u8>,
    /// Camera-space z in metres, 0 for no hit.
    pub depth: Vec<f32>,
    /// Object id per pixel (0 = none).
    pub object: Vec<u32>,
    /// Global part id per pixel (0 = none).
    pub part: Vec<u32>,
}

/// Pinhole intrinsics with horizontal field of view `hfov_deg` and the principal point at the
/// image centre.
pub fn intrinsics(width: u32, height: u32, hfov_deg: f64) -> Intrinsics {
    let fx = 0.5 * width as f64 / (0.5 * hfov_deg.to_radians()).tan();
    Intrinsics {
        width,
        height,
        fx,
        fy: fx,
        cx: 0.5 * width as f64,
        cy: 0.5 * height as f64,
        distortion: Distortion::None,
    }
}

/// World-to-camera pose of a camera at `eye` looking at `target` with +z world up.
pub fn look_at(eye: DVec3, target: DVec3) -> Pose {
    let f = (target - eye).normalize();
    let mut r = f.cross(DVec3::Z);
    if r.length_squared() < 1e-12 {
        // Looking straight up or down: any right vector orthogonal to f will do.
        r = DVec3::X;
    }
    let r = r.normalize();
    let d = f.cross(r);
    // Rows of the world-to-camera rotation are the camera axes in world coordinates.
    let rot = DMat3::from_cols(r, d, f).transpose();
    let q = DQuat::from_mat3(&rot).normalize();
    Pose {
        rotation: q,
        translation: -(q * eye),
    }
}

/// The world ray through pixel centre `(x + 0.5, y + 0.5)`: origin and a direction scaled so
/// that its camera-space z is 1 (so the hit parameter equals the depth).
pub fn pixel_ray(intr: &Intrinsics, pose: &Pose, x: f64, y: f64) -> (DVec3, DVec3) {
    let dc = DVec3::new(
        (x + 0.5 - intr.cx) / intr.fx,
        (y + 0.5 - intr.cy) / intr.fy,
        1.0,
    );
    let inv = pose.rotation.inverse();
    (pose.center(), inv * dc)
}

/// Render one view.
pub fn render(scene: &SynthScene, accel: &Accel, view: &View) -> Frame {
    let intr = &view.intrinsics;
    let (w, h) = (intr.width as usize, intr.height as usize);
    let n = w * h;
    let mut f = Frame {
        width: intr.width,
        height: intr.height,
        rgb: vec![0; 3 * n],
        depth: vec![0.0; n],
        object: vec![0; n],
        part: vec![0; n],
    };
    let offsets = scene.part_offsets();
    let eye = view.pose.center();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let (o, d) = pixel_ray(intr, &view.pose, x as f64, y as f64);
            let c = match scene.trace(accel, o, d, 1e-6, 1e6) {
                Some(hit) => {
                    f.depth[i] = hit.t as f32;
                    f.object[i] = hit.object as u32 + 1;
                    f.part[i] = offsets[hit.object] + hit.part as u32;
                    shade(scene, accel, &hit, eye)
                }
                None => [0.92, 0.93, 0.95],
            };
            for (dst, v) in f.rgb[3 * i..3 * i + 3].iter_mut().zip(c) {
                *dst = (v.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8;
            }
        }
    }
    f
}

fn shade(scene: &SynthScene, accel: &Accel, hit: &super::scene::Hit, eye: DVec3) -> [f64; 3] {
    let albedo = scene.albedo(hit);
    let gloss = scene.objects[hit.object].parts[hit.part].gloss;
    let n = hit.normal;
    let p = hit.point + n * 1e-5;
    let to_light = scene.light - p;
    let dist2 = to_light.length_squared();
    let l = to_light / dist2.sqrt();
    let v = (eye - hit.point).normalize();
    let lit = !scene.occluded(accel, p, to_light, 1e-6, 1.0 - 1e-6);
    let diffuse = if lit {
        n.dot(l).max(0.0) * 2.2 / (1.0 + 0.25 * dist2)
    } else {
        0.0
    };
    let fill = 0.25 * n.dot(v).abs();
    let spec = if lit && gloss > 0.0 {
        let hv = (l + v).normalize();
        0.6 * gloss * n.dot(hv).max(0.0).powi(40)
    } else {
        0.0
    };
    albedo.map(|a| a * (0.18 + fill + diffuse) + spec)
}

/// The camera path: two thirds on an elliptic orbit near the walls looking across the room,
/// the rest from inside the room looking outwards and down. Views are named
/// `frame_NNNNN.png`; no camera starts inside an object.
pub fn camera_path(scene: &SynthScene, n: usize, width: u32, height: u32, seed: u64) -> Vec<View> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xC0FF_EE00_D15E_A5E5);
    let intr = intrinsics(width, height, 70.0);
    let c = DVec3::new(0.5 * scene.size.x, 0.5 * scene.size.y, 0.0);
    let (rx, ry) = (0.5 * scene.size.x - 0.45, 0.5 * scene.size.y - 0.45);
    let n_orbit = (2 * n).div_ceil(3);
    let free = |eye: DVec3| {
        scene
            .objects
            .iter()
            .all(|o| o.kind == ObjectKind::Structure || !o.obb().contains(eye, 0.2))
    };
    let mut views = Vec::with_capacity(n);
    for k in 0..n {
        let mut pose = None;
        for attempt in 0..40 {
            let (eye, target) = if k < n_orbit {
                let th = std::f64::consts::TAU * k as f64 / n_orbit as f64
                    + rng.random_range(-0.05..0.05);
                let h = 1.9 + 0.4 * ((k % 3) as f64 / 2.0) + 0.02 * attempt as f64;
                let dir = DVec3::new(th.cos() * rx, th.sin() * ry, 0.0);
                (c + dir + DVec3::Z * h, c - 0.3 * dir + DVec3::Z * 0.45)
            } else {
                let eye = c + DVec3::new(
                    rng.random_range(-0.25..0.25) * scene.size.x,
                    rng.random_range(-0.25..0.25) * scene.size.y,
                    rng.random_range(1.3..1.7),
                );
                let a = rng.random_range(0.0..std::f64::consts::TAU);
                let pitch: f64 = rng.random_range(20f64..35.0).to_radians();
                (eye, eye + DVec3::new(a.cos(), a.sin(), -pitch.tan()))
            };
            if free(eye) {
                pose = Some(look_at(eye, target));
                break;
            }
        }
        // Fall back to looking down from the room centre under the lamp (always free).
        let pose =
            pose.unwrap_or_else(|| look_at(c + DVec3::Z * 2.5, c + DVec3::new(0.01, 0.0, 0.0)));
        views.push(View {
            name: format!("frame_{k:05}.png"),
            intrinsics: intr,
            pose,
        });
    }
    views
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_puts_target_on_optical_axis() {
        let eye = DVec3::new(1.0, 2.0, 1.5);
        let target = DVec3::new(3.0, -1.0, 0.2);
        let p = look_at(eye, target);
        let t = p.rotation * target + p.translation;
        assert!(t.x.abs() < 1e-9 && t.y.abs() < 1e-9 && t.z > 0.0, "{t}");
        assert!((p.center() - eye).length() < 1e-9);
        // World up projects to image up (negative camera y).
        let up = p.rotation * DVec3::Z;
        assert!(up.y < 0.0);
    }

    #[test]
    fn pixel_ray_centre_pixel_is_forward() {
        let intr = intrinsics(4, 2, 90.0);
        let pose = look_at(DVec3::ZERO, DVec3::X);
        // The principal point (2, 1) sits on the corner of pixels; pixel (1.5, 0.5) + 0.5 hits it.
        let (_, d) = pixel_ray(&intr, &pose, 1.5, 0.5);
        assert!((d - DVec3::X).length() < 1e-9, "{d}");
        assert!((intr.fx - 2.0).abs() < 1e-12);
    }
}
