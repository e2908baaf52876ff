//! The smoothness terms l_V (eq. (5)) and l_E (eq. (6)) and their gradients.

use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{CsrMatrix, TriMesh};

use crate::{LossError, Result};

/// A scalar loss and its gradient with respect to the vertices.
#[derive(Clone, Debug, PartialEq)]
pub struct LossValue {
    /// The value.
    pub value: f64,
    /// d value / d vertex, one per vertex.
    pub grad: Vec<DVec3>,
}

/// l_V (eq. (5)) = (1/n) Σ_i ‖(G⁻¹ L V)_i‖₂, the ℓ2,1 norm of the degree-normalised Laplacian of the
/// vertices divided by the vertex count n.
///
/// `normalized_laplacian` is G⁻¹ L (n x n), e.g. `GridMesh::normalized_laplacian` or
/// [`normalized_laplacian`] of any mesh. Gradient: (1/n) Lᵀ u with u_i = y_i / ‖y_i‖ (y = G⁻¹ L V);
/// a zero row norm contributes a zero subgradient.
pub fn laplacian_loss(vertices: &[DVec3], normalized_laplacian: &CsrMatrix) -> Result<LossValue> {
    let lap = normalized_laplacian;
    let n = vertices.len();
    if n == 0 {
        return Err(LossError::EmptyMesh { what: "l_V", items: "vertices" });
    }
    if lap.nrows != n || lap.ncols != n {
        return Err(LossError::LaplacianShape { nrows: lap.nrows, ncols: lap.ncols, n_vertices: n });
    }
    check_finite(vertices)?;
    let inv_n = 1.0 / n as f64;
    let mut value = 0.0;
    let mut grad = vec![DVec3::ZERO; n];
    for i in 0..n {
        let y: DVec3 = lap.row(i).map(|(j, l)| vertices[j] * l).sum();
        let norm = y.length();
        value += norm;
        if norm > 0.0 {
            let u = y * (inv_n / norm);
            for (j, l) in lap.row(i) {
                grad[j] += u * l;
            }
        }
    }
    Ok(LossValue { value: value * inv_n, grad })
}

/// G⁻¹ L = I - G⁻¹ A of a mesh's edge graph (uniform weights). A vertex without edges gets an
/// all-zero row (its Laplacian is defined as 0, so it adds nothing to l_V).
pub fn normalized_laplacian(mesh: &TriMesh) -> Result<CsrMatrix> {
    mesh.validate()?;
    normalized_laplacian_from_edges(mesh.vertices.len(), &mesh.edges())
}

/// G⁻¹ L of the graph with `n_vertices` vertices and the given undirected edges (each listed once;
/// duplicates would count twice in the degree). Isolated vertices get an all-zero row.
pub fn normalized_laplacian_from_edges(n_vertices: usize, edges: &[[u32; 2]]) -> Result<CsrMatrix> {
    check_edges(n_vertices, edges)?;
    let mut degree = vec![0usize; n_vertices];
    for &[i, j] in edges {
        degree[i as usize] += 1;
        degree[j as usize] += 1;
    }
    let mut triplets = Vec::with_capacity(n_vertices + 2 * edges.len());
    for (i, &d) in degree.iter().enumerate() {
        if d > 0 {
            triplets.push((i as u32, i as u32, 1.0));
        }
    }
    for &[i, j] in edges {
        triplets.push((i, j, -1.0 / degree[i as usize] as f64));
        triplets.push((j, i, -1.0 / degree[j as usize] as f64));
    }
    Ok(CsrMatrix::from_triplets(n_vertices, n_vertices, triplets))
}

/// l_E (eq. (6)) = (1/|E|) Σ_(i,j) ‖v_i - v_j‖₂, the mean edge length. A zero-length edge contributes a
/// zero subgradient.
pub fn edge_loss(vertices: &[DVec3], edges: &[[u32; 2]]) -> Result<LossValue> {
    edge_loss_impl(vertices, edges, false)
}

/// PyTorch3D's `mesh_edge_loss` with target length 0: the mean *squared* edge length, which the original
/// TerrainMesh code used in place of eq. (6). For comparing with its numbers; l_E is [`edge_loss`].
pub fn edge_loss_pytorch3d(vertices: &[DVec3], edges: &[[u32; 2]]) -> Result<LossValue> {
    edge_loss_impl(vertices, edges, true)
}

fn edge_loss_impl(vertices: &[DVec3], edges: &[[u32; 2]], squared: bool) -> Result<LossValue> {
    if edges.is_empty() {
        return Err(LossError::EmptyMesh { what: "l_E", items: "edges" });
    }
    check_edges(vertices.len(), edges)?;
    check_finite(vertices)?;
    let inv_e = 1.0 / edges.len() as f64;
    let mut value = 0.0;
    let mut grad = vec![DVec3::ZERO; vertices.len()];
    for &[i, j] in edges {
        let diff = vertices[i as usize] - vertices[j as usize];
        let g = if squared {
            value += diff.length_squared();
            2.0 * diff
        } else {
            let len = diff.length();
            value += len;
            if len > 0.0 { diff / len } else { DVec3::ZERO }
        };
        grad[i as usize] += g * inv_e;
        grad[j as usize] -= g * inv_e;
    }
    Ok(LossValue { value: value * inv_e, grad })
}

fn check_edges(n_vertices: usize, edges: &[[u32; 2]]) -> Result<()> {
    for (edge, e) in edges.iter().enumerate() {
        if let Some(&index) = e.iter().find(|&&i| i as usize >= n_vertices) {
            return Err(LossError::EdgeIndexOutOfRange { edge, index, n_vertices });
        }
    }
    Ok(())
}

fn check_finite(vertices: &[DVec3]) -> Result<()> {
    match vertices.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(LossError::NonFinitePoint { what: "mesh vertex", index, value: vertices[index].to_array() }),
        None => Ok(()),
    }
}
