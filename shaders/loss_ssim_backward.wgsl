// loss_ssim_backward.wgsl — gradient of (1 - λ) L1 + λ (1 - SSIM) with respect to the render:
// the column filter of loss_ssim_backward_rows.wgsl's row-filtered gradient maps, combined per
// pixel, plus the L1 term.
//
//   dL/dx(q) = l1_scale · sign(x(q) - y(q)) + B[g_mu](q) + 2 x(q) B[g_xx](q) + y(q) B[g_xy](q)
//
// with B the zero-padded 11×11 Gaussian filter (its own adjoint: the window is symmetric) and
// the maps already scaled by -λ / (pixels · channels).
//
// Prefixed with ssim_common.wgsl (geometry, LossParams at binding 0, the window).
// Bindings: 0 uniform LossParams (as loss_ssim.wgsl; scales.x = (1 - λ) / (pixels · channels)),
//   1 render (read, planes 0..2), 2 target (read, 3 planes), 3 hmaps (read, 9 planes),
//   4 dl (write: planes 0..2 of the renderer's dL/dimage, CHANNELS planes in all).
// Threads: one per (column, run of SEG pixels of that column, channel): gid = (column, run,
//   channel); the host dispatches ceil(height / SEG) runs, so every run starts inside the image.

@group(0) @binding(1) var<storage, read> render: array<f32>;
@group(0) @binding(2) var<storage, read> target_img: array<f32>;
@group(0) @binding(3) var<storage, read> hmaps: array<f32>;
@group(0) @binding(4) var<storage, read_write> dl: array<f32>;

@compute @workgroup_size(64, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let width = lp.dims.x;
    let height = lp.dims.y;
    let hw = width * height;
    let col = gid.x;
    let y0 = gid.y * SEG;
    let c = gid.z;
    if col >= width {
        return;
    }
    let w = window();
    let base = 3u * c * hw + col;
    var v: array<vec3<f32>, SPAN>;
    for (var k = 0u; k < SPAN; k++) {
        let gy = i32(y0 + k) - i32(R);
        var e = vec3<f32>(0.0);
        if inside_axis(gy, height) {
            let p = base + u32(gy) * width;
            e = vec3<f32>(hmaps[p], hmaps[p + hw], hmaps[p + 2u * hw]);
        }
        v[k] = e;
    }
    for (var j = 0u; j < SEG; j++) {
        let row = y0 + j;
        if row >= height {
            break;
        }
        var b = vec3<f32>(0.0);
        for (var k = 0u; k < 11u; k++) {
            b += w[k] * v[j + k];
        }
        let q = c * hw + row * width + col;
        let x = render[q];
        let y = target_img[q];
        dl[q] = lp.scales.x * sign(x - y) + b.x + 2.0 * x * b.y + y * b.z;
    }
}
