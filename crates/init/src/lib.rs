//! Mesh initialisation from sparse depths (paper Sec. V-A): the fast initialiser, which solves eq. (8) as
//! one sparse linear least-squares problem in the grid's vertex inverse depths (sparse Cholesky with a
//! symbolic factorisation cached per grid, plus iteratively reweighted least squares for the L1 / (skewed) Huber
//! data term and the l2,1 Laplacian; on request also the fit's effective number of parameters, the trace
//! of its hat matrix), the paper's original gradient-descent initialiser as a reference,
//! the SD-tri baseline (Delaunay triangulation of the sparse pixels), and synthetic scenes to test and
//! compare them.
//!
//! This crate needs neither a GPU nor libtorch: `terramesh-init` plus `terramesh-mesh` give the fast
//! initialiser on its own (the renderer and the losses enter only through the gradient-descent
//! reference and its objective). It does not refine meshes (that is `terramesh-refine`), and it does not
//! read datasets (`terramesh-data`).
//!
//! ```
//! use terramesh_init::{DepthMeasurement, InitConfig, Initializer};
//! use terramesh_mesh::{Camera, GridMesh};
//!
//! let camera = Camera::new(2560.0, 2560.0, 256.0, 256.0, 512, 512)?;
//! let mut init = Initializer::new(GridMesh::new(32, 512, 512)?, camera)?;
//! let sparse: Vec<DepthMeasurement> =
//!     (0..400).map(|i| DepthMeasurement::at_pixel(12 + 25 * (i / 20), 12 + 25 * (i % 20), 100.0)).collect();
//! let result = init.initialize(&sparse, &InitConfig::default())?;
//! assert!(result.depths_m.iter().all(|d| (d - 100.0).abs() < 1e-6));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod config;
mod error;
mod gradient;
mod sdtri;
mod solver;
mod sparse_depth;
pub mod synthetic;

pub use config::{DataLoss, DataUnits, InitConfig, SmoothnessNorm};
pub use error::{InitError, Result};
pub use gradient::{
    GradientDescentConfig, GradientDescentResult, gradient_descent_init, paper_objective, paper_objective_and_gradient,
};
pub use sdtri::{SdTriDiagnostics, SdTriResult, sd_tri};
pub use solver::{
    Factorization, FillOrdering, InitDiagnostics, InitResult, Initializer, MAX_GRID_SIDE, SolverOptions, check_grid_side,
    interpolate_depth,
};
pub use sparse_depth::{DepthMeasurement, Rejection, Rejections, depth_image_from_sparse, sparse_from_depth_image};
