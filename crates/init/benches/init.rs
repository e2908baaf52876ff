//! Initialiser speed: least squares and IRLS with the cached symbolic factorisation, the solver variants,
//! the uncached reference, the paper's gradient-descent initialiser, and SD-tri. Sizes and targets are in
//! `benches/README.md`.

use std::hint::black_box;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion};
use terramesh_init::synthetic::{NoiseModel, SyntheticScene};
use terramesh_init::{
    Factorization, FillOrdering, GradientDescentConfig, InitConfig, Initializer, SolverOptions, DepthMeasurement,
    gradient_descent_init, sd_tri,
};
use terramesh_mesh::{Camera, GridMesh};

/// (vertices per side, sparse points): 576 / 1024 / 2025 vertices.
const SIZES: [(usize, usize); 3] = [(24, 500), (32, 1000), (45, 2000)];

fn camera() -> Camera {
    Camera::new(2560.0, 2560.0, 256.0, 256.0, 512, 512).expect("valid camera")
}

/// A city scene (step edges) sampled with SfM-like noise and 10% gross outliers.
fn frame(points: usize) -> Vec<DepthMeasurement> {
    SyntheticScene::city(camera(), 100.0, 10, 7).sample(points, &NoiseModel::sfm_like(), 11)
}

fn grid(n: usize) -> GridMesh {
    GridMesh::new(n, 512, 512).expect("grid")
}

fn bench_init(c: &mut Criterion) {
    let mut group = c.benchmark_group("init");
    group.measurement_time(Duration::from_secs(3)).warm_up_time(Duration::from_millis(500));
    for (n, points) in SIZES {
        let sparse = frame(points);
        let id = format!("{}v_{}p", n * n, points);
        let mut init = Initializer::new(grid(n), camera()).expect("initializer");
        let ls = InitConfig::least_squares();
        let robust = InitConfig::default();
        group.bench_with_input(BenchmarkId::new("least_squares", &id), &sparse, |b, s| {
            b.iter(|| black_box(init.initialize(s, &ls).expect("init")))
        });
        group.bench_with_input(BenchmarkId::new("irls_default", &id), &sparse, |b, s| {
            b.iter(|| black_box(init.initialize(s, &robust).expect("init")))
        });
        // The same fit and its effective number of parameters (the gate's allowance), 8 / 32 probes.
        for probes in [8, 32] {
            group.bench_with_input(BenchmarkId::new(format!("irls_default_dof{probes}"), &id), &sparse, |b, s| {
                b.iter(|| black_box(init.initialize_with_dof(s, &robust, probes).expect("init")))
            });
        }
        for (name, options) in [
            ("least_squares_amd", SolverOptions { ordering: FillOrdering::Amd, ..SolverOptions::default() }),
            (
                "least_squares_simplicial",
                SolverOptions { factorization: Factorization::Simplicial, ..SolverOptions::default() },
            ),
        ] {
            let mut variant = Initializer::with_options(grid(n), camera(), options).expect("initializer");
            group.bench_with_input(BenchmarkId::new(name, &id), &sparse, |b, s| {
                b.iter(|| black_box(variant.initialize(s, &ls).expect("init")))
            });
        }
        group.bench_with_input(BenchmarkId::new("least_squares_uncached", &id), &sparse, |b, s| {
            b.iter(|| black_box(init.initialize_uncached(s, &ls).expect("init")))
        });
        group.bench_with_input(BenchmarkId::new("build_initializer", &id), &n, |b, &n| {
            b.iter(|| black_box(Initializer::new(grid(n), camera()).expect("initializer")))
        });
    }
    group.finish();

    // The paper's method: 100 Adam steps through the renderer and the losses. Same inputs, so the ratio
    // to `init/irls_default` is the speed-up.
    let mut group = c.benchmark_group("init_gradient_descent");
    group.sample_size(10).measurement_time(Duration::from_secs(5)).warm_up_time(Duration::from_millis(500));
    let config = GradientDescentConfig::default();
    for (n, points) in SIZES {
        let sparse = frame(points);
        let g = grid(n);
        group.bench_with_input(BenchmarkId::new("adam_100", format!("{}v_{}p", n * n, points)), &sparse, |b, s| {
            b.iter(|| black_box(gradient_descent_init(&g, &camera(), s, &config).expect("gradient descent")))
        });
    }
    group.finish();
}

fn bench_sdtri(c: &mut Criterion) {
    let mut group = c.benchmark_group("sdtri");
    group.measurement_time(Duration::from_secs(3)).warm_up_time(Duration::from_millis(500));
    for points in [500, 1000, 2000] {
        let sparse = frame(points);
        group.bench_with_input(BenchmarkId::from_parameter(points), &sparse, |b, s| {
            b.iter(|| black_box(sd_tri(s, &camera()).expect("sd-tri")))
        });
    }
    group.finish();
}

fn main() {
    let mut c = Criterion::default().configure_from_args();
    bench_init(&mut c);
    bench_sdtri(&mut c);
    c.final_summary();
}
