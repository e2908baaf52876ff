//! The TerraMesh losses of Feng & Atanasov (ICRA 2021), Sec. III-A, each with its exact gradient with
//! respect to the mesh vertices: `l2` (rendered-depth error, eq. (2)), `l3` (symmetric Euclidean chamfer
//! against the pseudo-ground-truth mesh of a depth image, eqs. (3)-(4)), `l_V` (ℓ2,1 norm of the
//! degree-normalised Laplacian, eq. (5)), `l_E` (mean edge length, eq. (6)) and their weighted total
//! (eq. (7)). They are both the training objective and the benchmark's evaluation metrics.
//!
//! This crate computes values and vertex gradients only: it does not rasterise (that is
//! `terramesh-render`, whose backward pass carries l2's gradient), optimise, or know about networks.
//! Variants that reproduce the original code's numbers (PyTorch3D's squared chamfer, squared edge
//! length) are offered under their own names and are never used by the paper's definitions.
//!
//! ```
//! use terramesh_loss::{L3Options, LossWeights, Objective, PointCloud, PseudoGtOptions};
//! use terramesh_mesh::{Camera, GridMesh};
//!
//! let camera = Camera::new(64.0, 64.0, 32.0, 32.0, 64, 64).unwrap();
//! let grid = GridMesh::new(8, 64, 64).unwrap();
//! let mesh = grid.flat(&camera, 10.0).unwrap();
//! let target_depth_m = vec![11.0; 64 * 64];
//! // Built once per target, reused for every mesh scored against it.
//! let target = PointCloud::from_depth(&target_depth_m, &camera, &PseudoGtOptions::default()).unwrap();
//! let laplacian = grid.normalized_laplacian();
//! let objective = Objective {
//!     camera: &camera,
//!     target_depth_m: &target_depth_m,
//!     target_samples: Some(&target),
//!     normalized_laplacian: &laplacian,
//!     edges: grid.edges(),
//!     weights: LossWeights::REFINE,
//!     l3: L3Options::default(),
//! };
//! let loss = objective.evaluate(&mesh, None).unwrap();
//! assert!((loss.terms.l2.unwrap() - 1.0).abs() < 1e-9); // the plane is 1 m in front of the target
//! assert_eq!(loss.grad.len(), mesh.vertices.len());
//! ```

mod chamfer;
mod depth;
mod error;
mod l2;
mod l3;
mod pseudo_gt;
mod regularizers;
mod sampling;
mod total;

pub use chamfer::{ChamferOutput, DepthSamples, PointCloud, chamfer, chamfer_distance_pytorch3d};
pub use depth::check_depth_image;
pub use error::{LossError, Result};
pub use l2::{L2Output, l2, l2_with_fragments};
pub use l3::{L3Options, L3Output, chamfer_distance_pytorch3d_mesh, l3, l3_with_samples};
pub use pseudo_gt::{DEFAULT_SAMPLES, PseudoGtOptions, pseudo_gt_mesh};
pub use regularizers::{
    LossValue, edge_loss, edge_loss_pytorch3d, laplacian_loss, normalized_laplacian, normalized_laplacian_from_edges,
};
pub use sampling::SurfaceSamples;
pub use total::{LossTerms, LossWeights, Objective, TotalLoss};
