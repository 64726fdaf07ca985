//! The GPU renderer: projection, depth sort, tile binning, tile sort, rasterisation, and the
//! backward of all of it.
//!
//! Forward, per frame: (1) `splat_project` per chunk gives every visible Gaussian a splat slot
//! and counts splats and tile intersections; the host reads the two counters back (one sync
//! per frame) and grows buffers if needed; (2) splats are radix-sorted by depth, their tile
//! counts scanned into offsets, one (tile, slot) pair emitted per touched 16×16 tile in depth
//! order, and the pairs stably radix-sorted by tile id only (so each tile stays front to
//! back); (3) per-tile ranges are found and `splat_rasterize` composites each tile.
//!
//! Backward: `splat_rasterize_backward` gives splat-space gradients (2D mean, conic, opacity,
//! colour/features), then `splat_project_backward` per chunk writes the gradient of every
//! parameter and accumulates the densification statistics.
//!
//! Invariants: per-frame buffers never exceed the binding limit (an error says which one
//! would); the forward keeps only the final transmittance and last contributor per pixel
//! for the backward; results of a frame stay valid until the next `forward`.

use super::GpuContext;
use super::SplatError;
use super::camera::{Camera, DILATION, NEAR_PLANE, TILE};
use super::device::{GpuBuffer, grid};
use super::reference::RenderSettings;
use super::scene::GpuScene;
use super::shaders;
use super::sort::{PrefixSum, RadixSort, SortKernels, SortedIn};

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct CameraUniform {
    view: [[f32; 4]; 3],
    campos: [f32; 4],
    intr: [f32; 4],
    clip: [f32; 4],
    bg: [f32; 4],
    dims: [u32; 4],
    cfg: [u32; 4],
    cfg2: [u32; 4],
    cfg3: [u32; 4],
    cfg4: [u32; 4],
}
const _: () = assert!(std::mem::size_of::<CameraUniform>() == 192);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct CountUniform {
    n: u32,
    pad: [u32; 3],
}

/// What to draw besides the camera.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RenderOptions {
    pub settings: RenderSettings,
    /// Draw only Gaussians whose selection id (see [`GpuScene::write_select`]) equals this.
    pub select: Option<u32>,
    /// Accumulate densification statistics in the backward pass.
    pub accumulate_stats: bool,
}

/// Which backward rasteriser a [`Renderer`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BackwardKernel {
    /// `splat_rasterize_backward`: workgroup-memory compare-exchange per lane.
    Plain,
    /// `splat_rasterize_backward_subgroup`: summed across the subgroup first (needs SUBGROUP).
    Subgroup,
}

impl BackwardKernel {
    /// The faster kernel the adapter can run: subgroup where offered.
    pub fn for_adapter(ctx: &GpuContext) -> BackwardKernel {
        if ctx.has_subgroups() {
            BackwardKernel::Subgroup
        } else {
            BackwardKernel::Plain
        }
    }

    fn shader(self) -> &'static str {
        match self {
            BackwardKernel::Plain => "splat_rasterize_backward",
            BackwardKernel::Subgroup => "splat_rasterize_backward_subgroup",
        }
    }
}

/// Counts of one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameStats {
    pub visible: u32,
    pub intersections: u32,
}

struct Kernels {
    project: wgpu::ComputePipeline,
    project_bwd: wgpu::ComputePipeline,
    raster: wgpu::ComputePipeline,
    raster_bwd: wgpu::ComputePipeline,
    gather: wgpu::ComputePipeline,
    emit: wgpu::ComputePipeline,
    ranges: wgpu::ComputePipeline,
}

#[derive(Default)]
struct SlotBuffers {
    cap: u64,
    geo_a: Option<GpuBuffer>,
    geo_b: Option<GpuBuffer>,
    colors: Option<GpuBuffer>,
    meta: Option<GpuBuffer>,
    depth_keys: Option<GpuBuffer>,
    depth_vals: Option<GpuBuffer>,
    counts: Option<GpuBuffer>,
    grad_a: Option<GpuBuffer>,
    grad_b: Option<GpuBuffer>,
    grad_c: Option<GpuBuffer>,
}

#[derive(Default)]
struct PixelBuffers {
    /// Pixels and tiles the buffers hold.
    hw: u64,
    tiles: u64,
    out: Option<GpuBuffer>,
    final_t: Option<GpuBuffer>,
    last: Option<GpuBuffer>,
    dl: Option<GpuBuffer>,
    ranges: Option<GpuBuffer>,
}

/// A reusable renderer for one channel count (3 colours + features).
pub struct Renderer {
    channels: u32,
    batch: u32,
    backward: BackwardKernel,
    k: Kernels,
    sk: SortKernels,
    cam_u: GpuBuffer,
    v_u: GpuBuffer,
    i_u: GpuBuffer,
    counters: GpuBuffer,
    slots: SlotBuffers,
    isect_cap: u64,
    isect_keys: Option<GpuBuffer>,
    isect_vals: Option<GpuBuffer>,
    pix: PixelBuffers,
    depth_sort: RadixSort,
    tile_sort: RadixSort,
    scan: PrefixSum,
    frame: Option<Frame>,
    /// Set when the last frame was drawn in bands.
    banded: Option<Banded>,
    /// The frame-sized image and dL/dimage of a banded frame.
    full: Option<(GpuBuffer, GpuBuffer)>,
    profile: Option<StageTimes>,
    binding_cap: Option<u64>,
}

/// Wall-clock seconds per renderer stage, accumulated while profiling
/// ([`Renderer::set_profiling`]); each stage then ends with a wait for the GPU.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    /// Projection, including the read-back of the frame's counts.
    pub project: f64,
    /// Depth sort, tile counts and offsets, intersection emission, tile sort, tile ranges.
    pub sort: f64,
    /// Compositing.
    pub rasterize: f64,
    /// Rasteriser backward and projection backward.
    pub backward: f64,
}

/// What the backward pass needs from the last forward pass.
struct Frame {
    cam: CameraUniform,
    tile_sorted: SortedIn,
    n_tiles: u32,
    width: u32,
    height: u32,
}

fn camera_uniform(
    cam: &Camera,
    frame: &Camera,
    opts: &RenderOptions,
    stride: usize,
    slot_cap: u64,
    channels: u32,
) -> CameraUniform {
    let r = cam.rotation.to_cols_array_2d();
    let t = cam.translation;
    let c = cam.center();
    // A band keeps the whole frame's clamp limits and NDC scale, so it projects (and reports
    // statistics) exactly as the frame does.
    let (lx, ly) = frame.clamp_limits();
    let (tx, ty) = cam.tiles();
    let st = &opts.settings;
    CameraUniform {
        view: [
            [r[0][0] as f32, r[1][0] as f32, r[2][0] as f32, t.x as f32],
            [r[0][1] as f32, r[1][1] as f32, r[2][1] as f32, t.y as f32],
            [r[0][2] as f32, r[1][2] as f32, r[2][2] as f32, t.z as f32],
        ],
        campos: [c.x as f32, c.y as f32, c.z as f32, 0.0],
        intr: [cam.fx as f32, cam.fy as f32, cam.cx as f32, cam.cy as f32],
        clip: [lx as f32, ly as f32, NEAR_PLANE as f32, DILATION as f32],
        bg: [st.background[0], st.background[1], st.background[2], 0.0],
        dims: [cam.width, cam.height, tx, ty],
        cfg: [
            stride as u32,
            st.feature_dim as u32,
            st.sh_degree.min(3),
            st.antialias as u32,
        ],
        cfg2: [
            opts.select.is_some() as u32,
            opts.select.unwrap_or(0),
            slot_cap.min(u32::MAX as u64) as u32,
            channels,
        ],
        cfg3: [
            opts.accumulate_stats as u32,
            st.scale_modifier.to_bits(),
            st.opacity_modifier.to_bits(),
            st.depth_threshold.unwrap_or(0.0).to_bits(),
        ],
        cfg4: [frame.width, frame.height, 0, 0],
    }
}

fn need(b: &Option<GpuBuffer>) -> &wgpu::Buffer {
    &b.as_ref().expect("allocated before use").buffer
}

/// The camera of rows `y0..y1` of `cam`'s image (full width).
fn band_camera(cam: &Camera, y0: u32, y1: u32) -> Camera {
    Camera {
        height: y1 - y0,
        cy: cam.cy - y0 as f64,
        ..*cam
    }
}

/// `k` bands of whole tile rows covering `height` rows, as equal as the tiles allow.
fn band_rows(height: u32, k: u32) -> Vec<(u32, u32)> {
    let tiles = height.div_ceil(TILE);
    let per = tiles.div_ceil(k.max(1)).max(1);
    (0..tiles)
        .step_by(per as usize)
        .map(|t| (t * TILE, ((t + per) * TILE).min(height)))
        .collect()
}

/// How a frame (or band) went: drawn, or too large for one binding.
enum Fit {
    Drawn(FrameStats),
    Overflow(FrameStats),
}

/// A frame drawn in horizontal bands, one band at a time (see the module doc).
struct Banded {
    cam: Camera,
    opts: RenderOptions,
    bands: Vec<(u32, u32)>,
}

impl Renderer {
    /// A renderer for `feature_dim` feature channels (0..=16).
    pub fn new(ctx: &GpuContext, feature_dim: usize) -> Result<Renderer, SplatError> {
        let channels = 3 + feature_dim as u32;
        let batch = shaders::raster_batch(channels, ctx.limits.max_compute_workgroup_storage_size);
        Self::with_batch(ctx, feature_dim, batch)
    }

    /// As [`Renderer::new`] with an explicit splat batch size (a power of two, 16..=256, that
    /// fits the adapter's workgroup memory); tests use small batches to cover batch seams.
    pub fn with_batch(
        ctx: &GpuContext,
        feature_dim: usize,
        batch: u32,
    ) -> Result<Renderer, SplatError> {
        Self::with_kernels(ctx, feature_dim, batch, BackwardKernel::for_adapter(ctx))
    }

    /// As [`Renderer::with_batch`] with an explicit backward rasteriser (tests run both);
    /// refuses [`BackwardKernel::Subgroup`] on an adapter without SUBGROUP.
    pub fn with_kernels(
        ctx: &GpuContext,
        feature_dim: usize,
        batch: u32,
        backward: BackwardKernel,
    ) -> Result<Renderer, SplatError> {
        let ppt = shaders::pixels_per_thread(ctx.adapter.get_info().device_type);
        Self::with_layout(ctx, feature_dim, batch, backward, ppt)
    }

    /// As [`Renderer::with_kernels`] with an explicit number of pixels per rasteriser thread
    /// (4 or 16; [`shaders::pixels_per_thread`] picks one for the adapter, tests run both).
    pub fn with_layout(
        ctx: &GpuContext,
        feature_dim: usize,
        batch: u32,
        backward: BackwardKernel,
        ppt: u32,
    ) -> Result<Renderer, SplatError> {
        if ppt != 4 && ppt != 16 {
            return Err(SplatError::invalid(
                "pixels per thread",
                format!("{ppt} is neither 4 nor 16"),
            ));
        }
        if backward == BackwardKernel::Subgroup && !ctx.has_subgroups() {
            return Err(SplatError::invalid(
                "backward",
                "the subgroup backward rasteriser needs an adapter with SUBGROUP",
            ));
        }
        if feature_dim > super::layout::MAX_FEATURES {
            return Err(SplatError::invalid(
                "feature_dim",
                format!("{feature_dim} exceeds 16"),
            ));
        }
        let channels = 3 + feature_dim as u32;
        if !batch.is_power_of_two()
            || !(16..=256).contains(&batch)
            || shaders::raster_shared_bytes(channels, batch)
                > ctx.limits.max_compute_workgroup_storage_size
        {
            return Err(SplatError::invalid(
                "batch",
                format!("{batch} is not a power of two in 16..=256 that fits"),
            ));
        }
        let p = |name: &str| shaders::pipeline_with(ctx, name, channels, batch, ppt);
        let k = Kernels {
            project: p("splat_project"),
            project_bwd: p("splat_project_backward"),
            raster: p("splat_rasterize"),
            raster_bwd: p(backward.shader()),
            gather: p("splat_gather_counts"),
            emit: p("splat_emit"),
            ranges: p("splat_tile_ranges"),
        };
        Ok(Renderer {
            channels,
            batch,
            backward,
            k,
            sk: SortKernels::new(ctx),
            cam_u: ctx.uniform("camera", std::mem::size_of::<CameraUniform>() as u64),
            v_u: ctx.uniform("visible count", 16),
            i_u: ctx.uniform("intersection count", 16),
            counters: ctx.storage("counters", 8),
            slots: SlotBuffers::default(),
            isect_cap: 0,
            isect_keys: None,
            isect_vals: None,
            pix: PixelBuffers::default(),
            depth_sort: RadixSort::default(),
            tile_sort: RadixSort::default(),
            scan: PrefixSum::default(),
            frame: None,
            banded: None,
            full: None,
            profile: None,
            binding_cap: None,
        })
    }

    /// Colour plus feature channels this renderer produces.
    pub fn channels(&self) -> usize {
        self.channels as usize
    }

    /// Splat slots the current frame buffers hold: a Gaussian whose `slot_of` entry is below
    /// this was drawn in the last frame (used by the gradient-norm statistic).
    pub fn slot_capacity(&self) -> u32 {
        self.slots.cap.min(u32::MAX as u64) as u32
    }

    /// Splats per shared-memory batch in the raster kernels (adapter dependent).
    pub fn batch(&self) -> u32 {
        self.batch
    }

    /// The backward rasteriser this renderer runs.
    pub fn backward_kernel(&self) -> BackwardKernel {
        self.backward
    }

    fn check_binding(ctx: &GpuContext, what: &str, bytes: u64) -> Result<(), SplatError> {
        if bytes > ctx.max_binding() {
            return Err(SplatError::TooLarge {
                what: what.into(),
                needed: bytes,
                limit: ctx.max_binding(),
            });
        }
        Ok(())
    }

    /// The binding size per-frame buffers are held to: the adapter's, or the test cap.
    fn binding(&self, ctx: &GpuContext) -> u64 {
        self.binding_cap
            .map_or(ctx.max_binding(), |c| c.min(ctx.max_binding()))
    }

    /// Splat slots one binding can hold (the widest per-slot buffer decides).
    fn max_slots(&self, ctx: &GpuContext) -> u64 {
        self.binding(ctx) / (16u64.max(4 * self.channels as u64))
    }

    /// Tile intersections one binding can hold.
    fn max_intersections(&self, ctx: &GpuContext) -> u64 {
        self.binding(ctx) / 4
    }

    /// Hold per-frame splat and intersection buffers to `bytes` per binding (below the
    /// adapter's limit), so tests can draw banded frames of small scenes.
    #[doc(hidden)]
    pub fn set_binding_cap(&mut self, bytes: Option<u64>) {
        self.binding_cap = bytes;
    }

    fn ensure_slots(&mut self, ctx: &GpuContext, n: u64) {
        if self.slots.cap >= n && self.slots.geo_a.is_some() {
            return;
        }
        let c = self.channels as u64;
        let cap = (n + n / 4).max(1024).min(self.max_slots(ctx));
        let s = &mut self.slots;
        s.cap = cap;
        s.geo_a = Some(ctx.storage("geo_a", cap * 16));
        s.geo_b = Some(ctx.storage("geo_b", cap * 16));
        s.colors = Some(ctx.storage("colors", cap * 4 * c));
        s.meta = Some(ctx.storage("slot_meta", cap * 16));
        s.depth_keys = Some(ctx.storage("depth keys", cap * 4));
        s.depth_vals = Some(ctx.storage("depth vals", cap * 4));
        s.counts = Some(ctx.storage("tile counts", cap * 4));
        s.grad_a = Some(ctx.storage("grad_a", cap * 16));
        s.grad_b = Some(ctx.storage("grad_b", cap * 8));
        s.grad_c = Some(ctx.storage("grad_c", cap * 4 * c));
    }

    /// Pixel buffers for `cam` (kept while large enough: the bands of a frame share them).
    fn ensure_pixels(&mut self, ctx: &GpuContext, cam: &Camera) -> Result<(), SplatError> {
        let hw = cam.width as u64 * cam.height as u64;
        let (tx, ty) = cam.tiles();
        let tiles = tx as u64 * ty as u64;
        if self.pix.hw >= hw && self.pix.tiles >= tiles && self.pix.out.is_some() {
            return Ok(());
        }
        let c = self.channels as u64;
        Self::check_binding(ctx, "output image", hw * 4 * (c + 2))?;
        self.pix = PixelBuffers {
            hw,
            tiles,
            out: Some(ctx.storage("image", hw * 4 * (c + 2))),
            final_t: Some(ctx.storage("final T", hw * 4)),
            last: Some(ctx.storage("last index", hw * 4)),
            dl: Some(ctx.storage("dL/dimage", hw * 4 * c)),
            ranges: Some(ctx.storage("tile ranges", tiles * 8)),
        };
        Ok(())
    }

    fn project(
        &mut self,
        ctx: &GpuContext,
        scene: &GpuScene,
        cu: &CameraUniform,
    ) -> Result<FrameStats, SplatError> {
        let t0 = std::time::Instant::now();
        ctx.queue
            .write_buffer(&self.cam_u, 0, bytemuck::bytes_of(cu));
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        enc.clear_buffer(&self.counters, 0, None);
        let s = &self.slots;
        for c in &scene.chunks {
            if c.count == 0 {
                continue;
            }
            let bg = shaders::bind(
                ctx,
                &self.k.project,
                &[
                    &self.cam_u,
                    &c.uniform,
                    &c.params,
                    &c.select,
                    &c.slot_of,
                    &self.counters,
                    need(&s.geo_a),
                    need(&s.geo_b),
                    need(&s.colors),
                    need(&s.meta),
                    need(&s.depth_keys),
                    need(&s.depth_vals),
                ],
            );
            shaders::dispatch(&mut enc, &self.k.project, &bg, grid(c.count as u64, 256));
        }
        ctx.queue.submit([enc.finish()]);
        let counts: Vec<u32> = ctx.read(&self.counters, 0, 2)?;
        if let Some(p) = &mut self.profile {
            p.project += t0.elapsed().as_secs_f64();
        }
        Ok(FrameStats {
            visible: counts[0],
            intersections: counts[1],
        })
    }

    /// Render `scene` from `cam`. Results stay on the GPU until [`Renderer::read_image`].
    ///
    /// A frame whose visible splats or tile intersections exceed one storage binding is drawn
    /// in horizontal bands of whole tile rows (each band a camera of the same intrinsics with
    /// the principal point moved), band images copied into the frame's image; the stats are
    /// then sums over bands (a splat straddling two bands counts in both).
    pub fn forward(
        &mut self,
        ctx: &GpuContext,
        scene: &GpuScene,
        cam: &Camera,
        opts: &RenderOptions,
    ) -> Result<FrameStats, SplatError> {
        if scene.feature_dim != opts.settings.feature_dim
            || self.channels as usize != opts.settings.channels()
        {
            return Err(SplatError::invalid(
                "feature_dim",
                format!(
                    "scene has {}, settings {}, renderer {}",
                    scene.feature_dim,
                    opts.settings.feature_dim,
                    self.channels - 3
                ),
            ));
        }
        if let Some(tau) = opts.settings.depth_threshold
            && !(tau > 0.0 && tau < 1.0)
        {
            return Err(SplatError::invalid(
                "depth_threshold",
                format!("{tau} is not in (0, 1)"),
            ));
        }
        self.frame = None;
        self.banded = None;
        match self.forward_band(ctx, scene, cam, cam, opts)? {
            Fit::Drawn(stats) => Ok(stats),
            Fit::Overflow(stats) => self.forward_banded(ctx, scene, cam, opts, stats),
        }
    }

    /// Bands needed for `stats` of the whole frame, with a quarter of headroom.
    fn bands_for(&self, ctx: &GpuContext, stats: FrameStats) -> u32 {
        let by_slots = (stats.visible as u64 * 5 / 4).div_ceil(self.max_slots(ctx));
        let by_isect = (stats.intersections as u64 * 5 / 4).div_ceil(self.max_intersections(ctx));
        by_slots.max(by_isect).clamp(2, 1 << 16) as u32
    }

    fn forward_banded(
        &mut self,
        ctx: &GpuContext,
        scene: &GpuScene,
        cam: &Camera,
        opts: &RenderOptions,
        whole: FrameStats,
    ) -> Result<FrameStats, SplatError> {
        let hw = cam.width as u64 * cam.height as u64;
        let c = self.channels as u64;
        Self::check_binding(ctx, "output image", hw * 4 * (c + 2))?;
        if self
            .full
            .as_ref()
            .is_none_or(|(o, _)| o.size < hw * 4 * (c + 2))
        {
            self.full = Some((
                ctx.storage("image (banded frame)", hw * 4 * (c + 2)),
                ctx.storage("dL/dimage (banded frame)", hw * 4 * c),
            ));
        }
        let mut k = self.bands_for(ctx, whole);
        loop {
            let bands = band_rows(cam.height, k);
            let mut total = FrameStats::default();
            let mut fits = true;
            for &(y0, y1) in &bands {
                let bc = band_camera(cam, y0, y1);
                match self.forward_band(ctx, scene, &bc, cam, opts)? {
                    Fit::Drawn(s) => {
                        total.visible += s.visible;
                        total.intersections += s.intersections;
                        self.copy_band_rows(ctx, cam, y0, y1, true);
                    }
                    Fit::Overflow(_) => {
                        fits = false;
                        break;
                    }
                }
            }
            if fits {
                self.banded = Some(Banded {
                    cam: *cam,
                    opts: opts.clone(),
                    bands,
                });
                return Ok(total);
            }
            if bands.len() as u32 >= cam.height.div_ceil(TILE) {
                return Err(SplatError::TooLarge {
                    what: "splats of one tile row of the frame".into(),
                    needed: whole.visible as u64 * 16,
                    limit: ctx.max_binding(),
                });
            }
            k *= 2;
        }
    }

    /// Copy the current band's image planes into the frame image (`to_frame`), or the frame's
    /// dL/dimage rows into the band's (`!to_frame`).
    fn copy_band_rows(&self, ctx: &GpuContext, cam: &Camera, y0: u32, y1: u32, to_frame: bool) {
        let (full_out, full_dl) = self.full.as_ref().expect("banded buffers");
        let w = cam.width as u64;
        let hw = w * cam.height as u64;
        let bhw = w * (y1 - y0) as u64;
        let row0 = y0 as u64 * w;
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        if to_frame {
            for plane in 0..self.channels as u64 + 2 {
                enc.copy_buffer_to_buffer(
                    need(&self.pix.out),
                    plane * bhw * 4,
                    full_out,
                    (plane * hw + row0) * 4,
                    bhw * 4,
                );
            }
        } else {
            for plane in 0..self.channels as u64 {
                enc.copy_buffer_to_buffer(
                    full_dl,
                    (plane * hw + row0) * 4,
                    need(&self.pix.dl),
                    plane * bhw * 4,
                    bhw * 4,
                );
            }
        }
        ctx.queue.submit([enc.finish()]);
    }

    /// Draw `cam` (the frame, or one band of `frame`) if its splats and intersections fit one
    /// binding; leaves the frame state for [`Renderer::backward`].
    fn forward_band(
        &mut self,
        ctx: &GpuContext,
        scene: &GpuScene,
        cam: &Camera,
        frame: &Camera,
        opts: &RenderOptions,
    ) -> Result<Fit, SplatError> {
        self.frame = None;
        self.ensure_pixels(ctx, cam)?;
        self.ensure_slots(
            ctx,
            (scene.len() as u64 / 4)
                .max(1024)
                .min(scene.len().max(1) as u64),
        );
        let mut cu = camera_uniform(
            cam,
            frame,
            opts,
            scene.stride,
            self.slots.cap,
            self.channels,
        );
        let mut stats = self.project(ctx, scene, &cu)?;
        if stats.visible as u64 > self.max_slots(ctx)
            || stats.intersections as u64 > self.max_intersections(ctx)
        {
            return Ok(Fit::Overflow(stats));
        }
        if stats.visible as u64 > self.slots.cap {
            self.ensure_slots(ctx, stats.visible as u64);
            cu = camera_uniform(
                cam,
                frame,
                opts,
                scene.stride,
                self.slots.cap,
                self.channels,
            );
            stats = self.project(ctx, scene, &cu)?;
        }
        let n_isect = stats.intersections as u64;
        if self.isect_cap < n_isect || self.isect_keys.is_none() {
            let cap = (n_isect + n_isect / 4)
                .max(4096)
                .min(self.max_intersections(ctx));
            self.isect_keys = Some(ctx.storage("isect keys", cap * 4));
            self.isect_vals = Some(ctx.storage("isect vals", cap * 4));
            self.isect_cap = cap;
        }
        let v = stats.visible;
        let (tx, ty) = cam.tiles();
        let n_tiles = tx * ty;
        ctx.queue.write_buffer(
            &self.v_u,
            0,
            bytemuck::bytes_of(&CountUniform { n: v, pad: [0; 3] }),
        );
        ctx.queue.write_buffer(
            &self.i_u,
            0,
            bytemuck::bytes_of(&CountUniform {
                n: stats.intersections,
                pad: [0; 3],
            }),
        );
        let t_sort = std::time::Instant::now();
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        let s = &self.slots;
        let (dk, dv) = (need(&s.depth_keys).clone(), need(&s.depth_vals).clone());
        let depth_sorted = self
            .depth_sort
            .encode(ctx, &self.sk, &mut enc, &dk, &dv, v, 32);
        let sorted_slots = match depth_sorted {
            SortedIn::Input => dv.clone(),
            SortedIn::Scratch => self.depth_sort.scratch().1.clone(),
        };
        let counts = need(&s.counts).clone();
        let bg = shaders::bind(
            ctx,
            &self.k.gather,
            &[&self.v_u, &sorted_slots, need(&s.meta), &counts],
        );
        shaders::dispatch(&mut enc, &self.k.gather, &bg, grid(v as u64, 256));
        self.scan.encode(ctx, &self.sk, &mut enc, &counts, v);
        let (ik, iv) = (
            need(&self.isect_keys).clone(),
            need(&self.isect_vals).clone(),
        );
        let bg = shaders::bind(
            ctx,
            &self.k.emit,
            &[
                &self.cam_u,
                &self.v_u,
                &sorted_slots,
                &counts,
                need(&s.meta),
                &ik,
                &iv,
            ],
        );
        shaders::dispatch(&mut enc, &self.k.emit, &bg, grid(v as u64, 256));
        let tile_bits = 32 - n_tiles.saturating_sub(1).leading_zeros();
        let tile_sorted = self.tile_sort.encode(
            ctx,
            &self.sk,
            &mut enc,
            &ik,
            &iv,
            stats.intersections,
            tile_bits,
        );
        let (sk_, sv_) = match tile_sorted {
            SortedIn::Input => (ik.clone(), iv.clone()),
            SortedIn::Scratch => {
                let (a, b) = self.tile_sort.scratch();
                (a.clone(), b.clone())
            }
        };
        let ranges = need(&self.pix.ranges).clone();
        enc.clear_buffer(&ranges, 0, None);
        let bg = shaders::bind(ctx, &self.k.ranges, &[&self.i_u, &sk_, &ranges]);
        shaders::dispatch(
            &mut enc,
            &self.k.ranges,
            &bg,
            grid(stats.intersections as u64, 256),
        );
        if let Some(p) = &mut self.profile {
            ctx.queue.submit([enc.finish()]);
            ctx.wait()?;
            p.sort += t_sort.elapsed().as_secs_f64();
            enc = ctx.device.create_command_encoder(&Default::default());
        }
        let t_raster = std::time::Instant::now();
        let s = &self.slots;
        let bg = shaders::bind(
            ctx,
            &self.k.raster,
            &[
                &self.cam_u,
                need(&s.geo_a),
                need(&s.geo_b),
                need(&s.colors),
                &sv_,
                &ranges,
                need(&self.pix.out),
                need(&self.pix.final_t),
                need(&self.pix.last),
            ],
        );
        shaders::dispatch(&mut enc, &self.k.raster, &bg, grid(n_tiles as u64, 1));
        ctx.queue.submit([enc.finish()]);
        if let Some(p) = &mut self.profile {
            ctx.wait()?;
            p.rasterize += t_raster.elapsed().as_secs_f64();
        }
        self.frame = Some(Frame {
            cam: cu,
            tile_sorted,
            n_tiles,
            width: cam.width,
            height: cam.height,
        });
        Ok(Fit::Drawn(stats))
    }

    /// The last frame's image: `channels` planes, then expected depth, then alpha.
    pub fn read_image(&self, ctx: &GpuContext) -> Result<Vec<f32>, SplatError> {
        let (buf, w, h) = self.frame_image()?;
        ctx.read(buf, 0, (w * h) as usize * (self.channels as usize + 2))
    }

    fn frame_image(&self) -> Result<(&wgpu::Buffer, u32, u32), SplatError> {
        if let Some(b) = &self.banded {
            let (out, _) = self.full.as_ref().expect("banded buffers");
            return Ok((out, b.cam.width, b.cam.height));
        }
        let f = self
            .frame
            .as_ref()
            .ok_or_else(|| SplatError::invalid("frame", "no forward pass yet"))?;
        Ok((need(&self.pix.out), f.width, f.height))
    }

    /// The output buffer of the last frame (planar, as [`Renderer::read_image`]).
    pub fn image_buffer(&self) -> Option<&wgpu::Buffer> {
        self.frame_image().ok().map(|(b, _, _)| b)
    }

    /// The dL/dimage buffer of the last frame (`channels` planes of its pixels), which
    /// [`Renderer::backward_gpu`] reads: a loss on the GPU writes its gradient here.
    pub fn dl_buffer(&self) -> Option<&wgpu::Buffer> {
        if self.banded.is_some() {
            return self.full.as_ref().map(|(_, dl)| &dl.buffer);
        }
        self.frame.as_ref()?;
        self.pix.dl.as_ref().map(|b| &b.buffer)
    }

    /// Whether the last frame was drawn in bands.
    pub fn is_banded(&self) -> bool {
        self.banded.is_some()
    }

    /// Backward of the last frame: `dl_dimage` holds `channels` planes of dL/d(output).
    /// Writes parameter gradients into the scene's gradient buffers (zero for Gaussians that
    /// were not drawn) and, if asked, accumulates densification statistics.
    pub fn backward(
        &mut self,
        ctx: &GpuContext,
        scene: &GpuScene,
        dl_dimage: &[f32],
        accumulate_stats: bool,
    ) -> Result<(), SplatError> {
        let (_, w, h) = self
            .frame_image()
            .map_err(|_| SplatError::invalid("frame", "backward before forward"))?;
        let hw = (w * h) as usize;
        if dl_dimage.len() != hw * self.channels as usize {
            return Err(SplatError::invalid(
                "dl_dimage",
                format!(
                    "expected {} values, got {}",
                    hw * self.channels as usize,
                    dl_dimage.len()
                ),
            ));
        }
        let dl = self.dl_buffer().expect("frame drawn");
        ctx.queue
            .write_buffer(dl, 0, bytemuck::cast_slice(dl_dimage));
        self.backward_gpu(ctx, scene, accumulate_stats)
    }

    /// Backward of the last frame from the dL/dimage already in [`Renderer::dl_buffer`].
    pub fn backward_gpu(
        &mut self,
        ctx: &GpuContext,
        scene: &GpuScene,
        accumulate_stats: bool,
    ) -> Result<(), SplatError> {
        let t0 = std::time::Instant::now();
        if let Some(b) = self.banded.take() {
            // Each band is drawn again (its tile lists are gone), given its rows of the
            // frame's dL/dimage, and adds its gradients to those of the bands before it.
            for (i, &(y0, y1)) in b.bands.iter().enumerate() {
                let bc = band_camera(&b.cam, y0, y1);
                let profile = self.profile.take();
                let fit = self.forward_band(ctx, scene, &bc, &b.cam, &b.opts);
                self.profile = profile;
                if !matches!(fit?, Fit::Drawn(_)) {
                    return Err(SplatError::invalid("frame", "a band no longer fits"));
                }
                self.copy_band_rows(ctx, &b.cam, y0, y1, false);
                self.backward_band(ctx, scene, accumulate_stats, i > 0)?;
            }
            self.banded = Some(b);
        } else {
            self.backward_band(ctx, scene, accumulate_stats, false)?;
        }
        if let Some(p) = &mut self.profile {
            ctx.wait()?;
            p.backward += t0.elapsed().as_secs_f64();
        }
        Ok(())
    }

    fn backward_band(
        &mut self,
        ctx: &GpuContext,
        scene: &GpuScene,
        accumulate_stats: bool,
        accumulate_grads: bool,
    ) -> Result<(), SplatError> {
        let f = self
            .frame
            .as_ref()
            .ok_or_else(|| SplatError::invalid("frame", "backward before forward"))?;
        let mut cu = f.cam;
        cu.cfg3[0] = accumulate_stats as u32;
        cu.cfg4[2] = accumulate_grads as u32;
        ctx.queue
            .write_buffer(&self.cam_u, 0, bytemuck::bytes_of(&cu));
        let s = &self.slots;
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        enc.clear_buffer(need(&s.grad_a), 0, None);
        enc.clear_buffer(need(&s.grad_b), 0, None);
        enc.clear_buffer(need(&s.grad_c), 0, None);
        let sv_ = match f.tile_sorted {
            SortedIn::Input => need(&self.isect_vals).clone(),
            SortedIn::Scratch => self.tile_sort.scratch().1.clone(),
        };
        let bg = shaders::bind(
            ctx,
            &self.k.raster_bwd,
            &[
                &self.cam_u,
                need(&s.geo_a),
                need(&s.geo_b),
                need(&s.colors),
                &sv_,
                need(&self.pix.ranges),
                need(&self.pix.final_t),
                need(&self.pix.last),
                need(&self.pix.dl),
                need(&s.grad_a),
                need(&s.grad_b),
                need(&s.grad_c),
            ],
        );
        shaders::dispatch(&mut enc, &self.k.raster_bwd, &bg, grid(f.n_tiles as u64, 1));
        for c in &scene.chunks {
            if c.count == 0 {
                continue;
            }
            let bg = shaders::bind(
                ctx,
                &self.k.project_bwd,
                &[
                    &self.cam_u,
                    &c.uniform,
                    &c.params,
                    &c.slot_of,
                    need(&s.geo_b),
                    need(&s.grad_a),
                    need(&s.grad_b),
                    need(&s.grad_c),
                    &c.grads,
                    &c.stats,
                ],
            );
            shaders::dispatch(
                &mut enc,
                &self.k.project_bwd,
                &bg,
                grid(c.count as u64, 256),
            );
        }
        ctx.queue.submit([enc.finish()]);
        Ok(())
    }

    /// Turn per-stage wall-clock timing on (each stage then waits for the GPU) or off.
    pub fn set_profiling(&mut self, on: bool) {
        self.profile = on.then(StageTimes::default);
    }

    /// The stage times accumulated since profiling was turned on (and reset them).
    pub fn take_stage_times(&mut self) -> StageTimes {
        self.profile
            .as_mut()
            .map(std::mem::take)
            .unwrap_or_default()
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;
    use crate::splat::layout::{self, OPACITY};
    use crate::splat::reference;
    use glam::DVec3;
    use rand::{Rng, SeedableRng};

    pub(crate) fn random_rows(n: usize, feature_dim: usize, seed: u64, spread: f64) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let p = layout::stride(feature_dim);
        let mut rows = vec![0.0; n * p];
        for i in 0..n {
            let r = &mut rows[i * p..(i + 1) * p];
            for k in 0..3 {
                r[k] = rng.random_range(-spread..spread);
                r[3 + k] = rng.random_range(-3.2..-1.8);
            }
            for k in 0..4 {
                r[6 + k] = rng.random_range(-1.0..1.0);
            }
            r[6] += 1.2;
            r[OPACITY] = rng.random_range(-2.0..2.0);
            for k in 0..48 {
                r[11 + k] = rng.random_range(-0.5..0.5) * if k < 3 { 2.0 } else { 0.4 };
            }
            for f in 0..feature_dim {
                r[59 + f] = rng.random_range(-1.0..1.0);
            }
        }
        rows
    }

    fn cameras() -> Vec<Camera> {
        vec![
            Camera::look_at(
                DVec3::new(0.3, -0.2, -3.0),
                DVec3::ZERO,
                DVec3::new(0.0, -1.0, 0.0),
                45.0,
                61,
                47,
            )
            .unwrap(),
            Camera::look_at(
                DVec3::new(2.5, 1.0, 1.5),
                DVec3::new(0.1, 0.0, 0.0),
                DVec3::Y,
                60.0,
                80,
                64,
            )
            .unwrap(),
            Camera::look_at(
                DVec3::new(-0.5, 2.8, 0.2),
                DVec3::ZERO,
                DVec3::Z,
                50.0,
                33,
                70,
            )
            .unwrap(),
        ]
    }

    fn to_f32(v: &[f64]) -> Vec<f32> {
        v.iter().map(|&x| x as f32).collect()
    }

    #[test]
    fn gpu_forward_matches_cpu_reference_on_random_scenes() {
        let Some(ctx) = crate::splat::device::test_context() else {
            return;
        };
        for (seed, (fd, aa, deg)) in [
            (0usize, false, 3u32),
            (2, true, 1),
            (0, false, 0),
            (16, false, 2),
        ]
        .into_iter()
        .enumerate()
        {
            let st = RenderSettings {
                sh_degree: deg,
                antialias: aa,
                background: [0.1, 0.2, 0.3],
                feature_dim: fd,
                // One scene with the feature phase's shrunken scales and opacities.
                scale_modifier: if seed == 1 { 0.75 } else { 1.0 },
                opacity_modifier: if seed == 1 { 0.6 } else { 1.0 },
                // One with the median depth plane.
                depth_threshold: (seed == 2).then_some(0.5),
            };
            let rows = random_rows(300, fd, seed as u64, 1.0);
            let rows32 = to_f32(&rows);
            // Round the reference input to f32 so both see identical parameters.
            let rows_ref: Vec<f64> = rows32.iter().map(|&x| x as f64).collect();
            let scene = GpuScene::new(&ctx, &rows32, fd, Some(97)).unwrap();
            assert!(scene.chunks.len() > 1, "test must exercise several chunks");
            // Both thread layouts: 4 pixels per thread (GPUs) and 16 (CPU adapters).
            let channels = 3 + fd as u32;
            let batch =
                shaders::raster_batch(channels, ctx.limits.max_compute_workgroup_storage_size);
            let bk = BackwardKernel::for_adapter(&ctx);
            for ppt in [4, 16] {
                let mut r = Renderer::with_layout(&ctx, fd, batch, bk, ppt).unwrap();
                forward_matches_on_every_camera(&ctx, &mut r, &scene, &st, &rows_ref, ppt);
            }
        }
    }

    fn forward_matches_on_every_camera(
        ctx: &GpuContext,
        r: &mut Renderer,
        scene: &GpuScene,
        st: &RenderSettings,
        rows_ref: &[f64],
        ppt: u32,
    ) {
        for cam in cameras() {
            let opts = RenderOptions {
                settings: st.clone(),
                ..Default::default()
            };
            let stats = r.forward(ctx, scene, &cam, &opts).unwrap();
            assert!(stats.visible > 50, "visible {}", stats.visible);
            let gpu = r.read_image(ctx).unwrap();
            let cpu = reference::render(rows_ref, &cam, st);
            let hw = (cam.width * cam.height) as usize;
            let ch = st.channels();
            let mut max_err: f64 = 0.0;
            let mut sum_err = 0.0;
            if st.depth_threshold.is_some() {
                // The median is one splat's z: a pixel whose transmittance sits at ½ within
                // f32 rounding may pick the neighbouring splat, so count such pixels.
                let plane = ch * hw..(ch + 1) * hw;
                let off = plane
                    .clone()
                    .filter(|&i| (gpu[i] as f64 - cpu.data[i]).abs() > 1e-3)
                    .count();
                let hit = plane.clone().filter(|&i| cpu.data[i] > 0.0).count();
                assert!(hit > hw / 10, "median depth set on {hit} of {hw} pixels");
                assert!(off * 200 <= hw, "{off} of {hw} median depths differ");
            }
            for i in 0..(ch + 2) * hw {
                if st.depth_threshold.is_some() && i / hw == ch {
                    continue;
                }
                // Depth plane is in scene units (~3); compare relative to that scale.
                let scale = if i / hw == ch { 4.0 } else { 1.0 };
                let e = (gpu[i] as f64 - cpu.data[i]).abs() / scale;
                max_err = max_err.max(e);
                sum_err += e;
            }
            let mean_err = sum_err / ((ch + 2) * hw) as f64;
            // Bounds: f32 vs f64 arithmetic gives ~1e-5; a pixel whose alpha sits exactly at
            // a threshold (1/255, T < 1e-4) may flip, bounded by one such contribution.
            eprintln!(
                "forward ({ppt} px/thread): max abs error {max_err:.2e}, mean {mean_err:.2e}, visible {}",
                stats.visible
            );
            assert!(max_err < 5e-3, "max abs error {max_err}");
            assert!(mean_err < 1e-5, "mean abs error {mean_err}");
        }
    }

    #[test]
    fn gpu_backward_kernels_match_cpu_reference_on_random_scenes() {
        let Some(ctx) = crate::splat::device::test_context() else {
            return;
        };
        for kernel in backward_kernels(&ctx) {
            for ppt in [4, 16] {
                backward_matches_cpu_reference(&ctx, kernel, ppt);
            }
        }
    }

    /// Both backward rasterisers where the adapter has SUBGROUP (lavapipe does); under CI an
    /// adapter without it fails the test rather than leave the subgroup kernel untested.
    fn backward_kernels(ctx: &GpuContext) -> Vec<BackwardKernel> {
        if ctx.has_subgroups() {
            return vec![BackwardKernel::Plain, BackwardKernel::Subgroup];
        }
        assert!(
            !crate::splat::device::under_ci(),
            "CI adapter {} has no SUBGROUP: the subgroup backward would go untested",
            ctx.adapter_name()
        );
        eprintln!("!!!!!!!! adapter without SUBGROUP: subgroup backward not tested !!!!!!!!");
        vec![BackwardKernel::Plain]
    }

    fn backward_matches_cpu_reference(ctx: &GpuContext, kernel: BackwardKernel, ppt: u32) {
        for (seed, (fd, aa)) in [(0usize, false), (2, true), (16, false)]
            .into_iter()
            .enumerate()
        {
            let st = RenderSettings {
                sh_degree: 3,
                antialias: aa,
                background: [0.3, 0.1, 0.2],
                feature_dim: fd,
                scale_modifier: if seed == 1 { 0.75 } else { 1.0 },
                opacity_modifier: if seed == 1 { 0.6 } else { 1.0 },
                depth_threshold: None,
            };
            let rows = random_rows(60, fd, 10 + seed as u64, 0.8);
            let rows32 = to_f32(&rows);
            let rows_ref: Vec<f64> = rows32.iter().map(|&x| x as f64).collect();
            let scene = GpuScene::new(ctx, &rows32, fd, Some(25)).unwrap();
            // Small batches make every tile span several, covering the batch seams.
            let mut r = Renderer::with_layout(ctx, fd, 16, kernel, ppt).unwrap();
            let p = layout::stride(fd);
            for cam in cameras().into_iter().take(2) {
                let hw = (cam.width * cam.height) as usize;
                let ch = st.channels();
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
                let dl: Vec<f64> = (0..ch * hw).map(|_| rng.random_range(-1.0..1.0)).collect();
                let opts = RenderOptions {
                    settings: st.clone(),
                    ..Default::default()
                };
                r.forward(ctx, &scene, &cam, &opts).unwrap();
                r.backward(ctx, &scene, &to_f32(&dl), false).unwrap();
                let gpu = scene.read_grads(ctx).unwrap();
                let cpu = reference::backward(&rows_ref, &cam, &st, &dl);
                // Compare per column, relative to the largest magnitude in that column.
                let mut worst: f64 = 0.0;
                for col in 0..p {
                    let scale = (0..rows.len() / p)
                        .map(|i| cpu.params[i * p + col].abs())
                        .fold(0.0, f64::max);
                    assert!(
                        scale > 0.0 || col >= 11 + 3 * 16,
                        "column {col} has no gradient at all"
                    );
                    for i in 0..rows.len() / p {
                        worst = worst.max(
                            (gpu[i * p + col] as f64 - cpu.params[i * p + col]).abs()
                                / (scale + 1e-12),
                        );
                    }
                }
                eprintln!(
                    "backward ({kernel:?}, {ppt} px/thread): worst column-relative error {worst:.2e}"
                );
                // Bound: 5e-4 of the column's largest gradient for every Gaussian but at most
                // two, which may share a pixel whose alpha or transmittance sits at a threshold
                // (1/255, 1e-4) and flips between f32 and f64; those within 5e-3. (One of the
                // six cases has such a pixel: 1.9e-3 on two Gaussians; the rest agree to ~5e-6.)
                let mut outliers = std::collections::HashSet::new();
                for col in 0..p {
                    let scale = (0..rows.len() / p)
                        .map(|i| cpu.params[i * p + col].abs())
                        .fold(0.0, f64::max);
                    for i in 0..rows.len() / p {
                        let (g, c) = (gpu[i * p + col] as f64, cpu.params[i * p + col]);
                        let e = (g - c).abs();
                        assert!(
                            e <= 5e-3 * scale + 1e-6,
                            "gaussian {i} col {col}: gpu {g} cpu {c} (column scale {scale})"
                        );
                        if e > 5e-4 * scale + 1e-6 {
                            outliers.insert(i);
                        }
                    }
                }
                assert!(
                    outliers.len() <= 2,
                    "Gaussians off by more than 5e-4: {outliers:?}"
                );
            }
        }
    }

    #[test]
    fn subgroup_and_plain_backward_agree_on_one_scene() {
        let Some(ctx) = crate::splat::device::test_context() else {
            return;
        };
        let kernels = backward_kernels(&ctx);
        if kernels.len() < 2 {
            return;
        }
        let fd = 3;
        let st = RenderSettings {
            sh_degree: 2,
            background: [0.2, 0.4, 0.1],
            feature_dim: fd,
            ..Default::default()
        };
        let rows = to_f32(&random_rows(400, fd, 77, 1.0));
        let scene = GpuScene::new(&ctx, &rows, fd, Some(150)).unwrap();
        let cam = cameras()[1];
        let hw = (cam.width * cam.height) as usize;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let dl: Vec<f32> = (0..st.channels() * hw)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let opts = RenderOptions {
            settings: st.clone(),
            ..Default::default()
        };
        let grads: Vec<Vec<f32>> = kernels
            .iter()
            .map(|&k| {
                let mut r = Renderer::with_kernels(&ctx, fd, 64, k).unwrap();
                assert_eq!(r.backward_kernel(), k);
                r.forward(&ctx, &scene, &cam, &opts).unwrap();
                r.backward(&ctx, &scene, &dl, true).unwrap();
                scene.read_grads(&ctx).unwrap()
            })
            .collect();
        let p = layout::stride(fd);
        let n = rows.len() / p;
        let mut nonzero = 0;
        for col in 0..p {
            let scale = (0..n)
                .map(|i| grads[0][i * p + col].abs())
                .fold(0.0f32, f32::max);
            for i in 0..n {
                let (a, b) = (grads[0][i * p + col], grads[1][i * p + col]);
                nonzero += (a != 0.0) as usize;
                // Only the order of the float additions differs.
                assert!(
                    (a - b).abs() <= 1e-4 * scale + 1e-9,
                    "gaussian {i} col {col}: plain {a} subgroup {b} (column scale {scale})"
                );
            }
        }
        assert!(nonzero > n * p / 4, "only {nonzero} non-zero gradients");
    }

    #[test]
    fn banded_frame_matches_the_one_pass_frame_forward_and_backward() {
        let Some(ctx) = crate::splat::device::test_context() else {
            return;
        };
        let fd = 2;
        let st = RenderSettings {
            sh_degree: 2,
            background: [0.3, 0.2, 0.1],
            feature_dim: fd,
            ..Default::default()
        };
        let p = layout::stride(fd);
        let mut rows = random_rows(500, fd, 31, 1.0);
        // Small splats, so that a band sees clearly fewer of them than the whole frame.
        for r in rows.chunks_exact_mut(p) {
            for k in 3..6 {
                r[k] -= 1.2;
            }
        }
        let rows = to_f32(&rows);
        let scene = GpuScene::new(&ctx, &rows, fd, Some(170)).unwrap();
        let cam = Camera::look_at(
            DVec3::new(0.2, -0.1, -3.0),
            DVec3::ZERO,
            DVec3::new(0.0, -1.0, 0.0),
            50.0,
            70,
            90,
        )
        .unwrap();
        let hw = (cam.width * cam.height) as usize;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let dl: Vec<f32> = (0..st.channels() * hw)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let opts = RenderOptions {
            settings: st.clone(),
            ..Default::default()
        };
        let run = |cap: Option<u64>| {
            let mut r = Renderer::new(&ctx, fd).unwrap();
            r.set_binding_cap(cap);
            let stats = r.forward(&ctx, &scene, &cam, &opts).unwrap();
            let img = r.read_image(&ctx).unwrap();
            let banded = r.is_banded();
            r.backward(&ctx, &scene, &dl, false).unwrap();
            (stats, img, scene.read_grads(&ctx).unwrap(), banded)
        };
        let (whole, img_a, grad_a, banded_a) = run(None);
        // Room for three quarters of the frame's splats per binding: two or more bands.
        let cap = whole.visible as u64 * 3 / 4 * 20;
        let (bands, img_b, grad_b, banded_b) = run(Some(cap));
        assert!(!banded_a && banded_b, "the capped frame must be banded");
        assert!(
            bands.visible >= whole.visible,
            "straddlers count once per band"
        );
        let max = img_a
            .iter()
            .zip(&img_b)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(max < 1e-5, "banded image differs by {max}");
        let scale = grad_a.iter().fold(0.0f32, |a, b| a.max(b.abs()));
        for (i, (a, b)) in grad_a.iter().zip(&grad_b).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * scale,
                "gradient {i}: one pass {a}, banded {b} (scale {scale})"
            );
        }
        assert!(scale > 0.0);
    }

    #[test]
    fn gpu_subset_render_equals_render_of_the_subset() {
        let Some(ctx) = crate::splat::device::test_context() else {
            return;
        };
        let st = RenderSettings {
            sh_degree: 1,
            ..Default::default()
        };
        let rows = to_f32(&random_rows(200, 0, 5, 1.0));
        let p = layout::stride(0);
        let ids: Vec<u32> = (0..200).map(|i| (i % 3) as u32).collect();
        let scene = GpuScene::new(&ctx, &rows, 0, None).unwrap();
        scene.write_select(&ctx, &ids).unwrap();
        let sub: Vec<f32> = (0..200)
            .filter(|i| i % 3 == 1)
            .flat_map(|i| rows[i * p..(i + 1) * p].to_vec())
            .collect();
        let sub_scene = GpuScene::new(&ctx, &sub, 0, None).unwrap();
        let mut r = Renderer::new(&ctx, 0).unwrap();
        let cam = cameras()[0];
        let opts = RenderOptions {
            settings: st.clone(),
            select: Some(1),
            ..Default::default()
        };
        let a = r.forward(&ctx, &scene, &cam, &opts).unwrap();
        let img_a = r.read_image(&ctx).unwrap();
        let b = r
            .forward(
                &ctx,
                &sub_scene,
                &cam,
                &RenderOptions {
                    settings: st,
                    ..Default::default()
                },
            )
            .unwrap();
        let img_b = r.read_image(&ctx).unwrap();
        assert_eq!(a.visible, b.visible);
        let max = img_a
            .iter()
            .zip(&img_b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(max < 1e-5, "subset render differs by {max}");
        assert!(img_a.iter().any(|&v| v > 0.05));
    }

    #[test]
    fn gpu_render_of_empty_scene_is_background() {
        let Some(ctx) = crate::splat::device::test_context() else {
            return;
        };
        let scene = GpuScene::new(&ctx, &[], 0, None).unwrap();
        let mut r = Renderer::new(&ctx, 0).unwrap();
        let cam = cameras()[1];
        let st = RenderSettings {
            background: [0.25, 0.5, 0.75],
            ..Default::default()
        };
        let s = r
            .forward(
                &ctx,
                &scene,
                &cam,
                &RenderOptions {
                    settings: st,
                    ..Default::default()
                },
            )
            .unwrap();
        assert_eq!(s, FrameStats::default());
        let img = r.read_image(&ctx).unwrap();
        let hw = (cam.width * cam.height) as usize;
        assert!(img[..hw].iter().all(|&v| v == 0.25));
        assert!(img[2 * hw..3 * hw].iter().all(|&v| v == 0.75));
        assert!(img[4 * hw..5 * hw].iter().all(|&v| v == 0.0));
    }
}
