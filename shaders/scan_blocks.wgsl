// scan_blocks.wgsl — exclusive prefix sum of u32, step 1: scan each block of 1024 in place.
//
// Bindings: 0 uniform ScanParams {n, pad ×3}, 1 data (read/write, n values),
//           2 sums (write: the total of each block).
// Threads: one workgroup (256) per block; thread t owns elements 4t..4t+3. The host scans
// `sums` the same way (recursively) and scan_add.wgsl adds block offsets back.

struct ScanParams {
    n: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> params: ScanParams;
@group(0) @binding(1) var<storage, read_write> data: array<u32>;
@group(0) @binding(2) var<storage, read_write> sums: array<u32>;

var<workgroup> part: array<u32, 256>;

@compute @workgroup_size(256)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let block = wid.x + wid.y * nwg.x;
    let base = block * 1024u + lid * 4u;
    var x: array<u32, 4>;
    var total = 0u;
    for (var j = 0u; j < 4u; j++) {
        if base + j < params.n {
            x[j] = data[base + j];
        }
        total += x[j];
    }
    part[lid] = total;
    workgroupBarrier();
    for (var off = 1u; off < 256u; off = off << 1u) {
        var left = 0u;
        if lid >= off {
            left = part[lid - off];
        }
        workgroupBarrier();
        part[lid] += left;
        workgroupBarrier();
    }
    var run = part[lid] - total;
    for (var j = 0u; j < 4u; j++) {
        if base + j < params.n {
            data[base + j] = run;
        }
        run += x[j];
    }
    if lid == 255u && block * 1024u < params.n {
        sums[block] = part[255];
    }
}
