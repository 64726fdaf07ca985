// loss_ssim_rows.wgsl — first half of the SSIM forward pass: the row filter of the five local
// statistics x, y, x², y², xy of every channel (x the render, y the target), into 15 planes.
//
// Prefixed with ssim_common.wgsl (geometry, LossParams at binding 0, the window).
// Bindings: 0 uniform LossParams {dims: width, height, -, flags}; flags bit 0 = clamp the render
//   to [0, 1] first (evaluation); 1 render (read: planes 0..2, planar width × height),
//   2 target (read: 3 planes), 3 stats (write: 15 planes, channel c's five statistics at planes
//   5c .. 5c + 4 in the order x, y, x², y², xy).
// Threads: one per (run of SEG pixels of a row, row, channel): gid = (run, row, channel).

@group(0) @binding(1) var<storage, read> render: array<f32>;
@group(0) @binding(2) var<storage, read> target_img: array<f32>;
@group(0) @binding(3) var<storage, read_write> stats: array<f32>;

@compute @workgroup_size(8, 8)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let width = lp.dims.x;
    let height = lp.dims.y;
    let hw = width * height;
    let clamp_input = (lp.dims.w & 1u) != 0u;
    let row = gid.y;
    let x0 = gid.x * SEG;
    let c = gid.z;
    if row >= height || x0 >= width {
        return;
    }
    let w = window();
    let line = c * hw + row * width;
    var v: array<vec2<f32>, SPAN>;
    for (var k = 0u; k < SPAN; k++) {
        let gx = i32(x0 + k) - i32(R);
        var e = vec2<f32>(0.0);
        if inside_axis(gx, width) {
            e = vec2<f32>(render[line + u32(gx)], target_img[line + u32(gx)]);
            if clamp_input {
                e.x = clamp(e.x, 0.0, 1.0);
            }
        }
        v[k] = e;
    }
    let out = 5u * c * hw + row * width;
    for (var j = 0u; j < SEG; j++) {
        if x0 + j >= width {
            break;
        }
        var m = vec4<f32>(0.0); // x, y, x², y²
        var mxy = 0.0;
        for (var k = 0u; k < 11u; k++) {
            let e = v[j + k];
            m += w[k] * vec4<f32>(e, e * e);
            mxy += w[k] * e.x * e.y;
        }
        let p = out + x0 + j;
        stats[p] = m.x;
        stats[p + hw] = m.y;
        stats[p + 2u * hw] = m.z;
        stats[p + 3u * hw] = m.w;
        stats[p + 4u * hw] = mxy;
    }
}
