//! Poses, triangle meshes and the sparse matrix on small cases with exact answers.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_mesh::glam::{DMat3, DMat4, DVec3};
use terramesh_mesh::{Aabb, CsrMatrix, MeshError, Pose, TriMesh};

fn random_pose(rng: &mut ChaCha8Rng) -> Pose {
    let r = DMat3::from_rotation_z(rng.random_range(-3.0..3.0))
        * DMat3::from_rotation_y(rng.random_range(-3.0..3.0))
        * DMat3::from_rotation_x(rng.random_range(-3.0..3.0));
    let t =
        DVec3::new(rng.random_range(-100.0..100.0), rng.random_range(-100.0..100.0), rng.random_range(-100.0..100.0));
    Pose::new(r, t).unwrap()
}

fn close(a: &Pose, b: &Pose, tol: f64) -> bool {
    let m = (a.to_matrix() - b.to_matrix()).to_cols_array();
    m.iter().all(|x| x.abs() < tol)
}

#[test]
fn pose_compose_and_inverse_identities() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..100 {
        let (a, b, c) = (random_pose(&mut rng), random_pose(&mut rng), random_pose(&mut rng));
        assert!(close(&(a * a.inverse()), &Pose::IDENTITY, 1e-12));
        assert!(close(&(a.inverse() * a), &Pose::IDENTITY, 1e-12));
        assert!(close(&((a * b) * c), &(a * (b * c)), 1e-9), "associativity");
        assert!(close(&(a * b).inverse(), &(b.inverse() * a.inverse()), 1e-9));
        assert_eq!(a * Pose::IDENTITY, a);
        assert_eq!(Pose::IDENTITY * a, a);
        let p = DVec3::new(rng.random_range(-5.0..5.0), 2.0, -1.0);
        // a_from_b * b_from_c maps c-points like applying b_from_c, then a_from_b.
        assert!(((a * b).transform_point(p) - a.transform_point(b.transform_point(p))).length() < 1e-9);
        assert!((a.inverse().transform_point(a.transform_point(p)) - p).length() < 1e-9);
        assert!((a.to_matrix().transform_point3(p) - a.transform_point(p)).length() < 1e-9);
        assert_eq!(Pose::from_matrix(a.to_matrix()).unwrap(), a);
        assert_eq!(a.transform_vector(p), a.rotation * p);
        assert_eq!(a.transform_points(&[p, -p]), vec![a.transform_point(p), a.transform_point(-p)]);
    }
}

#[test]
fn pose_exact_small_case_and_rejection() {
    // 90 degrees about z, then a shift.
    let r = DMat3::from_cols(DVec3::Y, -DVec3::X, DVec3::Z);
    let a = Pose::new(r, DVec3::new(1.0, 2.0, 3.0)).unwrap();
    assert_eq!(a.transform_point(DVec3::new(1.0, 0.0, 0.0)), DVec3::new(1.0, 3.0, 3.0));
    assert_eq!(a.inverse().transform_point(DVec3::new(1.0, 3.0, 3.0)), DVec3::new(1.0, 0.0, 0.0));
    assert_eq!(a.inverse().translation, DVec3::new(-2.0, 1.0, -3.0));
    assert_eq!(Pose::default(), Pose::IDENTITY);
    assert!(matches!(
        Pose::new(DMat3::from_diagonal(DVec3::new(1.0, 1.0, -1.0)), DVec3::ZERO),
        Err(MeshError::NotARotation(_))
    ));
    assert!(matches!(Pose::new(DMat3::IDENTITY * 1.01, DVec3::ZERO), Err(MeshError::NotARotation(_))));
    assert!(Pose::new(DMat3::IDENTITY, DVec3::new(f64::NAN, 0.0, 0.0)).is_err());
    let mut nan = DMat4::IDENTITY;
    nan.x_axis.x = f64::NAN;
    assert!(Pose::from_matrix(nan).is_err());
}

/// A unit square in the z = 0 plane, split into two counter-clockwise triangles (normal +z), plus a
/// right triangle with legs 3 and 4 standing in the x = 5 plane.
fn fixture() -> TriMesh {
    TriMesh::new(
        vec![
            DVec3::new(0.0, 0.0, 0.0),
            DVec3::new(1.0, 0.0, 0.0),
            DVec3::new(1.0, 1.0, 0.0),
            DVec3::new(0.0, 1.0, 0.0),
            DVec3::new(5.0, 0.0, 0.0),
            DVec3::new(5.0, 3.0, 0.0),
            DVec3::new(5.0, 0.0, 4.0),
        ],
        vec![[0, 1, 2], [0, 2, 3], [4, 5, 6]],
    )
    .unwrap()
}

#[test]
fn areas_normals_and_bounds_of_a_small_mesh() {
    let m = fixture();
    assert_eq!(m.face_areas(), vec![0.5, 0.5, 6.0]);
    assert_eq!(m.area(), 7.0);
    assert_eq!(m.face_normals(), vec![DVec3::Z, DVec3::Z, DVec3::X]);
    let vn = m.vertex_normals();
    assert_eq!(&vn[..4], &[DVec3::Z; 4]);
    assert_eq!(&vn[4..], &[DVec3::X; 3]);
    assert_eq!(m.bounding_box(), Some(Aabb { min: DVec3::ZERO, max: DVec3::new(5.0, 3.0, 4.0) }));
    assert_eq!(TriMesh::default().bounding_box(), None);
    assert_eq!(m.face_vertices(2), [DVec3::new(5.0, 0.0, 0.0), DVec3::new(5.0, 3.0, 0.0), DVec3::new(5.0, 0.0, 4.0)]);
    assert_eq!(m.edges(), vec![[0, 1], [0, 2], [0, 3], [1, 2], [2, 3], [4, 5], [4, 6], [5, 6]]);
    // Area weighting: a vertex shared by a big and a small face leans to the big one.
    let bent =
        TriMesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::new(0.0, 0.0, 10.0)], vec![[0, 1, 2], [0, 3, 1]])
            .unwrap();
    // Face 0 has normal +z and area 0.5, face 1 normal +y and area 5: vertex 0 gets (0, 10, 1) / |.|.
    let n0 = bent.vertex_normals()[0];
    assert!((n0 - DVec3::new(0.0, 10.0, 1.0).normalize()).length() < 1e-15);
    // Degenerate faces have zero normals; unused vertices zero vertex normals.
    let degenerate = TriMesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::X * 2.0, DVec3::Y], vec![[0, 1, 2]]).unwrap();
    assert_eq!(degenerate.face_normals(), vec![DVec3::ZERO]);
    assert_eq!(degenerate.vertex_normals()[3], DVec3::ZERO);
}

#[test]
fn transform_keeps_attributes_and_moves_geometry_rigidly() {
    let mut m = fixture();
    m.colors = Some(vec![[0.5, 0.25, 1.0]; 7]);
    let r = DMat3::from_cols(DVec3::Y, -DVec3::X, DVec3::Z);
    let pose = Pose::new(r, DVec3::new(10.0, 0.0, -1.0)).unwrap();
    let t = m.transformed(&pose);
    assert_eq!(t.faces, m.faces);
    assert_eq!(t.colors, m.colors);
    assert_eq!(t.vertices[1], DVec3::new(10.0, 1.0, -1.0));
    assert_eq!(t.face_areas(), m.face_areas());
    assert_eq!(t.face_normals()[2], DVec3::Y);
    let back = t.transformed(&pose.inverse());
    for (a, b) in back.vertices.iter().zip(&m.vertices) {
        assert!((*a - *b).length() < 1e-12);
    }
}

#[test]
fn merge_reindexes_faces_and_keeps_shared_attributes() {
    let mut a = fixture();
    a.uvs = Some(vec![[0.0, 1.0]; 7]);
    let mut b = TriMesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::Z], vec![[0, 1, 2]]).unwrap();
    b.uvs = Some(vec![[0.5, 0.5]; 3]);
    b.colors = Some(vec![[1.0, 0.0, 0.0]; 3]);
    let mut m = a.clone();
    m.merge(&b);
    m.validate().unwrap();
    assert_eq!(m.vertices.len(), 10);
    assert_eq!(m.faces[3], [7, 8, 9]);
    assert_eq!(m.area(), a.area() + b.area());
    assert_eq!(m.uvs.as_ref().unwrap().len(), 10);
    assert_eq!(m.uvs.as_ref().unwrap()[8], [0.5, 0.5]);
    assert_eq!(m.colors, None, "only one side had colours");
    // Merging into an empty mesh copies everything; merging an empty mesh changes nothing.
    let mut e = TriMesh::default();
    e.merge(&b);
    assert_eq!(e, b);
    let mut same = b.clone();
    same.merge(&TriMesh::default());
    assert_eq!(same, b);
}

#[test]
fn validation_names_the_broken_rule() {
    let bad_index = TriMesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::Y], vec![[0, 1, 2], [0, 3, 1]]);
    match bad_index {
        Err(MeshError::FaceIndexOutOfRange { face: 1, index: 3, n_vertices: 3 }) => {}
        other => panic!("{other:?}"),
    }
    let msg = TriMesh::new(vec![DVec3::ZERO], vec![[0, 0, 7]]).unwrap_err().to_string();
    assert!(msg.contains("vertex 7") && msg.contains("1 vertices"), "{msg}");
    let nan = TriMesh::new(vec![DVec3::ZERO, DVec3::new(1.0, f64::INFINITY, 0.0)], vec![]);
    assert!(matches!(nan, Err(MeshError::NonFiniteVertex { index: 1, .. })));
    let mut m = fixture();
    m.colors = Some(vec![[0.0; 3]; 6]);
    assert!(matches!(m.validate(), Err(MeshError::AttributeLength { what: "colors", got: 6, n_vertices: 7 })));
    m.colors = None;
    m.uvs = Some(vec![[0.0; 2]; 8]);
    assert!(matches!(m.validate(), Err(MeshError::AttributeLength { what: "uvs", got: 8, n_vertices: 7 })));
}

#[test]
fn csr_matrix_products_transpose_and_duplicates() {
    // [[1, 0, 2], [0, 0, 3]] with the (0, 2) entry given as 0.5 + 1.5.
    let a = CsrMatrix::from_triplets(2, 3, vec![(1, 2, 3.0), (0, 0, 1.0), (0, 2, 0.5), (0, 2, 1.5)]);
    assert_eq!(a.nnz(), 3);
    assert_eq!(a.row_ptr, vec![0, 2, 3]);
    assert_eq!(a.col_idx, vec![0, 2, 2]);
    assert_eq!(a.get(0, 2), 2.0);
    assert_eq!(a.get(1, 0), 0.0);
    assert_eq!(a.mul_vec(&[1.0, 10.0, 100.0]), vec![201.0, 300.0]);
    let t = a.transpose();
    assert_eq!((t.nrows, t.ncols), (3, 2));
    assert_eq!(t.mul_vec(&[1.0, 2.0]), vec![1.0, 0.0, 8.0]);
    assert_eq!(t.transpose(), a);
    let y = a.mul_vec3(&[DVec3::X, DVec3::Y, DVec3::Z]);
    assert_eq!(y, vec![DVec3::new(1.0, 0.0, 2.0), DVec3::new(0.0, 0.0, 3.0)]);
    assert_eq!(a.row(1).collect::<Vec<_>>(), vec![(2, 3.0)]);
}
