//! A reconstruction, which structure from motion leaves in an arbitrary similarity frame, put onto GPS:
//! the similarity dst = s R src + t that maps camera centres onto their GPS positions (UTM metres),
//! found by least squares (Umeyama 1991; the rotation by Horn's unit quaternion, which gives Umeyama's
//! proper rotation) inside a robust loop, so that a few bad fixes do not bend it: least median of
//! squares over seeded random triples, then re-fits on the inliers until the inlier set settles. The
//! least-squares fit itself is `terramesh_mesh::similarity`'s, shared with the generator.

use rand::{Rng, SeedableRng};
use terramesh_mesh::glam::DVec3;
pub use terramesh_mesh::similarity::{Similarity, umeyama};

use crate::{IngestError, Result};

/// Settings of the robust alignment.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct RobustOptions {
    /// Random triples tried by least median of squares.
    pub trials: usize,
    /// Seed of the triple choice.
    pub seed: u64,
    /// Residuals below this always count as inliers, metres (consumer GPS is good to a few metres).
    pub min_threshold_m: f64,
    /// Inliers lie within this many robust standard deviations (1.4826 x median residual).
    pub sigmas: f64,
}

impl Default for RobustOptions {
    fn default() -> Self {
        Self { trials: 200, seed: 0, min_threshold_m: 1.0, sigmas: 3.0 }
    }
}

/// A robust alignment and how well it fits.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Alignment {
    /// The similarity from the reconstruction to the GPS frame.
    pub similarity: Similarity,
    /// Which pairs it was fitted on (false: a fix it rejected).
    pub inliers: Vec<bool>,
    /// RMS residual over the inliers, metres.
    pub rms_m: f64,
    /// Largest residual over the inliers, metres.
    pub max_m: f64,
}

/// The similarity from `src` (camera centres) to `dst` (their GPS positions), robust to a minority of
/// bad fixes. Needs at least three pairs with non-collinear centres.
pub fn align_robust(src: &[DVec3], dst: &[DVec3], options: &RobustOptions) -> Result<Alignment> {
    if src.len() != dst.len() {
        return Err(IngestError::Alignment { reason: format!("{} camera centres but {} GPS positions", src.len(), dst.len()) });
    }
    if src.len() < 3 {
        return Err(IngestError::Alignment { reason: format!("{} images with GPS, at least 3 are needed", src.len()) });
    }
    let residuals = |s: &Similarity| -> Vec<f64> { src.iter().zip(dst).map(|(a, b)| (s.apply(*a) - *b).length()).collect() };
    let median = |mut r: Vec<f64>| -> f64 {
        let mid = r.len() / 2;
        *r.select_nth_unstable_by(mid, f64::total_cmp).1
    };
    let mut best = umeyama(src, dst).map(|s| (median(residuals(&s)), s));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(options.seed);
    let n = src.len();
    if n > 3 {
        for _ in 0..options.trials {
            let i = rng.random_range(0..n);
            let j = rng.random_range(0..n);
            let k = rng.random_range(0..n);
            if i == j || j == k || i == k {
                continue;
            }
            let Some(s) = umeyama(&[src[i], src[j], src[k]], &[dst[i], dst[j], dst[k]]) else { continue };
            let m = median(residuals(&s));
            if best.as_ref().is_none_or(|(bm, _)| m < *bm) {
                best = Some((m, s));
            }
        }
    }
    let Some((_, mut sim)) = best else {
        return Err(IngestError::Alignment { reason: "the camera centres are coincident or on one line".to_string() });
    };
    let mut inliers = vec![true; n];
    for _ in 0..20 {
        let r = residuals(&sim);
        let sigma = 1.4826 * median(r.iter().copied().zip(&inliers).filter(|(_, k)| **k).map(|(v, _)| v).collect());
        let threshold = (options.sigmas * sigma).max(options.min_threshold_m);
        let next: Vec<bool> = r.iter().map(|&v| v <= threshold).collect();
        let (s_in, d_in): (Vec<DVec3>, Vec<DVec3>) = src.iter().zip(dst).zip(&next).filter(|(_, k)| **k).map(|((a, b), _)| (*a, *b)).unzip();
        let Some(refit) = umeyama(&s_in, &d_in) else { break };
        let settled = next == inliers;
        sim = refit;
        inliers = next;
        if settled {
            break;
        }
    }
    let r = residuals(&sim);
    let kept: Vec<f64> = r.iter().zip(&inliers).filter(|(_, k)| **k).map(|(v, _)| *v).collect();
    let rms_m = (kept.iter().map(|v| v * v).sum::<f64>() / kept.len().max(1) as f64).sqrt();
    let max_m = kept.iter().copied().fold(0.0, f64::max);
    Ok(Alignment { similarity: sim, inliers, rms_m, max_m })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, Normal};
    use terramesh_mesh::glam::{DMat3, DQuat};

    fn truth() -> Similarity {
        Similarity {
            scale: 37.5,
            rotation: DMat3::from_quat(DQuat::from_euler(terramesh_mesh::glam::EulerRot::ZYX, 1.1, -0.3, 2.4)),
            translation: DVec3::new(691_234.5, 5_334_567.25, 512.0),
        }
    }

    #[test]
    fn exact_pairs_give_the_similarity_back() {
        let s = truth();
        let src: Vec<DVec3> = (0..12).map(|i| DVec3::new(i as f64 * 0.3, (i as f64 * 0.7).sin(), 0.05 * (i % 3) as f64)).collect();
        let dst: Vec<DVec3> = src.iter().map(|p| s.apply(*p)).collect();
        let got = umeyama(&src, &dst).unwrap();
        assert!((got.scale - s.scale).abs() < 1e-9);
        assert!(got.rotation.abs_diff_eq(s.rotation, 1e-10));
        assert!(got.translation.abs_diff_eq(s.translation, 1e-6));
        assert!(umeyama(&src[..2], &dst[..2]).is_none());
        let line: Vec<DVec3> = (0..5).map(|i| DVec3::X * i as f64).collect();
        assert!(umeyama(&line, &line).is_none());
    }

    #[test]
    fn a_few_bad_fixes_do_not_bend_the_alignment() {
        let s = truth();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let noise = Normal::new(0.0, 0.8).unwrap();
        // A lawnmower flight of 40 images, GPS noise 0.8 m, four fixes off by 30-80 m.
        let src: Vec<DVec3> = (0..40).map(|i| DVec3::new((i % 10) as f64 * 0.4, (i / 10) as f64 * 0.6, 0.01 * (i % 4) as f64)).collect();
        let mut dst: Vec<DVec3> = src.iter().map(|p| s.apply(*p) + DVec3::new(noise.sample(&mut rng), noise.sample(&mut rng), noise.sample(&mut rng))).collect();
        for (k, &i) in [3usize, 17, 22, 38].iter().enumerate() {
            dst[i] += DVec3::new(30.0 + 15.0 * k as f64, -20.0, 10.0);
        }
        let a = align_robust(&src, &dst, &RobustOptions::default()).unwrap();
        let rejected: Vec<usize> = a.inliers.iter().enumerate().filter(|(_, k)| !**k).map(|(i, _)| i).collect();
        assert_eq!(rejected, [3, 17, 22, 38]);
        assert!(a.rms_m < 1.6 && a.rms_m > 0.8, "{}", a.rms_m);
        // The centres land within a metre of where the true similarity puts them.
        for p in &src {
            assert!((a.similarity.apply(*p) - s.apply(*p)).length() < 1.0);
        }
        // Plain least squares is bent by the same fixes.
        let ls = umeyama(&src, &dst).unwrap();
        assert!(src.iter().map(|p| (ls.apply(*p) - s.apply(*p)).length()).fold(0.0, f64::max) > 3.0);
        assert!(align_robust(&src[..2], &dst[..2], &RobustOptions::default()).unwrap_err().to_string().contains("at least 3"));
    }
}
