//! Real spherical harmonics up to degree 3 (16 basis functions) and their derivatives with
//! respect to the (unit) view direction, in the sign convention of the 3DGS reference code.
//!
//! Invariant: `basis(d)[k]` for `k < (deg+1)^2` is all a degree-`deg` colour needs; the colour
//! is `sum_k basis_k * coeff_k + 0.5` (the 0.5 offset makes a zero DC coefficient mid-grey).

/// The degree-0 basis constant: colour = `SH_C0 * dc + 0.5`.
pub const SH_C0: f64 = 0.282_094_791_773_878_14;
const C1: f64 = 0.488_602_511_902_919_9;
const C2: [f64; 5] = [
    1.092_548_430_592_079_2,
    -1.092_548_430_592_079_2,
    0.315_391_565_252_520_05,
    -1.092_548_430_592_079_2,
    0.546_274_215_296_039_6,
];
const C3: [f64; 7] = [
    -0.590_043_589_926_643_5,
    2.890_611_442_640_554,
    -0.457_045_799_464_465_8,
    0.373_176_332_590_115_4,
    -0.457_045_799_464_465_8,
    1.445_305_721_320_277,
    -0.590_043_589_926_643_5,
];

/// Number of SH coefficients per colour channel for a degree.
pub fn coeff_count(degree: u32) -> usize {
    ((degree + 1) * (degree + 1)) as usize
}

/// The 16 basis values at direction `d = (x, y, z)` (assumed unit length).
pub fn basis(d: [f64; 3]) -> [f64; 16] {
    let [x, y, z] = d;
    let (xx, yy, zz) = (x * x, y * y, z * z);
    [
        SH_C0,
        -C1 * y,
        C1 * z,
        -C1 * x,
        C2[0] * x * y,
        C2[1] * y * z,
        C2[2] * (2.0 * zz - xx - yy),
        C2[3] * x * z,
        C2[4] * (xx - yy),
        C3[0] * y * (3.0 * xx - yy),
        C3[1] * x * y * z,
        C3[2] * y * (4.0 * zz - xx - yy),
        C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
        C3[4] * x * (4.0 * zz - xx - yy),
        C3[5] * z * (xx - yy),
        C3[6] * x * (xx - 3.0 * yy),
    ]
}

/// Partial derivatives of each basis function with respect to x, y, z (treating them as
/// independent; the caller projects onto the sphere's tangent plane).
pub fn basis_grad(d: [f64; 3]) -> [[f64; 3]; 16] {
    let [x, y, z] = d;
    let (xx, yy, zz) = (x * x, y * y, z * z);
    let s = |c: f64, g: [f64; 3]| [c * g[0], c * g[1], c * g[2]];
    [
        [0.0; 3],
        [0.0, -C1, 0.0],
        [0.0, 0.0, C1],
        [-C1, 0.0, 0.0],
        s(C2[0], [y, x, 0.0]),
        s(C2[1], [0.0, z, y]),
        s(C2[2], [-2.0 * x, -2.0 * y, 4.0 * z]),
        s(C2[3], [z, 0.0, x]),
        s(C2[4], [2.0 * x, -2.0 * y, 0.0]),
        s(C3[0], [6.0 * x * y, 3.0 * xx - 3.0 * yy, 0.0]),
        s(C3[1], [y * z, x * z, x * y]),
        s(C3[2], [-2.0 * x * y, 4.0 * zz - xx - 3.0 * yy, 8.0 * y * z]),
        s(
            C3[3],
            [-6.0 * x * z, -6.0 * y * z, 6.0 * zz - 3.0 * xx - 3.0 * yy],
        ),
        s(C3[4], [4.0 * zz - 3.0 * xx - yy, -2.0 * x * y, 8.0 * x * z]),
        s(C3[5], [2.0 * x * z, -2.0 * y * z, xx - yy]),
        s(C3[6], [3.0 * xx - 3.0 * yy, -6.0 * x * y, 0.0]),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn basis_grad_matches_finite_differences() {
        let d = [0.3, -0.5, 0.81];
        let g = basis_grad(d);
        let h = 1e-6;
        for axis in 0..3 {
            let mut p = d;
            let mut m = d;
            p[axis] += h;
            m[axis] -= h;
            let (bp, bm) = (basis(p), basis(m));
            for k in 0..16 {
                let fd = (bp[k] - bm[k]) / (2.0 * h);
                assert!(
                    (fd - g[k][axis]).abs() < 1e-7,
                    "k={k} axis={axis}: fd {fd} vs {}",
                    g[k][axis]
                );
            }
        }
    }

    #[test]
    fn coeff_count_per_degree_is_square() {
        assert_eq!(
            (0..4).map(coeff_count).collect::<Vec<_>>(),
            vec![1, 4, 9, 16]
        );
    }
}
