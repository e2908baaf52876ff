//! The COLMAP camera models that drone pipelines produce (and OpenSfM's, which map onto them), with COLMAP's own parameter order and
//! distortion formulas (`src/colmap/sensor/models.h`): projection of camera-frame points to distorted
//! pixels and the iterative inverse, undistortion of a distorted pixel to its normalised ray.
//!
//! Pixel coordinates follow COLMAP, which is also TerraMesh's convention: the upper-left image corner is
//! (0, 0) and the centre of the upper-left pixel is (0.5, 0.5).

use terramesh_mesh::glam::{DVec2, DVec3};

use crate::{IngestError, Result};

/// A camera model with its parameters, named and ordered as COLMAP's `cameras.txt` lists them.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum CameraModel {
    /// Model id 0, `f, cx, cy`.
    SimplePinhole {
        /// Focal length, pixels.
        f: f64,
        /// Principal point, pixels.
        cx: f64,
        /// Principal point, pixels.
        cy: f64,
    },
    /// Model id 1, `fx, fy, cx, cy`.
    Pinhole {
        /// Focal length along x, pixels.
        fx: f64,
        /// Focal length along y, pixels.
        fy: f64,
        /// Principal point, pixels.
        cx: f64,
        /// Principal point, pixels.
        cy: f64,
    },
    /// Model id 2, `f, cx, cy, k`: one radial term.
    SimpleRadial {
        /// Focal length, pixels.
        f: f64,
        /// Principal point, pixels.
        cx: f64,
        /// Principal point, pixels.
        cy: f64,
        /// Radial coefficient of r^2.
        k: f64,
    },
    /// Model id 3, `f, cx, cy, k1, k2`: two radial terms.
    Radial {
        /// Focal length, pixels.
        f: f64,
        /// Principal point, pixels.
        cx: f64,
        /// Principal point, pixels.
        cy: f64,
        /// Radial coefficient of r^2.
        k1: f64,
        /// Radial coefficient of r^4.
        k2: f64,
    },
    /// Model id 4, `fx, fy, cx, cy, k1, k2, p1, p2`: two radial and two tangential terms.
    OpenCv {
        /// Focal length along x, pixels.
        fx: f64,
        /// Focal length along y, pixels.
        fy: f64,
        /// Principal point, pixels.
        cx: f64,
        /// Principal point, pixels.
        cy: f64,
        /// Radial coefficient of r^2.
        k1: f64,
        /// Radial coefficient of r^4.
        k2: f64,
        /// Tangential coefficient.
        p1: f64,
        /// Tangential coefficient.
        p2: f64,
    },
    /// Model id 6, `fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6`: rational radial
    /// (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6) and two tangential terms; with
    /// k4 = k5 = k6 = 0 it is OpenSfM's `brown` model.
    FullOpenCv {
        /// Focal length along x, pixels.
        fx: f64,
        /// Focal length along y, pixels.
        fy: f64,
        /// Principal point, pixels.
        cx: f64,
        /// Principal point, pixels.
        cy: f64,
        /// k1, k2, p1, p2, k3, k4, k5, k6 in COLMAP's order.
        dist: [f64; 8],
    },
}

impl CameraModel {
    /// The model from COLMAP's numeric id and parameter list; other models (fisheye, FOV, ...) and a
    /// parameter count that does not match are errors.
    pub fn from_colmap(model_id: i32, params: &[f64]) -> Result<Self> {
        let name = Self::colmap_name(model_id).ok_or(IngestError::UnsupportedCameraModel { model: format!("id {model_id}") })?;
        Self::from_name(name, params)
    }

    /// The model from COLMAP's model name (`SIMPLE_PINHOLE`, `PINHOLE`, `SIMPLE_RADIAL`, `RADIAL`, `OPENCV`).
    pub fn from_name(name: &str, p: &[f64]) -> Result<Self> {
        let want = match name {
            "SIMPLE_PINHOLE" => 3,
            "PINHOLE" => 4,
            "SIMPLE_RADIAL" => 4,
            "RADIAL" => 5,
            "OPENCV" => 8,
            "FULL_OPENCV" => 12,
            other => return Err(IngestError::UnsupportedCameraModel { model: other.to_string() }),
        };
        if p.len() != want {
            return Err(IngestError::CameraParams { model: name.to_string(), expected: want, got: p.len() });
        }
        if p.iter().any(|v| !v.is_finite()) {
            return Err(IngestError::CameraParamsNotFinite { model: name.to_string() });
        }
        let m = match name {
            "SIMPLE_PINHOLE" => Self::SimplePinhole { f: p[0], cx: p[1], cy: p[2] },
            "PINHOLE" => Self::Pinhole { fx: p[0], fy: p[1], cx: p[2], cy: p[3] },
            "SIMPLE_RADIAL" => Self::SimpleRadial { f: p[0], cx: p[1], cy: p[2], k: p[3] },
            "RADIAL" => Self::Radial { f: p[0], cx: p[1], cy: p[2], k1: p[3], k2: p[4] },
            "FULL_OPENCV" => Self::FullOpenCv { fx: p[0], fy: p[1], cx: p[2], cy: p[3], dist: p[4..12].try_into().expect("12 params") },
            _ => Self::OpenCv { fx: p[0], fy: p[1], cx: p[2], cy: p[3], k1: p[4], k2: p[5], p1: p[6], p2: p[7] },
        };
        let (fx, fy) = m.focal();
        if fx <= 0.0 || fy <= 0.0 {
            return Err(IngestError::CameraParams { model: format!("{name} with focal length {fx} x {fy}"), expected: want, got: p.len() });
        }
        Ok(m)
    }

    /// COLMAP's name for a model id, for the six supported models.
    pub fn colmap_name(model_id: i32) -> Option<&'static str> {
        Some(match model_id {
            0 => "SIMPLE_PINHOLE",
            1 => "PINHOLE",
            2 => "SIMPLE_RADIAL",
            3 => "RADIAL",
            4 => "OPENCV",
            6 => "FULL_OPENCV",
            _ => return None,
        })
    }

    /// COLMAP's name of this model.
    pub fn name(&self) -> &'static str {
        match self {
            Self::SimplePinhole { .. } => "SIMPLE_PINHOLE",
            Self::Pinhole { .. } => "PINHOLE",
            Self::SimpleRadial { .. } => "SIMPLE_RADIAL",
            Self::Radial { .. } => "RADIAL",
            Self::OpenCv { .. } => "OPENCV",
            Self::FullOpenCv { .. } => "FULL_OPENCV",
        }
    }

    /// The parameters in COLMAP's order.
    pub fn params(&self) -> Vec<f64> {
        match *self {
            Self::SimplePinhole { f, cx, cy } => vec![f, cx, cy],
            Self::Pinhole { fx, fy, cx, cy } => vec![fx, fy, cx, cy],
            Self::SimpleRadial { f, cx, cy, k } => vec![f, cx, cy, k],
            Self::Radial { f, cx, cy, k1, k2 } => vec![f, cx, cy, k1, k2],
            Self::OpenCv { fx, fy, cx, cy, k1, k2, p1, p2 } => vec![fx, fy, cx, cy, k1, k2, p1, p2],
            Self::FullOpenCv { fx, fy, cx, cy, dist } => [fx, fy, cx, cy].into_iter().chain(dist).collect(),
        }
    }

    /// Focal lengths (fx, fy), pixels.
    pub fn focal(&self) -> (f64, f64) {
        match *self {
            Self::SimplePinhole { f, .. } | Self::SimpleRadial { f, .. } | Self::Radial { f, .. } => (f, f),
            Self::Pinhole { fx, fy, .. } | Self::OpenCv { fx, fy, .. } | Self::FullOpenCv { fx, fy, .. } => (fx, fy),
        }
    }

    /// Principal point (cx, cy), pixels.
    pub fn principal_point(&self) -> (f64, f64) {
        match *self {
            Self::SimplePinhole { cx, cy, .. }
            | Self::Pinhole { cx, cy, .. }
            | Self::SimpleRadial { cx, cy, .. }
            | Self::Radial { cx, cy, .. }
            | Self::OpenCv { cx, cy, .. }
            | Self::FullOpenCv { cx, cy, .. } => (cx, cy),
        }
    }

    /// Whether the model has no distortion terms (or all of them are zero).
    pub fn is_pinhole(&self) -> bool {
        match *self {
            Self::SimplePinhole { .. } | Self::Pinhole { .. } => true,
            Self::SimpleRadial { k, .. } => k == 0.0,
            Self::Radial { k1, k2, .. } => k1 == 0.0 && k2 == 0.0,
            Self::OpenCv { k1, k2, p1, p2, .. } => k1 == 0.0 && k2 == 0.0 && p1 == 0.0 && p2 == 0.0,
            Self::FullOpenCv { dist, .. } => dist.iter().all(|&d| d == 0.0),
        }
    }

    /// The same model for an image resampled by (`sx`, `sy`) per axis: focal lengths and principal
    /// point scale, the distortion (which acts on normalised coordinates) stays.
    pub fn scaled(&self, sx: f64, sy: f64) -> Self {
        match *self {
            Self::SimplePinhole { f, cx, cy } if sx == sy => Self::SimplePinhole { f: f * sx, cx: cx * sx, cy: cy * sy },
            Self::SimpleRadial { f, cx, cy, k } if sx == sy => Self::SimpleRadial { f: f * sx, cx: cx * sx, cy: cy * sy, k },
            Self::Radial { f, cx, cy, k1, k2 } if sx == sy => Self::Radial { f: f * sx, cx: cx * sx, cy: cy * sy, k1, k2 },
            Self::SimplePinhole { f, cx, cy } => Self::Pinhole { fx: f * sx, fy: f * sy, cx: cx * sx, cy: cy * sy },
            Self::Pinhole { fx, fy, cx, cy } => Self::Pinhole { fx: fx * sx, fy: fy * sy, cx: cx * sx, cy: cy * sy },
            Self::SimpleRadial { f, cx, cy, k } => {
                Self::OpenCv { fx: f * sx, fy: f * sy, cx: cx * sx, cy: cy * sy, k1: k, k2: 0.0, p1: 0.0, p2: 0.0 }
            }
            Self::Radial { f, cx, cy, k1, k2 } => {
                Self::OpenCv { fx: f * sx, fy: f * sy, cx: cx * sx, cy: cy * sy, k1, k2, p1: 0.0, p2: 0.0 }
            }
            Self::OpenCv { fx, fy, cx, cy, k1, k2, p1, p2 } => {
                Self::OpenCv { fx: fx * sx, fy: fy * sy, cx: cx * sx, cy: cy * sy, k1, k2, p1, p2 }
            }
            Self::FullOpenCv { fx, fy, cx, cy, dist } => Self::FullOpenCv { fx: fx * sx, fy: fy * sy, cx: cx * sx, cy: cy * sy, dist },
        }
    }

    /// (k1, k2, p1, p2, k3, k4, k5, k6) of the model (zeros where it has no such term).
    fn coefficients(&self) -> [f64; 8] {
        match *self {
            Self::SimplePinhole { .. } | Self::Pinhole { .. } => [0.0; 8],
            Self::SimpleRadial { k, .. } => [k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            Self::Radial { k1, k2, .. } => [k1, k2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            Self::OpenCv { k1, k2, p1, p2, .. } => [k1, k2, p1, p2, 0.0, 0.0, 0.0, 0.0],
            Self::FullOpenCv { dist, .. } => dist,
        }
    }

    /// The distortion of a normalised point (u, v) = (x/z, y/z): the displacement (du, dv) that COLMAP
    /// adds (`radial = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6) - 1`,
    /// `du = u radial + 2 p1 u v + p2 (r^2 + 2 u^2)`, `dv = v radial + 2 p2 u v + p1 (r^2 + 2 v^2)`) and
    /// the 2 x 2 Jacobian d(u + du, v + dv)/d(u, v).
    fn distortion(&self, n: DVec2) -> (DVec2, [[f64; 2]; 2]) {
        let [k1, k2, p1, p2, k3, k4, k5, k6] = self.coefficients();
        let (u, v) = (n.x, n.y);
        let (u2, v2, uv) = (u * u, v * v, u * v);
        let r2 = u2 + v2;
        let num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6));
        let factor = num / den;
        let radial = factor - 1.0;
        let d = DVec2::new(u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2), v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2));
        // d(factor)/d(r2), then d(r2)/du = 2u, d(r2)/dv = 2v.
        let dnum = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3);
        let dden = k4 + r2 * (2.0 * k5 + 3.0 * r2 * k6);
        let dr = 2.0 * (dnum * den - num * dden) / (den * den);
        let j = [
            [factor + u * dr * u + 2.0 * p1 * v + 6.0 * p2 * u, u * dr * v + 2.0 * p1 * u + 2.0 * p2 * v],
            [v * dr * u + 2.0 * p2 * v + 2.0 * p1 * u, factor + v * dr * v + 2.0 * p2 * u + 6.0 * p1 * v],
        ];
        (d, j)
    }

    /// The distorted pixel of a normalised (undistorted) image point (x/z, y/z).
    pub fn distort_normalised(&self, n: DVec2) -> DVec2 {
        let (fx, fy) = self.focal();
        let (cx, cy) = self.principal_point();
        let (d, _) = self.distortion(n);
        DVec2::new(fx * (n.x + d.x) + cx, fy * (n.y + d.y) + cy)
    }

    /// Projects a camera-frame point (x right, y down, z forward) to its distorted pixel; `None` behind
    /// the camera (z <= 0).
    pub fn project(&self, point_in_camera: DVec3) -> Option<DVec2> {
        (point_in_camera.z > 0.0).then(|| self.distort_normalised(point_in_camera.truncate() / point_in_camera.z))
    }

    /// The normalised ray (x/z, y/z) of a distorted pixel: Newton's method on the distortion with its
    /// exact Jacobian, from the undistorted guess. `None` where it does not converge (far outside the
    /// region where the model is invertible).
    pub fn undistort(&self, pixel: DVec2) -> Option<DVec2> {
        let (fx, fy) = self.focal();
        let (cx, cy) = self.principal_point();
        let target = DVec2::new((pixel.x - cx) / fx, (pixel.y - cy) / fy);
        if self.is_pinhole() {
            return Some(target);
        }
        let mut n = target;
        for _ in 0..100 {
            let (d, j) = self.distortion(n);
            let r = n + d - target;
            if r.length() < 1e-14 * (1.0 + target.length()) {
                return Some(n);
            }
            let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
            if !det.is_finite() || det.abs() < 1e-12 {
                return None;
            }
            let step = DVec2::new((j[1][1] * r.x - j[0][1] * r.y) / det, (-j[1][0] * r.x + j[0][0] * r.y) / det);
            n -= step;
            if !n.is_finite() {
                return None;
            }
        }
        let (d, _) = self.distortion(n);
        ((n + d - target).length() < 1e-9 * (1.0 + target.length())).then_some(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn undistort_inverts_distort_for_every_model() {
        let models = [
            CameraModel::SimplePinhole { f: 500.0, cx: 320.0, cy: 240.0 },
            CameraModel::Pinhole { fx: 500.0, fy: 510.0, cx: 320.0, cy: 240.0 },
            CameraModel::SimpleRadial { f: 500.0, cx: 320.0, cy: 240.0, k: -0.08 },
            CameraModel::Radial { f: 500.0, cx: 320.0, cy: 240.0, k1: -0.1, k2: 0.03 },
            CameraModel::OpenCv { fx: 500.0, fy: 505.0, cx: 321.0, cy: 239.0, k1: -0.1, k2: 0.02, p1: 0.001, p2: -0.002 },
            CameraModel::FullOpenCv { fx: 500.0, fy: 505.0, cx: 321.0, cy: 239.0, dist: [-0.1, 0.02, 0.001, -0.002, 0.004, 0.01, -0.003, 0.001] },
        ];
        for m in models {
            for i in 0..=10 {
                for j in 0..=10 {
                    let n = DVec2::new(-0.6 + 0.12 * i as f64, -0.45 + 0.09 * j as f64);
                    let px = m.distort_normalised(n);
                    let back = m.undistort(px).unwrap();
                    assert!((back - n).length() < 1e-12, "{m:?} {n} -> {px} -> {back}");
                }
            }
            assert_eq!(CameraModel::from_name(m.name(), &m.params()).unwrap(), m);
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let m = CameraModel::FullOpenCv { fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0, dist: [-0.2, 0.05, 0.003, -0.004, 0.01, 0.02, -0.01, 0.005] };
        let n = DVec2::new(0.3, -0.2);
        let (_, j) = m.distortion(n);
        let h = 1e-6;
        for (axis, e) in [DVec2::X, DVec2::Y].into_iter().enumerate() {
            let f = |p: DVec2| p + m.distortion(p).0;
            let fd = (f(n + e * h) - f(n - e * h)) / (2.0 * h);
            assert!((fd.x - j[0][axis]).abs() < 1e-8 && (fd.y - j[1][axis]).abs() < 1e-8, "{axis}: {fd} vs {j:?}");
        }
    }

    #[test]
    fn unsupported_models_and_bad_params_are_named() {
        assert_eq!(CameraModel::from_colmap(5, &[0.0; 12]).unwrap_err().to_string(), "camera model id 5 is not supported (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV or FULL_OPENCV)");
        assert!(CameraModel::from_name("OPENCV", &[1.0; 4]).unwrap_err().to_string().contains("8 parameters"));
    }
}
