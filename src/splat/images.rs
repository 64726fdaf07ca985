//! Training images: decoded, resized to the camera's (downscaled) size, stored planar RGB f32
//! in [0, 1] — the layout the renderer and the loss use.
//!
//! Invariant: `data.len() == 3 * width * height`.

use super::SplatError;
use super::camera::Camera;
use crate::scene::{Dataset, View};

/// A planar RGB image.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl Image {
    /// From an 8-bit RGB image.
    pub fn from_rgb8(img: &image::RgbImage) -> Image {
        let (w, h) = img.dimensions();
        let n = (w * h) as usize;
        let mut data = vec![0.0; 3 * n];
        for (i, p) in img.pixels().enumerate() {
            for c in 0..3 {
                data[c * n + i] = p[c] as f32 / 255.0;
            }
        }
        Image {
            width: w,
            height: h,
            data,
        }
    }

    /// Planar floats (≥ 3 planes; extra planes ignored) to RGBA8 with the given alpha plane.
    pub fn planar_to_rgba8(
        data: &[f32],
        width: u32,
        height: u32,
        alpha: Option<&[f32]>,
    ) -> image::RgbaImage {
        let n = (width * height) as usize;
        let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
        image::RgbaImage::from_fn(width, height, |x, y| {
            let i = (y * width + x) as usize;
            let a = alpha.map(|a| q(a[i])).unwrap_or(255);
            image::Rgba([q(data[i]), q(data[n + i]), q(data[2 * n + i]), a])
        })
    }
}

/// Load the image of `view` (from `ds.image_path`), undistorted to the pinhole model when the
/// camera has lens distortion, resized to the size of `Camera::from_view(view, downscale)`.
pub fn load_view_image(ds: &Dataset, view: &View, downscale: u32) -> Result<Image, SplatError> {
    let path = ds.image_path(view);
    let file = path.display().to_string();
    let rgb = crate::scene::decode_image(&path, &view.name).map_err(|e| SplatError::Image {
        file: file.clone(),
        message: e.to_string(),
    })?;
    let (w, h) = rgb.dimensions();
    if (w, h) != (view.intrinsics.width, view.intrinsics.height) {
        return Err(SplatError::Image {
            file,
            message: format!(
                "image is {w}×{h} but the camera says {}×{}",
                view.intrinsics.width, view.intrinsics.height
            ),
        });
    }
    let rgb = if view.intrinsics.distortion.is_none() {
        rgb
    } else {
        crate::scene::undistort(&rgb, &view.intrinsics).0
    };
    let cam = Camera::from_view(view, downscale);
    let rgb = if (w, h) == (cam.width, cam.height) {
        rgb
    } else {
        image::imageops::resize(
            &rgb,
            cam.width,
            cam.height,
            image::imageops::FilterType::Triangle,
        )
    };
    Ok(Image::from_rgb8(&rgb))
}

/// Load every view's image (in parallel over a few threads).
pub fn load_dataset_images(ds: &Dataset, downscale: u32) -> Result<Vec<Image>, SplatError> {
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2)
        .min(8);
    let views = &ds.views;
    let chunk = views.len().div_ceil(threads).max(1);
    let parts: Vec<Result<Vec<Image>, SplatError>> = std::thread::scope(|s| {
        let hs: Vec<_> = views
            .chunks(chunk)
            .map(|vs| {
                s.spawn(move || {
                    vs.iter()
                        .map(|v| load_view_image(ds, v, downscale))
                        .collect()
                })
            })
            .collect();
        hs.into_iter()
            .map(|h| h.join().expect("image loader thread"))
            .collect()
    });
    let mut out = Vec::with_capacity(views.len());
    for p in parts {
        out.extend(p?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn planar_rgba_round_trip_keeps_pixels() {
        let img =
            image::RgbImage::from_fn(5, 3, |x, y| image::Rgb([(x * 40) as u8, (y * 80) as u8, 7]));
        let p = Image::from_rgb8(&img);
        assert_eq!(p.data.len(), 45);
        let back = Image::planar_to_rgba8(&p.data, 5, 3, None);
        for (a, b) in img.pixels().zip(back.pixels()) {
            assert_eq!([a[0], a[1], a[2], 255], b.0);
        }
    }

    #[test]
    fn load_view_image_reports_missing_file() {
        let view = View {
            name: "nope.png".into(),
            intrinsics: crate::scene::Intrinsics {
                width: 4,
                height: 4,
                fx: 4.0,
                fy: 4.0,
                cx: 2.0,
                cy: 2.0,
                distortion: crate::scene::Distortion::None,
            },
            pose: crate::scene::Pose {
                rotation: glam::DQuat::IDENTITY,
                translation: glam::DVec3::ZERO,
            },
        };
        let ds = Dataset {
            root: "/nonexistent".into(),
            format: crate::scene::PoseFormat::Transforms,
            views: vec![view.clone()],
            points: vec![],
            warnings: vec![],
        };
        let err = load_view_image(&ds, &view, 1).unwrap_err();
        assert!(err.to_string().contains("nope.png"), "{err}");
    }
}
