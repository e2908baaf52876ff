//! Fixtures and the finite-difference checker shared by the integration tests.
#![allow(dead_code)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{Camera, GridMesh, TriMesh};

/// A small camera with the principal point at the image centre.
pub fn camera(width: u32, height: u32) -> Camera {
    Camera::new(40.0, 40.0, width as f64 / 2.0, height as f64 / 2.0, width, height).unwrap()
}

/// An n x n grid lifted to random depths in [lo, hi] (a height field seen from the camera).
pub fn random_grid_mesh(n: usize, camera: &Camera, lo: f64, hi: f64, seed: u64) -> (GridMesh, TriMesh) {
    let grid = GridMesh::new(n, camera.width, camera.height).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let depths: Vec<f64> = (0..grid.num_vertices()).map(|_| rng.random_range(lo..hi)).collect();
    let mesh = grid.lift(camera, &depths).unwrap();
    (grid, mesh)
}

/// The n x n grid lifted to random depths in [lo, hi] with every vertex also moved by up to 0.3 px
/// in the image plane, so that no pixel centre lies on an edge (there the rendered depth has a
/// crease and central differences straddle it).
pub fn random_height_field(n: usize, camera: &Camera, lo: f64, hi: f64, seed: u64) -> (GridMesh, TriMesh) {
    let (grid, mut mesh) = random_grid_mesh(n, camera, lo, hi, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    for v in &mut mesh.vertices {
        let uv = camera.project_unchecked(*v);
        let moved = uv + terramesh_mesh::glam::DVec2::new(rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3));
        *v = camera.unproject(moved, v.z);
    }
    (grid, mesh)
}

/// A mesh with the grid's topology and vertices jittered in all three axes.
pub fn random_jittered_mesh(n: usize, jitter: f64, seed: u64) -> TriMesh {
    let grid = GridMesh::new(n, 8, 8).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let vertices = (0..grid.num_vertices())
        .map(|i| {
            let uv = grid.vertex_uv(i);
            let j = DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            DVec3::new(uv.x * 0.5, uv.y * 0.5, 3.0) + j * jitter
        })
        .collect();
    TriMesh::new(vertices, grid.faces().to_vec()).unwrap()
}

/// Random points in a box.
pub fn random_points(count: usize, lo: DVec3, hi: DVec3, seed: u64) -> Vec<DVec3> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| DVec3::new(rng.random_range(lo.x..hi.x), rng.random_range(lo.y..hi.y), rng.random_range(lo.z..hi.z)))
        .collect()
}

/// Central finite differences of `f` at `x` with step `h`, one per coordinate.
pub fn finite_difference(x: &[DVec3], h: f64, f: impl Fn(&[DVec3]) -> f64) -> Vec<DVec3> {
    let mut work = x.to_vec();
    let mut out = vec![DVec3::ZERO; x.len()];
    for i in 0..x.len() {
        for k in 0..3 {
            let orig = work[i][k];
            work[i][k] = orig + h;
            let plus = f(&work);
            work[i][k] = orig - h;
            let minus = f(&work);
            work[i][k] = orig;
            out[i][k] = (plus - minus) / (2.0 * h);
        }
    }
    out
}

/// ‖a - b‖ / ‖b‖ over all coordinates.
pub fn relative_error(analytic: &[DVec3], numeric: &[DVec3]) -> f64 {
    assert_eq!(analytic.len(), numeric.len());
    let diff: f64 = analytic.iter().zip(numeric).map(|(a, b)| (*a - *b).length_squared()).sum();
    let norm: f64 = numeric.iter().map(|b| b.length_squared()).sum();
    assert!(norm > 0.0, "the numeric gradient is zero: the check would be vacuous");
    (diff / norm).sqrt()
}

/// Asserts that `analytic` matches central differences of `f` to relative error < 1e-3.
pub fn check_gradient(x: &[DVec3], analytic: &[DVec3], h: f64, f: impl Fn(&[DVec3]) -> f64) {
    let numeric = finite_difference(x, h, f);
    let err = relative_error(analytic, &numeric);
    assert!(err < 1e-3, "gradient relative error {err:e} >= 1e-3");
}
