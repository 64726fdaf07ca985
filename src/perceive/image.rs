//! Image plumbing for the models: bilinear resampling straight into normalised CHW tensors,
//! bilinear upsampling of mask logits, masked square crops for CLIP, box drawing and JPEG data
//! URLs for the VLM.
//!
//! Invariants: sampling uses pixel centres (`align_corners = false`, as PyTorch's and OpenCV's
//! default bilinear), so resizing by an integer factor and back is exact on constant images and
//! a mask upsampled from logits lines up with the image it was predicted on.

use std::io::Cursor;

use base64::Engine as _;
use image::{Rgb, RgbImage};

use super::PerceiveError;
use super::post::Mask;

/// Sample positions and weights of one axis: output `i` reads source `i0`/`i1` with weight `t`.
fn axis_taps(src: usize, dst: usize) -> Vec<(usize, usize, f32)> {
    let scale = src as f32 / dst as f32;
    (0..dst)
        .map(|i| {
            let x = ((i as f32 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (x.floor() as usize).min(src - 1);
            let i1 = (i0 + 1).min(src - 1);
            (i0, i1, x - i0 as f32)
        })
        .collect()
}

/// Resize a region of `img` (`[x0, y0, x1, y1)`) to `out_w × out_h` and write it as CHW floats
/// `(v / 255 − mean) / std`.
pub fn to_chw_normalized(
    img: &RgbImage,
    region: [u32; 4],
    out_w: usize,
    out_h: usize,
    mean: [f32; 3],
    std: [f32; 3],
) -> Vec<f32> {
    let [rx0, ry0, rx1, ry1] = region;
    let (rw, rh) = ((rx1 - rx0).max(1) as usize, (ry1 - ry0).max(1) as usize);
    // Byte offsets of the two taps of every output column, and their weight.
    let xs: Vec<(usize, usize, f32)> = axis_taps(rw, out_w)
        .into_iter()
        .map(|(a, b, t)| ((a + rx0 as usize) * 3, (b + rx0 as usize) * 3, t))
        .collect();
    let ys = axis_taps(rh, out_h);
    let plane = out_w * out_h;
    let mut out = vec![0f32; 3 * plane];
    let raw = img.as_raw();
    let stride = img.width() as usize * 3;
    // (v / 255 − mean) / std = v · gain − bias
    let gain: [f32; 3] = std::array::from_fn(|c| 1.0 / (255.0 * std[c]));
    let bias: [f32; 3] = std::array::from_fn(|c| mean[c] / std[c]);
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    for (oy, (y0, y1, ty)) in ys.iter().enumerate() {
        let row0 = &raw[(y0 + ry0 as usize) * stride..(y0 + ry0 as usize + 1) * stride];
        let row1 = &raw[(y1 + ry0 as usize) * stride..(y1 + ry0 as usize + 1) * stride];
        let base = oy * out_w;
        for (ox, (a, bb, tx)) in xs.iter().enumerate() {
            let mut v = [0f32; 3];
            for (c, vc) in v.iter_mut().enumerate() {
                let (p00, p01) = (row0[a + c] as f32, row0[bb + c] as f32);
                let (p10, p11) = (row1[a + c] as f32, row1[bb + c] as f32);
                let top = p00 + (p01 - p00) * tx;
                let bot = p10 + (p11 - p10) * tx;
                *vc = (top + (bot - top) * ty) * gain[c] - bias[c];
            }
            r[base + ox] = v[0];
            g[base + ox] = v[1];
            b[base + ox] = v[2];
        }
    }
    out
}

/// Bilinear upsampling of a `sw × sh` logit map to `dw × dh`, thresholded at `threshold`.
pub fn upsample_threshold(
    src: &[f32],
    sw: usize,
    sh: usize,
    dw: usize,
    dh: usize,
    threshold: f32,
) -> Mask {
    upsample_threshold_window(src, sw, sh, dw, dh, threshold, [0, 0, dw, dh])
}

/// The window `[x0, y0, x1, y1)` of [`upsample_threshold`]'s result, computed alone.
pub fn upsample_threshold_window(
    src: &[f32],
    sw: usize,
    sh: usize,
    dw: usize,
    dh: usize,
    threshold: f32,
    win: [usize; 4],
) -> Mask {
    let xs = &axis_taps(sw, dw)[win[0]..win[2]];
    let ys = &axis_taps(sh, dh)[win[1]..win[3]];
    let dw = win[2] - win[0];
    let mut m = Mask::new(dw, win[3] - win[1]);
    for (oy, (y0, y1, ty)) in ys.iter().enumerate() {
        let r0 = &src[y0 * sw..(y0 + 1) * sw];
        let r1 = &src[y1 * sw..(y1 + 1) * sw];
        let row = &mut m.data[oy * dw..(oy + 1) * dw];
        for (ox, (x0, x1, tx)) in xs.iter().enumerate() {
            let top = r0[*x0] * (1.0 - tx) + r0[*x1] * tx;
            let bot = r1[*x0] * (1.0 - tx) + r1[*x1] * tx;
            row[ox] = top * (1.0 - ty) + bot * ty > threshold;
        }
    }
    m
}

/// Bilinear resize of an RGB image (used for the VLM and mask-resolution images).
pub fn resize_rgb(img: &RgbImage, w: u32, h: u32) -> RgbImage {
    if img.width() == w && img.height() == h {
        return img.clone();
    }
    let xs = axis_taps(img.width() as usize, w as usize);
    let ys = axis_taps(img.height() as usize, h as usize);
    let mut out = RgbImage::new(w, h);
    for (oy, (y0, y1, ty)) in ys.iter().enumerate() {
        for (ox, (x0, x1, tx)) in xs.iter().enumerate() {
            let p = |x: usize, y: usize| img.get_pixel(x as u32, y as u32).0;
            let (a, b, c, d) = (p(*x0, *y0), p(*x1, *y0), p(*x0, *y1), p(*x1, *y1));
            let mut v = [0u8; 3];
            for k in 0..3 {
                let top = a[k] as f32 * (1.0 - tx) + b[k] as f32 * tx;
                let bot = c[k] as f32 * (1.0 - tx) + d[k] as f32 * tx;
                v[k] = (top * (1.0 - ty) + bot * ty).round().clamp(0.0, 255.0) as u8;
            }
            out.put_pixel(ox as u32, oy as u32, Rgb(v));
        }
    }
    out
}

/// Size that fits `w × h` into a longest side of `max_side` (0 = unchanged), at least 1 px.
pub fn fit_within(w: u32, h: u32, max_side: u32) -> (u32, u32) {
    let long = w.max(h);
    if max_side == 0 || long <= max_side {
        return (w, h);
    }
    let s = max_side as f64 / long as f64;
    (
        ((w as f64 * s).round() as u32).max(1),
        ((h as f64 * s).round() as u32).max(1),
    )
}

/// LangSplat's per-mask CLIP input: pixels outside the mask blacked out, cropped to the mask's
/// box, zero-padded to a centred square. `mask` is in `img`'s frame at offset `(mx, my)`.
pub fn masked_square_crop(img: &RgbImage, mask: &Mask, mx: usize, my: usize) -> Option<RgbImage> {
    let b = mask.bbox()?;
    let (bx0, by0, bx1, by1) = (b[0] as usize, b[1] as usize, b[2] as usize, b[3] as usize);
    let (w, h) = (bx1 - bx0, by1 - by0);
    let side = w.max(h);
    let (ox, oy) = ((side - w) / 2, (side - h) / 2);
    let mut out = RgbImage::new(side as u32, side as u32);
    for y in by0..by1 {
        for x in bx0..bx1 {
            if mask.data[y * mask.w + x] {
                let (ix, iy) = ((x + mx) as u32, (y + my) as u32);
                if ix < img.width() && iy < img.height() {
                    out.put_pixel(
                        (x - bx0 + ox) as u32,
                        (y - by0 + oy) as u32,
                        *img.get_pixel(ix, iy),
                    );
                }
            }
        }
    }
    Some(out)
}

/// Crop `[x0, y0, x1, y1)` (clamped to the image; at least 1 px).
pub fn crop(img: &RgbImage, b: [f32; 4]) -> RgbImage {
    let x0 = (b[0].max(0.0) as u32).min(img.width() - 1);
    let y0 = (b[1].max(0.0) as u32).min(img.height() - 1);
    let x1 = (b[2].ceil() as u32).clamp(x0 + 1, img.width());
    let y1 = (b[3].ceil() as u32).clamp(y0 + 1, img.height());
    image::imageops::crop_imm(img, x0, y0, x1 - x0, y1 - y0).to_image()
}

/// Draw a rectangle outline of `thickness` pixels.
pub fn draw_box(img: &mut RgbImage, b: [f32; 4], color: [u8; 3], thickness: u32) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let x0 = (b[0] as i64).clamp(0, w - 1);
    let y0 = (b[1] as i64).clamp(0, h - 1);
    let x1 = (b[2] as i64 - 1).clamp(0, w - 1);
    let y1 = (b[3] as i64 - 1).clamp(0, h - 1);
    let t = thickness as i64;
    for y in y0..=y1 {
        for x in x0..=x1 {
            let edge = x - x0 < t || x1 - x < t || y - y0 < t || y1 - y < t;
            if edge {
                img.put_pixel(x as u32, y as u32, Rgb(color));
            }
        }
    }
}

/// `data:image/jpeg;base64,…` of the image, shrunk to `max_side` first.
pub fn jpeg_data_url(img: &RgbImage, max_side: u32) -> Result<String, PerceiveError> {
    let (w, h) = fit_within(img.width(), img.height(), max_side);
    let small = resize_rgb(img, w, h);
    let mut buf = Cursor::new(Vec::new());
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, 90)
        .encode_image(&small)
        .map_err(|e| PerceiveError::Model {
            model: "jpeg encoder".into(),
            message: e.to_string(),
        })?;
    Ok(format!(
        "data:image/jpeg;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(buf.into_inner())
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chw_normalization_of_constant_image_is_exact() {
        let img = RgbImage::from_pixel(7, 5, Rgb([255, 0, 51]));
        let t = to_chw_normalized(&img, [0, 0, 7, 5], 4, 3, [0.5, 0.0, 0.0], [0.5, 1.0, 0.1]);
        assert_eq!(t.len(), 3 * 12);
        assert!(t[..12].iter().all(|v| (*v - 1.0).abs() < 1e-6));
        assert!(t[12..24].iter().all(|v| v.abs() < 1e-6));
        assert!(t[24..].iter().all(|v| (*v - 2.0).abs() < 1e-5));
    }

    #[test]
    fn chw_region_reads_only_the_region() {
        let mut img = RgbImage::from_pixel(4, 4, Rgb([0, 0, 0]));
        img.put_pixel(3, 3, Rgb([255, 255, 255]));
        let t = to_chw_normalized(&img, [3, 3, 4, 4], 2, 2, [0.0; 3], [1.0; 3]);
        assert!(t.iter().all(|v| (*v - 1.0).abs() < 1e-6));
    }

    #[test]
    fn upsample_threshold_doubles_a_half_plane() {
        // Left column negative, right positive → left half false, right half true.
        let m = upsample_threshold(&[-1.0, 1.0, -1.0, 1.0], 2, 2, 4, 2, 0.0);
        assert_eq!(
            m.data,
            vec![false, false, true, true, false, false, true, true]
        );
    }

    #[test]
    fn upsample_window_equals_crop_of_full() {
        let src: Vec<f32> = (0..20).map(|i| ((i * 7) % 5) as f32 - 2.0).collect();
        let full = upsample_threshold(&src, 5, 4, 13, 9, 0.0);
        let win = upsample_threshold_window(&src, 5, 4, 13, 9, 0.0, [3, 2, 11, 8]);
        for y in 0..6 {
            for x in 0..8 {
                assert_eq!(win.data[y * 8 + x], full.data[(y + 2) * 13 + x + 3]);
            }
        }
    }

    #[test]
    fn fit_within_keeps_aspect() {
        assert_eq!(fit_within(1080, 1920, 1024), (576, 1024));
        assert_eq!(fit_within(100, 50, 0), (100, 50));
        assert_eq!(fit_within(100, 50, 200), (100, 50));
    }

    #[test]
    fn masked_square_crop_blacks_out_and_pads() {
        let img = RgbImage::from_pixel(4, 4, Rgb([200, 100, 50]));
        let mut m = Mask::new(4, 4);
        m.data[4 + 1] = true;
        m.data[4 + 2] = true; // a 2×1 strip at y = 1
        let c = masked_square_crop(&img, &m, 0, 0).unwrap();
        assert_eq!((c.width(), c.height()), (2, 2));
        assert_eq!(c.get_pixel(0, 0).0, [200, 100, 50]);
        assert_eq!(c.get_pixel(0, 1).0, [0, 0, 0]);
        assert!(masked_square_crop(&img, &Mask::new(4, 4), 0, 0).is_none());
    }

    #[test]
    fn draw_box_paints_outline_only() {
        let mut img = RgbImage::new(6, 6);
        draw_box(&mut img, [1.0, 1.0, 5.0, 5.0], [255, 0, 0], 1);
        assert_eq!(img.get_pixel(1, 1).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(4, 2).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(2, 2).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(5, 5).0, [0, 0, 0]);
    }

    #[test]
    fn jpeg_data_url_has_prefix_and_decodes() {
        let img = RgbImage::from_pixel(40, 20, Rgb([10, 20, 30]));
        let url = jpeg_data_url(&img, 16).unwrap();
        let b64 = url.strip_prefix("data:image/jpeg;base64,").unwrap();
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(b64)
            .unwrap();
        let back = image::load_from_memory(&bytes).unwrap();
        assert_eq!((back.width(), back.height()), (16, 8));
    }
}
