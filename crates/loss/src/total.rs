//! The weighted total loss of eq. (7) and the paper's two weight sets.

use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{Camera, CsrMatrix, TriMesh};
use terramesh_render::{Fragments, rasterize};

use crate::{L3Options, LossError, PointCloud, Result, edge_loss, l2_with_fragments, l3, laplacian_loss};

/// The weights [w2, w3, wV, wE] of eq. (7).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossWeights {
    /// Weight of l2 (rendered depth).
    pub w2: f64,
    /// Weight of l3 (chamfer).
    pub w3: f64,
    /// Weight of l_V (Laplacian).
    pub w_v: f64,
    /// Weight of l_E (edge length).
    pub w_e: f64,
}

impl LossWeights {
    /// The mesh initialisation objective, eq. (8): [1, 0, 0.5, 0] (paper Sec. IV).
    pub const INIT: Self = Self { w2: 1.0, w3: 0.0, w_v: 0.5, w_e: 0.0 };
    /// The refinement training loss: [3, 1, 0.5, 0.01] (paper Sec. IV).
    pub const REFINE: Self = Self { w2: 3.0, w3: 1.0, w_v: 0.5, w_e: 0.01 };

    /// The initialisation preset, [`LossWeights::INIT`].
    pub fn init() -> Self {
        Self::INIT
    }

    /// The refinement preset, [`LossWeights::REFINE`].
    pub fn refine() -> Self {
        Self::REFINE
    }

    /// Checks that every weight is finite and non-negative.
    pub fn validate(&self) -> Result<()> {
        for (name, value) in [("w2", self.w2), ("w3", self.w3), ("wV", self.w_v), ("wE", self.w_e)] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(LossError::BadWeight { name, value });
            }
        }
        Ok(())
    }
}

/// Every term of eq. (7); `None` for the terms whose weight is 0 (they are not computed).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossTerms {
    /// l2 (metres).
    pub l2: Option<f64>,
    /// l2's coverage, |valid in both| / |valid in target|.
    pub coverage: Option<f64>,
    /// l3 (metres).
    pub l3: Option<f64>,
    /// l_V (metres).
    pub l_v: Option<f64>,
    /// l_E (metres).
    pub l_e: Option<f64>,
}

/// The total of eq. (7), its terms and d total / d vertex.
#[derive(Clone, Debug, PartialEq)]
pub struct TotalLoss {
    /// w2 l2 + w3 l3 + wV l_V + wE l_E.
    pub total: f64,
    /// The unweighted terms.
    pub terms: LossTerms,
    /// d total / d vertex, one per vertex.
    pub grad: Vec<DVec3>,
}

/// Everything eq. (7) compares a mesh against, built once per target and reused for every mesh.
#[derive(Clone, Copy, Debug)]
pub struct Objective<'a> {
    /// The camera the mesh (camera frame) is rendered with.
    pub camera: &'a Camera,
    /// Target depth per pixel (0 = no data) for l2: dense ground truth, or sparse depth.
    pub target_depth_m: &'a [f64],
    /// Q_D for l3 ([`PointCloud::from_depth`] of the dense target); needed only when w3 > 0.
    pub target_samples: Option<&'a PointCloud>,
    /// G⁻¹ L for l_V (e.g. `GridMesh::normalized_laplacian`); needed only when wV > 0.
    pub normalized_laplacian: &'a CsrMatrix,
    /// The undirected edges for l_E (e.g. `GridMesh::edges`); needed only when wE > 0.
    pub edges: &'a [[u32; 2]],
    /// The weights.
    pub weights: LossWeights,
    /// How the mesh side of l3 is sampled.
    pub l3: L3Options,
}

impl Objective<'_> {
    /// Evaluates eq. (7) for `mesh`, skipping zero-weight terms. `fragments`, if given, must be the
    /// rasterization of this mesh with this camera; otherwise the mesh is rasterized here (only when
    /// w2 > 0).
    pub fn evaluate(&self, mesh: &TriMesh, fragments: Option<&Fragments>) -> Result<TotalLoss> {
        let w = self.weights;
        w.validate()?;
        mesh.validate()?;
        let mut terms = LossTerms::default();
        let mut total = 0.0;
        let mut grad = vec![DVec3::ZERO; mesh.vertices.len()];
        let mut add = |weight: f64, value: f64, g: &[DVec3]| {
            total += weight * value;
            for (acc, gi) in grad.iter_mut().zip(g) {
                *acc += *gi * weight;
            }
        };
        if w.w2 > 0.0 {
            let owned;
            let frags = match fragments {
                Some(f) => f,
                None => {
                    owned = rasterize(mesh, self.camera)?;
                    &owned
                }
            };
            let out = l2_with_fragments(mesh, self.camera, frags, self.target_depth_m)?;
            add(w.w2, out.value, &out.grad);
            terms.l2 = Some(out.value);
            terms.coverage = Some(out.coverage);
        }
        if w.w3 > 0.0 {
            let target = self.target_samples.ok_or(LossError::MissingL3Target(w.w3))?;
            let out = l3(mesh, target, &self.l3)?;
            add(w.w3, out.value, &out.grad);
            terms.l3 = Some(out.value);
        }
        if w.w_v > 0.0 {
            let out = laplacian_loss(&mesh.vertices, self.normalized_laplacian)?;
            add(w.w_v, out.value, &out.grad);
            terms.l_v = Some(out.value);
        }
        if w.w_e > 0.0 {
            let out = edge_loss(&mesh.vertices, self.edges)?;
            add(w.w_e, out.value, &out.grad);
            terms.l_e = Some(out.value);
        }
        Ok(TotalLoss { total, terms, grad })
    }
}
