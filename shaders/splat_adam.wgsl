// splat_adam.wgsl — one Adam step over a chunk of parameter rows.
//
// Bindings: 0 uniform Adam {lr per column (up to 96 in 24 vec4), beta1, beta2, eps,
//   bias corrections, stride}, 1 uniform Chunk, 2 params, 3 grads (read), 4 m, 5 v (read/write).
// Threads: one per parameter value of the chunk (count × stride), 1D over a 2D grid.
// Update: m = b1 m + (1-b1) g; v = b2 v + (1-b2) g²; p -= lr · (m / bc1) / (sqrt(v / bc2) + eps).

struct Adam {
    lr: array<vec4<f32>, 24>,
    beta1: f32,
    beta2: f32,
    eps: f32,
    bc1: f32,
    bc2: f32,
    stride: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> adam: Adam;
@group(0) @binding(1) var<uniform> chunk: Chunk;
@group(0) @binding(2) var<storage, read_write> params: array<f32>;
@group(0) @binding(3) var<storage, read> grads: array<f32>;
@group(0) @binding(4) var<storage, read_write> m: array<f32>;
@group(0) @binding(5) var<storage, read_write> v: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= chunk.count * adam.stride {
        return;
    }
    let col = i % adam.stride;
    let lr = adam.lr[col / 4u][col % 4u];
    let g = grads[i];
    let mi = adam.beta1 * m[i] + (1.0 - adam.beta1) * g;
    let vi = adam.beta2 * v[i] + (1.0 - adam.beta2) * g * g;
    m[i] = mi;
    v[i] = vi;
    params[i] -= lr * (mi / adam.bc1) / (sqrt(vi / adam.bc2) + adam.eps);
}
