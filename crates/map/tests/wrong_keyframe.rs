//! One wrong keyframe among good ones, on an analytic terrain seen by a 3 x 3 sweep of nadir keyframes:
//! the reference Kalman rule keeps a wrong *first* keyframe wherever it saw (its gate then rejects the
//! good ones), ours outvotes it. Both reject a wrong keyframe that comes late.

use terramesh_map::{Fusion, Map, MapConfig};
use terramesh_mesh::glam::{DMat3, DVec3};
use terramesh_mesh::{Camera, GridMesh, Pose, TriMesh};

fn ground(x: f64, y: f64) -> f64 {
    5.0 * (x / 20.0).sin() + 3.0 * (y / 15.0).cos()
}

/// The keyframe mesh (camera frame) of the terrain seen from `world_from_camera`, raised by `offset_m`.
fn keyframe(grid: &GridMesh, camera: &Camera, world_from_camera: &Pose, offset_m: f64) -> TriMesh {
    let flat = grid.flat(camera, 1.0).unwrap();
    let vertices = flat
        .vertices
        .iter()
        .map(|&ray_cam| {
            let ray = world_from_camera.transform_vector(ray_cam);
            let origin = world_from_camera.translation;
            // Fixed point on the depth t: origin.z + t ray.z = ground(origin.xy + t ray.xy).
            let mut t = origin.z / -ray.z;
            for _ in 0..50 {
                let p = origin + t * ray;
                t = (origin.z - ground(p.x, p.y) - offset_m) / -ray.z;
            }
            t * ray_cam
        })
        .collect();
    TriMesh::new(vertices, flat.faces).unwrap()
}

/// Mean |map - ground| over the cells of the map within the central 60 x 60 m.
fn error(map: &Map) -> f64 {
    let (mut sum, mut n) = (0.0, 0);
    for i in 0..120 {
        for j in 0..120 {
            let (x, y) = (-30.0 + 0.25 + 0.5 * i as f64, -30.0 + 0.25 + 0.5 * j as f64);
            if let Some(h) = map.height_at(x, y) {
                sum += (h - ground(x, y)).abs();
                n += 1;
            }
        }
    }
    assert!(n > 10_000, "{n} cells");
    sum / n as f64
}

fn run(fusion: Fusion, wrong: Option<usize>) -> f64 {
    let camera = Camera::new(100.0, 100.0, 50.0, 50.0, 100, 100).unwrap();
    let grid = GridMesh::new(16, 100, 100).unwrap();
    let down = DMat3::from_cols(DVec3::X, -DVec3::Y, -DVec3::Z);
    let mut map = Map::new(MapConfig { resolution_m: 0.5, fusion, keep_merged_mesh: false, ..MapConfig::default() }).unwrap();
    // Centre first, then the ring: the first keyframe overlaps all the others.
    let order = [(0, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0)];
    for (k, (i, j)) in order.iter().enumerate() {
        let pose = Pose::new(down, DVec3::new(20.0 * f64::from(*i), 20.0 * f64::from(*j), 100.0)).unwrap();
        let offset = if wrong == Some(k) { 20.0 } else { 0.0 };
        map.insert(&keyframe(&grid, &camera, &pose, offset), &pose).unwrap();
    }
    error(&map)
}

#[test]
fn a_wrong_first_keyframe_locks_the_kalman_map_but_not_ours() {
    let (clean_k, clean_r) = (run(Fusion::Kalman, None), run(Fusion::Robust, None));
    // Without a wrong keyframe both are within the grid's interpolation error of the terrain.
    assert!(clean_k < 0.3 && clean_r < 0.3, "clean: kalman {clean_k}, robust {clean_r}");
    let (first_k, first_r) = (run(Fusion::Kalman, Some(0)), run(Fusion::Robust, Some(0)));
    assert!(first_k > 10.0, "kalman keeps the wrong first keyframe: {first_k}");
    assert!(first_r < 0.5, "robust outvotes it: {first_r}");
    let (late_k, late_r) = (run(Fusion::Kalman, Some(4)), run(Fusion::Robust, Some(4)));
    assert!(late_k < 0.5 && late_r < 0.5, "a late wrong keyframe: kalman {late_k}, robust {late_r}");
    println!("MAE (m): clean kalman {clean_k:.3} robust {clean_r:.3}; wrong first {first_k:.3} / {first_r:.3}; wrong fifth {late_k:.3} / {late_r:.3}");
}
