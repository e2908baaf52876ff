//! Renderer benchmarks; sizes in benches/README.md.

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{Camera, GridMesh, TriMesh};
use terramesh_render::{RasterOptions, rasterize, render_depth, render_rgbd};

fn camera_512() -> Camera {
    Camera::new(512.0, 512.0, 256.0, 256.0, 512, 512).unwrap()
}

/// The 32 x 32 grid (1922 faces) lifted to random depths in [20, 40] m.
fn grid_32(cam: &Camera) -> TriMesh {
    let grid = GridMesh::new(32, cam.width, cam.height).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let depths: Vec<f64> = (0..grid.num_vertices()).map(|_| rng.random_range(20.0..40.0)).collect();
    grid.lift(cam, &depths).unwrap()
}

/// A 708 x 708-vertex heightfield terrain (999 698 faces) 300 m across, seen obliquely from 110 m up:
/// part of it falls outside the image, hills occlude each other, most faces are below a pixel.
fn terrain_1m() -> TriMesh {
    let n = 708usize;
    let half = 150.0;
    let height = |x: f64, y: f64| 8.0 * (x / 23.0).sin() * (y / 17.0).cos() + 3.0 * (x / 5.3 + y / 7.1).sin();
    let eye = DVec3::new(0.0, -120.0, 110.0);
    let forward = (DVec3::new(0.0, 20.0, 0.0) - eye).normalize();
    let right = forward.cross(DVec3::Z).normalize();
    let down = forward.cross(right);
    let mut vertices = Vec::with_capacity(n * n);
    let mut colors = Vec::with_capacity(n * n);
    for r in 0..n {
        for c in 0..n {
            let x = -half + 2.0 * half * c as f64 / (n - 1) as f64;
            let y = -half + 2.0 * half * r as f64 / (n - 1) as f64;
            let h = height(x, y);
            let d = DVec3::new(x, y, h) - eye;
            vertices.push(DVec3::new(right.dot(d), down.dot(d), forward.dot(d)));
            let t = ((h + 11.0) / 22.0) as f32;
            colors.push([0.2 + 0.5 * t, 0.5 - 0.2 * t, 0.1 + 0.1 * t]);
        }
    }
    let mut faces = Vec::with_capacity(2 * (n - 1) * (n - 1));
    for r in 0..n - 1 {
        for c in 0..n - 1 {
            let (a, b, d, e) =
                ((r * n + c) as u32, (r * n + c + 1) as u32, ((r + 1) * n + c) as u32, ((r + 1) * n + c + 1) as u32);
            faces.push([a, d, b]);
            faces.push([b, d, e]);
        }
    }
    let mut mesh = TriMesh::new(vertices, faces).unwrap();
    mesh.colors = Some(colors);
    mesh
}

fn grid_benches(c: &mut Criterion) {
    let cam = camera_512();
    let mesh = grid_32(&cam);
    c.bench_function("depth_grid32_512", |b| b.iter(|| render_depth(black_box(&mesh), &cam).unwrap()));
    c.bench_function("rasterize_grid32_512", |b| b.iter(|| rasterize(black_box(&mesh), &cam).unwrap()));
    let frags = rasterize(&mesh, &cam).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let grad: Vec<f64> = (0..frags.len()).map(|_| rng.random_range(-1.0..1.0)).collect();
    c.bench_function("backward_depth_grid32_512", |b| {
        b.iter(|| frags.backward_depth(black_box(&mesh), &cam, black_box(&grad)).unwrap())
    });
}

fn scene_benches(c: &mut Criterion) {
    let cam = camera_512();
    let mesh = terrain_1m();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let opts = RasterOptions { parallel: true, ..Default::default() };
    let mut group = c.benchmark_group("scene_1m");
    group.sample_size(10).measurement_time(Duration::from_secs(8));
    group.bench_function("rgbd_512_2threads", |b| {
        b.iter(|| pool.install(|| render_rgbd(black_box(&mesh), &cam, &opts, None).unwrap()))
    });
    let serial = RasterOptions::default();
    group
        .bench_function("rgbd_512_1thread", |b| b.iter(|| render_rgbd(black_box(&mesh), &cam, &serial, None).unwrap()));
    group.finish();
}

criterion_group!(benches, grid_benches, scene_benches);
criterion_main!(benches);
