//! The regular grid: topology (Euler characteristic, edge-face incidence, degrees), orientation of the
//! lifted faces, the uniform Laplacian, and O(1) point location against a brute-force search.

use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_mesh::glam::{DVec2, DVec3};
use terramesh_mesh::{Camera, GridMesh, MeshError};

const SIZES: [usize; 6] = [2, 3, 7, 24, 32, 45];

fn camera(w: u32, h: u32) -> Camera {
    Camera::new(300.0, 320.0, w as f64 / 2.0, h as f64 / 2.0, w, h).unwrap()
}

#[test]
fn grid_rejects_n_below_two_and_empty_images() {
    assert!(matches!(GridMesh::new(0, 64, 64), Err(MeshError::GridTooSmall(0))));
    assert!(matches!(GridMesh::new(1, 64, 64), Err(MeshError::GridTooSmall(1))));
    assert!(matches!(GridMesh::new(4, 0, 64), Err(MeshError::EmptyImage { width: 0, height: 64 })));
}

#[test]
fn counts_and_euler_characteristic_of_a_disc() {
    for n in SIZES {
        let g = GridMesh::new(n, 64, 48).unwrap();
        let (v, e, f) = (g.num_vertices() as i64, g.edges().len() as i64, g.faces().len() as i64);
        assert_eq!(v, (n * n) as i64);
        assert_eq!(f, 2 * ((n - 1) * (n - 1)) as i64, "n = {n}");
        assert_eq!(e, (3 * (n - 1) * (n - 1) + 2 * (n - 1)) as i64, "n = {n}");
        assert_eq!(v - e + f, 1, "V - E + F for n = {n}");
        // The edge list matches the edges the faces imply.
        let mesh = g.flat(&camera(64, 48), 10.0).unwrap();
        let mut from_faces = mesh.edges();
        let mut listed: Vec<[u32; 2]> = g.edges().iter().map(|&[a, b]| [a.min(b), a.max(b)]).collect();
        listed.sort_unstable();
        from_faces.sort_unstable();
        assert_eq!(listed, from_faces, "n = {n}");
    }
}

#[test]
fn interior_edges_have_two_faces_boundary_edges_one() {
    for n in SIZES {
        let g = GridMesh::new(n, 40, 30).unwrap();
        let mut count: HashMap<[u32; 2], usize> = HashMap::new();
        for f in g.faces() {
            for (a, b) in [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])] {
                *count.entry([a.min(b), a.max(b)]).or_default() += 1;
            }
        }
        let on_boundary = |i: u32| {
            let (r, c) = (i as usize / n, i as usize % n);
            r == 0 || c == 0 || r == n - 1 || c == n - 1
        };
        let mut boundary = 0;
        for (&[a, b], &k) in &count {
            let (ra, ca, rb, cb) = (a as usize / n, a as usize % n, b as usize / n, b as usize % n);
            // A boundary edge runs along one side of the square: both ends on the same side.
            let same_side = (ra == rb && (ra == 0 || ra == n - 1)) || (ca == cb && (ca == 0 || ca == n - 1));
            if same_side {
                assert!(on_boundary(a) && on_boundary(b));
                assert_eq!(k, 1, "boundary edge {a}-{b}, n = {n}");
                boundary += 1;
            } else {
                assert_eq!(k, 2, "interior edge {a}-{b}, n = {n}");
            }
        }
        assert_eq!(boundary, 4 * (n - 1), "n = {n}");
        // Consistent orientation: every directed edge is used once at most.
        let mut directed = HashMap::new();
        for f in g.faces() {
            for (a, b) in [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])] {
                assert!(directed.insert((a, b), ()).is_none(), "directed edge {a}->{b} used twice");
            }
        }
    }
}

#[test]
fn degrees_and_neighbours() {
    for n in SIZES.into_iter().filter(|&n| n >= 3) {
        let g = GridMesh::new(n, 50, 50).unwrap();
        let deg = g.degrees();
        let idx = |r: usize, c: usize| r * n + c;
        // The diagonal runs from top-right to bottom-left, so those two corners get the extra edge.
        assert_eq!(deg[idx(0, 0)], 2);
        assert_eq!(deg[idx(n - 1, n - 1)], 2);
        assert_eq!(deg[idx(0, n - 1)], 3);
        assert_eq!(deg[idx(n - 1, 0)], 3);
        for r in 1..n - 1 {
            for c in 1..n - 1 {
                assert_eq!(deg[idx(r, c)], 6, "interior vertex ({r}, {c}), n = {n}");
            }
            assert_eq!(deg[idx(r, 0)], 4);
            assert_eq!(deg[idx(0, r)], 4);
        }
        assert_eq!(deg.iter().sum::<usize>(), 2 * g.edges().len());
        let i = idx(1, 1);
        let expect = {
            let mut v = vec![idx(0, 1), idx(0, 2), idx(1, 0), idx(1, 2), idx(2, 0), idx(2, 1)];
            v.sort_unstable();
            v.into_iter().map(|x| x as u32).collect::<Vec<_>>()
        };
        assert_eq!(g.neighbors(i), expect.as_slice());
    }
    let g2 = GridMesh::new(2, 8, 8).unwrap();
    assert_eq!(g2.degrees(), vec![2, 3, 3, 2]);
}

#[test]
fn every_face_faces_the_camera_flat_and_lifted() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for n in SIZES {
        let (w, h) = (64, 48);
        let cam = camera(w, h);
        let g = GridMesh::new(n, w, h).unwrap();
        let depths: Vec<f64> = (0..g.num_vertices()).map(|_| rng.random_range(5.0..120.0)).collect();
        for mesh in [g.flat(&cam, 30.0).unwrap(), g.lift(&cam, &depths).unwrap()] {
            for (f, nrm) in mesh.face_normals().iter().enumerate() {
                let [a, b, c] = mesh.face_vertices(f);
                let centroid = (a + b + c) / 3.0;
                // Toward the camera centre (the origin): n . (0 - centroid) > 0.
                assert!(nrm.dot(-centroid) > 0.0, "face {f} of n = {n} faces away");
                assert!((nrm.length() - 1.0).abs() < 1e-12);
            }
        }
        let flat = g.flat(&cam, 30.0).unwrap();
        for nrm in flat.face_normals() {
            assert!((nrm - DVec3::new(0.0, 0.0, -1.0)).length() < 1e-12);
        }
        for (i, v) in g.lift(&cam, &depths).unwrap().vertices.iter().enumerate() {
            assert!((cam.project(*v).unwrap() - g.vertex_uv(i)).length() < 1e-9, "lifted vertex stays on its ray");
            assert!((v.z - depths[i]).abs() < 1e-12);
        }
    }
}

#[test]
fn lift_checks_depth_count_and_finiteness() {
    let cam = camera(32, 32);
    let g = GridMesh::new(4, 32, 32).unwrap();
    assert!(matches!(g.lift(&cam, &[1.0; 15]), Err(MeshError::DepthCount { expected: 16, got: 15 })));
    let mut d = vec![10.0; 16];
    d[5] = f64::NAN;
    assert!(matches!(g.lift(&cam, &d), Err(MeshError::NonFiniteVertex { index: 5, .. })));
}

#[test]
fn vertex_positions_span_the_margin_box() {
    let (w, h) = (100, 60);
    let n = 12;
    let g = GridMesh::new(n, w, h).unwrap();
    assert_eq!(g.vertex_uv(0), DVec2::new(-2.0, -2.0));
    let last = g.vertex_uv(n * n - 1);
    assert!((last - DVec2::new(w as f64 + 1.0, h as f64 + 1.0)).length() < 1e-12);
    let cell = g.cell_size();
    assert!((cell.x - 103.0 / 11.0).abs() < 1e-12 && (cell.y - 63.0 / 11.0).abs() < 1e-12);
    let uv = g.vertex_uv(2 * n + 3);
    assert!((uv - DVec2::new(-2.0 + 3.0 * cell.x, -2.0 + 2.0 * cell.y)).length() < 1e-12);
    let t = g.texture_uvs()[2 * n + 3];
    assert!((t[0] as f64 - uv.x / w as f64).abs() < 1e-6 && (t[1] as f64 - uv.y / h as f64).abs() < 1e-6);
}

#[test]
fn laplacian_rows_sum_to_zero_and_annihilate_affine_functions_inside() {
    for n in SIZES {
        let g = GridMesh::new(n, 64, 48).unwrap();
        let l = g.laplacian();
        let nl = g.normalized_laplacian();
        let deg = g.degrees();
        assert_eq!((l.nrows, l.ncols), (n * n, n * n));
        for (i, &deg_i) in deg.iter().enumerate() {
            let row: Vec<(usize, f64)> = l.row(i).collect();
            assert_eq!(row.iter().map(|e| e.1).sum::<f64>(), 0.0, "row {i} of L");
            assert_eq!(l.get(i, i), deg_i as f64);
            assert_eq!(nl.get(i, i), 1.0, "diagonal of G^-1 L");
            assert!(nl.row(i).map(|e| e.1).sum::<f64>().abs() < 1e-12);
            for (j, v) in row {
                if j != i {
                    assert_eq!(v, -1.0);
                    assert!(g.neighbors(i).contains(&(j as u32)));
                    assert!((nl.get(i, j) + 1.0 / deg_i as f64).abs() < 1e-15);
                }
            }
        }
        assert_eq!(l, l.transpose(), "L is symmetric");
        // f = a + b u + c v on the vertex positions.
        let f: Vec<f64> = g.vertex_uvs().iter().map(|p| 3.5 - 0.25 * p.x + 1.75 * p.y).collect();
        let lf = l.mul_vec(&f);
        let nlf = nl.mul_vec(&f);
        for r in 1..n.saturating_sub(1) {
            for c in 1..n - 1 {
                let i = r * n + c;
                assert!(lf[i].abs() < 1e-9, "(L f)[{i}] = {} at an interior vertex, n = {n}", lf[i]);
                assert!(nlf[i].abs() < 1e-9);
            }
        }
        // ... but not at the corner (0, 0), whose two neighbours both lie on the positive side.
        assert!(lf[0].abs() > 1e-3);
        // The 3-vector product agrees with three scalar products.
        let pts: Vec<DVec3> = g.vertex_uvs().iter().map(|p| DVec3::new(p.x, p.y, p.x * p.y)).collect();
        let lp = l.mul_vec3(&pts);
        let lz = l.mul_vec(&pts.iter().map(|p| p.z).collect::<Vec<_>>());
        for i in 0..n * n {
            assert!((lp[i].z - lz[i]).abs() < 1e-9);
        }
    }
}

/// Barycentric coordinates of `p` in the 2-D triangle (a, b, c).
fn barycentric(p: DVec2, a: DVec2, b: DVec2, c: DVec2) -> [f64; 3] {
    let d = (b - a).perp_dot(c - a);
    let wb = (p - a).perp_dot(c - a) / d;
    let wc = (b - a).perp_dot(p - a) / d;
    [1.0 - wb - wc, wb, wc]
}

fn check_locate(g: &GridMesh, uv: DVec2) {
    let tol = 1e-9;
    let uvs = g.vertex_uvs();
    let candidates: Vec<(usize, [f64; 3])> = g
        .faces()
        .iter()
        .enumerate()
        .map(|(k, f)| (k, barycentric(uv, uvs[f[0] as usize], uvs[f[1] as usize], uvs[f[2] as usize])))
        .filter(|(_, b)| b.iter().all(|&x| x >= -tol))
        .collect();
    match g.locate(uv) {
        None => assert!(candidates.is_empty(), "locate found nothing at {uv:?}, brute force found {candidates:?}"),
        Some(loc) => {
            let hit = candidates.iter().find(|(k, _)| *k == loc.face);
            let (_, b) =
                hit.unwrap_or_else(|| panic!("locate chose face {} at {uv:?}; brute force {candidates:?}", loc.face));
            assert_eq!(loc.vertices, g.faces()[loc.face]);
            for k in 0..3 {
                assert!((loc.barycentric[k] - b[k]).abs() < tol, "{uv:?}: {:?} vs {b:?}", loc.barycentric);
                assert!(loc.barycentric[k] >= -1e-12);
            }
            assert!((loc.barycentric.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            let back: DVec2 = (0..3).map(|k| uvs[loc.vertices[k] as usize] * loc.barycentric[k]).sum();
            assert!((back - uv).length() < 1e-9);
        }
    }
}

#[test]
fn locate_agrees_with_brute_force_search() {
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    for (n, w, h) in [(2, 16, 16), (5, 40, 30), (9, 37, 53), (24, 64, 64)] {
        let g = GridMesh::new(n, w, h).unwrap();
        let (du, dv) = (g.cell_size().x, g.cell_size().y);
        let (umax, vmax) = (w as f64 + 1.0, h as f64 + 1.0);
        for _ in 0..300 {
            check_locate(&g, DVec2::new(rng.random_range(-2.0..umax), rng.random_range(-2.0..vmax)));
        }
        // Points on vertical and horizontal cell edges, and on vertices.
        for _ in 0..100 {
            let c = rng.random_range(0..n) as f64;
            let r = rng.random_range(0..n) as f64;
            check_locate(&g, DVec2::new(-2.0 + c * du, rng.random_range(-2.0..vmax)));
            check_locate(&g, DVec2::new(rng.random_range(-2.0..umax), -2.0 + r * dv));
            check_locate(&g, DVec2::new(-2.0 + c * du, -2.0 + r * dv));
        }
        // The far boundary and the corners are inside; just beyond them is outside.
        for uv in [DVec2::new(umax, vmax), DVec2::new(-2.0, vmax), DVec2::new(umax, -2.0), DVec2::new(-2.0, -2.0)] {
            assert!(g.locate(uv).is_some(), "{uv:?}");
            check_locate(&g, uv);
        }
        for uv in [
            DVec2::new(-2.001, 0.0),
            DVec2::new(0.0, vmax + 1e-6),
            DVec2::new(f64::NAN, 1.0),
            DVec2::new(f64::INFINITY, 1.0),
        ] {
            assert!(g.locate(uv).is_none(), "{uv:?}");
        }
    }
}

#[test]
fn points_on_the_cell_diagonal_belong_to_the_upper_left_face() {
    // W = H = 8 and n = 12 make every cell exactly 1 x 1 pixel, so diagonal points are exact.
    let g = GridMesh::new(12, 8, 8).unwrap();
    assert_eq!(g.cell_size(), DVec2::new(1.0, 1.0));
    for (r, c, s) in [(0usize, 0usize, 0.25), (3, 7, 0.5), (10, 10, 0.875)] {
        let uv = DVec2::new(-2.0 + c as f64 + s, -2.0 + r as f64 + 1.0 - s);
        let loc = g.locate(uv).unwrap();
        assert_eq!(loc.face, 2 * (r * 11 + c), "diagonal point of cell ({r}, {c})");
        assert_eq!(loc.barycentric[0], 0.0);
        check_locate(&g, uv);
        let below = g.locate(uv + DVec2::new(1e-3, 1e-3)).unwrap();
        assert_eq!(below.face, 2 * (r * 11 + c) + 1);
    }
}
