//! Sparse depth measurements, their validation, and extraction from dense-with-zeros depth images.

use terramesh_mesh::Camera;
use terramesh_mesh::glam::DVec2;

use crate::{InitError, Result};

/// One sparse depth measurement: camera-frame depth (z, metres) at a continuous pixel position.
///
/// Pixel (row i, col j) has its centre at (u, v) = (j + 0.5, i + 0.5) (DESIGN.md conventions).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthMeasurement {
    /// Horizontal image coordinate, pixels.
    pub u: f64,
    /// Vertical image coordinate (down), pixels.
    pub v: f64,
    /// Camera z of the measured point, metres.
    pub depth_m: f64,
}

impl DepthMeasurement {
    /// A measurement at (u, v) with depth `depth_m` (not validated; the initialisers skip bad ones).
    pub fn new(u: f64, v: f64, depth_m: f64) -> Self {
        Self { u, v, depth_m }
    }

    /// A measurement at the centre of pixel (row, col).
    pub fn at_pixel(row: usize, col: usize, depth_m: f64) -> Self {
        let c = Camera::pixel_center(row, col);
        Self { u: c.x, v: c.y, depth_m }
    }

    /// The pixel position (u, v).
    #[inline]
    pub fn uv(&self) -> DVec2 {
        DVec2::new(self.u, self.v)
    }

    /// Why this measurement is unusable with `camera`, or `None` if it is valid.
    pub fn check(&self, camera: &Camera) -> Option<Rejection> {
        if !(self.u.is_finite() && self.v.is_finite() && self.depth_m.is_finite()) {
            Some(Rejection::NonFinite)
        } else if self.depth_m <= 0.0 {
            Some(Rejection::NonPositiveDepth)
        } else if !camera.contains(self.uv()) {
            Some(Rejection::OutsideImage)
        } else {
            None
        }
    }
}

/// Why a measurement was skipped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rejection {
    /// A NaN or infinite coordinate or depth.
    NonFinite,
    /// Depth <= 0 (behind or on the camera plane).
    NonPositiveDepth,
    /// Position outside the image rectangle [0, W) x [0, H).
    OutsideImage,
}

/// Counts of skipped measurements, by reason.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Rejections {
    /// NaN or infinite coordinate or depth.
    pub non_finite: usize,
    /// Depth <= 0.
    pub non_positive_depth: usize,
    /// Outside the image.
    pub outside_image: usize,
}

impl Rejections {
    /// Counts one rejection.
    pub fn count(&mut self, why: Rejection) {
        match why {
            Rejection::NonFinite => self.non_finite += 1,
            Rejection::NonPositiveDepth => self.non_positive_depth += 1,
            Rejection::OutsideImage => self.outside_image += 1,
        }
    }

    /// All rejections together.
    pub fn total(&self) -> usize {
        self.non_finite + self.non_positive_depth + self.outside_image
    }
}

/// The measurements of a dense depth image in which 0 means "no data" (row-major, W x H, metres).
///
/// Every non-zero entry becomes a measurement at its pixel centre, including NaN, infinite or
/// negative ones: the initialisers skip and count those, so the caller sees how many were bad.
pub fn sparse_from_depth_image(depth_m: &[f64], width: u32, height: u32) -> Result<Vec<DepthMeasurement>> {
    let expected = width as usize * height as usize;
    if depth_m.len() != expected {
        return Err(InitError::DepthImageSize { width, height, expected, got: depth_m.len() });
    }
    let w = width as usize;
    Ok(depth_m
        .iter()
        .enumerate()
        .filter(|&(_, &d)| d != 0.0)
        .map(|(i, &d)| DepthMeasurement::at_pixel(i / w, i % w, d))
        .collect())
}

/// The inverse of [`sparse_from_depth_image`]: a W x H image with each measurement's depth at the pixel
/// that contains it (later measurements overwrite earlier ones) and 0 elsewhere. Invalid measurements are
/// left out.
pub fn depth_image_from_sparse(sparse: &[DepthMeasurement], camera: &Camera) -> Vec<f64> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut image = vec![0.0; w * h];
    for s in sparse.iter().filter(|s| s.check(camera).is_none()) {
        let (col, row) = (s.u.floor() as usize, s.v.floor() as usize);
        image[row * w + col] = s.depth_m;
    }
    image
}
