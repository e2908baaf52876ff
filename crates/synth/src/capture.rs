//! The capture model: what a real drone camera and a photogrammetric pipeline do to a clean rendering.
//!
//! - Sensor ([`CaptureSpec`]): per-image exposure and white-balance jitter, vignetting, slight defocus
//!   and motion blur, shot and read noise, and a JPEG round trip. The same degraded images are stored
//!   in `Images/` and given to structure from motion.
//! - Photogrammetric holes ([`HoleSpec`]): a real SensatUrban-derived keyframe is a render of a
//!   photogrammetric point cloud, so it has no surface where the reconstruction had none — steep
//!   facades seen from above, the ragged edges of tree canopies, scattered dropouts. Such pixels are
//!   black in RGB and 0 in depth, always both. Dropouts are a field over the world (not over the
//!   image), so a hole stays where it is from one view to the next, as a hole in a point cloud does.
//!
//! Every random choice takes a seed: a frame's jitter and noise come from its frame seed, the holes
//! from the world seed.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use terramesh_mesh::glam::DVec2;
use terramesh_mesh::{Camera, Pose};

use terramesh_data::image_io::{DepthImage, RgbImage};
use crate::noise::{derive_seed, fbm2, hash3, unit};
use crate::render::RenderedFrame;
use crate::world::Surface;
use crate::{SynthError, Result};

/// Sensor and encoding degradations of one image.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CaptureSpec {
    /// Standard deviation of the per-image exposure, stops (log2 of the gain).
    pub exposure_jitter_stops: f64,
    /// Standard deviation of the per-channel white-balance gain (relative).
    pub white_balance_jitter: f64,
    /// Darkening at the image corners (cos^4-like falloff reaching `1 - vignetting` there).
    pub vignetting: f64,
    /// Gaussian defocus blur, standard deviation in pixels of the keyframe.
    pub defocus_blur_px: f64,
    /// Longest motion-blur streak, pixels of the keyframe (each image draws a length up to this and
    /// a direction).
    pub motion_blur_px: f64,
    /// Shot noise: standard deviation sqrt(v) * this for a linear intensity v in [0, 1].
    pub shot_noise: f64,
    /// Read noise: standard deviation in linear intensity.
    pub read_noise: f64,
    /// JPEG quality of the round trip (`None` keeps the lossless rendering).
    pub jpeg_quality: Option<u8>,
    /// Wind: standard deviation of each tree's foliage displacement between exposures, metres (see
    /// [`crate::render::SceneMotion`]).
    #[serde(default)]
    pub canopy_sway_m: f64,
    /// Photogrammetric holes (`None`: every pixel has a surface).
    pub holes: Option<HoleSpec>,
}

/// Where a photogrammetric render has no surface.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HoleSpec {
    /// Scattered dropouts: a world-fixed fractal field thresholded so that about this fraction of the
    /// ground is missing.
    pub dropout_fraction: f64,
    /// Size of a dropout blob, metres.
    pub dropout_scale_m: f64,
    /// This share of every facade is missing, in blobs of about a metre (facades are seen obliquely by
    /// a nadir camera and reconstructed sparsely).
    pub facade_hole_probability: f64,
    /// A canopy pixel next to a depth jump of more than this (metres) is a hole candidate.
    pub canopy_edge_jump_m: f64,
    /// ... within this many keyframe pixels of the jump.
    pub canopy_edge_px: f64,
    /// ... with this probability.
    pub canopy_edge_probability: f64,
    /// This share of still water is missing, in blobs of a few metres (feature matching finds almost
    /// nothing on it, so a photogrammetric mesh has little surface there).
    #[serde(default)]
    pub water_hole_probability: f64,
}

impl CaptureSpec {
    /// A clean capture: the rendering as it is.
    pub fn clean() -> Self {
        Self {
            exposure_jitter_stops: 0.0,
            white_balance_jitter: 0.0,
            vignetting: 0.0,
            defocus_blur_px: 0.0,
            motion_blur_px: 0.0,
            shot_noise: 0.0,
            read_noise: 0.0,
            jpeg_quality: None,
            canopy_sway_m: 0.0,
            holes: None,
        }
    }

    /// A small drone camera on a breezy day: a third of a stop of exposure jitter, 3 % white balance,
    /// 25 % vignetting, slight blur (0.4 px defocus, motion streaks up to 1 px), visible noise, JPEG at 90, foliage moving by 0.4 m between
    /// exposures, and photogrammetric holes.
    pub fn drone() -> Self {
        Self {
            exposure_jitter_stops: 0.3,
            white_balance_jitter: 0.03,
            vignetting: 0.25,
            defocus_blur_px: 0.4,
            motion_blur_px: 1.0,
            shot_noise: 0.03,
            read_noise: 0.004,
            jpeg_quality: Some(90),
            canopy_sway_m: 0.4,
            holes: Some(HoleSpec::photogrammetric()),
        }
    }

    /// Whether it changes anything.
    pub fn is_clean(&self) -> bool {
        *self == Self::clean()
    }

    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        let nonneg = [
            ("exposure_jitter_stops", self.exposure_jitter_stops, 2.0),
            ("white_balance_jitter", self.white_balance_jitter, 0.5),
            ("vignetting", self.vignetting, 0.9),
            ("defocus_blur_px", self.defocus_blur_px, 3.0),
            ("motion_blur_px", self.motion_blur_px, 6.0),
            ("shot_noise", self.shot_noise, 0.5),
            ("read_noise", self.read_noise, 0.2),
            ("canopy_sway_m", self.canopy_sway_m, 5.0),
        ];
        for (name, v, max) in nonneg {
            if !(v >= 0.0 && v <= max) {
                return Err(SynthError::bad_parameter(name, v, "capture parameter out of its range [0, max]"));
            }
        }
        if let Some(q) = self.jpeg_quality
            && !(1..=100).contains(&q)
        {
            return Err(SynthError::bad_parameter("jpeg_quality", q, "must be in 1..=100"));
        }
        if let Some(h) = &self.holes {
            for (name, v) in [
                ("dropout_fraction", h.dropout_fraction),
                ("facade_hole_probability", h.facade_hole_probability),
                ("canopy_edge_probability", h.canopy_edge_probability),
                ("water_hole_probability", h.water_hole_probability),
            ] {
                if !(0.0..=1.0).contains(&v) {
                    return Err(SynthError::bad_parameter(name, v, "must be a probability in [0, 1]"));
                }
            }
            if !(h.dropout_scale_m > 0.0 && h.canopy_edge_jump_m > 0.0 && h.canopy_edge_px >= 0.0 && h.canopy_edge_px <= 8.0) {
                return Err(SynthError::bad_parameter("holes", format!("{h:?}"), "needs scale and jump > 0 and edge width in [0, 8] px"));
            }
        }
        Ok(())
    }
}

impl HoleSpec {
    /// Tuned to about 5 % of the pixels of a SensatUrban-like keyframe, as the real one has.
    pub fn photogrammetric() -> Self {
        Self {
            dropout_fraction: 0.015,
            dropout_scale_m: 4.0,
            facade_hole_probability: 0.5,
            canopy_edge_jump_m: 1.5,
            canopy_edge_px: 2.0,
            canopy_edge_probability: 0.6,
            water_hole_probability: 0.3,
        }
    }
}

/// Seeds of one frame's capture.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CaptureSeeds {
    /// Per-image jitter, blur direction and noise.
    pub frame: u64,
    /// The world-fixed hole field (the same for every frame of a sequence).
    pub world: u64,
}

/// A captured keyframe.
#[derive(Clone, Debug, PartialEq)]
pub struct Captured {
    /// Degraded RGB, black at holes.
    pub rgb: RgbImage,
    /// Depth, 0 at holes.
    pub depth: DepthImage,
    /// Pixels made holes (beyond those that saw nothing).
    pub holes: usize,
}

/// Applies `spec` to `frame`, rendered by `camera` at `world_from_camera`. `pixel_scale` is how many
/// of this image's pixels make one keyframe pixel (SfM's sharper renderings: 2), so blur and hole widths
/// stay the same on the ground; the per-image draws depend only on `seeds`, so a keyframe and its sharper
/// SfM rendering get the same exposure, white balance and blur direction.
pub fn capture(
    spec: &CaptureSpec,
    frame: &RenderedFrame,
    camera: &Camera,
    world_from_camera: &Pose,
    pixel_scale: f64,
    seeds: CaptureSeeds,
) -> Result<Captured> {
    spec.validate()?;
    let (w, h) = (frame.rgb.width as usize, frame.rgb.height as usize);
    let mut depth = frame.depth.clone();
    let hole_mask = match &spec.holes {
        Some(hs) => hole_mask(hs, frame, camera, world_from_camera, pixel_scale, seeds.world),
        None => vec![false; w * h],
    };
    if spec.is_clean() {
        return Ok(Captured { rgb: frame.rgb.clone(), depth, holes: 0 });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seeds.frame, 1));
    let gain = (gaussian(&mut rng) * spec.exposure_jitter_stops).exp2();
    let wb = [0, 1, 2].map(|_| (1.0 + gaussian(&mut rng) * spec.white_balance_jitter).max(0.5));
    let streak = rng.random::<f64>() * spec.motion_blur_px * pixel_scale;
    let angle = rng.random::<f64>() * std::f64::consts::PI;
    let kernel = blur_kernel(spec.defocus_blur_px * pixel_scale, streak, angle);

    // Linear light, with exposure, white balance and vignetting.
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let r_corner2 = cx * cx + cy * cy;
    let mut linear: Vec<[f64; 3]> = frame
        .rgb
        .pixels
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let (x, y) = ((i % w) as f64 + 0.5 - cx, (i / w) as f64 + 0.5 - cy);
            let v = 1.0 - spec.vignetting * (x * x + y * y) / r_corner2;
            let g = gain * v;
            [0, 1, 2].map(|c| decode_srgb(p[c]) * g * wb[c])
        })
        .collect();
    if kernel.len() > 1 {
        linear = convolve(&linear, w, h, &kernel);
    }
    let mut noise_rng = ChaCha8Rng::seed_from_u64(derive_seed(seeds.frame, 2));
    let mut pixels: Vec<[u8; 3]> = linear
        .iter()
        .map(|l| {
            l.map(|v| {
                let v = v.max(0.0);
                let sigma = (spec.shot_noise * spec.shot_noise * v + spec.read_noise * spec.read_noise).sqrt();
                encode_srgb(v + sigma * gaussian(&mut noise_rng))
            })
        })
        .collect();
    if let Some(q) = spec.jpeg_quality {
        pixels = jpeg_round_trip(&pixels, w as u32, h as u32, q)?;
    }
    // Holes are exactly black; every other pixel is kept off pure black so the two always agree.
    let mut holes = 0;
    for i in 0..w * h {
        let no_surface = hole_mask[i] || depth.depth_m[i] <= 0.0;
        if no_surface {
            if depth.depth_m[i] > 0.0 {
                holes += 1;
            }
            pixels[i] = [0, 0, 0];
            depth.depth_m[i] = 0.0;
        } else if pixels[i] == [0, 0, 0] {
            pixels[i] = [1, 1, 1];
        }
    }
    Ok(Captured { rgb: RgbImage::new(w as u32, h as u32, pixels)?, depth, holes })
}

/// Which pixels of `frame` a photogrammetric capture would have no surface for.
fn hole_mask(spec: &HoleSpec, frame: &RenderedFrame, camera: &Camera, world_from_camera: &Pose, pixel_scale: f64, seed: u64) -> Vec<bool> {
    let (w, h) = (frame.depth.width as usize, frame.depth.height as usize);
    let d = &frame.depth.depth_m;
    // Threshold of the dropout field for the wanted fraction: fbm2 is roughly Gaussian around 0 with
    // a standard deviation near 0.25; the quantile is taken empirically on a fixed set of samples.
    let field_seed = derive_seed(seed, 77);
    let threshold = dropout_threshold(field_seed, 3, spec.dropout_fraction);
    // The value below which the facade field lies for the wanted share of a wall.
    let facade_threshold = dropout_threshold(derive_seed(seed, 78), 2, spec.facade_hole_probability);
    let water_threshold = dropout_threshold(derive_seed(seed, 79), 2, spec.water_hole_probability);
    let jump_px = (spec.canopy_edge_px * pixel_scale).ceil() as i64;
    let mut mask = vec![false; w * h];
    for i in 0..w * h {
        if d[i] <= 0.0 {
            continue;
        }
        let (row, col) = (i / w, i % w);
        let uv = Camera::pixel_center(row, col);
        let p = world_from_camera.transform_point(camera.ray(uv) * d[i]);
        let key = |salt: i64| unit(hash3(seed, (p.x * 10.0).floor() as i64, (p.y * 10.0).floor() as i64, salt + (p.z * 10.0).floor() as i64 * 7));
        let hole = match frame.surfaces[i] {
            Some(Surface::Wall(_)) => {
                // Blobs of about a metre on the facade (its horizontal position and height).
                let q = DVec2::new(p.x + p.y, p.z) / 1.2;
                fbm2(derive_seed(seed, 78), q, 2, 2.0, 0.5) > facade_threshold
            }
            Some(Surface::Water) => fbm2(derive_seed(seed, 79), DVec2::new(p.x, p.y) / 3.0, 2, 2.0, 0.5) > water_threshold,
            Some(Surface::Canopy(_)) => {
                let mut edge = false;
                'search: for dr in -jump_px..=jump_px {
                    for dc in -jump_px..=jump_px {
                        let (r, c) = (row as i64 + dr, col as i64 + dc);
                        if r < 0 || c < 0 || r >= h as i64 || c >= w as i64 {
                            continue;
                        }
                        let o = d[r as usize * w + c as usize];
                        if o <= 0.0 || o - d[i] > spec.canopy_edge_jump_m {
                            edge = true;
                            break 'search;
                        }
                    }
                }
                edge && key(2) < spec.canopy_edge_probability
            }
            _ => false,
        };
        mask[i] = hole || fbm2(field_seed, DVec2::new(p.x, p.y) / spec.dropout_scale_m, 3, 2.0, 0.5) > threshold;
    }
    mask
}

/// The value of a fractal field of `octaves` exceeded by `fraction` of the plane.
fn dropout_threshold(seed: u64, octaves: u32, fraction: f64) -> f64 {
    if fraction <= 0.0 {
        return f64::INFINITY;
    }
    let mut v: Vec<f64> = (0..4096)
        .map(|k| {
            let p = DVec2::new((k % 64) as f64 * 1.37 + 0.11, (k / 64) as f64 * 1.37 + 0.23);
            fbm2(seed, p, octaves, 2.0, 0.5)
        })
        .collect();
    v.sort_by(f64::total_cmp);
    let k = (((1.0 - fraction) * v.len() as f64) as usize).min(v.len() - 1);
    v[k]
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u: f64 = rng.random();
    let v: f64 = rng.random();
    (-2.0 * (1.0 - u).ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

/// A normalised kernel: a Gaussian of `sigma` px smeared along a streak of `length` px at `angle`.
/// Entries are (dx, dy, weight).
fn blur_kernel(sigma: f64, length: f64, angle: f64) -> Vec<(i64, i64, f64)> {
    if sigma < 1e-3 && length < 0.5 {
        return vec![(0, 0, 1.0)];
    }
    let r = (3.0 * sigma + 0.5 * length).ceil().max(1.0) as i64;
    let dir = DVec2::new(angle.cos(), angle.sin());
    let steps = (length.ceil() as usize).max(1) * 2 + 1;
    let mut k = Vec::new();
    let mut total = 0.0;
    for dy in -r..=r {
        for dx in -r..=r {
            let q = DVec2::new(dx as f64, dy as f64);
            let mut wgt = 0.0;
            for s in 0..steps {
                let t = if steps == 1 { 0.0 } else { (s as f64 / (steps - 1) as f64 - 0.5) * length };
                let e = q - dir * t;
                wgt += if sigma < 1e-3 { if e.length() < 0.5 { 1.0 } else { 0.0 } } else { (-e.length_squared() / (2.0 * sigma * sigma)).exp() };
            }
            if wgt > 1e-6 {
                k.push((dx, dy, wgt));
                total += wgt;
            }
        }
    }
    k.iter().map(|&(x, y, v)| (x, y, v / total)).collect()
}

fn convolve(src: &[[f64; 3]], w: usize, h: usize, kernel: &[(i64, i64, f64)]) -> Vec<[f64; 3]> {
    use rayon::prelude::*;
    (0..w * h)
        .into_par_iter()
        .map(|i| {
            let (row, col) = ((i / w) as i64, (i % w) as i64);
            let mut acc = [0.0; 3];
            for &(dx, dy, k) in kernel {
                let r = (row + dy).clamp(0, h as i64 - 1) as usize;
                let c = (col + dx).clamp(0, w as i64 - 1) as usize;
                let s = src[r * w + c];
                acc = [acc[0] + k * s[0], acc[1] + k * s[1], acc[2] + k * s[2]];
            }
            acc
        })
        .collect()
}

fn decode_srgb(v: u8) -> f64 {
    let s = v as f64 / 255.0;
    if s <= 0.040_45 { s / 12.92 } else { ((s + 0.055) / 1.055).powf(2.4) }
}

fn encode_srgb(v: f64) -> u8 {
    let v = v.clamp(0.0, 1.0);
    let s = if v <= 0.003_130_8 { 12.92 * v } else { 1.055 * v.powf(1.0 / 2.4) - 0.055 };
    (s * 255.0).round() as u8
}

/// Encodes as JPEG at `quality` and decodes again.
pub fn jpeg_round_trip(pixels: &[[u8; 3]], width: u32, height: u32, quality: u8) -> Result<Vec<[u8; 3]>> {
    use image::ImageEncoder;
    let raw: Vec<u8> = pixels.iter().flatten().copied().collect();
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality)
        .write_image(&raw, width, height, image::ExtendedColorType::Rgb8)
        .map_err(|error| SynthError::Image { what: "jpeg round trip", error })?;
    let decoded = image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
        .map_err(|error| SynthError::Image { what: "jpeg round trip", error })?
        .to_rgb8();
    Ok(decoded.pixels().map(|p| p.0).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blur_kernels_are_normalised() {
        for (s, l) in [(0.0, 0.0), (0.6, 0.0), (0.0, 3.0), (1.2, 2.5)] {
            let k = blur_kernel(s, l, 0.7);
            let total: f64 = k.iter().map(|e| e.2).sum();
            assert!((total - 1.0).abs() < 1e-12, "{s} {l}: {total}");
        }
        assert_eq!(blur_kernel(0.0, 0.0, 0.0), vec![(0, 0, 1.0)]);
    }

    #[test]
    fn dropout_threshold_gives_the_fraction() {
        let t = dropout_threshold(5, 3, 0.05);
        let above = (0..20_000)
            .filter(|k| fbm2(5, DVec2::new((k % 141) as f64 * 0.91 + 3.3, (k / 141) as f64 * 0.91 - 7.1), 3, 2.0, 0.5) > t)
            .count();
        let f = above as f64 / 20_000.0;
        assert!((0.02..0.09).contains(&f), "{f}");
        assert_eq!(dropout_threshold(5, 3, 0.0), f64::INFINITY);
    }

    #[test]
    fn jpeg_round_trip_is_close_and_deterministic() {
        let pixels: Vec<[u8; 3]> = (0..64 * 64).map(|i| [(i % 64 * 4) as u8, (i / 64 * 4) as u8, 128]).collect();
        let a = jpeg_round_trip(&pixels, 64, 64, 90).unwrap();
        let b = jpeg_round_trip(&pixels, 64, 64, 90).unwrap();
        assert_eq!(a, b);
        let err = a.iter().zip(&pixels).map(|(x, y)| (0..3).map(|c| (x[c] as f64 - y[c] as f64).abs()).sum::<f64>()).sum::<f64>() / (3.0 * 4096.0);
        assert!(err > 0.0 && err < 4.0, "{err}");
    }
}
