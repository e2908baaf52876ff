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

/// The rendered depth's valid pixels: where `mesh` covers the image (depth > 0).
pub fn covered_pixels(mesh: &TriMesh, camera: &Camera) -> Result<Vec<bool>> {
    Ok(terramesh_render::render_depth(mesh, camera)?.iter().map(|&d| d > 0.0 && d.is_finite()).collect())
}

/// l2 (eq. (2), metres) of `mesh` restricted to the pixels `mask` marks: the mean absolute depth error
/// over pixels in `mask` where the ground truth is valid and the mesh covers; `None` when there are none.
/// With the pixels SD-tri covers as the mask, every method is scored where SD-tri has an answer.
pub fn l2_on(mesh: &TriMesh, camera: &Camera, depth_m: &[f64], mask: &[bool]) -> Result<Option<f64>> {
    let rho = terramesh_render::render_depth(mesh, camera)?;
    let (mut sum, mut n) = (0.0, 0usize);
    for ((&r, &g), &m) in rho.iter().zip(depth_m).zip(mask) {
        if m && g > 0.0 && r > 0.0 && r.is_finite() {
            sum += (r - g).abs();
            n += 1;
        }
    }
    Ok((n > 0).then(|| sum / n as f64))
}

#[cfg(test)]
mod tests {
    use super::*;
    use terramesh_mesh::GridMesh;

    #[test]
    fn l2_on_a_mask_counts_only_its_pixels() {
        let camera = Camera::new(16.0, 16.0, 8.0, 8.0, 16, 16).unwrap();
        let mesh = GridMesh::new(4, 16, 16).unwrap().flat(&camera, 10.0).unwrap();
        // Ground truth 12 m on the left half, 10 m on the right.
        let depth: Vec<f64> = (0..256).map(|i| if i % 16 < 8 { 12.0 } else { 10.0 }).collect();
        let all = vec![true; 256];
        let left: Vec<bool> = (0..256).map(|i| i % 16 < 8).collect();
        assert!((l2_on(&mesh, &camera, &depth, &all).unwrap().unwrap() - 1.0).abs() < 1e-9);
        assert!((l2_on(&mesh, &camera, &depth, &left).unwrap().unwrap() - 2.0).abs() < 1e-9);
        assert_eq!(l2_on(&mesh, &camera, &depth, &vec![false; 256]).unwrap(), None);
        // The full-mask value is the project's l2.
        let l2 = terramesh_loss::l2(&mesh, &camera, &depth).unwrap().value;
        assert!((l2 - 1.0).abs() < 1e-9);
        assert!(covered_pixels(&mesh, &camera).unwrap().iter().all(|&c| c));
    }
}
