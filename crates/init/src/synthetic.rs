//! Synthetic scenes with known depth, for testing and benchmarking the initialisers: planes, paraboloids
//! and a "city" (gently rolling ground with box buildings, i.e. step edges), sampled into sparse depths
//! with optional SfM-like noise (heavy-tailed errors plus gross outliers). Every random choice takes a seed.

use rand::seq::index;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StudentT};
use terramesh_mesh::glam::DVec2;
use terramesh_mesh::{Camera, GridMesh};

use crate::{DepthMeasurement, interpolate_depth};

/// An axis-aligned box building in image coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Building {
    /// Left edge, pixels.
    pub u0: f64,
    /// Top edge, pixels.
    pub v0: f64,
    /// Right edge, pixels.
    pub u1: f64,
    /// Bottom edge, pixels.
    pub v1: f64,
    /// Roof height above the ground along the view axis, metres (the roof depth is ground depth - height).
    pub height_m: f64,
}

/// The depth function of a synthetic scene.
#[derive(Clone, Debug, PartialEq)]
pub enum Surface {
    /// A 3-D plane: inverse depth (1/d0) (1 + a x + b y) with (x, y) the normalised ray coordinates.
    Plane {
        /// Depth on the optical axis, metres.
        depth_m: f64,
        /// Relative inverse-depth slope along x.
        a: f64,
        /// Relative inverse-depth slope along y.
        b: f64,
    },
    /// A paraboloid in image coordinates: d0 + sag * (s² + t²), s, t in [-1, 1] across the image.
    Paraboloid {
        /// Depth at the image centre, metres.
        depth_m: f64,
        /// Extra depth at the middle of each image edge, metres (negative bulges toward the camera).
        sag_m: f64,
    },
    /// Rolling ground with box buildings.
    City {
        /// Mean ground depth, metres.
        depth_m: f64,
        /// Amplitude of the ground's undulation, metres.
        relief_m: f64,
        /// The buildings (later ones stand in front where they overlap).
        buildings: Vec<Building>,
    },
}

/// A camera looking at a synthetic surface.
#[derive(Clone, Debug, PartialEq)]
pub struct SyntheticScene {
    /// The camera.
    pub camera: Camera,
    /// What it sees.
    pub surface: Surface,
}

/// Sparse-depth noise: Student-t errors for the inliers and uniformly wrong depths for gross outliers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NoiseModel {
    /// Scale of the Student-t inlier error, metres (0 = exact inliers).
    pub scale_m: f64,
    /// Degrees of freedom of the Student-t (small = heavy tails).
    pub dof: f64,
    /// Fraction of measurements replaced by gross outliers.
    pub outlier_fraction: f64,
    /// Outliers have depth d (1 + U(-r, r)) with this r.
    pub outlier_relative: f64,
}

impl NoiseModel {
    /// No noise.
    pub const EXACT: Self = Self { scale_m: 0.0, dof: 3.0, outlier_fraction: 0.0, outlier_relative: 0.0 };

    /// Noise resembling structure-from-motion depths at ~100 m (mean error about 5x the median): Student-t
    /// with 3 degrees of freedom and scale 0.4 m, plus 10% outliers up to +-35% of the depth.
    pub fn sfm_like() -> Self {
        Self { scale_m: 0.4, dof: 3.0, outlier_fraction: 0.1, outlier_relative: 0.35 }
    }
}

/// Mean absolute depth error of a mesh against a dense depth image, and its coverage.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthError {
    /// Mean |rendered - true| over pixels valid in both, metres (DESIGN.md's `l2`).
    pub l2_m: f64,
    /// Pixels valid in both / pixels valid in the reference.
    pub coverage: f64,
}

impl SyntheticScene {
    /// A tilted plane.
    pub fn plane(camera: Camera, depth_m: f64, a: f64, b: f64) -> Self {
        Self { camera, surface: Surface::Plane { depth_m, a, b } }
    }

    /// A paraboloid.
    pub fn paraboloid(camera: Camera, depth_m: f64, sag_m: f64) -> Self {
        Self { camera, surface: Surface::Paraboloid { depth_m, sag_m } }
    }

    /// Rolling ground at `depth_m` with `count` random buildings 5-30 m tall and 30-120 px wide.
    pub fn city(camera: Camera, depth_m: f64, count: usize, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (w, h) = (camera.width as f64, camera.height as f64);
        let buildings = (0..count)
            .map(|_| {
                let (bw, bh) = (rng.random_range(0.06..0.24) * w, rng.random_range(0.06..0.24) * h);
                let (u0, v0) = (rng.random_range(0.0..w - bw), rng.random_range(0.0..h - bh));
                Building { u0, v0, u1: u0 + bw, v1: v0 + bh, height_m: rng.random_range(5.0..30.0) * depth_m / 100.0 }
            })
            .collect();
        Self { camera, surface: Surface::City { depth_m, relief_m: 0.03 * depth_m, buildings } }
    }

    /// True depth at pixel position `uv`.
    pub fn depth_at(&self, uv: DVec2) -> f64 {
        let c = &self.camera;
        match &self.surface {
            Surface::Plane { depth_m, a, b } => {
                let r = c.ray(uv);
                depth_m / (1.0 + a * r.x + b * r.y)
            }
            Surface::Paraboloid { depth_m, sag_m } => {
                let s = 2.0 * (uv.x - c.cx) / c.width as f64;
                let t = 2.0 * (uv.y - c.cy) / c.height as f64;
                depth_m + sag_m * (s * s + t * t)
            }
            Surface::City { depth_m, relief_m, buildings } => {
                let s = uv.x / c.width as f64;
                let t = uv.y / c.height as f64;
                let ground = depth_m
                    + relief_m
                        * ((2.0 * std::f64::consts::PI * (0.7 * s + 0.2)).sin()
                            * (std::f64::consts::PI * 1.3 * t).cos())
                    + 0.05 * depth_m * (s - 0.5);
                buildings
                    .iter()
                    .rev()
                    .find(|b| uv.x >= b.u0 && uv.x < b.u1 && uv.y >= b.v0 && uv.y < b.v1)
                    .map_or(ground, |b| ground - b.height_m)
            }
        }
    }

    /// The dense true depth image (row-major, W x H).
    pub fn depth_image(&self) -> Vec<f64> {
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        (0..w * h).map(|i| self.depth_at(Camera::pixel_center(i / w, i % w))).collect()
    }

    /// `count` measurements at distinct random pixel centres, with noise.
    pub fn sample(&self, count: usize, noise: &NoiseModel, seed: u64) -> Vec<DepthMeasurement> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let pixels = index::sample(&mut rng, w * h, count.min(w * h));
        let t = StudentT::new(noise.dof.max(1e-3)).unwrap_or_else(|_| StudentT::new(3.0).expect("3 is a valid dof"));
        pixels
            .into_iter()
            .map(|i| {
                let (row, col) = (i / w, i % w);
                let d = self.depth_at(Camera::pixel_center(row, col));
                let noisy = if rng.random::<f64>() < noise.outlier_fraction {
                    d * (1.0 + noise.outlier_relative * rng.random_range(-1.0..=1.0))
                } else {
                    d + noise.scale_m * t.sample(&mut rng)
                };
                DepthMeasurement::at_pixel(row, col, noisy.max(1e-3 * d))
            })
            .collect()
    }

    /// Exact measurements at `count` distinct random pixel centres.
    pub fn sample_exact(&self, count: usize, seed: u64) -> Vec<DepthMeasurement> {
        self.sample(count, &NoiseModel::EXACT, seed)
    }

    /// The mean absolute depth error of the grid lifted to `depths_m` against this scene's true depth at
    /// every pixel centre.
    pub fn grid_error(&self, grid: &GridMesh, depths_m: &[f64]) -> DepthError {
        let truth = self.depth_image();
        dense_error(grid, depths_m, &truth, &self.camera)
    }
}

/// The mean absolute error of the grid lifted to `depths_m` against a dense depth image (0 = invalid).
pub fn dense_error(grid: &GridMesh, depths_m: &[f64], truth_m: &[f64], camera: &Camera) -> DepthError {
    let w = camera.width as usize;
    let (mut sum, mut both, mut valid) = (0.0, 0usize, 0usize);
    for (i, &d) in truth_m.iter().enumerate() {
        if d <= 0.0 || !d.is_finite() {
            continue;
        }
        valid += 1;
        if let Some(r) = interpolate_depth(grid, depths_m, Camera::pixel_center(i / w, i % w)) {
            sum += (r - d).abs();
            both += 1;
        }
    }
    DepthError {
        l2_m: if both > 0 { sum / both as f64 } else { 0.0 },
        coverage: if valid > 0 { both as f64 / valid as f64 } else { 0.0 },
    }
}
