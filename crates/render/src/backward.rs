//! The exact backward pass: d(loss)/d(vertex positions) through rendered depth and shaded colour, with
//! the face seen at each pixel held fixed.
//!
//! Notation for one face at pixel centre p: projected vertices q_k = (cx + fx X_k / Z_k,
//! cy + fy Y_k / Z_k), inverse depths w_k = 1 / Z_k, screen barycentrics b'_k(p) (affine in p; they
//! depend on the vertices only through the q's), interpolated inverse depth ζ = Σ b'_k w_k, depth
//! d = 1 / ζ and perspective-correct barycentrics b_k = b'_k w_k d.
//!
//! The one identity used throughout: an affine function f on the screen with f(q_k) = f_k moves, at a
//! fixed p, by df(p) = Σ_k b'_k (df_k - ∇f · dq_k) when its vertices and values move. Hence
//! - depth: dζ = Σ_k b'_k (dw_k - ∇ζ · dq_k) and dd = -d² dζ;
//! - a perspective-correct attribute a = Σ b_k a_k (colour, UV): with s_k = G · (a_k - a) for the
//!   upstream gradient G = dL/da, dL/dZ_k = -b_k s_k / Z_k (through w_k) and
//!   dL/dq_k = -b'_k γ with γ = d Σ_j w_j s_j ∇b'_j (through the screen positions).
//!
//! Depth gradients are accumulated per face as moments Σ h, Σ h p (h = g d²), because Σ_p h b'_k(p) is
//! affine in those: the per-pixel work is a handful of multiply-adds, the rest is per face.

use terramesh_mesh::glam::{DVec2, DVec3};
use terramesh_mesh::{Camera, TriMesh};

use crate::fragments::{FaceCache, Interp, interpolate};
use crate::{Fragments, NO_FACE, RenderError, Texture};

/// Chains gradients with respect to a vertex's screen position q and its depth Z (the latter through
/// w = 1 / Z already folded in) back to its camera-frame position P = (X, Y, Z).
#[inline]
fn chain(camera: &Camera, q: DVec2, w: f64, grad_q: DVec2, grad_z: f64) -> DVec3 {
    // u = cx + fx X / Z: du/dX = fx / Z, du/dZ = -fx X / Z² = -(u - cx) / Z; likewise for v.
    DVec3::new(
        grad_q.x * camera.fx * w,
        grad_q.y * camera.fy * w,
        grad_z - (grad_q.x * (q.x - camera.cx) + grad_q.y * (q.y - camera.cy)) * w,
    )
}

impl Fragments {
    /// dL/d(vertex positions) from dL/d(depth) per pixel (pixels without a face are ignored).
    ///
    /// Exact for the rendered depth d = 1 / Σ_k (b'_k / z_k) (the l2 term, eq. (2), renders it) with
    /// the face at each pixel held fixed; positions in the camera frame, like the rasterized mesh.
    pub fn backward_depth(
        &self,
        mesh: &TriMesh,
        camera: &Camera,
        grad_depth: &[f64],
    ) -> Result<Vec<DVec3>, RenderError> {
        self.check(mesh, camera)?;
        if grad_depth.len() != self.len() {
            return Err(RenderError::PixelCount { what: "grad_depth", expected: self.len(), got: grad_depth.len() });
        }
        let width = self.width as usize;
        // Per face: Σ h, Σ h px, Σ h py over its pixels, h = g d² (= -dL/dζ).
        let mut moments = vec![[0.0f64; 3]; mesh.faces.len()];
        let faces = self.face_ids();
        let depth = self.depth();
        // Pixel centres are stepped by 1.0 (exact) rather than converted from indices.
        let mut py = -0.5;
        for ((frow, drow), grow) in faces.chunks(width).zip(depth.chunks(width)).zip(grad_depth.chunks(width)) {
            py += 1.0;
            let mut px = -0.5;
            for ((&f, &d), &g) in frow.iter().zip(drow).zip(grow) {
                px += 1.0;
                if f == NO_FACE || g == 0.0 {
                    continue;
                }
                let h = g * d * d;
                let m = &mut moments[f as usize];
                m[0] += h;
                m[1] += h * px;
                m[2] += h * py;
            }
        }
        let mut grad = vec![DVec3::ZERO; mesh.vertices.len()];
        for (f, m) in moments.iter().enumerate() {
            if *m == [0.0; 3] {
                continue;
            }
            let setup = crate::raster::setup_face(mesh, camera, self.near_m(), f as u32)?;
            let grad_inv_depth = setup.inverse_depth_gradient();
            for k in 0..3 {
                let e = setup.edges[k];
                // S_k = Σ_p h b'_k(p), with b'_k(p) = E_k(p) / area affine in p.
                let s = (e.dx * (m[2] - m[0] * e.ay) - e.dy * (m[1] - m[0] * e.ax)) * setup.inv_area;
                // dL/dw_k = -S_k, dw_k/dZ_k = -w_k²; dL/dq_k = S_k ∇ζ.
                let w = setup.w[k];
                let v = mesh.faces[f][k] as usize;
                grad[v] += chain(camera, setup.q[k], w, grad_inv_depth * s, s * w * w);
            }
        }
        Ok(grad)
    }

    /// dL/d(vertex positions) from dL/d(colour) per pixel for [`Fragments::shade_vertex_colors`]
    /// (colours are constants; only the positions move the interpolation weights).
    pub fn backward_colors(
        &self,
        mesh: &TriMesh,
        camera: &Camera,
        grad_rgb: &[[f64; 3]],
    ) -> Result<Vec<DVec3>, RenderError> {
        self.check(mesh, camera)?;
        let colors = Self::attribute(mesh.colors.as_deref(), "colors", mesh)?;
        if grad_rgb.len() != self.len() {
            return Err(RenderError::PixelCount { what: "grad_rgb", expected: self.len(), got: grad_rgb.len() });
        }
        self.backward_attribute(mesh, camera, |v| colors[v].map(f64::from), |pixel, _| grad_rgb[pixel])
    }

    /// dL/d(vertex positions) from dL/d(colour) per pixel for [`Fragments::shade_texture`] (through
    /// the interpolated UVs and the bilinear texture's derivative; the texture is a constant).
    pub fn backward_texture(
        &self,
        mesh: &TriMesh,
        camera: &Camera,
        texture: &Texture,
        grad_rgb: &[[f64; 3]],
    ) -> Result<Vec<DVec3>, RenderError> {
        self.check(mesh, camera)?;
        texture.validate()?;
        let uvs = Self::attribute(mesh.uvs.as_deref(), "uvs", mesh)?;
        if grad_rgb.len() != self.len() {
            return Err(RenderError::PixelCount { what: "grad_rgb", expected: self.len(), got: grad_rgb.len() });
        }
        self.backward_attribute(
            mesh,
            camera,
            |v| uvs[v].map(f64::from),
            |pixel, uv| {
                let (_, jac) = texture.sample_with_jacobian(*uv);
                let g = grad_rgb[pixel];
                [0, 1].map(|j| g[0] * jac[0][j] + g[1] * jac[1][j] + g[2] * jac[2][j])
            },
        )
    }

    /// Backward pass of a perspective-correct per-vertex attribute; `upstream(pixel, a)` gives dL/da
    /// at a pixel whose interpolated attribute is `a`.
    fn backward_attribute<const D: usize>(
        &self,
        mesh: &TriMesh,
        camera: &Camera,
        attr: impl Fn(usize) -> [f64; D],
        upstream: impl Fn(usize, &[f64; D]) -> [f64; D],
    ) -> Result<Vec<DVec3>, RenderError> {
        let mut grad = vec![DVec3::ZERO; mesh.vertices.len()];
        let mut cache = FaceCache::new(mesh, camera, self.near_m());
        for (pixel, &f) in self.face_ids().iter().enumerate() {
            if f == NO_FACE {
                continue;
            }
            let setup = cache.get(f)?;
            let it = Interp::at(setup, self.pixel_center(pixel));
            let vi = mesh.faces[f as usize].map(|v| v as usize);
            let a = interpolate(&it.b, vi, &attr);
            let g = upstream(pixel, &a);
            if g == [0.0; D] {
                continue;
            }
            let s: [f64; 3] = vi.map(|v| {
                let ak = attr(v);
                (0..D).map(|c| g[c] * (ak[c] - a[c])).sum()
            });
            let grad_b = setup.barycentric_gradients();
            let d = 1.0 / it.inv_depth;
            let gamma =
                (grad_b[0] * (setup.w[0] * s[0]) + grad_b[1] * (setup.w[1] * s[1]) + grad_b[2] * (setup.w[2] * s[2]))
                    * d;
            for k in 0..3 {
                let w = setup.w[k];
                grad[vi[k]] += chain(camera, setup.q[k], w, gamma * -it.b_screen[k], -it.b[k] * s[k] * w);
            }
        }
        Ok(grad)
    }
}
