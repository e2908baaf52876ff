//! Grid construction, point location and mesh encoding (sizes in `benches/README.md`).

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_mesh::glam::DVec2;
use terramesh_mesh::io::{self, GlbOptions, PlyFormat, RgbTexture};
use terramesh_mesh::{Camera, GridMesh};

fn benches(c: &mut Criterion) {
    let (w, h) = (512, 512);
    let cam = Camera::new(512.0, 512.0, 256.0, 256.0, w, h).unwrap();
    c.bench_function("grid_new_32", |b| b.iter(|| GridMesh::new(black_box(32), w, h).unwrap()));
    let g = GridMesh::new(32, w, h).unwrap();
    c.bench_function("normalized_laplacian_32", |b| b.iter(|| black_box(&g).normalized_laplacian()));

    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let points: Vec<DVec2> =
        (0..1000).map(|_| DVec2::new(rng.random_range(0.0..512.0), rng.random_range(0.0..512.0))).collect();
    c.bench_function("locate_1000_points_32", |b| {
        b.iter(|| points.iter().filter_map(|&p| g.locate(black_box(p))).map(|l| l.face).sum::<usize>())
    });

    let depths: Vec<f64> = (0..g.num_vertices()).map(|_| rng.random_range(50.0..150.0)).collect();
    let mut mesh = g.lift(&cam, &depths).unwrap();
    mesh.uvs = Some(g.texture_uvs());
    mesh.colors = Some(vec![[0.5, 0.25, 0.75]; g.num_vertices()]);
    c.bench_function("obj_encode_32", |b| b.iter(|| io::obj_to_string(black_box(&mesh)).unwrap()));
    c.bench_function("ply_encode_binary_32", |b| {
        b.iter(|| io::ply_to_bytes(black_box(&mesh), PlyFormat::BinaryLittleEndian).unwrap())
    });
    let ply = io::ply_to_bytes(&mesh, PlyFormat::BinaryLittleEndian).unwrap();
    c.bench_function("ply_decode_binary_32", |b| {
        b.iter(|| io::parse_ply(black_box(&ply), Path::new("b.ply")).unwrap())
    });
    let obj = io::obj_to_string(&mesh).unwrap();
    c.bench_function("obj_decode_32", |b| b.iter(|| io::parse_obj(black_box(&obj), Path::new("b.obj")).unwrap()));
    c.bench_function("glb_encode_32", |b| {
        b.iter(|| io::glb_to_bytes(black_box(&mesh), &GlbOptions::default()).unwrap())
    });
    let tex = RgbTexture::new(w, h, (0..w * h * 3).map(|i| (i * 31 % 256) as u8).collect()).unwrap();
    let opts = GlbOptions { texture: Some(&tex), ..Default::default() };
    c.bench_function("glb_encode_32_texture_512", |b| b.iter(|| io::glb_to_bytes(black_box(&mesh), &opts).unwrap()));
}

criterion_group!(group, benches);
criterion_main!(group);
