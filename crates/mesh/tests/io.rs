//! Mesh IO: exact round trips through OBJ, PLY (ASCII and binary) and GLB, reading by other libraries
//! (tobj, gltf), foreign files, and errors that name the line or byte.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::io::{
    self, GlbFrame, GlbOptions, MeshFormat, PlyFormat, RgbTexture, glb_to_bytes, parse_glb, parse_obj, parse_ply,
    ply_to_bytes,
};
use terramesh_mesh::{Camera, GridMesh, MeshError, TriMesh};

/// A lifted 9 x 9 grid with random f64 depths, colours and texture coordinates.
fn random_mesh(seed: u64, f32_exact: bool, colours_8bit: bool) -> TriMesh {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (w, h) = (40, 30);
    let cam = Camera::new(35.0, 35.0, 20.0, 15.0, w, h).unwrap();
    let g = GridMesh::new(9, w, h).unwrap();
    let depths: Vec<f64> = (0..g.num_vertices()).map(|_| rng.random_range(20.0..80.0)).collect();
    let mut mesh = g.lift(&cam, &depths).unwrap();
    if f32_exact {
        for v in &mut mesh.vertices {
            *v = v.as_vec3().as_dvec3();
        }
    }
    let n = mesh.vertices.len();
    mesh.colors = Some(
        (0..n)
            .map(|_| {
                if colours_8bit {
                    [0; 3].map(|_: u8| rng.random_range(0..=255u8) as f32 / 255.0)
                } else {
                    [0; 3].map(|_: u8| rng.random_range(0.0f32..1.0))
                }
            })
            .collect(),
    );
    let mut uvs = g.texture_uvs();
    uvs[0] = [0.0, 0.0];
    uvs[1] = [1.0, 1.0];
    uvs[2] = [0.5, 0.25];
    mesh.uvs = Some(uvs);
    mesh.validate().unwrap();
    mesh
}

fn plain(mut m: TriMesh) -> TriMesh {
    m.colors = None;
    m.uvs = None;
    m
}

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

fn texture(w: u32, h: u32) -> RgbTexture {
    let rgb = (0..w * h).flat_map(|i| [(i % 251) as u8, (i * 7 % 256) as u8, (255 - i % 256) as u8]).collect();
    RgbTexture::new(w, h, rgb).unwrap()
}

// ---------------------------------------------------------------- OBJ

#[test]
fn obj_round_trip_is_exact() {
    let dir = tmp();
    for mesh in [random_mesh(1, false, false), plain(random_mesh(2, false, false))] {
        let path = dir.path().join("m.obj");
        io::write_obj(&path, &mesh).unwrap();
        assert_eq!(io::read_obj(&path).unwrap(), mesh);
        assert_eq!(io::read_mesh(&path).unwrap(), mesh);
    }
    let mut only_uv = random_mesh(3, false, false);
    only_uv.colors = None;
    assert_eq!(parse_obj(&io::obj_to_string(&only_uv).unwrap(), Path::new("m.obj")).unwrap(), only_uv);
}

#[test]
fn obj_text_layout() {
    let mut m = TriMesh::new(vec![DVec3::new(0.5, -1.25, 3.0), DVec3::X, DVec3::Y], vec![[0, 1, 2]]).unwrap();
    m.colors = Some(vec![[1.0, 0.5, 0.0], [0.0; 3], [0.25; 3]]);
    m.uvs = Some(vec![[0.0, 0.0], [1.0, 0.25], [0.5, 1.0]]);
    let text = io::obj_to_string(&m).unwrap();
    let lines: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
    // v is flipped to OBJ's v-up convention.
    assert_eq!(
        lines,
        [
            "v 0.5 -1.25 3 1 0.5 0",
            "v 1 0 0 0 0 0",
            "v 0 1 0 0.25 0.25 0.25",
            "vt 0 1",
            "vt 1 0.75",
            "vt 0.5 0",
            "f 1/1 2/2 3/3"
        ]
    );
}

#[test]
fn obj_is_read_by_tobj() {
    let mesh = random_mesh(4, false, false);
    let dir = tmp();
    let path = dir.path().join("t.obj");
    io::write_obj(&path, &mesh).unwrap();
    let (models, _) = tobj::load_obj(&path, &tobj::LoadOptions { triangulate: true, ..Default::default() }).unwrap();
    assert_eq!(models.len(), 1);
    // tobj numbers vertices in order of first use, so compare corner by corner.
    let m = &models[0].mesh;
    let corners: Vec<u32> = mesh.faces.iter().flatten().copied().collect();
    assert_eq!(m.indices.len(), corners.len());
    assert_eq!(m.positions.len(), 3 * mesh.vertices.len());
    let (colors, uvs) = (mesh.colors.as_ref().unwrap(), mesh.uvs.as_ref().unwrap());
    for (k, &ours) in corners.iter().enumerate() {
        let (theirs, t) = (m.indices[k] as usize, m.texcoord_indices[k] as usize);
        let (v, c, uv) = (mesh.vertices[ours as usize], colors[ours as usize], uvs[ours as usize]);
        for d in 0..3 {
            let p = m.positions[3 * theirs + d] as f64;
            assert!((p - v[d]).abs() <= 1e-6 * v[d].abs().max(1.0), "corner {k}");
            assert!((m.vertex_color[3 * theirs + d] as f64 - c[d] as f64).abs() < 1e-7);
        }
        assert!((m.texcoords[2 * t] as f64 - uv[0] as f64).abs() < 1e-7);
        assert!((m.texcoords[2 * t + 1] as f64 - (1.0 - uv[1] as f64)).abs() < 1e-7, "tobj sees v-up");
    }
}

#[test]
fn obj_reader_handles_polygons_negative_indices_and_other_statements() {
    let text = "# a quad and a triangle\nmtllib x.mtl\no thing\nv 0 0 0\nv 1 0 0\nv 1 1 0 \nv 0 1 0\n\
                vn 0 0 1\ng group\nusemtl m\ns off\nf 1//1 2//1 3//1 4//1\nv 2 0 0 1.0\nf -1 -4 -3 # relative\nl 1 2\n";
    let m = parse_obj(text, Path::new("q.obj")).unwrap();
    assert_eq!(m.vertices.len(), 5);
    assert_eq!(m.vertices[4], DVec3::new(2.0, 0.0, 0.0));
    assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3], [4, 1, 2]]);
    assert_eq!((m.colors, m.uvs), (None, None));
    // Corners whose vt index differs from the v index: one vertex per (v, vt) pair.
    let text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nf 1/1 2/2 3/3\nf 3/4 2/2 1/1\n";
    let m = parse_obj(text, Path::new("s.obj")).unwrap();
    assert_eq!(m.vertices, vec![DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::Y]);
    assert_eq!(m.faces, vec![[0, 1, 2], [3, 1, 0]]);
    assert_eq!(m.uvs, Some(vec![[0.0, 1.0], [1.0, 1.0], [0.0, 0.0], [1.0, 0.0]]));
    // Colours only if every vertex has one; unreferenced vertices are kept.
    let m = parse_obj("v 0 0 0 1 0 0\nv 1 0 0\nv 0 1 0 0 1 0\nv 5 5 5 0 0 1\nf 1 2 3\n", Path::new("c.obj")).unwrap();
    assert_eq!((m.vertices.len(), m.colors), (4, None));
    let m = parse_obj("v 0 0 0 1 0 0\r\nv 1 0 0 0 1 0\r\nv 0 1 0 0 0 1 1\r\nf 1 2 3\r\n", Path::new("c.obj")).unwrap();
    assert_eq!(m.colors, Some(vec![[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]));
}

fn obj_error(text: &str) -> (usize, String) {
    match parse_obj(text, Path::new("bad.obj")) {
        Err(MeshError::Parse { path, line, message }) => {
            assert_eq!(path, PathBuf::from("bad.obj"));
            (line, message)
        }
        other => panic!("expected a parse error for {text:?}, got {other:?}"),
    }
}

#[test]
fn malformed_obj_names_the_line() {
    let tri = "v 0 0 0\nv 1 0 0\nv 0 1 0\n";
    let cases: [(String, usize, &str); 11] = [
        (format!("{tri}v 1 2 x\n"), 4, "`x`"),
        (format!("{tri}v 1 2\n"), 4, "found 2 numbers"),
        (format!("{tri}v 1 2 3 4 5\n"), 4, "found 5 numbers"),
        (format!("{tri}v 1 nan 3\n"), 4, "not finite"),
        // A NaN or infinite colour would otherwise reach the PLY / GLB writers.
        (format!("{tri}v 1 2 3 0.5 nan 0.5\n"), 4, "the colour of vertex 3 is not finite"),
        (format!("{tri}v 1 2 3 inf 0 0 1\n"), 4, "the colour of vertex 3 is not finite"),
        (format!("{tri}\n# c\nf 1 2 4\n"), 6, "vertex index 4"),
        (format!("{tri}f 1 2 0\n"), 4, "`0`"),
        (format!("{tri}f 1 -4 2\n"), 4, "vertex index -4"),
        (format!("{tri}f 1 2\n"), 4, "at least 3"),
        (format!("{tri}vt 0 0\nf 1/1 2/1 3/9\n"), 5, "texture index 9"),
    ];
    for (text, line, needle) in cases {
        let (got, message) = obj_error(&text);
        assert_eq!(got, line, "{text:?}: {message}");
        assert!(message.contains(needle), "{text:?}: `{message}` lacks `{needle}`");
    }
    assert_eq!(obj_error("v 0 0 0\nf 1/a 1 1\n").0, 2);
    assert_eq!(obj_error("vt\n").0, 1);
    let dir = tmp();
    let path = dir.path().join("bin.obj");
    std::fs::write(&path, b"v 0 0 0\nv \xff 0 0\n").unwrap();
    assert!(matches!(io::read_obj(&path), Err(MeshError::Parse { line: 2, .. })));
}

// ---------------------------------------------------------------- PLY

#[test]
fn ply_round_trips_are_exact() {
    for format in [PlyFormat::Ascii, PlyFormat::BinaryLittleEndian] {
        for mesh in [random_mesh(5, false, true), plain(random_mesh(6, false, true))] {
            let bytes = ply_to_bytes(&mesh, format).unwrap();
            assert_eq!(parse_ply(&bytes, Path::new("m.ply")).unwrap(), mesh, "{format:?}");
        }
    }
    let dir = tmp();
    let mesh = random_mesh(7, false, true);
    let path = dir.path().join("m.ply");
    io::write_ply(&path, &mesh, PlyFormat::Ascii).unwrap();
    assert_eq!(io::read_ply(&path).unwrap(), mesh);
    io::write_mesh(&path, &mesh).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert!(bytes.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
    assert_eq!(io::read_mesh(&path).unwrap(), mesh);
}

#[test]
fn ply_header_and_quantised_colours() {
    let mut m = TriMesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::Y], vec![[0, 1, 2]]).unwrap();
    m.colors = Some(vec![[1.0, 0.5, 0.0], [2.0, -1.0, 0.1], [0.2, 0.3, 0.4]]);
    m.uvs = Some(vec![[0.0, 0.25], [1.0, 0.0], [0.0, 1.0]]);
    let text = String::from_utf8(ply_to_bytes(&m, PlyFormat::Ascii).unwrap()).unwrap();
    let expect = "ply\nformat ascii 1.0\ncomment TerraMesh mesh\nelement vertex 3\nproperty double x\n\
                  property double y\nproperty double z\nproperty uchar red\nproperty uchar green\n\
                  property uchar blue\nproperty double s\nproperty double t\nelement face 1\n\
                  property list uchar int vertex_indices\nend_header\n\
                  0 0 0 255 128 0 0 0.75\n1 0 0 255 0 26 1 1\n0 1 0 51 77 102 0 0\n3 0 1 2\n";
    assert_eq!(text, expect);
    let back = parse_ply(text.as_bytes(), Path::new("q.ply")).unwrap();
    let c = back.colors.unwrap();
    assert_eq!(c[0], [1.0, 128.0 / 255.0, 0.0]);
    assert_eq!(c[1], [1.0, 0.0, 26.0 / 255.0], "clamped to [0, 1], then rounded");
    assert_eq!(back.uvs, m.uvs);
}

/// A binary PLY written field by field, as another tool would.
fn foreign_binary_ply(big_endian: bool) -> Vec<u8> {
    let fmt = if big_endian { "binary_big_endian" } else { "binary_little_endian" };
    let header = format!(
        "ply\r\nformat {fmt} 1.0\r\ncomment from elsewhere\r\nobj_info x\r\nelement vertex 4\r\nproperty float x\r\n\
         property float y\r\nproperty float z\r\nproperty float nx\r\nproperty uchar red\r\nproperty uchar green\r\n\
         property uchar blue\r\nproperty uchar alpha\r\nproperty float u\r\nproperty float v\r\n\
         element face 1\r\nproperty uchar flags\r\nproperty list uint uint vertex_index\r\n\
         element edge 1\r\nproperty int vertex1\r\nproperty int vertex2\r\nend_header\r\n"
    );
    let mut out = header.into_bytes();
    let f32b = |x: f32| if big_endian { x.to_be_bytes() } else { x.to_le_bytes() };
    let u32b = |x: u32| if big_endian { x.to_be_bytes() } else { x.to_le_bytes() };
    let verts = [[0.0f32, 0.0, 1.5], [1.0, 0.0, 1.5], [1.0, 1.0, 1.5], [0.0, 1.0, 1.5]];
    for (i, v) in verts.iter().enumerate() {
        for x in v {
            out.extend_from_slice(&f32b(*x));
        }
        out.extend_from_slice(&f32b(0.0));
        out.extend_from_slice(&[10 * i as u8, 255, 0, 128]);
        out.extend_from_slice(&f32b(v[0]));
        out.extend_from_slice(&f32b(1.0 - v[1]));
    }
    out.push(7);
    out.extend_from_slice(&u32b(4));
    for i in [0u32, 1, 2, 3] {
        out.extend_from_slice(&u32b(i));
    }
    out.extend_from_slice(&u32b(0));
    out.extend_from_slice(&u32b(1));
    out
}

#[test]
fn ply_reader_reads_foreign_layouts() {
    for big in [false, true] {
        let m = parse_ply(&foreign_binary_ply(big), Path::new("f.ply")).unwrap();
        assert_eq!(m.vertices[2], DVec3::new(1.0, 1.0, 1.5));
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3]], "quad split into a fan");
        assert_eq!(m.colors.as_ref().unwrap()[3], [30.0 / 255.0, 1.0, 0.0]);
        assert_eq!(m.uvs.as_ref().unwrap()[3], [0.0, 1.0]);
    }
    let ascii = "ply\nformat ascii 1.0\nelement vertex 3\nproperty double z\nproperty double y\nproperty double x\n\
                 property float red\nproperty float green\nproperty float blue\nelement face 1\n\
                 property list uchar int vertex_indices\nproperty list uchar float texcoord\nend_header\n\
                 1 2 3 0.5 0.25 1\n4 5 6 0 0 0\n7 8 9 1 1 1\n3 2 1 0 6 0 0 1 0 1 1\n";
    let m = parse_ply(ascii.as_bytes(), Path::new("a.ply")).unwrap();
    assert_eq!(m.vertices[0], DVec3::new(3.0, 2.0, 1.0));
    assert_eq!(m.faces, vec![[2, 1, 0]]);
    assert_eq!(m.colors.unwrap()[0], [0.5, 0.25, 1.0], "float colours are taken as they are");
    assert_eq!(m.uvs, None);
    // A point cloud: no face element.
    let pts = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 5 6\n";
    let m = parse_ply(pts.as_bytes(), Path::new("p.ply")).unwrap();
    assert_eq!((m.vertices.len(), m.faces.len()), (2, 0));
}

fn ply_error(bytes: &[u8]) -> MeshError {
    parse_ply(bytes, Path::new("bad.ply")).unwrap_err()
}

#[test]
fn malformed_ply_names_the_line_or_byte() {
    let head = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
                element face 1\nproperty list uchar int vertex_indices\nend_header\n";
    let body = "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";
    assert!(parse_ply(format!("{head}{body}").as_bytes(), Path::new("ok.ply")).is_ok());
    let cases: [(String, usize, &str); 11] = [
        (format!("plx\n{}", &head[4..]), 1, "`ply`"),
        (head.replace("ascii", "binary_middle_endian"), 2, "binary_middle_endian"),
        (head.replace("float y", "float64x y"), 5, "float64x"),
        (head.replace("element vertex 3", "element vertex three"), 3, "three"),
        (head.replace("element vertex 3\n", "property float w\nelement vertex 3\n"), 3, "before any element"),
        (head.replace("element face 1", "elephant face 1"), 7, "elephant"),
        (head.replace("end_header\n", ""), 8, "end_header"),
        (format!("{head}0 0 0\n1 0 0\n0 1 q\n3 0 1 2\n"), 12, "`q`"),
        (format!("{head}0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n"), 13, "vertex 3"),
        (format!("{head}0 0 0\n1 0 0\n0 1 0\n3 0 1\n"), 14, "ends before"),
        (format!("{head}0 0 0\n1 0 0\n0 1 0\n2 0 1\n"), 13, "at least 3"),
    ];
    for (text, line, needle) in cases {
        match ply_error(text.as_bytes()) {
            MeshError::Parse { line: got, message, .. } => {
                assert_eq!(got, line, "{text:?}: {message}");
                assert!(message.contains(needle), "`{message}` lacks `{needle}`");
            }
            other => panic!("{text:?}: {other:?}"),
        }
    }
    // Float colours and texture coordinates may spell NaN or infinity; no writer could store them.
    let rgb = head.replace("property float z\n", "property float z\nproperty float red\nproperty float green\nproperty float blue\n");
    let uv = head.replace("property float z\n", "property float z\nproperty float s\nproperty float t\n");
    for (text, needle) in [
        (format!("{rgb}0 0 0 1 1 1\n1 0 0 1 nan 1\n0 1 0 1 1 1\n3 0 1 2\n"), "the colour of vertex 1 is not finite"),
        (format!("{uv}0 0 0 0 0\n1 0 0 1 0\n0 1 0 0 inf\n3 0 1 2\n"), "the texture coordinate of vertex 2 is not finite"),
    ] {
        match ply_error(text.as_bytes()) {
            MeshError::Parse { message, .. } => assert!(message.contains(needle), "`{message}` lacks `{needle}`"),
            other => panic!("{text:?}: {other:?}"),
        }
    }
    let no_xyz = head.replace("property float z\n", "");
    assert!(matches!(
        ply_error(format!("{no_xyz}0 0\n1 0\n0 1\n3 0 1 2\n").as_bytes()),
        MeshError::Parse { line: 3, .. }
    ));
    assert!(matches!(
        ply_error(format!("{head}0 0 0\n1 inf 0\n0 1 0\n3 0 1 2\n").as_bytes()),
        MeshError::Parse { line: 11, .. }
    ));
    // Binary errors give the byte offset.
    let good = foreign_binary_ply(false);
    let body_start = good.windows(12).position(|w| w == b"end_header\r\n").unwrap() + 12;
    match ply_error(&good[..good.len() - 3]) {
        MeshError::Binary { offset, message, .. } => {
            assert_eq!(offset, good.len() - 4, "the second edge index starts there");
            assert!(message.contains("ends before"));
        }
        other => panic!("{other:?}"),
    }
    let mut bad_index = good.clone();
    // Four 28-byte vertices, the face flags byte, the list length.
    let first_index = body_start + 4 * 28 + 1 + 4;
    bad_index[first_index..first_index + 4].copy_from_slice(&9u32.to_le_bytes());
    match ply_error(&bad_index) {
        MeshError::Binary { offset, message, .. } => {
            assert_eq!(offset, first_index + 4);
            assert!(message.contains("vertex 9"), "{message}");
        }
        other => panic!("{other:?}"),
    }
}

/// Header counts are never trusted: 4 billion vertices declared over a 3-vertex body is an error at the
/// byte where the data ends (no allocation for the count), and an element without properties costs
/// nothing however many it declares (it used to be iterated, billions of empty rounds).
#[test]
fn hostile_ply_counts_neither_allocate_nor_hang() {
    let vertices = b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\n\
                     property float y\nproperty float z\nend_header\n";
    let mut file = vertices.to_vec();
    file.extend(std::iter::repeat_n(0u8, 3 * 12));
    match ply_error(&file) {
        MeshError::Binary { offset, message, .. } => {
            assert_eq!((offset, message.as_str()), (file.len(), "file ends before all elements are read"));
        }
        other => panic!("{other:?}"),
    }
    let empty = "ply\nformat ascii 1.0\nelement nothing 18446744073709551615\nelement vertex 1\nproperty float x\n\
                 property float y\nproperty float z\nend_header\n1 2 3\n";
    let mesh = parse_ply(empty.as_bytes(), Path::new("empty-elements.ply")).unwrap();
    assert_eq!(mesh.vertices, vec![DVec3::new(1.0, 2.0, 3.0)]);
}

// ---------------------------------------------------------------- GLB

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

#[test]
fn glb_round_trip_is_exact_with_texture() {
    let mesh = random_mesh(8, true, false);
    let tex = texture(21, 13);
    let options = GlbOptions { texture: Some(&tex), ..Default::default() };
    let dir = tmp();
    let path = dir.path().join("m.glb");
    io::write_glb(&path, &mesh, &options).unwrap();
    let back = io::read_glb(&path).unwrap();
    assert_eq!(back.mesh, mesh);
    assert_eq!(back.texture.as_ref(), Some(&tex));
    assert_eq!(io::read_mesh(&path).unwrap(), mesh);
    // Without texture, colours, UVs or normals.
    for m in [plain(mesh.clone()), {
        let mut m = mesh.clone();
        m.uvs = None;
        m
    }] {
        let bytes = glb_to_bytes(&m, &GlbOptions { normals: false, ..Default::default() }).unwrap();
        let back = parse_glb(&bytes, Path::new("x.glb")).unwrap();
        assert_eq!((back.mesh, back.texture), (m, None));
    }
}

#[test]
fn glb_is_valid_and_read_by_the_gltf_crate() {
    let mesh = random_mesh(9, true, false);
    let tex = texture(16, 9);
    let bytes = glb_to_bytes(&mesh, &GlbOptions { texture: Some(&tex), normals: true, frame: GlbFrame::ZUp }).unwrap();

    // Container: header, 4-aligned chunks, JSON padded with spaces, lengths adding up.
    assert_eq!(&bytes[0..4], b"glTF");
    assert_eq!(u32_at(&bytes, 4), 2);
    assert_eq!(u32_at(&bytes, 8) as usize, bytes.len());
    let json_len = u32_at(&bytes, 12) as usize;
    assert_eq!(u32_at(&bytes, 16), 0x4E4F_534A);
    assert_eq!(json_len % 4, 0);
    let json: serde_json::Value = serde_json::from_slice(&bytes[20..20 + json_len]).unwrap();
    let bin_at = 20 + json_len;
    let bin_len = u32_at(&bytes, bin_at) as usize;
    assert_eq!(u32_at(&bytes, bin_at + 4), 0x004E_4942);
    assert_eq!(bin_len % 4, 0);
    assert_eq!(bin_at + 8 + bin_len, bytes.len());
    assert_eq!(json["buffers"][0]["byteLength"].as_u64().unwrap() as usize, bin_len);
    for view in json["bufferViews"].as_array().unwrap() {
        let off = view["byteOffset"].as_u64().unwrap() as usize;
        assert_eq!(off % 4, 0, "buffer view alignment");
        assert!(off + view["byteLength"].as_u64().unwrap() as usize <= bin_len);
    }
    assert_eq!(json["asset"]["version"], "2.0");
    assert_eq!(
        json["nodes"][0]["matrix"],
        serde_json::json!([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    );

    // The gltf crate validates the document and decodes the embedded PNG.
    let (doc, buffers, images) = gltf::import_slice(&bytes).unwrap();
    assert_eq!(images.len(), 1);
    assert_eq!((images[0].width, images[0].height, images[0].format), (16, 9, gltf::image::Format::R8G8B8));
    assert_eq!(images[0].pixels, tex.rgb);
    let prim = doc.meshes().next().unwrap().primitives().next().unwrap();
    assert_eq!(prim.mode(), gltf::mesh::Mode::Triangles);
    let tex_info = prim.material().pbr_metallic_roughness().base_color_texture().unwrap();
    assert_eq!(tex_info.tex_coord(), 0);
    assert_eq!(prim.material().pbr_metallic_roughness().metallic_factor(), 0.0);
    let reader = prim.reader(|b| buffers.get(b.index()).map(|d| d.0.as_slice()));
    let pos: Vec<[f32; 3]> = reader.read_positions().unwrap().collect();
    let want: Vec<[f32; 3]> = mesh.vertices.iter().map(|v| v.as_vec3().to_array()).collect();
    assert_eq!(pos, want);
    let idx: Vec<u32> = reader.read_indices().unwrap().into_u32().collect();
    assert_eq!(idx, mesh.faces.iter().flatten().copied().collect::<Vec<_>>());
    let colors: Vec<[f32; 3]> = reader.read_colors(0).unwrap().into_rgb_f32().collect();
    assert_eq!(&colors, mesh.colors.as_ref().unwrap());
    let uvs: Vec<[f32; 2]> = reader.read_tex_coords(0).unwrap().into_f32().collect();
    assert_eq!(&uvs, mesh.uvs.as_ref().unwrap());
    let normals: Vec<[f32; 3]> = reader.read_normals().unwrap().collect();
    for (n, expect) in normals.iter().zip(mesh.vertex_normals()) {
        let n = DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64);
        assert!((n.length() - 1.0).abs() < 1e-6 && (n - expect).length() < 1e-6);
    }
    // POSITION min / max are the exact f32 bounds.
    let acc = prim.get(&gltf::Semantic::Positions).unwrap();
    let bb = mesh.bounding_box().unwrap();
    let as_vec = |v: serde_json::Value| -> Vec<f32> {
        v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
    };
    assert_eq!(as_vec(acc.min().unwrap()), bb.min.as_vec3().to_array().to_vec());
    assert_eq!(as_vec(acc.max().unwrap()), bb.max.as_vec3().to_array().to_vec());
    assert_eq!(acc.data_type(), gltf::accessor::DataType::F32);
    assert_eq!(prim.indices().unwrap().data_type(), gltf::accessor::DataType::U32);
    let node = doc.nodes().next().unwrap();
    let m = node.transform().matrix();
    // (x, y, z) -> (x, z, -y): column y is (0, 0, -1), column z is (0, 1, 0).
    assert_eq!((m[1], m[2]), ([0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0]));
}

#[test]
fn glb_frames_change_only_the_node() {
    let mesh = plain(random_mesh(10, true, false));
    for (frame, y_col) in [
        (GlbFrame::AsIs, [0.0, 1.0, 0.0, 0.0]),
        (GlbFrame::ZUp, [0.0, 0.0, -1.0, 0.0]),
        (GlbFrame::Camera, [0.0, -1.0, 0.0, 0.0]),
    ] {
        let bytes = glb_to_bytes(&mesh, &GlbOptions { frame, ..Default::default() }).unwrap();
        assert_eq!(parse_glb(&bytes, Path::new("f.glb")).unwrap().mesh, mesh, "{frame:?}");
        let (doc, _, _) = gltf::import_slice(&bytes).unwrap();
        assert_eq!(doc.nodes().next().unwrap().transform().matrix()[1], y_col, "{frame:?}");
    }
}

#[test]
fn glb_points_and_empty_meshes() {
    let pts = TriMesh::new(vec![DVec3::new(1.0, 2.0, 3.0), DVec3::new(-1.0, 0.5, 8.0)], vec![]).unwrap();
    let bytes = glb_to_bytes(&pts, &GlbOptions::default()).unwrap();
    let (doc, _, _) = gltf::import_slice(&bytes).unwrap();
    assert_eq!(doc.meshes().next().unwrap().primitives().next().unwrap().mode(), gltf::mesh::Mode::Points);
    assert_eq!(parse_glb(&bytes, Path::new("p.glb")).unwrap().mesh, pts);
    let empty = TriMesh::default();
    let bytes = glb_to_bytes(&empty, &GlbOptions::default()).unwrap();
    gltf::import_slice(&bytes).unwrap();
    assert_eq!(parse_glb(&bytes, Path::new("e.glb")).unwrap().mesh, empty);
}

#[test]
fn glb_errors() {
    let mesh = plain(random_mesh(11, true, false));
    let tex = texture(4, 4);
    assert!(matches!(
        glb_to_bytes(&mesh, &GlbOptions { texture: Some(&tex), ..Default::default() }),
        Err(MeshError::TextureWithoutUvs)
    ));
    let bad_tex = RgbTexture { width: 4, height: 4, rgb: vec![0; 47] };
    let with_uv = random_mesh(11, true, false);
    assert!(matches!(
        glb_to_bytes(&with_uv, &GlbOptions { texture: Some(&bad_tex), ..Default::default() }),
        Err(MeshError::TextureSize { width: 4, height: 4, expected: 48, got: 47 })
    ));
    let mut huge = mesh.clone();
    huge.vertices[5].y = 1e300;
    assert!(matches!(glb_to_bytes(&huge, &GlbOptions::default()), Err(MeshError::F32Overflow { index: 5, .. })));
    let mut broken = mesh.clone();
    broken.faces[3][1] = 1000;
    assert!(matches!(
        glb_to_bytes(&broken, &GlbOptions::default()),
        Err(MeshError::FaceIndexOutOfRange { face: 3, index: 1000, .. })
    ));
    assert!(matches!(parse_glb(b"PK\x03\x04", Path::new("z.glb")), Err(MeshError::Gltf { .. })));
    let good = glb_to_bytes(&mesh, &GlbOptions::default()).unwrap();
    assert!(matches!(parse_glb(&good[..good.len() - 100], Path::new("t.glb")), Err(MeshError::Gltf { .. })));
    // An index beyond the vertex count is caught, not read.
    let mut bad = good.clone();
    let json_len = u32_at(&good, 12) as usize;
    let bin = 20 + json_len + 8;
    bad[bin..bin + 4].copy_from_slice(&5000u32.to_le_bytes());
    assert!(matches!(parse_glb(&bad, Path::new("i.glb")), Err(MeshError::FaceIndexOutOfRange { index: 5000, .. })));
}

/// Found by the `glb` fuzz target (its input had a mangled `accessors` key): a primitive whose POSITION
/// names an accessor the file does not have made gltf-json's validation index past its accessor list.
#[test]
fn glb_attributes_naming_missing_accessors_are_errors() {
    let mesh = plain(random_mesh(11, true, false));
    let good = glb_to_bytes(&mesh, &GlbOptions { normals: false, ..GlbOptions::default() }).unwrap();
    let json_len = u32_at(&good, 12) as usize;
    let json = std::str::from_utf8(&good[20..20 + json_len]).unwrap();
    assert!(json.contains("\"POSITION\":1"), "{json}");
    // Same length, so every offset stays right: the accessor list is now an unknown key.
    let mangled = json.replacen("\"accessors\"", "\"accessorz\"", 1);
    let mut bad = good.clone();
    bad[20..20 + json_len].copy_from_slice(mangled.as_bytes());
    match parse_glb(&bad, Path::new("a.glb")) {
        Err(MeshError::Gltf { message, .. }) => {
            assert_eq!(message, "mesh 0 primitive 0 names accessor 1, but the file has 0 accessors");
        }
        other => panic!("{other:?}"),
    }
}

/// Found by the `glb` fuzz target: a header whose declared length is below its own 12 bytes made the
/// gltf crate subtract past zero (a panic with overflow checks on); a file too short for the header.
#[test]
fn glb_headers_that_declare_less_than_themselves_are_errors() {
    let mut good = glb_to_bytes(&plain(random_mesh(11, true, false)), &GlbOptions::default()).unwrap();
    for declared in [0u32, 1, 11] {
        good[8..12].copy_from_slice(&declared.to_le_bytes());
        match parse_glb(&good, Path::new("h.glb")) {
            Err(MeshError::Gltf { message, .. }) => assert_eq!(
                message,
                format!("the header declares a file of {declared} bytes, shorter than the 12-byte header")
            ),
            other => panic!("{other:?}"),
        }
    }
    // The start of the fuzzer's input: version 0x01000002, declared length 0 (the subtraction came before
    // the version check).
    let crash = [103u8, 108, 84, 70, 2, 0, 0, 1, 0, 0, 0, 0, 0, 0, 9, 0, 74, 83, 79, 78, 123, 34];
    assert!(matches!(parse_glb(&crash, Path::new("crash.glb")), Err(MeshError::Gltf { .. })));
    match parse_glb(b"glTF\x02\x00", Path::new("short.glb")) {
        Err(MeshError::Gltf { message, .. }) => {
            assert_eq!(message, "a .glb file starts with a 12-byte header, this one has 6 bytes");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn texture_png_round_trip_and_conversions() {
    let t = texture(7, 5);
    assert_eq!(RgbTexture::from_png(&t.to_png().unwrap()).unwrap(), t);
    assert_eq!(t.pixel(0, 1), Some([1, 7, 254]));
    assert_eq!(t.pixel(5, 0), None);
    // Grey + alpha, 16 bit: replicated grey, high byte, alpha dropped.
    let mut png_bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut png_bytes, 2, 1);
        enc.set_color(png::ColorType::GrayscaleAlpha);
        enc.set_depth(png::BitDepth::Sixteen);
        let mut w = enc.write_header().unwrap();
        w.write_image_data(&[0x12, 0x34, 0xff, 0xff, 0xab, 0xcd, 0x00, 0x00]).unwrap();
    }
    let g = RgbTexture::from_png(&png_bytes).unwrap();
    assert_eq!((g.width, g.height, g.rgb), (2, 1, vec![0x12, 0x12, 0x12, 0xab, 0xab, 0xab]));
    assert!(matches!(RgbTexture::from_png(b"not a png"), Err(MeshError::Png(_))));
    assert!(matches!(RgbTexture::new(0, 3, vec![]), Err(MeshError::EmptyImage { .. })));
}

// ---------------------------------------------------------------- dispatch and atomic writes

#[test]
fn extension_dispatch() {
    let dir = tmp();
    let mesh = random_mesh(12, true, true);
    for name in ["a.obj", "b.PLY", "c.glb"] {
        let path = dir.path().join(name);
        io::write_mesh(&path, &mesh).unwrap();
        assert_eq!(io::read_mesh(&path).unwrap(), mesh, "{name}");
    }
    assert_eq!(MeshFormat::from_path(Path::new("x/y.Obj")).unwrap(), MeshFormat::Obj);
    for name in ["a.stl", "noext", "a.gltf"] {
        let path = dir.path().join(name);
        assert!(matches!(io::write_mesh(&path, &mesh), Err(MeshError::UnsupportedExtension(_))), "{name}");
        assert!(matches!(io::read_mesh(&path), Err(MeshError::UnsupportedExtension(_))), "{name}");
        assert!(!path.exists());
    }
    let msg = io::write_mesh(&dir.path().join("a.stl"), &mesh).unwrap_err().to_string();
    assert!(msg.contains("\"stl\"") && msg.contains(".glb"), "{msg}");
    assert!(matches!(io::read_mesh(&dir.path().join("missing.obj")), Err(MeshError::Io { .. })));
}

#[test]
fn writes_are_atomic_and_validated() {
    let dir = tmp();
    let path = dir.path().join("m.obj");
    io::write_atomic(&path, b"old").unwrap();
    io::write_atomic(&path, b"new contents").unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"new contents");
    let mut bad = plain(random_mesh(13, false, false));
    bad.vertices[2].x = f64::NAN;
    for name in ["m.obj", "m.ply", "m.glb"] {
        let p = dir.path().join(name);
        assert!(matches!(io::write_mesh(&p, &bad), Err(MeshError::NonFiniteVertex { index: 2, .. })), "{name}");
    }
    // The failed writes left the old file alone and no temporary files behind.
    assert_eq!(std::fs::read(&path).unwrap(), b"new contents");
    let names: Vec<String> =
        std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(names, vec!["m.obj".to_string()]);
    assert!(matches!(io::write_atomic(&dir.path().join("no/such/dir/x.obj"), b"x"), Err(MeshError::Io { .. })));
}
