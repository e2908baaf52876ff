//! Typed errors of the initialisers.

use terramesh_mesh::MeshError;

use crate::Rejections;

/// Everything that can go wrong when initialising a mesh from sparse depths.
#[derive(Debug, thiserror::Error)]
pub enum InitError {
    /// Every measurement was rejected (or none was given); nothing constrains the mesh.
    #[error(
        "no valid sparse depth measurement: {given} given, rejected {} (non-finite {}, depth <= 0: {}, outside the image: {})",
        .rejected.total(), .rejected.non_finite, .rejected.non_positive_depth, .rejected.outside_image
    )]
    NoValidMeasurement {
        /// Measurements passed in.
        given: usize,
        /// Why they were rejected.
        rejected: Rejections,
    },
    /// The grid and the camera describe images of different sizes.
    #[error(
        "grid is built for a {grid_width} x {grid_height} image but the camera is {camera_width} x {camera_height}"
    )]
    GridCameraMismatch {
        /// Grid image width.
        grid_width: u32,
        /// Grid image height.
        grid_height: u32,
        /// Camera image width.
        camera_width: u32,
        /// Camera image height.
        camera_height: u32,
    },
    /// A configuration value breaks its rule.
    #[error("invalid configuration: `{field}` = {value} must be {rule}")]
    BadConfig {
        /// The offending field.
        field: &'static str,
        /// Its value.
        value: f64,
        /// The rule it must satisfy.
        rule: &'static str,
    },
    /// A configuration name (e.g. on a command line) that names no option.
    #[error("unknown {what} `{got}` (expected one of: {expected})")]
    UnknownName {
        /// Which option.
        what: &'static str,
        /// The name given.
        got: String,
        /// The accepted names.
        expected: &'static str,
    },
    /// A dense depth image whose buffer does not match its size.
    #[error("depth image of {width} x {height} needs {expected} values, got {got}")]
    DepthImageSize {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// Values expected (width * height).
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// The sparse Cholesky factorisation failed (the normal matrix is not numerically positive definite).
    #[error("sparse Cholesky factorisation failed at iteration {iteration}: {reason}")]
    Factorization {
        /// IRLS iteration (0 = the first solve).
        iteration: usize,
        /// What faer reported.
        reason: String,
    },
    /// A grid whose sparse Cholesky factor needs more entries than the solver's 32-bit indices address.
    #[error(
        "a {n} x {n} grid is too large for the initialiser: its sparse Cholesky factor would need more entries than 32-bit indices address; the largest grid is {max_n} x {max_n} vertices"
    )]
    GridTooLarge {
        /// Vertices per side asked for.
        n: usize,
        /// The largest side that fits ([`crate::MAX_GRID_SIDE`]).
        max_n: usize,
    },
    /// The solve produced a NaN or infinite inverse depth.
    #[error("the solve at iteration {iteration} produced a non-finite inverse depth at vertex {vertex}")]
    NonFiniteSolution {
        /// IRLS iteration (0 = the first solve).
        iteration: usize,
        /// First offending vertex.
        vertex: usize,
    },
    /// SD-tri needs at least three distinct valid pixel positions.
    #[error("SD-tri needs at least 3 distinct valid measurement positions, got {distinct}")]
    TooFewPoints {
        /// Distinct valid positions found.
        distinct: usize,
    },
    /// SD-tri's points all lie on one line, so there is no triangle.
    #[error("SD-tri cannot triangulate {points} collinear measurement positions")]
    Collinear {
        /// Distinct valid positions.
        points: usize,
    },
    /// The Delaunay triangulation rejected a coordinate.
    #[error("Delaunay triangulation rejected a coordinate: {0:?}")]
    Triangulation(spade::InsertionError),
    /// The reference initialiser's renderer or loss failed.
    #[error(transparent)]
    Loss(#[from] terramesh_loss::LossError),
    /// Building or lifting a mesh failed.
    #[error(transparent)]
    Mesh(#[from] MeshError),
}

/// Result alias of this crate.
pub type Result<T, E = InitError> = std::result::Result<T, E>;

/// A valid camera whose image size is the one the grid was built for.
pub(crate) fn check_grid_camera(grid: &terramesh_mesh::GridMesh, camera: &terramesh_mesh::Camera) -> Result<()> {
    camera.validate()?;
    if grid.width() != camera.width || grid.height() != camera.height {
        return Err(InitError::GridCameraMismatch {
            grid_width: grid.width(),
            grid_height: grid.height(),
            camera_width: camera.width,
            camera_height: camera.height,
        });
    }
    Ok(())
}
