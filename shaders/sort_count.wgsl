// sort_count.wgsl — radix sort pass, step 1: per-block histogram of one 4-bit digit.
//
// Bindings: 0 uniform SortParams {n, shift, num_blocks, pad}, 1 keys (read),
//           2 hist (write, 16 × num_blocks, digit-major: hist[d * num_blocks + block]).
// Threads: one workgroup (256) per block of 1024 keys; thread t counts keys 4t..4t+3 of the
// block. Digit-major layout makes one exclusive scan of `hist` give every (digit, block) its
// global output offset.

struct SortParams {
    n: u32,
    shift: u32,
    num_blocks: u32,
    pad: u32,
}

@group(0) @binding(0) var<uniform> sp: SortParams;
@group(0) @binding(1) var<storage, read> keys: array<u32>;
@group(0) @binding(2) var<storage, read_write> hist: array<u32>;

var<workgroup> counts: array<atomic<u32>, 16>;

@compute @workgroup_size(256)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let block = wid.x + wid.y * nwg.x;
    if lid < 16u {
        atomicStore(&counts[lid], 0u);
    }
    workgroupBarrier();
    if block < sp.num_blocks {
        let base = block * 1024u + lid * 4u;
        for (var j = 0u; j < 4u; j++) {
            let idx = base + j;
            if idx < sp.n {
                atomicAdd(&counts[(keys[idx] >> sp.shift) & 15u], 1u);
            }
        }
    }
    workgroupBarrier();
    if lid < 16u && block < sp.num_blocks {
        hist[lid * sp.num_blocks + block] = atomicLoad(&counts[lid]);
    }
}
