//! The training losses on the GPU: the photometric loss `(1 - λ) L1 + λ (1 - SSIM)` with its
//! gradient (`loss_ssim_rows.wgsl` + `loss_ssim.wgsl` forward, `loss_ssim_backward_rows.wgsl` +
//! `loss_ssim_backward.wgsl` backward: each separable filter as a row pass and a column
//! pass), and the per-view instance-feature losses with theirs (`instance_means.wgsl`,
//! `instance_contrast.wgsl`, `instance_grad.wgsl`).
//! Gradients are written straight into the renderer's dL/dimage buffer; the loss values
//! leave the GPU only as a few sums ([`LossSums`], 48 bytes), reduced in a fixed order by
//! `loss_reduce.wgsl`.
//!
//! CPU references: [`super::loss::loss_and_grad_f64`] (photometric) and
//! `super::instance_loss::instance_loss_f64` (instance); the GPU-vs-CPU tests below compare
//! values and gradients on random images and mask maps.
//!
//! Invariant: one [`LossKernels`] encodes at most one photometric and one instance loss per
//! command submission (their uniforms and scratch buffers are reused); the sums of the last
//! submission are in [`LossKernels::sums_buffer`].

use super::GpuContext;
use super::SplatError;
use super::device::{GpuBuffer, grid};
use super::instance_loss::{InstanceLoss, LossConfig};
use super::shaders;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct LossParams {
    dims: [u32; 4],
    scales: [f32; 4],
}
const _: () = assert!(std::mem::size_of::<LossParams>() == 32);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct ReduceParams {
    n: u32,
    out_index: u32,
    pad: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct InstanceParams {
    dims: [u32; 4],
    cfg: [f32; 4],
    kind: [u32; 4],
}
const _: () = assert!(std::mem::size_of::<InstanceParams>() == 48);

/// The reduced sums of one submission.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LossSums {
    /// Σ SSIM over pixels and the 3 channels.
    pub ssim: f64,
    /// Σ |render − target|.
    pub l1: f64,
    /// Σ (render − target)².
    pub sq: f64,
    /// Σ_p a_k ‖M(p) − μ_k‖² (unweighted smoothing / cohesion term).
    pub smooth: f64,
    /// The unweighted contrastive / separation term.
    pub contrast: f64,
}

impl LossSums {
    /// `(1 - λ) L1 + λ (1 - SSIM)` over `values` = pixels × 3 channels.
    pub fn photometric(&self, lambda: f64, values: usize) -> f64 {
        let n = values.max(1) as f64;
        (1.0 - lambda) * self.l1 / n + lambda * (1.0 - self.ssim / n)
    }

    /// Mean SSIM over `values` = pixels × 3 channels.
    pub fn mean_ssim(&self, values: usize) -> f64 {
        self.ssim / values.max(1) as f64
    }

    /// PSNR in dB over `values` (infinite for identical images).
    pub fn psnr(&self, values: usize) -> f64 {
        let mse = self.sq / values.max(1) as f64;
        if mse <= 0.0 {
            f64::INFINITY
        } else {
            -10.0 * mse.log10()
        }
    }

    /// `smooth_weight · L_s + contrast_weight · L_c`.
    pub fn instance(&self, cfg: &LossConfig) -> f64 {
        cfg.smooth_weight * self.smooth + cfg.contrast_weight * self.contrast
    }
}

/// One view's masks (one level) prepared for the GPU: compact mask indices per pixel (in
/// order of first appearance, as the CPU reference), the pixels of each mask, and per-mask
/// weights.
pub struct GpuMasks {
    /// Masks present in the map.
    pub masks: usize,
    hw: usize,
    ids: GpuBuffer,
    order: GpuBuffer,
    offsets: GpuBuffer,
    info: GpuBuffer,
    kn: f32,
    eps: f32,
    gaussian_graph: bool,
}

impl GpuMasks {
    /// Upload the mask-id map `ids` (−1 = none) with the confidence of every id, for the loss
    /// kind of `cfg`. Panics, as the CPU reference does, if a present id has no confidence.
    pub fn new(ctx: &GpuContext, ids: &[i32], confidence: &[f32], cfg: &LossConfig) -> GpuMasks {
        let hw = ids.len();
        let mut compact: std::collections::HashMap<i32, u32> = Default::default();
        let mut mask_ids: Vec<i32> = Vec::new();
        let mut idx = vec![u32::MAX; hw];
        let mut count: Vec<u32> = Vec::new();
        for (p, &id) in ids.iter().enumerate() {
            if id < 0 {
                continue;
            }
            let k = *compact.entry(id).or_insert_with(|| {
                mask_ids.push(id);
                count.push(0);
                mask_ids.len() as u32 - 1
            });
            idx[p] = k;
            count[k as usize] += 1;
        }
        let m = mask_ids.len();
        let mut offsets = vec![0u32; m + 1];
        for k in 0..m {
            offsets[k + 1] = offsets[k] + count[k];
        }
        let mut fill = offsets.clone();
        let mut order = vec![0u32; offsets[m] as usize];
        for (p, &k) in idx.iter().enumerate() {
            if k != u32::MAX {
                order[fill[k as usize] as usize] = p as u32;
                fill[k as usize] += 1;
            }
        }
        let gg = cfg.kind == InstanceLoss::GaussianGraph;
        let conf: Vec<f64> = mask_ids
            .iter()
            .map(|&id| {
                if gg {
                    (confidence[id as usize] as f64).max(0.0)
                } else {
                    1.0
                }
            })
            .collect();
        let total: f64 = count.iter().map(|&n| n as f64).sum();
        // At least one entry: a binding of vec4 needs 16 bytes even without masks.
        let info: Vec<[f32; 4]> = (0..m.max(1))
            .map(|k| {
                if k >= m {
                    return [0.0; 4];
                }
                let n = count[k] as f64;
                let a = if gg {
                    conf[k] / total
                } else {
                    1.0 / (m as f64 * n)
                };
                [a as f32, (1.0 / n) as f32, conf[k] as f32, 0.0]
            })
            .collect();
        let (kn, eps) = if gg {
            (1.0 / (m as f64 * (m as f64 + 1.0)), cfg.contrast_eps)
        } else {
            (2.0 / (m as f64 * m as f64), 1.0)
        };
        GpuMasks {
            masks: m,
            hw,
            ids: ctx.storage_init("mask ids", &idx),
            order: ctx.storage_init("mask pixels", &order),
            offsets: ctx.storage_init("mask offsets", &offsets),
            info: ctx.storage_init("mask info", &info),
            kn: if m > 0 { kn as f32 } else { 0.0 },
            eps: eps as f32,
            gaussian_graph: gg,
        }
    }

    /// GPU bytes held.
    pub fn bytes(&self) -> u64 {
        self.ids.size + self.order.size + self.offsets.size + self.info.size
    }
}

/// Pixels per thread of the SSIM row and column passes (`SEG` of `ssim_common.wgsl`).
const SEG: u32 = 16;

/// Pipelines, uniforms and scratch buffers of the GPU losses.
pub struct LossKernels {
    ssim_rows: wgpu::ComputePipeline,
    ssim: wgpu::ComputePipeline,
    ssim_bwd_rows: wgpu::ComputePipeline,
    ssim_bwd: wgpu::ComputePipeline,
    reduce: wgpu::ComputePipeline,
    means: wgpu::ComputePipeline,
    contrast: wgpu::ComputePipeline,
    inst_grad: wgpu::ComputePipeline,
    loss_u: GpuBuffer,
    inst_u: GpuBuffer,
    /// One uniform per reduction slot (photometric, smoothing, contrast).
    reduce_u: [GpuBuffer; 3],
    /// The row-filtered planes: 15 statistics forward, then 9 gradient maps backward.
    filtered: Option<GpuBuffer>,
    gmaps: Option<GpuBuffer>,
    partials: Option<GpuBuffer>,
    inst_means: Option<GpuBuffer>,
    inst_dmean: Option<GpuBuffer>,
    inst_cpart: Option<GpuBuffer>,
    inst_partials: Option<GpuBuffer>,
    sums: GpuBuffer,
}

/// Grow `slot` to at least `bytes`.
fn ensure(ctx: &GpuContext, slot: &mut Option<GpuBuffer>, label: &str, bytes: u64) {
    if slot.as_ref().is_none_or(|b| b.size < bytes) {
        *slot = Some(ctx.storage(label, bytes));
    }
}

fn need(b: &Option<GpuBuffer>) -> &wgpu::Buffer {
    &b.as_ref().expect("allocated before use").buffer
}

impl LossKernels {
    pub fn new(ctx: &GpuContext) -> LossKernels {
        let p = |name: &str| shaders::pipeline(ctx, name, 3, 256);
        LossKernels {
            ssim_rows: p("loss_ssim_rows"),
            ssim: p("loss_ssim"),
            ssim_bwd_rows: p("loss_ssim_backward_rows"),
            ssim_bwd: p("loss_ssim_backward"),
            reduce: p("loss_reduce"),
            means: p("instance_means"),
            contrast: p("instance_contrast"),
            inst_grad: p("instance_grad"),
            loss_u: ctx.uniform("loss params", 32),
            inst_u: ctx.uniform("instance params", 48),
            reduce_u: std::array::from_fn(|_| ctx.uniform("reduce params", 16)),
            filtered: None,
            gmaps: None,
            partials: None,
            inst_means: None,
            inst_dmean: None,
            inst_cpart: None,
            inst_partials: None,
            sums: ctx.storage("loss sums", 3 * 16),
        }
    }

    /// The buffer the sums land in (3 vec4: photometric, smoothing, contrast).
    pub fn sums_buffer(&self) -> &wgpu::Buffer {
        &self.sums
    }

    /// Zero the sums (at the start of a submission whose losses do not all run).
    pub fn clear_sums(&self, enc: &mut wgpu::CommandEncoder) {
        enc.clear_buffer(&self.sums, 0, None);
    }

    /// Record the photometric loss of `render` (planes 0..2) against `target` (3 planes) at
    /// `width × height`. With `dl`, also its gradient (λ = `lambda`) into planes 0..2 of `dl`.
    /// `clamp` clamps the render to [0, 1] first (evaluation). Binding sizes are checked.
    #[allow(clippy::too_many_arguments)]
    pub fn encode_photometric(
        &mut self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        render: &wgpu::Buffer,
        target: &wgpu::Buffer,
        dl: Option<&wgpu::Buffer>,
        (width, height): (u32, u32),
        lambda: f64,
        clamp: bool,
    ) -> Result<(), SplatError> {
        let hw = width as u64 * height as u64;
        let fbytes = 15 * hw * 4;
        let gbytes = 9 * hw * 4;
        for (what, needed) in [("SSIM statistics", fbytes), ("SSIM gradient maps", gbytes)] {
            if needed > ctx.max_binding() {
                return Err(SplatError::TooLarge {
                    what: what.into(),
                    needed,
                    limit: ctx.max_binding(),
                });
            }
        }
        // Row passes: one thread per SEG pixels of a row, 8 × 8 threads a workgroup; column
        // passes: one thread per SEG pixels of a column, 64 columns a workgroup; z = channel.
        let rows_grid = (width.div_ceil(SEG).div_ceil(8), height.div_ceil(8), 3);
        let cols_grid = (width.div_ceil(64), height.div_ceil(SEG), 3);
        let groups = cols_grid.0 as u64 * cols_grid.1 as u64 * 3;
        ensure(ctx, &mut self.filtered, "ssim filtered planes", fbytes);
        ensure(ctx, &mut self.gmaps, "ssim gradient maps", gbytes);
        ensure(ctx, &mut self.partials, "loss partials", groups * 16);
        let count = (3 * hw) as f64;
        let flags = clamp as u32 | ((dl.is_some() as u32) << 1);
        let u = LossParams {
            dims: [width, height, 0, flags],
            scales: [
                ((1.0 - lambda) / count) as f32,
                (-lambda / count) as f32,
                0.0,
                0.0,
            ],
        };
        ctx.queue
            .write_buffer(&self.loss_u, 0, bytemuck::bytes_of(&u));
        let fm = need(&self.filtered);
        let gm = need(&self.gmaps);
        let parts = need(&self.partials);
        let bg = shaders::bind(ctx, &self.ssim_rows, &[&self.loss_u, render, target, fm]);
        shaders::dispatch_3d(enc, &self.ssim_rows, &bg, rows_grid);
        let bg = shaders::bind(
            ctx,
            &self.ssim,
            &[&self.loss_u, render, target, fm, gm, parts],
        );
        shaders::dispatch_3d(enc, &self.ssim, &bg, cols_grid);
        if let Some(dl) = dl {
            let bg = shaders::bind(ctx, &self.ssim_bwd_rows, &[&self.loss_u, gm, fm]);
            shaders::dispatch_3d(enc, &self.ssim_bwd_rows, &bg, rows_grid);
            let bg = shaders::bind(ctx, &self.ssim_bwd, &[&self.loss_u, render, target, fm, dl]);
            shaders::dispatch_3d(enc, &self.ssim_bwd, &bg, cols_grid);
        }
        self.encode_reduce(ctx, enc, 0, parts, groups as u32);
        Ok(())
    }

    fn encode_reduce(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        slot: usize,
        partials: &wgpu::Buffer,
        n: u32,
    ) {
        let u = ReduceParams {
            n,
            out_index: slot as u32,
            pad: [0; 2],
        };
        ctx.queue
            .write_buffer(&self.reduce_u[slot], 0, bytemuck::bytes_of(&u));
        let bg = shaders::bind(
            ctx,
            &self.reduce,
            &[&self.reduce_u[slot], partials, &self.sums],
        );
        shaders::dispatch(enc, &self.reduce, &bg, (1, 1));
    }

    /// Record the instance loss of the feature planes `3 .. 3 + feature_dim` of `render`
    /// against `masks`, writing its gradient into the same planes of `dl` (zero where no mask).
    #[allow(clippy::too_many_arguments)] // the buffers and settings of one dispatch chain
    pub fn encode_instance(
        &mut self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        render: &wgpu::Buffer,
        dl: &wgpu::Buffer,
        masks: &GpuMasks,
        feature_dim: usize,
        cfg: &LossConfig,
    ) {
        let hw = masks.hw as u64;
        let m = masks.masks as u64;
        let f = feature_dim as u64;
        let groups = hw.div_ceil(256);
        ensure(ctx, &mut self.inst_means, "mask means", (m * f).max(1) * 4);
        ensure(
            ctx,
            &mut self.inst_dmean,
            "mask mean grads",
            (m * f).max(1) * 4,
        );
        ensure(
            ctx,
            &mut self.inst_cpart,
            "contrast partials",
            m.max(1) * 16,
        );
        ensure(ctx, &mut self.inst_partials, "smooth partials", groups * 16);
        let u = InstanceParams {
            dims: [hw as u32, m as u32, f as u32, 3],
            cfg: [
                cfg.smooth_weight as f32,
                cfg.contrast_weight as f32,
                masks.kn,
                masks.eps,
            ],
            kind: [masks.gaussian_graph as u32, 0, 0, 0],
        };
        ctx.queue
            .write_buffer(&self.inst_u, 0, bytemuck::bytes_of(&u));
        let (means, dmean) = (need(&self.inst_means), need(&self.inst_dmean));
        let (cpart, parts) = (need(&self.inst_cpart), need(&self.inst_partials));
        if m > 0 {
            let bg = shaders::bind(
                ctx,
                &self.means,
                &[
                    &self.inst_u,
                    render,
                    &masks.order,
                    &masks.offsets,
                    &masks.info,
                    means,
                ],
            );
            shaders::dispatch(enc, &self.means, &bg, grid(m, 1));
            let bg = shaders::bind(
                ctx,
                &self.contrast,
                &[&self.inst_u, means, &masks.info, dmean, cpart],
            );
            shaders::dispatch(enc, &self.contrast, &bg, grid(m, 256));
        }
        let bg = shaders::bind(
            ctx,
            &self.inst_grad,
            &[
                &self.inst_u,
                render,
                &masks.ids,
                &masks.info,
                means,
                dmean,
                dl,
                parts,
            ],
        );
        shaders::dispatch(enc, &self.inst_grad, &bg, grid(hw, 256));
        self.encode_reduce(ctx, enc, 1, parts, groups as u32);
        if m > 0 {
            self.encode_reduce(ctx, enc, 2, cpart, m as u32);
        }
    }

    /// Read the sums of the last submission (waits for it).
    pub fn read_sums(&self, ctx: &GpuContext) -> Result<LossSums, SplatError> {
        let v: Vec<f32> = ctx.read(&self.sums, 0, 12)?;
        Ok(LossSums {
            ssim: v[0] as f64,
            l1: v[1] as f64,
            sq: v[2] as f64,
            smooth: v[4] as f64,
            contrast: v[8] as f64,
        })
    }

    /// Bytes of the losses' scratch buffers (for the memory report).
    pub fn scratch_bytes(&self) -> u64 {
        [
            &self.filtered,
            &self.gmaps,
            &self.partials,
            &self.inst_means,
            &self.inst_dmean,
            &self.inst_cpart,
            &self.inst_partials,
        ]
        .iter()
        .filter_map(|b| b.as_ref().map(|b| b.size))
        .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::splat::instance_loss::instance_loss_f64;
    use crate::splat::loss::{loss_and_grad_f64, psnr, ssim};
    use rand::{Rng, SeedableRng};

    #[allow(clippy::too_many_arguments)]
    fn run_photometric(
        ctx: &GpuContext,
        k: &mut LossKernels,
        x: &[f32],
        y: &[f32],
        (w, h): (u32, u32),
        lambda: f64,
        grad: bool,
        clamp: bool,
    ) -> (LossSums, Vec<f32>) {
        let hw = (w * h) as usize;
        let render = ctx.storage_init("render", x);
        let target = ctx.storage_init("target", y);
        let dl = ctx.storage("dl", (3 * hw * 4) as u64);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        k.clear_sums(&mut enc);
        k.encode_photometric(
            ctx,
            &mut enc,
            &render,
            &target,
            grad.then_some(&dl.buffer),
            (w, h),
            lambda,
            clamp,
        )
        .unwrap();
        ctx.queue.submit([enc.finish()]);
        let sums = k.read_sums(ctx).unwrap();
        let g = if grad {
            ctx.read(&dl, 0, 3 * hw).unwrap()
        } else {
            Vec::new()
        };
        (sums, g)
    }

    #[test]
    fn host_and_shader_agree_on_the_ssim_run_length() {
        let common = include_str!("../../shaders/ssim_common.wgsl");
        let decl = format!("const SEG: u32 = {SEG}u;");
        assert!(
            common.contains(&decl),
            "ssim_common.wgsl must declare {decl}"
        );
    }

    #[test]
    fn gpu_photometric_loss_and_gradient_match_f64_reference() {
        let Some(ctx) = crate::splat::device::test_context() else {
            return;
        };
        let mut k = LossKernels::new(&ctx);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        // Sizes off the 16-pixel runs, one narrower than the window, one run exactly, one over
        // two 64-column workgroups of the column passes.
        for (w, h, lambda) in [
            (37u32, 29u32, 0.2),
            (16, 16, 1.0),
            (50, 7, 0.2),
            (23, 40, 0.0),
            (130, 35, 0.2),
        ] {
            let n = 3 * (w * h) as usize;
            // Renders may leave [0, 1] (nothing clamps them during training).
            let x: Vec<f32> = (0..n).map(|_| rng.random_range(-0.1..1.1)).collect();
            // A smooth target so SSIM is far from 0 and from 1.
            let y: Vec<f32> = (0..n)
                .map(|i| (0.5 + 0.4 * ((i % 97) as f32 * 0.13).sin()).clamp(0.0, 1.0))
                .collect();
            let (sums, g) = run_photometric(&ctx, &mut k, &x, &y, (w, h), lambda, true, false);
            let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
            let y64: Vec<f64> = y.iter().map(|&v| v as f64).collect();
            let cpu = loss_and_grad_f64(&x64, &y64, w as usize, h as usize, lambda);
            let loss = sums.photometric(lambda, n);
            assert!(
                (loss - cpu.loss).abs() < 1e-5,
                "{w}×{h}: loss gpu {loss} cpu {}",
                cpu.loss
            );
            assert!((sums.mean_ssim(n) - cpu.ssim).abs() < 1e-5);
            assert!((sums.psnr(n) - psnr(&x, &y)).abs() < 1e-3);
            let scale = cpu.grad.iter().fold(0.0f64, |a, b| a.max(b.abs()));
            let worst = g
                .iter()
                .zip(&cpu.grad)
                .map(|(a, b)| (*a as f64 - b).abs())
                .fold(0.0, f64::max);
            eprintln!(
                "photometric {w}×{h} λ={lambda}: worst gradient error {worst:.2e} of {scale:.2e}"
            );
            assert!(
                worst <= 1e-4 * scale,
                "{w}×{h}: gradient error {worst} (scale {scale})"
            );
        }
    }

    #[test]
    fn gpu_evaluation_metrics_clamp_and_match_cpu() {
        let Some(ctx) = crate::splat::device::test_context() else {
            return;
        };
        let mut k = LossKernels::new(&ctx);
        let (w, h) = (41u32, 33u32);
        let n = 3 * (w * h) as usize;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let x: Vec<f32> = (0..n).map(|_| rng.random_range(-0.3..1.3)).collect();
        let y: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..1.0)).collect();
        let (sums, _) = run_photometric(&ctx, &mut k, &x, &y, (w, h), 0.2, false, true);
        let xc: Vec<f32> = x.iter().map(|v| v.clamp(0.0, 1.0)).collect();
        assert!((sums.psnr(n) - psnr(&xc, &y)).abs() < 1e-3);
        assert!((sums.mean_ssim(n) - ssim(&xc, &y, w as usize, h as usize, 3)).abs() < 1e-5);
        // Without the clamp the figures differ: the flag is honoured.
        assert!((sums.psnr(n) - psnr(&x, &y)).abs() > 0.1);
    }

    /// A mask map of `m` rectangles-ish regions plus unmasked pixels.
    fn mask_map(w: usize, h: usize, m: i32, rng: &mut impl Rng) -> Vec<i32> {
        (0..w * h)
            .map(|p| {
                let (x, y) = (p % w, p / w);
                if m == 0 || (x + 2 * y) % 7 == 0 {
                    -1
                } else {
                    // Ids sparse in 0..2m: some ids of the perception are absent from the view.
                    let r = ((x * m as usize / w + y / 5) as i32 + rng.random_range(0..2)) % m;
                    2 * r + 1
                }
            })
            .collect()
    }

    #[test]
    fn gpu_instance_loss_and_gradient_match_f64_reference() {
        let Some(ctx) = crate::splat::device::test_context() else {
            return;
        };
        let mut k = LossKernels::new(&ctx);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let (w, h, f) = (45usize, 31usize, 6usize);
        let hw = w * h;
        for kind in [InstanceLoss::GaussianGraph, InstanceLoss::OpenGaussian] {
            for m in [9, 1, 0] {
                let cfg = LossConfig {
                    kind,
                    contrast_eps: 0.5,
                    ..Default::default()
                };
                let ids = mask_map(w, h, m, &mut rng);
                let conf: Vec<f32> = (0..2 * m.max(1))
                    .map(|_| rng.random_range(-0.1..1.0))
                    .collect();
                let feats: Vec<f32> = (0..f * hw).map(|_| rng.random_range(-1.0..1.0)).collect();
                // The renderer's layout: 3 colour planes, then the features.
                let mut planes = vec![0.25f32; 3 * hw];
                planes.extend_from_slice(&feats);
                let render = ctx.storage_init("render", &planes);
                let dl = ctx.storage_init("dl", &vec![7.0f32; (3 + f) * hw]);
                let masks = GpuMasks::new(&ctx, &ids, &conf, &cfg);
                let mut enc = ctx.device.create_command_encoder(&Default::default());
                k.clear_sums(&mut enc);
                k.encode_instance(&ctx, &mut enc, &render, &dl, &masks, f, &cfg);
                ctx.queue.submit([enc.finish()]);
                let sums = k.read_sums(&ctx).unwrap();
                let g: Vec<f32> = ctx.read(&dl, 0, (3 + f) * hw).unwrap();
                let f64s: Vec<f64> = feats.iter().map(|&v| v as f64).collect();
                let cpu = instance_loss_f64(&f64s, f, &ids, &conf, &cfg);
                assert_eq!(masks.masks, cpu.masks);
                let tol = |v: f64| 1e-5 * v.abs().max(1e-3);
                assert!(
                    (sums.smooth - cpu.smooth).abs() < tol(cpu.smooth),
                    "{kind:?} m={m}"
                );
                assert!(
                    (sums.contrast - cpu.contrast).abs() < tol(cpu.contrast),
                    "{kind:?} m={m}: contrast gpu {} cpu {}",
                    sums.contrast,
                    cpu.contrast
                );
                assert!((sums.instance(&cfg) - cpu.loss).abs() < tol(cpu.loss));
                // The colour planes are not touched; the feature planes hold the gradient.
                assert!(g[..3 * hw].iter().all(|&v| v == 7.0));
                let scale = cpu.grad.iter().fold(0.0f64, |a, b| a.max(b.abs()));
                for (i, (a, b)) in g[3 * hw..].iter().zip(&cpu.grad).enumerate() {
                    assert!(
                        (*a as f64 - b).abs() <= 1e-4 * scale + 1e-9,
                        "{kind:?} m={m} value {i}: gpu {a} cpu {b}"
                    );
                    if ids[i % hw] < 0 {
                        assert_eq!(*a, 0.0);
                    }
                }
                if m > 1 {
                    assert!(cpu.contrast > 0.0 && scale > 0.0);
                }
            }
        }
    }
}
