// splat_rasterize.wgsl — per-tile front-to-back alpha compositing (forward).
//
// Bindings: 0 uniform Camera (dims, background),
//   1 geo_a, 2 geo_b, 3 colors (read, per slot), 4 isect_vals (read: slots sorted by tile, then
//   depth), 5 ranges (read, per tile [start, end)),
//   6 out_img (write: CHANNELS colour/feature planes, then expected depth (with a threshold
//   τ = bitcast(cfg3.w) > 0: z of the splat at which transmittance first falls below τ, else
//   0), then alpha; planar
//   width × height each), 7 final_t (write, per pixel transmittance), 8 last_idx (write, per
//   pixel: 1 + index within its tile's range of the last Gaussian composited, 0 if none).
// Threads: one workgroup of THREADS = 256 / PPT threads per 16×16 tile; thread t owns the PPT
// pixels (t % 16, t / 16 + RSTEP k), k = 0..PPT-1, RSTEP = THREADS / 16 — the lanes of QV
// vec4 states (pixel k is lane k % 4 of state k / 4) — so each splat read from workgroup
// memory serves PPT pixels with branch-free vector math. PPT is 4 on GPUs and 16 on CPU
// adapters, where a workgroup-memory read costs far more than the arithmetic it feeds.
// The tile's splats are streamed through workgroup memory BATCH at a time; the loop ends
// early once every pixel's transmittance would fall under 1e-4. CHANNELS, BATCH and PPT are
// substituted by the host.
// Loops marked `// unroll` are written out by the host (src/splat/shaders.rs, `unroll`), so
// the private per-pixel arrays are indexed by constants only and stay in registers.

const CHANNELS: u32 = 3u;
const BATCH: u32 = 256u;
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
@group(0) @binding(6) var<storage, read_write> out_img: array<f32>;
@group(0) @binding(7) var<storage, read_write> final_t: array<f32>;
@group(0) @binding(8) var<storage, read_write> last_idx: array<u32>;

var<workgroup> s_a: array<vec4<f32>, BATCH>;
var<workgroup> s_b: array<vec4<f32>, BATCH>;
var<workgroup> s_c: array<f32, BATCH * CHANNELS>;
var<workgroup> n_done: atomic<u32>;
var<workgroup> done_snapshot: u32;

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
    let end = ranges[2u * t_safe + 1u];
    var n_batches = (end - start + BATCH - 1u) / BATCH;
    if !tile_ok {
        n_batches = 0u;
    }

    // Pixel k of the thread is lane k % 4 of the vec4 states at index k / 4 (branch-free SIMD
    // math over 4 pixels at a time).
    var pys: array<vec4<u32>, QV>;
    var inside: array<vec4<bool>, QV>;
    var done: array<vec4<bool>, QV>;
    var pcy: array<vec4<f32>, QV>;
    var t: array<vec4<f32>, QV>;
    var depth: array<vec4<f32>, QV>;
    var last: array<vec4<u32>, QV>;
    // acc[c * QV + q]: channel c of the pixels of state q.
    var acc: array<vec4<f32>, CHANNELS * QV>;
    var finished = true;
    for (var q = 0u; q < QV; q++) { // unroll
        pys[q] = vec4<u32>(py0) + RSTEP * (vec4<u32>(4u * q) + vec4<u32>(0u, 1u, 2u, 3u));
        inside[q] = vec4<bool>(tile_ok && px < width) & (pys[q] < vec4<u32>(height));
        done[q] = !inside[q];
        pcy[q] = vec4<f32>(pys[q]) + vec4<f32>(0.5);
        t[q] = vec4<f32>(1.0);
        finished = finished && all(done[q]);
    }
    let pcx = f32(px) + 0.5;
    let tau = bitcast<f32>(cam.cfg3.w);
    let thresholded = tau > 0.0;

    if lid == 0u {
        atomicStore(&n_done, 0u);
    }
    workgroupBarrier();
    if finished {
        atomicAdd(&n_done, 1u);
    }
    var seen = 0u;
    for (var b = 0u; b < n_batches; b++) {
        workgroupBarrier();
        if lid == 0u {
            done_snapshot = atomicLoad(&n_done);
        }
        let all_done = workgroupUniformLoad(&done_snapshot);
        if all_done >= THREADS {
            break;
        }
        for (var l = lid; l < BATCH; l += THREADS) {
            let idx = start + b * BATCH + l;
            if idx < end {
                let s = isect_vals[idx];
                s_a[l] = geo_a[s];
                s_b[l] = geo_b[s];
                for (var c = 0u; c < CHANNELS; c++) { // unroll
                    s_c[l * CHANNELS + c] = colors[s * CHANNELS + c];
                }
            }
        }
        workgroupBarrier();
        let cnt = min(BATCH, end - start - b * BATCH);
        for (var j = 0u; j < cnt; j++) {
            if finished {
                break;
            }
            seen += 1u;
            let ga = s_a[j];
            let gb = s_b[j];
            var col: array<f32, CHANNELS>;
            for (var c = 0u; c < CHANNELS; c++) { // unroll
                col[c] = s_c[j * CHANNELS + c];
            }
            let dx = ga.x - pcx;
            var now_done = true;
            for (var q = 0u; q < QV; q++) { // unroll
                let dy = vec4<f32>(ga.y) - pcy[q];
                let power = -0.5 * (ga.z * dx * dx + gb.x * dy * dy) - ga.w * dx * dy;
                let alpha = min(vec4<f32>(0.99), gb.y * exp(power));
                let next_t = t[q] * (vec4<f32>(1.0) - alpha);
                let valid = !done[q] & (power <= vec4<f32>(0.0)) & (alpha >= vec4<f32>(1.0 / 255.0));
                let stop = valid & (next_t < vec4<f32>(1e-4));
                let contrib = valid & !stop;
                done[q] = done[q] | stop;
                let wgt = select(vec4<f32>(0.0), alpha * t[q], contrib);
                for (var c = 0u; c < CHANNELS; c++) { // unroll
                    acc[c * QV + q] += col[c] * wgt;
                }
                if thresholded {
                    let crossed = contrib & (t[q] >= vec4<f32>(tau)) & (next_t < vec4<f32>(tau));
                    depth[q] = select(depth[q], vec4<f32>(gb.w), crossed);
                } else {
                    depth[q] += gb.w * wgt;
                }
                t[q] = select(t[q], next_t, contrib);
                last[q] = select(last[q], vec4<u32>(seen), contrib);
                now_done = now_done && all(done[q]);
            }
            if now_done {
                finished = true;
                atomicAdd(&n_done, 1u);
            }
        }
    }

    let hw = width * height;
    for (var k = 0u; k < PPT; k++) { // unroll
        let q = k / 4u;
        let l = k % 4u;
        if inside[q][l] {
            let pix = pys[q][l] * width + px;
            for (var c = 0u; c < CHANNELS; c++) { // unroll
                var bgc = 0.0;
                if c < 3u {
                    bgc = cam.bg[min(c, 2u)];
                }
                out_img[c * hw + pix] = acc[c * QV + q][l] + t[q][l] * bgc;
            }
            out_img[CHANNELS * hw + pix] = depth[q][l];
            out_img[(CHANNELS + 1u) * hw + pix] = 1.0 - t[q][l];
            final_t[pix] = t[q][l];
            last_idx[pix] = last[q][l];
        }
    }
}
