//! Forward rendering: depth against analytic geometry, the fill rule, occlusion, the near plane,
//! barycentrics, shading and parallel/serial agreement.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_mesh::glam::{DVec2, DVec3};
use terramesh_mesh::{Camera, GridMesh, TriMesh};
use terramesh_render::{
    NO_FACE, RasterOptions, RenderError, Texture, coverage_counts, rasterize, rasterize_with, render_depth, render_depth_with,
    render_rgbd,
};

fn camera(fx: f64, width: u32, height: u32) -> Camera {
    Camera::new(fx, fx, width as f64 / 2.0, height as f64 / 2.0, width, height).unwrap()
}

fn ray_at(cam: &Camera, pixel: usize) -> DVec3 {
    let w = cam.width as usize;
    cam.ray(Camera::pixel_center(pixel / w, pixel % w))
}

fn random_depths(n: usize, lo: f64, hi: f64, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

fn reversed(mesh: &TriMesh) -> TriMesh {
    TriMesh { faces: mesh.faces.iter().map(|&[a, b, c]| [a, c, b]).collect(), ..mesh.clone() }
}

#[test]
fn tilted_plane_depth_is_the_ray_plane_intersection() {
    let cam = camera(50.0, 64, 48);
    // Plane n . P = c through (0, 0, 10), tilted about both image axes.
    let n = DVec3::new(0.3, -0.4, 1.0).normalize();
    let c = n.dot(DVec3::new(0.0, 0.0, 10.0));
    let plane_depth = |ray: DVec3| c / n.dot(ray);

    // (a) a grid whose vertices lie on the plane along their fixed rays;
    let grid = GridMesh::new(9, cam.width, cam.height).unwrap();
    let depths: Vec<f64> = (0..grid.num_vertices()).map(|i| plane_depth(cam.ray(grid.vertex_uv(i)))).collect();
    let on_rays = grid.lift(&cam, &depths).unwrap();
    // (b) one quad with corners off any pixel ray.
    let corner = |x: f64, y: f64| DVec3::new(x, y, (c - n.x * x - n.y * y) / n.z);
    let quad = TriMesh::new(
        vec![corner(-9.3, -7.1), corner(8.7, -6.2), corner(9.9, 8.3), corner(-7.7, 6.9)],
        vec![[0, 1, 2], [0, 2, 3]],
    )
    .unwrap();

    for (mesh, min_covered) in [(&on_rays, 64 * 48), (&quad, 2000)] {
        let frags = rasterize(mesh, &cam).unwrap();
        assert_eq!(frags.depth(), render_depth(mesh, &cam).unwrap().as_slice());
        let mut covered = 0;
        for (p, &d) in frags.depth().iter().enumerate() {
            let Some(f) = frags.face(p) else {
                assert_eq!(d, 0.0);
                continue;
            };
            covered += 1;
            let expect = plane_depth(ray_at(&cam, p));
            assert!(((d - expect) / expect).abs() < 1e-6, "pixel {p}: depth {d} vs analytic {expect}");
            // The perspective-correct barycentrics rebuild the same 3-D point.
            let b = frags.barycentric(mesh, &cam, p).unwrap();
            let pts = mesh.face_vertices(f as usize);
            let point = pts[0] * b[0] + pts[1] * b[1] + pts[2] * b[2];
            assert!((point - ray_at(&cam, p) * expect).length() < 1e-9 * expect, "pixel {p}");
        }
        assert!(covered >= min_covered, "only {covered} pixels covered");
    }
}

#[test]
fn regular_grids_cover_every_pixel_exactly_once() {
    // (fx, width, height, n, depths): the 61 x 61 / n = 129 / fx = 64 / depth 1 grid projects exactly
    // onto half-pixel positions, so pixel centres fall exactly on vertices, on axis-aligned edges and
    // on diagonals: every tie of the fill rule is exercised.
    let cases: Vec<(f64, u32, u32, usize, Option<f64>)> = vec![
        (512.0, 512, 512, 32, Some(5.0)),
        (512.0, 512, 512, 32, None),
        (64.0, 61, 61, 129, Some(1.0)),
        (64.0, 61, 61, 129, Some(4.0)),
        (64.0, 61, 61, 129, None),
        (71.3, 61, 61, 129, Some(1.0)),
        (40.0, 64, 48, 5, None),
        (30.0, 37, 23, 3, Some(2.0)),
    ];
    for (k, (fx, w, h, n, depth)) in cases.into_iter().enumerate() {
        let cam = camera(fx, w, h);
        let grid = GridMesh::new(n, w, h).unwrap();
        let mesh = match depth {
            Some(d) => grid.flat(&cam, d).unwrap(),
            None => grid.lift(&cam, &random_depths(grid.num_vertices(), 2.0, 20.0, k as u64)).unwrap(),
        };
        for m in [&mesh, &reversed(&mesh)] {
            let counts = coverage_counts(m, &cam, &RasterOptions::default()).unwrap();
            let bad: Vec<(usize, u32)> = counts.iter().copied().enumerate().filter(|&(_, c)| c != 1).collect();
            assert!(
                bad.is_empty(),
                "case {k}: {} pixels not hit exactly once, e.g. {:?}",
                bad.len(),
                &bad[..bad.len().min(5)]
            );
            let frags = rasterize(m, &cam).unwrap();
            assert_eq!(frags.covered_pixels(), (w * h) as usize, "case {k}");
        }
    }
}

#[test]
fn fill_rule_owns_left_and_top_edges() {
    // A square with corners on pixel centres (0.5, 0.5) and (3.5, 3.5), as two triangles split along
    // either diagonal: its left column and top row of centres are in, its right column and bottom row
    // out, so exactly the 3 x 3 pixels (0..3, 0..3) are covered.
    let cam = Camera::new(8.0, 8.0, 0.0, 0.0, 6, 6).unwrap();
    let at = |u: f64, v: f64| DVec3::new(u / 8.0, v / 8.0, 1.0);
    let corners = vec![at(0.5, 0.5), at(3.5, 0.5), at(3.5, 3.5), at(0.5, 3.5)];
    for faces in [vec![[0, 3, 1], [1, 3, 2]], vec![[0, 2, 1], [0, 3, 2]]] {
        let mesh = TriMesh::new(corners.clone(), faces).unwrap();
        let counts = coverage_counts(&mesh, &cam, &RasterOptions::default()).unwrap();
        for (p, &n) in counts.iter().enumerate() {
            let (r, c) = (p / 6, p % 6);
            assert_eq!(n, u32::from(r < 3 && c < 3), "pixel ({r}, {c})");
        }
    }
    // A slanted edge with the face on its left is a right edge: the centres on the diagonal of the
    // triangle (0.5, 0.5), (4.5, 4.5), (0.5, 4.5) are not its, nor those on its bottom edge.
    let mesh = TriMesh::new(vec![at(0.5, 0.5), at(4.5, 4.5), at(0.5, 4.5)], vec![[0, 1, 2]]).unwrap();
    let counts = coverage_counts(&mesh, &cam, &RasterOptions::default()).unwrap();
    for (p, &n) in counts.iter().enumerate() {
        let (r, c) = (p / 6, p % 6);
        assert_eq!(n, u32::from(c < r && r < 4), "pixel ({r}, {c})");
    }
}

#[test]
fn jittered_triangulations_cover_every_pixel_exactly_once() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for trial in 0..4 {
        let cam = camera(55.0, 64, 64);
        let n = 17;
        let grid = GridMesh::new(n, 64, 64).unwrap();
        let cell = grid.cell_size();
        // Move interior vertices in the image by up to 0.3 cells (no face flips), then lift.
        let vertices: Vec<DVec3> = (0..grid.num_vertices())
            .map(|i| {
                let (r, c) = (i / n, i % n);
                let mut uv = grid.vertex_uv(i);
                if r > 0 && c > 0 && r + 1 < n && c + 1 < n {
                    uv += DVec2::new(rng.random_range(-0.3..0.3) * cell.x, rng.random_range(-0.3..0.3) * cell.y);
                }
                cam.unproject(uv, rng.random_range(3.0..9.0))
            })
            .collect();
        let mesh = TriMesh::new(vertices, grid.faces().to_vec()).unwrap();
        let counts = coverage_counts(&mesh, &cam, &RasterOptions::default()).unwrap();
        assert!(counts.iter().all(|&c| c == 1), "trial {trial}: {:?}", counts.iter().filter(|&&c| c != 1).count());
    }
}

#[test]
fn nearer_triangle_occludes_in_either_face_order() {
    let cam = camera(40.0, 40, 30);
    let tri = |z: f64, dx: f64| {
        [DVec3::new(-1.0 + dx, -1.0, 1.0), DVec3::new(1.5 + dx, -0.8, 1.0), DVec3::new(0.2 + dx, 1.2, 1.0)]
            .map(|p| p * z)
    };
    let (near, far) = (tri(5.0, -0.1), tri(10.0, 0.1));
    for near_first in [true, false] {
        let (first, second) = if near_first { (near, far) } else { (far, near) };
        let mesh = TriMesh::new([first, second].concat(), vec![[0, 1, 2], [3, 4, 5]]).unwrap();
        let near_id = if near_first { 0 } else { 1 };
        let frags = rasterize(&mesh, &cam).unwrap();
        let counts = coverage_counts(&mesh, &cam, &RasterOptions::default()).unwrap();
        let mut overlap = 0;
        for (p, &count) in counts.iter().enumerate() {
            if count == 2 {
                overlap += 1;
                assert_eq!(frags.face(p), Some(near_id), "pixel {p}");
                assert!((frags.depth()[p] - 5.0).abs() < 1e-12);
            }
            if frags.face(p) == Some(1 - near_id) {
                assert!((frags.depth()[p] - 10.0).abs() < 1e-12);
            }
        }
        assert!(overlap > 200, "overlap {overlap}");
    }
}

#[test]
fn faces_at_or_behind_the_near_plane_are_dropped_without_nan() {
    let cam = camera(30.0, 32, 32);
    let front = [DVec3::new(-1.0, -1.0, 4.0), DVec3::new(1.0, -1.0, 4.0), DVec3::new(0.0, 1.0, 4.0)];
    let mut vertices = front.to_vec();
    // A face through the camera plane, one with a vertex on it, one just inside the 1 mm near plane.
    for z in [-1.0, 0.0, 0.5e-3] {
        vertices.extend([DVec3::new(-0.5, -0.5, 2.0), DVec3::new(0.5, -0.5, 2.0), DVec3::new(0.01, 0.02, z)]);
    }
    let faces = vec![[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10, 11]];
    let mesh = TriMesh::new(vertices, faces).unwrap();
    let frags = rasterize(&mesh, &cam).unwrap();
    assert!(frags.depth().iter().all(|d| d.is_finite()));
    assert!(frags.covered_pixels() > 50);
    for p in 0..frags.len() {
        assert!(matches!(frags.face(p), None | Some(0)), "pixel {p} sees face {:?}", frags.face(p));
        if frags.face(p).is_some() {
            assert!((frags.depth()[p] - 4.0).abs() < 1e-12);
        }
    }
    // A near plane beyond the front face drops everything; all-behind meshes render empty.
    let far_near = RasterOptions { near_m: 5.0, parallel: false };
    assert_eq!(rasterize_with(&mesh, &cam, &far_near).unwrap().covered_pixels(), 0);
    let behind = mesh.transformed(&terramesh_mesh::Pose::new(Default::default(), DVec3::new(0.0, 0.0, -10.0)).unwrap());
    let frags = rasterize(&behind, &cam).unwrap();
    assert_eq!(frags.covered_pixels(), 0);
    assert!(frags.depth().iter().all(|&d| d == 0.0));
    // Gradients through such a render are finite (zero).
    let g = frags.backward_depth(&behind, &cam, &vec![1.0; frags.len()]).unwrap();
    assert!(g.iter().all(|v| *v == DVec3::ZERO));
    for near_m in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let err = rasterize_with(&mesh, &cam, &RasterOptions { near_m, parallel: false }).unwrap_err();
        assert!(matches!(err, RenderError::NearPlane(_)), "{err}");
    }
}

#[test]
fn flat_grid_barycentrics_match_grid_location() {
    let cam = camera(512.0, 512, 512);
    let grid = GridMesh::new(32, 512, 512).unwrap();
    let mesh = grid.flat(&cam, 7.0).unwrap();
    let frags = rasterize(&mesh, &cam).unwrap();
    for p in (0..frags.len()).step_by(7) {
        let uv = Camera::pixel_center(p / 512, p % 512);
        let loc = grid.locate(uv).unwrap();
        let b = frags.barycentric(&mesh, &cam, p).unwrap();
        if frags.face(p) == Some(loc.face as u32) {
            for k in 0..3 {
                assert!((b[k] - loc.barycentric[k]).abs() < 1e-9, "pixel {p}: {b:?} vs {:?}", loc.barycentric);
            }
        } else {
            // Only a pixel centre on the shared diagonal may be assigned differently.
            assert!(loc.barycentric.iter().any(|x| x.abs() < 1e-9), "pixel {p}");
        }
    }
    assert_eq!(frags.barycentric(&mesh, &cam, frags.len()), None);
}

/// A lifted grid (not planar) whose colours and UVs are affine functions of the vertex position, so
/// that perspective-correct interpolation must give the same affine function of the visible point.
fn affine_attributed_mesh(cam: &Camera) -> (TriMesh, impl Fn(DVec3) -> [f64; 3], impl Fn(DVec3) -> [f64; 2]) {
    let grid = GridMesh::new(9, cam.width, cam.height).unwrap();
    let mut mesh = grid.lift(cam, &random_depths(grid.num_vertices(), 4.0, 9.0, 3)).unwrap();
    let color = |p: DVec3| [0.5 + 0.08 * p.x, 0.4 + 0.06 * p.y, 0.05 * p.z];
    let uv = |p: DVec3| [0.5 + 0.07 * p.x + 0.002 * p.z, 0.5 + 0.08 * p.y];
    // Attributes are stored as f32: take the exactly representable values as the truth.
    mesh.colors = Some(mesh.vertices.iter().map(|&p| color(p).map(|x| x as f32)).collect());
    mesh.uvs = Some(mesh.vertices.iter().map(|&p| uv(p).map(|x| x as f32)).collect());
    (mesh, color, uv)
}

#[test]
fn vertex_colours_and_textures_interpolate_perspective_correctly() {
    let cam = camera(45.0, 48, 40);
    let (mesh, _, _) = affine_attributed_mesh(&cam);
    let frags = rasterize(&mesh, &cam).unwrap();
    assert_eq!(frags.covered_pixels(), 48 * 40);
    let colors = frags.shade_vertex_colors_f64(&mesh, &cam).unwrap();
    let colors_f32 = frags.shade_vertex_colors(&mesh, &cam).unwrap();
    // Texture: rgb(row i, col j) = (j, i, 1), so bilinear sampling returns (u W - 0.5, v H - 0.5, 1).
    let (tw, th) = (20u32, 16u32);
    let ramp = (0..th).flat_map(|i| (0..tw).map(move |j| [j as f32, i as f32, 1.0])).collect();
    let tex = Texture::new(tw, th, ramp).unwrap();
    let shaded = frags.shade_texture_f64(&mesh, &cam, &tex).unwrap();

    for p in 0..frags.len() {
        let f = frags.face(p).unwrap() as usize;
        let b = frags.barycentric(&mesh, &cam, p).unwrap();
        let vi = mesh.faces[f].map(|v| v as usize);
        let point = ray_at(&cam, p) * frags.depth()[p];
        // The affine attribute of the visible point, from the stored f32 vertex values: barycentric
        // coordinates of `point` within the face reproduce it exactly.
        let stored_c = mesh.colors.as_ref().unwrap();
        let expect_c: [f64; 3] =
            std::array::from_fn(|ch| (0..3).map(|k| b[k] * stored_c[vi[k]][ch] as f64).sum::<f64>());
        let pts = mesh.face_vertices(f);
        assert!((pts[0] * b[0] + pts[1] * b[1] + pts[2] * b[2] - point).length() < 1e-9);
        for ch in 0..3 {
            assert!((colors[p][ch] - expect_c[ch]).abs() < 1e-12, "pixel {p}");
            assert_eq!(colors_f32[p][ch], colors[p][ch] as f32);
        }
        let stored_uv = mesh.uvs.as_ref().unwrap();
        let uv: [f64; 2] = std::array::from_fn(|ch| (0..3).map(|k| b[k] * stored_uv[vi[k]][ch] as f64).sum::<f64>());
        let expect_t = [uv[0] * tw as f64 - 0.5, uv[1] * th as f64 - 0.5, 1.0];
        for ch in 0..3 {
            assert!((shaded[p][ch] - expect_t[ch]).abs() < 1e-9, "pixel {p}: {:?} vs {expect_t:?}", shaded[p]);
        }
    }
}

#[test]
fn colour_of_the_visible_point_is_the_affine_colour_of_that_point() {
    // Independent of the barycentric API: the colour field c(P) affine in P must be reproduced at the
    // rendered 3-D point, to f32 rounding of the stored colours.
    let cam = camera(45.0, 48, 40);
    let (mesh, color, uv) = affine_attributed_mesh(&cam);
    let frags = rasterize(&mesh, &cam).unwrap();
    let colors = frags.shade_vertex_colors_f64(&mesh, &cam).unwrap();
    let (tw, th) = (20u32, 16u32);
    let ramp = (0..th).flat_map(|i| (0..tw).map(move |j| [j as f32, i as f32, 1.0])).collect();
    let tex = Texture::new(tw, th, ramp).unwrap();
    let shaded = frags.shade_texture_f64(&mesh, &cam, &tex).unwrap();
    let mut max_screen_space_error = 0.0f64;
    for p in 0..frags.len() {
        let point = ray_at(&cam, p) * frags.depth()[p];
        let c = color(point);
        let t = uv(point);
        for ch in 0..3 {
            assert!((colors[p][ch] - c[ch]).abs() < 1e-6, "pixel {p}");
        }
        assert!((shaded[p][0] - (t[0] * tw as f64 - 0.5)).abs() < 1e-4, "pixel {p}");
        assert!((shaded[p][1] - (t[1] * th as f64 - 0.5)).abs() < 1e-4, "pixel {p}");
        // Interpolating with screen-space weights instead would be visibly wrong on this mesh.
        let f = frags.face(p).unwrap() as usize;
        let pts = mesh.face_vertices(f);
        let q = pts.map(|v| cam.project(v).unwrap());
        let uvp = Camera::pixel_center(p / 48, p % 48);
        let area = (q[1] - q[0]).perp_dot(q[2] - q[0]);
        let bs = [
            (q[2] - q[1]).perp_dot(uvp - q[1]),
            (q[0] - q[2]).perp_dot(uvp - q[2]),
            (q[1] - q[0]).perp_dot(uvp - q[0]),
        ]
        .map(|e| e / area);
        let screen_c = color(pts[0] * bs[0] + pts[1] * bs[1] + pts[2] * bs[2]);
        max_screen_space_error = max_screen_space_error.max((screen_c[2] - c[2]).abs());
    }
    assert!(max_screen_space_error > 1e-3, "{max_screen_space_error}");
}

#[test]
fn shading_reports_missing_attributes_and_paints_background_black() {
    let cam = camera(20.0, 24, 24);
    let mesh = TriMesh::new(
        vec![DVec3::new(-0.2, -0.2, 3.0), DVec3::new(0.3, -0.2, 3.0), DVec3::new(0.0, 0.3, 3.0)],
        vec![[0, 1, 2]],
    )
    .unwrap();
    let frags = rasterize(&mesh, &cam).unwrap();
    assert!(matches!(frags.shade_vertex_colors(&mesh, &cam), Err(RenderError::MissingAttribute("colors"))));
    let tex = Texture::new(1, 1, vec![[1.0, 0.5, 0.25]]).unwrap();
    assert!(matches!(frags.shade_texture(&mesh, &cam, &tex), Err(RenderError::MissingAttribute("uvs"))));
    let lit = TriMesh { colors: Some(vec![[1.0, 1.0, 1.0]; 3]), uvs: Some(vec![[0.5, 0.5]; 3]), ..mesh };
    let rgb = frags.shade_vertex_colors(&lit, &cam).unwrap();
    let textured = frags.shade_texture(&lit, &cam, &tex).unwrap();
    for p in 0..frags.len() {
        let hit = frags.face(p).is_some();
        assert_eq!(rgb[p], if hit { [1.0; 3] } else { [0.0; 3] });
        assert_eq!(textured[p], if hit { [1.0, 0.5, 0.25] } else { [0.0; 3] });
    }
    let rgbd = render_rgbd(&lit, &cam, &RasterOptions::default(), Some(&tex)).unwrap();
    assert_eq!(rgbd.rgb, textured);
    assert_eq!(rgbd.depth_m, frags.depth());
    // Fragments refuse a different mesh or camera.
    let other = camera(20.0, 24, 23);
    assert!(matches!(frags.shade_vertex_colors(&lit, &other), Err(RenderError::CameraMismatch { .. })));
    let mut bigger = lit.clone();
    bigger.merge(&lit);
    assert!(matches!(frags.backward_colors(&bigger, &cam, &[]), Err(RenderError::MeshMismatch { .. })));
    assert!(matches!(
        frags.backward_depth(&lit, &cam, &[0.0; 3]),
        Err(RenderError::PixelCount { expected: 576, got: 3, .. })
    ));
    // A mesh of the same counts but a broken index, or one moved behind the camera, is an error.
    let broken = TriMesh { faces: vec![[0, 1, 7]], ..lit.clone() };
    assert!(matches!(frags.shade_vertex_colors(&broken, &cam), Err(RenderError::Mesh(_))));
    assert!(frags.barycentric(&broken, &cam, 12 * 24 + 12).is_none());
    let moved = TriMesh { vertices: lit.vertices.iter().map(|v| *v * -1.0).collect(), ..lit.clone() };
    let ones = vec![1.0; frags.len()];
    assert!(matches!(frags.backward_depth(&moved, &cam, &ones), Err(RenderError::FaceNotVisible { face: 0, .. })));
    // Broken meshes and attribute arrays are refused up front.
    assert!(matches!(rasterize(&broken, &cam), Err(RenderError::Mesh(_))));
    let short_colors = TriMesh { colors: Some(vec![[1.0; 3]; 2]), ..lit.clone() };
    assert!(matches!(frags.shade_vertex_colors(&short_colors, &cam), Err(RenderError::Mesh(_))));
    let mut nan = lit.clone();
    nan.vertices[1].x = f64::NAN;
    assert!(matches!(rasterize(&nan, &cam), Err(RenderError::Mesh(_))));
}

#[test]
fn parallel_rasterization_is_bit_identical_to_serial() {
    // Two overlapping lifted grids (a terrain and a nearer sheet over part of it), many small faces:
    // over 2^15 faces, so that the parallel path runs.
    let cam = camera(160.0, 200, 150);
    let grid = GridMesh::new(130, 200, 150).unwrap();
    let mut mesh = grid.lift(&cam, &random_depths(grid.num_vertices(), 20.0, 40.0, 11)).unwrap();
    let sheet = GridMesh::new(30, 120, 90).unwrap();
    let sheet_cam = camera(160.0, 120, 90);
    let mut sheet_mesh = sheet.lift(&sheet_cam, &random_depths(sheet.num_vertices(), 15.0, 45.0, 12)).unwrap();
    for v in &mut sheet_mesh.vertices {
        *v += DVec3::new(0.1 * v.z, 0.05 * v.z, 0.0);
    }
    mesh.merge(&sheet_mesh);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    mesh.colors = Some((0..mesh.vertices.len()).map(|_| [rng.random(), rng.random(), rng.random()]).collect());
    let serial = rasterize_with(&mesh, &cam, &RasterOptions { parallel: false, ..Default::default() }).unwrap();
    let parallel = rasterize_with(&mesh, &cam, &RasterOptions { parallel: true, ..Default::default() }).unwrap();
    assert_eq!(serial.face_ids(), parallel.face_ids());
    assert_eq!(serial.depth(), parallel.depth());
    assert!(serial.face_ids().iter().any(|&f| f != NO_FACE && f as usize >= grid.faces().len()));
    assert!(serial.face_ids().iter().any(|&f| f != NO_FACE && (f as usize) < grid.faces().len()));
    assert_eq!(serial.shade_vertex_colors(&mesh, &cam).unwrap(), parallel.shade_vertex_colors(&mesh, &cam).unwrap());
    // The depth-only path gives the same depths, serial and parallel.
    for parallel_depth in [false, true] {
        let opts = RasterOptions { parallel: parallel_depth, ..Default::default() };
        assert_eq!(render_depth_with(&mesh, &cam, &opts).unwrap().as_slice(), serial.depth());
    }
}

#[test]
fn vertices_at_pixel_centres_render_the_same_in_parallel() {
    // As SD-tri builds its meshes: vertices at pixel centres (unprojected at random depths, so that
    // they project back a few ulps off), rows of them sharing a pixel row, which makes nearly
    // horizontal edges; the rows are one band apart, so faces are clipped at every band edge.
    let cam = camera(700.0, 1024, 1024);
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let n = 64;
    let mut vertices = Vec::with_capacity(n * n);
    for r in 0..n {
        let v = (16 * r + rng.random_range(0..3)) as f64 + 0.5;
        for c in 0..n {
            let u = (16 * c + rng.random_range(0..12)) as f64 + 0.5;
            vertices.push(cam.unproject(DVec2::new(u, v), rng.random_range(50.0..90.0)));
        }
    }
    let mut faces = Vec::with_capacity(2 * (n - 1) * (n - 1));
    for r in 0..n - 1 {
        for c in 0..n - 1 {
            let (a, b, d, e) = ((r * n + c) as u32, (r * n + c + 1) as u32, ((r + 1) * n + c) as u32, ((r + 1) * n + c + 1) as u32);
            faces.push([a, d, b]);
            faces.push([b, d, e]);
        }
    }
    let mesh = TriMesh::new(vertices, faces).unwrap();
    let serial = rasterize_with(&mesh, &cam, &RasterOptions { parallel: false, ..Default::default() }).unwrap();
    let parallel = rasterize_with(&mesh, &cam, &RasterOptions { parallel: true, ..Default::default() }).unwrap();
    let differ = (0..serial.len()).filter(|&i| serial.face_ids()[i] != parallel.face_ids()[i]).count();
    assert_eq!(differ, 0, "pixels whose face differs between the serial and parallel paths");
    assert_eq!(serial.depth(), parallel.depth());
    // Closed in the image: every pixel centre strictly inside the mesh's outline is hit exactly once.
    let counts = coverage_counts(&mesh, &cam, &RasterOptions::default()).unwrap();
    assert!(counts.iter().all(|&k| k <= 1), "a pixel covered twice");
    assert_eq!(counts.iter().filter(|&&k| k == 1).count(), serial.face_ids().iter().filter(|&&f| f != NO_FACE).count());
}

#[test]
fn a_large_image_of_few_faces_renders_the_same_in_parallel() {
    // 2^20 pixels of a 32 x 32 grid: parallel by image size rather than face count.
    let cam = camera(900.0, 1024, 1024);
    let grid = GridMesh::new(32, 1024, 1024).unwrap();
    let mesh = grid.lift(&cam, &random_depths(grid.num_vertices(), 20.0, 40.0, 3)).unwrap();
    let serial = rasterize_with(&mesh, &cam, &RasterOptions { parallel: false, ..Default::default() }).unwrap();
    let parallel = rasterize_with(&mesh, &cam, &RasterOptions { parallel: true, ..Default::default() }).unwrap();
    assert_eq!(serial.face_ids(), parallel.face_ids());
    assert_eq!(serial.depth(), parallel.depth());
    assert!(serial.face_ids().iter().all(|&f| f != NO_FACE), "the lifted grid covers its whole image");
    let depth = render_depth_with(&mesh, &cam, &RasterOptions { parallel: true, ..Default::default() }).unwrap();
    assert_eq!(depth.as_slice(), serial.depth());
}
