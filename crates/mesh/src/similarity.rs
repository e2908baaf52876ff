//! Least-squares similarity alignment of point sets (Umeyama 1991): what brings a structure-from-motion
//! reconstruction, which comes out in an arbitrary similarity frame, onto reference poses (the
//! generator's) or onto GPS (a real flight's).
//!
//! The rotation is found with Horn's unit-quaternion method (the eigenvector of the largest eigenvalue
//! of a symmetric 4 x 4 matrix built from the cross-covariance), which gives the same proper rotation
//! as Umeyama's SVD solution with the reflection correction; the scale is Umeyama's.

use glam::{DMat3, DQuat, DVec3};

/// p_dst = scale * rotation * p_src + translation.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Similarity {
    /// Uniform scale (> 0).
    pub scale: f64,
    /// Proper rotation.
    pub rotation: DMat3,
    /// Translation.
    pub translation: DVec3,
}

impl Similarity {
    /// Maps a point of the source frame into the destination frame.
    pub fn apply(&self, p: DVec3) -> DVec3 {
        self.scale * (self.rotation * p) + self.translation
    }
}

/// The similarity minimising sum |dst_i - (s R src_i + t)|², or `None` when it is not unique: fewer
/// than three pairs, mismatched lengths, all source points (nearly) coincident or collinear.
pub fn umeyama(src: &[DVec3], dst: &[DVec3]) -> Option<Similarity> {
    fit(src, dst, true)
}

/// The rigid transform (scale 1) minimising sum |dst_i - (R src_i + t)|² (Kabsch / Horn), with the
/// same uniqueness conditions as [`umeyama`].
pub fn rigid(src: &[DVec3], dst: &[DVec3]) -> Option<Similarity> {
    fit(src, dst, false)
}

fn fit(src: &[DVec3], dst: &[DVec3], with_scale: bool) -> Option<Similarity> {
    if src.len() != dst.len() || src.len() < 3 {
        return None;
    }
    let n = src.len() as f64;
    let mu_s = src.iter().copied().sum::<DVec3>() / n;
    let mu_d = dst.iter().copied().sum::<DVec3>() / n;
    let mut m = [[0.0f64; 3]; 3];
    let mut var_s = 0.0;
    for (a, b) in src.iter().zip(dst) {
        let (a, b) = (*a - mu_s, *b - mu_d);
        var_s += a.length_squared();
        for (i, ai) in a.to_array().into_iter().enumerate() {
            for (j, bj) in b.to_array().into_iter().enumerate() {
                m[i][j] += ai * bj;
            }
        }
    }
    let spread = src.iter().map(|p| (*p - mu_s).length()).fold(0.0, f64::max);
    // (`is_finite` also rejects NaN.)
    if !var_s.is_finite() || var_s <= 0.0 || spread <= 1e-12 * (1.0 + mu_s.length()) {
        return None;
    }
    let [[sxx, sxy, sxz], [syx, syy, syz], [szx, szy, szz]] = m;
    let k = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let (values, vectors) = jacobi_eigen4(k);
    let mut order = [0usize, 1, 2, 3];
    order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
    let (l1, l2) = (values[order[0]], values[order[1]]);
    // Collinear sources leave the rotation about their line free: a double top eigenvalue.
    let scale_k = values.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    if l1 - l2 <= 1e-9 * scale_k || (l1 - l2).is_nan() {
        return None;
    }
    let q = vectors[order[0]];
    let rotation = DMat3::from_quat(DQuat::from_xyzw(q[1], q[2], q[3], q[0]).normalize());
    let scale = if with_scale {
        let cross: f64 = src.iter().zip(dst).map(|(a, b)| (*b - mu_d).dot(rotation * (*a - mu_s))).sum();
        cross / var_s
    } else {
        1.0
    };
    if scale.is_nan() || scale <= 0.0 {
        return None;
    }
    Some(Similarity { scale, rotation, translation: mu_d - scale * (rotation * mu_s) })
}

/// Eigen-decomposition of a symmetric 4 x 4 matrix by cyclic Jacobi rotations: eigenvalues and the
/// matching unit eigenvectors (`vectors[k]` belongs to `values[k]`).
fn jacobi_eigen4(mut a: [[f64; 4]; 4]) -> ([f64; 4], [[f64; 4]; 4]) {
    let mut v = [[0.0f64; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _ in 0..64 {
        let off: f64 = (0..4).flat_map(|i| (i + 1..4).map(move |j| (i, j))).map(|(i, j)| a[i][j] * a[i][j]).sum();
        let diag: f64 = (0..4).map(|i| a[i][i] * a[i][i]).sum();
        if off <= 1e-30 * diag.max(1e-300) {
            break;
        }
        for p in 0..4 {
            for q in p + 1..4 {
                if a[p][q] == 0.0 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let sign = if theta >= 0.0 { 1.0 } else { -1.0 };
                let t = sign / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for row in a.iter_mut() {
                    let (akp, akq) = (row[p], row[q]);
                    row[p] = c * akp - s * akq;
                    row[q] = s * akp + c * akq;
                }
                let (row_p, row_q) = (a[p], a[q]);
                for k in 0..4 {
                    a[p][k] = c * row_p[k] - s * row_q[k];
                    a[q][k] = s * row_p[k] + c * row_q[k];
                }
                for row in v.iter_mut() {
                    let (vp, vq) = (row[p], row[q]);
                    row[p] = c * vp - s * vq;
                    row[q] = s * vp + c * vq;
                }
            }
        }
    }
    let values = [a[0][0], a[1][1], a[2][2], a[3][3]];
    let vectors = std::array::from_fn(|k| [v[0][k], v[1][k], v[2][k], v[3][k]]);
    (values, vectors)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;
    use rand_chacha::ChaCha8Rng;
    use rand_chacha::rand_core::SeedableRng;

    fn random_similarity(rng: &mut ChaCha8Rng) -> Similarity {
        let axis = DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        Similarity {
            scale: rng.random_range(0.01..50.0),
            rotation: DMat3::from_axis_angle(axis.normalize(), rng.random_range(-3.1..3.1)),
            translation: DVec3::new(rng.random_range(-500.0..500.0), rng.random_range(-500.0..500.0), rng.random_range(-50.0..50.0)),
        }
    }

    #[test]
    fn recovers_exact_similarities_including_coplanar_sets() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for trial in 0..200 {
            let truth = random_similarity(&mut rng);
            // Every other trial uses five coplanar camera centres in a plus shape, as SfM gives.
            let src: Vec<DVec3> = if trial % 2 == 0 {
                vec![DVec3::ZERO, DVec3::X * 25.0, -DVec3::X * 25.0, DVec3::Y * 20.0, -DVec3::Y * 20.0]
            } else {
                (0..7).map(|_| DVec3::new(rng.random_range(-9.0..9.0), rng.random_range(-9.0..9.0), rng.random_range(-9.0..9.0))).collect()
            };
            let dst: Vec<DVec3> = src.iter().map(|&p| truth.apply(p)).collect();
            let est = umeyama(&src, &dst).unwrap();
            assert!((est.scale / truth.scale - 1.0).abs() < 1e-9, "trial {trial}: {} vs {}", est.scale, truth.scale);
            let rot_err = (est.rotation - truth.rotation).to_cols_array().iter().fold(0.0f64, |a, v| a.max(v.abs()));
            assert!(rot_err < 1e-9, "trial {trial}: rotation error {rot_err}");
            for (p, q) in src.iter().zip(&dst) {
                assert!(est.apply(*p).distance(*q) < 1e-7 * (1.0 + q.length()));
            }
            assert!((est.rotation.determinant() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn noisy_pairs_give_the_least_squares_fit() {
        // With noise, the estimate must beat the truth on the objective it minimises.
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let truth = random_similarity(&mut rng);
        let src: Vec<DVec3> = (0..30).map(|_| DVec3::new(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-1.0..1.0))).collect();
        let dst: Vec<DVec3> = src
            .iter()
            .map(|&p| truth.apply(p) + DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * truth.scale * 0.1)
            .collect();
        let cost = |s: &Similarity| src.iter().zip(&dst).map(|(p, q)| s.apply(*p).distance_squared(*q)).sum::<f64>();
        let est = umeyama(&src, &dst).unwrap();
        assert!(cost(&est) <= cost(&truth));
        for k in 0..20 {
            let eps = 1e-4 * (k as f64 + 1.0);
            let perturbed = Similarity { scale: est.scale * (1.0 + eps), ..est };
            assert!(cost(&perturbed) >= cost(&est));
            let turn = DMat3::from_axis_angle(DVec3::new(0.3, -0.5, 0.8).normalize(), eps);
            let perturbed = Similarity { rotation: turn * est.rotation, translation: est.translation, ..est };
            let recentred = {
                let mu_s = src.iter().copied().sum::<DVec3>() / src.len() as f64;
                Similarity { translation: est.apply(mu_s) - perturbed.scale * (perturbed.rotation * mu_s), ..perturbed }
            };
            assert!(cost(&recentred) >= cost(&est));
        }
    }

    #[test]
    fn rigid_fit_keeps_unit_scale() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let truth = Similarity { scale: 1.0, ..random_similarity(&mut rng) };
        let src: Vec<DVec3> = (0..9).map(|_| DVec3::new(rng.random_range(-9.0..9.0), rng.random_range(-9.0..9.0), rng.random_range(-9.0..9.0))).collect();
        let dst: Vec<DVec3> = src.iter().map(|&p| truth.apply(p)).collect();
        let est = rigid(&src, &dst).unwrap();
        assert_eq!(est.scale, 1.0);
        for (p, q) in src.iter().zip(&dst) {
            assert!(est.apply(*p).distance(*q) < 1e-9);
        }
        // Scaled data: the rigid fit cannot match it, the similarity can.
        let scaled: Vec<DVec3> = dst.iter().map(|q| *q * 2.0).collect();
        assert!(rigid(&src, &scaled).unwrap().scale == 1.0);
        assert!((umeyama(&src, &scaled).unwrap().scale - 2.0).abs() < 1e-9);
    }

    #[test]
    fn degenerate_sets_are_refused() {
        let line: Vec<DVec3> = (0..5).map(|i| DVec3::X * i as f64).collect();
        assert!(umeyama(&line, &line).is_none());
        assert!(umeyama(&[DVec3::ONE; 4], &[DVec3::ZERO; 4]).is_none());
        assert!(umeyama(&line[..2], &line[..2]).is_none());
        assert!(umeyama(&line, &line[..4]).is_none());
    }
}
