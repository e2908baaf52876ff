//! l3, the 3-D chamfer loss between a mesh and a depth image (eqs. (3)-(4)).

use terramesh_mesh::TriMesh;
use terramesh_mesh::glam::DVec3;

use crate::pseudo_gt::DEFAULT_SAMPLES;
use crate::{ChamferOutput, PointCloud, Result, SurfaceSamples, chamfer, chamfer_distance_pytorch3d};

/// How the mesh side P_M of l3 is sampled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct L3Options {
    /// Number of area-uniform samples on the mesh.
    pub samples: usize,
    /// Seed of the sampling (keep it fixed for evaluation; vary it per step in training if wanted).
    pub seed: u64,
}

impl Default for L3Options {
    /// 10 000 samples (paper Sec. IV), seed 0.
    fn default() -> Self {
        Self { samples: DEFAULT_SAMPLES, seed: 0 }
    }
}

/// A mesh-to-point-set chamfer value and its gradient with respect to the mesh vertices.
#[derive(Clone, Debug, PartialEq)]
pub struct L3Output {
    /// The loss value (metres for l3, m² for the PyTorch3D variant).
    pub value: f64,
    /// λ(P_M, Q_D): mesh samples to target.
    pub mesh_to_target: f64,
    /// λ(Q_D, P_M): target to mesh samples.
    pub target_to_mesh: f64,
    /// d value / d vertex, one per mesh vertex.
    pub grad: Vec<DVec3>,
}

/// l3 (eq. (3)) of `mesh` against the target samples Q_D, drawing P_M as `options` says.
///
/// The gradient is that of the loss with the drawn samples held fixed as barycentric combinations of
/// their face's vertices (see [`SurfaceSamples`]).
pub fn l3(mesh: &TriMesh, target: &PointCloud, options: &L3Options) -> Result<L3Output> {
    let samples = SurfaceSamples::draw(mesh, options.samples, options.seed)?;
    l3_with_samples(mesh, &samples, target)
}

/// l3 (eq. (3)) with the mesh samples given (the exact function whose gradient is returned).
pub fn l3_with_samples(mesh: &TriMesh, samples: &SurfaceSamples, target: &PointCloud) -> Result<L3Output> {
    let points = samples.points(mesh)?;
    finish(mesh, samples, chamfer(&points, target)?)
}

/// PyTorch3D's `chamfer_distance` between mesh samples and the target (sum of both directions' mean
/// squared distances), the number the original TerrainMesh code reports as its chamfer loss. Not l3.
pub fn chamfer_distance_pytorch3d_mesh(
    mesh: &TriMesh,
    samples: &SurfaceSamples,
    target: &PointCloud,
) -> Result<L3Output> {
    let points = samples.points(mesh)?;
    finish(mesh, samples, chamfer_distance_pytorch3d(&points, target)?)
}

fn finish(mesh: &TriMesh, samples: &SurfaceSamples, c: ChamferOutput) -> Result<L3Output> {
    let grad = samples.scatter(mesh, &c.grad_points)?;
    Ok(L3Output { value: c.value, mesh_to_target: c.p_to_q, target_to_mesh: c.q_to_p, grad })
}
