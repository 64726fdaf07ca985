// splat_grad_norm.wgsl — accumulate the running mean of each Gaussian's instance-feature
// gradient norm (the Control stage's stability statistic) after one backward pass.
//
// Bindings (group 0): 0 uniform GradNorm {row stride, feature dim, t = iterations of the
//   window so far including this one (≥ 1), slot capacity of the frame}, 1 uniform Chunk,
//   2 grads (read, stride per Gaussian: the backward's d loss / d parameters), 3 slot_of (read,
//   per Gaussian: its splat slot this frame or INVALID), 4 acc (read/write, 2 f32 per Gaussian:
//   running mean of ‖d loss / d feature‖ over the window's iterations, and the number of those
//   iterations in which the Gaussian was drawn).
// Threads: one per Gaussian of the chunk. Update: mean += (‖g‖ − mean) / t, so after the
// window mean = (1 / (k2 − k1)) Σ ‖∇I_n‖ (an undrawn Gaussian's gradient is zero and counts).

struct GradNorm {
    stride: u32,
    feature_dim: u32,
    t: u32,
    slot_cap: u32,
}

@group(0) @binding(0) var<uniform> gn: GradNorm;
@group(0) @binding(1) var<uniform> chunk: Chunk;
@group(0) @binding(2) var<storage, read> grads: array<f32>;
@group(0) @binding(3) var<storage, read> slot_of: array<u32>;
@group(0) @binding(4) var<storage, read_write> acc: array<vec2<f32>>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= chunk.count {
        return;
    }
    let base = i * gn.stride + OFF_FEAT;
    var s = 0.0;
    for (var f = 0u; f < gn.feature_dim; f++) {
        let g = grads[base + f];
        s += g * g;
    }
    var a = acc[i];
    a.x += (sqrt(s) - a.x) / f32(gn.t);
    let slot = slot_of[i];
    if slot != INVALID && slot < gn.slot_cap {
        a.y += 1.0;
    }
    acc[i] = a;
}
