//! Pinhole camera with the TerrainMesh pixel-centre convention, and the `Cams/NNNN.txt` file format.

use std::path::Path;

use glam::{DMat3, DMat4, DVec2, DVec3};

use crate::{MeshError, Pose, Result};

/// A pinhole camera: u = cx + fx * x / z, v = cy + fy * y / z (camera frame x right, y down, z forward).
///
/// Pixel (row i, col j) has its centre at (u, v) = (j + 0.5, i + 0.5); see [`Camera::pixel_center`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Camera {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels (W / 2 puts it at the image centre).
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

impl Camera {
    /// A checked camera: finite intrinsics, positive focal lengths, non-empty image.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64, width: u32, height: u32) -> Result<Self> {
        let cam = Self { fx, fy, cx, cy, width, height };
        cam.validate()?;
        Ok(cam)
    }

    /// Checks the invariants that [`Camera::new`] enforces (for cameras built field by field).
    pub fn validate(&self) -> Result<()> {
        let Self { fx, fy, cx, cy, width, height } = *self;
        if width == 0 || height == 0 {
            return Err(MeshError::EmptyImage { width, height });
        }
        let finite = fx.is_finite() && fy.is_finite() && cx.is_finite() && cy.is_finite();
        if !finite || fx <= 0.0 || fy <= 0.0 {
            return Err(MeshError::BadIntrinsics { fx, fy, cx, cy });
        }
        Ok(())
    }

    /// Continuous image coordinates of the centre of pixel (row, col).
    pub fn pixel_center(row: usize, col: usize) -> DVec2 {
        DVec2::new(col as f64 + 0.5, row as f64 + 0.5)
    }

    /// Projects a camera-frame point to (u, v); `None` when it is not in front of the camera (z <= 0).
    pub fn project(&self, point_in_camera: DVec3) -> Option<DVec2> {
        (point_in_camera.z > 0.0).then(|| self.project_unchecked(point_in_camera))
    }

    /// Projection without the z > 0 check (callers that have already checked it).
    #[inline]
    pub fn project_unchecked(&self, p: DVec3) -> DVec2 {
        DVec2::new(self.cx + self.fx * p.x / p.z, self.cy + self.fy * p.y / p.z)
    }

    /// The ray direction through (u, v), scaled so that its z component is 1.
    #[inline]
    pub fn ray(&self, uv: DVec2) -> DVec3 {
        DVec3::new((uv.x - self.cx) / self.fx, (uv.y - self.cy) / self.fy, 1.0)
    }

    /// The camera-frame point at depth `depth_m` (camera z) on the ray through (u, v).
    #[inline]
    pub fn unproject(&self, uv: DVec2, depth_m: f64) -> DVec3 {
        self.ray(uv) * depth_m
    }

    /// The intrinsic matrix K.
    pub fn k_matrix(&self) -> DMat3 {
        DMat3::from_cols(
            DVec3::new(self.fx, 0.0, 0.0),
            DVec3::new(0.0, self.fy, 0.0),
            DVec3::new(self.cx, self.cy, 1.0),
        )
    }

    /// Whether (u, v) lies inside the image rectangle [0, W) x [0, H).
    pub fn contains(&self, uv: DVec2) -> bool {
        uv.x >= 0.0 && uv.y >= 0.0 && uv.x < self.width as f64 && uv.y < self.height as f64
    }

    /// The same camera for an image resampled by `factor` (e.g. 0.5 halves width and height).
    pub fn scaled(&self, factor: f64) -> Result<Self> {
        let width = (self.width as f64 * factor).round() as u32;
        let height = (self.height as f64 * factor).round() as u32;
        Self::new(self.fx * factor, self.fy * factor, self.cx * factor, self.cy * factor, width, height)
    }
}

/// One `Cams/NNNN.txt` file of the TerrainMesh dataset: intrinsics and the `world_from_camera` pose.
///
/// ```text
/// intrinsic
/// f cx cy width height
///
/// extrinsic
/// <4 x 4 matrix, row-major>
/// ```
/// The 4 x 4 extrinsic maps camera coordinates to world coordinates (its last column is the camera
/// centre in the world), which is how the published data stores it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CamsFile {
    /// Intrinsics (fx = fy = f).
    pub camera: Camera,
    /// Camera pose in the world.
    pub world_from_camera: Pose,
}

impl CamsFile {
    /// Parses the text of a Cams file; `path` is only used in error messages.
    ///
    /// Errors are [`MeshError::Parse`] with the 1-based line at fault (for a file that ends too early,
    /// the line after its last one). A rotation block that is orthonormal only to the precision it was
    /// printed with (error below 1e-3, e.g. six decimals) is projected onto the nearest rotation.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let eof = text.lines().count() + 1;
        let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty());
        let mut expect_keyword = |kw: &str| -> Result<()> {
            match lines.next() {
                Some((_, l)) if l.eq_ignore_ascii_case(kw) => Ok(()),
                Some((n, l)) => Err(MeshError::parse(path, n, format!("expected `{kw}`, found `{l}`"))),
                None => Err(MeshError::parse(path, eof, format!("missing `{kw}` section"))),
            }
        };
        expect_keyword("intrinsic")?;
        let (n, line) = lines.next().ok_or_else(|| MeshError::parse(path, eof, "missing intrinsic values"))?;
        let v = parse_numbers(line, path, n)?;
        if v.len() != 5 {
            return Err(MeshError::parse(path, n, format!("expected `f cx cy width height`, found {} numbers", v.len())));
        }
        let (w, h) = (v[3], v[4]);
        if w.fract() != 0.0 || h.fract() != 0.0 || w < 1.0 || h < 1.0 || w > u32::MAX as f64 || h > u32::MAX as f64 {
            return Err(MeshError::parse(path, n, format!("image size must be positive integers, found {w} x {h}")));
        }
        let camera = Camera::new(v[0], v[0], v[1], v[2], w as u32, h as u32)
            .map_err(|e| MeshError::parse(path, n, e.to_string()))?;
        // Re-borrow the iterator after the closure's use.
        let mut rest: Vec<(usize, &str)> = lines.collect();
        if rest.is_empty() || !rest[0].1.eq_ignore_ascii_case("extrinsic") {
            let (n, l) = rest.first().copied().unwrap_or((eof, "end of file"));
            return Err(MeshError::parse(path, n, format!("expected `extrinsic`, found `{l}`")));
        }
        rest.remove(0);
        let mut m = [[0.0f64; 4]; 4];
        for (r, row) in m.iter_mut().enumerate() {
            let (n, l) = *rest
                .get(r)
                .ok_or_else(|| MeshError::parse(path, eof, format!("extrinsic has {r} rows, expected 4")))?;
            let vals = parse_numbers(l, path, n)?;
            if vals.len() != 4 {
                return Err(MeshError::parse(path, n, format!("extrinsic row has {} numbers, expected 4", vals.len())));
            }
            row.copy_from_slice(&vals);
        }
        let bottom = m[3];
        if bottom[0].abs() > 1e-9 || bottom[1].abs() > 1e-9 || bottom[2].abs() > 1e-9 || (bottom[3] - 1.0).abs() > 1e-9 {
            let n = rest[3].0;
            return Err(MeshError::parse(path, n, "last extrinsic row must be `0 0 0 1`"));
        }
        let mat = DMat4::from_cols_array_2d(&m).transpose();
        let r = DMat3::from_mat4(mat);
        let ortho_err = (r.transpose() * r - DMat3::IDENTITY).to_cols_array().iter().fold(0.0f64, |a, v| a.max(v.abs()));
        // Rotations printed to full precision pass unchanged (so text round trips are exact); rotations
        // printed with a few decimals are projected before the strict check in `Pose::new`.
        let r = if ortho_err > 1e-10 && ortho_err < 1e-3 && r.determinant() > 0.0 { nearest_rotation(r) } else { r };
        let world_from_camera =
            Pose::new(r, mat.w_axis.truncate()).map_err(|e| MeshError::parse(path, rest[0].0, e.to_string()))?;
        Ok(Self { camera, world_from_camera })
    }

    /// Reads a Cams file.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| MeshError::io(path, e))?;
        Self::parse(&text, path)
    }

    /// The file's text (full `f64` round-trip precision).
    pub fn to_text(&self) -> Result<String> {
        let c = &self.camera;
        if c.fx != c.fy {
            return Err(MeshError::NonSquarePixels { fx: c.fx, fy: c.fy });
        }
        let m = self.world_from_camera.to_matrix().transpose().to_cols_array_2d();
        let mut s = format!("intrinsic\n{} {} {} {} {}\n\nextrinsic\n", c.fx, c.cx, c.cy, c.width, c.height);
        for row in m {
            s.push_str(&format!("{} {} {} {}\n", row[0], row[1], row[2], row[3]));
        }
        Ok(s)
    }

    /// Writes the file atomically.
    pub fn write(&self, path: &Path) -> Result<()> {
        crate::io::write_atomic(path, self.to_text()?.as_bytes())
    }
}

/// The rotation nearest to an almost-orthonormal `r` (polar decomposition by Newton iteration,
/// R <- (R + R^-T) / 2, which converges quadratically from close starts).
fn nearest_rotation(mut r: DMat3) -> DMat3 {
    for _ in 0..8 {
        r = (r + r.inverse().transpose()) * 0.5;
    }
    r
}

fn parse_numbers(line: &str, path: &Path, n: usize) -> Result<Vec<f64>> {
    line.split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| MeshError::parse(path, n, format!("`{t}` is not a finite number")))
        })
        .collect()
}
