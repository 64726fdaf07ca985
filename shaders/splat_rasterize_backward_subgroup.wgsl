// splat_rasterize_backward_subgroup.wgsl — as splat_rasterize_backward.wgsl, but each
// splat's per-pixel gradients are first summed across the subgroup (subgroupAdd) and only one
// lane per subgroup adds them to workgroup memory: 8–32× fewer compare-exchange loops. Used
// when the adapter has the SUBGROUP feature. Every lane walks every splat of the batch (the
// loop bound is workgroup-uniform) and contributes zeros where the splat does not reach it.
//
// Bindings: 0 uniform Camera, 1 geo_a, 2 geo_b, 3 colors, 4 isect_vals, 5 ranges (as forward),
//   6 final_t, 7 last_idx (read, saved by the forward pass), 8 dl_dimg (read: CHANNELS planes),
//   9 grad_a (atomic, per slot: d mean.x, d mean.y, d conic.x, d conic.y),
//   10 grad_b (atomic, per slot: d conic.z, d opacity), 11 grad_c (atomic, per slot: CHANNELS).
// Threads: one 16×16 workgroup per tile, one thread per pixel. Batches of BATCH splats are
// walked from the tile's last contributor back to its first; each pixel recovers the
// transmittance before a splat as T / (1 - alpha) and accumulates its gradients into
// workgroup memory (float add by compare-exchange), which one thread per splat then adds to
// the global buffers: one global atomic per splat per tile rather than per pixel.
// The forward saves only the final transmittance and last index per pixel.

const CHANNELS: u32 = 3u;
const BATCH: u32 = 256u;
const GSTRIDE: u32 = CHANNELS + 6u;

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> geo_a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> geo_b: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> colors: array<f32>;
@group(0) @binding(4) var<storage, read> isect_vals: array<u32>;
@group(0) @binding(5) var<storage, read> ranges: array<u32>;
@group(0) @binding(6) var<storage, read> final_t: array<f32>;
@group(0) @binding(7) var<storage, read> last_idx: array<u32>;
@group(0) @binding(8) var<storage, read> dl_dimg: array<f32>;
@group(0) @binding(9) var<storage, read_write> grad_a: array<atomic<u32>>;
@group(0) @binding(10) var<storage, read_write> grad_b: array<atomic<u32>>;
@group(0) @binding(11) var<storage, read_write> grad_c: array<atomic<u32>>;

var<workgroup> s_a: array<vec4<f32>, BATCH>;
var<workgroup> s_b: array<vec4<f32>, BATCH>;
var<workgroup> s_c: array<f32, BATCH * CHANNELS>;
var<workgroup> s_slot: array<u32, BATCH>;
var<workgroup> s_g: array<atomic<u32>, BATCH * GSTRIDE>;
var<workgroup> max_last: atomic<u32>;
var<workgroup> max_last_snapshot: u32;

fn add_shared(i: u32, v: f32) {
    var old = atomicLoad(&s_g[i]);
    loop {
        let r = atomicCompareExchangeWeak(&s_g[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if r.exchanged {
            break;
        }
        old = r.old_value;
    }
}

fn add_ga(i: u32, v: f32) {
    var old = atomicLoad(&grad_a[i]);
    loop {
        let r = atomicCompareExchangeWeak(&grad_a[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if r.exchanged {
            break;
        }
        old = r.old_value;
    }
}

fn add_gb(i: u32, v: f32) {
    var old = atomicLoad(&grad_b[i]);
    loop {
        let r = atomicCompareExchangeWeak(&grad_b[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if r.exchanged {
            break;
        }
        old = r.old_value;
    }
}

fn add_gc(i: u32, v: f32) {
    var old = atomicLoad(&grad_c[i]);
    loop {
        let r = atomicCompareExchangeWeak(&grad_c[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if r.exchanged {
            break;
        }
        old = r.old_value;
    }
}

// 1D workgroup: subgroup_invocation_id requires it; pixel (x, y) = (lid % 16, lid / 16).
@compute @workgroup_size(256)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_invocation_id) sg_lane: u32,
) {
    let width = cam.dims.x;
    let height = cam.dims.y;
    let tiles_x = cam.dims.z;
    let tile = wid.x + wid.y * nwg.x;
    let n_tiles = tiles_x * cam.dims.w;
    let tile_ok = tile < n_tiles;
    let t_safe = min(tile, n_tiles - 1u);
    let px = (t_safe % tiles_x) * 16u + lid % 16u;
    let py = (t_safe / tiles_x) * 16u + lid / 16u;
    let inside = tile_ok && px < width && py < height;
    let pc = vec2<f32>(f32(px) + 0.5, f32(py) + 0.5);
    let start = ranges[2u * t_safe];
    let hw = width * height;
    let pix = min(py * width + px, hw - 1u);

    var t = 1.0;
    var last = 0u;
    var dl: array<f32, CHANNELS>;
    var behind: array<f32, CHANNELS>;
    if inside {
        t = final_t[pix];
        last = last_idx[pix];
        for (var c = 0u; c < CHANNELS; c++) {
            dl[c] = dl_dimg[c * hw + pix];
            if c < 3u {
                behind[c] = t * cam.bg[c];
            }
        }
    }
    if lid == 0u {
        atomicStore(&max_last, 0u);
    }
    for (var k = lid; k < BATCH * GSTRIDE; k += 256u) {
        atomicStore(&s_g[k], 0u);
    }
    workgroupBarrier();
    atomicMax(&max_last, last);
    workgroupBarrier();
    if lid == 0u {
        max_last_snapshot = atomicLoad(&max_last);
    }
    var count = workgroupUniformLoad(&max_last_snapshot);
    if !tile_ok {
        count = 0u;
    }
    let n_batches = (count + BATCH - 1u) / BATCH;
    for (var b = 0u; b < n_batches; b++) {
        // Batch b covers range positions [hi - cnt, hi), walked downwards.
        let hi = count - b * BATCH;
        let cnt = min(BATCH, hi);
        if lid < cnt {
            let s = isect_vals[start + hi - 1u - lid];
            s_slot[lid] = s;
            s_a[lid] = geo_a[s];
            s_b[lid] = geo_b[s];
            for (var c = 0u; c < CHANNELS; c++) {
                s_c[lid * CHANNELS + c] = colors[s * CHANNELS + c];
            }
        }
        workgroupBarrier();
        for (var j = 0u; j < cnt; j++) {
            let pos = hi - 1u - j;
            var vals: array<f32, GSTRIDE>;
            var hit = false;
            let ga = s_a[j];
            let gb = s_b[j];
            let d = ga.xy - pc;
            let power = -0.5 * (ga.z * d.x * d.x + gb.x * d.y * d.y) - ga.w * d.x * d.y;
            let gval = exp(min(power, 0.0));
            let alpha = min(0.99, gb.y * gval);
            if inside && pos < last && power <= 0.0 && alpha >= 1.0 / 255.0 {
                hit = true;
                t = t / (1.0 - alpha);
                let wgt = alpha * t;
                var d_alpha = 0.0;
                for (var c = 0u; c < CHANNELS; c++) {
                    let col = s_c[j * CHANNELS + c];
                    d_alpha += dl[c] * (col * t - behind[c] / (1.0 - alpha));
                    behind[c] += col * wgt;
                    vals[6u + c] = wgt * dl[c];
                }
                if gb.y * gval <= 0.99 {
                    let d_power = d_alpha * alpha;
                    vals[0] = -(ga.z * d.x + ga.w * d.y) * d_power;
                    vals[1] = -(gb.x * d.y + ga.w * d.x) * d_power;
                    vals[2] = -0.5 * d.x * d.x * d_power;
                    vals[3] = -d.x * d.y * d_power;
                    vals[4] = -0.5 * d.y * d.y * d_power;
                    vals[5] = d_alpha * gval;
                }
            }
            if subgroupAny(hit) {
                let g0 = j * GSTRIDE;
                for (var k = 0u; k < GSTRIDE; k++) {
                    let s = subgroupAdd(vals[k]);
                    if sg_lane == 0u && s != 0.0 {
                        add_shared(g0 + k, s);
                    }
                }
            }
        }
        workgroupBarrier();
        if lid < cnt {
            let s = s_slot[lid];
            let g0 = lid * GSTRIDE;
            for (var k = 0u; k < 4u; k++) {
                let v = bitcast<f32>(atomicExchange(&s_g[g0 + k], 0u));
                if v != 0.0 {
                    add_ga(4u * s + k, v);
                }
            }
            for (var k = 0u; k < 2u; k++) {
                let v = bitcast<f32>(atomicExchange(&s_g[g0 + 4u + k], 0u));
                if v != 0.0 {
                    add_gb(2u * s + k, v);
                }
            }
            for (var c = 0u; c < CHANNELS; c++) {
                let v = bitcast<f32>(atomicExchange(&s_g[g0 + 6u + c], 0u));
                if v != 0.0 {
                    add_gc(CHANNELS * s + c, v);
                }
            }
        }
        workgroupBarrier();
    }
}
