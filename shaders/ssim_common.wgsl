// ssim_common.wgsl — shared by the four SSIM loss kernels (prefixed by the host, no entry
// point): the filter geometry, the loss parameters and their uniform binding, and the window.
//
// The 11×11 window is separable, so every filter runs as two kernels: a row kernel, one thread
// per run of SEG pixels of one image row (it loads the SEG + 2R pixels it needs once and keeps
// them in a private array), then a column kernel, one thread per run of SEG pixels of one
// column. Each pixel is loaded (SEG + 2R) / SEG times per pass instead of once per tap, and no
// kernel stages a tile in workgroup memory: on CPU adapters (lavapipe) workgroup-memory traffic
// and barriers cost as much as the arithmetic, and on GPUs the private arrays stay in
// registers. Zero padding: pixels outside the image read as 0 ("same" size, as 3DGS).

const R: u32 = 5u; // window radius
const SEG: u32 = 16u; // pixels per thread along its row or column
const SPAN: u32 = 26u; // SEG + 2R, the pixels a thread loads

// dims: width, height, -, flags; scales: see each kernel.
struct LossParams {
    dims: vec4<u32>,
    scales: vec4<f32>,
}

@group(0) @binding(0) var<uniform> lp: LossParams;

// The normalised 11-tap Gaussian window (σ = 1.5).
fn window() -> array<f32, 11> {
    var w: array<f32, 11>;
    var sum = 0.0;
    for (var k = 0u; k < 11u; k++) {
        let d = f32(k) - 5.0;
        w[k] = exp(-d * d / 4.5);
        sum += w[k];
    }
    for (var k = 0u; k < 11u; k++) {
        w[k] = w[k] / sum;
    }
    return w;
}

// Whether pixel coordinate `g` of an axis of length `n` lies inside the image.
fn inside_axis(g: i32, n: u32) -> bool {
    return g >= 0 && u32(g) < n;
}
