// splat_rasterize_backward.wgsl — per-tile back-to-front gradient of the compositing.
//
// Bindings: 0 uniform Camera, 1 geo_a, 2 geo_b, 3 colors, 4 isect_vals, 5 ranges (as forward),
//   6 final_t, 7 last_idx (read, saved by the forward pass), 8 dl_dimg (read: CHANNELS planes),
//   9 grad_a (atomic, per slot: d mean.x, d mean.y, d conic.x, d conic.y),
//   10 grad_b (atomic, per slot: d conic.z, d opacity), 11 grad_c (atomic, per slot: CHANNELS).
// Threads: one workgroup of THREADS = 256 / PPT threads per 16×16 tile; thread t owns the PPT
// pixels of the forward pass (the lanes of its QV vec4 states). Batches of BATCH splats are
// walked from the tile's last contributor back to its first; each pixel recovers the
// transmittance before a splat as T / (1 - alpha). A thread sums its pixels' gradients for a
// splat in registers, adds them
// to workgroup memory (float add by compare-exchange), and after each batch one thread per
// splat adds the totals to the global buffers: one global atomic per splat and tile.
// The forward saves only the final transmittance and last index per pixel.
// Loops marked `// unroll` are written out by the host (src/splat/shaders.rs, `unroll`), so
// the private per-pixel arrays are indexed by constants only and stay in registers.
//
// The subgroup variant (`splat_rasterize_backward_subgroup`, where the adapter has SUBGROUP) is
// derived from this file by the edits in src/splat/shaders.rs (SUBGROUP_BACKWARD_EDITS): it
// also sums a splat's gradients across the subgroup before one lane adds them to workgroup
// memory. Keep the three edited lines as they are or update the edits with them.

const CHANNELS: u32 = 3u;
const BATCH: u32 = 256u;
const GSTRIDE: u32 = CHANNELS + 6u;
const PPT: u32 = 4u;
const QV: u32 = PPT / 4u;
const THREADS: u32 = 256u / PPT;
const RSTEP: u32 = THREADS / 16u;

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

@compute @workgroup_size(THREADS)
fn main(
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
    let px = (t_safe % tiles_x) * 16u + lid % 16u;
    let py0 = (t_safe / tiles_x) * 16u + lid / 16u;
    let start = ranges[2u * t_safe];
    let hw = width * height;
    let pcx = f32(px) + 0.5;

    // Pixel k of the thread is lane k % 4 of the vec4 states at index k / 4, as in the forward.
    var pys: array<vec4<u32>, QV>;
    var inside: array<vec4<bool>, QV>;
    var pcy: array<vec4<f32>, QV>;
    var t: array<vec4<f32>, QV>;
    var last: array<vec4<u32>, QV>;
    // dl[c * QV + q], behind[c * QV + q]: channel c of the pixels of state q.
    var dl: array<vec4<f32>, CHANNELS * QV>;
    var behind: array<vec4<f32>, CHANNELS * QV>;
    var my_max = 0u;
    for (var q = 0u; q < QV; q++) { // unroll
        pys[q] = vec4<u32>(py0) + RSTEP * (vec4<u32>(4u * q) + vec4<u32>(0u, 1u, 2u, 3u));
        inside[q] = vec4<bool>(tile_ok && px < width) & (pys[q] < vec4<u32>(height));
        pcy[q] = vec4<f32>(pys[q]) + vec4<f32>(0.5);
        t[q] = vec4<f32>(1.0);
        for (var l = 0u; l < 4u; l++) { // unroll
            if inside[q][l] {
                let pix = pys[q][l] * width + px;
                t[q][l] = final_t[pix];
                last[q][l] = last_idx[pix];
                for (var c = 0u; c < CHANNELS; c++) { // unroll
                    dl[c * QV + q][l] = dl_dimg[c * hw + pix];
                }
            }
        }
        for (var c = 0u; c < CHANNELS; c++) { // unroll
            if c < 3u {
                behind[c * QV + q] = t[q] * cam.bg[min(c, 2u)];
            }
        }
        my_max = max(my_max, max(max(last[q].x, last[q].y), max(last[q].z, last[q].w)));
    }
    if lid == 0u {
        atomicStore(&max_last, 0u);
    }
    for (var i = lid; i < BATCH * GSTRIDE; i += THREADS) {
        atomicStore(&s_g[i], 0u);
    }
    workgroupBarrier();
    atomicMax(&max_last, my_max);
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
        for (var l = lid; l < cnt; l += THREADS) {
            let s = isect_vals[start + hi - 1u - l];
            s_slot[l] = s;
            s_a[l] = geo_a[s];
            s_b[l] = geo_b[s];
            for (var c = 0u; c < CHANNELS; c++) { // unroll
                s_c[l * CHANNELS + c] = colors[s * CHANNELS + c];
            }
        }
        workgroupBarrier();
        for (var j = 0u; j < cnt; j++) {
            let pos = hi - 1u - j;
            let ga = s_a[j];
            let gb = s_b[j];
            var col: array<f32, CHANNELS>;
            for (var c = 0u; c < CHANNELS; c++) { // unroll
                col[c] = s_c[j * CHANNELS + c];
            }
            let dx = ga.x - pcx;
            var vals: array<f32, GSTRIDE>;
            var hit = false;
            for (var q = 0u; q < QV; q++) { // unroll
                let dy = vec4<f32>(ga.y) - pcy[q];
                let power = -0.5 * (ga.z * dx * dx + gb.x * dy * dy) - ga.w * dx * dy;
                let gval = exp(power);
                let alpha = min(vec4<f32>(0.99), gb.y * gval);
                let valid = inside[q] & (vec4<u32>(pos) < last[q]) & (power <= vec4<f32>(0.0)) & (alpha >= vec4<f32>(1.0 / 255.0));
                if any(valid) {
                    hit = true;
                    let one_minus = vec4<f32>(1.0) - alpha;
                    t[q] = select(t[q], t[q] / one_minus, valid);
                    let wgt = select(vec4<f32>(0.0), alpha * t[q], valid);
                    var d_alpha = vec4<f32>(0.0);
                    for (var c = 0u; c < CHANNELS; c++) { // unroll
                        let i = c * QV + q;
                        d_alpha += dl[i] * (col[c] * t[q] - behind[i] / one_minus);
                        behind[i] += col[c] * wgt;
                        vals[6u + c] += dot(wgt, dl[i]);
                    }
                    let unclamped = valid & (gb.y * gval <= vec4<f32>(0.99));
                    let d_power = select(vec4<f32>(0.0), d_alpha * alpha, unclamped);
                    let one = vec4<f32>(1.0);
                    vals[0] += dot(-(ga.z * dx + ga.w * dy), d_power);
                    vals[1] += dot(-(gb.x * dy + ga.w * dx), d_power);
                    vals[2] += -0.5 * dx * dx * dot(d_power, one);
                    vals[3] += -dx * dot(dy, d_power);
                    vals[4] += -0.5 * dot(dy * dy, d_power);
                    vals[5] += dot(select(vec4<f32>(0.0), d_alpha * gval, unclamped), one);
                }
            }
            if hit {
                let g0 = j * GSTRIDE;
                for (var kk = 0u; kk < GSTRIDE; kk++) { // unroll
                    if vals[kk] != 0.0 {
                        add_shared(g0 + kk, vals[kk]);
                    }
                }
            }
        }
        workgroupBarrier();
        for (var l = lid; l < cnt; l += THREADS) {
            let s = s_slot[l];
            let g0 = l * GSTRIDE;
            for (var k = 0u; k < 4u; k++) { // unroll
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
            for (var c = 0u; c < CHANNELS; c++) { // unroll
                let v = bitcast<f32>(atomicExchange(&s_g[g0 + 6u + c], 0u));
                if v != 0.0 {
                    add_gc(CHANNELS * s + c, v);
                }
            }
        }
        workgroupBarrier();
    }
}
