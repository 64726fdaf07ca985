// loss_ssim_backward_rows.wgsl — first half of the SSIM gradient: the row filter of
// loss_ssim.wgsl's nine gradient maps (g_mu, g_xx, g_xy of each channel) with the window.
//
// Prefixed with ssim_common.wgsl (geometry, LossParams at binding 0, the window).
// Bindings: 0 uniform LossParams {dims: width, height, -, -}; 1 gmaps (read: 9 planes),
//   2 hmaps (write: 9 planes, the same layout, filtered along rows).
// Threads: one per (run of SEG pixels of a row, row, channel): gid = (run, row, channel).

@group(0) @binding(1) var<storage, read> gmaps: array<f32>;
@group(0) @binding(2) var<storage, read_write> hmaps: array<f32>;

@compute @workgroup_size(8, 8)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let width = lp.dims.x;
    let height = lp.dims.y;
    let hw = width * height;
    let row = gid.y;
    let x0 = gid.x * SEG;
    let c = gid.z;
    if row >= height || x0 >= width {
        return;
    }
    let w = window();
    let line = 3u * c * hw + row * width;
    var v: array<vec3<f32>, SPAN>;
    for (var k = 0u; k < SPAN; k++) {
        let gx = i32(x0 + k) - i32(R);
        var e = vec3<f32>(0.0);
        if inside_axis(gx, width) {
            let q = line + u32(gx);
            e = vec3<f32>(gmaps[q], gmaps[q + hw], gmaps[q + 2u * hw]);
        }
        v[k] = e;
    }
    for (var j = 0u; j < SEG; j++) {
        if x0 + j >= width {
            break;
        }
        var h = vec3<f32>(0.0);
        for (var k = 0u; k < 11u; k++) {
            h += w[k] * v[j + k];
        }
        let p = line + x0 + j;
        hmaps[p] = h.x;
        hmaps[p + hw] = h.y;
        hmaps[p + 2u * hw] = h.z;
    }
}
