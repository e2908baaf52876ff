//! RGB textures with bilinear, clamp-to-edge sampling and its derivative.

use crate::RenderError;

/// A linear-RGB texture, row-major, texel (row i, col j) at `rgb[i * width + j]`.
///
/// Texture coordinates follow the image convention: u right, v down, both in [0, 1] across the whole
/// texture, and texel (i, j) has its centre at ((j + 0.5) / width, (i + 0.5) / height). Sampling is
/// bilinear between texel centres and clamps to the edge texels outside them.
#[derive(Clone, Debug, PartialEq)]
pub struct Texture {
    /// Width in texels.
    pub width: u32,
    /// Height in texels.
    pub height: u32,
    /// Texel colours, `width * height` of them.
    pub rgb: Vec<[f32; 3]>,
}

impl Texture {
    /// A checked texture: positive size and one colour per texel.
    pub fn new(width: u32, height: u32, rgb: Vec<[f32; 3]>) -> Result<Self, RenderError> {
        let t = Self { width, height, rgb };
        t.validate()?;
        Ok(t)
    }

    /// Checks the invariant [`Texture::new`] enforces (for textures built field by field).
    pub fn validate(&self) -> Result<(), RenderError> {
        let expected = (self.width as usize).saturating_mul(self.height as usize);
        if self.width == 0 || self.height == 0 || self.rgb.len() != expected {
            return Err(RenderError::TextureSize {
                width: self.width,
                height: self.height,
                expected,
                got: self.rgb.len(),
            });
        }
        Ok(())
    }

    /// The bilinear colour at texture coordinates `uv`.
    pub fn sample(&self, uv: [f64; 2]) -> [f64; 3] {
        self.sample_with_jacobian(uv).0
    }

    /// The bilinear colour at `uv` and its derivative d(rgb)/d(u, v) (one `[d/du, d/dv]` per channel).
    ///
    /// On a line through texel centres, where bilinear interpolation has a kink, the derivative is the
    /// one-sided one from the larger-coordinate side; outside the outermost texel centres the clamped
    /// direction has derivative zero.
    pub fn sample_with_jacobian(&self, uv: [f64; 2]) -> ([f64; 3], [[f64; 2]; 3]) {
        let (w, h) = (self.width as f64, self.height as f64);
        let (x, y) = (uv[0] * w - 0.5, uv[1] * h - 0.5);
        let (x, y) = (if x.is_finite() { x } else { 0.0 }, if y.is_finite() { y } else { 0.0 });
        let (xf, yf) = (x.floor(), y.floor());
        let (tx, ty) = (x - xf, y - yf);
        let col = |c: f64| c.clamp(0.0, w - 1.0) as usize;
        let row = |r: f64| r.clamp(0.0, h - 1.0) as usize;
        let (c0, c1, r0, r1) = (col(xf), col(xf + 1.0), row(yf), row(yf + 1.0));
        let stride = self.width as usize;
        let t = |r: usize, c: usize| self.rgb[r * stride + c].map(f64::from);
        let (t00, t01, t10, t11) = (t(r0, c0), t(r0, c1), t(r1, c0), t(r1, c1));
        let mut rgb = [0.0; 3];
        let mut jac = [[0.0; 2]; 3];
        for ch in 0..3 {
            let top = t00[ch] + tx * (t01[ch] - t00[ch]);
            let bottom = t10[ch] + tx * (t11[ch] - t10[ch]);
            rgb[ch] = top + ty * (bottom - top);
            let d_dx = (1.0 - ty) * (t01[ch] - t00[ch]) + ty * (t11[ch] - t10[ch]);
            jac[ch] = [d_dx * w, (bottom - top) * h];
        }
        (rgb, jac)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp() -> Texture {
        // rgb = (col, row, 7) on a 4 x 3 texture.
        let rgb = (0..3).flat_map(|r| (0..4).map(move |c| [c as f32, r as f32, 7.0])).collect();
        Texture::new(4, 3, rgb).unwrap()
    }

    #[test]
    fn texel_centres_return_texels_and_midpoints_average() {
        let t = ramp();
        assert_eq!(t.sample([2.5 / 4.0, 1.5 / 3.0]), [2.0, 1.0, 7.0]);
        assert_eq!(t.sample([2.0 / 4.0, 1.0 / 3.0]), [1.5, 0.5, 7.0]);
    }

    #[test]
    fn outside_the_texel_centres_clamps_with_zero_derivative() {
        let t = ramp();
        let (rgb, jac) = t.sample_with_jacobian([-0.3, 1.2]);
        assert_eq!(rgb, [0.0, 2.0, 7.0]);
        assert_eq!(jac, [[0.0; 2]; 3]);
    }

    #[test]
    fn jacobian_of_a_ramp_is_texels_per_unit_uv() {
        let (_, jac) = ramp().sample_with_jacobian([0.4, 0.45]);
        assert_eq!(jac, [[4.0, 0.0], [0.0, 3.0], [0.0, 0.0]]);
    }

    #[test]
    fn wrong_buffer_size_is_rejected() {
        let err = Texture::new(2, 2, vec![[0.0; 3]; 3]).unwrap_err();
        assert!(err.to_string().contains("needs 4 texels"), "{err}");
        assert!(Texture::new(0, 2, vec![]).is_err());
    }
}
