//! The backward passes against central finite differences (f64), with the face assignment verified
//! to stay fixed during every difference.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{Camera, GridMesh, TriMesh};
use terramesh_render::{Fragments, RasterOptions, Texture, rasterize, rasterize_with};

/// Finite-difference step (metres) for depth and vertex colours; textures use a smaller one because
/// bilinear sampling has kinks on texel-centre lines that a pixel's UV must not cross.
const STEP_M: f64 = 1e-5;
const TEXTURE_STEP_M: f64 = 1e-6;
const TOLERANCE: f64 = 1e-4;

fn camera() -> Camera {
    Camera::new(45.0, 47.0, 24.0, 20.0, 48, 40).unwrap()
}

/// A lifted grid with random depths, every vertex then moved off its ray, plus a nearer quad that
/// occludes part of it; random colours and UVs.
fn random_scene(seed: u64) -> TriMesh {
    let cam = camera();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let grid = GridMesh::new(7, cam.width, cam.height).unwrap();
    let depths: Vec<f64> = (0..grid.num_vertices()).map(|_| rng.random_range(3.0..6.0)).collect();
    let mut mesh = grid.lift(&cam, &depths).unwrap();
    for v in &mut mesh.vertices {
        *v += DVec3::new(rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1));
    }
    // Random offsets keep pixel centres off the quad's edges (a centre exactly on a silhouette edge
    // would change face under any perturbation).
    let corners = [[-0.4, -0.5, 2.0], [0.5, -0.3, 2.2], [0.6, 0.4, 2.5], [-0.3, 0.5, 2.1]];
    let quad_vertices = corners
        .map(|c| DVec3::from_array(c) + DVec3::new(rng.random_range(-0.05..0.05), rng.random_range(-0.05..0.05), 0.0));
    let quad = TriMesh::new(quad_vertices.to_vec(), vec![[0, 1, 2], [0, 2, 3]]).unwrap();
    mesh.merge(&quad);
    let n = mesh.vertices.len();
    mesh.colors = Some((0..n).map(|_| [rng.random(), rng.random(), rng.random()]).collect());
    mesh.uvs = Some((0..n).map(|_| [rng.random_range(0.05..0.95), rng.random_range(0.05..0.95)]).collect());
    mesh
}

fn random_texture(seed: u64) -> Texture {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (w, h) = (9, 7);
    Texture::new(w, h, (0..w * h).map(|_| [rng.random(), rng.random(), rng.random()]).collect()).unwrap()
}

/// Max over components of |analytic - fd| / max(|fd|, 1e-3 max|fd|).
fn max_relative_error(analytic: &[DVec3], fd: &[DVec3]) -> f64 {
    let scale = fd.iter().map(|g| g.abs().max_element()).fold(0.0, f64::max);
    assert!(scale > 0.0, "all finite differences are zero");
    analytic
        .iter()
        .zip(fd)
        .flat_map(|(a, f)| (0..3).map(move |k| (a[k] - f[k]).abs() / f[k].abs().max(1e-3 * scale)))
        .fold(0.0, f64::max)
}

/// Central differences of `loss(mesh, fragments)` in every vertex coordinate; panics if any pixel
/// changes face (or, through `fixed`, any other discrete state) between the two sides.
fn finite_differences(
    mesh: &TriMesh,
    base: &Fragments,
    step: f64,
    loss: impl Fn(&TriMesh, &Fragments) -> f64,
    fixed: impl Fn(&TriMesh, &Fragments) -> Vec<i64>,
) -> Vec<DVec3> {
    let cam = camera();
    let base_state = fixed(mesh, base);
    let mut grad = vec![DVec3::ZERO; mesh.vertices.len()];
    for (v, g) in grad.iter_mut().enumerate() {
        for k in 0..3 {
            let mut side = [0.0; 2];
            for (s, sign) in [1.0, -1.0].into_iter().enumerate() {
                let mut m = mesh.clone();
                m.vertices[v][k] += sign * step;
                let frags = rasterize(&m, &cam).unwrap();
                let changed: Vec<(usize, u32, u32)> = (0..frags.len())
                    .filter(|&p| frags.face_ids()[p] != base.face_ids()[p])
                    .map(|p| (p, base.face_ids()[p], frags.face_ids()[p]))
                    .collect();
                assert!(changed.is_empty(), "vertex {v} coord {k}: pixels changed face: {changed:?}");
                assert!(fixed(&m, &frags) == base_state, "vertex {v} coord {k}: a texel cell changed");
                side[s] = loss(&m, &frags);
            }
            g[k] = (side[0] - side[1]) / (2.0 * step);
        }
    }
    grad
}

fn no_state(_: &TriMesh, _: &Fragments) -> Vec<i64> {
    Vec::new()
}

fn random_upstream(n: usize, seed: u64) -> (Vec<f64>, Vec<[f64; 3]>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let g = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let rgb = (0..n)
        .map(|_| [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)])
        .collect();
    (g, rgb)
}

#[test]
fn depth_backward_matches_finite_differences() {
    let cam = camera();
    for seed in 0..3 {
        let mesh = random_scene(seed);
        let frags = rasterize(&mesh, &cam).unwrap();
        assert!(frags.covered_pixels() > 48 * 40 * 9 / 10);
        let (g, _) = random_upstream(frags.len(), 100 + seed);
        let analytic = frags.backward_depth(&mesh, &cam, &g).unwrap();
        let loss = |_: &TriMesh, f: &Fragments| f.depth().iter().zip(&g).map(|(d, g)| d * g).sum::<f64>();
        let fd = finite_differences(&mesh, &frags, STEP_M, loss, no_state);
        let err = max_relative_error(&analytic, &fd);
        assert!(err < TOLERANCE, "seed {seed}: max relative error {err:e}");
        // The occluded part of the back grid gets no gradient, the quad does.
        let quad = mesh.vertices.len() - 4..mesh.vertices.len();
        assert!(analytic[quad].iter().all(|v| v.length() > 0.0));
    }
}

#[test]
fn depth_backward_is_the_same_for_parallel_fragments() {
    let cam = camera();
    let mesh = random_scene(9);
    let (g, _) = random_upstream(48 * 40, 9);
    let serial = rasterize(&mesh, &cam).unwrap().backward_depth(&mesh, &cam, &g).unwrap();
    let opts = RasterOptions { parallel: true, ..Default::default() };
    let parallel = rasterize_with(&mesh, &cam, &opts).unwrap().backward_depth(&mesh, &cam, &g).unwrap();
    assert_eq!(serial, parallel);
}

#[test]
fn vertex_colour_backward_matches_finite_differences() {
    let cam = camera();
    for seed in 0..3 {
        let mesh = random_scene(10 + seed);
        let frags = rasterize(&mesh, &cam).unwrap();
        let (_, grad_rgb) = random_upstream(frags.len(), 200 + seed);
        let analytic = frags.backward_colors(&mesh, &cam, &grad_rgb).unwrap();
        let loss = |m: &TriMesh, f: &Fragments| {
            let rgb = f.shade_vertex_colors_f64(m, &cam).unwrap();
            rgb.iter().zip(&grad_rgb).map(|(c, g)| c[0] * g[0] + c[1] * g[1] + c[2] * g[2]).sum::<f64>()
        };
        let fd = finite_differences(&mesh, &frags, STEP_M, loss, no_state);
        let err = max_relative_error(&analytic, &fd);
        assert!(err < TOLERANCE, "seed {seed}: max relative error {err:e}");
    }
}

#[test]
fn texture_backward_matches_finite_differences() {
    let cam = camera();
    for seed in 0..3 {
        let mesh = random_scene(20 + seed);
        let tex = random_texture(seed);
        let frags = rasterize(&mesh, &cam).unwrap();
        let (_, grad_rgb) = random_upstream(frags.len(), 300 + seed);
        let analytic = frags.backward_texture(&mesh, &cam, &tex, &grad_rgb).unwrap();
        let loss = |m: &TriMesh, f: &Fragments| {
            let rgb = f.shade_texture_f64(m, &cam, &tex).unwrap();
            rgb.iter().zip(&grad_rgb).map(|(c, g)| c[0] * g[0] + c[1] * g[1] + c[2] * g[2]).sum::<f64>()
        };
        // Bilinear sampling has kinks on texel-centre lines: check that no pixel's UV crosses one.
        // The UVs are rendered as vertex colours (both are stored as f32, so they are the same values).
        let texel_cells = |m: &TriMesh, f: &Fragments| {
            let as_colors = TriMesh {
                colors: m.uvs.as_ref().map(|uv| uv.iter().map(|t| [t[0], t[1], 0.0]).collect()),
                ..m.clone()
            };
            let uv = f.shade_vertex_colors_f64(&as_colors, &cam).unwrap();
            uv.iter()
                .flat_map(|t| {
                    [(t[0] * tex.width as f64 - 0.5).floor() as i64, (t[1] * tex.height as f64 - 0.5).floor() as i64]
                })
                .collect()
        };
        let fd = finite_differences(&mesh, &frags, TEXTURE_STEP_M, loss, texel_cells);
        let err = max_relative_error(&analytic, &fd);
        assert!(err < TOLERANCE, "seed {seed}: max relative error {err:e}");
    }
}

#[test]
fn gradients_of_a_constant_colour_vanish() {
    // With one colour on every vertex the shaded image cannot change with the positions.
    let cam = camera();
    let mut mesh = random_scene(1);
    mesh.colors = Some(vec![[0.3, 0.6, 0.9]; mesh.vertices.len()]);
    let frags = rasterize(&mesh, &cam).unwrap();
    let (_, grad_rgb) = random_upstream(frags.len(), 1);
    let g = frags.backward_colors(&mesh, &cam, &grad_rgb).unwrap();
    assert!(g.iter().all(|v| v.length() < 1e-9), "{:?}", g.iter().map(|v| v.length()).fold(0.0, f64::max));
}
