//! Property tests of the mesh writers: for random valid meshes (huge, tiny, subnormal and signed-zero
//! coordinates, degenerate and repeated faces, with and without colours and texture coordinates), what
//! OBJ, PLY (ASCII and binary) and GLB write reads back as exactly what each format keeps (see
//! `terramesh_mesh::io`). Fixed seed, no failure files: a counterexample becomes a named test.

use std::path::Path;

use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use terramesh_mesh::TriMesh;
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::io::{GlbOptions, PlyFormat, glb_to_bytes, obj_to_string, parse_glb, parse_obj, parse_ply, ply_to_bytes};

fn config() -> Config {
    Config { cases: 256, rng_seed: RngSeed::Fixed(13), failure_persistence: None, ..Config::default() }
}

/// Finite f64 coordinates, weighted towards the extremes.
fn coordinate() -> BoxedStrategy<f64> {
    prop_oneof![
        3 => -1e3..1e3f64,
        1 => proptest::num::f64::NORMAL | proptest::num::f64::POSITIVE | proptest::num::f64::NEGATIVE,
        1 => proptest::num::f64::SUBNORMAL | proptest::num::f64::ZERO | proptest::num::f64::POSITIVE | proptest::num::f64::NEGATIVE,
        1 => prop_oneof![Just(f64::MAX), Just(f64::MIN), Just(f64::MIN_POSITIVE), Just(-0.0), Just(5e-324), Just(1e300), Just(-1e-300)],
    ]
    .boxed()
}

/// Finite f32 values as f64 (for the formats that store f32), extremes included.
fn coordinate_f32() -> BoxedStrategy<f64> {
    prop_oneof![
        3 => -1e3..1e3f32,
        1 => proptest::num::f32::NORMAL | proptest::num::f32::SUBNORMAL | proptest::num::f32::ZERO | proptest::num::f32::POSITIVE | proptest::num::f32::NEGATIVE,
        1 => prop_oneof![Just(f32::MAX), Just(f32::MIN), Just(f32::MIN_POSITIVE), Just(-0.0f32), Just(1e-45f32)],
    ]
    .prop_map(f64::from)
    .boxed()
}

/// A texture coordinate whose OBJ / PLY flip t = 1 - v is exact (0, or 2^-29 <= |v| < 2^52).
fn texture_coordinate() -> impl Strategy<Value = f32> {
    prop_oneof![Just(0.0f32), Just(1.0f32), 0.0f32..=1.0, (-29i32..52).prop_flat_map(|e| (1.0f32..2.0).prop_map(move |m| m * 2f32.powi(e)))]
        .prop_filter("the flip is exact", |v| *v == 0.0 || v.abs() >= 2f32.powi(-29))
}

/// A mesh with at least one vertex; faces may repeat indices (degenerate) or repeat each other.
fn mesh(position: BoxedStrategy<f64>) -> impl Strategy<Value = TriMesh> {
    (1usize..24, any::<bool>(), any::<bool>()).prop_flat_map(move |(n, colours, uvs)| {
        let vertices = proptest::collection::vec((position.clone(), position.clone(), position.clone()).prop_map(|(x, y, z)| DVec3::new(x, y, z)), n);
        let faces = proptest::collection::vec([0..n as u32, 0..n as u32, 0..n as u32], 0..40);
        // 8-bit colours (k / 255), which every format keeps exactly.
        let colors = proptest::collection::vec([0u8..=255, 0u8..=255, 0u8..=255].prop_map(|c| c.map(|k| f32::from(k) / 255.0)), n)
            .prop_map(move |c| colours.then_some(c));
        let texcoords = proptest::collection::vec([texture_coordinate(), texture_coordinate()], n).prop_map(move |t| uvs.then_some(t));
        (vertices, faces, colors, texcoords).prop_map(|(vertices, faces, colors, uvs)| TriMesh { vertices, faces, colors, uvs })
    })
}

/// What OBJ gives back: texture coordinates survive only when there is a face to name them.
fn as_obj_keeps(mesh: &TriMesh) -> TriMesh {
    TriMesh { uvs: mesh.uvs.clone().filter(|_| !mesh.faces.is_empty()), ..mesh.clone() }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn obj_round_trips_exactly(mesh in mesh(coordinate())) {
        let text = obj_to_string(&mesh).unwrap();
        prop_assert_eq!(parse_obj(&text, Path::new("prop.obj")).unwrap(), as_obj_keeps(&mesh));
    }

    #[test]
    fn ply_round_trips_exactly_in_both_encodings(mesh in mesh(coordinate())) {
        for format in [PlyFormat::Ascii, PlyFormat::BinaryLittleEndian] {
            let bytes = ply_to_bytes(&mesh, format).unwrap();
            prop_assert_eq!(&parse_ply(&bytes, Path::new("prop.ply")).unwrap(), &mesh, "{:?}", format);
        }
    }

    #[test]
    fn glb_round_trips_f32_meshes_exactly(mesh in mesh(coordinate_f32()), normals in any::<bool>()) {
        let bytes = glb_to_bytes(&mesh, &GlbOptions { normals, ..GlbOptions::default() }).unwrap();
        let back = parse_glb(&bytes, Path::new("prop.glb")).unwrap();
        prop_assert_eq!(back.mesh, mesh);
        prop_assert!(back.texture.is_none());
    }
}

#[test]
fn the_empty_mesh_round_trips_through_every_format() {
    let empty = TriMesh::default();
    assert_eq!(parse_obj(&obj_to_string(&empty).unwrap(), Path::new("e.obj")).unwrap(), empty);
    for format in [PlyFormat::Ascii, PlyFormat::BinaryLittleEndian] {
        assert_eq!(parse_ply(&ply_to_bytes(&empty, format).unwrap(), Path::new("e.ply")).unwrap(), empty);
    }
    assert_eq!(parse_glb(&glb_to_bytes(&empty, &GlbOptions::default()).unwrap(), Path::new("e.glb")).unwrap().mesh, empty);
}
