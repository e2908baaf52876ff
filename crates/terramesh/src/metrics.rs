//! The evaluation metrics of DESIGN.md (l2 with coverage, l3 with 10 000 seeded samples a side), computed
//! by the loss crate so that evaluation and training share one definition.

use anyhow::Result;
use terramesh_loss::{L3Options, PointCloud, PseudoGtOptions};
use terramesh_mesh::{Camera, TriMesh};

/// Seed of the evaluation samples (both sides of l3).
pub const EVAL_SEED: u64 = 1;

/// l2, l3 and coverage of one mesh against one depth image.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct Metrics {
    /// Mean absolute rendered-depth error over pixels valid in both (metres), eq. (2).
    pub l2: f64,
    /// Symmetric Euclidean chamfer against the pseudo-GT mesh of the depth (metres), eq. (3).
    pub l3: f64,
    /// Pixels valid in both / pixels valid in the depth.
    pub coverage: f64,
}

/// A ground-truth depth image prepared for scoring many meshes (the pseudo-GT samples are drawn once).
pub struct Target<'a> {
    depth_m: &'a [f64],
    camera: Camera,
    cloud: PointCloud,
    samples: usize,
    seed: u64,
}

impl<'a> Target<'a> {
    /// Triangulates the depth on the image plane and draws `samples` area-uniform points from it.
    pub fn new(depth_m: &'a [f64], camera: &Camera, samples: usize, seed: u64) -> Result<Self> {
        let cloud = PointCloud::from_depth(depth_m, camera, &PseudoGtOptions { stride: 1, samples, seed })?;
        Ok(Self { depth_m, camera: *camera, cloud, samples, seed })
    }

    /// Scores a camera-frame mesh.
    pub fn score(&self, mesh: &TriMesh) -> Result<Metrics> {
        let l2 = terramesh_loss::l2(mesh, &self.camera, self.depth_m)?;
        let l3 = terramesh_loss::l3(mesh, &self.cloud, &L3Options { samples: self.samples, seed: self.seed })?;
        Ok(Metrics { l2: l2.value, l3: l3.value, coverage: l2.coverage })
    }
}
