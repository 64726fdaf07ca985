// splat_rasterize.wgsl — per-tile front-to-back alpha compositing (forward).
//
// Bindings: 0 uniform Camera (dims, background),
//   1 geo_a, 2 geo_b, 3 colors (read, per slot), 4 isect_vals (read: slots sorted by tile, then
//   depth), 5 ranges (read, per tile [start, end)),
//   6 out_img (write: CHANNELS colour/feature planes, then expected depth, then alpha; planar
//   width × height each), 7 final_t (write, per pixel transmittance), 8 last_idx (write, per
//   pixel: 1 + index within its tile's range of the last Gaussian composited, 0 if none).
// Threads: one 16×16 workgroup per tile, one thread per pixel. The tile's splats are streamed
// through workgroup memory BATCH at a time; the loop ends early once every pixel's
// transmittance would fall under 1e-4. CHANNELS and BATCH are substituted by the host.

const CHANNELS: u32 = 3u;
const BATCH: u32 = 256u;

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> geo_a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> geo_b: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> colors: array<f32>;
@group(0) @binding(4) var<storage, read> isect_vals: array<u32>;
@group(0) @binding(5) var<storage, read> ranges: array<u32>;
@group(0) @binding(6) var<storage, read_write> out_img: array<f32>;
@group(0) @binding(7) var<storage, read_write> final_t: array<f32>;
@group(0) @binding(8) var<storage, read_write> last_idx: array<u32>;

var<workgroup> s_a: array<vec4<f32>, BATCH>;
var<workgroup> s_b: array<vec4<f32>, BATCH>;
var<workgroup> s_c: array<f32, BATCH * CHANNELS>;
var<workgroup> n_done: atomic<u32>;
var<workgroup> done_snapshot: u32;

@compute @workgroup_size(16, 16)
fn main(
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let width = cam.dims.x;
    let height = cam.dims.y;
    let tiles_x = cam.dims.z;
    let tile = wid.x + wid.y * nwg.x;
    let n_tiles = tiles_x * cam.dims.w;
    let tile_ok = tile < n_tiles;
    let t_safe = min(tile, n_tiles - 1u);
    let px = (t_safe % tiles_x) * 16u + lid3.x;
    let py = (t_safe / tiles_x) * 16u + lid3.y;
    let inside = tile_ok && px < width && py < height;
    let pc = vec2<f32>(f32(px) + 0.5, f32(py) + 0.5);
    let start = ranges[2u * t_safe];
    let end = ranges[2u * t_safe + 1u];
    var n_batches = (end - start + BATCH - 1u) / BATCH;
    if !tile_ok {
        n_batches = 0u;
    }

    if lid == 0u {
        atomicStore(&n_done, 0u);
    }
    workgroupBarrier();
    var done = !inside;
    if done {
        atomicAdd(&n_done, 1u);
    }
    var t = 1.0;
    var acc: array<f32, CHANNELS>;
    var depth = 0.0;
    var last = 0u;
    var seen = 0u;
    for (var b = 0u; b < n_batches; b++) {
        workgroupBarrier();
        if lid == 0u {
            done_snapshot = atomicLoad(&n_done);
        }
        let all_done = workgroupUniformLoad(&done_snapshot);
        if all_done >= 256u {
            break;
        }
        let idx = start + b * BATCH + lid;
        if lid < BATCH && idx < end {
            let s = isect_vals[idx];
            s_a[lid] = geo_a[s];
            s_b[lid] = geo_b[s];
            for (var c = 0u; c < CHANNELS; c++) {
                s_c[lid * CHANNELS + c] = colors[s * CHANNELS + c];
            }
        }
        workgroupBarrier();
        let cnt = min(BATCH, end - start - b * BATCH);
        for (var j = 0u; j < cnt; j++) {
            if done {
                break;
            }
            seen += 1u;
            let ga = s_a[j];
            let gb = s_b[j];
            let d = ga.xy - pc;
            let power = -0.5 * (ga.z * d.x * d.x + gb.x * d.y * d.y) - ga.w * d.x * d.y;
            if power > 0.0 {
                continue;
            }
            let alpha = min(0.99, gb.y * exp(power));
            if alpha < 1.0 / 255.0 {
                continue;
            }
            let next_t = t * (1.0 - alpha);
            if next_t < 1e-4 {
                done = true;
                atomicAdd(&n_done, 1u);
                break;
            }
            let wgt = alpha * t;
            for (var c = 0u; c < CHANNELS; c++) {
                acc[c] += s_c[j * CHANNELS + c] * wgt;
            }
            depth += gb.w * wgt;
            t = next_t;
            last = seen;
        }
    }
    if inside {
        let hw = width * height;
        let pix = py * width + px;
        for (var c = 0u; c < CHANNELS; c++) {
            var bgc = 0.0;
            if c < 3u {
                bgc = cam.bg[c];
            }
            out_img[c * hw + pix] = acc[c] + t * bgc;
        }
        out_img[CHANNELS * hw + pix] = depth;
        out_img[(CHANNELS + 1u) * hw + pix] = 1.0 - t;
        final_t[pix] = t;
        last_idx[pix] = last;
    }
}
