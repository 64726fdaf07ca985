// sort_scatter.wgsl — radix sort pass, step 3: stable scatter of keys and values by digit.
//
// Bindings: 0 uniform SortParams {n, shift, num_blocks, pad}, 1 keys_in, 2 vals_in (read),
//           3 keys_out, 4 vals_out (write), 5 offsets (read: exclusive scan of sort_count's hist).
// Threads: one workgroup (256) per block of 1024 elements; thread t owns elements 4t..4t+3.
// Stability: the rank of an element among equal digits in its block is (elements of that digit
// owned by lower threads, from a workgroup scan) + (earlier elements of the same thread), so
// the output keeps the input order within each digit. Per-thread counts of the 16 digits are
// packed two per u32 (16-bit fields; a block holds at most 1024 elements).

struct SortParams {
    n: u32,
    shift: u32,
    num_blocks: u32,
    pad: u32,
}

@group(0) @binding(0) var<uniform> sp: SortParams;
@group(0) @binding(1) var<storage, read> keys_in: array<u32>;
@group(0) @binding(2) var<storage, read> vals_in: array<u32>;
@group(0) @binding(3) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(4) var<storage, read_write> vals_out: array<u32>;
@group(0) @binding(5) var<storage, read> offsets: array<u32>;

var<workgroup> scan: array<array<u32, 8>, 256>;

@compute @workgroup_size(256)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let block = wid.x + wid.y * nwg.x;
    let base = block * 1024u + lid * 4u;
    var k: array<u32, 4>;
    var v: array<u32, 4>;
    var mine: array<u32, 8>;
    for (var j = 0u; j < 4u; j++) {
        let idx = base + j;
        if block < sp.num_blocks && idx < sp.n {
            k[j] = keys_in[idx];
            v[j] = vals_in[idx];
            let d = (k[j] >> sp.shift) & 15u;
            mine[d >> 1u] += 1u << ((d & 1u) * 16u);
        }
    }
    scan[lid] = mine;
    workgroupBarrier();
    // Hillis–Steele inclusive scan of the packed counts over the 256 threads.
    for (var off = 1u; off < 256u; off = off << 1u) {
        var left: array<u32, 8>;
        if lid >= off {
            left = scan[lid - off];
        }
        workgroupBarrier();
        if lid >= off {
            for (var w = 0u; w < 8u; w++) {
                scan[lid][w] += left[w];
            }
        }
        workgroupBarrier();
    }
    if block >= sp.num_blocks {
        return;
    }
    var seen: array<u32, 16>;
    for (var j = 0u; j < 4u; j++) {
        let idx = base + j;
        if idx < sp.n {
            let d = (k[j] >> sp.shift) & 15u;
            let word = d >> 1u;
            let sh = (d & 1u) * 16u;
            let exclusive = ((scan[lid][word] - mine[word]) >> sh) & 0xffffu;
            let dest = offsets[d * sp.num_blocks + block] + exclusive + seen[d];
            seen[d] += 1u;
            keys_out[dest] = k[j];
            vals_out[dest] = v[j];
        }
    }
}
