//! Typed errors of the renderer.

use terramesh_mesh::MeshError;

/// Everything that can go wrong when rasterizing, shading or back-propagating through a render.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The mesh or the camera broke one of their own invariants.
    /// (The cause is in the message, so it is not also a `source`; `From` is written out below.)
    #[error("invalid mesh or camera: {0}")]
    Mesh(MeshError),
    /// The near plane must be a finite positive distance.
    #[error("the near plane must be finite and > 0 m, got near_m = {0}")]
    NearPlane(f64),
    /// Face ids are stored as `u32` with `u32::MAX` meaning "no face".
    #[error("a mesh may have at most {max} faces (u32 face ids, u32::MAX = no face), got {got}", max = u32::MAX - 1)]
    TooManyFaces {
        /// Faces in the mesh.
        got: usize,
    },
    /// The image has more pixels than this platform can index.
    #[error("image of {width} x {height} pixels is too large to index")]
    ImageTooLarge {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
    },
    /// A per-pixel buffer does not have one entry per pixel.
    #[error("{what} must have one entry per pixel ({expected}), got {got}")]
    PixelCount {
        /// Which buffer.
        what: &'static str,
        /// Pixels in the image.
        expected: usize,
        /// Entries given.
        got: usize,
    },
    /// Fragments are used with a mesh other than the one they were rasterized from.
    #[error("the fragments were rasterized from a mesh with {expected} {what}, this mesh has {got}")]
    MeshMismatch {
        /// `"faces"` or `"vertices"`.
        what: &'static str,
        /// Count at rasterization time.
        expected: usize,
        /// Count now.
        got: usize,
    },
    /// Fragments are used with a camera of another image size.
    #[error("the fragments are {expected_width} x {expected_height} pixels, the camera is {width} x {height}")]
    CameraMismatch {
        /// Fragment width.
        expected_width: u32,
        /// Fragment height.
        expected_height: u32,
        /// Camera width.
        width: u32,
        /// Camera height.
        height: u32,
    },
    /// Shading needs a per-vertex attribute the mesh does not have.
    #[error("the mesh has no per-vertex {0}, which this shading mode needs")]
    MissingAttribute(&'static str),
    /// A texture whose pixel buffer does not match its size.
    #[error("a texture of {width} x {height} needs {expected} texels (and a positive size), got {got}")]
    TextureSize {
        /// Width in texels.
        width: u32,
        /// Height in texels.
        height: u32,
        /// Texels expected (width * height).
        expected: usize,
        /// Texels given.
        got: usize,
    },
    /// A face stored in the fragments no longer projects in front of the near plane (the mesh moved).
    #[error("face {face} has a vertex closer than the near plane ({near_m} m) or off any finite projection")]
    FaceNotVisible {
        /// Face id.
        face: u32,
        /// Near plane the fragments were rasterized with (metres).
        near_m: f64,
    },
}

impl From<MeshError> for RenderError {
    fn from(error: MeshError) -> Self {
        Self::Mesh(error)
    }
}
