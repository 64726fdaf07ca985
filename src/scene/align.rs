//! Similarity alignment between two reconstructions of the same scene.
//!
//! [`umeyama`] finds the scale `s`, rotation `R` and translation `t` minimising
//! `Σ |s·R·aᵢ + t − bᵢ|²` (Umeyama 1991). The rotation comes from the largest eigenvector of
//! Horn's 4×4 symmetric matrix of the cross-covariance (solved by Jacobi rotations in f64),
//! which yields the same optimum as Umeyama's SVD with its reflection fix and is always a proper
//! rotation; the scale is Umeyama's `tr(RᵀΣ) / σ²ₐ`.
//!
//! [`align_views`] pairs two datasets' views by image name and aligns their camera centres, and
//! [`Similarity::apply_pose`] carries a camera pose across, so orientations can be compared.

use glam::{DMat3, DQuat, DVec3};

use super::types::{Dataset, Pose};

/// Why an alignment could not be computed.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AlignError {
    #[error("point lists differ in length: {src} source vs {dst} target points")]
    LengthMismatch { src: usize, dst: usize },
    #[error("need at least 3 point pairs, got {0}")]
    TooFewPoints(usize),
    #[error("source points are degenerate (all coincide or are not finite)")]
    Degenerate,
}

/// `x ↦ scale · rotation · x + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    pub scale: f64,
    pub rotation: DQuat,
    pub translation: DVec3,
}

impl Similarity {
    pub fn apply(&self, p: DVec3) -> DVec3 {
        self.scale * (self.rotation * p) + self.translation
    }

    pub fn inverse(&self) -> Similarity {
        let rotation = self.rotation.inverse();
        Similarity {
            scale: 1.0 / self.scale,
            rotation,
            translation: -(rotation * self.translation) / self.scale,
        }
    }

    /// A world-to-camera pose of the source world expressed in the target world (the camera's
    /// frame is scaled with the world, so intrinsics stay valid).
    pub fn apply_pose(&self, pose: &Pose) -> Pose {
        let rotation = (pose.rotation * self.rotation.inverse()).normalize();
        let translation = self.scale * pose.translation - rotation * self.translation;
        Pose {
            rotation,
            translation,
        }
    }
}

/// A fitted similarity and how well it fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    pub similarity: Similarity,
    /// Root-mean-square of `|s·R·aᵢ + t − bᵢ|`, in target units.
    pub rms_residual: f64,
    pub max_residual: f64,
    /// RMS distance of the target points to their centroid (to make residuals relative).
    pub target_rms_spread: f64,
}

/// Eigen-decomposition of a symmetric 4×4 matrix by cyclic Jacobi rotations.
/// Returns (eigenvalues, eigenvectors as columns).
fn jacobi4(mut a: [[f64; 4]; 4]) -> ([f64; 4], [[f64; 4]; 4]) {
    let mut v = [[0.0; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..100 {
        let off: f64 = (0..4)
            .flat_map(|i| (0..4).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i][j] * a[i][j])
            .sum();
        let diag: f64 = (0..4).map(|i| a[i][i] * a[i][i]).sum();
        if off <= 1e-30 * diag.max(1e-300) {
            break;
        }
        for p in 0..4 {
            for q in p + 1..4 {
                if a[p][q].abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                // f64::signum(0.0) is 1, so theta = 0 gives t = 1 (a 45° rotation), as it must.
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for row in a.iter_mut() {
                    let (akp, akq) = (row[p], row[q]);
                    row[p] = c * akp - s * akq;
                    row[q] = s * akp + c * akq;
                }
                let (rp, rq) = (a[p], a[q]);
                a[p] = std::array::from_fn(|k| c * rp[k] - s * rq[k]);
                a[q] = std::array::from_fn(|k| s * rp[k] + c * rq[k]);
                for row in v.iter_mut() {
                    let (vp, vq) = (row[p], row[q]);
                    row[p] = c * vp - s * vq;
                    row[q] = s * vp + c * vq;
                }
            }
        }
    }
    ([a[0][0], a[1][1], a[2][2], a[3][3]], v)
}

/// Least-squares similarity mapping `src[i]` onto `dst[i]`.
pub fn umeyama(src: &[DVec3], dst: &[DVec3]) -> Result<Alignment, AlignError> {
    if src.len() != dst.len() {
        return Err(AlignError::LengthMismatch {
            src: src.len(),
            dst: dst.len(),
        });
    }
    let n = src.len();
    if n < 3 {
        return Err(AlignError::TooFewPoints(n));
    }
    let mean = |p: &[DVec3]| p.iter().copied().sum::<DVec3>() / n as f64;
    let (ma, mb) = (mean(src), mean(dst));
    let mut var_a = 0.0;
    let mut m = DMat3::ZERO; // Σ a' b'ᵀ, m.col(j)[i] = Σ a'_i b'_j
    for (a, b) in src.iter().zip(dst) {
        let (a, b) = (*a - ma, *b - mb);
        var_a += a.length_squared();
        m += DMat3::from_cols(a * b.x, a * b.y, a * b.z);
    }
    if !var_a.is_finite() || var_a <= 1e-300 || !mb.is_finite() {
        return Err(AlignError::Degenerate);
    }
    let s = |i: usize, j: usize| m.col(j)[i];
    let (sxx, sxy, sxz, syx, syy, syz, szx, szy, szz) = (
        s(0, 0),
        s(0, 1),
        s(0, 2),
        s(1, 0),
        s(1, 1),
        s(1, 2),
        s(2, 0),
        s(2, 1),
        s(2, 2),
    );
    let nmat = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let (vals, vecs) = jacobi4(nmat);
    let best = (0..4)
        .max_by(|&i, &j| vals[i].total_cmp(&vals[j]))
        .unwrap_or(0);
    let q =
        DQuat::from_xyzw(vecs[1][best], vecs[2][best], vecs[3][best], vecs[0][best]).normalize();
    let dot: f64 = src
        .iter()
        .zip(dst)
        .map(|(a, b)| (*b - mb).dot(q * (*a - ma)))
        .sum();
    let scale = dot / var_a;
    let translation = mb - scale * (q * ma);
    let similarity = Similarity {
        scale,
        rotation: q,
        translation,
    };
    let res: Vec<f64> = src
        .iter()
        .zip(dst)
        .map(|(a, b)| (similarity.apply(*a) - *b).length())
        .collect();
    let rms_residual = (res.iter().map(|r| r * r).sum::<f64>() / n as f64).sqrt();
    let max_residual = res.iter().copied().fold(0.0, f64::max);
    let target_rms_spread =
        (dst.iter().map(|b| (*b - mb).length_squared()).sum::<f64>() / n as f64).sqrt();
    Ok(Alignment {
        similarity,
        rms_residual,
        max_residual,
        target_rms_spread,
    })
}

/// Pair the views of `from` and `to` by image name and align `from`'s camera centres onto
/// `to`'s. Returns the alignment and the matched (from, to) view indices.
pub fn align_views(
    from: &Dataset,
    to: &Dataset,
) -> Result<(Alignment, Vec<(usize, usize)>), AlignError> {
    let index: std::collections::HashMap<&str, usize> = to
        .views
        .iter()
        .enumerate()
        .map(|(i, v)| (v.name.as_str(), i))
        .collect();
    let pairs: Vec<(usize, usize)> = from
        .views
        .iter()
        .enumerate()
        .filter_map(|(i, v)| index.get(v.name.as_str()).map(|&j| (i, j)))
        .collect();
    let a: Vec<DVec3> = pairs
        .iter()
        .map(|&(i, _)| from.views[i].pose.center())
        .collect();
    let b: Vec<DVec3> = pairs
        .iter()
        .map(|&(_, j)| to.views[j].pose.center())
        .collect();
    Ok((umeyama(&a, &b)?, pairs))
}

/// Angle in radians between two rotations.
pub fn rotation_angle(a: DQuat, b: DQuat) -> f64 {
    // atan2 of the relative rotation's vector and scalar parts stays accurate near 0, where
    // acos of the dot product loses half the digits.
    let q = a.normalize().inverse() * b.normalize();
    2.0 * q.xyz().length().atan2(q.w.abs())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn rand_rot(r: &mut impl Rng) -> DQuat {
        DQuat::from_xyzw(
            r.random::<f64>() - 0.5,
            r.random::<f64>() - 0.5,
            r.random::<f64>() - 0.5,
            r.random::<f64>() - 0.5,
        )
        .normalize()
    }

    #[test]
    fn umeyama_recovers_random_similarities_exactly() {
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for _ in 0..50 {
            let truth = Similarity {
                scale: r.random_range(0.1..10.0),
                rotation: rand_rot(&mut r),
                translation: DVec3::new(
                    r.random_range(-5.0..5.0),
                    r.random_range(-5.0..5.0),
                    r.random_range(-5.0..5.0),
                ),
            };
            let src: Vec<DVec3> = (0..r.random_range(3..40))
                .map(|_| {
                    DVec3::new(
                        r.random_range(-3.0..3.0),
                        r.random_range(-3.0..3.0),
                        r.random_range(-3.0..3.0),
                    )
                })
                .collect();
            let dst: Vec<DVec3> = src.iter().map(|p| truth.apply(*p)).collect();
            let a = umeyama(&src, &dst).unwrap();
            assert!((a.similarity.scale - truth.scale).abs() < 1e-9 * truth.scale);
            assert!(rotation_angle(a.similarity.rotation, truth.rotation) < 1e-7);
            assert!((a.similarity.translation - truth.translation).length() < 1e-8);
            assert!(a.rms_residual < 1e-8 * truth.scale);
        }
    }

    #[test]
    fn umeyama_with_noise_has_residual_of_the_noise_size() {
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let truth = Similarity {
            scale: 2.5,
            rotation: rand_rot(&mut r),
            translation: DVec3::new(1.0, -2.0, 0.5),
        };
        let src: Vec<DVec3> = (0..500)
            .map(|_| DVec3::new(r.random(), r.random(), r.random()) * 4.0)
            .collect();
        let sigma = 0.01;
        let dst: Vec<DVec3> = src
            .iter()
            .map(|p| {
                truth.apply(*p)
                    + DVec3::new(
                        r.random::<f64>() - 0.5,
                        r.random::<f64>() - 0.5,
                        r.random::<f64>() - 0.5,
                    ) * sigma
                        * 12f64.sqrt()
            })
            .collect();
        let a = umeyama(&src, &dst).unwrap();
        // Uniform noise of std sigma per axis: 3D rms = sqrt(3)·sigma.
        assert!(
            (a.rms_residual / (3f64.sqrt() * sigma) - 1.0).abs() < 0.15,
            "{}",
            a.rms_residual
        );
        assert!((a.similarity.scale - 2.5).abs() < 0.01);
    }

    #[test]
    fn umeyama_refuses_degenerate_input() {
        let p = vec![DVec3::ONE; 5];
        assert_eq!(umeyama(&p, &p), Err(AlignError::Degenerate));
        assert_eq!(umeyama(&p[..2], &p[..2]), Err(AlignError::TooFewPoints(2)));
        assert_eq!(
            umeyama(&p[..3], &p[..4]),
            Err(AlignError::LengthMismatch { src: 3, dst: 4 })
        );
    }

    #[test]
    fn rotation_angle_is_accurate_for_small_and_large_angles() {
        let a = DQuat::from_rotation_y(0.3);
        for ang in [1e-10, 1e-4, 0.5, 3.0] {
            let b = a * DQuat::from_rotation_x(ang);
            assert!(
                (rotation_angle(a, b) - ang).abs() < 1e-12 * ang.max(1.0),
                "{ang}"
            );
            // q and -q are the same rotation.
            assert!((rotation_angle(a, -b) - ang).abs() < 1e-12 * ang.max(1.0));
        }
    }

    #[test]
    fn apply_pose_moves_centre_and_keeps_projection() {
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let sim = Similarity {
            scale: 0.7,
            rotation: rand_rot(&mut r),
            translation: DVec3::new(3.0, 1.0, -2.0),
        };
        let pose = Pose {
            rotation: rand_rot(&mut r),
            translation: DVec3::new(0.2, 0.4, 1.5),
        };
        let moved = sim.apply_pose(&pose);
        assert!((moved.center() - sim.apply(pose.center())).length() < 1e-12);
        // A world point projects to the same normalised image coordinates in both worlds.
        let x = DVec3::new(0.3, -0.2, 4.0);
        let pa = pose.rotation * x + pose.translation;
        let pb = moved.rotation * sim.apply(x) + moved.translation;
        assert!((pa.truncate() / pa.z - pb.truncate() / pb.z).length() < 1e-12);
        let back = sim.inverse();
        assert!((back.apply(sim.apply(x)) - x).length() < 1e-12);
    }
}
