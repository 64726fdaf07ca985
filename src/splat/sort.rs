//! GPU exclusive prefix sum and stable LSD radix sort of (u32 key, u32 value) pairs.
//!
//! Prefix sum: blocks of 1024 are scanned in workgroup memory, block totals are scanned
//! recursively, then added back (`scan_blocks.wgsl`, `scan_add.wgsl`). Radix sort: 4 bits per
//! pass; each pass counts digits per block, scans the digit-major histogram, and scatters
//! stably (`sort_count.wgsl`, `sort_scatter.wgsl`). Sorting only the low `bits` bits is
//! supported (tile ids need few). Both keep their scratch buffers and per-pass uniforms, so
//! one instance serves one call site per command submission; buffers only ever grow.
//!
//! Invariant: after [`RadixSort::encode`] the sorted pairs are in the buffers it returns, and
//! equal keys keep their input order.

use super::GpuContext;
use super::device::{GpuBuffer, grid};
use super::shaders;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    shift: u32,
    num_blocks: u32,
    pad: u32,
}
const _: () = assert!(std::mem::size_of::<Params>() == 16);

/// Elements per sort/scan block.
pub const BLOCK: u32 = 1024;

/// The sort/scan pipelines, compiled once per context.
pub struct SortKernels {
    count: wgpu::ComputePipeline,
    scatter: wgpu::ComputePipeline,
    scan_blocks: wgpu::ComputePipeline,
    scan_add: wgpu::ComputePipeline,
}

impl SortKernels {
    pub fn new(ctx: &GpuContext) -> SortKernels {
        SortKernels {
            count: shaders::pipeline(ctx, "sort_count", 3, 256),
            scatter: shaders::pipeline(ctx, "sort_scatter", 3, 256),
            scan_blocks: shaders::pipeline(ctx, "scan_blocks", 3, 256),
            scan_add: shaders::pipeline(ctx, "scan_add", 3, 256),
        }
    }
}

/// An exclusive prefix sum over a u32 buffer, in place.
#[derive(Default)]
pub struct PrefixSum {
    /// Per level: (uniform, block sums buffer, capacity in elements).
    levels: Vec<(GpuBuffer, GpuBuffer, u64)>,
}

impl PrefixSum {
    /// Record an in-place exclusive scan of the first `n` values of `data`.
    pub fn encode(
        &mut self,
        ctx: &GpuContext,
        k: &SortKernels,
        enc: &mut wgpu::CommandEncoder,
        data: &wgpu::Buffer,
        n: u32,
    ) {
        self.encode_level(ctx, k, enc, data, n, 0);
    }

    fn encode_level(
        &mut self,
        ctx: &GpuContext,
        k: &SortKernels,
        enc: &mut wgpu::CommandEncoder,
        data: &wgpu::Buffer,
        n: u32,
        level: usize,
    ) {
        if n == 0 {
            return;
        }
        let blocks = n.div_ceil(BLOCK);
        if self.levels.len() <= level {
            self.levels.push((
                ctx.uniform("scan params", 16),
                ctx.storage("scan sums", blocks as u64 * 4),
                blocks as u64,
            ));
        }
        if self.levels[level].2 < blocks as u64 {
            self.levels[level].1 = ctx.storage("scan sums", blocks as u64 * 4);
            self.levels[level].2 = blocks as u64;
        }
        let p = Params {
            n,
            shift: 0,
            num_blocks: blocks,
            pad: 0,
        };
        ctx.queue
            .write_buffer(&self.levels[level].0, 0, bytemuck::bytes_of(&p));
        let bg = shaders::bind(
            ctx,
            &k.scan_blocks,
            &[&self.levels[level].0, data, &self.levels[level].1],
        );
        shaders::dispatch(enc, &k.scan_blocks, &bg, grid(blocks as u64, 1));
        if blocks > 1 {
            // Scan the block sums (the next level's data), then add them back.
            let sums = self.levels[level].1.buffer.clone();
            self.encode_level(ctx, k, enc, &sums, blocks, level + 1);
            let bg = shaders::bind(ctx, &k.scan_add, &[&self.levels[level].0, data, &sums]);
            shaders::dispatch(enc, &k.scan_add, &bg, grid(n as u64, 256));
        }
    }
}

/// A stable radix sort of key/value pairs.
#[derive(Default)]
pub struct RadixSort {
    tmp_keys: Option<GpuBuffer>,
    tmp_vals: Option<GpuBuffer>,
    hist: Option<GpuBuffer>,
    capacity: u64,
    hist_capacity: u64,
    pass_uniforms: Vec<GpuBuffer>,
    scan: PrefixSum,
}

/// Which buffers hold the sorted result.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SortedIn {
    /// The buffers passed in.
    Input,
    /// The sorter's scratch buffers ([`RadixSort::scratch`]).
    Scratch,
}

impl RadixSort {
    /// The scratch key and value buffers (valid after an `encode` that returned `Scratch`).
    pub fn scratch(&self) -> (&wgpu::Buffer, &wgpu::Buffer) {
        (
            &self
                .tmp_keys
                .as_ref()
                .expect("sort scratch allocated")
                .buffer,
            &self
                .tmp_vals
                .as_ref()
                .expect("sort scratch allocated")
                .buffer,
        )
    }

    /// Record a sort of the first `n` pairs of `keys`/`vals` on key bits `0..bits`.
    #[allow(clippy::too_many_arguments)] // context, kernels, encoder, two buffers, two sizes
    pub fn encode(
        &mut self,
        ctx: &GpuContext,
        k: &SortKernels,
        enc: &mut wgpu::CommandEncoder,
        keys: &wgpu::Buffer,
        vals: &wgpu::Buffer,
        n: u32,
        bits: u32,
    ) -> SortedIn {
        let passes = bits.min(32).div_ceil(4);
        if n <= 1 || passes == 0 {
            return SortedIn::Input;
        }
        if self.capacity < n as u64 {
            let cap = (n as u64).max(1024);
            self.tmp_keys = Some(ctx.storage("sort keys", cap * 4));
            self.tmp_vals = Some(ctx.storage("sort vals", cap * 4));
            self.capacity = cap;
        }
        let blocks = n.div_ceil(BLOCK);
        let hist_len = 16 * blocks as u64;
        if self.hist_capacity < hist_len {
            self.hist = Some(ctx.storage("sort hist", hist_len * 4));
            self.hist_capacity = hist_len;
        }
        while self.pass_uniforms.len() < passes as usize {
            self.pass_uniforms.push(ctx.uniform("sort params", 16));
        }
        let tk = self.tmp_keys.as_ref().unwrap().buffer.clone();
        let tv = self.tmp_vals.as_ref().unwrap().buffer.clone();
        let hist = self.hist.as_ref().unwrap().buffer.clone();
        let mut src = (keys.clone(), vals.clone());
        let mut dst = (tk, tv);
        for pass in 0..passes {
            let p = Params {
                n,
                shift: 4 * pass,
                num_blocks: blocks,
                pad: 0,
            };
            let u = &self.pass_uniforms[pass as usize];
            ctx.queue.write_buffer(u, 0, bytemuck::bytes_of(&p));
            let bg = shaders::bind(ctx, &k.count, &[u, &src.0, &hist]);
            shaders::dispatch(enc, &k.count, &bg, grid(blocks as u64, 1));
            self.scan.encode(ctx, k, enc, &hist, 16 * blocks);
            let bg = shaders::bind(ctx, &k.scatter, &[u, &src.0, &src.1, &dst.0, &dst.1, &hist]);
            shaders::dispatch(enc, &k.scatter, &bg, grid(blocks as u64, 1));
            std::mem::swap(&mut src, &mut dst);
        }
        if passes.is_multiple_of(2) {
            SortedIn::Input
        } else {
            SortedIn::Scratch
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn ctx() -> Option<GpuContext> {
        crate::splat::device::test_context()
    }

    #[test]
    fn prefix_sum_matches_cpu_on_edge_sizes() {
        let Some(ctx) = ctx() else { return };
        let k = SortKernels::new(&ctx);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut scan = PrefixSum::default();
        for &n in &[0u32, 1, 5, 1000, 1024, 1025, 3000, 1024 * 1024 + 17] {
            let data: Vec<u32> = (0..n).map(|_| rng.random_range(0..20)).collect();
            let buf = ctx.storage_init("scan test", &data);
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            scan.encode(&ctx, &k, &mut enc, &buf, n);
            ctx.queue.submit([enc.finish()]);
            let got: Vec<u32> = ctx.read(&buf, 0, n as usize).unwrap();
            let mut acc = 0u32;
            let want: Vec<u32> = data
                .iter()
                .map(|&v| {
                    let o = acc;
                    acc += v;
                    o
                })
                .collect();
            assert_eq!(got, want, "n = {n}");
        }
    }

    #[test]
    fn radix_sort_matches_cpu_stable_sort_on_edge_sizes() {
        let Some(ctx) = ctx() else { return };
        let k = SortKernels::new(&ctx);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let mut sorter = RadixSort::default();
        for &(n, bits) in &[
            (0u32, 32u32),
            (1, 32),
            (2, 32),
            (777, 32),
            (1024, 12),
            (5000, 32),
            (70_001, 13),
            (300_000, 32),
        ] {
            let mask = if bits >= 32 {
                u32::MAX
            } else {
                (1u32 << bits) - 1
            };
            // Few distinct keys in the 13-bit case, to exercise stability.
            let keys: Vec<u32> = (0..n)
                .map(|_| {
                    if bits == 13 {
                        rng.random_range(0..50)
                    } else {
                        rng.random::<u32>() & mask
                    }
                })
                .collect();
            let vals: Vec<u32> = (0..n).collect();
            let kb = ctx.storage_init("k", &keys);
            let vb = ctx.storage_init("v", &vals);
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            let where_ = sorter.encode(&ctx, &k, &mut enc, &kb, &vb, n, bits);
            ctx.queue.submit([enc.finish()]);
            let (ko, vo) = match where_ {
                SortedIn::Input => (&kb.buffer, &vb.buffer),
                SortedIn::Scratch => sorter.scratch(),
            };
            let gk: Vec<u32> = ctx.read(ko, 0, n as usize).unwrap();
            let gv: Vec<u32> = ctx.read(vo, 0, n as usize).unwrap();
            let mut want: Vec<(u32, u32)> =
                keys.iter().copied().zip(vals.iter().copied()).collect();
            want.sort_by_key(|p| p.0); // stable
            let got: Vec<(u32, u32)> = gk.into_iter().zip(gv).collect();
            assert_eq!(got, want, "n = {n}, bits = {bits}");
        }
    }
}
