//! SD-tri: Delaunay triangulation of the sparse pixels lifted with their depths.

use terramesh_init::synthetic::{NoiseModel, SyntheticScene};
use terramesh_init::{DepthMeasurement, sd_tri};
use terramesh_mesh::Camera;
use terramesh_mesh::glam::DVec2;

fn camera() -> Camera {
    Camera::new(2560.0, 2560.0, 256.0, 256.0, 512, 512).unwrap()
}

#[test]
fn vertices_reproduce_the_input_depths_exactly() {
    let sparse = SyntheticScene::city(camera(), 100.0, 8, 1).sample(1000, &NoiseModel::sfm_like(), 2);
    let r = sd_tri(&sparse, &camera()).unwrap();
    assert_eq!(r.mesh.vertices.len(), 1000);
    assert_eq!(r.vertex_uvs.len(), 1000);
    let mut by_position: Vec<(DVec2, f64)> = sparse.iter().map(|s| (s.uv(), s.depth_m)).collect();
    by_position.sort_by(|a, b| a.0.x.total_cmp(&b.0.x).then(a.0.y.total_cmp(&b.0.y)));
    for (v, uv) in r.mesh.vertices.iter().zip(&r.vertex_uvs) {
        let k = by_position.binary_search_by(|p| p.0.x.total_cmp(&uv.x).then(p.0.y.total_cmp(&uv.y))).unwrap();
        let depth = by_position[k].1;
        assert_eq!(v.z, depth, "vertex depth must equal its measurement exactly");
        assert_eq!(*v, camera().unproject(*uv, depth));
        let back = camera().project(*v).unwrap();
        assert!((back - *uv).length() < 1e-9);
    }
}

#[test]
fn faces_cover_the_convex_hull_and_face_the_camera() {
    let corners = [(0, 0), (0, 511), (511, 0), (511, 511)];
    let mut sparse: Vec<DepthMeasurement> = corners.iter().map(|&(r, c)| DepthMeasurement::at_pixel(r, c, 50.0)).collect();
    sparse.extend(SyntheticScene::plane(camera(), 50.0, 0.3, 0.1).sample_exact(300, 3));
    let r = sd_tri(&sparse, &camera()).unwrap();
    let n = r.mesh.vertices.len();
    // Euler: a triangulation of n points with h on its boundary has 2n - 2 - h triangles (sampled points on
    // the image border lie on the hull too).
    let mut edges: Vec<[u32; 2]> = r
        .mesh
        .faces
        .iter()
        .flat_map(|&[a, b, c]| [[a, b], [b, c], [c, a]])
        .map(|[i, j]| [i.min(j), i.max(j)])
        .collect();
    edges.sort_unstable();
    let boundary = edges.chunk_by(|a, b| a == b).filter(|g| g.len() == 1).count();
    assert!(boundary >= 4);
    assert_eq!(r.mesh.faces.len(), 2 * n - 2 - boundary);
    let mut area = 0.0;
    for f in &r.mesh.faces {
        let [a, b, c] = f.map(|i| r.mesh.vertices[i as usize]);
        assert!((b - a).cross(c - a).dot(a + b + c) < 0.0, "face {f:?} faces away from the camera");
        let [pa, pb, pc] = f.map(|i| r.vertex_uvs[i as usize]);
        area += 0.5 * (pb - pa).perp_dot(pc - pa).abs();
    }
    assert!((area - 511.0 * 511.0).abs() < 1e-6 * area, "image-plane area {area}");
}

#[test]
fn duplicates_are_merged_and_invalid_points_counted() {
    let sparse = vec![
        DepthMeasurement::at_pixel(10, 10, 20.0),
        DepthMeasurement::at_pixel(10, 10, 30.0),
        DepthMeasurement::at_pixel(10, 10, 40.0),
        DepthMeasurement::at_pixel(10, 200, 20.0),
        DepthMeasurement::at_pixel(200, 10, 20.0),
        DepthMeasurement::at_pixel(200, 200, 20.0),
        DepthMeasurement::new(5.5, 5.5, f64::NAN),
        DepthMeasurement::new(5.5, 5.5, -1.0),
        DepthMeasurement::new(-5.5, 5.5, 10.0),
    ];
    let r = sd_tri(&sparse, &camera()).unwrap();
    assert_eq!(r.mesh.vertices.len(), 4);
    assert_eq!(r.mesh.faces.len(), 2);
    assert_eq!(r.diagnostics.duplicates_merged, 2);
    assert_eq!(r.diagnostics.measurements_given, 9);
    assert_eq!(r.diagnostics.rejected.non_finite, 1);
    assert_eq!(r.diagnostics.rejected.non_positive_depth, 1);
    assert_eq!(r.diagnostics.rejected.outside_image, 1);
    let merged = r.vertex_uvs.iter().position(|uv| *uv == DVec2::new(10.5, 10.5)).unwrap();
    assert_eq!(r.mesh.vertices[merged].z, 30.0);
}
