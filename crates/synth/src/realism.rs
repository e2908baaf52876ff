//! Sparse depth shaped like real structure from motion, and the statistics that compare a keyframe
//! with real capture (DESIGN.md "Real data").
//!
//! COLMAP on our renderings is far more exact than on real photographs, and it tracks too little on
//! roofs and crowns. Two named top-ups close the gap where the pipeline cannot, both seeded per
//! keyframe and both recorded in the manifest:
//! - [`Densify`] adds tracked-feature points where the image has corner-like texture, in proportion to
//!   the area of structures (more than 3 m above the local ground) and of the ground, up to the full N,
//!   as SfM on a real keyframe gives (54 % of its points on the 45 % of pixels that are structures);
//!   glass gets few.
//! - [`StructuredNoise`] gives every point (COLMAP's and the added ones) an error shaped like real
//!   ones: the outlier rate and the spread grow toward depth edges (the table of DESIGN.md), 91 % of
//!   the outliers lie behind the true surface (the point takes the depth of the ground behind a roof
//!   edge or crown, where one is near), outliers cluster (a smooth random field modulates their rate),
//!   and glass gets many.
//!
//! [`ErrorProfile`] and [`ImageStats`] measure the same tables on any keyframe, generated or real.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use terramesh_mesh::glam::DVec2;
use terramesh_mesh::{Camera, Pose};

use terramesh_data::image_io::{DepthImage, RgbImage};
use crate::noise::fbm2;
use crate::sparse::{Measurement, OUTLIER_REL_ERROR};
use crate::{Result, SynthError};

/// A depth edge: the true depth jumps by more than this between 4-neighbours (metres per pixel).
pub const EDGE_JUMP_M: f64 = 0.5;
/// A pixel is on a structure when its surface is this far above the local ground (metres).
pub const STRUCTURE_HEIGHT_M: f64 = 3.0;
/// The local ground of a pixel is the lowest surface within this radius (metres on the ground).
pub const GROUND_RADIUS_M: f64 = 15.0;
/// Upper bounds of the edge-distance bands of the real table (pixels; the last band is open).
pub const EDGE_BANDS_PX: [f64; 3] = [2.0, 5.0, 10.0];

/// The band (0-3) of an edge distance in pixels.
pub fn edge_band(distance_px: f64) -> usize {
    EDGE_BANDS_PX.iter().position(|&b| distance_px <= b).unwrap_or(EDGE_BANDS_PX.len())
}

/// Distance in pixels from every pixel to the nearest depth edge of `depth` (a pixel next to a 4-neighbour
/// whose valid depth differs by more than [`EDGE_JUMP_M`]); infinite without edges.
pub fn edge_distance(depth: &DepthImage) -> Result<Vec<f64>> {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let mut edge = vec![false; w * h];
    for r in 0..h {
        for c in 0..w {
            let d = depth.depth_m[r * w + c];
            if d <= 0.0 {
                continue;
            }
            for (rr, cc) in [(r + 1, c), (r, c + 1)] {
                if rr < h && cc < w {
                    let e = depth.depth_m[rr * w + cc];
                    if e > 0.0 && (e - d).abs() > EDGE_JUMP_M {
                        edge[r * w + c] = true;
                        edge[rr * w + cc] = true;
                    }
                }
            }
        }
    }
    Ok(terramesh_data::edt::distance_transform(&edge, depth.width, depth.height)?)
}

/// Height of every pixel's surface above its local ground (the lowest surface within
/// [`GROUND_RADIUS_M`]), metres; `NaN` where the depth is invalid. Heights are world z of the
/// back-projected pixels (`world_from_camera`), the ground the minimum over 8 x 8-pixel blocks.
pub fn height_above_ground(depth: &DepthImage, camera: &Camera, world_from_camera: &Pose) -> Vec<f64> {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let mut z = vec![f64::NAN; w * h];
    let mut depth_sum = 0.0;
    let mut n = 0usize;
    for r in 0..h {
        for c in 0..w {
            let d = depth.depth_m[r * w + c];
            if d > 0.0 {
                let p = world_from_camera.transform_point(camera.unproject(Camera::pixel_center(r, c), d));
                z[r * w + c] = p.z;
                depth_sum += d;
                n += 1;
            }
        }
    }
    if n == 0 {
        return z;
    }
    const B: usize = 8;
    let (bw, bh) = (w.div_ceil(B), h.div_ceil(B));
    let mut block = vec![f64::INFINITY; bw * bh];
    for r in 0..h {
        for c in 0..w {
            let v = z[r * w + c];
            if !v.is_nan() {
                let b = &mut block[(r / B) * bw + c / B];
                *b = b.min(v);
            }
        }
    }
    let ground_sampling_m = depth_sum / n as f64 / camera.fx;
    let radius_blocks = (GROUND_RADIUS_M / ground_sampling_m / B as f64).ceil().max(1.0) as i64;
    let mut ground = vec![f64::INFINITY; bw * bh];
    for br in 0..bh as i64 {
        for bc in 0..bw as i64 {
            let mut m = f64::INFINITY;
            for dr in -radius_blocks..=radius_blocks {
                for dc in -radius_blocks..=radius_blocks {
                    let (rr, cc) = (br + dr, bc + dc);
                    if rr >= 0 && cc >= 0 && rr < bh as i64 && cc < bw as i64 && dr * dr + dc * dc <= radius_blocks * radius_blocks {
                        m = m.min(block[rr as usize * bw + cc as usize]);
                    }
                }
            }
            ground[br as usize * bw + bc as usize] = m;
        }
    }
    for r in 0..h {
        for c in 0..w {
            let i = r * w + c;
            if !z[i].is_nan() {
                z[i] -= ground[(r / B) * bw + c / B];
            }
        }
    }
    z
}

/// Which pixels are structures (more than [`STRUCTURE_HEIGHT_M`] above the local ground).
pub fn structure_mask(depth: &DepthImage, camera: &Camera, world_from_camera: &Pose) -> Vec<bool> {
    height_above_ground(depth, camera, world_from_camera).iter().map(|&h| h > STRUCTURE_HEIGHT_M).collect()
}

/// Per-pixel facts about a keyframe that the top-ups need.
pub struct KeyframeScene<'a> {
    /// Ground-truth depth as stored.
    pub depth: &'a DepthImage,
    /// The captured image (what SfM sees).
    pub image: &'a RgbImage,
    /// Structure pixels (see [`structure_mask`]).
    pub structure: &'a [bool],
    /// Distance of every pixel to the nearest depth edge, pixels (see [`edge_distance`]).
    pub edge_distance_px: &'a [f64],
    /// Glass pixels (glass roofs, windows): few and bad SfM points.
    pub glass: &'a [bool],
}

/// Adds tracked-feature points up to `target` (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Densify {
    /// Points per keyframe to reach (before the per-pixel de-duplication of sparse selection).
    pub target: usize,
    /// The share of points on structures is this times their share of the valid pixels (real: 1.2).
    pub structure_bias: f64,
    /// A glass pixel's chance of a point relative to any other pixel's.
    pub glass_weight: f64,
    /// Extra weight of pixels at depth edges, decaying over 10 px: features concentrate on the
    /// outlines of roofs, crowns and cars, where the contrast is (a pixel at an edge has 1 + this times
    /// the weight of one far from edges with the same corner response).
    #[serde(default)]
    pub edge_affinity: f64,
}

impl Densify {
    /// Up to 2000 points (the largest N), 1.2 times as many on structures as their area, glass a fifth.
    pub fn sensat() -> Self {
        Self { target: 2100, structure_bias: 1.2, glass_weight: 0.2, edge_affinity: 2.0 }
    }

    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        let ok = self.target > 0
            && self.target <= 100_000
            && (0.0..=4.0).contains(&self.structure_bias)
            && (0.0..=1.0).contains(&self.glass_weight)
            && (0.0..=20.0).contains(&self.edge_affinity);
        if !ok {
            return Err(SynthError::bad_parameter(
                "densify",
                format!("{self:?}"),
                "needs target in 1..=100000, structure_bias in [0, 4], glass_weight in [0, 1], edge_affinity in [0, 20]",
            ));
        }
        Ok(())
    }

    /// The points to add to `existing`: ground-truth depth at corner-like pixels (Shi-Tomasi response of
    /// the image above its median), drawn without replacement with weight proportional to the response,
    /// structures and ground in the proportion the bias asks. Returns how many were added.
    pub fn apply(&self, existing: &mut Vec<Measurement>, scene: &KeyframeScene<'_>, seed: u64) -> Result<usize> {
        let (w, h) = (scene.depth.width as usize, scene.depth.height as usize);
        let missing = self.target.saturating_sub(existing.len());
        if missing == 0 {
            return Ok(0);
        }
        let response = corner_response(scene.image);
        let edges = scene.edge_distance_px;
        let mut used = vec![false; w * h];
        let mut on_structure = 0usize;
        for m in existing.iter() {
            let (c, r) = (m.uv.x.floor(), m.uv.y.floor());
            if c >= 0.0 && r >= 0.0 && (c as usize) < w && (r as usize) < h {
                let i = r as usize * w + c as usize;
                used[i] = true;
                on_structure += scene.structure[i] as usize;
            }
        }
        let valid: Vec<usize> = (0..w * h).filter(|&i| scene.depth.depth_m[i] > 0.0).collect();
        if valid.is_empty() {
            return Ok(0);
        }
        let mut sorted: Vec<f64> = valid.iter().map(|&i| response[i]).collect();
        sorted.sort_by(f64::total_cmp);
        let threshold = sorted[sorted.len() / 2];
        let area_share = valid.iter().filter(|&&i| scene.structure[i]).count() as f64 / valid.len() as f64;
        let want_share = (area_share * self.structure_bias).min(0.95);
        let total = existing.len() + missing;
        let want_structure = ((want_share * total as f64).round() as usize).saturating_sub(on_structure).min(missing);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut added = 0;
        for (structure, count) in [(true, want_structure), (false, missing - want_structure)] {
            // Efraimidis-Spirakis weighted sampling without replacement: keep the largest u^(1/w).
            let mut keyed: Vec<(f64, usize)> = valid
                .iter()
                .copied()
                .filter(|&i| scene.structure[i] == structure && !used[i] && response[i] > threshold)
                .map(|i| {
                    let weight = (response[i] - threshold)
                        * if scene.glass[i] { self.glass_weight } else { 1.0 }
                        * (1.0 + self.edge_affinity * (-edges[i] / 10.0).exp());
                    let u: f64 = rng.random::<f64>().max(1e-300);
                    (if weight > 0.0 { u.ln() / weight } else { f64::NEG_INFINITY }, i)
                })
                .collect();
            keyed.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
            for &(key, i) in keyed.iter().take(count) {
                if key == f64::NEG_INFINITY {
                    break;
                }
                let (r, c) = (i / w, i % w);
                // A sub-pixel feature position, as a detector gives.
                let jitter = DVec2::new(rng.random::<f64>(), rng.random::<f64>());
                existing.push(Measurement {
                    uv: DVec2::new(c as f64, r as f64) + jitter,
                    depth_m: scene.depth.depth_m[i],
                    reprojection_error_px: 0.5 + rng.random::<f64>(),
                });
                added += 1;
            }
        }
        Ok(added)
    }
}

/// Shi-Tomasi corner response (the smaller eigenvalue of the structure tensor over a 5 x 5 window) of
/// the image's grey levels in [0, 1].
pub fn corner_response(image: &RgbImage) -> Vec<f64> {
    let (w, h) = (image.width as usize, image.height as usize);
    let grey: Vec<f64> = image.pixels.iter().map(|p| (0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64) / 255.0).collect();
    let at = |r: isize, c: isize| grey[(r.clamp(0, h as isize - 1) as usize) * w + c.clamp(0, w as isize - 1) as usize];
    let mut tensor = vec![[0.0f64; 3]; w * h];
    for r in 0..h as isize {
        for c in 0..w as isize {
            let gx = 0.5 * (at(r, c + 1) - at(r, c - 1));
            let gy = 0.5 * (at(r + 1, c) - at(r - 1, c));
            tensor[r as usize * w + c as usize] = [gx * gx, gx * gy, gy * gy];
        }
    }
    let mut out = vec![0.0; w * h];
    for r in 0..h as isize {
        for c in 0..w as isize {
            let mut s = [0.0f64; 3];
            for dr in -2..=2 {
                for dc in -2..=2 {
                    let t = tensor[((r + dr).clamp(0, h as isize - 1) as usize) * w + (c + dc).clamp(0, w as isize - 1) as usize];
                    s = [s[0] + t[0], s[1] + t[1], s[2] + t[2]];
                }
            }
            let (a, b, d) = (s[0], s[1], s[2]);
            let half_trace = 0.5 * (a + d);
            let disc = (0.25 * (a - d) * (a - d) + b * b).sqrt();
            out[r as usize * w + c as usize] = (half_trace - disc).max(0.0);
        }
    }
    out
}

/// One edge-distance band of [`StructuredNoise`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ErrorBand {
    /// Chance that a point of the band is an outlier.
    pub outlier_probability: f64,
    /// Standard deviation of an inlier's relative error.
    pub relative_sigma: f64,
}

/// Real-SfM-shaped errors (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StructuredNoise {
    /// The bands of [`EDGE_BANDS_PX`]: 0-2, 2-5, 5-10 and over 10 px from a depth edge.
    pub bands: [ErrorBand; 4],
    /// Share of the outliers that lie behind the true surface.
    pub behind_share: f64,
    /// Smallest and largest relative error of an outlier drawn without a surface behind it.
    pub outlier_relative_range: [f64; 2],
    /// How far (pixels) a behind-the-edge outlier looks for the surface it takes the depth of.
    pub behind_radius_px: f64,
    /// Size of the blobs of the clustering field, pixels.
    pub cluster_scale_px: f64,
    /// Contrast of the clustering field: outlier rates vary by exp(+-strength) across the image.
    pub cluster_strength: f64,
    /// Outlier chance of a point on glass.
    pub glass_outlier_probability: f64,
}

impl StructuredNoise {
    /// Fitted to the real SensatUrban-derived keyframe of DESIGN.md: outlier rates 28 / 20 / 18 / 7 %
    /// by band; inlier sigmas such that the band medians come out near 1.5 / 0.9 / 0.56 / 0.21 % (the
    /// median of a band with outlier rate p is about the inliers' (0.5 / (1 - p)) quantile of |N(0, s)|);
    /// 91 % of the outliers behind, relative errors of up to 36 % (mean near 15 %); clusters of about 24
    /// px; 27 % outliers on glass.
    pub fn sensat() -> Self {
        let band = |outlier_probability, relative_sigma| ErrorBand { outlier_probability, relative_sigma };
        Self {
            bands: [band(0.28, 0.0146), band(0.20, 0.0101), band(0.18, 0.0065), band(0.07, 0.0029)],
            behind_share: 0.91,
            outlier_relative_range: [0.05, 0.36],
            behind_radius_px: 6.0,
            cluster_scale_px: 32.0,
            cluster_strength: 4.0,
            glass_outlier_probability: 0.27,
        }
    }

    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        let [lo, hi] = self.outlier_relative_range;
        let bands_ok = self.bands.iter().all(|b| (0.0..=1.0).contains(&b.outlier_probability) && (0.0..=0.2).contains(&b.relative_sigma));
        let ok = bands_ok
            && (0.0..=1.0).contains(&self.behind_share)
            && lo > 0.0
            && hi >= lo
            && hi < 0.9
            && (0.0..=50.0).contains(&self.behind_radius_px)
            && self.cluster_scale_px > 0.0
            && (0.0..=5.0).contains(&self.cluster_strength)
            && (0.0..=1.0).contains(&self.glass_outlier_probability);
        if !ok {
            return Err(SynthError::bad_parameter("structured_noise", format!("{self:?}"), "probabilities in [0, 1], sigmas in [0, 0.2], 0 < lo <= hi < 0.9, cluster scale > 0"));
        }
        Ok(())
    }

    /// Applies the errors to `measurements` (true depths in, measured depths out) with `seed`.
    pub fn apply(&self, measurements: &mut [Measurement], scene: &KeyframeScene<'_>, seed: u64) -> Result<()> {
        let depth = scene.depth;
        let (w, h) = (depth.width as usize, depth.height as usize);
        let distance = scene.edge_distance_px;
        let pixel = |m: &Measurement| {
            let (c, r) = (m.uv.x.floor(), m.uv.y.floor());
            (c >= 0.0 && r >= 0.0 && (c as usize) < w && (r as usize) < h).then(|| r as usize * w + c as usize)
        };
        // The clustering field, normalised per band so that each band keeps its outlier rate.
        let field = |m: &Measurement| (self.cluster_strength * fbm2(seed ^ 0xC1, m.uv / self.cluster_scale_px, 3, 2.0, 0.5)).exp();
        let bands: Vec<usize> = measurements.iter().map(|m| pixel(m).map_or(3, |i| edge_band(distance[i]))).collect();
        let mut mean_field = [0.0f64; 4];
        let mut counts = [0usize; 4];
        for (m, &b) in measurements.iter().zip(&bands) {
            mean_field[b] += field(m);
            counts[b] += 1;
        }
        for b in 0..4 {
            mean_field[b] = if counts[b] > 0 { mean_field[b] / counts[b] as f64 } else { 1.0 };
        }
        let [lo, hi] = self.outlier_relative_range;
        let radius = self.behind_radius_px.round() as isize;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for (k, m) in measurements.iter_mut().enumerate() {
            let band = self.bands[bands[k]];
            let i = pixel(m);
            let glass = i.is_some_and(|i| scene.glass[i]);
            let mut p = (band.outlier_probability * field(m) / mean_field[bands[k]]).min(0.95);
            if glass {
                p = p.max(self.glass_outlier_probability);
            }
            let gaussian = {
                let (u, v): (f64, f64) = (rng.random(), rng.random());
                (-2.0 * (1.0 - u).ln()).sqrt() * (std::f64::consts::TAU * v).cos()
            };
            let (u_out, u_side, u_mag): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
            let truth = m.depth_m;
            if u_out >= p {
                m.depth_m = truth * (1.0 + band.relative_sigma * gaussian);
                continue;
            }
            let magnitude = lo + (hi - lo) * u_mag * u_mag;
            if u_side >= self.behind_share {
                m.depth_m = truth * (1.0 - magnitude);
                continue;
            }
            // Behind: the farthest surface within the radius, when it is far enough behind to be an
            // outlier and not beyond the largest error; else a drawn magnitude.
            let mut behind = None;
            if let Some(i) = i {
                let (r0, c0) = ((i / w) as isize, (i % w) as isize);
                let mut far = 0.0f64;
                for dr in -radius..=radius {
                    for dc in -radius..=radius {
                        let (r, c) = (r0 + dr, c0 + dc);
                        if r >= 0 && c >= 0 && (r as usize) < h && (c as usize) < w && dr * dr + dc * dc <= radius * radius {
                            far = far.max(depth.depth_m[r as usize * w + c as usize]);
                        }
                    }
                }
                let rel = far / truth - 1.0;
                if rel > OUTLIER_REL_ERROR.max(lo) && rel <= hi {
                    behind = Some(far * (1.0 + band.relative_sigma * gaussian));
                }
            }
            m.depth_m = behind.unwrap_or(truth * (1.0 + magnitude));
        }
        Ok(())
    }
}

/// The real-data tables of DESIGN.md measured on one or more keyframes: where the points are and how
/// their errors depend on depth edges, with sign and clustering.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ErrorProfile {
    /// Points measured.
    pub points: usize,
    /// Valid pixels counted.
    pub pixels: usize,
    /// Share of the valid pixels on structures.
    pub structure_pixel_share: f64,
    /// Share of the points on structures.
    pub structure_point_share: f64,
    /// Share of the points in each edge-distance band (0-2, 2-5, 5-10, > 10 px).
    pub band_share: [f64; 4],
    /// Outlier rate (> 5 % off) in each band.
    pub band_outlier_rate: [f64; 4],
    /// Median relative error in each band.
    pub band_median_rel_error: [f64; 4],
    /// Outlier rate over all points.
    pub outlier_rate: f64,
    /// Share of the outliers that lie behind the true surface (measured depth larger).
    pub behind_share: f64,
    /// Chance that an outlier's nearest other point is an outlier too.
    pub outlier_neighbour_rate: f64,
}

/// One point for [`ErrorProfile::measure`]: pixel, measured and true depth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProfiledPoint {
    /// Row.
    pub row: u32,
    /// Column.
    pub col: u32,
    /// Measured depth, metres.
    pub measured_m: f64,
    /// True depth, metres.
    pub truth_m: f64,
}

/// Accumulates [`ErrorProfile`]s over keyframes.
#[derive(Clone, Debug, Default)]
pub struct ProfileAccumulator {
    points: usize,
    pixels: usize,
    structure_pixels: usize,
    structure_points: usize,
    bands: [Vec<f64>; 4],
    outliers: usize,
    behind: usize,
    outlier_pairs: usize,
    outlier_pair_hits: usize,
}

impl ProfileAccumulator {
    /// Adds one keyframe: its points, its true depth and its structure mask.
    pub fn add(&mut self, points: &[ProfiledPoint], depth: &DepthImage, structure: &[bool]) -> Result<()> {
        let w = depth.width as usize;
        let distance = edge_distance(depth)?;
        for (i, &d) in depth.depth_m.iter().enumerate() {
            if d > 0.0 {
                self.pixels += 1;
                self.structure_pixels += structure[i] as usize;
            }
        }
        let rel: Vec<f64> = points.iter().map(|p| (p.measured_m - p.truth_m) / p.truth_m).collect();
        let outlier: Vec<bool> = rel.iter().map(|r| r.abs() > OUTLIER_REL_ERROR).collect();
        for (k, p) in points.iter().enumerate() {
            let i = p.row as usize * w + p.col as usize;
            self.points += 1;
            self.structure_points += structure[i] as usize;
            self.bands[edge_band(distance[i])].push(rel[k].abs());
            if outlier[k] {
                self.outliers += 1;
                self.behind += (rel[k] > 0.0) as usize;
                // Nearest other point (brute force: a keyframe holds a few thousand at most).
                let nearest = points
                    .iter()
                    .enumerate()
                    .filter(|&(j, _)| j != k)
                    .min_by_key(|&(_, q)| {
                        let (dr, dc) = (q.row as i64 - p.row as i64, q.col as i64 - p.col as i64);
                        dr * dr + dc * dc
                    })
                    .map(|(j, _)| j);
                if let Some(j) = nearest {
                    self.outlier_pairs += 1;
                    self.outlier_pair_hits += outlier[j] as usize;
                }
            }
        }
        Ok(())
    }

    /// Adds everything `other` holds.
    pub fn merge(&mut self, other: &ProfileAccumulator) {
        self.points += other.points;
        self.pixels += other.pixels;
        self.structure_pixels += other.structure_pixels;
        self.structure_points += other.structure_points;
        for b in 0..4 {
            self.bands[b].extend_from_slice(&other.bands[b]);
        }
        self.outliers += other.outliers;
        self.behind += other.behind;
        self.outlier_pairs += other.outlier_pairs;
        self.outlier_pair_hits += other.outlier_pair_hits;
    }

    /// The profile of everything added.
    pub fn finish(&self) -> ErrorProfile {
        let share = |a: usize, b: usize| if b > 0 { a as f64 / b as f64 } else { 0.0 };
        let mut band_share = [0.0; 4];
        let mut band_outlier_rate = [0.0; 4];
        let mut band_median_rel_error = [0.0; 4];
        for b in 0..4 {
            let mut v = self.bands[b].clone();
            band_share[b] = share(v.len(), self.points);
            band_outlier_rate[b] = share(v.iter().filter(|&&e| e > OUTLIER_REL_ERROR).count(), v.len());
            v.sort_by(f64::total_cmp);
            band_median_rel_error[b] = if v.is_empty() { 0.0 } else { v[v.len() / 2] };
        }
        ErrorProfile {
            points: self.points,
            pixels: self.pixels,
            structure_pixel_share: share(self.structure_pixels, self.pixels),
            structure_point_share: share(self.structure_points, self.points),
            band_share,
            band_outlier_rate,
            band_median_rel_error,
            outlier_rate: share(self.outliers, self.points),
            behind_share: share(self.behind, self.outliers),
            outlier_neighbour_rate: share(self.outlier_pair_hits, self.outlier_pairs),
        }
    }
}

/// Both real-data tables of a sequence, a split or a dataset, as the manifest records them.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RealismSummary {
    /// The sparse-depth size the profile was measured at (1000 where generated).
    pub points_n: usize,
    /// Where the points are and how their errors are shaped (`None` without noisy sparse depth).
    pub profile: Option<ErrorProfile>,
    /// The images.
    pub images: ImageStats,
}

/// Accumulators behind a [`RealismSummary`].
#[derive(Clone, Debug, Default)]
pub struct RealismAccumulator {
    /// The sparse-depth size.
    pub points_n: usize,
    /// Error profile (`None` without noisy sparse depth).
    pub profile: Option<ProfileAccumulator>,
    /// Image statistics.
    pub images: ImageStatsAccumulator,
}

impl RealismAccumulator {
    /// Adds everything `other` holds.
    pub fn merge(&mut self, other: &RealismAccumulator) {
        self.points_n = self.points_n.max(other.points_n);
        if let Some(o) = &other.profile {
            self.profile.get_or_insert_with(ProfileAccumulator::default).merge(o);
        }
        self.images.merge(&other.images);
    }

    /// The summary.
    pub fn finish(&self) -> RealismSummary {
        RealismSummary { points_n: self.points_n, profile: self.profile.as_ref().map(|p| p.finish()), images: self.images.finish() }
    }
}

/// The real-image table of DESIGN.md for one or more images (pixels outside holes, intensities in
/// [0, 1]).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ImageStats {
    /// Pixels counted.
    pub pixels: usize,
    /// Share of pixels with HSV value below 0.2 (cast shadows, dark roofs).
    pub dark_share: f64,
    /// Median grey-level gradient magnitude per pixel (central differences).
    pub median_gradient: f64,
    /// 90th percentile of the same.
    pub p90_gradient: f64,
    /// Mean absolute 4-neighbour Laplacian of the grey level (fine texture).
    pub mean_abs_laplacian: f64,
    /// Mean HSV saturation.
    pub mean_saturation: f64,
}

/// Accumulates [`ImageStats`] over images.
#[derive(Clone, Debug, Default)]
pub struct ImageStatsAccumulator {
    pixels: usize,
    gradients: Vec<f32>,
    dark: usize,
    laplacian_sum: f64,
    laplacian_n: usize,
    saturation_sum: f64,
}

impl ImageStatsAccumulator {
    /// Adds an image; `valid` marks the pixels outside holes (`None`: every pixel that is not black).
    pub fn add(&mut self, image: &RgbImage, valid: Option<&[bool]>) {
        let (w, h) = (image.width as usize, image.height as usize);
        let ok: Vec<bool> = match valid {
            Some(v) => v.to_vec(),
            None => image.pixels.iter().map(|p| p.iter().any(|&c| c > 0)).collect(),
        };
        let grey: Vec<f64> = image.pixels.iter().map(|p| (0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64) / 255.0).collect();
        for r in 0..h {
            for c in 0..w {
                let i = r * w + c;
                if !ok[i] {
                    continue;
                }
                let p = image.pixels[i];
                let max = p.iter().copied().max().unwrap_or(0) as f64 / 255.0;
                let min = p.iter().copied().min().unwrap_or(0) as f64 / 255.0;
                self.dark += (max < 0.2) as usize;
                self.saturation_sum += if max > 0.0 { (max - min) / max } else { 0.0 };
                if r > 0 && c > 0 && r + 1 < h && c + 1 < w {
                    let nb = [i - 1, i + 1, i - w, i + w];
                    if nb.iter().all(|&j| ok[j]) {
                        let gx = 0.5 * (grey[i + 1] - grey[i - 1]);
                        let gy = 0.5 * (grey[i + w] - grey[i - w]);
                        self.gradients.push((gx * gx + gy * gy).sqrt() as f32);
                        self.laplacian_sum += (grey[i - 1] + grey[i + 1] + grey[i - w] + grey[i + w] - 4.0 * grey[i]).abs();
                        self.laplacian_n += 1;
                    }
                }
            }
        }
        self.pixels += ok.iter().filter(|&&v| v).count();
    }

    /// Adds everything `other` holds.
    pub fn merge(&mut self, other: &ImageStatsAccumulator) {
        self.gradients.extend_from_slice(&other.gradients);
        self.dark += other.dark;
        self.laplacian_sum += other.laplacian_sum;
        self.laplacian_n += other.laplacian_n;
        self.saturation_sum += other.saturation_sum;
        self.pixels += other.pixels;
    }

    /// The statistics of everything added.
    pub fn finish(&self) -> ImageStats {
        let mut g = self.gradients.clone();
        g.sort_by(f32::total_cmp);
        let q = |f: f64| if g.is_empty() { 0.0 } else { g[((g.len() - 1) as f64 * f).round() as usize] as f64 };
        let n = self.pixels.max(1) as f64;
        ImageStats {
            pixels: self.pixels,
            dark_share: self.dark as f64 / n,
            median_gradient: q(0.5),
            p90_gradient: q(0.9),
            mean_abs_laplacian: self.laplacian_sum / self.laplacian_n.max(1) as f64,
            mean_saturation: self.saturation_sum / n,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::{hash3, unit};
    use terramesh_mesh::glam::{DMat3, DVec3};

    /// A 128 x 128 keyframe at 60 m over flat ground with a 15 m block (rows 30-79, cols 40-99) and
    /// textured everywhere.
    fn scene() -> (DepthImage, RgbImage, Camera, Pose) {
        let (w, h) = (128u32, 128u32);
        let camera = Camera::new(128.0, 128.0, 64.0, 64.0, w, h).unwrap();
        // Looking straight down: camera z = world -z.
        let pose = Pose::new(DMat3::from_cols(DVec3::X, -DVec3::Y, -DVec3::Z), DVec3::new(0.0, 0.0, 60.0)).unwrap();
        let mut depth = vec![60.0; (w * h) as usize];
        for r in 30..80 {
            for c in 40..100 {
                depth[r * w as usize + c] = 45.0;
            }
        }
        let pixels = (0..w * h)
            .map(|i| {
                let v = (unit(hash3(3, (i % w) as i64 / 2, (i / w) as i64 / 2, 0)) * 200.0) as u8 + 20;
                [v, v, v]
            })
            .collect();
        (DepthImage::new(w, h, depth).unwrap(), RgbImage::new(w, h, pixels).unwrap(), camera, pose)
    }

    #[test]
    fn edges_bands_and_structures() {
        let (depth, _, camera, pose) = scene();
        let d = edge_distance(&depth).unwrap();
        assert_eq!(d[30 * 128 + 60], 0.0);
        assert_eq!(d[29 * 128 + 60], 0.0);
        // Nearest edge pixels: row 79 (24 px) before row 30 (25), col 99 (29) and col 40 (30).
        assert_eq!(d[55 * 128 + 70], 24.0);
        assert_eq!(edge_band(0.0), 0);
        assert_eq!(edge_band(2.0), 0);
        assert_eq!(edge_band(4.5), 1);
        assert_eq!(edge_band(10.0), 2);
        assert_eq!(edge_band(10.5), 3);
        let s = structure_mask(&depth, &camera, &pose);
        let hag = height_above_ground(&depth, &camera, &pose);
        assert!((hag[50 * 128 + 60] - 15.0).abs() < 1e-9, "{}", hag[50 * 128 + 60]);
        assert!(hag[5 * 128 + 5].abs() < 1e-9);
        assert_eq!(s.iter().filter(|&&v| v).count(), 50 * 60);
    }

    #[test]
    fn densify_fills_to_target_in_proportion_to_area() {
        let (depth, image, camera, pose) = scene();
        let structure = structure_mask(&depth, &camera, &pose);
        let glass = vec![false; structure.len()];
        let edges = edge_distance(&depth).unwrap();
        let ks = KeyframeScene { depth: &depth, image: &image, structure: &structure, edge_distance_px: &edges, glass: &glass };
        let d = Densify { target: 1000, structure_bias: 1.2, glass_weight: 0.2, edge_affinity: 0.0 };
        let mut ms = vec![Measurement { uv: DVec2::new(10.5, 10.5), depth_m: 60.0, reprojection_error_px: 0.3 }];
        let added = d.apply(&mut ms, &ks, 5).unwrap();
        assert_eq!(added, 999);
        assert_eq!(ms.len(), 1000);
        let on = ms.iter().filter(|m| structure[m.uv.y as usize * 128 + m.uv.x as usize]).count() as f64 / 1000.0;
        let want = 1.2 * 3000.0 / 16384.0;
        assert!((on - want).abs() < 0.01, "{on} vs {want}");
        for m in &ms {
            assert_eq!(m.depth_m, depth.get(m.uv.y as u32, m.uv.x as u32));
        }
        // Distinct pixels, deterministic.
        let mut px: Vec<(u32, u32)> = ms.iter().map(|m| (m.uv.y as u32, m.uv.x as u32)).collect();
        px.sort();
        px.dedup();
        assert_eq!(px.len(), 1000);
        let mut again = vec![ms[0]];
        d.apply(&mut again, &ks, 5).unwrap();
        assert_eq!(again, ms);
        // Nothing to add once the target is met.
        assert_eq!(d.apply(&mut ms, &ks, 6).unwrap(), 0);
        // Edge affinity draws more points to the block's outline.
        let near = |ms: &[Measurement]| {
            let dist = edge_distance(&depth).unwrap();
            ms.iter().filter(|m| dist[m.uv.y as usize * 128 + m.uv.x as usize] <= 2.0).count()
        };
        let mut drawn = vec![ms[0]];
        Densify { edge_affinity: 2.0, ..d }.apply(&mut drawn, &ks, 5).unwrap();
        assert!(near(&drawn) as f64 > 1.5 * near(&ms) as f64, "{} vs {}", near(&drawn), near(&ms));
    }

    #[test]
    fn structured_noise_reproduces_the_real_tables() {
        let (depth, image, camera, pose) = scene();
        let structure = structure_mask(&depth, &camera, &pose);
        let glass = vec![false; structure.len()];
        let edges = edge_distance(&depth).unwrap();
        let ks = KeyframeScene { depth: &depth, image: &image, structure: &structure, edge_distance_px: &edges, glass: &glass };
        let noise = StructuredNoise::sensat();
        let mut acc = ProfileAccumulator::default();
        for seed in 0..12 {
            // Every third pixel of a checker, a dense sample of all bands.
            let mut ms: Vec<Measurement> = (0..128 * 128)
                .filter(|i| (i % 3 == 0) && (i / 128) % 2 == (seed % 2))
                .map(|i| Measurement {
                    uv: DVec2::new((i % 128) as f64 + 0.5, (i / 128) as f64 + 0.5),
                    depth_m: depth.depth_m[i],
                    reprojection_error_px: 0.0,
                })
                .collect();
            let truth: Vec<f64> = ms.iter().map(|m| m.depth_m).collect();
            noise.apply(&mut ms, &ks, seed as u64).unwrap();
            let points: Vec<ProfiledPoint> = ms
                .iter()
                .zip(&truth)
                .map(|(m, &t)| ProfiledPoint { row: m.uv.y as u32, col: m.uv.x as u32, measured_m: m.depth_m, truth_m: t })
                .collect();
            acc.add(&points, &depth, &structure).unwrap();
        }
        let p = acc.finish();
        let target_rates = [0.28, 0.20, 0.18, 0.07];
        let target_medians = [0.015, 0.009, 0.0056, 0.0021];
        for b in 0..4 {
            assert!((p.band_outlier_rate[b] - target_rates[b]).abs() < 0.03, "band {b}: {p:?}");
            assert!((p.band_median_rel_error[b] / target_medians[b] - 1.0).abs() < 0.25, "band {b}: {p:?}");
        }
        assert!((0.85..=0.95).contains(&p.behind_share), "{p:?}");
        // Outliers cluster: an outlier's nearest neighbour is one far more often than the base rate.
        assert!(p.outlier_neighbour_rate > 2.5 * p.outlier_rate, "{p:?}");
    }

    #[test]
    fn image_statistics_of_known_images() {
        let black_and_white: Vec<[u8; 3]> = (0..64).map(|i| if (i % 8 + i / 8) % 2 == 0 { [255, 255, 255] } else { [10, 10, 10] }).collect();
        let img = RgbImage::new(8, 8, black_and_white).unwrap();
        let mut acc = ImageStatsAccumulator::default();
        acc.add(&img, None);
        let s = acc.finish();
        assert_eq!(s.pixels, 64);
        assert!((s.dark_share - 0.5).abs() < 1e-12);
        assert_eq!(s.mean_saturation, 0.0);
        // Inner pixels of a checkerboard: central differences cancel, the Laplacian is 4 * 245 / 255.
        assert_eq!(s.median_gradient, 0.0);
        assert!((s.mean_abs_laplacian - 4.0 * 245.0 / 255.0).abs() < 1e-9);
        let red = RgbImage::new(2, 1, vec![[200, 0, 0], [100, 50, 50]]).unwrap();
        let mut acc = ImageStatsAccumulator::default();
        acc.add(&red, None);
        assert!((acc.finish().mean_saturation - 0.75).abs() < 1e-12);
    }
}
