//! The terrain: a regular height grid and its fixed triangulation.

use terramesh_mesh::glam::{DVec2, DVec3};

use super::Rect;

/// Heights on a regular grid; vertex (i, j) sits at `origin + (j, i) * spacing`, index i * nx + j.
///
/// Each cell (a = (i, j), b = (i, j + 1), c = (i + 1, j), d = (i + 1, j + 1)) is split along the a-d
/// diagonal into the triangles (a, b, d) and (a, d, c), counter-clockwise seen from above, so the
/// surface between vertices is piecewise linear and [`Heightfield::height_at`] is exact for the mesh.
#[derive(Clone, Debug, PartialEq)]
pub struct Heightfield {
    /// World position (x, y) of vertex (0, 0), metres.
    pub origin: DVec2,
    /// Grid spacing, metres.
    pub spacing: f64,
    /// Vertices per row (along x).
    pub nx: usize,
    /// Vertices per column (along y).
    pub ny: usize,
    /// Heights (world z, metres), row-major.
    pub heights: Vec<f64>,
}

impl Heightfield {
    /// Samples `height(x, y)` on the grid covering `extent`.
    pub fn sample(extent: Rect, spacing: f64, height: impl Fn(DVec2) -> f64 + Sync) -> Self {
        use rayon::prelude::*;
        let size = extent.max - extent.min;
        let nx = (size.x / spacing).ceil() as usize + 1;
        let ny = (size.y / spacing).ceil() as usize + 1;
        let origin = extent.min;
        let heights: Vec<f64> = (0..nx * ny)
            .into_par_iter()
            .map(|k| height(origin + DVec2::new((k % nx) as f64, (k / nx) as f64) * spacing))
            .collect();
        Self { origin, spacing, nx, ny, heights }
    }

    /// Height of vertex (i, j).
    #[inline]
    pub fn z(&self, i: usize, j: usize) -> f64 {
        self.heights[i * self.nx + j]
    }

    /// World position of vertex (i, j).
    #[inline]
    pub fn vertex(&self, i: usize, j: usize) -> DVec3 {
        let p = self.origin + DVec2::new(j as f64, i as f64) * self.spacing;
        DVec3::new(p.x, p.y, self.z(i, j))
    }

    /// The extent covered by the grid.
    pub fn extent(&self) -> Rect {
        Rect {
            min: self.origin,
            max: self.origin + DVec2::new((self.nx - 1) as f64, (self.ny - 1) as f64) * self.spacing,
        }
    }

    /// Height of the triangulated surface at (x, y), clamped to the grid.
    pub fn height_at(&self, p: DVec2) -> f64 {
        let g = (p - self.origin) / self.spacing;
        let j = (g.x.floor().max(0.0) as usize).min(self.nx - 2);
        let i = (g.y.floor().max(0.0) as usize).min(self.ny - 2);
        let tx = (g.x - j as f64).clamp(0.0, 1.0);
        let ty = (g.y - i as f64).clamp(0.0, 1.0);
        let (za, zb, zc, zd) = (self.z(i, j), self.z(i, j + 1), self.z(i + 1, j), self.z(i + 1, j + 1));
        if tx >= ty { za + tx * (zb - za) + ty * (zd - zb) } else { za + ty * (zc - za) + tx * (zd - zc) }
    }

    /// Grid index ranges (rows, cols) of the vertices of every cell that overlaps `rect`.
    fn index_range(&self, rect: Rect) -> Option<(std::ops::Range<usize>, std::ops::Range<usize>)> {
        let lo = ((rect.min - self.origin) / self.spacing).floor();
        let hi = ((rect.max - self.origin) / self.spacing).ceil();
        let j0 = lo.x.max(0.0) as usize;
        let i0 = lo.y.max(0.0) as usize;
        let j1 = (hi.x.max(0.0) as usize).min(self.nx - 1);
        let i1 = (hi.y.max(0.0) as usize).min(self.ny - 1);
        (j1 > j0 && i1 > i0).then_some((i0..i1 + 1, j0..j1 + 1))
    }

    /// Smallest and largest height of the vertices of the cells overlapping `rect`.
    pub fn range_in(&self, rect: Rect) -> Option<(f64, f64)> {
        let (rows, cols) = self.index_range(rect)?;
        let mut r = (f64::INFINITY, f64::NEG_INFINITY);
        for i in rows {
            for &z in &self.heights[i * self.nx + cols.start..i * self.nx + cols.end] {
                r = (r.0.min(z), r.1.max(z));
            }
        }
        Some(r)
    }

    /// Appends the triangles of every cell overlapping `rect` (world coordinates).
    pub fn append_mesh(&self, rect: Rect, vertices: &mut Vec<DVec3>, faces: &mut Vec<[u32; 3]>) {
        let Some((rows, cols)) = self.index_range(rect) else { return };
        let base = vertices.len() as u32;
        let w = cols.len() as u32;
        for i in rows.clone() {
            for j in cols.clone() {
                vertices.push(self.vertex(i, j));
            }
        }
        for r in 0..rows.len() as u32 - 1 {
            for c in 0..w - 1 {
                let a = base + r * w + c;
                let (b, cc, d) = (a + 1, a + w, a + w + 1);
                faces.push([a, b, d]);
                faces.push([a, d, cc]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn height_at_matches_the_triangles() {
        let hf = Heightfield::sample(Rect::new(DVec2::ZERO, DVec2::new(4.0, 3.0)), 1.0, |p| {
            (p.x * 1.3).sin() * 2.0 + p.y * p.y * 0.3
        });
        assert_eq!((hf.nx, hf.ny), (5, 4));
        let (mut v, mut f) = (Vec::new(), Vec::new());
        hf.append_mesh(hf.extent(), &mut v, &mut f);
        assert_eq!(f.len(), 2 * 4 * 3);
        // Every face is counter-clockwise from above, and height_at reproduces the plane of the face that
        // contains the face's centroid.
        for tri in &f {
            let [a, b, c] = tri.map(|i| v[i as usize]);
            assert!((b - a).cross(c - a).z > 0.0);
            let g = (a + b + c) / 3.0;
            assert!((hf.height_at(g.truncate()) - g.z).abs() < 1e-12);
        }
        assert_eq!(hf.height_at(DVec2::new(2.0, 1.0)), hf.z(1, 2));
    }
}
