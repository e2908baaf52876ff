//! Typed errors of the loss crate.

use terramesh_mesh::MeshError;
use terramesh_render::RenderError;

/// Everything that makes a loss undefined for its inputs.
#[derive(Debug, thiserror::Error)]
pub enum LossError {
    /// Surface sampling needs faces with positive total area.
    #[error("{what} needs faces of positive, finite total area, got {faces} faces with total area {area}")]
    EmptySurface {
        /// Which computation asked.
        what: &'static str,
        /// Number of faces.
        faces: usize,
        /// Their total area (m²).
        area: f64,
    },
    /// A point set that must not be empty is empty.
    #[error("{what} needs at least one point, got none")]
    EmptyPointSet {
        /// Which point set.
        what: &'static str,
    },
    /// A point is NaN or infinite.
    #[error("{what} point {index} is not finite: {value:?}")]
    NonFinitePoint {
        /// Which point set.
        what: &'static str,
        /// Point number.
        index: usize,
        /// Its coordinates.
        value: [f64; 3],
    },
    /// A point set too large for the kd-tree's u32 item indices.
    #[error("{what} has {count} points, more than the kd-tree's limit of u32::MAX")]
    TooManyPoints {
        /// Which point set.
        what: &'static str,
        /// Number of points.
        count: usize,
    },
    /// A sample count of zero.
    #[error("the number of surface samples must be positive, got {0}")]
    ZeroSamples(usize),
    /// Sample faces and barycentric weights of different lengths.
    #[error("surface samples need one barycentric triple per face index, got {faces} faces and {weights} triples")]
    SamplePartsLength {
        /// Face indices given.
        faces: usize,
        /// Barycentric triples given.
        weights: usize,
    },
    /// A pixel stride of zero.
    #[error("the pseudo-ground-truth pixel stride must be at least 1, got {0}")]
    ZeroStride(usize),
    /// A depth image that does not have one value per pixel.
    #[error("a depth image for a {width} x {height} camera needs {expected} values, got {got}")]
    DepthSize {
        /// Camera width (pixels).
        width: u32,
        /// Camera height (pixels).
        height: u32,
        /// width * height.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// A depth that is neither 0 (no data) nor finite and positive.
    #[error("depth at pixel {pixel} must be 0 (no data) or finite and positive, got {value}")]
    BadDepth {
        /// Pixel index (row * width + col).
        pixel: usize,
        /// The value found.
        value: f64,
    },
    /// The target depth image has no valid pixel.
    #[error("the target depth image has no valid (non-zero) pixel")]
    EmptyTarget,
    /// l2 is undefined when no pixel is valid in both the rendering and the target (eq. (2)).
    #[error(
        "l2 is undefined: none of the {target_valid} valid target pixels is covered by the mesh ({rendered_valid} rendered pixels)"
    )]
    NoOverlap {
        /// Pixels where the mesh rendered a depth.
        rendered_valid: usize,
        /// Pixels where the target has a depth.
        target_valid: usize,
    },
    /// Fragments rasterised for another image size.
    #[error("fragments are {got_width} x {got_height} but the camera is {width} x {height}")]
    FragmentsSize {
        /// Camera width.
        width: u32,
        /// Camera height.
        height: u32,
        /// Fragments width.
        got_width: u32,
        /// Fragments height.
        got_height: u32,
    },
    /// l_V needs a square matrix with one row per vertex.
    #[error("the Laplacian is {nrows} x {ncols} but the mesh has {n_vertices} vertices")]
    LaplacianShape {
        /// Matrix rows.
        nrows: usize,
        /// Matrix columns.
        ncols: usize,
        /// Mesh vertices.
        n_vertices: usize,
    },
    /// An edge refers to a vertex that does not exist.
    #[error("edge {edge} refers to vertex {index}, but the mesh has {n_vertices} vertices")]
    EdgeIndexOutOfRange {
        /// Edge number.
        edge: usize,
        /// The offending vertex index.
        index: u32,
        /// Vertices in the mesh.
        n_vertices: usize,
    },
    /// A sample refers to a face that does not exist in the mesh it is evaluated on.
    #[error("surface sample {sample} lies on face {face}, but the mesh has {n_faces} faces")]
    SampleFaceOutOfRange {
        /// Sample number.
        sample: usize,
        /// The offending face index.
        face: u32,
        /// Faces in the mesh.
        n_faces: usize,
    },
    /// l_V of a mesh without vertices, or l_E of a mesh without edges.
    #[error("{what} is undefined for a mesh with no {items}")]
    EmptyMesh {
        /// Which loss.
        what: &'static str,
        /// What is missing ("vertices", "edges").
        items: &'static str,
    },
    /// A loss weight that is negative or not finite.
    #[error("loss weight {name} must be finite and >= 0, got {value}")]
    BadWeight {
        /// Weight name (w2, w3, wV, wE).
        name: &'static str,
        /// The value.
        value: f64,
    },
    /// l3 has a positive weight but no target samples were given.
    #[error("w3 = {0} > 0 but no target samples (DepthSamples) were given for l3")]
    MissingL3Target(f64),
    /// The mesh itself is malformed.
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// Rasterizing the mesh or back-propagating through the rendering failed.
    #[error(transparent)]
    Render(#[from] RenderError),
}

/// Result alias of this crate.
pub type Result<T, E = LossError> = std::result::Result<T, E>;
