//! The regular n x n grid mesh over the image plane: fixed topology, vertices on fixed pixel rays.

use glam::{DVec2, DVec3};

use crate::{Camera, CsrMatrix, MeshError, Result, TriMesh};

/// Pixel-coordinate margin of the grid: it spans [-2, W + 1] x [-2, H + 1] (TerrainMesh's layout).
pub const GRID_MARGIN_LOW: f64 = -2.0;
/// Offset of the far edge beyond the image size: the grid ends at W + 1 and H + 1.
pub const GRID_MARGIN_HIGH: f64 = 1.0;

/// A regular grid of n x n vertices over [-2, W + 1] x [-2, H + 1].
///
/// Vertex (r, c) has index r * n + c and pixel position (u, v) = (-2 + c * du, -2 + r * dv). Each cell
/// (a = top-left, b = top-right, d = bottom-left, e = bottom-right) is split along the b-d diagonal into
/// faces [a, d, b] and [b, d, e]; with x right, y down, z forward this winding makes every face normal
/// point back at the camera (negative z). Face 2 * (r * (n - 1) + c) is the upper-left triangle of cell
/// (r, c), the next one the lower-right.
#[derive(Clone, Debug, PartialEq)]
pub struct GridMesh {
    n: usize,
    width: u32,
    height: u32,
    du: f64,
    dv: f64,
    span_u: f64,
    span_v: f64,
    faces: Vec<[u32; 3]>,
    edges: Vec<[u32; 2]>,
    adj_ptr: Vec<usize>,
    adj: Vec<u32>,
}

/// Where a pixel position falls in the flat grid.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridLocation {
    /// Face index.
    pub face: usize,
    /// The face's three vertex indices.
    pub vertices: [u32; 3],
    /// Barycentric weights of those vertices (sum 1, all >= 0 inside the grid).
    pub barycentric: [f64; 3],
}

impl GridMesh {
    /// The largest grid side whose n * n vertices `u32` indices still number.
    pub const MAX_SIDE: usize = 65535;

    /// Builds the topology for an n x n grid over a W x H image.
    pub fn new(n: usize, width: u32, height: u32) -> Result<Self> {
        if n < 2 {
            return Err(MeshError::GridTooSmall(n));
        }
        if n > Self::MAX_SIDE {
            return Err(MeshError::GridTooLarge(n));
        }
        if width == 0 || height == 0 {
            return Err(MeshError::EmptyImage { width, height });
        }
        let span_u = width as f64 + GRID_MARGIN_HIGH - GRID_MARGIN_LOW;
        let span_v = height as f64 + GRID_MARGIN_HIGH - GRID_MARGIN_LOW;
        let idx = |r: usize, c: usize| (r * n + c) as u32;
        let mut faces = Vec::with_capacity(2 * (n - 1) * (n - 1));
        for r in 0..n - 1 {
            for c in 0..n - 1 {
                let (a, b, d, e) = (idx(r, c), idx(r, c + 1), idx(r + 1, c), idx(r + 1, c + 1));
                faces.push([a, d, b]);
                faces.push([b, d, e]);
            }
        }
        let mut edges = Vec::with_capacity(3 * (n - 1) * (n - 1) + 2 * (n - 1));
        for r in 0..n {
            for c in 0..n {
                if c + 1 < n {
                    edges.push([idx(r, c), idx(r, c + 1)]);
                }
                if r + 1 < n {
                    edges.push([idx(r, c), idx(r + 1, c)]);
                }
                if r + 1 < n && c >= 1 {
                    edges.push([idx(r, c), idx(r + 1, c - 1)]);
                }
            }
        }
        let nv = n * n;
        let mut neighbours: Vec<Vec<u32>> = vec![Vec::with_capacity(6); nv];
        for &[i, j] in &edges {
            neighbours[i as usize].push(j);
            neighbours[j as usize].push(i);
        }
        let mut adj_ptr = Vec::with_capacity(nv + 1);
        let mut adj = Vec::with_capacity(2 * edges.len());
        adj_ptr.push(0);
        for mut nb in neighbours {
            nb.sort_unstable();
            adj.extend_from_slice(&nb);
            adj_ptr.push(adj.len());
        }
        Ok(Self {
            n,
            width,
            height,
            du: span_u / (n - 1) as f64,
            dv: span_v / (n - 1) as f64,
            span_u,
            span_v,
            faces,
            edges,
            adj_ptr,
            adj,
        })
    }

    /// Vertices per side.
    pub fn n(&self) -> usize {
        self.n
    }
    /// Number of vertices, n².
    pub fn num_vertices(&self) -> usize {
        self.n * self.n
    }
    /// Image width the grid was built for.
    pub fn width(&self) -> u32 {
        self.width
    }
    /// Image height the grid was built for.
    pub fn height(&self) -> u32 {
        self.height
    }
    /// Cell size in pixels (du, dv).
    pub fn cell_size(&self) -> DVec2 {
        DVec2::new(self.du, self.dv)
    }
    /// Faces, 2 (n - 1)² of them.
    pub fn faces(&self) -> &[[u32; 3]] {
        &self.faces
    }
    /// Undirected edges (horizontal, vertical, diagonal), 3 (n - 1)² + 2 (n - 1) of them.
    pub fn edges(&self) -> &[[u32; 2]] {
        &self.edges
    }
    /// Sorted neighbours of vertex `i` (CSR adjacency).
    pub fn neighbors(&self, i: usize) -> &[u32] {
        &self.adj[self.adj_ptr[i]..self.adj_ptr[i + 1]]
    }
    /// CSR row pointers of the adjacency (length n² + 1).
    pub fn adjacency_ptr(&self) -> &[usize] {
        &self.adj_ptr
    }
    /// CSR column indices of the adjacency.
    pub fn adjacency_indices(&self) -> &[u32] {
        &self.adj
    }
    /// Degree of every vertex.
    pub fn degrees(&self) -> Vec<usize> {
        (0..self.num_vertices()).map(|i| self.neighbors(i).len()).collect()
    }

    /// Pixel position (u, v) of vertex `i`.
    ///
    /// Computed as -2 + span * c / (n - 1) so that the last row and column land exactly on W + 1 and
    /// H + 1, where [`GridMesh::locate`] still finds them.
    #[inline]
    pub fn vertex_uv(&self, i: usize) -> DVec2 {
        let (r, c) = (i / self.n, i % self.n);
        let cells = (self.n - 1) as f64;
        DVec2::new(GRID_MARGIN_LOW + self.span_u * c as f64 / cells, GRID_MARGIN_LOW + self.span_v * r as f64 / cells)
    }

    /// Pixel positions of all vertices.
    pub fn vertex_uvs(&self) -> Vec<DVec2> {
        (0..self.num_vertices()).map(|i| self.vertex_uv(i)).collect()
    }

    /// The uniform Laplacian L = G - A (G = degrees, A = adjacency).
    pub fn laplacian(&self) -> CsrMatrix {
        self.laplacian_scaled(false)
    }

    /// The degree-normalised Laplacian G⁻¹ L = I - G⁻¹ A used by l_V (eq. (5)).
    pub fn normalized_laplacian(&self) -> CsrMatrix {
        self.laplacian_scaled(true)
    }

    fn laplacian_scaled(&self, normalise: bool) -> CsrMatrix {
        let mut t = Vec::with_capacity(self.num_vertices() + self.adj.len());
        for i in 0..self.num_vertices() {
            let nb = self.neighbors(i);
            let deg = nb.len() as f64;
            let (diag, off) = if normalise { (1.0, -1.0 / deg) } else { (deg, -1.0) };
            t.push((i as u32, i as u32, diag));
            t.extend(nb.iter().map(|&j| (i as u32, j, off)));
        }
        CsrMatrix::from_triplets(self.num_vertices(), self.num_vertices(), t)
    }

    /// Lifts the grid to 3-D: vertex i = depth_i * ray(u_i, v_i), in the camera frame.
    pub fn lift(&self, camera: &Camera, depths_m: &[f64]) -> Result<TriMesh> {
        if depths_m.len() != self.num_vertices() {
            return Err(MeshError::DepthCount { expected: self.num_vertices(), got: depths_m.len() });
        }
        let vertices: Vec<DVec3> =
            depths_m.iter().enumerate().map(|(i, &d)| camera.unproject(self.vertex_uv(i), d)).collect();
        let mesh = TriMesh { vertices, faces: self.faces.clone(), colors: None, uvs: None };
        mesh.validate()?;
        Ok(mesh)
    }

    /// The flat grid at constant depth `depth_m`.
    pub fn flat(&self, camera: &Camera, depth_m: f64) -> Result<TriMesh> {
        self.lift(camera, &vec![depth_m; self.num_vertices()])
    }

    /// Texture coordinates of the vertices for an image of the grid's size (u / W, v / H).
    pub fn texture_uvs(&self) -> Vec<[f32; 2]> {
        (0..self.num_vertices())
            .map(|i| {
                let uv = self.vertex_uv(i);
                [(uv.x / self.width as f64) as f32, (uv.y / self.height as f64) as f32]
            })
            .collect()
    }

    /// Which face contains pixel position `uv`, with barycentrics, in O(1); `None` outside the grid.
    ///
    /// The grid is the closed box [-2, W + 1] x [-2, H + 1]. Points on the shared diagonal belong to the
    /// upper-left face [a, d, b]; points on other shared edges to the cell below or to the right.
    pub fn locate(&self, uv: DVec2) -> Option<GridLocation> {
        let cells = (self.n - 1) as f64;
        // Scaling by cells / span (not dividing by the rounded cell size) maps W + 1 exactly to n - 1.
        let x = (uv.x - GRID_MARGIN_LOW) * cells / self.span_u;
        let y = (uv.y - GRID_MARGIN_LOW) * cells / self.span_v;
        if !(x >= 0.0 && y >= 0.0 && x <= cells && y <= cells) {
            return None;
        }
        let c = (x.floor() as usize).min(self.n - 2);
        let r = (y.floor() as usize).min(self.n - 2);
        let (s, t) = (x - c as f64, y - r as f64);
        let n = self.n as u32;
        let (r32, c32) = (r as u32, c as u32);
        let (a, b, d, e) = (r32 * n + c32, r32 * n + c32 + 1, (r32 + 1) * n + c32, (r32 + 1) * n + c32 + 1);
        let cell = r * (self.n - 1) + c;
        Some(if s + t <= 1.0 {
            GridLocation { face: 2 * cell, vertices: [a, d, b], barycentric: [1.0 - s - t, t, s] }
        } else {
            GridLocation { face: 2 * cell + 1, vertices: [b, d, e], barycentric: [1.0 - t, 1.0 - s, s + t - 1.0] }
        })
    }
}
