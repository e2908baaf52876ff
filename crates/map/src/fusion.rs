//! The per-cell fusion rules: the reference 1-D Kalman update and our robust weighted median.
//!
//! Both see the same measurement of a cell by a keyframe: the top-surface height `z` of that keyframe's
//! mesh at the cell centre and its variance. The variance grows with the squared range from the camera
//! (`(sigma_rel * range)^2`, as a depth error proportional to depth gives); ours also grows it towards the
//! image border, where a keyframe mesh is extrapolated from fewer measurements (see
//! [`FusionParams::measurement_variance`]).

/// Which per-cell rule fuses the keyframes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Fusion {
    /// The reference: a 1-D Kalman filter per cell (as robot elevation mappers run), measurement variance
    /// from the range alone, measurements further than `gate_sigmas` standard deviations of the
    /// innovation from the current estimate rejected.
    Kalman,
    /// Ours: the weighted median of the best [`MAX_SAMPLES`] measurements per cell (weights = inverse
    /// variance including the image-position term), with a whole keyframe down-weighted when it disagrees
    /// with the map where they overlap. A wrong keyframe cannot drag a cell that others saw, and unlike
    /// the gated Kalman filter a wrong *first* measurement is outvoted instead of locking the cell.
    Robust,
}

impl std::fmt::Display for Fusion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Fusion::Kalman => "kalman",
            Fusion::Robust => "robust",
        })
    }
}

/// Measurements kept per cell by [`Fusion::Robust`].
pub const MAX_SAMPLES: usize = 8;

/// Parameters shared by both rules.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FusionParams {
    /// Standard deviation of a mesh height per metre of range (0.005 = 0.5 % of the range).
    pub sigma_rel: f64,
    /// Standard deviation added in quadrature regardless of range, metres (keeps variances positive).
    pub sigma_floor_m: f64,
    /// Outlier gate in standard deviations.
    pub gate_sigmas: f64,
    /// How much the variance grows at the image corner, for [`Fusion::Robust`]: variance is multiplied by
    /// `1 + image_weight * r^2`, r = distance from the principal point / half diagonal (0 at the centre,
    /// 1 at a corner).
    pub image_weight: f64,
    /// A keyframe whose median |height - map| over cells the map already knows (from two or more
    /// keyframes) exceeds this many median measurement standard deviations has its weights multiplied by
    /// `frame_outlier_factor` ([`Fusion::Robust`] only).
    pub frame_gate_sigmas: f64,
    /// Weight multiplier of a keyframe that fails the frame gate.
    pub frame_outlier_factor: f64,
    /// Overlapping known cells a keyframe needs before the frame gate judges it.
    pub frame_gate_min_cells: usize,
}

impl Default for FusionParams {
    fn default() -> Self {
        Self {
            sigma_rel: 0.005,
            sigma_floor_m: 0.05,
            gate_sigmas: 3.0,
            image_weight: 3.0,
            frame_gate_sigmas: 1.0,
            frame_outlier_factor: 0.01,
            frame_gate_min_cells: 50,
        }
    }
}

impl FusionParams {
    /// Variance (m^2) of a height measured at `range_m` from the camera, `radius` (0 centre .. 1 corner)
    /// from the principal point; `use_image` adds the image-position term.
    pub fn measurement_variance(&self, range_m: f64, radius: f64, use_image: bool) -> f64 {
        let base = (self.sigma_rel * range_m).powi(2) + self.sigma_floor_m.powi(2);
        if use_image { base * (1.0 + self.image_weight * radius * radius) } else { base }
    }
}

/// What a measurement did to a cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Update {
    /// It changed (or initialised) the estimate.
    Accepted,
    /// It was rejected as an outlier.
    Rejected,
}

/// The reference rule: one Kalman step of a constant height with measurement `z` of variance `r`.
/// An empty cell (`height` NaN) takes the measurement. Otherwise, with innovation `e = z - height` and
/// `s = variance + r`, the measurement is rejected when `e^2 > gate^2 s`, else `k = variance / s`,
/// `height += k e`, `variance *= 1 - k`.
pub fn kalman_update(height: &mut f32, variance: &mut f32, z: f64, r: f64, gate_sigmas: f64) -> Update {
    if height.is_nan() {
        *height = z as f32;
        *variance = r as f32;
        return Update::Accepted;
    }
    let (h, p) = (f64::from(*height), f64::from(*variance));
    let e = z - h;
    let s = p + r;
    if e * e > gate_sigmas * gate_sigmas * s {
        return Update::Rejected;
    }
    let k = p / s;
    *height = (h + k * e) as f32;
    *variance = ((1.0 - k) * p) as f32;
    Update::Accepted
}

/// The measurements one cell keeps for [`Fusion::Robust`]: height and weight (inverse variance).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Samples {
    /// Number in use.
    pub n: u8,
    /// Heights, metres.
    pub height: [f32; MAX_SAMPLES],
    /// Weights, 1 / m^2.
    pub weight: [f32; MAX_SAMPLES],
}

impl Samples {
    /// Adds a measurement. When all [`MAX_SAMPLES`] slots are used it replaces the lightest one if it is
    /// heavier (the cell keeps its best views, so memory per cell is fixed); returns whether it was kept.
    pub fn push(&mut self, z: f64, weight: f64) -> bool {
        let n = self.n as usize;
        if n < MAX_SAMPLES {
            self.height[n] = z as f32;
            self.weight[n] = weight as f32;
            self.n += 1;
            return true;
        }
        let (lightest, w) = self.weight.iter().enumerate().fold((0, f32::INFINITY), |best, (i, &w)| if w < best.1 { (i, w) } else { best });
        if (weight as f32) > w {
            self.height[lightest] = z as f32;
            self.weight[lightest] = weight as f32;
            return true;
        }
        false
    }

    /// The robust estimate: the weighted median of the heights (the smallest height at which the
    /// cumulative weight, in height order, reaches half the total) and its variance, `1 / sum of the
    /// weights of the inliers` (samples within `gate_sigmas` of their own standard deviation of the
    /// median). `None` when empty.
    pub fn estimate(&self, gate_sigmas: f64) -> Option<(f64, f64)> {
        let n = self.n as usize;
        if n == 0 {
            return None;
        }
        let mut order = [0usize; MAX_SAMPLES];
        for (i, o) in order.iter_mut().enumerate().take(n) {
            *o = i;
        }
        let order = &mut order[..n];
        order.sort_unstable_by(|&a, &b| self.height[a].total_cmp(&self.height[b]).then(a.cmp(&b)));
        let total: f64 = self.weight[..n].iter().map(|&w| f64::from(w)).sum();
        let mut acc = 0.0;
        let mut median = f64::from(self.height[order[n - 1]]);
        for &i in order.iter() {
            acc += f64::from(self.weight[i]);
            if acc >= 0.5 * total {
                median = f64::from(self.height[i]);
                break;
            }
        }
        let inlier_weight: f64 = (0..n)
            .filter(|&i| {
                let w = f64::from(self.weight[i]);
                let e = f64::from(self.height[i]) - median;
                e * e * w <= gate_sigmas * gate_sigmas
            })
            .map(|i| f64::from(self.weight[i]))
            .sum();
        Some((median, 1.0 / inlier_weight))
    }
}

/// The frame gate of [`Fusion::Robust`]: the factor by which a keyframe's weights are multiplied, given
/// its residuals `|z - map|` on cells the map knew from two or more keyframes and the median standard
/// deviation of its measurements there.
pub fn frame_factor(residuals_m: &mut [f64], median_sigma_m: f64, params: &FusionParams) -> f64 {
    if residuals_m.len() < params.frame_gate_min_cells.max(1) {
        return 1.0;
    }
    let mid = residuals_m.len() / 2;
    let (_, median, _) = residuals_m.select_nth_unstable_by(mid, f64::total_cmp);
    if *median > params.frame_gate_sigmas * median_sigma_m { params.frame_outlier_factor } else { 1.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kalman_step_and_gate() {
        let (mut h, mut p) = (f32::NAN, 0.0f32);
        assert_eq!(kalman_update(&mut h, &mut p, 10.0, 1.0, 3.0), Update::Accepted);
        assert_eq!((h, p), (10.0, 1.0));
        // s = 2, k = 0.5: halfway, variance halves.
        assert_eq!(kalman_update(&mut h, &mut p, 12.0, 1.0, 3.0), Update::Accepted);
        assert_eq!((h, p), (11.0, 0.5));
        // s = 1.5, e = 9: 81 > 9 * 1.5 = 13.5, rejected and nothing changes.
        assert_eq!(kalman_update(&mut h, &mut p, 20.0, 1.0, 3.0), Update::Rejected);
        assert_eq!((h, p), (11.0, 0.5));
        // s = 0.5 + 1.5 = 2, k = 0.25, e = 4 (16 <= 18): h = 12, p = 0.375.
        assert_eq!(kalman_update(&mut h, &mut p, 15.0, 1.5, 3.0), Update::Accepted);
        assert_eq!((h, p), (12.0, 0.375));
    }

    #[test]
    fn a_wrong_first_measurement_locks_the_kalman_cell_but_not_the_median() {
        // First keyframe wrong by 30 m with a small variance, then four good ones at 100 m.
        let (mut h, mut p) = (f32::NAN, 0.0f32);
        kalman_update(&mut h, &mut p, 130.0, 1.0, 3.0);
        for _ in 0..4 {
            assert_eq!(kalman_update(&mut h, &mut p, 100.0, 1.0, 3.0), Update::Rejected);
        }
        assert_eq!(h, 130.0);
        let mut s = Samples::default();
        s.push(130.0, 1.0);
        for _ in 0..4 {
            s.push(100.0, 1.0);
        }
        // Weights 1 each, total 5: cumulative 1, 2, 3 >= 2.5 at the third sorted height, 100.
        // Inliers: the four at 100 (e = 0); the 130 one has e^2 w = 900 > 9. Variance 1 / 4.
        assert_eq!(s.estimate(3.0), Some((100.0, 0.25)));
    }

    #[test]
    fn weighted_median_and_inlier_variance() {
        let mut s = Samples::default();
        for (z, w) in [(3.0, 1.0), (1.0, 1.0), (2.0, 4.0)] {
            assert!(s.push(z, w));
        }
        // Sorted: 1 (w 1), 2 (w 4), 3 (w 1); total 6, half 3: reached at 2.
        // Inliers within 3 sigma: 1 -> 1 * 1 = 1 <= 9, 2 -> 0, 3 -> 1: all, variance 1 / 6.
        let (m, v) = s.estimate(3.0).unwrap();
        assert_eq!(m, 2.0);
        assert!((v - 1.0 / 6.0).abs() < 1e-12);
        // A tight gate drops the two outer samples: variance 1 / 4.
        assert_eq!(s.estimate(0.5), Some((2.0, 0.25)));
        assert_eq!(Samples::default().estimate(3.0), None);
    }

    #[test]
    fn full_cells_keep_their_heaviest_samples() {
        let mut s = Samples::default();
        for i in 0..MAX_SAMPLES {
            assert!(s.push(i as f64, 1.0 + i as f64));
        }
        // Lighter than every kept one: dropped.
        assert!(!s.push(50.0, 0.5));
        // Heavier than the lightest (weight 1 at height 0): replaces it.
        assert!(s.push(7.5, 2.5));
        assert_eq!(s.height[0], 7.5);
        assert_eq!(s.n as usize, MAX_SAMPLES);
    }

    #[test]
    fn measurement_variance_grows_with_range_and_radius() {
        let p = FusionParams { sigma_rel: 0.01, sigma_floor_m: 0.0, image_weight: 3.0, ..FusionParams::default() };
        assert!((p.measurement_variance(100.0, 0.0, false) - 1.0).abs() < 1e-12);
        assert!((p.measurement_variance(200.0, 1.0, false) - 4.0).abs() < 1e-12);
        assert!((p.measurement_variance(100.0, 1.0, true) - 4.0).abs() < 1e-12);
        assert!((p.measurement_variance(100.0, 0.5, true) - 1.75).abs() < 1e-12);
    }

    #[test]
    fn frame_gate_judges_the_median_residual() {
        let p = FusionParams { frame_gate_min_cells: 3, frame_gate_sigmas: 2.0, frame_outlier_factor: 0.1, ..FusionParams::default() };
        // Too few cells: not judged.
        assert_eq!(frame_factor(&mut [100.0, 100.0], 1.0, &p), 1.0);
        // Median 1.5 <= 2 sigma: kept.
        assert_eq!(frame_factor(&mut [0.5, 1.5, 100.0], 1.0, &p), 1.0);
        // Median 5 > 2: down-weighted.
        assert_eq!(frame_factor(&mut [5.0, 0.1, 6.0], 1.0, &p), 0.1);
    }
}
