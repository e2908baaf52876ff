//! Training for transfer: seeded augmentation of a dataset keyframe before it becomes a training sample.
//!
//! - Geometric: one of the eight symmetries of the pixel grid (90-degree rotations, mirror), applied to
//!   the image, the dense ground-truth depth, the sparse depths and the intrinsics together. A pixel
//!   (row i, column j) has its centre at (j + 0.5, i + 0.5) (DESIGN.md), so the mirror maps u to W - u
//!   (column j to W - 1 - j) and the principal point cx to W - cx, and a clockwise quarter turn maps
//!   (u, v) to (H - v, u), the intrinsics (fx, fy, cx, cy) to (fy, fx, H - cy, cx) and a camera-frame point
//!   (x, y, z) to (-y, x, z): the projection of the moved point is the moved pixel, exactly.
//!   Depths (camera z) do not change. The pose is left as it is: training never reads it.
//! - Sparse depths: density drawn from [`SparseAugment::points_min`, `points_max`] (a random subset of
//!   the keyframe's sparse depths, which come from the largest `Pcds_N` folder), a region dropout (every
//!   point inside a random rectangle removed, as on a glass roof where SfM finds none) and the SfM error
//!   scaled: z = z_gt + s (z - z_gt) with z_gt the dense ground truth at that pixel and s drawn per
//!   keyframe (the error's structure kept, its level randomised).
//! - Photometric, on the RGB image only: brightness, contrast, gamma, saturation, hue, Gaussian blur,
//!   Gaussian noise, JPEG re-encoding and grey, each drawn per keyframe; values stay in 0..=255.
//!
//! Every draw comes from a ChaCha8 generator seeded by the caller: the same seed gives the same sample.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use terramesh_data::{DepthImage, RgbImage, Sample, SparseDepthImage, SparsePoint};
use terramesh_mesh::glam::{DMat3, DVec3};
use terramesh_mesh::Camera;

use crate::{RefineError, Result};

/// One of the eight symmetries of the pixel grid: an optional mirror (u to W - u), then `quarter_turns`
/// clockwise quarter turns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Symmetry {
    /// Mirror left-right first.
    pub mirror: bool,
    /// Clockwise quarter turns after the mirror, 0..=3.
    pub quarter_turns: u8,
}

impl Symmetry {
    /// All eight.
    pub fn all() -> impl Iterator<Item = Symmetry> {
        (0..8u8).map(|k| Symmetry { mirror: k >= 4, quarter_turns: k % 4 })
    }

    /// The image size after the symmetry.
    pub fn size(self, width: u32, height: u32) -> (u32, u32) {
        if self.quarter_turns % 2 == 1 { (height, width) } else { (width, height) }
    }

    /// Where pixel (row, col) of a `width x height` image goes.
    pub fn pixel(self, row: u32, col: u32, width: u32, height: u32) -> (u32, u32) {
        let (mut r, mut c, mut w, mut h) = (row, col, width, height);
        if self.mirror {
            c = w - 1 - c;
        }
        for _ in 0..self.quarter_turns % 4 {
            // Clockwise: (i, j) -> (j, H - 1 - i) in an image that becomes H wide and W high.
            (r, c) = (c, h - 1 - r);
            (w, h) = (h, w);
        }
        (r, c)
    }

    /// Where a sub-pixel position (u, v) of a `width x height` image goes: the mirror takes u to W - u, a
    /// clockwise quarter turn (u, v) to (H - v, u) in an image H wide and W high. A position on the
    /// image's edge that would land on the open edge (u' = the new width) moves just inside it, so that
    /// every sparse depth in the image stays in it; one outside stays outside.
    pub fn position(self, u: f64, v: f64, width: u32, height: u32) -> (f64, f64) {
        let inside = |x: f64, side: f64| if x == side { side.next_down() } else { x };
        let (mut u, mut v) = (u, v);
        let (mut w, mut h) = (width as f64, height as f64);
        if self.mirror {
            u = inside(w - u, w);
        }
        for _ in 0..self.quarter_turns % 4 {
            (u, v) = (inside(h - v, h), u);
            (w, h) = (h, w);
        }
        (u, v)
    }

    /// The intrinsics after the symmetry.
    pub fn camera(self, camera: &Camera) -> Result<Camera> {
        let mut k = *camera;
        if self.mirror {
            k.cx = k.width as f64 - k.cx;
        }
        for _ in 0..self.quarter_turns % 4 {
            k = Camera { fx: k.fy, fy: k.fx, cx: k.height as f64 - k.cy, cy: k.cx, width: k.height, height: k.width };
        }
        k.validate().map_err(RefineError::from)?;
        Ok(k)
    }

    /// A camera-frame point after the symmetry (it projects through [`Symmetry::camera`] to the moved
    /// pixel position).
    pub fn point(self, p: DVec3) -> DVec3 {
        let mut q = p;
        if self.mirror {
            q.x = -q.x;
        }
        for _ in 0..self.quarter_turns % 4 {
            q = DVec3::new(-q.y, q.x, q.z);
        }
        q
    }

    /// Whether it reverses orientation (a mesh's faces then wind the other way).
    pub fn reverses(self) -> bool {
        self.mirror
    }

    /// A row-major image of `width x height` values after the symmetry.
    pub fn image<T: Copy + Default>(self, values: &[T], width: u32, height: u32) -> Vec<T> {
        let (w2, _) = self.size(width, height);
        let mut out = vec![T::default(); values.len()];
        for row in 0..height {
            for col in 0..width {
                let (r, c) = self.pixel(row, col, width, height);
                out[(r * w2 + c) as usize] = values[(row * width + col) as usize];
            }
        }
        out
    }

    /// A dataset keyframe after the symmetry: image, dense depth, sparse depths (re-sorted by pixel) and
    /// intrinsics.
    pub fn sample(self, s: &Sample) -> Result<Sample> {
        let (w, h) = (s.camera.width, s.camera.height);
        let (w2, h2) = self.size(w, h);
        let mut points: Vec<SparsePoint> = s
            .sparse
            .points
            .iter()
            .map(|p| {
                let (row, col) = self.pixel(p.row, p.col, w, h);
                SparsePoint { row, col, depth_m: p.depth_m }
            })
            .collect();
        points.sort_by_key(|p| (p.row, p.col));
        Ok(Sample {
            rgb: RgbImage { width: w2, height: h2, pixels: self.image(&s.rgb.pixels, w, h) },
            camera: self.camera(&s.camera)?,
            depth: DepthImage { width: w2, height: h2, depth_m: self.image(&s.depth.depth_m, w, h) },
            sparse: SparseDepthImage { width: w2, height: h2, points },
            ..s.clone()
        })
    }
}

/// Photometric augmentation ranges (0 switches an operation off).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Photometric {
    /// Brightness offset drawn from [-b, b] (image values in [0, 1]).
    pub brightness: f64,
    /// Contrast factor about the image mean drawn from [1 - c, 1 + c].
    pub contrast: f64,
    /// Gamma exponent drawn log-uniformly from [1 / (1 + g), 1 + g].
    pub gamma: f64,
    /// Saturation factor drawn from [1 - s, 1 + s] (0 = grey).
    pub saturation: f64,
    /// Hue rotation drawn from [-h, h] degrees (in YIQ, luminance kept).
    pub hue_deg: f64,
    /// Probability of a Gaussian blur, its sigma drawn from [0.3, `blur_sigma_max`] px.
    pub blur_p: f64,
    /// Largest blur sigma, pixels.
    pub blur_sigma_max: f64,
    /// Gaussian pixel noise, its sigma drawn from [0, n] (values in [0, 1]).
    pub noise: f64,
    /// Probability of a JPEG re-encoding, its quality drawn from [`jpeg_quality_min`, 95].
    pub jpeg_p: f64,
    /// Lowest JPEG quality.
    pub jpeg_quality_min: u8,
    /// Probability of turning the image grey.
    pub grey_p: f64,
    /// Probability of an unsharp mask (x + a (x - blur(x, 1 px))), its amount a drawn from
    /// [0.3, `sharpen_max`]: real aerial photographs carry 1.4-2 times the fine texture of our renderings
    /// (DESIGN.md "Real data": gradient 90th percentile 0.088-0.092 against 0.044-0.062). Absent from
    /// older checkpoints' records, which read as 0 (off).
    #[serde(default)]
    pub sharpen_p: f64,
    /// Largest unsharp-mask amount.
    #[serde(default = "default_sharpen_max")]
    pub sharpen_max: f64,
}

fn default_sharpen_max() -> f64 {
    1.5
}

impl Photometric {
    /// Nothing changes.
    pub fn none() -> Self {
        Self {
            brightness: 0.0,
            contrast: 0.0,
            gamma: 0.0,
            saturation: 0.0,
            hue_deg: 0.0,
            blur_p: 0.0,
            blur_sigma_max: 1.5,
            noise: 0.0,
            jpeg_p: 0.0,
            jpeg_quality_min: 30,
            grey_p: 0.0,
            sharpen_p: 0.0,
            sharpen_max: default_sharpen_max(),
        }
    }

    /// The transfer preset's ranges: aerial survey cameras differ in exposure, white balance,
    /// compression and sharpness far more than a generator's renderings do.
    pub fn transfer() -> Self {
        Self {
            brightness: 0.15,
            contrast: 0.3,
            gamma: 0.5,
            saturation: 0.5,
            hue_deg: 20.0,
            blur_p: 0.3,
            blur_sigma_max: 1.5,
            noise: 0.03,
            jpeg_p: 0.3,
            jpeg_quality_min: 30,
            grey_p: 0.1,
            sharpen_p: 0.4,
            sharpen_max: default_sharpen_max(),
        }
    }

    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        for (name, v, hi) in [
            ("brightness", self.brightness, 1.0),
            ("contrast", self.contrast, 1.0),
            ("gamma", self.gamma, 4.0),
            ("saturation", self.saturation, 1.0),
            ("hue_deg", self.hue_deg, 180.0),
            ("blur_p", self.blur_p, 1.0),
            ("noise", self.noise, 1.0),
            ("jpeg_p", self.jpeg_p, 1.0),
            ("grey_p", self.grey_p, 1.0),
            ("sharpen_p", self.sharpen_p, 1.0),
        ] {
            if !(v.is_finite() && (0.0..=hi).contains(&v)) {
                return Err(RefineError::bad(name, v, "photometric range out of bounds (brightness, contrast, saturation and probabilities in [0, 1], gamma in [0, 4], hue in [0, 180] degrees)"));
            }
        }
        if !(self.blur_sigma_max.is_finite() && (0.3..=10.0).contains(&self.blur_sigma_max)) {
            return Err(RefineError::bad("blur_sigma_max", self.blur_sigma_max, "must lie in [0.3, 10] px"));
        }
        if !(self.sharpen_max.is_finite() && (0.3..=4.0).contains(&self.sharpen_max)) {
            return Err(RefineError::bad("sharpen_max", self.sharpen_max, "must lie in [0.3, 4]"));
        }
        if !(1..=95).contains(&self.jpeg_quality_min) {
            return Err(RefineError::bad("jpeg_quality_min", self.jpeg_quality_min, "must lie in 1..=95"));
        }
        Ok(())
    }

    /// Applies one draw to `image` (`width x height`).
    pub fn apply(&self, image: &mut RgbImage, rng: &mut ChaCha8Rng) -> Result<()> {
        let (w, h) = (image.width as usize, image.height as usize);
        // Draw everything first, in a fixed order, so that switching one op off leaves the others' draws.
        let brightness = sym(rng, self.brightness);
        let contrast = 1.0 + sym(rng, self.contrast);
        let gamma = (sym(rng, 1.0) * (1.0 + self.gamma).ln()).exp();
        let saturation = 1.0 + sym(rng, self.saturation);
        let hue = sym(rng, self.hue_deg).to_radians();
        let blur = (rng.random::<f64>() < self.blur_p).then(|| rng.random_range(0.3..=self.blur_sigma_max));
        let noise = rng.random::<f64>() * self.noise;
        let jpeg = (rng.random::<f64>() < self.jpeg_p).then(|| rng.random_range(self.jpeg_quality_min..=95));
        let grey = rng.random::<f64>() < self.grey_p;
        let noise_seed: u64 = rng.random();
        // Drawn last, so the earlier operations' draws are those of checkpoints trained without it.
        let sharpen = (rng.random::<f64>() < self.sharpen_p).then(|| rng.random_range(0.3..=self.sharpen_max));

        let tone = brightness != 0.0 || contrast != 1.0 || gamma != 1.0;
        let chroma = saturation != 1.0 || hue != 0.0;
        if !(tone || chroma || grey || blur.is_some() || sharpen.is_some() || noise > 0.0 || jpeg.is_some()) {
            return Ok(());
        }
        let mut px: Vec<[f64; 3]> = image.pixels.iter().map(|p| p.map(|c| c as f64 / 255.0)).collect();
        let mean = px.iter().map(|p| luma(*p)).sum::<f64>() / px.len().max(1) as f64;
        let (cos, sin) = (hue.cos(), hue.sin());
        for p in &mut px {
            let mut q = *p;
            if tone {
                q = q.map(|c| (contrast * (c - mean) + mean + brightness).clamp(0.0, 1.0).powf(gamma));
            }
            if grey {
                q = [luma(q); 3];
            } else if chroma {
                // Saturation and hue in YIQ: scale and rotate the chroma (I, Q), keep the luminance Y.
                let (y, i, qq) = to_yiq(q);
                q = from_yiq((y, saturation * (cos * i - sin * qq), saturation * (sin * i + cos * qq)));
            }
            *p = q.map(|c| c.clamp(0.0, 1.0));
        }
        if let Some(sigma) = blur {
            px = gaussian_blur(&px, w, h, sigma);
        }
        if let Some(amount) = sharpen {
            // After any blur: a softened image sharpened again, as a camera's own processing does.
            let soft = gaussian_blur(&px, w, h, 1.0);
            for (p, s) in px.iter_mut().zip(&soft) {
                for c in 0..3 {
                    p[c] = (p[c] + amount * (p[c] - s[c])).clamp(0.0, 1.0);
                }
            }
        }
        if noise > 0.0 {
            let mut r = ChaCha8Rng::seed_from_u64(noise_seed);
            for p in &mut px {
                for c in p.iter_mut() {
                    *c = (*c + noise * normal(&mut r)).clamp(0.0, 1.0);
                }
            }
        }
        image.pixels = px.iter().map(|p| p.map(|c| (c * 255.0).round().clamp(0.0, 255.0) as u8)).collect();
        if let Some(quality) = jpeg {
            image.pixels = jpeg_round_trip(image, quality)?;
        }
        Ok(())
    }
}

/// Sparse-depth augmentation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SparseAugment {
    /// Fewest sparse depths kept (uniform draw of the count; 0 with `points_max` 0: all kept).
    pub points_min: usize,
    /// Most sparse depths kept (0: the count is not drawn).
    pub points_max: usize,
    /// Probability of a region dropout.
    pub region_dropout_p: f64,
    /// Largest side of the dropped rectangle, as a share of the image side.
    pub region_max_side: f64,
    /// The SfM error is scaled by s drawn from [`noise_scale_min`, `noise_scale_max`].
    pub noise_scale_min: f64,
    /// See `noise_scale_min`.
    pub noise_scale_max: f64,
    /// Probability of a structure dropout: the sparse depths on one raised surface (a roof, found in
    /// the ground truth as a connected patch of nearly equal depth above the frame's median) are removed,
    /// as real SfM loses glass and untextured roofs. The model can then only lift that roof from the
    /// image and the depths around it. 0 (older states): never.
    #[serde(default)]
    pub structure_dropout_p: f64,
}

/// The least height above the frame's median depth of a structure dropout's seed, relative to that
/// depth (2 m at 65 m, 15 m at 500 m).
const STRUCTURE_MIN_RISE: f64 = 0.03;
/// Neighbouring pixels belong to the same surface when their depths differ by less than this share.
const STRUCTURE_STEP: f64 = 0.01;
/// A patch smaller than this share of the image is not a roof; a larger one than the next is ground.
const STRUCTURE_MIN_AREA: f64 = 0.004;
const STRUCTURE_MAX_AREA: f64 = 0.2;

impl SparseAugment {
    /// Nothing changes.
    pub fn none() -> Self {
        Self {
            points_min: 0,
            points_max: 0,
            region_dropout_p: 0.0,
            region_max_side: 0.3,
            noise_scale_min: 1.0,
            noise_scale_max: 1.0,
            structure_dropout_p: 0.0,
        }
    }

    /// The transfer preset: 300 to 2000 points, a dropped region in 30 % of the keyframes, a dropped
    /// roof in 30 %, the error level from half to one and a half times the generator's.
    pub fn transfer() -> Self {
        Self {
            points_min: 300,
            points_max: 2000,
            region_dropout_p: 0.3,
            region_max_side: 0.35,
            noise_scale_min: 0.5,
            noise_scale_max: 1.5,
            structure_dropout_p: 0.3,
        }
    }

    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        if self.points_max > 0 && (self.points_min < crate::train::MIN_SPARSE || self.points_min > self.points_max) {
            return Err(RefineError::bad("points_min", self.points_min, "must be >= 10 and <= points_max"));
        }
        // `contains` and the comparisons are false for NaN and the infinities.
        let side_ok = self.region_max_side > 0.0 && self.region_max_side <= 1.0;
        if !((0.0..=1.0).contains(&self.region_dropout_p) && side_ok) {
            return Err(RefineError::bad("region dropout", self.region_dropout_p, "probability and side must lie in [0, 1]"));
        }
        if !(self.structure_dropout_p.is_finite() && (0.0..=1.0).contains(&self.structure_dropout_p)) {
            return Err(RefineError::bad("structure_dropout_p", self.structure_dropout_p, "must lie in [0, 1]"));
        }
        if !(self.noise_scale_min.is_finite() && self.noise_scale_min >= 0.0 && self.noise_scale_min <= self.noise_scale_max && self.noise_scale_max <= 10.0) {
            return Err(RefineError::bad("noise_scale_min", self.noise_scale_min, "need 0 <= min <= max <= 10"));
        }
        Ok(())
    }

    /// Applies one draw to `sample`'s sparse depths (its dense depth is the ground truth of the scaling).
    pub fn apply(&self, sample: &mut Sample, rng: &mut ChaCha8Rng) {
        let (w, h) = (sample.camera.width as f64, sample.camera.height as f64);
        let count = if self.points_max == 0 { usize::MAX } else { rng.random_range(self.points_min..=self.points_max) };
        let dropout = (rng.random::<f64>() < self.region_dropout_p).then(|| {
            let (sw, sh) = (rng.random_range(0.05..=self.region_max_side) * w, rng.random_range(0.05..=self.region_max_side) * h);
            let (x0, y0) = (rng.random_range(0.0..=(w - sw)), rng.random_range(0.0..=(h - sh)));
            (x0, y0, x0 + sw, y0 + sh)
        });
        let scale = if self.noise_scale_max > self.noise_scale_min {
            rng.random_range(self.noise_scale_min..=self.noise_scale_max)
        } else {
            self.noise_scale_min
        };
        let width = sample.depth.width as usize;
        // Drawn after the other parameters and only when enabled: older configurations draw what they did.
        let roof = (self.structure_dropout_p > 0.0 && rng.random::<f64>() < self.structure_dropout_p)
            .then(|| structure_patch(&sample.depth, &sample.sparse, rng))
            .flatten();
        let mut points: Vec<SparsePoint> = sample
            .sparse
            .points
            .iter()
            .filter(|p| {
                let uv = p.uv();
                dropout.is_none_or(|(x0, y0, x1, y1)| !(uv.x >= x0 && uv.x < x1 && uv.y >= y0 && uv.y < y1))
                    && roof.as_ref().is_none_or(|r| !r[p.row as usize * width + p.col as usize])
            })
            .map(|p| {
                let gt = sample.depth.depth_m[p.row as usize * width + p.col as usize];
                let depth_m = if gt > 0.0 { gt + scale * (p.depth_m - gt) } else { p.depth_m };
                // A scaled error never takes a depth through the camera.
                SparsePoint { depth_m: if depth_m > 0.05 * p.depth_m { depth_m } else { p.depth_m }, ..*p }
            })
            .collect();
        if count < points.len() {
            // A uniform subset: partial Fisher-Yates, then back to pixel order.
            for i in 0..count {
                let j = rng.random_range(i..points.len());
                points.swap(i, j);
            }
            points.truncate(count);
            points.sort_by_key(|p| (p.row, p.col));
        }
        sample.sparse.points = points;
    }
}

/// The raised surface under a randomly chosen sparse depth, as a pixel mask: the 4-connected patch of
/// ground-truth depths that each differ from a neighbour by less than `STRUCTURE_STEP`, grown from a
/// sparse depth whose true depth lies at least `STRUCTURE_MIN_RISE` above the frame's median. `None`
/// when no sparse depth is that high or the patch is too small (clutter) or too large (terrain).
pub fn structure_patch(depth: &DepthImage, sparse: &SparseDepthImage, rng: &mut ChaCha8Rng) -> Option<Vec<bool>> {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let depth = &depth.depth_m;
    let mut valid: Vec<f64> = depth.iter().copied().filter(|d| *d > 0.0).collect();
    if valid.len() < w * h / 2 {
        return None;
    }
    let mid = valid.len() / 2;
    let median = *valid.select_nth_unstable_by(mid, f64::total_cmp).1;
    let high: Vec<usize> = sparse
        .points
        .iter()
        .map(|p| p.row as usize * w + p.col as usize)
        .filter(|&i| depth[i] > 0.0 && depth[i] < median * (1.0 - STRUCTURE_MIN_RISE))
        .collect();
    if high.is_empty() {
        return None;
    }
    let seed = high[rng.random_range(0..high.len())];
    let max_area = (STRUCTURE_MAX_AREA * (w * h) as f64) as usize;
    let mut mask = vec![false; w * h];
    let mut stack = vec![seed];
    mask[seed] = true;
    let mut area = 0usize;
    while let Some(i) = stack.pop() {
        area += 1;
        if area > max_area {
            return None;
        }
        let (r, c) = (i / w, i % w);
        let d = depth[i];
        let neighbours = [(r > 0).then(|| i - w), (r + 1 < h).then(|| i + w), (c > 0).then(|| i - 1), (c + 1 < w).then(|| i + 1)];
        for j in neighbours.into_iter().flatten() {
            if !mask[j] && depth[j] > 0.0 && (depth[j] - d).abs() < STRUCTURE_STEP * d {
                mask[j] = true;
                stack.push(j);
            }
        }
    }
    (area as f64 >= STRUCTURE_MIN_AREA * (w * h) as f64).then_some(mask)
}

/// `sparse` without its depths on one raised surface ([`structure_patch`], up to eight draws from
/// `seed`); `None` when none is found. What `terramesh bench --drop-roofs` scores.
pub fn without_a_roof(depth: &DepthImage, sparse: &SparseDepthImage, seed: u64) -> Option<SparseDepthImage> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let roof = (0..8).find_map(|_| structure_patch(depth, sparse, &mut rng))?;
    let w = depth.width as usize;
    let points = sparse.points.iter().filter(|p| !roof[p.row as usize * w + p.col as usize]).copied().collect();
    Some(SparseDepthImage { points, ..sparse.clone() })
}

/// Everything drawn per training keyframe.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AugmentConfig {
    /// Whether training keyframes are augmented at all (validation never is).
    pub enabled: bool,
    /// Draw one of the eight pixel-grid symmetries (else none).
    pub symmetries: bool,
    /// The photometric ranges.
    pub photometric: Photometric,
    /// The sparse-depth ranges.
    pub sparse: SparseAugment,
}

impl Default for AugmentConfig {
    /// Off (older training states and presets: no augmentation).
    fn default() -> Self {
        Self { enabled: false, symmetries: false, photometric: Photometric::none(), sparse: SparseAugment::none() }
    }
}

impl AugmentConfig {
    /// The transfer preset's augmentation: all of it.
    pub fn transfer() -> Self {
        Self { enabled: true, symmetries: true, photometric: Photometric::transfer(), sparse: SparseAugment::transfer() }
    }

    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        self.photometric.validate()?;
        self.sparse.validate()
    }

    /// One augmented copy of `sample`, drawn from `seed`.
    pub fn apply(&self, sample: &Sample, seed: u64) -> Result<Sample> {
        if !self.enabled {
            return Ok(sample.clone());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let k: u8 = rng.random_range(0..8);
        let symmetry = if self.symmetries { Symmetry { mirror: k >= 4, quarter_turns: k % 4 } } else { Symmetry::default() };
        let mut out = if symmetry == Symmetry::default() { sample.clone() } else { symmetry.sample(sample)? };
        self.sparse.apply(&mut out, &mut rng);
        self.photometric.apply(&mut out.rgb, &mut rng)?;
        Ok(out)
    }
}

fn sym(rng: &mut ChaCha8Rng, a: f64) -> f64 {
    if a > 0.0 { rng.random_range(-a..=a) } else { 0.0 }
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller.
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn luma(p: [f64; 3]) -> f64 {
    0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]
}

/// RGB to YIQ (rows Y, I, Q; Y is [`luma`], I and Q sum to zero on grey).
const YIQ: [[f64; 3]; 3] = [[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]];

fn to_yiq(p: [f64; 3]) -> (f64, f64, f64) {
    let row = |r: [f64; 3]| r[0] * p[0] + r[1] * p[1] + r[2] * p[2];
    (row(YIQ[0]), row(YIQ[1]), row(YIQ[2]))
}

/// The exact inverse of [`to_yiq`] (the matrix inverted, not the rounded textbook inverse).
fn from_yiq((y, i, q): (f64, f64, f64)) -> [f64; 3] {
    static INVERSE: std::sync::LazyLock<DMat3> =
        std::sync::LazyLock::new(|| DMat3::from_cols_array_2d(&YIQ).transpose().inverse());
    (*INVERSE * DVec3::new(y, i, q)).to_array()
}

/// Separable Gaussian blur, edges clamped.
fn gaussian_blur(px: &[[f64; 3]], w: usize, h: usize, sigma: f64) -> Vec<[f64; 3]> {
    let r = (2.5 * sigma).ceil() as isize;
    let kernel: Vec<f64> = (-r..=r).map(|d| (-(d * d) as f64 / (2.0 * sigma * sigma)).exp()).collect();
    let total: f64 = kernel.iter().sum();
    let kernel: Vec<f64> = kernel.iter().map(|k| k / total).collect();
    let pass = |src: &[[f64; 3]], horizontal: bool| -> Vec<[f64; 3]> {
        let mut out = vec![[0.0; 3]; src.len()];
        for y in 0..h {
            for x in 0..w {
                let mut acc = [0.0; 3];
                for (t, k) in kernel.iter().enumerate() {
                    let d = t as isize - r;
                    let (xx, yy) = if horizontal {
                        ((x as isize + d).clamp(0, w as isize - 1) as usize, y)
                    } else {
                        (x, (y as isize + d).clamp(0, h as isize - 1) as usize)
                    };
                    let s = src[yy * w + xx];
                    for c in 0..3 {
                        acc[c] += k * s[c];
                    }
                }
                out[y * w + x] = acc;
            }
        }
        out
    };
    pass(&pass(px, true), false)
}

/// Encodes `image` as a JPEG of `quality` and decodes it again.
fn jpeg_round_trip(image: &RgbImage, quality: u8) -> Result<Vec<[u8; 3]>> {
    let bytes: Vec<u8> = image.pixels.iter().flatten().copied().collect();
    let mut buf = Vec::new();
    let jpeg_err = |e: image::ImageError| RefineError::BadInput(format!("JPEG augmentation: {e}"));
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, quality)
        .encode(&bytes, image.width, image.height, image::ExtendedColorType::Rgb8)
        .map_err(jpeg_err)?;
    let decoded = image::load_from_memory_with_format(&buf, image::ImageFormat::Jpeg).map_err(jpeg_err)?.to_rgb8();
    Ok(decoded.pixels().map(|p| p.0).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use terramesh_mesh::{GridMesh, Pose, TriMesh};

    fn camera(w: u32, h: u32) -> Camera {
        // An off-centre principal point and fx != fy, so that a wrong convention shows.
        Camera::new(90.0, 110.0, 0.43 * w as f64, 0.58 * h as f64, w, h).unwrap()
    }

    /// A bumpy surface in front of the camera, as a lifted grid mesh.
    fn surface(camera: &Camera) -> TriMesh {
        let g = GridMesh::new(13, camera.width, camera.height).unwrap();
        let d: Vec<f64> = (0..169).map(|i| 60.0 + 4.0 * ((i % 13) as f64 * 0.7).sin() + 3.0 * ((i / 13) as f64 * 0.9).cos()).collect();
        g.lift(camera, &d).unwrap()
    }

    fn moved(mesh: &TriMesh, s: Symmetry) -> TriMesh {
        let mut faces = mesh.faces.clone();
        if s.reverses() {
            for f in &mut faces {
                f.swap(1, 2);
            }
        }
        TriMesh::new(mesh.vertices.iter().map(|&v| s.point(v)).collect(), faces).unwrap()
    }

    fn sample(w: u32, h: u32) -> Sample {
        let cam = camera(w, h);
        let depth = terramesh_render::render_depth(&surface(&cam), &cam).unwrap();
        let pixels = (0..w * h).map(|i| [(i % 251) as u8, (i * 7 % 256) as u8, (i / w * 3 % 256) as u8]).collect();
        let points = (0..w * h)
            .step_by(37)
            .map(|i| SparsePoint { row: i / w, col: i % w, depth_m: depth[i as usize] * 1.01 })
            .collect();
        Sample {
            split: "train".into(),
            sequence: "s".into(),
            frame_id: "0000".into(),
            rgb: RgbImage { width: w, height: h, pixels },
            camera: cam,
            world_from_camera: Pose::IDENTITY,
            depth: DepthImage { width: w, height: h, depth_m: depth },
            sparse: SparseDepthImage { width: w, height: h, points },
            n_requested: 1000,
            noisy: true,
        }
    }

    #[test]
    fn a_moved_mesh_renders_the_moved_ground_truth() {
        let (w, h) = (48, 36);
        let cam = camera(w, h);
        let mesh = surface(&cam);
        let depth = terramesh_render::render_depth(&mesh, &cam).unwrap();
        for s in Symmetry::all() {
            let cam2 = s.camera(&cam).unwrap();
            let rendered = terramesh_render::render_depth(&moved(&mesh, s), &cam2).unwrap();
            let expected = s.image(&depth, w, h);
            let worst = rendered.iter().zip(&expected).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(worst < 1e-9, "{s:?}: rendered depth differs from the moved depth by {worst} m");
            // The projection of a moved point is the moved pixel centre.
            let p = cam.unproject(Camera::pixel_center(5, 7), 61.0);
            let (r, c) = s.pixel(5, 7, w, h);
            let uv = cam2.project(s.point(p)).unwrap();
            assert!((uv - Camera::pixel_center(r as usize, c as usize)).length() < 1e-9, "{s:?}: {uv}");
        }
    }

    #[test]
    fn losses_do_not_change_under_a_symmetry() {
        let (w, h) = (40, 32);
        let s0 = sample(w, h);
        // A mesh that is not the truth: the surface pushed 3 % back and tilted.
        let mesh = surface(&s0.camera);
        let mesh = TriMesh::new(mesh.vertices.iter().map(|v| *v * (1.03 + 0.001 * v.x)).collect(), mesh.faces.clone()).unwrap();
        let l2 = terramesh_loss::l2(&mesh, &s0.camera, &s0.depth.depth_m).unwrap();
        let opts = terramesh_loss::PseudoGtOptions::default();
        let target = terramesh_loss::PointCloud::from_depth(&s0.depth.depth_m, &s0.camera, &opts).unwrap();
        let l3 = terramesh_loss::l3(&mesh, &target, &terramesh_loss::L3Options::default()).unwrap();
        for s in Symmetry::all() {
            let s1 = s.sample(&s0).unwrap();
            let m1 = moved(&mesh, s);
            let l2b = terramesh_loss::l2(&m1, &s1.camera, &s1.depth.depth_m).unwrap();
            assert!((l2.value - l2b.value).abs() < 1e-9 * l2.value, "{s:?}: l2 {} vs {}", l2.value, l2b.value);
            assert_eq!(l2.coverage, l2b.coverage);
            let t1 = terramesh_loss::PointCloud::from_depth(&s1.depth.depth_m, &s1.camera, &opts).unwrap();
            let l3b = terramesh_loss::l3(&m1, &t1, &terramesh_loss::L3Options::default()).unwrap();
            // l3 samples both surfaces at random: equal in distribution, close in value.
            assert!((l3.value - l3b.value).abs() < 0.05 * l3.value, "{s:?}: l3 {} vs {}", l3.value, l3b.value);
            // The sparse depths sit where the moved depth image has the same values.
            for p in &s1.sparse.points {
                let gt = s1.depth.depth_m[(p.row * s1.camera.width + p.col) as usize];
                assert!((p.depth_m - 1.01 * gt).abs() < 1e-9, "{s:?}");
            }
            assert!(s1.sparse.points.windows(2).all(|p| (p[0].row, p[0].col) < (p[1].row, p[1].col)));
        }
    }

    #[test]
    fn symmetries_compose_to_the_identity() {
        let s0 = sample(20, 14);
        let quarter = Symmetry { mirror: false, quarter_turns: 1 };
        let mut s = s0.clone();
        for _ in 0..4 {
            s = quarter.sample(&s).unwrap();
        }
        assert_eq!(s, s0);
        let mirror = Symmetry { mirror: true, quarter_turns: 0 };
        assert_eq!(mirror.sample(&mirror.sample(&s0).unwrap()).unwrap(), s0);
        let c = quarter.camera(&s0.camera).unwrap();
        assert_eq!((c.width, c.height, c.fx, c.fy), (14, 20, s0.camera.fy, s0.camera.fx));
        assert_eq!((c.cx, c.cy), (14.0 - s0.camera.cy, s0.camera.cx));
    }

    #[test]
    fn photometric_ops_keep_ranges_and_do_what_they_say() {
        let s0 = sample(32, 32);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        // Nothing drawn: the image is unchanged.
        let mut img = s0.rgb.clone();
        Photometric::none().apply(&mut img, &mut rng).unwrap();
        assert_eq!(img, s0.rgb);
        let mean = |img: &RgbImage| img.pixels.iter().map(|p| luma(p.map(|c| c as f64))).sum::<f64>() / img.pixels.len() as f64;
        // Brightness only, at its largest: the mean moves by at most b * 255 and the values stay in range.
        let bright = Photometric { brightness: 0.2, ..Photometric::none() };
        for seed in 0..8 {
            let mut img = s0.rgb.clone();
            bright.apply(&mut img, &mut ChaCha8Rng::seed_from_u64(seed)).unwrap();
            assert!((mean(&img) - mean(&s0.rgb)).abs() <= 0.2 * 255.0 + 1.0);
        }
        // Grey: all channels equal (up to the rounding of YIQ).
        let mut img = s0.rgb.clone();
        Photometric { grey_p: 1.0, ..Photometric::none() }.apply(&mut img, &mut rng).unwrap();
        assert!(img.pixels.iter().all(|p| p[0].abs_diff(p[1]) <= 1 && p[1].abs_diff(p[2]) <= 1), "{:?}", &img.pixels[..4]);
        // Hue keeps the luminance where nothing clips.
        let mid = RgbImage { width: 8, height: 8, pixels: vec![[120, 110, 100]; 64] };
        let mut img = mid.clone();
        Photometric { hue_deg: 30.0, ..Photometric::none() }.apply(&mut img, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
        assert!((mean(&img) - mean(&mid)).abs() < 1.0);
        // Blur of a constant image is the image; JPEG keeps it close.
        let mut img = mid.clone();
        Photometric { blur_p: 1.0, jpeg_p: 1.0, ..Photometric::none() }.apply(&mut img, &mut rng).unwrap();
        assert!(img.pixels.iter().all(|p| p.iter().zip([120u8, 110, 100]).all(|(a, b)| a.abs_diff(b) <= 3)), "{:?}", img.pixels[0]);
        // Sharpening leaves a constant image alone and adds fine texture to a textured one: the mean
        // absolute difference between neighbours grows by about 1 + a times the part a 1 px blur removes.
        let mut img = mid.clone();
        Photometric { sharpen_p: 1.0, ..Photometric::none() }.apply(&mut img, &mut rng).unwrap();
        assert_eq!(img, mid);
        let texture = |img: &RgbImage| {
            let (w, y) = (img.width as usize, |p: [u8; 3]| luma(p.map(|c| c as f64)));
            let steps = img.pixels.windows(2).enumerate().filter(|(i, _)| (i + 1) % w != 0);
            steps.map(|(_, p)| (y(p[1]) - y(p[0])).abs()).sum::<f64>()
        };
        let wave = |i: usize| (100.0 + 40.0 * ((i % 32) as f64 * 0.7).sin() * ((i / 32) as f64 * 0.5).cos()) as u8;
        let soft = RgbImage { width: 32, height: 32, pixels: (0..32 * 32).map(|i| [wave(i); 3]).collect() };
        let strong = Photometric { sharpen_p: 1.0, sharpen_max: 1.5, ..Photometric::none() };
        for seed in 0..4 {
            let mut img = soft.clone();
            strong.apply(&mut img, &mut ChaCha8Rng::seed_from_u64(seed)).unwrap();
            let gain = texture(&img) / texture(&soft);
            assert!(gain > 1.05 && gain < 3.0, "texture x {gain}");
        }
        assert!(Photometric { sharpen_max: 0.1, ..Photometric::none() }.validate().is_err());
        // A record without the sharpening fields (older checkpoints) reads as sharpening off.
        let mut old = serde_json::to_value(Photometric::transfer()).unwrap();
        old.as_object_mut().unwrap().retain(|k, _| !k.starts_with("sharpen"));
        let read: Photometric = serde_json::from_value(old).unwrap();
        assert_eq!(read, Photometric { sharpen_p: 0.0, ..Photometric::transfer() });
        // Everything at once: the right size, deterministic per seed.
        let all = Photometric::transfer();
        let (mut a, mut b) = (s0.rgb.clone(), s0.rgb.clone());
        all.apply(&mut a, &mut ChaCha8Rng::seed_from_u64(9)).unwrap();
        all.apply(&mut b, &mut ChaCha8Rng::seed_from_u64(9)).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.pixels.len(), s0.rgb.pixels.len());
        assert_ne!(a, s0.rgb);
        assert!(Photometric { gamma: -1.0, ..Photometric::none() }.validate().is_err());
    }

    #[test]
    fn sparse_augmentation_draws_counts_drops_regions_and_scales_the_error() {
        let s0 = sample(64, 64);
        let n0 = s0.sparse.points.len();
        assert!(n0 > 100);
        let aug = SparseAugment { points_min: 20, points_max: 60, ..SparseAugment::transfer() };
        aug.validate().unwrap();
        for seed in 0..10 {
            let mut s = s0.clone();
            aug.apply(&mut s, &mut ChaCha8Rng::seed_from_u64(seed));
            assert!((10..=60).contains(&s.sparse.points.len()), "{}", s.sparse.points.len());
            assert!(s.sparse.points.windows(2).all(|p| (p[0].row, p[0].col) < (p[1].row, p[1].col)));
        }
        // The error scaled to zero gives the ground truth.
        let exact = SparseAugment { noise_scale_min: 0.0, noise_scale_max: 0.0, region_dropout_p: 0.0, ..SparseAugment::none() };
        let mut s = s0.clone();
        exact.apply(&mut s, &mut ChaCha8Rng::seed_from_u64(0));
        assert_eq!(s.sparse.points.len(), n0);
        for p in &s.sparse.points {
            assert!((p.depth_m - s.depth.depth_m[(p.row * 64 + p.col) as usize]).abs() < 1e-9);
        }
        // A certain region dropout leaves an empty rectangle.
        let drop = SparseAugment { region_dropout_p: 1.0, region_max_side: 0.5, ..SparseAugment::none() };
        let mut s = s0.clone();
        drop.apply(&mut s, &mut ChaCha8Rng::seed_from_u64(5));
        assert!(s.sparse.points.len() < n0);
        assert!(SparseAugment { points_min: 5, ..SparseAugment::transfer() }.validate().is_err());
    }

    /// A flat roof 20 m above flat ground: the structure dropout removes exactly the sparse depths on the
    /// roof, and finds nothing to remove on bare ground.
    #[test]
    fn structure_dropout_removes_the_points_on_one_roof() {
        let mut s = sample(64, 64);
        let on_roof = |row: u32, col: u32| (20..40).contains(&row) && (10..34).contains(&col);
        for r in 0..64 {
            for c in 0..64 {
                s.depth.depth_m[(r * 64 + c) as usize] = if on_roof(r, c) { 40.0 } else { 60.0 + 0.01 * c as f64 };
            }
        }
        for p in &mut s.sparse.points {
            p.depth_m = s.depth.depth_m[(p.row * 64 + p.col) as usize];
        }
        let roof_points = s.sparse.points.iter().filter(|p| on_roof(p.row, p.col)).count();
        assert!(roof_points > 5);
        let aug = SparseAugment { structure_dropout_p: 1.0, ..SparseAugment::none() };
        aug.validate().unwrap();
        for seed in 0..5 {
            let mut t = s.clone();
            aug.apply(&mut t, &mut ChaCha8Rng::seed_from_u64(seed));
            assert_eq!(t.sparse.points.len(), s.sparse.points.len() - roof_points, "seed {seed}");
            assert!(t.sparse.points.iter().all(|p| !on_roof(p.row, p.col)));
        }
        // No raised surface: nothing dropped.
        let mut flat = s.clone();
        flat.depth.depth_m.iter_mut().enumerate().for_each(|(i, d)| *d = 60.0 + 0.01 * (i % 64) as f64);
        let n = flat.sparse.points.len();
        aug.apply(&mut flat, &mut ChaCha8Rng::seed_from_u64(1));
        assert_eq!(flat.sparse.points.len(), n);
        assert!(SparseAugment { structure_dropout_p: 1.5, ..SparseAugment::none() }.validate().is_err());
    }

    #[test]
    fn augmentation_is_deterministic_per_seed_and_off_by_default() {
        let s0 = sample(24, 24);
        assert_eq!(AugmentConfig::default().apply(&s0, 3).unwrap(), s0);
        let aug = AugmentConfig { sparse: SparseAugment { points_min: 10, points_max: 12, ..SparseAugment::transfer() }, ..AugmentConfig::transfer() };
        aug.validate().unwrap();
        assert_eq!(aug.apply(&s0, 7).unwrap(), aug.apply(&s0, 7).unwrap());
        let shapes: std::collections::BTreeSet<(u32, u32)> =
            (0..40).map(|seed| { let s = aug.apply(&s0, seed).unwrap(); (s.camera.cx.to_bits() as u32, s.sparse.points.len() as u32) }).collect();
        assert!(shapes.len() > 4, "different seeds draw different samples");
    }
}
