//! Indexed triangle meshes with optional per-vertex colours and texture coordinates.

use glam::DVec3;

use crate::{MeshError, Pose, Result};

/// An indexed triangle mesh. Faces are counter-clockwise as seen from the side their normal points to.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions (metres, in whatever frame the owner documents).
    pub vertices: Vec<DVec3>,
    /// Triangles as vertex indices.
    pub faces: Vec<[u32; 3]>,
    /// Optional linear RGB colours in [0, 1], one per vertex.
    pub colors: Option<Vec<[f32; 3]>>,
    /// Optional texture coordinates (u right, v down, in [0, 1]), one per vertex.
    pub uvs: Option<Vec<[f32; 2]>>,
}

/// An axis-aligned bounding box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    /// Smallest corner.
    pub min: DVec3,
    /// Largest corner.
    pub max: DVec3,
}

impl TriMesh {
    /// A mesh from positions and faces, checked with [`TriMesh::validate`].
    pub fn new(vertices: Vec<DVec3>, faces: Vec<[u32; 3]>) -> Result<Self> {
        let mesh = Self { vertices, faces, colors: None, uvs: None };
        mesh.validate()?;
        Ok(mesh)
    }

    /// Checks that every face index is in range, every vertex is finite and attributes match in length.
    pub fn validate(&self) -> Result<()> {
        let n = self.vertices.len();
        for (index, v) in self.vertices.iter().enumerate() {
            if !v.is_finite() {
                return Err(MeshError::NonFiniteVertex { index, value: v.to_array() });
            }
        }
        for (face, f) in self.faces.iter().enumerate() {
            if let Some(&index) = f.iter().find(|&&i| i as usize >= n) {
                return Err(MeshError::FaceIndexOutOfRange { face, index, n_vertices: n });
            }
        }
        if let Some(c) = &self.colors
            && c.len() != n
        {
            return Err(MeshError::AttributeLength { what: "colors", got: c.len(), n_vertices: n });
        }
        if let Some(t) = &self.uvs
            && t.len() != n
        {
            return Err(MeshError::AttributeLength { what: "uvs", got: t.len(), n_vertices: n });
        }
        Ok(())
    }

    /// The three corner positions of face `f`.
    #[inline]
    pub fn face_vertices(&self, f: usize) -> [DVec3; 3] {
        let [a, b, c] = self.faces[f];
        [self.vertices[a as usize], self.vertices[b as usize], self.vertices[c as usize]]
    }

    /// Area of each face.
    pub fn face_areas(&self) -> Vec<f64> {
        (0..self.faces.len())
            .map(|f| {
                let [a, b, c] = self.face_vertices(f);
                0.5 * (b - a).cross(c - a).length()
            })
            .collect()
    }

    /// Unit normal of each face, (b - a) x (c - a) normalised; zero for degenerate faces.
    pub fn face_normals(&self) -> Vec<DVec3> {
        (0..self.faces.len())
            .map(|f| {
                let [a, b, c] = self.face_vertices(f);
                (b - a).cross(c - a).normalize_or_zero()
            })
            .collect()
    }

    /// Area-weighted unit vertex normals; zero for vertices without non-degenerate faces.
    pub fn vertex_normals(&self) -> Vec<DVec3> {
        let mut acc = vec![DVec3::ZERO; self.vertices.len()];
        for f in &self.faces {
            let [a, b, c] = f.map(|i| self.vertices[i as usize]);
            let n = (b - a).cross(c - a); // length = 2 * area
            for &i in f {
                acc[i as usize] += n;
            }
        }
        acc.into_iter().map(DVec3::normalize_or_zero).collect()
    }

    /// Bounding box of the vertices; `None` for an empty mesh.
    pub fn bounding_box(&self) -> Option<Aabb> {
        let first = *self.vertices.first()?;
        let (min, max) = self.vertices.iter().fold((first, first), |(lo, hi), &v| (lo.min(v), hi.max(v)));
        Some(Aabb { min, max })
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        self.face_areas().iter().sum()
    }

    /// The mesh with every vertex mapped by `a_from_b` (attributes kept).
    pub fn transformed(&self, a_from_b: &Pose) -> TriMesh {
        TriMesh { vertices: a_from_b.transform_points(&self.vertices), ..self.clone() }
    }

    /// Appends `other`, re-indexing its faces. Colours / UVs survive only if both meshes have them
    /// (a mesh without vertices counts as having any attribute).
    pub fn merge(&mut self, other: &TriMesh) {
        let offset = self.vertices.len() as u32;
        let had_vertices = !self.vertices.is_empty();
        let other_empty = other.vertices.is_empty();
        self.colors = merge_attribute(self.colors.take(), &other.colors, had_vertices, other_empty);
        self.uvs = merge_attribute(self.uvs.take(), &other.uvs, had_vertices, other_empty);
        self.vertices.extend_from_slice(&other.vertices);
        self.faces.extend(other.faces.iter().map(|f| f.map(|i| i + offset)));
    }

    /// Unique undirected edges (i < j), sorted.
    pub fn edges(&self) -> Vec<[u32; 2]> {
        let mut e: Vec<[u32; 2]> = self
            .faces
            .iter()
            .flat_map(|&[a, b, c]| [[a, b], [b, c], [c, a]])
            .map(|[i, j]| if i < j { [i, j] } else { [j, i] })
            .collect();
        e.sort_unstable();
        e.dedup();
        e
    }
}

/// One per-vertex attribute of a merge: kept where both sides have it, or where the side without it has
/// no vertices (an empty mesh counts as having any attribute).
fn merge_attribute<T: Clone>(
    mine: Option<Vec<T>>,
    theirs: &Option<Vec<T>>,
    had_vertices: bool,
    other_empty: bool,
) -> Option<Vec<T>> {
    match (mine, theirs) {
        (Some(mut a), Some(b)) => {
            a.extend_from_slice(b);
            Some(a)
        }
        (Some(a), None) if other_empty => Some(a),
        (None, Some(b)) if !had_vertices => Some(b.clone()),
        _ => None,
    }
}
