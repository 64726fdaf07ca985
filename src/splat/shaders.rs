//! WGSL sources of the engine and their preparation: the splatting kernels are prefixed with
//! `splat_common.wgsl` (shared structs and helpers, no entry point), the four SSIM loss kernels
//! with `ssim_common.wgsl` (filter geometry, parameters, the window); kernels that declare the
//! template constants `CHANNELS`, `BATCH` and `PPT` get them substituted for the run's channel
//! count, the adapter's workgroup-memory limit and the adapter type; and a kernel may be derived from another kernel's
//! file by textual edits (the subgroup backward rasteriser is `splat_rasterize_backward.wgsl`
//! with three edits, see [`SUBGROUP_BACKWARD_EDITS`]). Last, loops marked `// unroll` are
//! written out for those constants ([`unroll`]).
//!
//! Every edit and every constant goes through [`substitute`], which refuses a pattern that does
//! not occur exactly once: a shader edit that moves a pattern fails the naga test at once
//! instead of silently producing the unedited kernel.
//!
//! Invariant: every file under `shaders/` is the source of at least one entry of [`ALL`], and
//! each prepared source is a complete module with exactly one entry point, `main` (checked by a
//! naga test).

const SPLAT_COMMON: &str = include_str!("../../shaders/splat_common.wgsl");
const SSIM_COMMON: &str = include_str!("../../shaders/ssim_common.wgsl");

/// The shared source (no entry point) a kernel is prefixed with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Prelude {
    None,
    /// `splat_common.wgsl`: the Gaussian row layout, camera uniforms, shared helpers.
    Splat,
    /// `ssim_common.wgsl`: the SSIM filter geometry, `LossParams`, the 11-tap window.
    Ssim,
}

impl Prelude {
    fn source(self) -> &'static str {
        match self {
            Prelude::None => "",
            Prelude::Splat => SPLAT_COMMON,
            Prelude::Ssim => SSIM_COMMON,
        }
    }
}

/// A template constant the host substitutes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Const {
    /// `const CHANNELS: u32 = 3u;` — colour plus feature channels.
    Channels,
    /// `const BATCH: u32 = 256u;` — splats per workgroup-memory batch.
    Batch,
    /// `const PPT: u32 = 4u;` — pixels per thread of the rasterisers (4 or 16; see
    /// [`pixels_per_thread`]).
    Ppt,
}

/// Pixels per rasteriser thread for an adapter: 16 on CPU adapters (lavapipe), where each
/// workgroup-memory read of a splat then serves 16 pixels and fox training measured 1.2×
/// faster than with 4 (docs/results.md); 4 on GPUs, where 64 threads per tile keep the cores
/// busy.
pub fn pixels_per_thread(device_type: wgpu::DeviceType) -> u32 {
    if device_type == wgpu::DeviceType::Cpu {
        16
    } else {
        4
    }
}

/// One compute kernel: where its source comes from and how it is prepared.
#[derive(Debug, Clone, Copy)]
pub struct Kernel {
    /// The pipeline label (the file stem, or a derived kernel's own name).
    pub name: &'static str,
    /// The file stem under `shaders/` it is made from.
    pub file: &'static str,
    source: &'static str,
    /// The shared source it is prefixed with.
    pub prelude: Prelude,
    /// Template constants the file declares (each exactly once).
    pub consts: &'static [Const],
    /// (pattern, replacement) edits deriving this kernel from the file, applied in order.
    pub edits: &'static [(&'static str, &'static str)],
    /// Uses subgroup operations (needs wgpu's SUBGROUP feature, naga's SUBGROUP capability).
    pub subgroup: bool,
}

const RASTER_CONSTS: &[Const] = &[Const::Channels, Const::Batch, Const::Ppt];

/// The subgroup backward rasteriser: a splat's gradients are summed across the subgroup
/// (`subgroupAdd`) before one lane adds them to workgroup memory, 8–32× fewer compare-exchange
/// loops. Every lane walks every splat of the batch (the loop bound is workgroup-uniform) and
/// contributes zeros where the splat does not reach its pixels. No `enable subgroups;`
/// directive: lavapipe's driver refuses it, and naga accepts the builtins without it.
pub const SUBGROUP_BACKWARD_EDITS: &[(&str, &str)] = &[
    (
        "    @builtin(num_workgroups) nwg: vec3<u32>,\n) {",
        "    @builtin(num_workgroups) nwg: vec3<u32>,\n    @builtin(subgroup_invocation_id) sg_lane: u32,\n) {",
    ),
    (
        "            if hit {\n                let g0 = j * GSTRIDE;",
        "            if subgroupAny(hit) {\n                let g0 = j * GSTRIDE;",
    ),
    (
        "                    if vals[kk] != 0.0 {\n                        add_shared(g0 + kk, vals[kk]);",
        "                    let s = subgroupAdd(vals[kk]);\n                    if sg_lane == 0u && s != 0.0 {\n                        add_shared(g0 + kk, s);",
    ),
];

macro_rules! kernel {
    ($name:literal, $prelude:ident) => {
        kernel!($name, $prelude, &[])
    };
    ($name:literal, $prelude:ident, $consts:expr) => {
        Kernel {
            name: $name,
            file: $name,
            source: include_str!(concat!("../../shaders/", $name, ".wgsl")),
            prelude: Prelude::$prelude,
            consts: $consts,
            edits: &[],
            subgroup: false,
        }
    };
}

/// Every kernel of the engine.
pub const ALL: &[Kernel] = &[
    kernel!("splat_project", Splat),
    kernel!("splat_project_backward", Splat),
    kernel!("splat_rasterize", Splat, RASTER_CONSTS),
    kernel!("splat_rasterize_backward", Splat, RASTER_CONSTS),
    Kernel {
        name: "splat_rasterize_backward_subgroup",
        edits: SUBGROUP_BACKWARD_EDITS,
        subgroup: true,
        ..kernel!("splat_rasterize_backward", Splat, RASTER_CONSTS)
    },
    kernel!("splat_gather_counts", None),
    kernel!("splat_emit", Splat),
    kernel!("splat_tile_ranges", None),
    kernel!("splat_adam", Splat),
    kernel!("splat_grad_norm", Splat),
    kernel!("sort_count", None),
    kernel!("sort_scatter", None),
    kernel!("scan_blocks", None),
    kernel!("scan_add", None),
    kernel!("loss_ssim_rows", Ssim),
    kernel!("loss_ssim", Ssim),
    kernel!("loss_ssim_backward_rows", Ssim),
    kernel!("loss_ssim_backward", Ssim),
    kernel!("loss_reduce", None),
    kernel!("instance_means", None),
    kernel!("instance_contrast", None),
    kernel!("instance_grad", None),
    kernel!("densify_decide", Splat),
    kernel!("densify_scatter", Splat),
    kernel!("opacity_reset", Splat),
];

/// A substitution that did not find its pattern exactly once.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("shader {shader}: pattern {pattern:?} occurs {count} times, expected exactly once")]
pub struct SubstituteError {
    pub shader: String,
    pub pattern: String,
    pub count: usize,
}

/// `src` with the one occurrence of `pattern` replaced by `with`; an error (naming `shader`)
/// when `pattern` occurs zero times or more than once.
pub fn substitute(
    shader: &str,
    src: &str,
    pattern: &str,
    with: &str,
) -> Result<String, SubstituteError> {
    let count = src.matches(pattern).count();
    if count != 1 || pattern.is_empty() {
        return Err(SubstituteError {
            shader: shader.to_string(),
            pattern: pattern.to_string(),
            count,
        });
    }
    Ok(src.replacen(pattern, with, 1))
}

/// The kernel named `name` (panics on an unknown name: kernel names are compile-time constants).
pub fn kernel(name: &str) -> &'static Kernel {
    ALL.iter()
        .find(|k| k.name == name)
        .unwrap_or_else(|| panic!("unknown shader {name}"))
}

/// The prepared source of `k`: its edits, its constants, its marked loops unrolled, then its
/// prelude (4 pixels per rasteriser thread; see [`prepare_with`]).
pub fn prepare(k: &Kernel, channels: u32, batch: u32) -> Result<String, PrepareError> {
    prepare_with(k, channels, batch, 4)
}

/// As [`prepare`] with `ppt` pixels per rasteriser thread (4 or 16): [`template`], its marked
/// loops unrolled ([`unroll`]), then its prelude.
pub fn prepare_with(
    k: &Kernel,
    channels: u32,
    batch: u32,
    ppt: u32,
) -> Result<String, PrepareError> {
    let body = template(k, channels, batch, ppt)?;
    // Named bounds only where the kernel declares the template constants they derive from.
    let named = unroll_bounds(channels, ppt);
    let bounds: &[(&str, u32)] = if k.consts.is_empty() { &[] } else { &named };
    let body = unroll(k.name, &body, bounds)?;
    Ok(match k.prelude.source() {
        "" => body,
        prelude => format!("{prelude}\n{body}"),
    })
}

/// The loop bounds [`unroll`] knows by name, as the rasterisers define them from `CHANNELS` and
/// `PPT` (a test checks them against the constants naga evaluates in every prepared kernel).
pub fn unroll_bounds(channels: u32, ppt: u32) -> [(&'static str, u32); 4] {
    [
        ("CHANNELS", channels),
        ("PPT", ppt),
        ("QV", ppt / 4),
        ("GSTRIDE", channels + 6),
    ]
}

/// The file of `k` with its edits and then its template constants applied: the source before
/// loop unrolling and without its prelude.
pub fn template(
    k: &Kernel,
    channels: u32,
    batch: u32,
    ppt: u32,
) -> Result<String, SubstituteError> {
    let mut body = k.source.to_string();
    for (pattern, with) in k.edits {
        body = substitute(k.name, &body, pattern, with)?;
    }
    for c in k.consts {
        let (pattern, with) = match c {
            Const::Channels => (
                "const CHANNELS: u32 = 3u;",
                format!("const CHANNELS: u32 = {channels}u;"),
            ),
            Const::Batch => (
                "const BATCH: u32 = 256u;",
                format!("const BATCH: u32 = {batch}u;"),
            ),
            Const::Ppt => ("const PPT: u32 = 4u;", format!("const PPT: u32 = {ppt}u;")),
        };
        body = substitute(k.name, &body, pattern, &with)?;
    }
    Ok(body)
}

/// Why a kernel's source could not be prepared.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PrepareError {
    #[error(transparent)]
    Substitute(#[from] SubstituteError),
    #[error(transparent)]
    Unroll(#[from] UnrollError),
}

/// The comment that marks a `for` loop for [`unroll`].
pub const UNROLL_MARK: &str = "// unroll";

/// A marked loop [`unroll`] cannot expand.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("shader {shader}, line {line}: {what}")]
pub struct UnrollError {
    pub shader: String,
    /// 1-based line of the marked `for` in the source given to [`unroll`] (for a kernel, its
    /// [`template`]: a derived kernel's edits may shift lines against its `.wgsl` file).
    pub line: usize,
    pub what: String,
}

/// `src` with every loop whose header line ends in [`UNROLL_MARK`] written out once per value of
/// its counter. A marked loop must read `for (var X = 0u; X < B; X++) { // unroll`, where `B` is
/// a literal (`4u`) or a name of `bounds`, end on a line holding only `}` (and a comment), and
/// contain neither `break` nor `continue`; iteration `i` becomes the block `{ let X = iu; … }`.
/// Marked loops nested in the body are expanded in turn. Braces are counted outside `//`
/// comments; `/* */` comments are not recognised (the kernels use none).
///
/// Why: the rasterisers keep per-pixel state in private arrays indexed by channel and pixel
/// group. With constant indices the driver keeps those arrays in registers; with loop counters
/// as indices lavapipe keeps them in memory and the blend loop is bound by that traffic.
pub fn unroll(shader: &str, src: &str, bounds: &[(&str, u32)]) -> Result<String, UnrollError> {
    let mut lines: Vec<String> = src.lines().map(str::to_string).collect();
    // Line numbers of the original source for error messages, per current line.
    let mut origin: Vec<usize> = (1..=lines.len()).collect();
    while let Some(at) = lines
        .iter()
        .position(|l| l.trim_end().ends_with(UNROLL_MARK))
    {
        let err = |what: String| UnrollError {
            shader: shader.to_string(),
            line: origin[at],
            what,
        };
        let header = lines[at].trim();
        let (var, bound) = parse_unroll_header(header).ok_or_else(|| {
            err(format!(
                "marked line is not `for (var X = 0u; X < B; X++) {{ {UNROLL_MARK}`: {header:?}"
            ))
        })?;
        let count = match bound.strip_suffix('u').and_then(|n| n.parse::<u32>().ok()) {
            Some(n) => n,
            None => bounds
                .iter()
                .find(|(name, _)| *name == bound)
                .map(|&(_, v)| v)
                .ok_or_else(|| err(format!("unknown loop bound {bound:?}")))?,
        };
        // The line where the loop's brace closes, brace by brace (comments stripped), so a
        // line such as `} else {` that closes it is seen, not netted to zero.
        let mut depth = 1i64;
        let mut close = None;
        'scan: for (i, line) in lines.iter().enumerate().skip(at + 1) {
            for ch in code_of(line).chars() {
                depth += match ch {
                    '{' => 1,
                    '}' => -1,
                    _ => 0,
                };
                if depth == 0 {
                    close = Some(i);
                    break 'scan;
                }
            }
        }
        let close = close.ok_or_else(|| err("no closing brace".to_string()))?;
        let closing = code_of(&lines[close]).trim();
        if closing != "}" {
            return Err(err(format!(
                "the loop must end on a line holding only `}}`, found {closing:?}"
            )));
        }
        let body = &lines[at + 1..close];
        let leaves = |l: &String| {
            code_of(l)
                .split(|c: char| !(c.is_alphanumeric() || c == '_'))
                .any(|w| w == "break" || w == "continue")
        };
        if body.iter().any(leaves) {
            return Err(err("the body holds `break` or `continue`".to_string()));
        }
        let indent: String = lines[at]
            .chars()
            .take_while(|c| c.is_whitespace())
            .collect();
        let mut out = Vec::new();
        let mut out_origin = Vec::new();
        for i in 0..count {
            out.push(format!("{indent}{{ let {var} = {i}u;"));
            out_origin.push(origin[at]);
            out.extend(body.iter().cloned());
            out_origin.extend_from_slice(&origin[at + 1..close]);
            out.push(format!("{indent}}}"));
            out_origin.push(origin[close]);
        }
        lines.splice(at..=close, out);
        origin.splice(at..=close, out_origin);
    }
    let mut joined = lines.join("\n");
    if src.ends_with('\n') {
        joined.push('\n');
    }
    Ok(joined)
}

/// A WGSL line without its `//` comment.
fn code_of(line: &str) -> &str {
    line.split("//").next().unwrap_or("")
}

/// (counter, bound) of `for (var X = 0u; X < B; X++) { // unroll`.
fn parse_unroll_header(line: &str) -> Option<(&str, &str)> {
    let rest = line.strip_prefix("for (var ")?;
    let (var, rest) = rest.split_once(" = 0u; ")?;
    let rest = rest.strip_prefix(var)?.strip_prefix(" < ")?;
    let (bound, rest) = rest.split_once("; ")?;
    let rest = rest.strip_prefix(var)?.strip_prefix("++) {")?;
    let ident = |s: &str| {
        !s.is_empty()
            && s.chars().all(|c| c.is_alphanumeric() || c == '_')
            && !s.starts_with(|c: char| c.is_ascii_digit())
    };
    (ident(var)
        && !bound.is_empty()
        && bound.chars().all(|c| c.is_alphanumeric() || c == '_')
        && rest.trim() == UNROLL_MARK)
        .then_some((var, bound))
}

/// The prepared source of kernel `name` (see [`prepare`]); panics when a substitution or an
/// unrolling fails, which the naga test catches for every kernel.
pub fn source(name: &str, channels: u32, batch: u32) -> String {
    prepare(kernel(name), channels, batch).unwrap_or_else(|e| panic!("{e}"))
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
    // Subgroup kernels need the SUBGROUP capability (the renderer only uses them on adapters
    // with wgpu's SUBGROUP feature); everything else must validate without it.
    let caps = if ALL.iter().any(|k| k.name == name && k.subgroup) {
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
    pipeline_with(ctx, name, channels, batch, 4)
}

/// As [`pipeline`] with `ppt` pixels per rasteriser thread.
pub fn pipeline_with(
    ctx: &super::GpuContext,
    name: &str,
    channels: u32,
    batch: u32,
    ppt: u32,
) -> wgpu::ComputePipeline {
    let src = prepare_with(kernel(name), channels, batch, ppt).unwrap_or_else(|e| panic!("{e}"));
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
    dispatch_3d(enc, pipeline, bg, (groups.0, groups.1, 1));
}

/// Record one dispatch of `pipeline` with `bg` as group 0 over a 3-d grid of workgroups.
pub fn dispatch_3d(
    enc: &mut wgpu::CommandEncoder,
    pipeline: &wgpu::ComputePipeline,
    bg: &wgpu::BindGroup,
    groups: (u32, u32, u32),
) {
    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
        label: None,
        timestamp_writes: None,
    });
    pass.set_pipeline(pipeline);
    pass.set_bind_group(0, bg, &[]);
    pass.dispatch_workgroups(groups.0, groups.1, groups.2);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shader_passes_naga_validation() {
        for k in ALL {
            for &(channels, batch, ppt) in &[(3, 256, 4), (9, 128, 16), (19, 64, 4), (19, 64, 16)] {
                let src = prepare_with(k, channels, batch, ppt).unwrap_or_else(|e| panic!("{e}"));
                let name = k.name;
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
            if stem.ends_with("_common") {
                continue;
            }
            assert!(
                ALL.iter().any(|k| k.file == stem),
                "{name} is the source of no entry of shaders::ALL"
            );
        }
    }

    #[test]
    fn substitute_refuses_a_pattern_that_does_not_occur_exactly_once() {
        assert_eq!(substitute("k", "a b c", "b", "x").unwrap(), "a x c");
        let missing = substitute("k", "a b c", "d", "x").unwrap_err();
        assert_eq!(missing.count, 0);
        assert!(missing.to_string().contains("shader k"), "{missing}");
        assert_eq!(substitute("k", "b b", "b", "x").unwrap_err().count, 2);
        assert!(substitute("k", "abc", "", "x").is_err());
    }

    #[test]
    fn every_edit_and_constant_of_every_kernel_matches_exactly_once() {
        for k in ALL {
            prepare(k, 7, 64).unwrap_or_else(|e| panic!("{e}"));
        }
        // A constant is substituted, not left at its template value.
        let src = source("splat_rasterize_backward", 7, 64);
        assert!(
            src.contains("const CHANNELS: u32 = 7u;") && src.contains("const BATCH: u32 = 64u;")
        );
        let src = prepare_with(kernel("splat_rasterize"), 3, 256, 16).unwrap();
        assert!(src.contains("const PPT: u32 = 16u;"));
        assert_eq!(pixels_per_thread(wgpu::DeviceType::Cpu), 16);
        assert_eq!(pixels_per_thread(wgpu::DeviceType::DiscreteGpu), 4);
        // A kernel without the template constants refuses them if they were declared: the
        // table says which files carry them.
        let mut fake = *kernel("splat_adam");
        fake.consts = RASTER_CONSTS;
        assert!(prepare(&fake, 3, 256).is_err());
    }

    #[test]
    fn subgroup_backward_differs_from_the_plain_one_only_by_its_edits() {
        // Compared before unrolling, where each edited line occurs once.
        let plain = template(kernel("splat_rasterize_backward"), 3, 256, 4).unwrap();
        let sub = template(kernel("splat_rasterize_backward_subgroup"), 3, 256, 4).unwrap();
        assert_ne!(plain, sub);
        let mut undone = sub.clone();
        for (pattern, with) in SUBGROUP_BACKWARD_EDITS.iter().rev() {
            undone = substitute("undo", &undone, with, pattern).unwrap();
        }
        assert_eq!(undone, plain);
        assert!(sub.contains("subgroupAdd") && !plain.contains("subgroupAdd"));
        assert!(
            !sub.contains("enable subgroups"),
            "lavapipe refuses the directive"
        );
    }

    #[test]
    fn unroll_writes_out_marked_loops_nested_and_keeps_the_rest() {
        let src = "fn f() {\n    var a = 0u;\n    for (var c = 0u; c < CH; c++) { // unroll\n        for (var q = 0u; q < 2u; q++) { // unroll\n            a += c * q;\n        }\n    }\n    for (var i = 0u; i < CH; i++) {\n        a += i;\n    }\n}\n";
        let out = unroll("k", src, &[("CH", 3)]).unwrap();
        assert!(!out.contains(UNROLL_MARK), "{out}");
        assert_eq!(out.matches("a += c * q;").count(), 6, "{out}");
        for c in 0..3 {
            assert!(out.contains(&format!("{{ let c = {c}u;")), "{out}");
        }
        assert_eq!(out.matches("{ let q = 1u;").count(), 3, "{out}");
        // The unmarked loop stays a loop.
        assert!(out.contains("for (var i = 0u; i < CH; i++) {\n"), "{out}");
        assert!(out.ends_with("}\n"));
        // The result is still valid WGSL with the same meaning (one function, braces balanced).
        let wgsl = format!("const CH: u32 = 3u;\n{out}");
        let wgsl = wgsl.replace("fn f() {", "@compute @workgroup_size(1) fn main() {");
        validate("unrolled", &wgsl).unwrap();
        // A bound of zero leaves nothing of the loop.
        let none = unroll("k", src, &[("CH", 0)]).unwrap();
        assert!(!none.contains("a += c * q;") && none.contains("a += i;"));
    }

    #[test]
    fn unroll_refuses_what_it_cannot_expand_and_names_the_line() {
        let cases = [
            // Unknown bound.
            (
                "x\nfor (var c = 0u; c < NOPE; c++) { // unroll\n}\n",
                2,
                "unknown loop bound",
            ),
            // Not starting at zero.
            (
                "for (var c = 1u; c < 4u; c++) { // unroll\n}\n",
                1,
                "marked line",
            ),
            // Counter mismatch.
            (
                "for (var c = 0u; d < 4u; c++) { // unroll\n}\n",
                1,
                "marked line",
            ),
            // Unclosed.
            (
                "for (var c = 0u; c < 4u; c++) { // unroll\n  a();\n",
                1,
                "no closing brace",
            ),
            // Closing brace shares its line.
            (
                "for (var c = 0u; c < 4u; c++) { // unroll\n  a(); }\n",
                1,
                "only `}`",
            ),
            // Control flow that would leave the unrolled block instead of the loop.
            (
                "for (var c = 0u; c < 4u; c++) { // unroll\n  if c > 1u {\n    break;\n  }\n}\n",
                1,
                "break",
            ),
            (
                "for (var c = 0u; c < 4u; c++) { // unroll\n  continue;\n}\n",
                1,
                "continue",
            ),
            // A line that closes the loop and opens another block is refused, not misread.
            (
                "for (var c = 0u; c < 2u; c++) { // unroll\n  a();\n} if x {\n  b();\n}\n",
                1,
                "only `}`",
            ),
            // An error inside a nested expansion names the line of the source given.
            (
                "for (var c = 0u; c < 2u; c++) { // unroll\n  for (var q = 0u; q < NOPE; q++) { // unroll\n  }\n}\n",
                2,
                "unknown loop bound",
            ),
        ];
        for (src, line, what) in cases {
            let e = unroll("kern", src, &[]).unwrap_err();
            assert_eq!(e.line, line, "{src:?}: {e}");
            assert!(e.to_string().contains(what), "{src:?}: {e}");
            assert!(e.to_string().contains("shader kern"), "{e}");
        }
        // A brace in a comment does not count; a word containing `break` is not `break`.
        let ok = "for (var c = 0u; c < 2u; c++) { // unroll\n  breaker(c); // }\n}\n";
        assert_eq!(
            unroll("k", ok, &[]).unwrap().matches("breaker(c);").count(),
            2
        );
    }

    #[test]
    fn rasterisers_leave_no_marked_loop_and_no_indexed_state_loop() {
        for name in [
            "splat_rasterize",
            "splat_rasterize_backward",
            "splat_rasterize_backward_subgroup",
        ] {
            for (channels, ppt) in [(3, 4), (3, 16), (9, 16)] {
                let src = prepare_with(kernel(name), channels, 64, ppt).unwrap();
                assert!(
                    !src.lines().any(|l| l.trim_end().ends_with(UNROLL_MARK)),
                    "{name}: a marked loop is left"
                );
                // The loops over channels and pixel groups are gone.
                for bound in ["c < CHANNELS", "q < QV", "k < PPT"] {
                    assert!(!src.contains(bound), "{name} {channels} {ppt}: {bound}");
                }
            }
        }
    }

    #[test]
    fn unroll_bounds_are_the_constants_the_kernels_define() {
        for k in ALL.iter().filter(|k| !k.consts.is_empty()) {
            for (channels, ppt) in [(3, 4), (9, 16), (19, 4)] {
                let src = template(k, channels, 64, ppt).unwrap();
                let module = validate(k.name, &format!("{}\n{src}", k.prelude.source()))
                    .unwrap_or_else(|e| panic!("{e}"));
                let mut found = 0;
                for (name, want) in unroll_bounds(channels, ppt) {
                    let Some(c) = module
                        .constants
                        .iter()
                        .find(|(_, c)| c.name.as_deref() == Some(name))
                    else {
                        continue;
                    };
                    found += 1;
                    let got = match module.global_expressions[c.1.init] {
                        naga::Expression::Literal(naga::Literal::U32(v)) => v,
                        ref e => panic!("{}: {name} is not evaluated: {e:?}", k.name),
                    };
                    assert_eq!(got, want, "{} {name} ({channels}, {ppt})", k.name);
                }
                // CHANNELS, PPT and QV at least: the rasterisers' loop bounds.
                assert!(found >= 3, "{}: {found} bounds defined", k.name);
            }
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
