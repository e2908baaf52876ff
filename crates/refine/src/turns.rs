//! Turns at test time: the keyframe refined as it is and turned by quarter or half turns, the results
//! combined per vertex.
//!
//! The refiner is trained with the eight pixel-grid symmetries in its augmentation ([`crate::augment`]),
//! so a keyframe turned by 90 degrees is as much its input as the keyframe itself, and its errors on the
//! two differ. [`crate::Refiner::with_turns`] refines the keyframe and its turns (image, sparse-depth
//! mask, sparse depths and intrinsics turned alike, each with its own initial mesh fitted to the turned
//! sparse depths, each through the whole default path: mirror consensus, gate, passes), turns every mesh
//! back onto the keyframe's grid ([`depths_back`]) and moves each vertex of the keyframe's initial mesh
//! along its ray to the median of the depths (of four: the mean of the middle two; of two: their mean).
//! With 4 turns: 3.0-6.4 % lower l2 than one on every split measured, at four times the cost
//! (docs/MODEL.md "Turns at test time").

use terramesh_init::DepthMeasurement;
use terramesh_mesh::{Camera, TriMesh};

use crate::augment::Symmetry;
use crate::consensus::SymmetricKeyframe;
use crate::{RefineError, Result};

/// The turns [`crate::Refiner::with_turns`] takes: 1 (the keyframe as it is), 2 (and its half turn),
/// 4 (and its three quarter turns).
pub const TURNS: [usize; 3] = [1, 2, 4];

/// The symmetries of `turns` (clockwise quarter turns; the first is the identity).
pub fn symmetries(turns: usize) -> Result<Vec<Symmetry>> {
    let quarters: &[u8] = match turns {
        1 => &[0],
        2 => &[0, 2],
        4 => &[0, 1, 2, 3],
        _ => return Err(RefineError::BadInput(format!("turns {turns}: must be 1, 2 or 4"))),
    };
    Ok(quarters.iter().map(|&q| Symmetry { mirror: false, quarter_turns: q }).collect())
}

/// A keyframe turned by `symmetry` (quarter turns, no mirror), its sparse depths in the turned image's
/// row-major order, its initial mesh from `fit` (the initialiser `input.initial` came from, with its
/// options).
pub fn turned(
    input: &crate::RefineInput<'_>,
    symmetry: Symmetry,
    fit: impl FnOnce(&Camera, &[DepthMeasurement]) -> Result<TriMesh>,
) -> Result<SymmetricKeyframe> {
    if symmetry.mirror {
        return Err(RefineError::BadInput("turns: a turn has no mirror (the mirror consensus is the mirror)".into()));
    }
    SymmetricKeyframe::under(input, symmetry, true, fit)
}

/// The depths of a mesh over the turned keyframe's `grid x grid` grid, in the order of the keyframe's
/// grid: the keyframe's vertex (r, c) takes the turned grid's vertex where the turn moves grid position
/// (r, c) (a turn keeps every camera-frame depth, and a quarter turn maps a grid's vertices onto each
/// other whatever the image's aspect: the spacing follows the side each axis runs along).
pub fn depths_back(turned: &TriMesh, symmetry: Symmetry, grid: usize) -> Result<Vec<f64>> {
    if turned.vertices.len() != grid * grid {
        return Err(RefineError::BadInput(format!("turns: a mesh of {} vertices for a {grid} x {grid} grid", turned.vertices.len())));
    }
    let g = grid as u32;
    Ok((0..grid * grid)
        .map(|i| {
            let (r, c) = symmetry.pixel((i / grid) as u32, (i % grid) as u32, g, g);
            turned.vertices[(r * g + c) as usize].z
        })
        .collect())
}

/// The median of each vertex's depths over the turns (`depths[turn][vertex]`; an even count: the mean of
/// the middle two), the keyframe's `initial` vertices moved along their rays to it.
pub fn combine(initial: &TriMesh, depths: &[Vec<f64>]) -> Result<TriMesh> {
    let nv = initial.vertices.len();
    if depths.is_empty() || depths.iter().any(|d| d.len() != nv) {
        return Err(RefineError::BadInput(format!("turns: {} depth lists for a mesh of {nv} vertices", depths.len())));
    }
    let vertices = (0..nv)
        .map(|i| {
            let mut z: Vec<f64> = depths.iter().map(|d| d[i]).collect();
            z.sort_by(f64::total_cmp);
            let n = z.len();
            let median = if n % 2 == 1 { z[n / 2] } else { 0.5 * (z[n / 2 - 1] + z[n / 2]) };
            let v0 = initial.vertices[i];
            if median.is_finite() && median > 0.0 && v0.z > 0.0 { v0 * (median / v0.z) } else { v0 }
        })
        .collect();
    Ok(TriMesh::new(vertices, initial.faces.clone())?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use terramesh_mesh::glam::DVec3;

    #[test]
    fn a_turned_position_is_where_the_turned_camera_sees_the_turned_point() {
        // fx != fy, an off-centre principal point and a non-square image, so that a wrong convention shows.
        let c = Camera::new(70.0, 90.0, 21.3, 17.9, 48, 32).unwrap();
        let p = DVec3::new(3.0, -2.0, 40.0);
        let (u, v) = (c.cx + c.fx * p.x / p.z, c.cy + c.fy * p.y / p.z);
        for q in 0..4 {
            let s = Symmetry { mirror: false, quarter_turns: q };
            let t = s.camera(&c).unwrap();
            let tp = s.point(p);
            let (tu, tv) = s.position(u, v, c.width, c.height);
            assert!((tu - (t.cx + t.fx * tp.x / tp.z)).abs() < 1e-9 && (tv - (t.cy + t.fy * tp.y / tp.z)).abs() < 1e-9, "turn {q}");
            // The pixel holding (u, v) goes where the turned position lies.
            let (r, col) = s.pixel(v as u32, u as u32, c.width, c.height);
            assert_eq!((r, col), (tv as u32, tu as u32), "turn {q}");
        }
        // The left edge (u = 0 after a turn would be the new width) stays inside the turned image.
        let s = Symmetry { mirror: false, quarter_turns: 1 };
        let (tu, _) = s.position(5.0, 0.0, 48, 32);
        assert!(tu < 32.0 && tu > 31.99);
        // The mirror: u' = W - u, the left edge just inside the right one.
        assert_eq!(crate::consensus::MIRROR.position(5.5, 7.0, 48, 32), (42.5, 7.0));
        assert!(crate::consensus::MIRROR.position(0.0, 7.0, 48, 32).0 < 48.0);
        // One outside the image stays outside (the fit then leaves it out).
        assert_eq!(crate::consensus::MIRROR.position(-5.0, 7.0, 48, 32), (53.0, 7.0));
        assert_eq!(s.position(5.0, -2.0, 48, 32), (34.0, 5.0));
    }

    #[test]
    fn depths_come_back_to_the_twin_vertices_and_the_median_moves_along_rays() {
        let grid = 3;
        // Depth = 10 r + c on the keyframe's grid; the quarter-turned grid holds the keyframe's vertex
        // (r, c) at (c, 2 - r).
        let mut turned = vec![DVec3::ZERO; 9];
        for r in 0..3 {
            for c in 0..3 {
                turned[c * 3 + (2 - r)] = DVec3::new(0.0, 0.0, (10 * r + c) as f64 + 1.0);
            }
        }
        let faces = vec![[0u32, 1, 3]];
        let mesh = TriMesh::new(turned, faces.clone()).unwrap();
        let back = depths_back(&mesh, Symmetry { mirror: false, quarter_turns: 1 }, grid).unwrap();
        let want: Vec<f64> = (0..9).map(|i| (10 * (i / 3) + i % 3) as f64 + 1.0).collect();
        assert_eq!(back, want);
        assert!(depths_back(&mesh, Symmetry::default(), 2).is_err());

        let initial = TriMesh::new((0..9).map(|i| DVec3::new(i as f64, 1.0, 2.0)).collect(), faces).unwrap();
        let depths = vec![vec![4.0; 9], vec![8.0; 9], vec![1.0; 9], vec![6.0; 9]];
        let m = combine(&initial, &depths).unwrap();
        for (a, b) in m.vertices.iter().zip(&initial.vertices) {
            assert!((a.z - 5.0).abs() < 1e-12); // the middle two of 1, 4, 6, 8
            assert!((a.x / a.z - b.x / b.z).abs() < 1e-12 && (a.y / a.z - b.y / b.z).abs() < 1e-12);
        }
        assert!(combine(&initial, &[vec![1.0; 8]]).is_err());
        assert_eq!(symmetries(4).unwrap().len(), 4);
        assert!(symmetries(3).is_err());
    }
}
