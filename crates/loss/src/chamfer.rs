//! Chamfer distances between point sets with exact gradients, nearest neighbours through kiddo.

use kiddo::leaf_strategies::FlatVec;
use kiddo::{Eytzinger, KdTree, SquaredEuclidean};
use rayon::prelude::*;
use terramesh_mesh::glam::DVec3;

use crate::{LossError, Result};

/// Leaf size of the kd-trees.
const BUCKET: usize = 16;
/// Fewest nearest-neighbour queries per parallel task.
const QUERY_CHUNK: usize = 1024;

/// kiddo's immutable kd-tree with flat leaves of 16 points: on 10k terrain-like points this answered
/// nearest-one queries about 1.6x faster than the `ImmutableKdTree` alias's defaults (arena leaves
/// of 32), and those queries are nearly all of the chamfer's time.
type Tree = KdTree<f64, u32, Eytzinger, FlatVec<f64, u32, 3, BUCKET>, 3, BUCKET>;

/// A point set with its kd-tree, built once and queried many times (e.g. the l3 target Q_D).
pub struct PointCloud {
    points: Vec<DVec3>,
    tree: Tree,
}

/// The l3 target Q_D: area-uniform samples of the pseudo-ground-truth depth mesh (eq. (3)), with
/// their kd-tree. Built once per target depth image by [`PointCloud::from_depth`].
pub type DepthSamples = PointCloud;

impl std::fmt::Debug for PointCloud {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PointCloud").field("len", &self.points.len()).finish_non_exhaustive()
    }
}

impl PointCloud {
    /// A cloud from points (non-empty, finite).
    pub fn from_points(points: Vec<DVec3>) -> Result<Self> {
        let tree = build_tree(&points, "point cloud")?;
        Ok(Self { points, tree })
    }

    /// The points.
    pub fn points(&self) -> &[DVec3] {
        &self.points
    }

    /// Number of points (at least 1).
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false: a cloud holds at least one point.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Index of the point nearest to `query` (Euclidean; ties as kiddo resolves them); `None` for a
    /// query with a NaN or infinite coordinate.
    #[inline]
    pub fn nearest(&self, query: DVec3) -> Option<usize> {
        query.is_finite().then(|| nearest(&self.tree, query))
    }
}

fn check_points(points: &[DVec3], what: &'static str) -> Result<()> {
    if points.is_empty() {
        return Err(LossError::EmptyPointSet { what });
    }
    if let Some(index) = points.iter().position(|p| !p.is_finite()) {
        return Err(LossError::NonFinitePoint { what, index, value: points[index].to_array() });
    }
    if points.len() > u32::MAX as usize {
        return Err(LossError::TooManyPoints { what, count: points.len() });
    }
    Ok(())
}

fn build_tree(points: &[DVec3], what: &'static str) -> Result<Tree> {
    check_points(points, what)?;
    let coords: Vec<[f64; 3]> = points.iter().map(|p| p.to_array()).collect();
    Tree::new_from_slice(&coords).map_err(|_| LossError::TooManyPoints { what, count: points.len() })
}

#[inline]
fn nearest(tree: &Tree, query: DVec3) -> usize {
    tree.query(&query.to_array()).nearest_one::<SquaredEuclidean<f64>>().execute().item as usize
}

/// A chamfer value, its two directions and the gradient with respect to the points of P.
#[derive(Clone, Debug, PartialEq)]
pub struct ChamferOutput {
    /// The combined value.
    pub value: f64,
    /// The P -> Q direction: mean over p of the (squared, for the PyTorch3D variant) distance to its
    /// nearest q.
    pub p_to_q: f64,
    /// The Q -> P direction.
    pub q_to_p: f64,
    /// d value / d p for every point of P.
    pub grad_points: Vec<DVec3>,
}

/// How the two directions are reduced.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Convention {
    /// 0.5 mean |p - q| + 0.5 mean |q - p| (paper eqs. (3)-(4)).
    Paper,
    /// mean |p - q|² + mean |q - p|² (PyTorch3D `chamfer_distance`).
    PyTorch3d,
}

/// l3's symmetric chamfer, eqs. (3)-(4): 0.5 λ(P, Q) + 0.5 λ(Q, P) with λ the mean Euclidean
/// nearest-neighbour distance, and its gradient with respect to P.
///
/// For the P -> Q direction d|p - q|/dp = (p - q)/|p - q|; for Q -> P every q pushes its nearest p
/// along (p - q)/|p - q|. Nearest-neighbour assignments are held fixed (the usual subgradient); a zero
/// distance contributes a zero subgradient.
pub fn chamfer(p: &[DVec3], q: &PointCloud) -> Result<ChamferOutput> {
    chamfer_impl(p, q, Convention::Paper)
}

/// PyTorch3D's `chamfer_distance` (default mean reductions): mean |p - q|² + mean |q - p|², the number
/// the original TerrainMesh code logged as its chamfer loss. Not l3: use [`chamfer`] for eq. (3).
pub fn chamfer_distance_pytorch3d(p: &[DVec3], q: &PointCloud) -> Result<ChamferOutput> {
    chamfer_impl(p, q, Convention::PyTorch3d)
}

fn chamfer_impl(p: &[DVec3], q: &PointCloud, convention: Convention) -> Result<ChamferOutput> {
    check_points(p, "chamfer source P")?;
    let (np, nq) = (p.len() as f64, q.len() as f64);
    let (scale_p, scale_q) = match convention {
        Convention::Paper => (0.5 / np, 0.5 / nq),
        Convention::PyTorch3d => (1.0 / np, 1.0 / nq),
    };
    // Each term returns (its contribution to the direction's sum, scale * d term / d p).
    let term = |diff: DVec3, scale: f64| -> (f64, DVec3) {
        match convention {
            Convention::Paper => {
                let d = diff.length();
                (d, if d > 0.0 { diff * (scale / d) } else { DVec3::ZERO })
            }
            Convention::PyTorch3d => (diff.length_squared(), diff * (2.0 * scale)),
        }
    };
    // The queries run in parallel (the P tree is built while P -> Q is queried); sums and the gradient
    // scatter then run in point order, so the result is bit-identical to a serial run on any number of
    // threads.
    let (p_tree, p_terms) = rayon::join(
        || build_tree(p, "chamfer source P"),
        || -> Vec<(f64, DVec3)> {
            p.par_iter().with_min_len(QUERY_CHUNK).map(|&pi| term(pi - q.points[nearest(&q.tree, pi)], scale_p)).collect()
        },
    );
    let p_tree = p_tree?;
    let q_terms: Vec<(usize, f64, DVec3)> = q
        .points
        .par_iter()
        .with_min_len(QUERY_CHUNK)
        .map(|&qj| {
            let i = nearest(&p_tree, qj);
            let (t, g) = term(p[i] - qj, scale_q);
            (i, t, g)
        })
        .collect();
    let mut sum_pq = 0.0;
    let mut grad_points: Vec<DVec3> = p_terms
        .into_iter()
        .map(|(t, g)| {
            sum_pq += t;
            g
        })
        .collect();
    let mut sum_qp = 0.0;
    for (i, t, g) in q_terms {
        sum_qp += t;
        grad_points[i] += g;
    }
    let (p_to_q, q_to_p) = (sum_pq / np, sum_qp / nq);
    let value = match convention {
        Convention::Paper => 0.5 * p_to_q + 0.5 * q_to_p,
        Convention::PyTorch3d => p_to_q + q_to_p,
    };
    Ok(ChamferOutput { value, p_to_q, q_to_p, grad_points })
}
