// splat_emit.wgsl — write one (tile id, slot) intersection per tile each splat touches.
//
// Bindings: 0 uniform Camera (dims), 1 uniform ScanParams {n = visible splats},
//           2 sorted_slots (read, depth order), 3 offsets (read, exclusive scan of tile counts),
//           4 geo_a (read), 5 geo_b (read), 6 isect_keys (write: tile id), 7 isect_vals (write: slot).
// Threads: one per depth rank. Intersections are emitted in depth order, so a stable sort by
// tile id alone leaves every tile's list sorted front to back. The rectangle is recomputed
// from the same stored mean and radius the projection counted with, so counts agree exactly.

struct ScanParams {
    n: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<uniform> params: ScanParams;
@group(0) @binding(2) var<storage, read> sorted_slots: array<u32>;
@group(0) @binding(3) var<storage, read> offsets: array<u32>;
@group(0) @binding(4) var<storage, read> geo_a: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> geo_b: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> isect_keys: array<u32>;
@group(0) @binding(7) var<storage, read_write> isect_vals: array<u32>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_id(gid, nwg);
    if r >= params.n {
        return;
    }
    let slot = sorted_slots[r];
    let rect = tile_rect(geo_a[slot].xy, geo_b[slot].z, cam.dims.zw);
    var o = offsets[r];
    for (var ty = rect.y; ty < rect.w; ty++) {
        for (var tx = rect.x; tx < rect.z; tx++) {
            isect_keys[o] = ty * cam.dims.z + tx;
            isect_vals[o] = slot;
            o++;
        }
    }
}
