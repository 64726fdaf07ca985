//! Where a training iteration's time goes, measured against the adapter's own limit: per stage
//! (project, sort, rasterise, loss, backward, Adam, densify) the wall-clock time with the GPU
//! drained after each stage, the bytes the stage must move at least, and the ratio of the
//! time to that floor at the adapter's copy bandwidth, measured in the same run.
//!
//! Bytes are a lower bound computed from buffer sizes and counts, every buffer read or written
//! once per pass that touches it (caches ignored): with N Gaussians of P floats, V visible
//! splats, I tile intersections, HW pixels, C channels, a radix pass over n pairs moving 20n
//! bytes (count reads keys 4n, scatter reads and writes keys and values 16n):
//!
//! | stage | bytes |
//! | --- | --- |
//! | project | 4NP (rows) + 8N (selection ids in, slots out) + V (48 + 4C) (splat data out) |
//! | sort | 8 · 20V (depth passes) + 32V (tile counts, scan) + 24V + 8I (emission) + Kt · 20I (tile passes) + 4I + 8 tiles |
//! | rasterise | I (36 + 4C) (splat data per tile) + HW (4C + 16) (image, transmittance, last index) |
//! | loss | 348 HW (render and target three times, fifteen row-filtered statistics written and read, nine gradient maps written and read twice, nine row-filtered maps written and read, dL/dimage) |
//! | backward | I (36 + 4C) + 8 · I (6 + C) (gradient atomics) + HW (8 + 4C) + 8NP (rows in, gradients out) + V (16 + 4 (6 + C)) + 32V (statistics) |
//! | Adam | 28NP (rows, gradients, two moments in; rows and moments out) |
//! | densify | N (4P + 16) (decision inputs) + 64N (decisions and their scans) + 12N'P (rows and moments of the new cloud out) + 12NP (in) |
//!
//! Copy bandwidth: a `copy_buffer_to_buffer` of a large buffer, reading and writing each byte
//! once (2 × size per copy). A ratio of 1 would mean a stage runs as fast as moving its bytes
//! once; compute-bound stages (rasterise, backward) sit far above it on every adapter, which is
//! what makes the ratio comparable across adapters.

use std::time::Instant;

use super::adam::{Adam, AdamConfig};
use super::camera::Camera;
use super::densify::DensifyParams;
use super::densify_gpu::GpuDensify;
use super::gpu_loss::LossKernels;
use super::raster::{FrameStats, RenderOptions, Renderer};
use super::reference::RenderSettings;
use super::scene::GpuScene;
use super::{GpuContext, SplatError};

/// One stage's figures (medians over the repetitions).
#[derive(Debug, Clone, PartialEq)]
pub struct StageFigure {
    pub stage: &'static str,
    pub ms: f64,
    /// Lower bound of the bytes the stage moves (see the module doc).
    pub bytes: u64,
    /// `bytes` at the measured copy bandwidth, in ms.
    pub floor_ms: f64,
    /// `ms / floor_ms`.
    pub ratio: f64,
}

/// The figures of one profiled scene.
#[derive(Debug, Clone, PartialEq)]
pub struct StageReport {
    pub n_gaussians: usize,
    pub width: u32,
    pub height: u32,
    pub frame: FrameStats,
    /// Bytes per second of a device-local buffer copy.
    pub copy_bandwidth: f64,
    pub stages: Vec<StageFigure>,
    /// Engine GPU bytes while training this scene, per Gaussian (all live buffers / N).
    pub bytes_per_gaussian: f64,
    /// Frame drawn in bands (visible splats or intersections over one binding).
    pub banded: bool,
    /// A whole step (render, loss, backward, Adam) without the per-stage waits, median ms.
    pub iteration_ms: f64,
}

/// Copy bandwidth in bytes per second: median of `reps` copies of a buffer of `bytes`
/// (capped by the adapter's buffer limit), counting each byte read and written.
pub fn copy_bandwidth(ctx: &GpuContext, bytes: u64, reps: usize) -> Result<f64, SplatError> {
    let size = bytes.min(ctx.limits.max_buffer_size).max(4) & !3;
    let src = ctx.storage("bandwidth src", size);
    let dst = ctx.storage("bandwidth dst", size);
    let mut times = Vec::new();
    for i in 0..reps + 1 {
        let t = Instant::now();
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&src, 0, &dst, 0, size);
        ctx.queue.submit([enc.finish()]);
        ctx.wait()?;
        if i > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    Ok(2.0 * size as f64 / median(&mut times).max(1e-9))
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite times"));
    v[v.len() / 2]
}

/// Submit the photometric loss of the renderer's last image against `target` (λ = 0.2, as
/// training), its gradient into the renderer's dL buffer; no wait.
fn submit_photometric(
    ctx: &GpuContext,
    losses: &mut LossKernels,
    renderer: &Renderer,
    target: &wgpu::Buffer,
    cam: &Camera,
) -> Result<(), SplatError> {
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    losses.clear_sums(&mut enc);
    losses.encode_photometric(
        ctx,
        &mut enc,
        renderer.image_buffer().expect("rendered"),
        target,
        renderer.dl_buffer(),
        (cam.width, cam.height),
        0.2,
        false,
    )?;
    ctx.queue.submit([enc.finish()]);
    Ok(())
}

/// Profile `reps` training steps of `scene` from `cam` against `target` (3 planes at the
/// camera's size): render, L1 + D-SSIM and its gradient, backward with densification
/// statistics, Adam, and one densification with the 3DGS thresholds (its result dropped, the
/// scene unchanged but for the Adam steps). A scene without Adam moments
/// ([`GpuScene::without_optimizer`], for clouds too large to hold them here) skips Adam and
/// densify. Then `reps` whole steps without the waits give [`StageReport::iteration_ms`].
pub fn profile_training_step(
    ctx: &GpuContext,
    scene: &GpuScene,
    cam: &Camera,
    target: &wgpu::Buffer,
    copy_bandwidth: f64,
    reps: usize,
) -> Result<StageReport, SplatError> {
    let fd = scene.feature_dim;
    let mut renderer = Renderer::new(ctx, fd)?;
    let mut losses = LossKernels::new(ctx);
    let adam = Adam::new(ctx, AdamConfig::default());
    let mut dens = GpuDensify::new(ctx);
    let opts = RenderOptions {
        settings: RenderSettings {
            sh_degree: 3,
            feature_dim: fd,
            ..Default::default()
        },
        ..Default::default()
    };
    let lr = vec![1e-4f32; scene.stride];
    let params = DensifyParams {
        grad_threshold: 0.0002,
        percent_dense: 0.01,
        min_opacity: 0.005,
        max_screen_size: None,
        max_world_size: 0.1,
        extent: 4.0,
        max_gaussians: 0,
    };
    let mut names: Vec<&'static str> = Vec::new();
    let mut samples: Vec<Vec<f64>> = Vec::new();
    let mut frame = FrameStats::default();
    let mut peak_live = 0u64;
    // One untimed warm-up step (pipeline compilation, allocation), except for a single
    // repetition (very large clouds), where it would double a long run.
    let warmup = usize::from(reps > 1);
    for rep in 0..reps + warmup {
        renderer.set_profiling(true);
        frame = renderer.forward(ctx, scene, cam, &opts)?;
        let t = Instant::now();
        submit_photometric(ctx, &mut losses, &renderer, target, cam)?;
        ctx.wait()?;
        let loss_s = t.elapsed().as_secs_f64();
        renderer.backward_gpu(ctx, scene, true)?;
        let train = scene.has_optimizer();
        let mut adam_s = 0.0;
        let mut densify_s = 0.0;
        if train {
            let t = Instant::now();
            adam.step(ctx, scene, &lr, rep as u32 + 1)?;
            ctx.wait()?;
            adam_s = t.elapsed().as_secs_f64();
        }
        peak_live = peak_live.max(ctx.live_bytes());
        if train {
            let t = Instant::now();
            let (next, _) = dens.densify(ctx, scene, &params, rep as u64, None)?;
            ctx.wait()?;
            densify_s = t.elapsed().as_secs_f64();
            drop(next);
        }
        let st = renderer.take_stage_times();
        let mut row = vec![
            ("project", st.project),
            ("sort", st.sort),
            ("rasterize", st.rasterize),
            ("loss", loss_s),
            ("backward", st.backward),
        ];
        if train {
            row.extend([("adam", adam_s), ("densify", densify_s)]);
        }
        if names.is_empty() {
            names = row.iter().map(|r| r.0).collect();
            samples = vec![Vec::new(); row.len()];
        }
        if rep >= warmup {
            for (k, r) in row.iter().enumerate() {
                samples[k].push(r.1);
            }
        }
    }
    // Whole steps as training runs them: one wait, when the loss sums are read.
    renderer.set_profiling(false);
    let mut whole = Vec::new();
    for rep in 0..reps.saturating_sub(1 - warmup) {
        let t = Instant::now();
        renderer.forward(ctx, scene, cam, &opts)?;
        submit_photometric(ctx, &mut losses, &renderer, target, cam)?;
        renderer.backward_gpu(ctx, scene, true)?;
        if scene.has_optimizer() {
            adam.step(ctx, scene, &lr, (reps + 1 + rep) as u32 + 1)?;
        }
        losses.read_sums(ctx)?;
        whole.push(t.elapsed().as_secs_f64());
    }
    let bytes = stage_bytes(scene, cam, frame, renderer.channels() as u64);
    let stages: Vec<StageFigure> = names
        .iter()
        .zip(samples.iter_mut())
        .map(|(&stage, s)| {
            let ms = median(s) * 1e3;
            let b = bytes(stage);
            let floor_ms = b as f64 / copy_bandwidth * 1e3;
            StageFigure {
                stage,
                ms,
                bytes: b,
                floor_ms,
                ratio: ms / floor_ms.max(1e-12),
            }
        })
        .collect();
    // With a single repetition: the sum of the stages of a step (each of which waited).
    let iteration_ms = if whole.is_empty() {
        stages
            .iter()
            .filter(|s: &&StageFigure| s.stage != "densify")
            .map(|s| s.ms)
            .sum()
    } else {
        median(&mut whole) * 1e3
    };
    Ok(StageReport {
        n_gaussians: scene.len(),
        width: cam.width,
        height: cam.height,
        frame,
        copy_bandwidth,
        stages,
        bytes_per_gaussian: peak_live as f64 / scene.len().max(1) as f64,
        banded: renderer.is_banded(),
        iteration_ms,
    })
}

/// The lower bound of bytes each stage moves (the table of the module doc).
fn stage_bytes(
    scene: &GpuScene,
    cam: &Camera,
    frame: FrameStats,
    c: u64,
) -> impl Fn(&str) -> u64 + use<> {
    let n = scene.len() as u64;
    let p = scene.stride as u64;
    let v = frame.visible as u64;
    let i = frame.intersections as u64;
    let hw = cam.width as u64 * cam.height as u64;
    let (tx, ty) = cam.tiles();
    let tiles = tx as u64 * ty as u64;
    let tile_passes = (32 - (tiles.saturating_sub(1) as u32).leading_zeros()).div_ceil(4) as u64;
    move |stage| match stage {
        "project" => 4 * n * p + 8 * n + v * (48 + 4 * c),
        "sort" => 8 * 20 * v + 32 * v + 24 * v + 8 * i + tile_passes * 20 * i + 4 * i + 8 * tiles,
        "rasterize" => i * (36 + 4 * c) + hw * (4 * c + 16),
        "loss" => 348 * hw,
        "backward" => {
            i * (36 + 4 * c)
                + 8 * i * (6 + c)
                + hw * (8 + 4 * c)
                + 8 * n * p
                + v * (16 + 4 * (6 + c))
                + 32 * v
        }
        "adam" => 28 * n * p,
        // The new cloud's size varies; count it as the old one's (a lower bound when it grows).
        "densify" => n * (4 * p + 16) + 64 * n + 12 * n * p + 12 * n * p,
        _ => 0,
    }
}

/// `n` random Gaussians (no features) filling a box 2.5–4.5 units in front of a camera at the
/// origin looking along +z; sizes shrink with the cube root of `n`, so the total splat area
/// stays roughly constant (the `bench splat` scenes).
pub fn synthetic_scene(n: usize, seed: u64) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let p = super::layout::stride(0);
    let mut rows = vec![0.0f32; n * p];
    let s = 0.02 * (100_000.0 / n.max(1) as f32).cbrt();
    for r in rows.chunks_exact_mut(p) {
        r[0] = rng.random_range(-1.5..1.5);
        r[1] = rng.random_range(-1.5..1.5);
        r[2] = rng.random_range(2.5..4.5);
        for k in 0..3 {
            r[3 + k] = (s * rng.random_range(0.5f32..2.0)).ln();
        }
        r[6] = 1.0;
        r[7] = rng.random_range(-0.5..0.5);
        r[10] = rng.random_range(-1.0..2.0);
        for k in 0..48 {
            r[11 + k] = rng.random_range(-0.3..0.3);
        }
    }
    rows
}

/// The camera of the synthetic scenes: at the origin, looking along +z, 50° vertical field of
/// view.
pub fn synthetic_camera(width: u32, height: u32) -> Result<Camera, SplatError> {
    Camera::look_at(
        glam::DVec3::ZERO,
        glam::DVec3::new(0.0, 0.0, 1.0),
        glam::DVec3::new(0.0, -1.0, 0.0),
        50.0,
        width,
        height,
    )
}

/// Write `rows` as `dir/gaussians.ply` (Inria 3DGS layout, SH degree 3) and `cam` as
/// `dir/camera.json` ({width, height, fx, fy, cx, cy, world_to_camera: 4×4 row-major, OpenCV
/// axes}): the scene `scripts/gsplat_bench.py` replays.
pub fn export_scene(
    dir: &std::path::Path,
    rows: &[f32],
    feature_dim: usize,
    cam: &Camera,
) -> Result<(), SplatError> {
    let io = |file: &std::path::Path| {
        let file = file.display().to_string();
        move |source| SplatError::Io { file, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let cloud = super::layout::cloud_from_rows(rows, feature_dim, 3);
    let ply = crate::scene::try_write_ply(&cloud)
        .map_err(|e| SplatError::invalid("export", e.to_string()))?;
    let ply_path = dir.join("gaussians.ply");
    std::fs::write(&ply_path, ply).map_err(io(&ply_path))?;
    let r = cam.rotation;
    let t = cam.translation;
    let m = [
        [r.x_axis.x, r.y_axis.x, r.z_axis.x, t.x],
        [r.x_axis.y, r.y_axis.y, r.z_axis.y, t.y],
        [r.x_axis.z, r.y_axis.z, r.z_axis.z, t.z],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let json = serde_json::json!({
        "width": cam.width,
        "height": cam.height,
        "fx": cam.fx,
        "fy": cam.fy,
        "cx": cam.cx,
        "cy": cam.cy,
        "world_to_camera": m,
    });
    let cam_path = dir.join("camera.json");
    std::fs::write(&cam_path, json.to_string()).map_err(io(&cam_path))?;
    Ok(())
}
