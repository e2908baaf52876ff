//! Values and gradients of the losses that need no renderer: chamfer, l3, sampling, pseudo-GT, l_V, l_E.

mod common;

use common::*;
use terramesh_loss::*;
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{Camera, GridMesh, TriMesh};

fn with_vertices(mesh: &TriMesh, v: &[DVec3]) -> TriMesh {
    TriMesh { vertices: v.to_vec(), ..mesh.clone() }
}

// ---------- chamfer on point sets ----------

#[test]
fn chamfer_exact_values_on_tiny_sets() {
    let p = [DVec3::ZERO];
    let q = PointCloud::from_points(vec![DVec3::new(3.0, 4.0, 0.0), DVec3::new(10.0, 0.0, 0.0)]).unwrap();
    let c = chamfer(&p, &q).unwrap();
    assert_eq!(c.p_to_q, 5.0);
    assert_eq!(c.q_to_p, 7.5);
    assert_eq!(c.value, 0.5 * 5.0 + 0.5 * 7.5);
    // d/dp: 0.5 * (p - q1)/5 + 0.5 * (1/2) * ((p - q1)/5 + (p - q2)/10).
    let u1 = DVec3::new(-0.6, -0.8, 0.0);
    let u2 = DVec3::new(-1.0, 0.0, 0.0);
    let expect = u1 * 0.5 + (u1 + u2) * 0.25;
    assert!((c.grad_points[0] - expect).length() < 1e-15, "{:?}", c.grad_points[0]);

    let t = chamfer_distance_pytorch3d(&p, &q).unwrap();
    assert_eq!(t.p_to_q, 25.0);
    assert_eq!(t.q_to_p, 62.5);
    assert_eq!(t.value, 87.5);
}

#[test]
fn chamfer_is_bit_identical_on_one_thread_and_on_several() {
    // The queries run in parallel; sums and the gradient scatter must not depend on the thread count.
    let cloud = |n: usize, phase: f64| -> Vec<DVec3> {
        (0..n).map(|i| {
            let t = i as f64 * 0.37 + phase;
            DVec3::new(30.0 * t.sin(), 25.0 * (1.3 * t).cos(), 60.0 + 2.0 * (0.7 * t).sin())
        }).collect()
    };
    let p = cloud(5000, 0.0);
    let q = PointCloud::from_points(cloud(4000, 0.11)).unwrap();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| chamfer(&p, &q).unwrap())
    };
    let (one, four) = (run(1), run(4));
    assert_eq!(one, four);
    assert!(one.value > 0.1 && one.grad_points.iter().any(|g| g.length() > 0.0), "{}", one.value);
}

#[test]
fn chamfer_of_identical_sets_is_zero_with_zero_gradient() {
    let pts = random_points(500, DVec3::ZERO, DVec3::ONE, 3);
    let q = PointCloud::from_points(pts.clone()).unwrap();
    let c = chamfer(&pts, &q).unwrap();
    assert_eq!(c.value, 0.0);
    assert!(c.grad_points.iter().all(|g| *g == DVec3::ZERO), "zero distance must give a zero subgradient");
}

#[test]
fn chamfer_gradient_matches_finite_differences() {
    let p = random_points(300, DVec3::ZERO, DVec3::splat(1.0), 11);
    let q = PointCloud::from_points(random_points(400, DVec3::splat(0.2), DVec3::splat(1.4), 12)).unwrap();
    let c = chamfer(&p, &q).unwrap();
    check_gradient(&p, &c.grad_points, 1e-7, |x| chamfer(x, &q).unwrap().value);
    let t = chamfer_distance_pytorch3d(&p, &q).unwrap();
    check_gradient(&p, &t.grad_points, 1e-7, |x| chamfer_distance_pytorch3d(x, &q).unwrap().value);
}

#[test]
fn chamfer_matches_brute_force() {
    let p = random_points(700, DVec3::ZERO, DVec3::new(2.0, 1.0, 0.5), 21);
    let qp = random_points(900, DVec3::splat(-0.3), DVec3::new(1.5, 1.5, 1.0), 22);
    let q = PointCloud::from_points(qp.clone()).unwrap();
    let nn = |x: DVec3, set: &[DVec3]| set.iter().map(|y| (x - *y).length()).fold(f64::INFINITY, f64::min);
    let pq = p.iter().map(|&x| nn(x, &qp)).sum::<f64>() / p.len() as f64;
    let qpd = qp.iter().map(|&x| nn(x, &p)).sum::<f64>() / qp.len() as f64;
    let c = chamfer(&p, &q).unwrap();
    assert!((c.p_to_q - pq).abs() < 1e-12 && (c.q_to_p - qpd).abs() < 1e-12);
    assert!((c.value - 0.5 * (pq + qpd)).abs() < 1e-12);
}

#[test]
fn chamfer_rejects_bad_point_sets() {
    let q = PointCloud::from_points(vec![DVec3::ZERO]).unwrap();
    assert!(matches!(chamfer(&[], &q), Err(LossError::EmptyPointSet { .. })));
    assert!(matches!(PointCloud::from_points(vec![]), Err(LossError::EmptyPointSet { .. })));
    assert_eq!(q.nearest(DVec3::new(0.1, 0.0, 0.0)), Some(0));
    assert_eq!(q.nearest(DVec3::new(f64::NAN, 0.0, 0.0)), None);
    let bad = [DVec3::new(0.0, f64::NAN, 0.0)];
    assert!(matches!(chamfer(&bad, &q), Err(LossError::NonFinitePoint { index: 0, .. })));
}

// ---------- surface sampling ----------

#[test]
fn sampling_is_area_uniform_and_seeded() {
    // Two faces with areas 1 and 3 (right triangles with legs sqrt2 and sqrt6).
    let s2 = 2f64.sqrt();
    let s6 = 6f64.sqrt();
    let v = vec![
        DVec3::ZERO,
        DVec3::new(s2, 0.0, 0.0),
        DVec3::new(0.0, s2, 0.0),
        DVec3::new(10.0, 0.0, 0.0),
        DVec3::new(10.0 + s6, 0.0, 0.0),
        DVec3::new(10.0, s6, 0.0),
    ];
    let mesh = TriMesh::new(v, vec![[0, 1, 2], [3, 4, 5]]).unwrap();
    let s = SurfaceSamples::draw(&mesh, 40_000, 5).unwrap();
    let on_big = s.faces().iter().filter(|&&f| f == 1).count() as f64 / s.len() as f64;
    assert!((on_big - 0.75).abs() < 0.01, "fraction on the area-3 face = {on_big}");
    assert!(
        s.barycentric()
            .iter()
            .all(|w| w.iter().all(|&x| (0.0..=1.0).contains(&x)) && (w[0] + w[1] + w[2] - 1.0).abs() < 1e-12)
    );
    // Uniform inside a face: the mean of uniform points is the centroid.
    let pts = s.points(&mesh).unwrap();
    let small: Vec<DVec3> = pts.iter().zip(s.faces()).filter(|(_, f)| **f == 0).map(|(p, _)| *p).collect();
    let mean = small.iter().copied().sum::<DVec3>() / small.len() as f64;
    assert!((mean - DVec3::new(s2 / 3.0, s2 / 3.0, 0.0)).length() < 0.01, "{mean:?}");
    assert_eq!(s, SurfaceSamples::draw(&mesh, 40_000, 5).unwrap());
    assert_ne!(s, SurfaceSamples::draw(&mesh, 40_000, 6).unwrap());
}

#[test]
fn sampling_skips_degenerate_faces_and_rejects_empty_surfaces() {
    let v = vec![DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::new(2.0, 0.0, 0.0)];
    let mesh = TriMesh::new(v.clone(), vec![[0, 1, 3], [0, 1, 2], [1, 1, 1]]).unwrap();
    let s = SurfaceSamples::draw(&mesh, 1000, 1).unwrap();
    assert!(s.faces().iter().all(|&f| f == 1));
    let flat = TriMesh::new(v, vec![[0, 1, 3]]).unwrap();
    assert!(matches!(SurfaceSamples::draw(&flat, 10, 1), Err(LossError::EmptySurface { .. })));
    assert!(matches!(SurfaceSamples::draw(&TriMesh::default(), 10, 1), Err(LossError::EmptySurface { .. })));
    assert!(matches!(SurfaceSamples::draw(&mesh, 0, 1), Err(LossError::ZeroSamples(0))));
    let other = TriMesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::Y], vec![[0, 1, 2]]).unwrap();
    assert!(matches!(s.points(&other), Err(LossError::SampleFaceOutOfRange { face: 1, .. })));
}

// ---------- pseudo-ground-truth mesh ----------

#[test]
fn pseudo_gt_mesh_unprojects_pixel_centres_and_drops_invalid_faces() {
    let cam = Camera::new(2.0, 2.0, 1.5, 1.5, 3, 3).unwrap();
    // 3 x 3 depth, the centre-right pixel (row 1, col 2) invalid.
    let depth = [5.0, 5.0, 5.0, 6.0, 6.0, 0.0, 7.0, 7.0, 7.0];
    let mesh = pseudo_gt_mesh(&depth, &cam, 1).unwrap();
    assert_eq!(mesh.vertices.len(), 8);
    // 4 cells x 2 faces; the invalid vertex touches [b,d,e] of cell (0,1) and both faces of cell (1,1)
    // ([a,d,b] of cell (1,1) has b = (1,2)); [a,d,b] of cell (0,1) has b = (0,2), valid.
    assert_eq!(mesh.faces.len(), 8 - 3);
    assert_eq!(mesh.vertices[0], DVec3::new((0.5 - 1.5) / 2.0 * 5.0, (0.5 - 1.5) / 2.0 * 5.0, 5.0));
    assert_eq!(mesh.vertices[4], DVec3::new(0.0, 0.0, 6.0)); // pixel (1,1) is on the optical axis
    assert!(mesh.face_normals().iter().all(|n| n.z < 0.0), "faces must face the camera");
    // Stride 2 on a 5 x 5 image keeps rows/cols 0, 2, 4.
    let cam5 = Camera::new(2.0, 2.0, 2.5, 2.5, 5, 5).unwrap();
    let m5 = pseudo_gt_mesh(&[4.0; 25], &cam5, 2).unwrap();
    assert_eq!((m5.vertices.len(), m5.faces.len()), (9, 8));
    assert_eq!(m5.vertices[4], DVec3::new(0.0, 0.0, 4.0));
    assert_eq!(m5.vertices[8], DVec3::new(1.0, 1.0, 1.0) * DVec3::new(2.0 / 2.0 * 4.0, 2.0 / 2.0 * 4.0, 4.0));
}

#[test]
fn pseudo_gt_rejects_bad_depth() {
    let cam = Camera::new(2.0, 2.0, 1.0, 1.0, 2, 2).unwrap();
    assert!(matches!(pseudo_gt_mesh(&[1.0; 3], &cam, 1), Err(LossError::DepthSize { expected: 4, got: 3, .. })));
    assert!(matches!(pseudo_gt_mesh(&[1.0, f64::NAN, 1.0, 1.0], &cam, 1), Err(LossError::BadDepth { pixel: 1, .. })));
    assert!(matches!(pseudo_gt_mesh(&[1.0, 1.0, -1.0, 1.0], &cam, 1), Err(LossError::BadDepth { pixel: 2, .. })));
    assert!(matches!(pseudo_gt_mesh(&[1.0; 4], &cam, 0), Err(LossError::ZeroStride(0))));
    let opts = PseudoGtOptions::default();
    assert!(matches!(PointCloud::from_depth(&[0.0, 0.0, 0.0, 1.0], &cam, &opts), Err(LossError::EmptySurface { .. })));
}

#[test]
fn pseudo_gt_area_equals_the_plane_area_it_covers() {
    // A fronto-parallel plane at 10 m seen by a W x H camera: the lattice of pixel centres spans
    // (W - 1) x (H - 1) pixels, each pixel 10 / f metres wide.
    let cam = camera(30, 20);
    let mesh = pseudo_gt_mesh(&vec![10.0; 600], &cam, 1).unwrap();
    let expect = (29.0 * 10.0 / 40.0) * (19.0 * 10.0 / 40.0);
    assert!((mesh.area() - expect).abs() < 1e-9, "{} vs {expect}", mesh.area());
}

// ---------- l3 ----------

#[test]
fn l3_gradient_matches_finite_differences() {
    let mesh = random_jittered_mesh(5, 0.3, 31);
    let target = PointCloud::from_mesh(&random_jittered_mesh(7, 0.4, 32), 3000, 9).unwrap();
    let samples = SurfaceSamples::draw(&mesh, 2000, 4).unwrap();
    let out = l3_with_samples(&mesh, &samples, &target).unwrap();
    assert!(out.value > 0.05, "the fixture should be far from the target, l3 = {}", out.value);
    check_gradient(&mesh.vertices, &out.grad, 1e-7, |v| {
        l3_with_samples(&with_vertices(&mesh, v), &samples, &target).unwrap().value
    });
    let t = chamfer_distance_pytorch3d_mesh(&mesh, &samples, &target).unwrap();
    check_gradient(&mesh.vertices, &t.grad, 1e-7, |v| {
        chamfer_distance_pytorch3d_mesh(&with_vertices(&mesh, v), &samples, &target).unwrap().value
    });
}

#[test]
fn l3_equals_the_seeded_draw_and_its_directions() {
    let mesh = random_jittered_mesh(4, 0.2, 41);
    let target = PointCloud::from_mesh(&random_jittered_mesh(4, 0.2, 42), 1000, 2).unwrap();
    let opts = L3Options { samples: 1500, seed: 8 };
    let a = l3(&mesh, &target, &opts).unwrap();
    let samples = SurfaceSamples::draw(&mesh, 1500, 8).unwrap();
    assert_eq!(a, l3_with_samples(&mesh, &samples, &target).unwrap());
    assert!((a.value - 0.5 * (a.mesh_to_target + a.target_to_mesh)).abs() < 1e-15);
}

#[test]
fn l3_of_a_plane_shifted_by_one_metre_is_one_metre() {
    // (W - 1) and (H - 1) are multiples of the stride 4, so the coarse plane spans the target exactly.
    let cam = camera(49, 33);
    let depth = vec![10.0; 49 * 33];
    let target = PointCloud::from_depth(&depth, &cam, &PseudoGtOptions::default()).unwrap();
    let plane = pseudo_gt_mesh(&depth, &cam, 4).unwrap();
    let shifted = TriMesh { vertices: plane.vertices.iter().map(|v| *v + DVec3::Z).collect(), ..plane.clone() };
    let out = l3(&shifted, &target, &L3Options::default()).unwrap();
    assert!((out.value - 1.0).abs() < 2e-3, "l3 = {}", out.value);
    // Pulling the mesh back toward the target: the gradient points along +z for every vertex.
    let gz: f64 = out.grad.iter().map(|g| g.z).sum();
    assert!((gz - 1.0).abs() < 2e-3, "sum of dl3/dz = {gz}");
}

// ---------- l_V and l_E ----------

fn flat_grid(n: usize, depth: f64) -> (GridMesh, TriMesh, Camera) {
    let cam = camera(64, 48);
    let grid = GridMesh::new(n, cam.width, cam.height).unwrap();
    let mesh = grid.flat(&cam, depth).unwrap();
    (grid, mesh, cam)
}

#[test]
fn laplacian_of_a_planar_grid_vanishes_inside() {
    let (grid, mesh, _) = flat_grid(6, 12.0);
    let lap = grid.normalized_laplacian();
    let y = lap.mul_vec3(&mesh.vertices);
    let n = grid.n();
    let mut boundary_sum = 0.0;
    for r in 0..n {
        for c in 0..n {
            let i = r * n + c;
            if r == 0 || c == 0 || r == n - 1 || c == n - 1 {
                assert!(y[i].length() > 1e-6, "boundary vertex {i} should not vanish");
                boundary_sum += y[i].length();
            } else {
                assert!(y[i].length() < 1e-12, "interior vertex {i}: {:?}", y[i]);
            }
        }
    }
    let lv = laplacian_loss(&mesh.vertices, &lap).unwrap();
    assert!((lv.value - boundary_sum / (n * n) as f64).abs() < 1e-12);
    // The mesh-built Laplacian agrees with the grid's.
    assert_eq!(normalized_laplacian(&mesh).unwrap(), lap);
}

#[test]
fn laplacian_loss_of_a_3x3_grid_by_hand() {
    // Vertex spacing (du, dv); only the centre is interior. Residual of vertex (r, c) = minus the mean
    // offset to its neighbours (horizontal, vertical and the (r+1, c-1) diagonal):
    // (0,0): (0,1),(1,0)             -> (du, dv) / 2
    // (0,1): (0,0),(0,2),(1,1),(1,0) -> (-du, 2 dv) / 4
    // (0,2): (0,1),(1,2),(1,1)       -> (-2 du, 2 dv) / 3
    // (1,0): (0,0),(2,0),(1,1),(0,1) -> (2 du, -dv) / 4
    // The other four mirror these through the centre (same norms).
    let (grid, mesh, _) = flat_grid(3, 8.0);
    let du = (mesh.vertices[1] - mesh.vertices[0]).x;
    let dv = (mesh.vertices[3] - mesh.vertices[0]).y;
    let h = |x: f64, y: f64| (x * x + y * y).sqrt();
    let corner_a = h(du, dv) / 2.0;
    let edge_top = h(-du, 2.0 * dv) / 4.0;
    let corner_b = h(-2.0 * du, 2.0 * dv) / 3.0;
    let edge_left = h(2.0 * du, -dv) / 4.0;
    let expect = 2.0 * (corner_a + edge_top + corner_b + edge_left) / 9.0;
    let lv = laplacian_loss(&mesh.vertices, &grid.normalized_laplacian()).unwrap();
    assert!((lv.value - expect).abs() < 1e-12, "{} vs {expect}", lv.value);
}

#[test]
fn edge_loss_of_a_flat_grid_is_the_analytic_mean_edge_length() {
    let (grid, mesh, cam) = flat_grid(5, 20.0);
    let n = 5.0;
    let cell = grid.cell_size();
    let hx = 20.0 * cell.x / cam.fx;
    let hy = 20.0 * cell.y / cam.fy;
    let diag = (hx * hx + hy * hy).sqrt();
    let expect =
        (n * (n - 1.0) * (hx + hy) + (n - 1.0) * (n - 1.0) * diag) / (2.0 * n * (n - 1.0) + (n - 1.0) * (n - 1.0));
    let le = edge_loss(&mesh.vertices, grid.edges()).unwrap();
    assert!((le.value - expect).abs() < 1e-12, "{} vs {expect}", le.value);
    // The TriMesh edge list is the same set in another order.
    assert!((edge_loss(&mesh.vertices, &mesh.edges()).unwrap().value - expect).abs() < 1e-12);
    let sq = edge_loss_pytorch3d(&mesh.vertices, grid.edges()).unwrap();
    let expect_sq = (n * (n - 1.0) * (hx * hx + hy * hy) + (n - 1.0) * (n - 1.0) * diag * diag)
        / (2.0 * n * (n - 1.0) + (n - 1.0) * (n - 1.0));
    assert!((sq.value - expect_sq).abs() < 1e-12);
}

#[test]
fn regularizer_gradients_match_finite_differences() {
    let mesh = random_jittered_mesh(6, 0.5, 51);
    let lap = normalized_laplacian(&mesh).unwrap();
    let edges = mesh.edges();
    let lv = laplacian_loss(&mesh.vertices, &lap).unwrap();
    check_gradient(&mesh.vertices, &lv.grad, 1e-6, |v| laplacian_loss(v, &lap).unwrap().value);
    let le = edge_loss(&mesh.vertices, &edges).unwrap();
    check_gradient(&mesh.vertices, &le.grad, 1e-6, |v| edge_loss(v, &edges).unwrap().value);
    let sq = edge_loss_pytorch3d(&mesh.vertices, &edges).unwrap();
    check_gradient(&mesh.vertices, &sq.grad, 1e-6, |v| edge_loss_pytorch3d(v, &edges).unwrap().value);
}

#[test]
fn zero_norm_rows_and_zero_length_edges_give_zero_subgradients() {
    // All vertices at the origin: every Laplacian row and every edge has zero length.
    let mesh = TriMesh::new(vec![DVec3::ZERO; 4], vec![[0, 1, 2], [1, 3, 2]]).unwrap();
    let lap = normalized_laplacian(&mesh).unwrap();
    let lv = laplacian_loss(&mesh.vertices, &lap).unwrap();
    let le = edge_loss(&mesh.vertices, &mesh.edges()).unwrap();
    assert_eq!((lv.value, le.value), (0.0, 0.0));
    assert!(lv.grad.iter().chain(&le.grad).all(|g| *g == DVec3::ZERO));
}

#[test]
fn regularizers_reject_bad_input() {
    let mesh = random_jittered_mesh(3, 0.1, 1);
    let lap = normalized_laplacian(&mesh).unwrap();
    assert!(matches!(laplacian_loss(&mesh.vertices[..5], &lap), Err(LossError::LaplacianShape { .. })));
    assert!(matches!(laplacian_loss(&[], &lap), Err(LossError::EmptyMesh { .. })));
    assert!(matches!(edge_loss(&mesh.vertices, &[]), Err(LossError::EmptyMesh { .. })));
    assert!(matches!(edge_loss(&mesh.vertices, &[[0, 9]]), Err(LossError::EdgeIndexOutOfRange { index: 9, .. })));
    let mut v = mesh.vertices.clone();
    v[2].x = f64::INFINITY;
    assert!(matches!(edge_loss(&v, &mesh.edges()), Err(LossError::NonFinitePoint { index: 2, .. })));
    // An isolated vertex has an all-zero Laplacian row.
    let l = normalized_laplacian_from_edges(3, &[[0, 1]]).unwrap();
    assert_eq!(l.row(2).count(), 0);
    assert_eq!((l.get(0, 0), l.get(0, 1)), (1.0, -1.0));
}
