//! WGSL sources of the engine and their preparation: the splatting kernels are prefixed with
//! `splat_common.wgsl` (shared structs and helpers, no entry point), and the two rasteriser
//! kernels get their `CHANNELS` and `BATCH` constants substituted for the run's channel count
//! and the adapter's workgroup-memory limit.
//!
//! Invariant: every file under `shaders/` appears in [`ALL`], and each prepared source is a
//! complete module with exactly one entry point, `main` (checked by a naga test).

const COMMON: &str = include_str!("../../shaders/splat_common.wgsl");

/// (name, source, needs the common prelude). The name is the file stem and the pipeline label.
pub const ALL: &[(&str, &str, bool)] = &[
    (
        "splat_project",
        include_str!("../../shaders/splat_project.wgsl"),
        true,
    ),
    (
        "splat_project_backward",
        include_str!("../../shaders/splat_project_backward.wgsl"),
        true,
    ),
    (
        "splat_rasterize",
        include_str!("../../shaders/splat_rasterize.wgsl"),
        true,
    ),
    (
        "splat_rasterize_backward",
        include_str!("../../shaders/splat_rasterize_backward.wgsl"),
        true,
    ),
    (
        "splat_rasterize_backward_subgroup",
        include_str!("../../shaders/splat_rasterize_backward_subgroup.wgsl"),
        true,
    ),
    (
        "splat_gather_counts",
        include_str!("../../shaders/splat_gather_counts.wgsl"),
        false,
    ),
    (
        "splat_emit",
        include_str!("../../shaders/splat_emit.wgsl"),
        true,
    ),
    (
        "splat_tile_ranges",
        include_str!("../../shaders/splat_tile_ranges.wgsl"),
        false,
    ),
    (
        "splat_adam",
        include_str!("../../shaders/splat_adam.wgsl"),
        true,
    ),
    (
        "splat_grad_norm",
        include_str!("../../shaders/splat_grad_norm.wgsl"),
        true,
    ),
    (
        "sort_count",
        include_str!("../../shaders/sort_count.wgsl"),
        false,
    ),
    (
        "sort_scatter",
        include_str!("../../shaders/sort_scatter.wgsl"),
        false,
    ),
    (
        "scan_blocks",
        include_str!("../../shaders/scan_blocks.wgsl"),
        false,
    ),
    (
        "scan_add",
        include_str!("../../shaders/scan_add.wgsl"),
        false,
    ),
];

/// The prepared source of kernel `name`, with `CHANNELS`/`BATCH` replaced where declared.
pub fn source(name: &str, channels: u32, batch: u32) -> String {
    let (_, src, common) = ALL
        .iter()
        .find(|(n, _, _)| *n == name)
        .unwrap_or_else(|| panic!("unknown shader {name}"));
    let body = src
        .replace(
            "const CHANNELS: u32 = 3u;",
            &format!("const CHANNELS: u32 = {channels}u;"),
        )
        .replace(
            "const BATCH: u32 = 256u;",
            &format!("const BATCH: u32 = {batch}u;"),
        );
    if *common {
        format!("{COMMON}\n{body}")
    } else {
        body
    }
}

/// Workgroup bytes the rasteriser kernels use for a channel count and batch size.
pub fn raster_shared_bytes(channels: u32, batch: u32) -> u32 {
    let fwd = batch * (16 + 16 + 4 * channels) + 8;
    // geo_a, geo_b, colours, slot id, and the gradient accumulators.
    let bwd = batch * (16 + 16 + 4 * channels + 4 + 4 * (channels + 6)) + 8;
    fwd.max(bwd)
}

/// The largest power-of-two batch (≤ 256, ≥ 16) whose workgroup memory fits `limit` bytes.
pub fn raster_batch(channels: u32, limit: u32) -> u32 {
    let mut b = 256;
    while b > 16 && raster_shared_bytes(channels, b) > limit {
        b /= 2;
    }
    b
}

/// Parse and validate a WGSL source with naga; the error text names the shader.
pub fn validate(name: &str, src: &str) -> Result<naga::Module, String> {
    let module = naga::front::wgsl::parse_str(src)
        .map_err(|e| format!("{name}: {}", e.emit_to_string(src)))?;
    // Kernels named `*_subgroup` need the SUBGROUP capability (the renderer only uses them on
    // adapters with wgpu's SUBGROUP feature); everything else must validate without it.
    let caps = if name.ends_with("_subgroup") {
        naga::valid::Capabilities::default() | naga::valid::Capabilities::SUBGROUP
    } else {
        naga::valid::Capabilities::default()
    };
    naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps)
        .validate(&module)
        .map_err(|e| format!("{name}: {}", e.emit_to_string(src)))?;
    Ok(module)
}

/// Compile kernel `name` into a compute pipeline with an automatic layout.
pub fn pipeline(
    ctx: &super::GpuContext,
    name: &str,
    channels: u32,
    batch: u32,
) -> wgpu::ComputePipeline {
    let src = source(name, channels, batch);
    let module = ctx
        .device
        .create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(name),
            source: wgpu::ShaderSource::Wgsl(src.into()),
        });
    ctx.device
        .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(name),
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        })
}

/// A bind group for group 0 of `pipeline`, binding `i` to the whole of `buffers[i]`.
pub fn bind(
    ctx: &super::GpuContext,
    pipeline: &wgpu::ComputePipeline,
    buffers: &[&wgpu::Buffer],
) -> wgpu::BindGroup {
    let entries: Vec<wgpu::BindGroupEntry> = buffers
        .iter()
        .enumerate()
        .map(|(i, b)| wgpu::BindGroupEntry {
            binding: i as u32,
            resource: b.as_entire_binding(),
        })
        .collect();
    ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout: &pipeline.get_bind_group_layout(0),
        entries: &entries,
    })
}

/// Record one dispatch of `pipeline` with `bg` as group 0.
pub fn dispatch(
    enc: &mut wgpu::CommandEncoder,
    pipeline: &wgpu::ComputePipeline,
    bg: &wgpu::BindGroup,
    groups: (u32, u32),
) {
    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
        label: None,
        timestamp_writes: None,
    });
    pass.set_pipeline(pipeline);
    pass.set_bind_group(0, bg, &[]);
    pass.dispatch_workgroups(groups.0, groups.1, 1);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shader_passes_naga_validation() {
        for &(name, _, _) in ALL {
            for &(channels, batch) in &[(3, 256), (9, 128), (19, 64)] {
                let src = source(name, channels, batch);
                let module = validate(name, &src).unwrap_or_else(|e| panic!("{e}"));
                let entries: Vec<&str> = module
                    .entry_points
                    .iter()
                    .map(|e| e.name.as_str())
                    .collect();
                assert_eq!(entries, vec!["main"], "{name}");
            }
        }
    }

    #[test]
    fn every_shader_file_is_listed() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders");
        for entry in std::fs::read_dir(dir).unwrap() {
            let name = entry.unwrap().file_name().into_string().unwrap();
            let stem = name.trim_end_matches(".wgsl");
            if stem == "splat_common" {
                continue;
            }
            assert!(
                ALL.iter().any(|(n, _, _)| *n == stem),
                "{name} missing from shaders::ALL"
            );
        }
    }

    #[test]
    fn raster_batch_fits_limit() {
        for ch in [3, 9, 19] {
            let b = raster_batch(ch, 32768);
            assert!(raster_shared_bytes(ch, b) <= 32768);
            assert!(b >= 16);
        }
        assert_eq!(raster_batch(3, 32768), 256);
    }
}
