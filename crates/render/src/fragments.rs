//! The rasterizer's output (face id and depth per pixel), perspective-correct interpolation over it,
//! and shading with vertex colours or a texture.

use rayon::prelude::*;
use terramesh_mesh::glam::DVec2;
use terramesh_mesh::{Camera, MeshError, TriMesh};

use crate::raster::{FaceSetup, setup_face};
use crate::{NO_FACE, RasterOptions, RenderError, Texture};

/// Per-pixel result of [`crate::rasterize_with`]: the nearest face id and its depth.
///
/// Barycentrics are not stored; [`Fragments::barycentric`], the shading functions and the backward
/// passes recompute them from the face id, the mesh and the camera, which must be the ones that were
/// rasterized (the face assignment is then held fixed, as a hard rasterizer's backward pass does).
#[derive(Clone, Debug, PartialEq)]
pub struct Fragments {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    face: Vec<u32>,
    depth: Vec<f64>,
    n_faces: usize,
    n_vertices: usize,
    near_m: f64,
    parallel: bool,
}

/// Perspective-correct interpolation of a face at one pixel.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Interp {
    /// Screen-space barycentrics b'.
    pub(crate) b_screen: [f64; 3],
    /// Perspective-correct barycentrics b_k = b'_k w_k / sum_j b'_j w_j.
    pub(crate) b: [f64; 3],
    /// Interpolated inverse depth sum_k b'_k w_k.
    pub(crate) inv_depth: f64,
}

impl Interp {
    #[inline]
    pub(crate) fn at(setup: FaceSetup, p: DVec2) -> Self {
        let b_screen = setup.screen_barycentric(p);
        let inv_depth = b_screen[0] * setup.w[0] + b_screen[1] * setup.w[1] + b_screen[2] * setup.w[2];
        let d = 1.0 / inv_depth;
        let b = [0, 1, 2].map(|k| b_screen[k] * setup.w[k] * d);
        Self { b_screen, b, inv_depth }
    }
}

/// Remembers the last face set up: neighbouring pixels mostly share a face.
pub(crate) struct FaceCache<'a> {
    mesh: &'a TriMesh,
    camera: &'a Camera,
    near_m: f64,
    last: Option<(u32, FaceSetup)>,
}

impl<'a> FaceCache<'a> {
    pub(crate) fn new(mesh: &'a TriMesh, camera: &'a Camera, near_m: f64) -> Self {
        Self { mesh, camera, near_m, last: None }
    }

    #[inline]
    pub(crate) fn get(&mut self, f: u32) -> Result<FaceSetup, RenderError> {
        if let Some((g, s)) = self.last
            && g == f
        {
            return Ok(s);
        }
        let s = setup_face(self.mesh, self.camera, self.near_m, f)?;
        self.last = Some((f, s));
        Ok(s)
    }
}

impl Fragments {
    pub(crate) fn from_buffers(
        camera: &Camera,
        face: Vec<u32>,
        depth: Vec<f64>,
        mesh: &TriMesh,
        opts: &RasterOptions,
    ) -> Self {
        Self {
            width: camera.width,
            height: camera.height,
            face,
            depth,
            n_faces: mesh.faces.len(),
            n_vertices: mesh.vertices.len(),
            near_m: opts.near_m,
            parallel: opts.parallel,
        }
    }

    /// Number of pixels, width * height.
    pub fn len(&self) -> usize {
        self.face.len()
    }

    /// Whether the image has no pixels (never true for a validated camera).
    pub fn is_empty(&self) -> bool {
        self.face.is_empty()
    }

    /// The face seen at `pixel` (= row * width + col); `None` where no face is hit or out of range.
    #[inline]
    pub fn face(&self, pixel: usize) -> Option<u32> {
        self.face.get(pixel).copied().filter(|&f| f != NO_FACE)
    }

    /// Face id per pixel, row-major, [`NO_FACE`] where nothing is hit.
    pub fn face_ids(&self) -> &[u32] {
        &self.face
    }

    /// Depth per pixel: camera z in metres of the visible surface, 0.0 where no face is hit.
    pub fn depth(&self) -> &[f64] {
        &self.depth
    }

    /// Number of pixels that see a face.
    pub fn covered_pixels(&self) -> usize {
        self.face.iter().filter(|&&f| f != NO_FACE).count()
    }

    /// The near plane (metres) the fragments were rasterized with.
    pub fn near_m(&self) -> f64 {
        self.near_m
    }

    /// Perspective-correct barycentrics of the visible face at `pixel`, in the order of its vertices.
    ///
    /// `sum_k b_k P_k` is the visible 3-D point (camera frame) on the pixel centre's ray. `None` where
    /// no face is hit, or when `mesh` / `camera` are not the ones rasterized.
    pub fn barycentric(&self, mesh: &TriMesh, camera: &Camera, pixel: usize) -> Option<[f64; 3]> {
        self.check(mesh, camera).ok()?;
        let f = self.face(pixel)?;
        let setup = setup_face(mesh, camera, self.near_m, f).ok()?;
        Some(Interp::at(setup, self.pixel_center(pixel)).b)
    }

    /// Vertex colours interpolated perspective-correctly, as `f32` RGB; black where no face is hit.
    pub fn shade_vertex_colors(&self, mesh: &TriMesh, camera: &Camera) -> Result<Vec<[f32; 3]>, RenderError> {
        self.shade_colors_as(mesh, camera, |c| c.map(|x| x as f32))
    }

    /// [`Fragments::shade_vertex_colors`] in full precision (for losses and gradient checks).
    pub fn shade_vertex_colors_f64(&self, mesh: &TriMesh, camera: &Camera) -> Result<Vec<[f64; 3]>, RenderError> {
        self.shade_colors_as(mesh, camera, |c| c)
    }

    fn shade_colors_as<T: Copy + Default + Send>(
        &self,
        mesh: &TriMesh,
        camera: &Camera,
        out: impl Fn([f64; 3]) -> T + Sync,
    ) -> Result<Vec<T>, RenderError> {
        self.check(mesh, camera)?;
        let colors = Self::attribute(mesh.colors.as_deref(), "colors", mesh)?;
        self.map_hits(mesh, camera, |it, vi| out(interpolate(&it.b, vi, |v| colors[v].map(f64::from))))
    }

    /// The texture sampled bilinearly at perspective-correct interpolated vertex UVs, as `f32` RGB;
    /// black where no face is hit.
    pub fn shade_texture(
        &self,
        mesh: &TriMesh,
        camera: &Camera,
        texture: &Texture,
    ) -> Result<Vec<[f32; 3]>, RenderError> {
        self.shade_texture_as(mesh, camera, texture, |c| c.map(|x| x as f32))
    }

    /// [`Fragments::shade_texture`] in full precision (for losses and gradient checks).
    pub fn shade_texture_f64(
        &self,
        mesh: &TriMesh,
        camera: &Camera,
        texture: &Texture,
    ) -> Result<Vec<[f64; 3]>, RenderError> {
        self.shade_texture_as(mesh, camera, texture, |c| c)
    }

    fn shade_texture_as<T: Copy + Default + Send>(
        &self,
        mesh: &TriMesh,
        camera: &Camera,
        texture: &Texture,
        out: impl Fn([f64; 3]) -> T + Sync,
    ) -> Result<Vec<T>, RenderError> {
        self.check(mesh, camera)?;
        texture.validate()?;
        let uvs = Self::attribute(mesh.uvs.as_deref(), "uvs", mesh)?;
        self.map_hits(mesh, camera, |it, vi| out(texture.sample(interpolate(&it.b, vi, |v| uvs[v].map(f64::from)))))
    }

    /// A per-vertex attribute, present and of the right length.
    pub(crate) fn attribute<'m, T>(
        values: Option<&'m [T]>,
        what: &'static str,
        mesh: &TriMesh,
    ) -> Result<&'m [T], RenderError> {
        let values = values.ok_or(RenderError::MissingAttribute(what))?;
        if values.len() != mesh.vertices.len() {
            return Err(MeshError::AttributeLength { what, got: values.len(), n_vertices: mesh.vertices.len() }.into());
        }
        Ok(values)
    }

    /// Checks that `mesh` and `camera` match what was rasterized (counts and image size); vertex
    /// indices are checked on the faces actually seen (see `setup_face`).
    pub(crate) fn check(&self, mesh: &TriMesh, camera: &Camera) -> Result<(), RenderError> {
        if (camera.width, camera.height) != (self.width, self.height) {
            return Err(RenderError::CameraMismatch {
                expected_width: self.width,
                expected_height: self.height,
                width: camera.width,
                height: camera.height,
            });
        }
        if mesh.faces.len() != self.n_faces {
            return Err(RenderError::MeshMismatch { what: "faces", expected: self.n_faces, got: mesh.faces.len() });
        }
        if mesh.vertices.len() != self.n_vertices {
            return Err(RenderError::MeshMismatch {
                what: "vertices",
                expected: self.n_vertices,
                got: mesh.vertices.len(),
            });
        }
        camera.validate()?;
        Ok(())
    }

    /// Pixel centre of `pixel` (row-major index).
    #[inline]
    pub(crate) fn pixel_center(&self, pixel: usize) -> DVec2 {
        let w = self.width as usize;
        Camera::pixel_center(pixel / w, pixel % w)
    }

    /// Evaluates `f(interpolation, face vertex ids)` at every covered pixel (zero elsewhere), by rows,
    /// in parallel when the fragments were rasterized with `parallel`.
    fn map_hits<T: Copy + Default + Send>(
        &self,
        mesh: &TriMesh,
        camera: &Camera,
        f: impl Fn(&Interp, [usize; 3]) -> T + Sync,
    ) -> Result<Vec<T>, RenderError> {
        let width = self.width as usize;
        let mut out = vec![T::default(); self.face.len()];
        let row = |(r, out_row): (usize, &mut [T])| -> Result<(), RenderError> {
            let mut cache = FaceCache::new(mesh, camera, self.near_m);
            for (c, px) in out_row.iter_mut().enumerate() {
                let fid = self.face[r * width + c];
                if fid == NO_FACE {
                    continue;
                }
                let setup = cache.get(fid)?;
                let it = Interp::at(setup, Camera::pixel_center(r, c));
                *px = f(&it, mesh.faces[fid as usize].map(|v| v as usize));
            }
            Ok(())
        };
        if self.parallel {
            out.par_chunks_mut(width).enumerate().try_for_each(row)?;
        } else {
            out.chunks_mut(width).enumerate().try_for_each(row)?;
        }
        Ok(out)
    }
}

/// sum_k b_k attr(v_k).
#[inline]
pub(crate) fn interpolate<const D: usize>(b: &[f64; 3], v: [usize; 3], attr: impl Fn(usize) -> [f64; D]) -> [f64; D] {
    let (a0, a1, a2) = (attr(v[0]), attr(v[1]), attr(v[2]));
    std::array::from_fn(|c| b[0] * a0[c] + b[1] * a1[c] + b[2] * a2[c])
}

/// Depth image of `mesh` with the default options (camera z in metres, 0.0 where nothing is hit).
pub fn render_depth(mesh: &TriMesh, camera: &Camera) -> Result<Vec<f64>, RenderError> {
    render_depth_with(mesh, camera, &RasterOptions::default())
}

/// Depth image of `mesh` with explicit options: the depths of [`crate::rasterize_with`], bit for bit,
/// without its face-id buffer (use that when the fragments are needed too, for shading or gradients).
pub fn render_depth_with(mesh: &TriMesh, camera: &Camera, opts: &RasterOptions) -> Result<Vec<f64>, RenderError> {
    crate::raster::depth_only(mesh, camera, opts)
}

/// An RGB image and its depth image, as the dataset generator writes them.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbdImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Linear RGB per pixel, row-major; black where nothing is hit.
    pub rgb: Vec<[f32; 3]>,
    /// Camera z in metres per pixel, 0.0 where nothing is hit.
    pub depth_m: Vec<f64>,
}

/// Renders RGB and depth in one pass: textured when `texture` is given (the mesh needs UVs), else
/// with the mesh's vertex colours.
pub fn render_rgbd(
    mesh: &TriMesh,
    camera: &Camera,
    opts: &RasterOptions,
    texture: Option<&Texture>,
) -> Result<RgbdImage, RenderError> {
    let frags = crate::rasterize_with(mesh, camera, opts)?;
    let rgb = match texture {
        Some(t) => frags.shade_texture(mesh, camera, t)?,
        None => frags.shade_vertex_colors(mesh, camera)?,
    };
    Ok(RgbdImage { width: frags.width, height: frags.height, rgb, depth_m: frags.depth })
}
