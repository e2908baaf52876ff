//! The differentiable renderer of TerraMesh: an exact hard z-buffer rasterizer of triangle meshes
//! through a pinhole camera (face id and perspective-correct depth per pixel, barycentrics on demand,
//! vertex-colour and texture shading) and its analytic backward pass, d(loss)/d(vertex positions)
//! from per-pixel gradients of depth or colour with the visible face held fixed — what PyTorch3D's
//! hard rasterizer gives the paper's rendered-depth loss l2 (eq. (2)). The initialiser, the losses,
//! the training loop and the dataset generator all render through it, so they agree pixel for pixel.
//!
//! It is not a soft rasterizer (no blur, no gradients from coverage changes at silhouettes), does no
//! lighting, and knows nothing of losses, solvers or learning. Meshes are given in the camera frame
//! (x right, y down, z forward, metres); pixel (row i, col j) is sampled at its centre
//! (j + 0.5, i + 0.5). Faces with a vertex closer than [`RasterOptions::near_m`] are dropped whole.
//! Coverage follows the top-left rule exactly: faces sharing an edge cover each pixel on it once.

mod backward;
mod error;
mod fragments;
mod raster;
mod texture;

pub use error::RenderError;
pub use fragments::{Fragments, RgbdImage, render_depth, render_depth_with, render_rgbd};
pub use raster::{coverage_counts, rasterize, rasterize_with};
pub use texture::Texture;

/// Face id stored where a pixel sees no face.
pub const NO_FACE: u32 = u32::MAX;

/// How to rasterize.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RasterOptions {
    /// Near plane (camera z, metres, > 0): faces with any vertex at z < near_m are dropped whole,
    /// which keeps vertices on or behind the camera plane from projecting to garbage.
    pub near_m: f64,
    /// Rasterize screen bands in parallel with rayon when the job is large enough to pay for handing
    /// it to the thread pool: images of 2^20 pixels or more, or meshes of 2^15 faces or more (the
    /// 32 x 32 grid at 512 x 512 runs on one thread either way). The result is bit-identical with and
    /// without it. Also parallelises shading of the resulting fragments.
    pub parallel: bool,
}

impl Default for RasterOptions {
    fn default() -> Self {
        Self { near_m: 1e-3, parallel: true }
    }
}
