//! The pseudo-ground-truth mesh M_D of a dense depth image and its samples Q_D (paper Sec. III-A).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{Camera, TriMesh};

use crate::depth::check_depth_image;
use crate::{LossError, PointCloud, Result, SurfaceSamples};

/// Default number of samples on each side of l3 (paper Sec. IV: 10 000).
pub const DEFAULT_SAMPLES: usize = 10_000;

/// How the l3 target Q_D is built from a depth image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PseudoGtOptions {
    /// Pixel stride of the vertex lattice (1 = every pixel centre is a vertex).
    pub stride: usize,
    /// Number of area-uniform samples drawn on the pseudo-ground-truth mesh.
    pub samples: usize,
    /// Seed of the sampling.
    pub seed: u64,
}

impl Default for PseudoGtOptions {
    /// Every pixel, 10 000 samples, seed 1 (the mesh side of l3 defaults to seed 0, so the two
    /// sides never share a random stream).
    fn default() -> Self {
        Self { stride: 1, samples: DEFAULT_SAMPLES, seed: 1 }
    }
}

/// Triangulates a depth image on the image plane: vertices are the pixel centres of every
/// `stride`-th row and column, unprojected with their depth (camera frame); each lattice cell
/// (a top-left, b top-right, d bottom-left, e bottom-right) gives faces [a, d, b] and [b, d, e]
/// (the grid mesh's diagonal and winding, normals toward the camera). A face touching an invalid
/// (0) pixel is dropped, and only vertices at valid pixels are kept.
///
/// The depth must have one value per pixel, each 0 (no data) or finite and positive.
pub fn pseudo_gt_mesh(depth_m: &[f64], camera: &Camera, stride: usize) -> Result<TriMesh> {
    if stride == 0 {
        return Err(LossError::ZeroStride(stride));
    }
    check_depth_image(depth_m, camera)?;
    let (w, h) = (camera.width as usize, camera.height as usize);
    let rows: Vec<usize> = (0..h).step_by(stride).collect();
    let cols: Vec<usize> = (0..w).step_by(stride).collect();
    let mut index = vec![u32::MAX; rows.len() * cols.len()];
    let mut vertices = Vec::new();
    for (lr, &r) in rows.iter().enumerate() {
        for (lc, &c) in cols.iter().enumerate() {
            let d = depth_m[r * w + c];
            if d > 0.0 {
                let v = camera.unproject(Camera::pixel_center(r, c), d);
                if !v.is_finite() {
                    // Only a depth near f64::MAX overflows here.
                    return Err(LossError::BadDepth { pixel: r * w + c, value: d });
                }
                index[lr * cols.len() + lc] = vertices.len() as u32;
                vertices.push(v);
            }
        }
    }
    let mut faces = Vec::new();
    let at = |lr: usize, lc: usize| index[lr * cols.len() + lc];
    for lr in 0..rows.len().saturating_sub(1) {
        for lc in 0..cols.len().saturating_sub(1) {
            let (a, b, d, e) = (at(lr, lc), at(lr, lc + 1), at(lr + 1, lc), at(lr + 1, lc + 1));
            for face in [[a, d, b], [b, d, e]] {
                if face.iter().all(|&i| i != u32::MAX) {
                    faces.push(face);
                }
            }
        }
    }
    // Valid by construction (finite vertices, indices of pushed vertices), so the O(size) check of
    // `TriMesh::new` is skipped: this runs on every 262k-pixel target.
    Ok(TriMesh { vertices, faces, colors: None, uvs: None })
}

impl PointCloud {
    /// Q_D of l3 (eq. (3)): `options.samples` area-uniform samples of [`pseudo_gt_mesh`] of the dense
    /// depth image, with their kd-tree. Build once per target and reuse across l3 calls.
    pub fn from_depth(depth_m: &[f64], camera: &Camera, options: &PseudoGtOptions) -> Result<Self> {
        let mesh = pseudo_gt_mesh(depth_m, camera, options.stride)?;
        if mesh.faces.is_empty() {
            return Err(LossError::EmptySurface { what: "the pseudo-ground-truth mesh", faces: 0, area: 0.0 });
        }
        let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
        let samples = SurfaceSamples::draw_valid(&mesh, options.samples, &mut rng)?;
        Self::from_points(samples.points_valid(&mesh))
    }

    /// `count` area-uniform samples of any mesh surface (seeded), with their kd-tree.
    pub fn from_mesh(mesh: &TriMesh, count: usize, seed: u64) -> Result<Self> {
        let samples = SurfaceSamples::draw(mesh, count, seed)?;
        let points: Vec<DVec3> = samples.points(mesh)?;
        Self::from_points(points)
    }
}
