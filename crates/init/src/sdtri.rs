//! SD-tri, the paper's baseline (Table I): a Delaunay triangulation of the sparse pixel positions, lifted
//! to 3-D with the measured depths.

use spade::{DelaunayTriangulation, HasPosition, Point2, Triangulation};
use terramesh_mesh::glam::{DVec2, DVec3};
use terramesh_mesh::{Camera, TriMesh};

use crate::{InitError, Rejections, Result, DepthMeasurement};

/// What SD-tri did with the measurements.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SdTriDiagnostics {
    /// Measurements passed in.
    pub measurements_given: usize,
    /// Skipped before triangulation, by reason.
    pub rejected: Rejections,
    /// Valid measurements that repeated an earlier pixel position (their depths were averaged into one vertex).
    pub duplicates_merged: usize,
}

/// An SD-tri mesh and its diagnostics.
#[derive(Clone, Debug, PartialEq)]
pub struct SdTriResult {
    /// One vertex per distinct valid measurement position (camera frame), faces toward the camera.
    pub mesh: TriMesh,
    /// Pixel position of each vertex (same order as `mesh.vertices`).
    pub vertex_uvs: Vec<DVec2>,
    /// What happened.
    pub diagnostics: SdTriDiagnostics,
}

struct SdVertex {
    position: Point2<f64>,
    index: u32,
}

impl HasPosition for SdVertex {
    type Scalar = f64;
    fn position(&self) -> Point2<f64> {
        self.position
    }
}

/// Triangulates the valid measurements on the image plane (Delaunay) and lifts vertex k to
/// `camera.unproject(uv_k, depth_k)`.
///
/// Invalid measurements (non-finite, depth <= 0, outside the image) are skipped and counted; repeated
/// positions become one vertex with the mean depth. Fewer than three distinct positions, or positions on
/// one line, are errors. Faces are wound so that their normals point back at the camera, like the grid's.
pub fn sd_tri(sparse: &[DepthMeasurement], camera: &Camera) -> Result<SdTriResult> {
    camera.validate()?;
    let mut rejected = Rejections::default();
    // Keyed by the bit patterns of (u, v): both are >= 0 here (adding 0.0 turns -0.0 into +0.0), and the
    // bits of non-negative floats sort like the floats, so equal keys are exactly the repeated positions.
    let mut valid: Vec<(u128, f64)> = Vec::with_capacity(sparse.len());
    for s in sparse {
        match s.check(camera) {
            Some(why) => rejected.count(why),
            None => valid.push(((((s.u + 0.0).to_bits() as u128) << 64) | (s.v + 0.0).to_bits() as u128, s.depth_m)),
        }
    }
    valid.sort_unstable_by_key(|&(key, _)| key);
    let mut uvs: Vec<DVec2> = Vec::with_capacity(valid.len());
    let mut depths: Vec<f64> = Vec::with_capacity(valid.len());
    let mut duplicates_merged = 0;
    for group in valid.chunk_by(|a, b| a.0 == b.0) {
        duplicates_merged += group.len() - 1;
        let key = group[0].0;
        uvs.push(DVec2::new(f64::from_bits((key >> 64) as u64), f64::from_bits(key as u64)));
        depths.push(group.iter().map(|&(_, d)| d).sum::<f64>() / group.len() as f64);
    }
    if uvs.len() < 3 {
        return Err(InitError::TooFewPoints { distinct: uvs.len() });
    }
    let points: Vec<SdVertex> =
        uvs.iter().enumerate().map(|(i, uv)| SdVertex { position: Point2::new(uv.x, uv.y), index: i as u32 }).collect();
    let triangulation: DelaunayTriangulation<SdVertex> =
        DelaunayTriangulation::bulk_load(points).map_err(InitError::Triangulation)?;
    if triangulation.num_inner_faces() == 0 {
        return Err(InitError::Collinear { points: uvs.len() });
    }
    // spade winds faces counter-clockwise in (u, v) taken as a right-handed plane; with v pointing down
    // that is clockwise on screen, so the order is reversed to make normals face the camera.
    let faces: Vec<[u32; 3]> = triangulation
        .inner_faces()
        .map(|f| {
            let [a, b, c] = f.vertices().map(|v| v.data().index);
            [a, c, b]
        })
        .collect();
    let vertices: Vec<DVec3> = uvs.iter().zip(&depths).map(|(&uv, &d)| camera.unproject(uv, d)).collect();
    let mesh = TriMesh::new(vertices, faces)?;
    Ok(SdTriResult {
        mesh,
        vertex_uvs: uvs,
        diagnostics: SdTriDiagnostics { measurements_given: sparse.len(), rejected, duplicates_merged },
    })
}
