//! The per-Gaussian parameter row shared by the GPU buffers, the Adam state and the CPU
//! reference: `stride(F) = 59 + F` f32 values per Gaussian.
//!
//! | offset | length | meaning |
//! | --- | --- | --- |
//! | 0  | 3  | position (world) |
//! | 3  | 3  | log scale |
//! | 6  | 4  | rotation quaternion (w, x, y, z), not necessarily normalised |
//! | 10 | 1  | opacity logit |
//! | 11 | 48 | SH coefficients, coefficient-major: `11 + 3 * k + channel`, k = 0..16 |
//! | 59 | F  | feature channels (rendered like colour, not clamped) |
//!
//! Invariant: SH coefficients above the cloud's degree are stored as zeros, so a row always
//! holds degree 3 and the active degree is a render setting.

use crate::scene::GaussianCloud;

pub const POS: usize = 0;
pub const LOG_SCALE: usize = 3;
pub const ROT: usize = 6;
pub const OPACITY: usize = 10;
pub const SH: usize = 11;
pub const FEAT: usize = 59;
/// Highest SH degree a row can hold.
pub const MAX_SH_DEGREE: u32 = 3;
/// Most feature channels a row can hold.
pub const MAX_FEATURES: usize = 16;

/// Values per Gaussian for `feature_dim` feature channels.
pub const fn stride(feature_dim: usize) -> usize {
    FEAT + feature_dim
}

/// Which optimiser group a column belongs to (for per-group learning rates).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Group {
    Position,
    Scale,
    Rotation,
    Opacity,
    ShDc,
    ShRest,
    Feature,
}

/// The group of column `col`.
pub fn group_of(col: usize) -> Group {
    match col {
        0..3 => Group::Position,
        3..6 => Group::Scale,
        6..10 => Group::Rotation,
        10 => Group::Opacity,
        11..14 => Group::ShDc,
        14..59 => Group::ShRest,
        _ => Group::Feature,
    }
}

/// Flatten a host cloud into rows (f32, stride `stride(cloud.feature_dim)`).
pub fn rows_from_cloud(cloud: &GaussianCloud) -> Vec<f32> {
    let f = cloud.feature_dim;
    let p = stride(f);
    let n = cloud.len();
    let rest_per_ch = crate::splat::sh::coeff_count(cloud.sh_degree) - 1;
    let mut rows = vec![0f32; n * p];
    for i in 0..n {
        let r = &mut rows[i * p..(i + 1) * p];
        r[POS..POS + 3].copy_from_slice(&cloud.positions[i]);
        r[LOG_SCALE..LOG_SCALE + 3].copy_from_slice(&cloud.log_scales[i]);
        r[ROT..ROT + 4].copy_from_slice(&cloud.rotations[i]);
        r[OPACITY] = cloud.opacity_logits[i];
        for ch in 0..3 {
            r[SH + ch] = cloud.sh_dc[i][ch];
            for k in 0..rest_per_ch {
                // File order is channel-major: all R rest coefficients, then G, then B.
                r[SH + 3 * (k + 1) + ch] =
                    cloud.sh_rest[i * 3 * rest_per_ch + ch * rest_per_ch + k];
            }
        }
        if f > 0 {
            r[FEAT..FEAT + f].copy_from_slice(&cloud.features[i * f..(i + 1) * f]);
        }
    }
    rows
}

/// Build a host cloud from rows, keeping SH up to `sh_degree` and `feature_dim` features.
/// Normals are zero; `cluster_ids` is left empty.
pub fn cloud_from_rows(rows: &[f32], feature_dim: usize, sh_degree: u32) -> GaussianCloud {
    let p = stride(feature_dim);
    let n = rows.len() / p;
    let rest_per_ch = crate::splat::sh::coeff_count(sh_degree) - 1;
    let mut c = GaussianCloud {
        sh_degree,
        feature_dim,
        ..Default::default()
    };
    for i in 0..n {
        let r = &rows[i * p..(i + 1) * p];
        c.positions.push([r[0], r[1], r[2]]);
        c.normals.push([0.0; 3]);
        c.log_scales.push([r[3], r[4], r[5]]);
        c.rotations.push([r[6], r[7], r[8], r[9]]);
        c.opacity_logits.push(r[OPACITY]);
        c.sh_dc.push([r[SH], r[SH + 1], r[SH + 2]]);
        for ch in 0..3 {
            for k in 0..rest_per_ch {
                c.sh_rest.push(r[SH + 3 * (k + 1) + ch]);
            }
        }
        c.features.extend_from_slice(&r[FEAT..FEAT + feature_dim]);
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_cloud_round_trip_is_identity() {
        let rest = 15;
        let cloud = GaussianCloud {
            positions: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
            normals: vec![[0.0; 3]; 2],
            sh_dc: vec![[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]],
            sh_rest: (0..2 * 3 * rest).map(|v| v as f32 * 0.01).collect(),
            sh_degree: 3,
            opacity_logits: vec![0.5, -0.5],
            log_scales: vec![[-1.0, -2.0, -3.0], [-4.0, -5.0, -6.0]],
            rotations: vec![[1.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.5]],
            feature_dim: 2,
            features: vec![7.0, 8.0, 9.0, 10.0],
            cluster_ids: vec![],
        };
        let rows = rows_from_cloud(&cloud);
        assert_eq!(rows.len(), 2 * stride(2));
        // Green's first rest coefficient of Gaussian 0 sits at file index 15.
        assert_eq!(rows[SH + 3 + 1], cloud.sh_rest[15]);
        assert_eq!(cloud_from_rows(&rows, 2, 3), cloud);
    }

    #[test]
    fn group_of_covers_every_column() {
        assert_eq!(group_of(0), Group::Position);
        assert_eq!(group_of(5), Group::Scale);
        assert_eq!(group_of(9), Group::Rotation);
        assert_eq!(group_of(10), Group::Opacity);
        assert_eq!(group_of(13), Group::ShDc);
        assert_eq!(group_of(58), Group::ShRest);
        assert_eq!(group_of(59), Group::Feature);
    }
}
