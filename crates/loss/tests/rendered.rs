//! The losses that go through the renderer: l2, l3 against rendered depth, and the weighted total.

mod common;

use common::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_loss::*;
use terramesh_mesh::glam::{DVec2, DVec3};
use terramesh_mesh::{Camera, TriMesh};
use terramesh_render::{rasterize, render_depth};

fn with_vertices(mesh: &TriMesh, v: &[DVec3]) -> TriMesh {
    TriMesh { vertices: v.to_vec(), ..mesh.clone() }
}

/// A smooth terrain whose image-plane footprint is exactly the pixel-centre lattice of the camera
/// (widened by 0.01 px so the border pixel centres are surely covered): an m x m lattice of rays
/// through (u, v) in [0.5, W - 0.5] x [0.5, H - 0.5], lifted to depth 20 + gentle waves.
fn footprint_terrain(camera: &Camera, m: usize, seed: u64) -> TriMesh {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (a, b) = (rng.random_range(0.0..6.0), rng.random_range(0.0..6.0));
    let (w, h) = (camera.width as f64, camera.height as f64);
    let mut vertices = Vec::with_capacity(m * m);
    for r in 0..m {
        for c in 0..m {
            let u = 0.49 + (w - 0.98) * c as f64 / (m - 1) as f64;
            let v = 0.49 + (h - 0.98) * r as f64 / (m - 1) as f64;
            let depth = 20.0 + 0.8 * (u / 9.0 + a).sin() * (v / 7.0 + b).cos();
            vertices.push(camera.unproject(DVec2::new(u, v), depth));
        }
    }
    let mut faces = Vec::new();
    for r in 0..m - 1 {
        for c in 0..m - 1 {
            let (p, q, s, t) =
                ((r * m + c) as u32, (r * m + c + 1) as u32, ((r + 1) * m + c) as u32, ((r + 1) * m + c + 1) as u32);
            faces.push([p, s, q]);
            faces.push([q, s, t]);
        }
    }
    TriMesh::new(vertices, faces).unwrap()
}

/// A target depth with random values in [lo, hi] and about one pixel in five without data.
fn random_target(camera: &Camera, lo: f64, hi: f64, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..(camera.width * camera.height) as usize)
        .map(|_| if rng.random_bool(0.2) { 0.0 } else { rng.random_range(lo..hi) })
        .collect()
}

// ---------- l2 ----------

#[test]
fn l2_of_a_mesh_against_its_own_rendering_is_zero() {
    let cam = camera(40, 30);
    let (_, mesh) = random_grid_mesh(6, &cam, 8.0, 12.0, 1);
    let mut depth = render_depth(&mesh, &cam).unwrap();
    // Holes in the target change nothing but the pixel count.
    for p in (0..depth.len()).step_by(7) {
        depth[p] = 0.0;
    }
    let out = l2(&mesh, &cam, &depth).unwrap();
    assert_eq!(out.value, 0.0);
    assert_eq!(out.coverage, 1.0);
    assert_eq!(out.valid_target, depth.iter().filter(|&&d| d > 0.0).count());
    assert!(out.grad.iter().all(|g| *g == DVec3::ZERO), "sign(0) = 0 gives a zero gradient");
}

#[test]
fn l2_of_a_plane_has_the_exact_value_and_coverage() {
    let cam = camera(20, 10);
    // A fronto-parallel square at 10 m covering columns 0..10 only (u in [-1, 10]: centres 0.5..9.5).
    let corners = [DVec2::new(-1.0, -1.0), DVec2::new(10.0, -1.0), DVec2::new(-1.0, 11.0), DVec2::new(10.0, 11.0)];
    let vertices = corners.iter().map(|&uv| cam.unproject(uv, 10.0)).collect();
    let mesh = TriMesh::new(vertices, vec![[0, 2, 1], [1, 2, 3]]).unwrap();
    // Target: 10.5 on even columns, 9.0 on odd ones, no data on row 0.
    let target: Vec<f64> = (0..200)
        .map(|p| {
            if p < 20 {
                0.0
            } else if (p % 20) % 2 == 0 {
                10.5
            } else {
                9.0
            }
        })
        .collect();
    let out = l2(&mesh, &cam, &target).unwrap();
    // Covered target pixels: 9 rows x 10 columns, half with error 0.5 and half with error 1.0.
    assert_eq!((out.valid_both, out.valid_target), (90, 180));
    assert!((out.value - 0.75).abs() < 1e-12, "l2 = {}", out.value);
    assert_eq!(out.coverage, 0.5);
    // Moving the plane 1 cm away: 45 pixels get worse, 45 better by the same amount -> gradient along
    // the plane normal sums to zero; moving only the target-9.0 half would not. Check the z sum.
    let gz: f64 = out.grad.iter().map(|g| g.z).sum();
    assert!(gz.abs() < 1e-9, "sum of dl2/dz = {gz}");
}

#[test]
fn l2_gradient_matches_finite_differences() {
    let cam = camera(24, 20);
    let (_, mesh) = random_height_field(5, &cam, 9.0, 11.0, 7);
    let target = random_target(&cam, 8.0, 12.0, 8);
    let out = l2(&mesh, &cam, &target).unwrap();
    assert_eq!(out.coverage, 1.0);
    check_gradient(&mesh.vertices, &out.grad, 1e-6, |v| l2(&with_vertices(&mesh, v), &cam, &target).unwrap().value);
}

#[test]
fn l2_with_fragments_equals_l2() {
    let cam = camera(24, 20);
    let (_, mesh) = random_grid_mesh(4, &cam, 9.0, 11.0, 17);
    let target = random_target(&cam, 8.0, 12.0, 18);
    let frags = rasterize(&mesh, &cam).unwrap();
    assert_eq!(l2_with_fragments(&mesh, &cam, &frags, &target).unwrap(), l2(&mesh, &cam, &target).unwrap());
}

#[test]
fn l2_rejects_bad_input() {
    let cam = camera(16, 12);
    let (_, mesh) = random_grid_mesh(3, &cam, 9.0, 11.0, 2);
    let n = 16 * 12;
    assert!(matches!(l2(&mesh, &cam, &vec![1.0; n - 1]), Err(LossError::DepthSize { got, .. }) if got == n - 1));
    let mut nan = vec![10.0; n];
    nan[5] = f64::NAN;
    assert!(matches!(l2(&mesh, &cam, &nan), Err(LossError::BadDepth { pixel: 5, .. })));
    assert!(matches!(l2(&mesh, &cam, &vec![0.0; n]), Err(LossError::EmptyTarget)));
    // A mesh behind the camera renders nothing: zero coverage is an error, not l2 = 0.
    let behind = TriMesh { vertices: mesh.vertices.iter().map(|v| -*v).collect(), ..mesh.clone() };
    assert!(matches!(
        l2(&behind, &cam, &vec![10.0; n]),
        Err(LossError::NoOverlap { rendered_valid: 0, target_valid }) if target_valid == n
    ));
    let other = camera(8, 6);
    let frags = rasterize(&mesh, &other).unwrap();
    assert!(matches!(l2_with_fragments(&mesh, &cam, &frags, &vec![10.0; n]), Err(LossError::FragmentsSize { .. })));
}

// ---------- l3 against rendered depth ----------

#[test]
fn l3_against_its_own_rendered_depth_is_small_and_shrinks_with_samples() {
    let cam = camera(64, 48);
    let mesh = footprint_terrain(&cam, 6, 3);
    let depth = render_depth(&mesh, &cam).unwrap();
    assert!(depth.iter().all(|&d| d > 0.0), "the terrain must cover every pixel centre");
    let mut values = Vec::new();
    for count in [500, 2000, 8000, 32_000] {
        let target =
            PointCloud::from_depth(&depth, &cam, &PseudoGtOptions { stride: 1, samples: count, seed: 11 }).unwrap();
        values.push(l3(&mesh, &target, &L3Options { samples: count, seed: 12 }).unwrap().value);
    }
    // Two independent samplings of one surface: λ ~ 0.5 / sqrt(density), halving per 4x samples.
    for pair in values.windows(2) {
        assert!(pair[1] < 0.7 * pair[0], "l3 must shrink with the sample count: {values:?}");
    }
    // Surface ~ (63 x 47 px) x (20 m / 40 px)² ≈ 740 m²; 32k samples: spacing ~ 0.15 m.
    assert!(values[3] < 0.1, "l3 with 32k samples = {} m", values[3]);
}

#[test]
fn l3_of_a_terrain_shifted_by_one_metre_is_about_one_metre() {
    let cam = camera(64, 48);
    let mesh = footprint_terrain(&cam, 8, 5);
    let target =
        PointCloud::from_depth(&render_depth(&mesh, &cam).unwrap(), &cam, &PseudoGtOptions::default()).unwrap();
    let shifted = TriMesh { vertices: mesh.vertices.iter().map(|v| *v + DVec3::Z).collect(), ..mesh.clone() };
    let out = l3(&shifted, &target, &L3Options::default()).unwrap();
    assert!((out.value - 1.0).abs() < 0.05, "l3 = {}", out.value);
}

// ---------- the weighted total ----------

struct Fixture {
    cam: Camera,
    grid: terramesh_mesh::GridMesh,
    mesh: TriMesh,
    target: Vec<f64>,
    samples: PointCloud,
}

fn fixture() -> Fixture {
    let cam = camera(32, 24);
    let (grid, mesh) = random_height_field(5, &cam, 9.0, 11.0, 21);
    let (_, truth) = random_grid_mesh(7, &cam, 9.5, 10.5, 22);
    let target = render_depth(&truth, &cam).unwrap();
    let samples =
        PointCloud::from_depth(&target, &cam, &PseudoGtOptions { samples: 3000, ..Default::default() }).unwrap();
    Fixture { cam, grid, mesh, target, samples }
}

#[test]
fn total_is_the_weighted_sum_of_its_terms() {
    let f = fixture();
    let lap = f.grid.normalized_laplacian();
    let l3_opts = L3Options { samples: 3000, seed: 4 };
    let obj = Objective {
        camera: &f.cam,
        target_depth_m: &f.target,
        target_samples: Some(&f.samples),
        normalized_laplacian: &lap,
        edges: f.grid.edges(),
        weights: LossWeights::REFINE,
        l3: l3_opts,
    };
    let t = obj.evaluate(&f.mesh, None).unwrap();
    let a = l2(&f.mesh, &f.cam, &f.target).unwrap();
    let b = l3(&f.mesh, &f.samples, &l3_opts).unwrap();
    let c = laplacian_loss(&f.mesh.vertices, &lap).unwrap();
    let d = edge_loss(&f.mesh.vertices, f.grid.edges()).unwrap();
    assert_eq!(
        t.terms,
        LossTerms {
            l2: Some(a.value),
            coverage: Some(a.coverage),
            l3: Some(b.value),
            l_v: Some(c.value),
            l_e: Some(d.value),
        }
    );
    let expect = 3.0 * a.value + b.value + 0.5 * c.value + 0.01 * d.value;
    assert!((t.total - expect).abs() < 1e-12);
    for i in 0..f.mesh.vertices.len() {
        let g = a.grad[i] * 3.0 + b.grad[i] + c.grad[i] * 0.5 + d.grad[i] * 0.01;
        assert!((t.grad[i] - g).length() < 1e-12);
    }
    // Passing the fragments gives the same answer.
    let frags = rasterize(&f.mesh, &f.cam).unwrap();
    assert_eq!(obj.evaluate(&f.mesh, Some(&frags)).unwrap(), t);
}

#[test]
fn total_gradient_matches_finite_differences() {
    // l3's face choice depends on the areas, so eq. (7) with w3 > 0 is only piecewise smooth in the
    // vertices; l3's own gradient is checked with fixed samples. Here w3 = 0 and the rest is smooth.
    let f = fixture();
    let lap = f.grid.normalized_laplacian();
    let obj = Objective {
        camera: &f.cam,
        target_depth_m: &f.target,
        target_samples: None,
        normalized_laplacian: &lap,
        edges: f.grid.edges(),
        weights: LossWeights { w3: 0.0, ..LossWeights::REFINE },
        l3: L3Options::default(),
    };
    let t = obj.evaluate(&f.mesh, None).unwrap();
    check_gradient(&f.mesh.vertices, &t.grad, 1e-6, |v| obj.evaluate(&with_vertices(&f.mesh, v), None).unwrap().total);
}

#[test]
fn zero_weights_skip_their_terms() {
    let f = fixture();
    let lap = f.grid.normalized_laplacian();
    let mut obj = Objective {
        camera: &f.cam,
        target_depth_m: &f.target,
        target_samples: None,
        normalized_laplacian: &lap,
        edges: f.grid.edges(),
        weights: LossWeights::init(),
        l3: L3Options::default(),
    };
    let t = obj.evaluate(&f.mesh, None).unwrap();
    assert!(t.terms.l2.is_some() && t.terms.l_v.is_some());
    assert_eq!((t.terms.l3, t.terms.l_e), (None, None));
    assert_eq!(LossWeights::init(), LossWeights { w2: 1.0, w3: 0.0, w_v: 0.5, w_e: 0.0 });
    assert_eq!(LossWeights::refine(), LossWeights { w2: 3.0, w3: 1.0, w_v: 0.5, w_e: 0.01 });
    // Only the regularisers: a mesh that renders nothing is fine when w2 = 0.
    obj.weights = LossWeights { w2: 0.0, w3: 0.0, w_v: 1.0, w_e: 1.0 };
    let behind = TriMesh { vertices: f.mesh.vertices.iter().map(|v| -*v).collect(), ..f.mesh.clone() };
    assert!(obj.evaluate(&behind, None).unwrap().terms.l2.is_none());
    obj.weights = LossWeights::refine();
    assert!(matches!(obj.evaluate(&f.mesh, None), Err(LossError::MissingL3Target(_))));
    obj.weights = LossWeights { w_v: f64::NAN, ..LossWeights::init() };
    assert!(matches!(obj.evaluate(&f.mesh, None), Err(LossError::BadWeight { name: "wV", .. })));
}
