// splat_tile_ranges.wgsl — [start, end) of each tile's run in the tile-sorted intersections.
//
// Bindings: 0 uniform ScanParams {n = intersections}, 1 isect_keys (read, sorted by tile),
//           2 ranges (write, 2 per tile; zeroed by the host beforehand so empty tiles read [0, 0)).
// Threads: one per intersection; only the first and last of a run write.

struct ScanParams {
    n: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> params: ScanParams;
@group(0) @binding(1) var<storage, read> isect_keys: array<u32>;
@group(0) @binding(2) var<storage, read_write> ranges: array<u32>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    let n = params.n;
    if i >= n {
        return;
    }
    let t = isect_keys[i];
    if i == 0u || isect_keys[i - 1u] != t {
        ranges[2u * t] = i;
    }
    if i == n - 1u || isect_keys[i + 1u] != t {
        ranges[2u * t + 1u] = i + 1u;
    }
}
