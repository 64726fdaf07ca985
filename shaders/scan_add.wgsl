// scan_add.wgsl — exclusive prefix sum of u32, step 2: add each block's scanned offset.
//
// Bindings: 0 uniform ScanParams {n, pad ×3}, 1 data (read/write), 2 sums (read, scanned).
// Threads: one per element (1D index over a 2D grid of 256-wide groups); element i belongs to
// block i / 1024.

struct ScanParams {
    n: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> params: ScanParams;
@group(0) @binding(1) var<storage, read_write> data: array<u32>;
@group(0) @binding(2) var<storage, read> sums: array<u32>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if i < params.n {
        data[i] += sums[i / 1024u];
    }
}
