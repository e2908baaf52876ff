//! Sparse depth the paper's way: measurements at feature pixels, subsampled to N = 500 / 1000 / 2000
//! with a seed, paired with the ground-truth depth at the same pixels, and the statistics of their
//! difference.

use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use terramesh_mesh::glam::DVec2;

use terramesh_data::image_io::{DepthImage, SparseDepthImage, SparsePoint, depth_to_u16};
use crate::{SynthError, Result};

/// A depth measured at a continuous image position (a triangulated feature, or a sampled pixel).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Measurement {
    /// Image position (pixel centres at +0.5).
    pub uv: DVec2,
    /// Measured depth (camera z), metres.
    pub depth_m: f64,
    /// Mean reprojection error of its 3-D point, pixels (0 when not from SfM); breaks ties when two
    /// measurements fall in one pixel.
    pub reprojection_error_px: f64,
}

/// One sparse-depth size: the noisy measurements and the ground truth at the same pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct SparsePair {
    /// Requested N.
    pub n: usize,
    /// Measured depth at the chosen pixels (as stored: quantised to the depth scale).
    pub noisy: SparseDepthImage,
    /// Ground-truth depth at the same pixels (as stored in `Depths/`).
    pub gt: SparseDepthImage,
}

/// Why measurements were dropped before subsampling.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Dropped {
    /// Outside the image.
    pub outside: usize,
    /// On a pixel without ground-truth depth.
    pub no_ground_truth: usize,
    /// Measured depth not positive or beyond what 16 bits hold at the scale.
    pub unstorable: usize,
    /// A second measurement in an already used pixel.
    pub same_pixel: usize,
}

/// Chooses up to `n` pixels for every `n` in `counts` from `measurements`, nested (the 500 are among
/// the 1000, which are among the 2000), in a seeded random order. `gt_depth` must be the ground truth
/// as stored (see [`DepthImage::quantized`]), so that `gt` equals `Depths/` exactly at its pixels.
pub fn select(
    measurements: &[Measurement],
    gt_depth: &DepthImage,
    scale: f64,
    counts: &[usize],
    seed: u64,
) -> Result<(Vec<SparsePair>, Dropped)> {
    terramesh_data::image_io::check_scale(scale)?;
    let (w, h) = (gt_depth.width, gt_depth.height);
    let mut dropped = Dropped::default();
    let mut kept: Vec<(u32, u32, f64, f64, usize)> = Vec::with_capacity(measurements.len());
    for (k, m) in measurements.iter().enumerate() {
        let (col, row) = (m.uv.x.floor(), m.uv.y.floor());
        if !(col >= 0.0 && row >= 0.0 && col < w as f64 && row < h as f64) {
            dropped.outside += 1;
            continue;
        }
        let (row, col) = (row as u32, col as u32);
        if gt_depth.get(row, col) <= 0.0 {
            dropped.no_ground_truth += 1;
            continue;
        }
        match depth_to_u16(m.depth_m, scale) {
            Some(v) if v > 0 => kept.push((row, col, v as f64 / scale, m.reprojection_error_px, k)),
            _ => dropped.unstorable += 1,
        }
    }
    kept.sort_by(|a, b| (a.0, a.1).cmp(&(b.0, b.1)).then(a.3.total_cmp(&b.3)).then(a.4.cmp(&b.4)));
    let before = kept.len();
    kept.dedup_by(|b, a| (a.0, a.1) == (b.0, b.1));
    dropped.same_pixel = before - kept.len();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    kept.shuffle(&mut rng);
    let mut pairs = Vec::with_capacity(counts.len());
    for &n in counts {
        if n == 0 {
            return Err(SynthError::bad_parameter("sparse count", n, "must be > 0"));
        }
        let chosen = &kept[..n.min(kept.len())];
        let noisy = chosen.iter().map(|&(row, col, d, _, _)| SparsePoint { row, col, depth_m: d }).collect();
        let gt = chosen.iter().map(|&(row, col, _, _, _)| SparsePoint { row, col, depth_m: gt_depth.get(row, col) }).collect();
        pairs.push(SparsePair { n, noisy: SparseDepthImage::from_points(w, h, noisy)?, gt: SparseDepthImage::from_points(w, h, gt)? });
    }
    Ok((pairs, dropped))
}

/// Ground-truth depth at `max_n` distinct random pixels (seeded): the pixel pattern used when
/// structure from motion is skipped.
pub fn random_pixels(gt_depth: &DepthImage, max_n: usize, seed: u64) -> Vec<Measurement> {
    let mut valid: Vec<usize> = (0..gt_depth.depth_m.len()).filter(|&i| gt_depth.depth_m[i] > 0.0).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    valid.shuffle(&mut rng);
    valid.truncate(max_n);
    let w = gt_depth.width as usize;
    valid
        .into_iter()
        .map(|i| Measurement {
            uv: DVec2::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5),
            depth_m: gt_depth.depth_m[i],
            reprojection_error_px: 0.0,
        })
        .collect()
}

/// Error statistics of noisy against ground-truth sparse depth.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NoiseStats {
    /// Number of measurements.
    pub points: usize,
    /// Median |noisy - gt|, metres.
    pub median_abs_error_m: f64,
    /// Mean |noisy - gt|, metres.
    pub mean_abs_error_m: f64,
    /// Root mean square error, metres.
    pub rmse_m: f64,
    /// 90th percentile of |noisy - gt|, metres.
    pub p90_abs_error_m: f64,
    /// Largest |noisy - gt|, metres.
    pub max_abs_error_m: f64,
    /// Median |noisy - gt| / gt.
    pub median_rel_error: f64,
    /// Fraction of measurements with |noisy - gt| / gt > [`OUTLIER_REL_ERROR`].
    pub outlier_fraction: f64,
    /// Mean ground-truth depth, metres.
    pub mean_gt_depth_m: f64,
}

/// The relative error above which a measurement counts as an outlier (5 %).
pub const OUTLIER_REL_ERROR: f64 = 0.05;

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    // Linear interpolation between closest ranks.
    let x = q * (sorted.len() - 1) as f64;
    let (i, t) = (x.floor() as usize, x - x.floor());
    if i + 1 < sorted.len() { sorted[i] * (1.0 - t) + sorted[i + 1] * t } else { sorted[i] }
}

impl NoiseStats {
    /// Statistics of (noisy, gt) depth pairs in metres; all zero for no pairs.
    pub fn from_pairs(pairs: impl IntoIterator<Item = (f64, f64)>) -> Self {
        let (mut abs, mut rel, mut sum_gt) = (Vec::new(), Vec::new(), 0.0);
        for (noisy, gt) in pairs {
            let e = (noisy - gt).abs();
            abs.push(e);
            rel.push(e / gt);
            sum_gt += gt;
        }
        let n = abs.len();
        if n == 0 {
            return Self::default();
        }
        let mean = abs.iter().sum::<f64>() / n as f64;
        let rmse = (abs.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
        let outliers = rel.iter().filter(|&&r| r > OUTLIER_REL_ERROR).count();
        abs.sort_by(f64::total_cmp);
        rel.sort_by(f64::total_cmp);
        Self {
            points: n,
            median_abs_error_m: percentile(&abs, 0.5),
            mean_abs_error_m: mean,
            rmse_m: rmse,
            p90_abs_error_m: percentile(&abs, 0.9),
            max_abs_error_m: abs[n - 1],
            median_rel_error: percentile(&rel, 0.5),
            outlier_fraction: outliers as f64 / n as f64,
            mean_gt_depth_m: sum_gt / n as f64,
        }
    }

    /// Statistics of a noisy sparse depth against the ground truth at the same pixels. Fails when the
    /// two do not hold the same pixels.
    pub fn from_sparse(noisy: &SparseDepthImage, gt: &SparseDepthImage) -> Result<Self> {
        Ok(Self::from_pairs(pair_up(noisy, gt)?))
    }
}

/// The (noisy, gt) depth pairs of two sparse depths over the same pixels.
pub fn pair_up(noisy: &SparseDepthImage, gt: &SparseDepthImage) -> Result<Vec<(f64, f64)>> {
    let same = noisy.points.len() == gt.points.len()
        && noisy.points.iter().zip(&gt.points).all(|(a, b)| (a.row, a.col) == (b.row, b.col));
    if !same {
        return Err(SynthError::bad_parameter(
            "sparse depth pair",
            format!("{} vs {} points", noisy.points.len(), gt.points.len()),
            "noisy and noiseless sparse depth must hold the same pixels",
        ));
    }
    Ok(noisy.points.iter().zip(&gt.points).map(|(a, b)| (a.depth_m, b.depth_m)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gt() -> DepthImage {
        let depth_m = (0..100).map(|i| if i == 55 { 0.0 } else { 400.0 + i as f64 / 64.0 }).collect();
        DepthImage::new(10, 10, depth_m).unwrap()
    }

    #[test]
    fn selection_is_nested_seeded_and_paired_with_ground_truth() {
        let gt = gt();
        let mut ms = Vec::new();
        for i in 0..100 {
            let uv = DVec2::new((i % 10) as f64 + 0.3, (i / 10) as f64 + 0.9);
            ms.push(Measurement { uv, depth_m: 401.0 + 0.01 * i as f64, reprojection_error_px: 0.5 });
        }
        // A worse duplicate in pixel (0, 0), one outside, one unstorable.
        ms.push(Measurement { uv: DVec2::new(0.6, 0.6), depth_m: 999.0, reprojection_error_px: 3.0 });
        ms.push(Measurement { uv: DVec2::new(-0.1, 3.0), depth_m: 400.0, reprojection_error_px: 0.1 });
        ms.push(Measurement { uv: DVec2::new(3.5, 3.5), depth_m: -2.0, reprojection_error_px: 0.1 });
        let (pairs, dropped) = select(&ms, &gt, 64.0, &[10, 40, 500], 9).unwrap();
        assert_eq!(dropped, Dropped { outside: 1, no_ground_truth: 1, unstorable: 1, same_pixel: 1 });
        assert_eq!(pairs.iter().map(|p| p.noisy.len()).collect::<Vec<_>>(), vec![10, 40, 99]);
        for p in &pairs {
            for (a, b) in p.noisy.points.iter().zip(&p.gt.points) {
                assert_eq!((a.row, a.col), (b.row, b.col));
                assert_eq!(b.depth_m, gt.get(b.row, b.col));
                assert!(a.depth_m < 999.0, "the duplicate with the larger error must lose");
            }
        }
        let px = |s: &SparseDepthImage| s.points.iter().map(|p| (p.row, p.col)).collect::<std::collections::BTreeSet<_>>();
        assert!(px(&pairs[0].noisy).is_subset(&px(&pairs[1].noisy)));
        assert!(px(&pairs[1].noisy).is_subset(&px(&pairs[2].noisy)));
        let again = select(&ms, &gt, 64.0, &[10, 40, 500], 9).unwrap().0;
        assert_eq!(again, pairs);
        let other = select(&ms, &gt, 64.0, &[10], 10).unwrap().0;
        assert_ne!(px(&other[0].noisy), px(&pairs[0].noisy));
    }

    #[test]
    fn statistics_of_known_errors() {
        // Errors 0, 1, 2, 3, 40 m at 100 m depth.
        let s = NoiseStats::from_pairs([(100.0, 100.0), (101.0, 100.0), (98.0, 100.0), (103.0, 100.0), (60.0, 100.0)]);
        assert_eq!(s.points, 5);
        assert_eq!(s.median_abs_error_m, 2.0);
        assert!((s.mean_abs_error_m - 9.2).abs() < 1e-12);
        assert!((s.rmse_m - ((1.0 + 4.0 + 9.0 + 1600.0) / 5.0f64).sqrt()).abs() < 1e-12);
        assert_eq!(s.max_abs_error_m, 40.0);
        assert!((s.median_rel_error - 0.02).abs() < 1e-12);
        assert!((s.outlier_fraction - 0.2).abs() < 1e-12);
        assert!((s.p90_abs_error_m - (3.0 + 0.6 * 37.0)).abs() < 1e-9);
        assert_eq!(NoiseStats::from_pairs([]), NoiseStats::default());
    }

    #[test]
    fn random_pixels_have_ground_truth() {
        let gt = gt();
        let ms = random_pixels(&gt, 30, 1);
        assert_eq!(ms.len(), 30);
        for m in &ms {
            let (r, c) = (m.uv.y as u32, m.uv.x as u32);
            assert_eq!(m.depth_m, gt.get(r, c));
            assert!(m.depth_m > 0.0);
        }
        assert_eq!(random_pixels(&gt, 1000, 1).len(), 99);
    }
}
