//! CPU reference of the splatting forward and backward passes, in f64, written for clarity
//! rather than speed. The GPU kernels are tested against it; its backward pass is tested
//! against finite differences of its forward pass.
//!
//! It implements exactly the GPU algorithm: EWA projection with the Jacobian clamped to 1.3×
//! the frustum, 0.3 px² dilation (optionally with opacity compensation, the antialiased mode),
//! a 3σ radius, 16×16 tile culling (a Gaussian only reaches pixels of tiles its radius
//! rectangle touches), depth-ordered front-to-back compositing with alpha clamped to 0.99,
//! contributions under 1/255 skipped and termination once transmittance would drop under 1e-4.
//! Outputs per pixel: `channels` colour/feature values, expected (or median) depth, alpha.

// Index loops mirror the matrix formulas they implement; iterators would hide them.
#![allow(clippy::needless_range_loop)]

use super::camera::{Camera, DILATION, NEAR_PLANE, TILE};
use super::layout::{FEAT, LOG_SCALE, OPACITY, POS, ROT, SH};
use super::sh;

type M3 = [[f64; 3]; 3];

/// How to render (shared by the CPU reference and the GPU renderer).
#[derive(Debug, Clone, PartialEq)]
pub struct RenderSettings {
    /// Active SH degree (0..=3).
    pub sh_degree: u32,
    /// Antialiased mode: multiply opacity by sqrt(det(Σ) / det(Σ + 0.3 I)).
    pub antialias: bool,
    /// Background colour added behind the RGB channels (features get zero background).
    pub background: [f32; 3],
    /// Number of feature channels carried per Gaussian.
    pub feature_dim: usize,
    /// Every scale is multiplied by this (1 = as stored). The instance-feature phase renders
    /// with random factors below 1 (see `crate::splat::features::Rescale`).
    pub scale_modifier: f32,
    /// Every opacity is multiplied by this (1 = as stored).
    pub opacity_modifier: f32,
    /// `Some(τ)`: the depth plane holds the camera z of the Gaussian at which the transmittance
    /// first falls below τ (0 where it never does; τ = ½ is the median depth) instead of the
    /// expected depth. A surface depth that does not blend a front object into what is behind
    /// it, for visibility tests; forward only (depth is never differentiated). τ ∈ (0, 1).
    pub depth_threshold: Option<f32>,
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            sh_degree: 3,
            antialias: false,
            background: [0.0; 3],
            feature_dim: 0,
            scale_modifier: 1.0,
            opacity_modifier: 1.0,
            depth_threshold: None,
        }
    }
}

impl RenderSettings {
    /// Colour plus feature channels.
    pub fn channels(&self) -> usize {
        3 + self.feature_dim
    }
}

/// One projected Gaussian.
#[derive(Debug, Clone, PartialEq)]
pub struct Projected {
    pub mean: [f64; 2],
    pub conic: [f64; 3],
    pub opacity: f64,
    pub depth: f64,
    pub radius: f64,
    /// Tile rectangle `[x0, y0, x1, y1)`.
    pub rect: [u32; 4],
    /// Colour (clamped at 0) followed by features.
    pub color: Vec<f64>,
}

/// A rendered image: `channels + 2` planes of `width * height` (colour/features, depth, alpha).
#[derive(Debug, Clone)]
pub struct RefImage {
    pub width: u32,
    pub height: u32,
    pub channels: usize,
    pub data: Vec<f64>,
}

/// Gradients of a scalar loss with respect to every row value, plus the 2D mean gradient (in
/// pixels) per Gaussian, which drives densification.
#[derive(Debug, Clone)]
pub struct RefGrads {
    pub params: Vec<f64>,
    pub mean2d: Vec<[f64; 2]>,
}

fn matmul(a: &M3, b: &M3) -> M3 {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

fn transpose(a: &M3) -> M3 {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = a[j][i];
        }
    }
    r
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Rotation matrix of a unit quaternion (w, x, y, z).
pub fn quat_to_mat(q: [f64; 4]) -> M3 {
    let [w, x, y, z] = q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

fn cam_rot(cam: &Camera) -> M3 {
    let c = cam.rotation.to_cols_array_2d(); // c[col][row]
    [
        [c[0][0], c[1][0], c[2][0]],
        [c[0][1], c[1][1], c[2][1]],
        [c[0][2], c[1][2], c[2][2]],
    ]
}

/// Everything the projection computes, kept so the backward pass can reuse it.
struct ProjState {
    p: [f64; 3],
    pc: [f64; 3],
    u: f64,
    v: f64,
    u_clamped: bool,
    v_clamped: bool,
    w: M3,
    qn: [f64; 4],
    qlen: f64,
    rq: M3,
    s: [f64; 3],
    m: M3,
    sigma: M3,
    t: [[f64; 3]; 2],
    a0: f64,
    b: f64,
    c0: f64,
    det: f64,
    comp: f64,
    sig: f64,
    dir: [f64; 3],
    dist: f64,
    raw_color: [f64; 3],
    out: Projected,
}

fn project_state(row: &[f64], cam: &Camera, st: &RenderSettings) -> Option<ProjState> {
    let p = [row[POS], row[POS + 1], row[POS + 2]];
    let w = cam_rot(cam);
    let t = cam.translation;
    let pc = [
        w[0][0] * p[0] + w[0][1] * p[1] + w[0][2] * p[2] + t.x,
        w[1][0] * p[0] + w[1][1] * p[1] + w[1][2] * p[2] + t.y,
        w[2][0] * p[0] + w[2][1] * p[1] + w[2][2] * p[2] + t.z,
    ];
    if pc[2] < NEAR_PLANE {
        return None;
    }
    let q = [row[ROT], row[ROT + 1], row[ROT + 2], row[ROT + 3]];
    let qlen = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if qlen < 1e-12 {
        return None;
    }
    let qn = [q[0] / qlen, q[1] / qlen, q[2] / qlen, q[3] / qlen];
    let rq = quat_to_mat(qn);
    let ks = st.scale_modifier as f64;
    let s = [
        row[LOG_SCALE].exp() * ks,
        row[LOG_SCALE + 1].exp() * ks,
        row[LOG_SCALE + 2].exp() * ks,
    ];
    let mut m = rq;
    for r in m.iter_mut() {
        for k in 0..3 {
            r[k] *= s[k];
        }
    }
    let sigma = matmul(&m, &transpose(&m));

    let (limx, limy) = cam.clamp_limits();
    let z = pc[2];
    let u_raw = pc[0] / z;
    let v_raw = pc[1] / z;
    let u = u_raw.clamp(-limx, limx);
    let v = v_raw.clamp(-limy, limy);
    let j = [
        [cam.fx / z, 0.0, -cam.fx * u / z],
        [0.0, cam.fy / z, -cam.fy * v / z],
    ];
    // T = J W (2×3), Σ2 = T Σ Tᵀ.
    let mut tm = [[0.0; 3]; 2];
    for i in 0..2 {
        for k in 0..3 {
            tm[i][k] = (0..3).map(|l| j[i][l] * w[l][k]).sum();
        }
    }
    let mut ts = [[0.0; 3]; 2];
    for i in 0..2 {
        for k in 0..3 {
            ts[i][k] = (0..3).map(|l| tm[i][l] * sigma[l][k]).sum();
        }
    }
    let s2 = |i: usize, k: usize| (0..3).map(|l| ts[i][l] * tm[k][l]).sum::<f64>();
    let (a0, b, c0) = (s2(0, 0), s2(0, 1), s2(1, 1));
    let (a, c) = (a0 + DILATION, c0 + DILATION);
    let det = a * c - b * b;
    if det <= 0.0 {
        return None;
    }
    let comp = if st.antialias {
        ((a0 * c0 - b * b) / det).max(0.0).sqrt()
    } else {
        1.0
    };
    let conic = [c / det, -b / det, a / det];
    let mid = 0.5 * (a + c);
    let lambda = mid + (mid * mid - det).max(0.1).sqrt();
    let radius = (3.0 * lambda.sqrt()).ceil();
    let mean = [cam.fx * pc[0] / z + cam.cx, cam.fy * pc[1] / z + cam.cy];
    let rect = tile_rect(mean, radius, cam);
    if rect[2] <= rect[0] || rect[3] <= rect[1] {
        return None;
    }
    let center = cam.center();
    let dv = [p[0] - center.x, p[1] - center.y, p[2] - center.z];
    let dist = (dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2])
        .sqrt()
        .max(1e-12);
    let dir = [dv[0] / dist, dv[1] / dist, dv[2] / dist];
    let basis = sh::basis(dir);
    let n_coeff = sh::coeff_count(st.sh_degree);
    let mut raw_color = [0.5; 3];
    for (ch, rc) in raw_color.iter_mut().enumerate() {
        for (k, bk) in basis.iter().enumerate().take(n_coeff) {
            *rc += bk * row[SH + 3 * k + ch];
        }
    }
    let mut color: Vec<f64> = raw_color.iter().map(|v| v.max(0.0)).collect();
    color.extend((0..st.feature_dim).map(|f| row[FEAT + f]));
    let sig = sigmoid(row[OPACITY]);
    Some(ProjState {
        p,
        pc,
        u,
        v,
        u_clamped: u != u_raw,
        v_clamped: v != v_raw,
        w,
        qn,
        qlen,
        rq,
        s,
        m,
        sigma,
        t: tm,
        a0,
        b,
        c0,
        det,
        comp,
        sig,
        dir,
        dist,
        raw_color,
        out: Projected {
            mean,
            conic,
            opacity: st.opacity_modifier as f64 * sig * comp,
            depth: z,
            radius,
            rect,
            color,
        },
    })
}

/// The tile rectangle `[x0, y0, x1, y1)` a Gaussian at `mean` with `radius` touches.
pub fn tile_rect(mean: [f64; 2], radius: f64, cam: &Camera) -> [u32; 4] {
    let (tx, ty) = cam.tiles();
    let t = TILE as f64;
    let f = |v: f64, hi: u32| v.clamp(0.0, hi as f64) as u32;
    [
        f(((mean[0] - radius) / t).floor(), tx),
        f(((mean[1] - radius) / t).floor(), ty),
        f(((mean[0] + radius) / t).ceil(), tx),
        f(((mean[1] + radius) / t).ceil(), ty),
    ]
}

/// Project one Gaussian row; `None` when culled.
pub fn project(row: &[f64], cam: &Camera, st: &RenderSettings) -> Option<Projected> {
    project_state(row, cam, st).map(|s| s.out)
}

/// Per pixel, the contributors in compositing order: (Gaussian index, alpha, transmittance
/// before it, exp(power)), and the final transmittance.
type PixelTrace = (Vec<(usize, f64, f64, f64)>, f64);

fn depth_order(proj: &[Option<Projected>]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..proj.len()).filter(|&i| proj[i].is_some()).collect();
    order.sort_by(|&a, &b| {
        let (da, db) = (
            proj[a].as_ref().unwrap().depth,
            proj[b].as_ref().unwrap().depth,
        );
        da.partial_cmp(&db).unwrap().then(a.cmp(&b))
    });
    order
}

fn trace_pixel(px: u32, py: u32, order: &[usize], proj: &[Option<Projected>]) -> PixelTrace {
    let (tx, ty) = (px / TILE, py / TILE);
    let pc = [px as f64 + 0.5, py as f64 + 0.5];
    let mut t = 1.0;
    let mut list = Vec::new();
    for &g in order {
        let pr = proj[g].as_ref().unwrap();
        let r = pr.rect;
        if tx < r[0] || tx >= r[2] || ty < r[1] || ty >= r[3] {
            continue;
        }
        let dx = pr.mean[0] - pc[0];
        let dy = pr.mean[1] - pc[1];
        let power = -0.5 * (pr.conic[0] * dx * dx + pr.conic[2] * dy * dy) - pr.conic[1] * dx * dy;
        if power > 0.0 {
            continue;
        }
        let gval = power.exp();
        let alpha = (pr.opacity * gval).min(0.99);
        if alpha < 1.0 / 255.0 {
            continue;
        }
        let next_t = t * (1.0 - alpha);
        if next_t < 1e-4 {
            break;
        }
        list.push((g, alpha, t, gval));
        t = next_t;
    }
    (list, t)
}

fn rows_of(params: &[f64], st: &RenderSettings) -> usize {
    params.len() / super::layout::stride(st.feature_dim)
}

/// Render `params` (rows of `stride(feature_dim)` values) from `cam`.
pub fn render(params: &[f64], cam: &Camera, st: &RenderSettings) -> RefImage {
    let p = super::layout::stride(st.feature_dim);
    let n = rows_of(params, st);
    let proj: Vec<Option<Projected>> = (0..n)
        .map(|i| project(&params[i * p..(i + 1) * p], cam, st))
        .collect();
    let order = depth_order(&proj);
    let ch = st.channels();
    let hw = (cam.width * cam.height) as usize;
    let mut data = vec![0.0; (ch + 2) * hw];
    for py in 0..cam.height {
        for px in 0..cam.width {
            let pix = (py * cam.width + px) as usize;
            let (list, t_final) = trace_pixel(px, py, &order, &proj);
            for &(g, alpha, t, _) in &list {
                let pr = proj[g].as_ref().unwrap();
                for c in 0..ch {
                    data[c * hw + pix] += pr.color[c] * alpha * t;
                }
                match st.depth_threshold {
                    None => data[ch * hw + pix] += pr.depth * alpha * t,
                    Some(tau) => {
                        let tau = tau as f64;
                        if t >= tau && t * (1.0 - alpha) < tau {
                            data[ch * hw + pix] = pr.depth;
                        }
                    }
                }
            }
            for c in 0..3 {
                data[c * hw + pix] += t_final * st.background[c] as f64;
            }
            data[(ch + 1) * hw + pix] = 1.0 - t_final;
        }
    }
    RefImage {
        width: cam.width,
        height: cam.height,
        channels: ch,
        data,
    }
}

/// Gradient of `sum(dl_dimage * image[..channels])` with respect to every parameter.
/// `dl_dimage` holds `channels` planes (depth and alpha are not differentiated).
pub fn backward(params: &[f64], cam: &Camera, st: &RenderSettings, dl_dimage: &[f64]) -> RefGrads {
    let p = super::layout::stride(st.feature_dim);
    let n = rows_of(params, st);
    let ch = st.channels();
    let states: Vec<Option<ProjState>> = (0..n)
        .map(|i| project_state(&params[i * p..(i + 1) * p], cam, st))
        .collect();
    let proj: Vec<Option<Projected>> = states
        .iter()
        .map(|s| s.as_ref().map(|s| s.out.clone()))
        .collect();
    let order = depth_order(&proj);
    let hw = (cam.width * cam.height) as usize;
    // Gradients with respect to the projected quantities.
    let mut d_mean = vec![[0.0; 2]; n];
    let mut d_conic = vec![[0.0; 3]; n];
    let mut d_opacity = vec![0.0; n];
    let mut d_color = vec![vec![0.0; ch]; n];
    for py in 0..cam.height {
        for px in 0..cam.width {
            let pix = (py * cam.width + px) as usize;
            let (list, t_final) = trace_pixel(px, py, &order, &proj);
            let dl: Vec<f64> = (0..ch).map(|c| dl_dimage[c * hw + pix]).collect();
            // `behind[c]`: everything composited behind the current Gaussian, background included.
            let mut behind: Vec<f64> = (0..ch)
                .map(|c| {
                    if c < 3 {
                        t_final * st.background[c] as f64
                    } else {
                        0.0
                    }
                })
                .collect();
            let pc = [px as f64 + 0.5, py as f64 + 0.5];
            for &(g, alpha, t, gval) in list.iter().rev() {
                let pr = proj[g].as_ref().unwrap();
                let mut d_alpha = 0.0;
                for c in 0..ch {
                    d_alpha += dl[c] * (pr.color[c] * t - behind[c] / (1.0 - alpha));
                    behind[c] += pr.color[c] * alpha * t;
                    d_color[g][c] += alpha * t * dl[c];
                }
                if pr.opacity * gval > 0.99 {
                    continue; // alpha was clamped: no gradient through opacity or shape
                }
                d_opacity[g] += d_alpha * gval;
                let d_power = d_alpha * alpha;
                let dx = pr.mean[0] - pc[0];
                let dy = pr.mean[1] - pc[1];
                d_conic[g][0] += -0.5 * dx * dx * d_power;
                d_conic[g][1] += -dx * dy * d_power;
                d_conic[g][2] += -0.5 * dy * dy * d_power;
                d_mean[g][0] += -(pr.conic[0] * dx + pr.conic[1] * dy) * d_power;
                d_mean[g][1] += -(pr.conic[2] * dy + pr.conic[1] * dx) * d_power;
            }
        }
    }
    let mut grads = vec![0.0; n * p];
    for i in 0..n {
        if let Some(s) = &states[i] {
            let row = &params[i * p..(i + 1) * p];
            let g = &mut grads[i * p..(i + 1) * p];
            project_backward(
                row,
                s,
                cam,
                st,
                d_mean[i],
                d_conic[i],
                d_opacity[i],
                &d_color[i],
                g,
            );
        }
    }
    RefGrads {
        params: grads,
        mean2d: d_mean,
    }
}

#[allow(clippy::too_many_arguments)]
fn project_backward(
    row: &[f64],
    s: &ProjState,
    cam: &Camera,
    st: &RenderSettings,
    d_mean: [f64; 2],
    d_conic: [f64; 3],
    d_opacity: f64,
    d_color: &[f64],
    g: &mut [f64],
) {
    // Colour: SH coefficients and, through the view direction, the position.
    let basis = sh::basis(s.dir);
    let dbasis = sh::basis_grad(s.dir);
    let n_coeff = sh::coeff_count(st.sh_degree);
    let mut d_dir = [0.0; 3];
    for ch in 0..3 {
        let dc = if s.raw_color[ch] < 0.0 {
            0.0
        } else {
            d_color[ch]
        };
        for k in 0..n_coeff {
            g[SH + 3 * k + ch] = basis[k] * dc;
            for (a, dd) in d_dir.iter_mut().enumerate() {
                *dd += dbasis[k][a] * row[SH + 3 * k + ch] * dc;
            }
        }
    }
    let dot: f64 = (0..3).map(|a| d_dir[a] * s.dir[a]).sum();
    let mut d_p = [0.0; 3];
    for a in 0..3 {
        d_p[a] += (d_dir[a] - s.dir[a] * dot) / s.dist;
    }
    g[FEAT..FEAT + st.feature_dim].copy_from_slice(&d_color[3..3 + st.feature_dim]);

    // Opacity: modifier * sigmoid(logit) * compensation.
    let om = st.opacity_modifier as f64;
    g[OPACITY] = d_opacity * om * s.comp * s.sig * (1.0 - s.sig);
    let d_comp = d_opacity * om * s.sig;

    // Conic = inverse of the dilated 2D covariance (a, b, c).
    let (a, b, c) = (s.a0 + DILATION, s.b, s.c0 + DILATION);
    let det = s.det;
    let det2 = det * det;
    let [gx, gy, gz] = d_conic;
    let mut da = gx * (-c * c / det2) + gy * (b * c / det2) + gz * (1.0 / det - a * c / det2);
    let mut db = gx * (2.0 * b * c / det2)
        + gy * (-1.0 / det - 2.0 * b * b / det2)
        + gz * (2.0 * a * b / det2);
    let mut dc = gx * (1.0 / det - a * c / det2) + gy * (a * b / det2) + gz * (-a * a / det2);
    if st.antialias && s.comp > 0.0 {
        let det0 = s.a0 * s.c0 - b * b;
        let k = d_comp * 0.5 / s.comp;
        da += k * (s.c0 * det - det0 * c) / det2;
        dc += k * (s.a0 * det - det0 * a) / det2;
        db += k * (2.0 * b * (det0 - det)) / det2;
    }
    // Σ2 = T Σ Tᵀ with symmetric upstream G2 (b appears twice).
    let g2 = [[da, 0.5 * db], [0.5 * db, dc]];
    let t = &s.t;
    let mut d_sigma = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let mut acc = 0.0;
            for r in 0..2 {
                for q in 0..2 {
                    acc += t[r][i] * g2[r][q] * t[q][j];
                }
            }
            d_sigma[i][j] = acc;
        }
    }
    // dT = 2 G2 T Σ
    let mut d_t = [[0.0; 3]; 2];
    for r in 0..2 {
        for k in 0..3 {
            let mut acc = 0.0;
            for q in 0..2 {
                for l in 0..3 {
                    acc += g2[r][q] * t[q][l] * s.sigma[l][k];
                }
            }
            d_t[r][k] = 2.0 * acc;
        }
    }
    // T = J W → dJ = dT Wᵀ
    let mut d_j = [[0.0; 3]; 2];
    for r in 0..2 {
        for k in 0..3 {
            d_j[r][k] = (0..3).map(|l| d_t[r][l] * s.w[k][l]).sum();
        }
    }
    let [x, y, z] = s.pc;
    let mut d_pc = [0.0; 3];
    d_pc[2] += d_j[0][0] * (-cam.fx / (z * z)) + d_j[1][1] * (-cam.fy / (z * z));
    // J02 = -fx u / z, J12 = -fy v / z.
    d_pc[2] += d_j[0][2] * cam.fx * s.u / (z * z) + d_j[1][2] * cam.fy * s.v / (z * z);
    let d_u = d_j[0][2] * (-cam.fx / z);
    let d_v = d_j[1][2] * (-cam.fy / z);
    if !s.u_clamped {
        d_pc[0] += d_u / z;
        d_pc[2] += -d_u * x / (z * z);
    }
    if !s.v_clamped {
        d_pc[1] += d_v / z;
        d_pc[2] += -d_v * y / (z * z);
    }
    // Mean in pixels.
    d_pc[0] += d_mean[0] * cam.fx / z;
    d_pc[1] += d_mean[1] * cam.fy / z;
    d_pc[2] += -d_mean[0] * cam.fx * x / (z * z) - d_mean[1] * cam.fy * y / (z * z);
    for a in 0..3 {
        d_p[a] += (0..3).map(|r| s.w[r][a] * d_pc[r]).sum::<f64>();
    }
    g[POS..POS + 3].copy_from_slice(&d_p);

    // Σ = M Mᵀ, M = R diag(s).
    let mut d_m = [[0.0; 3]; 3];
    for i in 0..3 {
        for k in 0..3 {
            d_m[i][k] = 2.0 * (0..3).map(|l| d_sigma[i][l] * s.m[l][k]).sum::<f64>();
        }
    }
    let mut d_r = [[0.0; 3]; 3];
    for k in 0..3 {
        let mut ds = 0.0;
        for i in 0..3 {
            d_r[i][k] = d_m[i][k] * s.s[k];
            ds += d_m[i][k] * s.rq[i][k];
        }
        g[LOG_SCALE + k] = ds * s.s[k];
    }
    let [qw, qx, qy, qz] = s.qn;
    let r = d_r;
    let dq = [
        2.0 * (-qz * r[0][1] + qy * r[0][2] + qz * r[1][0] - qx * r[1][2] - qy * r[2][0]
            + qx * r[2][1]),
        2.0 * (qy * r[0][1] + qz * r[0][2] + qy * r[1][0] - 2.0 * qx * r[1][1] - qw * r[1][2]
            + qz * r[2][0]
            + qw * r[2][1]
            - 2.0 * qx * r[2][2]),
        2.0 * (-2.0 * qy * r[0][0] + qx * r[0][1] + qw * r[0][2] + qx * r[1][0] + qz * r[1][2]
            - qw * r[2][0]
            + qz * r[2][1]
            - 2.0 * qy * r[2][2]),
        2.0 * (-2.0 * qz * r[0][0] - qw * r[0][1] + qx * r[0][2] + qw * r[1][0]
            - 2.0 * qz * r[1][1]
            + qy * r[1][2]
            + qx * r[2][0]
            + qy * r[2][1]),
    ];
    let dotq: f64 = (0..4).map(|a| dq[a] * s.qn[a]).sum();
    for a in 0..4 {
        g[ROT + a] = (dq[a] - s.qn[a] * dotq) / s.qlen;
    }
    let _ = s.p;
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;
    use rand::{Rng, SeedableRng};

    pub(crate) fn random_rows(n: usize, feature_dim: usize, seed: u64) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let p = super::super::layout::stride(feature_dim);
        let mut rows = vec![0.0; n * p];
        for i in 0..n {
            let r = &mut rows[i * p..(i + 1) * p];
            for k in 0..3 {
                r[POS + k] = rng.random_range(-0.6..0.6);
                r[LOG_SCALE + k] = rng.random_range(-2.6..-1.6);
            }
            for k in 0..4 {
                r[ROT + k] = rng.random_range(-1.0..1.0);
            }
            r[ROT] += 1.5;
            r[OPACITY] = rng.random_range(-1.5..1.5);
            for k in 0..48 {
                r[SH + k] = rng.random_range(-0.4..0.4) * if k < 3 { 2.0 } else { 0.5 };
            }
            for f in 0..feature_dim {
                r[FEAT + f] = rng.random_range(-1.0..1.0);
            }
        }
        rows
    }

    #[test]
    fn thresholded_depth_is_the_z_of_the_splat_where_transmittance_crosses() {
        // Two large splats on the optical axis at z = 2 (front) and z = 3 (back), opacity
        // `front` and 0.95. At the centre pixel the transmittance after the front one is
        // 1 − front: below ½ the median is the front splat, above it the back one.
        let cam = Camera::look_at(DVec3::ZERO, DVec3::Z, DVec3::NEG_Y, 40.0, 9, 9).unwrap();
        let scene = |front: f32| {
            let mut c = crate::scene::GaussianCloud {
                sh_degree: 0,
                ..Default::default()
            };
            for (z, o) in [(2.0f32, front), (3.0, 0.95)] {
                c.positions.push([0.0, 0.0, z]);
                c.normals.push([0.0; 3]);
                c.log_scales.push([1.0f32.ln(); 3]);
                c.rotations.push([1.0, 0.0, 0.0, 0.0]);
                c.opacity_logits.push((o / (1.0 - o)).ln());
                c.sh_dc.push([0.0; 3]);
            }
            super::super::layout::rows_from_cloud(&c)
                .iter()
                .map(|&v| v as f64)
                .collect::<Vec<f64>>()
        };
        let centre = (4 * 9 + 4) as usize;
        let depth_at = |front: f32, tau: Option<f32>| {
            let st = RenderSettings {
                sh_degree: 0,
                depth_threshold: tau,
                ..Default::default()
            };
            let img = render(&scene(front), &cam, &st);
            img.data[3 * 81 + centre]
        };
        assert!((depth_at(0.8, Some(0.5)) - 2.0).abs() < 1e-9);
        assert!((depth_at(0.3, Some(0.5)) - 3.0).abs() < 1e-9);
        // τ = 0.8: the front splat at 0.3 already brings 1 below 0.8.
        assert!((depth_at(0.3, Some(0.8)) - 2.0).abs() < 1e-9);
        // τ = 0.01: after both, 0.7 · 0.05 = 0.035 > 0.01, so no splat crosses it.
        assert_eq!(depth_at(0.3, Some(0.01)), 0.0);
        // The expected depth lies between the two.
        let e = depth_at(0.3, None);
        assert!(e > 0.3 * 2.0 && e < 2.0 * 0.3 + 3.0 * 0.7, "{e}");
    }

    fn test_camera() -> Camera {
        Camera::look_at(
            DVec3::new(0.4, -0.3, -3.0),
            DVec3::new(0.0, 0.0, 0.0),
            DVec3::new(0.0, -1.0, 0.0),
            40.0,
            40,
            34,
        )
        .unwrap()
    }

    fn weighted_loss(img: &RefImage, w: &[f64]) -> f64 {
        let n = img.channels * (img.width * img.height) as usize;
        (0..n).map(|i| img.data[i] * w[i]).sum()
    }

    /// Central differences of the weighted image sum against the analytic gradient, for every
    /// parameter of every Gaussian. Returns (max abs error, max abs gradient).
    fn check_fd(antialias: bool, feature_dim: usize, seed: u64) -> (f64, f64) {
        check_fd_with(antialias, feature_dim, seed, (1.0, 1.0))
    }

    /// [`check_fd`] with (scale, opacity) modifiers.
    fn check_fd_with(
        antialias: bool,
        feature_dim: usize,
        seed: u64,
        (scale_modifier, opacity_modifier): (f32, f32),
    ) -> (f64, f64) {
        let st = RenderSettings {
            sh_degree: 3,
            antialias,
            background: [0.2, 0.3, 0.4],
            feature_dim,
            scale_modifier,
            opacity_modifier,
            depth_threshold: None,
        };
        let cam = test_camera();
        let rows = random_rows(6, feature_dim, seed);
        let ch = st.channels();
        let hw = (cam.width * cam.height) as usize;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + 100);
        let w: Vec<f64> = (0..ch * hw).map(|_| rng.random_range(-1.0..1.0)).collect();
        let grads = backward(&rows, &cam, &st, &w);
        let h = 1e-6;
        let mut max_err: f64 = 0.0;
        let mut max_g: f64 = 0.0;
        for (i, &an) in grads.params.iter().enumerate() {
            let mut plus = rows.clone();
            plus[i] += h;
            let mut minus = rows.clone();
            minus[i] -= h;
            let fd = (weighted_loss(&render(&plus, &cam, &st), &w)
                - weighted_loss(&render(&minus, &cam, &st), &w))
                / (2.0 * h);
            let err = (fd - an).abs() / (1.0 + an.abs());
            assert!(
                err < 1e-3,
                "param {i} (col {}): fd {fd} analytic {an}",
                i % rows.len().max(1)
            );
            max_err = max_err.max(err);
            max_g = max_g.max(an.abs());
        }
        (max_err, max_g)
    }

    #[test]
    fn reference_backward_matches_finite_differences() {
        let (err, g) = check_fd(false, 0, 1);
        assert!(g > 1e-3, "gradients should not all vanish");
        assert!(err < 1e-3);
    }

    #[test]
    fn reference_backward_antialiased_with_features_matches_finite_differences() {
        let (err, g) = check_fd(true, 2, 2);
        assert!(g > 1e-3);
        assert!(err < 1e-3);
    }

    #[test]
    fn reference_backward_with_scale_and_opacity_modifiers_matches_finite_differences() {
        let (err, g) = check_fd_with(true, 3, 5, (0.7, 0.6));
        assert!(g > 1e-3);
        assert!(err < 1e-3);
    }

    #[test]
    fn modifiers_shrink_the_footprint_and_the_opacity() {
        let cam = test_camera();
        let rows = random_rows(1, 0, 3);
        let plain = RenderSettings::default();
        let p = project(&rows, &cam, &plain).expect("visible");
        let scaled = RenderSettings {
            scale_modifier: 0.5,
            opacity_modifier: 0.5,
            ..Default::default()
        };
        let q = project(&rows, &cam, &scaled).expect("visible");
        assert!((q.opacity - 0.5 * p.opacity).abs() < 1e-12);
        // The conic is the inverse covariance: halving the scales (a quarter of Σ, plus the
        // fixed dilation) makes it larger.
        assert!(q.conic[0] > 2.0 * p.conic[0] && q.conic[2] > 2.0 * p.conic[2]);
        assert!(q.radius <= p.radius);
    }

    #[test]
    fn reference_render_single_gaussian_peaks_at_its_projection() {
        let st = RenderSettings {
            sh_degree: 0,
            ..Default::default()
        };
        let cam = test_camera();
        let mut rows = random_rows(1, 0, 3);
        rows[POS..POS + 3].copy_from_slice(&[0.0, 0.0, 0.0]);
        rows[OPACITY] = 5.0;
        let img = render(&rows, &cam, &st);
        let pr = project(&rows, &cam, &st).unwrap();
        let hw = (cam.width * cam.height) as usize;
        let alpha = &img.data[4 * hw..5 * hw];
        let (best, _) =
            alpha.iter().enumerate().fold(
                (0, -1.0),
                |(bi, bv), (i, &v)| if v > bv { (i, v) } else { (bi, bv) },
            );
        let (bx, by) = (
            (best as u32 % cam.width) as f64 + 0.5,
            (best as u32 / cam.width) as f64 + 0.5,
        );
        assert!((bx - pr.mean[0]).abs() <= 1.0 && (by - pr.mean[1]).abs() <= 1.0);
        assert!((pr.mean[0] - cam.cx).abs() < 1e-9 && (pr.mean[1] - cam.cy).abs() < 1e-9);
    }
}
