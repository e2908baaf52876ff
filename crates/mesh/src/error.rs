//! Typed errors of the mesh crate.

use std::path::PathBuf;

/// Everything that can go wrong when building, checking or reading a mesh, camera or pose.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// A grid needs at least two vertices per side.
    #[error("a grid mesh needs n >= 2 vertices per side, got n = {0}")]
    GridTooSmall(usize),
    /// Vertex indices are `u32`, so a grid has at most 65535 vertices per side.
    #[error("a grid mesh has u32 vertex indices, so n <= 65535 vertices per side, got n = {0}")]
    GridTooLarge(usize),
    /// An image must have a positive size.
    #[error("image size must be positive, got {width} x {height}")]
    EmptyImage {
        /// Image width in pixels.
        width: u32,
        /// Image height in pixels.
        height: u32,
    },
    /// Focal lengths must be finite and positive, the principal point finite.
    #[error("camera intrinsics must be finite with fx, fy > 0, got fx = {fx}, fy = {fy}, cx = {cx}, cy = {cy}")]
    BadIntrinsics {
        /// Focal length along x (pixels).
        fx: f64,
        /// Focal length along y (pixels).
        fy: f64,
        /// Principal point x (pixels).
        cx: f64,
        /// Principal point y (pixels).
        cy: f64,
    },
    /// A face refers to a vertex that does not exist.
    #[error("face {face} refers to vertex {index}, but the mesh has {n_vertices} vertices")]
    FaceIndexOutOfRange {
        /// Face number.
        face: usize,
        /// The offending vertex index.
        index: u32,
        /// Number of vertices in the mesh.
        n_vertices: usize,
    },
    /// A vertex has a NaN or infinite coordinate.
    #[error("vertex {index} is not finite: {value:?}")]
    NonFiniteVertex {
        /// Vertex number.
        index: usize,
        /// Its coordinates.
        value: [f64; 3],
    },
    /// An attribute array does not have one entry per vertex.
    #[error("{what} has {got} entries but the mesh has {n_vertices} vertices")]
    AttributeLength {
        /// Which attribute.
        what: &'static str,
        /// Entries found.
        got: usize,
        /// Vertices in the mesh.
        n_vertices: usize,
    },
    /// A depth array does not have one entry per grid vertex.
    #[error("expected {expected} vertex depths, got {got}")]
    DepthCount {
        /// Vertices in the grid.
        expected: usize,
        /// Depths given.
        got: usize,
    },
    /// A malformed line in a text file (Cams, OBJ, ASCII PLY).
    #[error("{path}:{line}: {message}")]
    Parse {
        /// File (or `<memory>`).
        path: PathBuf,
        /// 1-based line number (0 when unknown).
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// A rotation that is not orthonormal with determinant +1.
    #[error("matrix is not a rotation (orthonormality error {0:e})")]
    NotARotation(f64),
    /// A file extension this crate cannot write or read.
    #[error("unsupported mesh file extension {0:?} (expected .obj, .ply or .glb)")]
    UnsupportedExtension(String),
    /// A texture whose pixel buffer does not match its size.
    #[error("texture of {width} x {height} needs {expected} bytes, got {got}")]
    TextureSize {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// Bytes expected (width * height * 3).
        expected: usize,
        /// Bytes given.
        got: usize,
    },
    /// The Cams format stores one focal length; fx and fy differ.
    #[error("the Cams format stores a single focal length, but fx = {fx} and fy = {fy} differ")]
    NonSquarePixels {
        /// Focal length along x.
        fx: f64,
        /// Focal length along y.
        fy: f64,
    },
    /// A malformed binary file (binary PLY), with the byte offset where reading failed.
    #[error("{path}: at byte {offset}: {message}")]
    Binary {
        /// File (or `<memory>`).
        path: PathBuf,
        /// Byte offset from the start of the file.
        offset: usize,
        /// What was wrong.
        message: String,
    },
    /// A `.glb` file that is not valid glTF 2.0 or uses features this crate does not read.
    #[error("{path}: {message}")]
    Gltf {
        /// File (or `<memory>`).
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// A PNG texture that could not be encoded or decoded.
    #[error("PNG texture: {0}")]
    Png(String),
    /// A texture was given for a mesh without texture coordinates, so it could not be mapped.
    #[error("a texture needs per-vertex texture coordinates, but the mesh has none")]
    TextureWithoutUvs,
    /// glTF stores f32 positions; this vertex overflows f32.
    #[error("vertex {index} = {value:?} is outside the f32 range that glTF stores")]
    F32Overflow {
        /// Vertex number.
        index: usize,
        /// Its coordinates.
        value: [f64; 3],
    },
    /// A file that would exceed its format's size limit (4 GiB for `.glb`).
    #[error("{what} needs {bytes} bytes, more than the format's limit of {limit}")]
    TooLarge {
        /// What is too large.
        what: &'static str,
        /// Bytes needed.
        bytes: u64,
        /// The format's limit.
        limit: u64,
    },
    /// An IO failure, with the file it concerned.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause (in the message, so not also a `source`: see [`crate`]'s note on errors).
        error: std::io::Error,
    },
}

impl MeshError {
    pub(crate) fn parse(path: &std::path::Path, line: usize, message: impl Into<String>) -> Self {
        Self::Parse { path: path.to_path_buf(), line, message: message.into() }
    }
    pub(crate) fn binary(path: &std::path::Path, offset: usize, message: impl Into<String>) -> Self {
        Self::Binary { path: path.to_path_buf(), offset, message: message.into() }
    }
    pub(crate) fn gltf(path: &std::path::Path, message: impl Into<String>) -> Self {
        Self::Gltf { path: path.to_path_buf(), message: message.into() }
    }
    pub(crate) fn io(path: &std::path::Path, error: std::io::Error) -> Self {
        Self::Io { path: path.to_path_buf(), error }
    }
}

/// Result alias of this crate.
pub type Result<T, E = MeshError> = std::result::Result<T, E>;
