//! Map update per keyframe: one 32 x 32-vertex keyframe mesh (1922 faces, the initialiser's default grid)
//! of a 256 x 256 camera at 500 m (the tiny preset's WHU-like view, about 100 m across), fused at the
//! default 0.5 m cells into a map that already holds a 5 x 5 sweep of such keyframes.

use criterion::{Criterion, criterion_group, criterion_main};
use terramesh_map::{Fusion, Map, MapConfig};
use terramesh_mesh::glam::{DMat3, DVec3};
use terramesh_mesh::{Camera, GridMesh, Pose, TriMesh};

fn keyframe(camera: &Camera, seed: u64) -> TriMesh {
    let grid = GridMesh::new(32, camera.width, camera.height).unwrap();
    let mut mesh = grid.flat(camera, 500.0).unwrap();
    // Deterministic relief so cells see different heights.
    for (i, v) in mesh.vertices.iter_mut().enumerate() {
        let s = ((i as u64).wrapping_mul(2654435761).wrapping_add(seed) % 1000) as f64 / 1000.0;
        *v *= 1.0 - 0.01 * s;
    }
    mesh
}

fn bench(c: &mut Criterion) {
    let camera = Camera::new(1280.0, 1280.0, 128.0, 128.0, 256, 256).unwrap();
    let down = DMat3::from_cols(DVec3::X, -DVec3::Y, -DVec3::Z);
    let poses: Vec<Pose> = (0..25).map(|k| Pose::new(down, DVec3::new((k % 5) as f64 * 30.0, (k / 5) as f64 * 30.0, 500.0)).unwrap()).collect();
    let mesh = keyframe(&camera, 1);
    for fusion in [Fusion::Kalman, Fusion::Robust] {
        let config = MapConfig { fusion, keep_merged_mesh: false, ..MapConfig::default() };
        let mut map = Map::new(config).unwrap();
        for p in &poses {
            map.insert(&mesh, p).unwrap();
        }
        let mut k = 0;
        c.bench_function(&format!("map_update_{fusion}_0.5m"), |b| {
            b.iter(|| {
                k = (k + 1) % poses.len();
                map.insert(&mesh, &poses[k]).unwrap()
            })
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
