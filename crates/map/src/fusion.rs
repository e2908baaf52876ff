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
    /// Ours: the weighted median of the best [`MAX_SAMPLES`] views per cell (weights = inverse variance
    /// including the image-position term), with a whole keyframe down-weighted when it disagrees with the
    /// consensus where it overlaps two or more others. A wrong keyframe cannot drag a cell that others
    /// saw, and unlike the gated Kalman filter a wrong *first* measurement is outvoted instead of locking
    /// the cell. The rule is a function of the set of views, not of their order, so maps built from any
    /// partition of the keyframes merge into the same map ([`crate::Map::merge`]).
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
    /// A keyframe whose median |height - consensus| over the cells where two or more other keyframes' views
    /// are kept exceeds this many median measurement standard deviations has its weights multiplied by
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

/// One keyframe's view of one cell, as [`Fusion::Robust`] keeps it: the keyframe's top-surface height
/// there, its weight (inverse measurement variance, image-position term included, before the frame gate),
/// the keyframe's key (its place in delivery order, unique per map) and the colour it saw.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct View {
    /// Key of the keyframe (unique per map; ties between views are broken by it).
    pub key: u32,
    /// Height, metres.
    pub height: f32,
    /// Weight, 1 / m^2 (> 0).
    pub weight: f32,
    /// Colour seen, when the keyframe came with its image.
    pub rgb: Option<[u8; 3]>,
}

impl View {
    /// The total order "better view first": heavier first, then the smaller key, then the lower height
    /// (then colour), so every multiset of views has one best-[`MAX_SAMPLES`] subset whatever the order in
    /// which they arrived.
    pub fn better(&self, other: &View) -> std::cmp::Ordering {
        other
            .weight
            .total_cmp(&self.weight)
            .then(self.key.cmp(&other.key))
            .then(self.height.total_cmp(&other.height))
            .then(self.rgb.cmp(&other.rgb))
    }
}

/// The views one cell keeps for [`Fusion::Robust`]: the best [`MAX_SAMPLES`] under [`View::better`],
/// stored best first. Adding views in any order, or merging two cells' views, gives the same (and
/// byte-identical) state: the state is a function of the set of views seen.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CellViews {
    /// Number in use.
    pub n: u8,
    /// The views, best first; `views[n..]` are unused.
    pub views: [View; MAX_SAMPLES],
}

impl CellViews {
    /// The views in use, best first.
    pub fn as_slice(&self) -> &[View] {
        &self.views[..self.n as usize]
    }

    /// Adds a view; when all [`MAX_SAMPLES`] slots are used it replaces the worst one if it is better.
    /// Returns whether it was kept.
    pub fn push(&mut self, view: View) -> bool {
        let n = self.n as usize;
        let at = self.views[..n].partition_point(|v| v.better(&view).is_lt());
        if at >= MAX_SAMPLES {
            return false;
        }
        let end = n.min(MAX_SAMPLES - 1);
        self.views.copy_within(at..end, at + 1);
        self.views[at] = view;
        self.n = (n + 1).min(MAX_SAMPLES) as u8;
        true
    }

    /// The views of both, best [`MAX_SAMPLES`] kept (associative and commutative).
    pub fn merge(&mut self, other: &CellViews) {
        for v in other.as_slice() {
            self.push(*v);
        }
    }

    /// The robust estimate with the weights multiplied by `factor(key)` (the frame gate's; `|_| 1.0` for
    /// none): the weighted median of the heights (the smallest height at which the cumulative weight, in
    /// height order, reaches half the total) and its variance, `1 / sum of the weights of the inliers`
    /// (views within `gate_sigmas` of their own standard deviation of the median), and the inliers' best
    /// colour (the heaviest unfactored view with one). Views are taken in (height, key) order, so sums
    /// do not depend on arrival order. `None` when empty.
    pub fn estimate(&self, gate_sigmas: f64, factor: impl Fn(u32) -> f64) -> Option<Estimate> {
        let n = self.n as usize;
        if n == 0 {
            return None;
        }
        let mut order = [(0.0f32, 0u32, 0.0f64); MAX_SAMPLES];
        for (o, v) in order.iter_mut().zip(self.as_slice()) {
            *o = (v.height, v.key, f64::from(v.weight) * factor(v.key));
        }
        let order = &mut order[..n];
        order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let total: f64 = order.iter().map(|o| o.2).sum();
        let mut acc = 0.0;
        let mut median = f64::from(order[n - 1].0);
        for o in order.iter() {
            acc += o.2;
            if acc >= 0.5 * total {
                median = f64::from(o.0);
                break;
            }
        }
        let inlier = |h: f32, w: f64| {
            let e = f64::from(h) - median;
            e * e * w <= gate_sigmas * gate_sigmas
        };
        let inlier_weight: f64 = order.iter().filter(|o| inlier(o.0, o.2)).map(|o| o.2).sum();
        // Views are stored best first, so the first inlier with a colour is the heaviest one.
        let rgb = self.as_slice().iter().find(|v| v.rgb.is_some() && inlier(v.height, f64::from(v.weight) * factor(v.key))).and_then(|v| v.rgb);
        Some(Estimate { height: median, variance: 1.0 / inlier_weight, rgb })
    }
}

/// What [`CellViews::estimate`] gives a cell.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    /// Height, metres.
    pub height: f64,
    /// Its variance, m^2.
    pub variance: f64,
    /// The colour of the heaviest inlier view that had one.
    pub rgb: Option<[u8; 3]>,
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
        let mut s = CellViews::default();
        s.push(view(0, 130.0, 1.0));
        for k in 1..5 {
            s.push(view(k, 100.0, 1.0));
        }
        // Weights 1 each, total 5: cumulative 1, 2, 3 >= 2.5 at the third sorted height, 100.
        // Inliers: the four at 100 (e = 0); the 130 one has e^2 w = 900 > 9. Variance 1 / 4.
        assert_eq!(s.estimate(3.0, |_| 1.0), Some(Estimate { height: 100.0, variance: 0.25, rgb: None }));
    }

    fn view(key: u32, height: f32, weight: f32) -> View {
        View { key, height, weight, rgb: None }
    }

    #[test]
    fn weighted_median_and_inlier_variance() {
        let mut s = CellViews::default();
        for (k, (z, w)) in [(3.0, 1.0), (1.0, 1.0), (2.0, 4.0)].into_iter().enumerate() {
            assert!(s.push(View { rgb: Some([k as u8; 3]), ..view(k as u32, z, w) }));
        }
        // Sorted: 1 (w 1), 2 (w 4), 3 (w 1); total 6, half 3: reached at 2.
        // Inliers within 3 sigma: 1 -> 1 * 1 = 1 <= 9, 2 -> 0, 3 -> 1: all, variance 1 / 6; the heaviest
        // inlier's colour (key 2's).
        let e = s.estimate(3.0, |_| 1.0).unwrap();
        assert_eq!((e.height, e.rgb), (2.0, Some([2; 3])));
        assert!((e.variance - 1.0 / 6.0).abs() < 1e-12);
        // A tight gate drops the two outer samples: variance 1 / 4.
        assert_eq!(s.estimate(0.5, |_| 1.0), Some(Estimate { height: 2.0, variance: 0.25, rgb: Some([2; 3]) }));
        // Key 2 down-weighted 100 times: total 2.04, cumulative 1, 1.04 >= 1.02 at the second sorted
        // height, still 2. All but key 1 (height 1) down-weighted: total 1.05, 1 >= 0.525 at the first.
        assert_eq!(s.estimate(3.0, |k| if k == 2 { 0.01 } else { 1.0 }).unwrap().height, 2.0);
        assert_eq!(s.estimate(3.0, |k| if k == 1 { 1.0 } else { 0.01 }).unwrap().height, 1.0);
        assert_eq!(CellViews::default().estimate(3.0, |_| 1.0), None);
    }

    #[test]
    fn full_cells_keep_their_best_views() {
        let mut s = CellViews::default();
        for i in 0..MAX_SAMPLES {
            assert!(s.push(view(i as u32, i as f32, 1.0 + i as f32)));
        }
        // Lighter than every kept one: dropped.
        assert!(!s.push(view(20, 50.0, 0.5)));
        // Heavier than the lightest (weight 1 at height 0): replaces it.
        assert!(s.push(view(21, 7.5, 2.5)));
        assert_eq!(s.n as usize, MAX_SAMPLES);
        assert!(s.as_slice().iter().all(|v| v.key != 0));
        assert!(s.as_slice().windows(2).all(|w| w[0].better(&w[1]).is_lt()));
        // A tie in weight goes to the smaller key.
        assert!(!s.push(view(30, 9.0, 2.0)));
        assert!(s.push(view(0, 9.0, 2.0)));
        assert!(s.as_slice().iter().all(|v| v.key != 1));
    }

    #[test]
    fn any_order_and_any_merge_give_the_same_cell() {
        // Ties in weight on purpose: the order must be total.
        let views: Vec<View> = (0..20u32).map(|k| view(k, (k * 7 % 5) as f32, 1.0 + (k % 4) as f32)).collect();
        let (mut forward, mut backward) = (CellViews::default(), CellViews::default());
        for v in &views {
            forward.push(*v);
        }
        for v in views.iter().rev() {
            backward.push(*v);
        }
        assert_eq!(forward, backward);
        let (mut a, mut b) = (CellViews::default(), CellViews::default());
        for (i, v) in views.iter().enumerate() {
            if i % 3 == 0 { a.push(*v) } else { b.push(*v) };
        }
        let mut ab = a;
        ab.merge(&b);
        b.merge(&a);
        assert_eq!(ab, forward);
        assert_eq!(b, forward);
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
