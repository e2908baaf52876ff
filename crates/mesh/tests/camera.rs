//! The pinhole camera and the `Cams/NNNN.txt` format.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_mesh::glam::{DMat3, DVec2, DVec3};
use terramesh_mesh::{Camera, CamsFile, MeshError, Pose};

/// The example of the TerrainMesh_Data README: a nadir camera 1270 m up.
const README_CAMS: &str = "intrinsic
2560 256 256 512 512

extrinsic
1 0 0 -1475
0 -1 0 -950
0 0 -1 1270
0 0 0 1
";

#[test]
fn project_inverts_unproject() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let cam = Camera::new(512.0, 498.5, 256.0, 250.0, 512, 500).unwrap();
    for _ in 0..1000 {
        let uv = DVec2::new(rng.random_range(-50.0..560.0), rng.random_range(-50.0..560.0));
        let z = rng.random_range(0.5..3000.0);
        let p = cam.unproject(uv, z);
        assert!((p.z - z).abs() < 1e-12 * z);
        let back = cam.project(p).unwrap();
        assert!((back - uv).length() < 1e-9, "{uv:?} -> {back:?}");
        assert_eq!(cam.ray(uv) * z, p);
    }
    assert!(cam.project(DVec3::new(1.0, 1.0, 0.0)).is_none());
    assert!(cam.project(DVec3::new(1.0, 1.0, -2.0)).is_none());
}

#[test]
fn pixel_centres_principal_point_and_k() {
    assert_eq!(Camera::pixel_center(0, 0), DVec2::new(0.5, 0.5));
    assert_eq!(Camera::pixel_center(3, 7), DVec2::new(7.5, 3.5));
    let cam = Camera::new(512.0, 512.0, 256.0, 256.0, 512, 512).unwrap();
    // The optical axis hits the principal point: the corner between the four centre pixels.
    assert_eq!(cam.project(DVec3::new(0.0, 0.0, 7.0)), Some(DVec2::new(256.0, 256.0)));
    // x right, y down.
    assert_eq!(cam.project(DVec3::new(1.0, 2.0, 4.0)), Some(DVec2::new(384.0, 512.0)));
    let k = cam.k_matrix();
    let p = DVec3::new(0.3, -0.2, 2.0);
    let h = k * p;
    assert!((DVec2::new(h.x / h.z, h.y / h.z) - cam.project(p).unwrap()).length() < 1e-12);
    assert!(cam.contains(DVec2::new(0.0, 511.9)));
    assert!(!cam.contains(DVec2::new(512.0, 3.0)));
    assert!(!cam.contains(DVec2::new(-0.1, 3.0)));
    let half = cam.scaled(0.5).unwrap();
    assert_eq!((half.fx, half.cx, half.width, half.height), (256.0, 128.0, 256, 256));
}

#[test]
fn camera_rejects_bad_intrinsics() {
    assert!(matches!(Camera::new(0.0, 1.0, 0.0, 0.0, 4, 4), Err(MeshError::BadIntrinsics { .. })));
    assert!(matches!(Camera::new(1.0, f64::NAN, 0.0, 0.0, 4, 4), Err(MeshError::BadIntrinsics { .. })));
    assert!(matches!(Camera::new(1.0, 1.0, f64::INFINITY, 0.0, 4, 4), Err(MeshError::BadIntrinsics { .. })));
    assert!(matches!(Camera::new(1.0, 1.0, 0.0, 0.0, 0, 4), Err(MeshError::EmptyImage { width: 0, height: 4 })));
}

#[test]
fn cams_parser_reads_the_dataset_readme_example() {
    let cams = CamsFile::parse(README_CAMS, Path::new("0000.txt")).unwrap();
    let c = cams.camera;
    assert_eq!((c.fx, c.fy, c.cx, c.cy, c.width, c.height), (2560.0, 2560.0, 256.0, 256.0, 512, 512));
    let pose = cams.world_from_camera;
    assert_eq!(pose.translation, DVec3::new(-1475.0, -950.0, 1270.0));
    assert_eq!(pose.rotation, DMat3::from_diagonal(DVec3::new(1.0, -1.0, -1.0)));
    // A nadir camera: its optical axis points down the world z axis, and the camera centre is the
    // translation.
    assert_eq!(pose.transform_vector(DVec3::Z), -DVec3::Z);
    assert_eq!(pose.transform_point(DVec3::ZERO), DVec3::new(-1475.0, -950.0, 1270.0));
    // A ground point 1270 m below the camera projects to the principal point.
    let ground = DVec3::new(-1475.0, -950.0, 0.0);
    let in_camera = pose.inverse().transform_point(ground);
    assert_eq!(in_camera, DVec3::new(0.0, 0.0, 1270.0));
    assert_eq!(c.project(in_camera), Some(DVec2::new(256.0, 256.0)));
}

#[test]
fn cams_text_round_trips_exactly() {
    let cams = CamsFile::parse(README_CAMS, Path::new("a.txt")).unwrap();
    let again = CamsFile::parse(&cams.to_text().unwrap(), Path::new("b.txt")).unwrap();
    assert_eq!(cams, again);
    // A general rotation and non-integer intrinsics survive to the last bit.
    let r = DMat3::from_rotation_z(0.3) * DMat3::from_rotation_x(2.9) * DMat3::from_rotation_y(-0.1);
    let pose = Pose::new(r, DVec3::new(12.345678901234, -0.1, 987.000001)).unwrap();
    let cams = CamsFile {
        camera: Camera::new(1234.5678, 1234.5678, 255.5, 250.25, 511, 501).unwrap(),
        world_from_camera: pose,
    };
    let text = cams.to_text().unwrap();
    assert_eq!(CamsFile::parse(&text, Path::new("c.txt")).unwrap(), cams);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("0001.txt");
    cams.write(&path).unwrap();
    assert_eq!(CamsFile::read(&path).unwrap(), cams);
    let non_square =
        CamsFile { camera: Camera::new(10.0, 11.0, 1.0, 1.0, 2, 2).unwrap(), world_from_camera: Pose::IDENTITY };
    assert!(matches!(non_square.to_text(), Err(MeshError::NonSquarePixels { .. })));
}

#[test]
fn cams_parser_projects_printed_rotations_onto_rotations() {
    // Six printed decimals of a 30 degree yaw: orthonormal only to about 1e-6.
    let text = "intrinsic\n500 256 256 512 512\n\nextrinsic\n0.866025 -0.5 0 1\n0.5 0.866025 0 2\n0 0 1 3\n0 0 0 1\n";
    let pose = CamsFile::parse(text, Path::new("x.txt")).unwrap().world_from_camera;
    let r = pose.rotation;
    let ortho = (r.transpose() * r - DMat3::IDENTITY).to_cols_array().iter().fold(0.0f64, |a, v| a.max(v.abs()));
    assert!(ortho < 1e-14, "orthonormality error {ortho}");
    assert!((r.x_axis.x - 0.866025).abs() < 1e-6 && (r.x_axis.y - 0.5).abs() < 1e-6);
    assert_eq!(pose.translation, DVec3::new(1.0, 2.0, 3.0));
}

fn parse_error_line(text: &str) -> (usize, String) {
    match CamsFile::parse(text, Path::new("bad.txt")) {
        Err(MeshError::Parse { line, message, path }) => {
            assert_eq!(path, Path::new("bad.txt"));
            (line, message)
        }
        other => panic!("expected a parse error, got {other:?}"),
    }
}

#[test]
fn malformed_cams_files_name_the_line() {
    let cases: [(&str, usize, &str); 10] = [
        ("intrinsics\n2560 256 256 512 512\n", 1, "intrinsic"),
        ("intrinsic\n2560 256 256 512\n\nextrinsic\n", 2, "found 4 numbers"),
        ("intrinsic\n2560 256 x 512 512\n", 2, "`x`"),
        ("intrinsic\n2560 256 256 512.5 512\n", 2, "positive integers"),
        ("intrinsic\n-5 256 256 512 512\n", 2, "fx"),
        ("intrinsic\n2560 256 256 512 512\n\nextrinsic\n1 0 0 1\n0 -1 0 2\n0 0 -1\n0 0 0 1\n", 7, "3 numbers"),
        ("intrinsic\n2560 256 256 512 512\n\nextrinsic\n1 0 0 1\n0 -1 0 2\n0 0 -1 3\n", 8, "3 rows"),
        ("intrinsic\n2560 256 256 512 512\n\nextrinsic\n1 0 0 1\n0 -1 0 2\n0 0 -1 3\n0 0 1 1\n", 8, "0 0 0 1"),
        ("intrinsic\n2560 256 256 512 512\n\nextrinsic\n2 0 0 1\n0 -1 0 2\n0 0 -1 3\n0 0 0 1\n", 5, "rotation"),
        ("intrinsic\n2560 256 256 512 512\n\nextrincis\n", 4, "extrinsic"),
    ];
    for (text, line, needle) in cases {
        let (got, message) = parse_error_line(text);
        assert_eq!(got, line, "{text:?}: {message}");
        assert!(message.contains(needle), "{text:?}: `{message}` lacks `{needle}`");
    }
    // A reflection is no rotation, however precisely printed.
    let (line, _) = parse_error_line("intrinsic\n1 1 1 2 2\nextrinsic\n1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1\n");
    assert_eq!(line, 4);
    assert_eq!(parse_error_line("").0, 1);
    assert_eq!(parse_error_line("intrinsic\n").0, 2);
}
