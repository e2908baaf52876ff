//! Checks shared by every loss that reads a depth image.

use terramesh_mesh::Camera;

use crate::{LossError, Result};

/// Checks that `depth_m` has one value per pixel of `camera`, each 0 (no data) or finite and
/// positive; returns the number of valid (non-zero) pixels.
pub fn check_depth_image(depth_m: &[f64], camera: &Camera) -> Result<usize> {
    camera.validate()?;
    let expected = camera.width as usize * camera.height as usize;
    if depth_m.len() != expected {
        return Err(LossError::DepthSize { width: camera.width, height: camera.height, expected, got: depth_m.len() });
    }
    let mut valid = 0;
    for (pixel, &value) in depth_m.iter().enumerate() {
        if value > 0.0 && value.is_finite() {
            valid += 1;
        } else if value != 0.0 {
            return Err(LossError::BadDepth { pixel, value });
        }
    }
    Ok(valid)
}
