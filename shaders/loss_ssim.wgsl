// loss_ssim.wgsl — second half of the SSIM forward pass of the photometric loss
// (1 - λ) L1 + λ (1 - SSIM) on 3 planar channels: the column filter of loss_ssim_rows.wgsl's
// statistics, the per-pixel SSIM, the partial derivatives of the SSIM map with respect to its
// local statistics, and per-workgroup partial sums.
//
// SSIM as 3DGS: 11×11 Gaussian window (σ = 1.5, normalised), C1 = 0.01², C2 = 0.03², zero
// padding ("same" size), mean over pixels and channels. With μ, E[xx], E[xy] the windowed
// statistics of pixel p, the gradient of Σ_p SSIM(p) with respect to x(q) is
//   Σ_p w(p - q) (g_mu(p) + 2 x(q) g_xx(p) + y(q) g_xy(p)),
// so this kernel writes the three maps g_mu, g_xx, g_xy (already multiplied by `ssim_scale`)
// and loss_ssim_backward_rows.wgsl + loss_ssim_backward.wgsl filter them with the same
// (symmetric) window.
//
// Prefixed with ssim_common.wgsl (geometry, LossParams at binding 0, the window).
// Bindings: 0 uniform LossParams {dims: width, height, -, flags; scales: l1 scale, ssim scale,
//   -, -}; flags bit 0 = clamp the render to [0, 1] first (evaluation), bit 1 = write the
//   gradient maps; 1 render (read: planes 0..2), 2 target (read: 3 planes), 3 stats (read: the
//   15 row-filtered planes), 4 gmaps (write: 9 planes, channel c's g_mu, g_xx, g_xy at planes
//   3c, 3c + 1, 3c + 2), 5 partials (write, per workgroup: Σ SSIM, Σ |x - y|, Σ (x - y)², 0).
// Threads: one per (column, run of SEG pixels of that column, channel): gid = (column, run,
// channel), workgroups of 64 columns; the host dispatches ceil(height / SEG) runs, so every run
// starts inside the image. Each workgroup's sums are added in a fixed order.

const C1: f32 = 0.0001;
const C2: f32 = 0.0009;

@group(0) @binding(1) var<storage, read> render: array<f32>;
@group(0) @binding(2) var<storage, read> target_img: array<f32>;
@group(0) @binding(3) var<storage, read> stats: array<f32>;
@group(0) @binding(4) var<storage, read_write> gmaps: array<f32>;
@group(0) @binding(5) var<storage, read_write> partials: array<vec4<f32>>;

var<workgroup> red: array<vec4<f32>, 64>;

@compute @workgroup_size(64, 1)
fn main(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let width = lp.dims.x;
    let height = lp.dims.y;
    let hw = width * height;
    let clamp_input = (lp.dims.w & 1u) != 0u;
    let write_grad = (lp.dims.w & 2u) != 0u;
    let col = gid.x;
    let y0 = gid.y * SEG;
    let c = gid.z;
    var acc = vec4<f32>(0.0);
    if col < width {
        let w = window();
        let base = 5u * c * hw + col;
        var v4: array<vec4<f32>, SPAN>; // x, y, x², y²
        var v1: array<f32, SPAN>; // xy
        for (var k = 0u; k < SPAN; k++) {
            let gy = i32(y0 + k) - i32(R);
            var s4 = vec4<f32>(0.0);
            var s1 = 0.0;
            if inside_axis(gy, height) {
                let p = base + u32(gy) * width;
                s4 = vec4<f32>(stats[p], stats[p + hw], stats[p + 2u * hw], stats[p + 3u * hw]);
                s1 = stats[p + 4u * hw];
            }
            v4[k] = s4;
            v1[k] = s1;
        }
        let scale = lp.scales.y;
        for (var j = 0u; j < SEG; j++) {
            let row = y0 + j;
            if row >= height {
                break;
            }
            var m = vec4<f32>(0.0);
            var exy = 0.0;
            for (var k = 0u; k < 11u; k++) {
                m += w[k] * v4[j + k];
                exy += w[k] * v1[j + k];
            }
            let mx = m.x;
            let my = m.y;
            let sxx = m.z - mx * mx;
            let syy = m.w - my * my;
            let sxy = exy - mx * my;
            let a1 = 2.0 * mx * my + C1;
            let a2 = 2.0 * sxy + C2;
            let b1 = mx * mx + my * my + C1;
            let b2 = sxx + syy + C2;
            let s = a1 * a2 / (b1 * b2);
            let pix = row * width + col;
            var xv = render[c * hw + pix];
            if clamp_input {
                xv = clamp(xv, 0.0, 1.0);
            }
            let d = xv - target_img[c * hw + pix];
            acc += vec4<f32>(s, abs(d), d * d, 0.0);
            if write_grad {
                let d_a1 = a2 / (b1 * b2);
                let d_a2 = a1 / (b1 * b2);
                let d_b1 = -s / b1;
                let d_b2 = -s / b2;
                let g_mu = d_a1 * 2.0 * my - d_a2 * 2.0 * my + d_b1 * 2.0 * mx - d_b2 * 2.0 * mx;
                gmaps[(3u * c) * hw + pix] = scale * g_mu;
                gmaps[(3u * c + 1u) * hw + pix] = scale * d_b2;
                gmaps[(3u * c + 2u) * hw + pix] = scale * 2.0 * d_a2;
            }
        }
    }
    red[lid] = acc;
    workgroupBarrier();
    if lid == 0u {
        var t = vec4<f32>(0.0);
        for (var i = 0u; i < 64u; i++) {
            t += red[i];
        }
        partials[wid.x + nwg.x * (wid.y + nwg.y * wid.z)] = t;
    }
}
