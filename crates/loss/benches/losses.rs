//! Criterion benchmarks of the losses; sizes are listed in benches/README.md.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use terramesh_loss::{L3Options, LossWeights, Objective, PointCloud, PseudoGtOptions, SurfaceSamples, chamfer, l3};
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{Camera, GridMesh, TriMesh};

const W: u32 = 512;
const H: u32 = 512;

fn camera() -> Camera {
    Camera::new(512.0, 512.0, 256.0, 256.0, W, H).unwrap()
}

/// A dense 512 x 512 target depth seen from ~100 m: smooth terrain with one 15 m box building.
fn target_depth() -> Vec<f64> {
    (0..(W * H) as usize)
        .map(|p| {
            let (r, c) = ((p / W as usize) as f64, (p % W as usize) as f64);
            let building = if (200.0..300.0).contains(&r) && (150.0..260.0).contains(&c) { -15.0 } else { 0.0 };
            100.0 + 2.5 * (c / 70.0).sin() * (r / 90.0).cos() + building
        })
        .collect()
}

/// The 32 x 32 grid (1024 vertices, 1922 faces) lifted to the target depth at its vertices, as an
/// initialised mesh is: close to the target, with the building's walls smeared over one cell.
fn initialised_mesh(depth: &[f64]) -> (GridMesh, TriMesh) {
    let grid = GridMesh::new(32, W, H).unwrap();
    let depths: Vec<f64> = (0..grid.num_vertices())
        .map(|i| {
            let uv = grid.vertex_uv(i);
            let c = (uv.x.max(0.0) as usize).min(W as usize - 1);
            let r = (uv.y.max(0.0) as usize).min(H as usize - 1);
            depth[r * W as usize + c]
        })
        .collect();
    let mesh = grid.lift(&camera(), &depths).unwrap();
    (grid, mesh)
}

fn bench_losses(c: &mut Criterion) {
    let cam = camera();
    let depth = target_depth();
    let (grid, mesh) = initialised_mesh(&depth);
    let target = PointCloud::from_depth(&depth, &cam, &PseudoGtOptions::default()).unwrap();
    let p: Vec<DVec3> = SurfaceSamples::draw(&mesh, 10_000, 0).unwrap().points(&mesh).unwrap();

    c.bench_function("chamfer_10k_x_10k_with_grad", |b| b.iter(|| chamfer(black_box(&p), &target).unwrap()));
    c.bench_function("l3_1024v_10k_x_10k_with_grad", |b| {
        b.iter(|| l3(black_box(&mesh), &target, &L3Options::default()).unwrap())
    });
    let lap = grid.normalized_laplacian();
    let objective = Objective {
        camera: &cam,
        target_depth_m: &depth,
        target_samples: Some(&target),
        normalized_laplacian: &lap,
        edges: grid.edges(),
        weights: LossWeights::REFINE,
        l3: L3Options::default(),
    };
    c.bench_function("total_refine_1024v_512x512", |b| b.iter(|| objective.evaluate(black_box(&mesh), None).unwrap()));
    c.bench_function("pseudo_gt_512x512_10k_samples", |b| {
        b.iter(|| PointCloud::from_depth(black_box(&depth), &cam, &PseudoGtOptions::default()).unwrap())
    });
}

criterion_group!(benches, bench_losses);
criterion_main!(benches);
