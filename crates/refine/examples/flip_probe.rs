//! A judge other than the sparse depths: the refiner run again on the keyframe mirrored left-right (image,
//! sparse depths, camera and initial mesh), its mesh mirrored back, and the two compared. Prints the l2
//! of the refiner, of the mirrored run and of their average (plain and gated), then whether the
//! disagreement of the two runs at a vertex, relative to the vertex's move, flags the moves that took the
//! vertex away from the truth (the share harmful among the most and the least disputed moves, against
//! the base rate), and per keyframe the rank correlation of the mean relative disagreement with refined /
//! initial l2. The keyframe is mirrored with the training augmentation's `Symmetry` and gets its own
//! initial mesh. The mirrored run is a slightly different problem, which inflates the disagreement a
//! little: the grid's quads keep their diagonals, which relative to the image run the other way, and the
//! grid's margins (-2 and +1 px) are not symmetric, so a vertex mirrored back sits 1 px from its twin.
//!
//! `cargo run --release -p terramesh-refine --example flip_probe -- DATA SPLIT DEPTH_SCALE`
//! (noisy 1000-point sparse depths; the bundled model).
use std::collections::HashMap;
use terramesh_data::Dataset;
use terramesh_init::{DepthMeasurement, Initializer};
use terramesh_mesh::{GridMesh, TriMesh};
use terramesh_refine::augment::Symmetry;
use terramesh_refine::tch::Device;
use terramesh_refine::{GateConfig, RefineInput, Refiner};

const MIRROR: Symmetry = Symmetry { mirror: true, quarter_turns: 0 };

/// A mesh of the mirrored keyframe's `n x n` grid back in the keyframe's frame: vertex (r, c) of the
/// mirrored grid is vertex (r, n - 1 - c) of the keyframe's, its point mirrored back (an involution).
fn mirrored_back(m: &TriMesh, n: usize) -> Result<TriMesh, Box<dyn std::error::Error>> {
    let v = (0..n * n).map(|i| MIRROR.point(m.vertices[(i / n) * n + (n - 1 - i % n)])).collect();
    Ok(TriMesh::new(v, m.faces.clone())?)
}

fn measurements(s: &terramesh_data::Sample) -> Vec<DepthMeasurement> {
    s.sparse.points.iter().map(|p| DepthMeasurement::new(p.uv().x, p.uv().y, p.depth_m)).collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    terramesh_refine::set_threads_from_cores();
    let refiner = Refiner::load(&terramesh_refine::bundled_model(), Device::Cpu)?;
    let dataset = Dataset::open(std::path::Path::new(&args[0]), args[2].parse()?)?;
    let grid = refiner.config().grid;
    let mut inits: HashMap<[u64; 4], Initializer> = HashMap::new();
    let (mut l_init, mut l_ref, mut l_avg, mut l_flip, mut l_gated, mut l_avg_gated, mut nf) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let mut per_vertex: Vec<(f64, bool)> = Vec::new();
    let mut per_kf: Vec<(f64, f64)> = Vec::new();
    for seq in dataset.sequences(&args[1])? {
        for id in seq.frame_ids()? {
            let Ok(s) = seq.sample(&id, 1000, true) else { continue };
            if s.sparse.len() < 10 { continue; }
            let c = s.camera;
            let g = GridMesh::new(grid, c.width, c.height)?;
            // The keyframe and its mirror image, each with its own initial mesh and refinement.
            let mut run = |s: &terramesh_data::Sample| -> Result<(Vec<DepthMeasurement>, TriMesh, TriMesh), Box<dyn std::error::Error>> {
                let k = s.camera;
                let key = [k.fx.to_bits(), k.cx.to_bits(), k.width as u64, k.height as u64];
                let init = match inits.entry(key) {
                    std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                    std::collections::hash_map::Entry::Vacant(e) => e.insert(Initializer::new(GridMesh::new(grid, k.width, k.height)?, k)?),
                };
                let meas = measurements(s);
                let initial = init.initialize(&meas, &refiner.config().initialiser.config())?.mesh;
                let mask = s.sparse.mask();
                let input = RefineInput { camera: &k, rgb: &s.rgb.pixels, initial: &initial, sparse_mask: &mask, sparse: &meas };
                let refined = refiner.refine(&input)?.mesh().clone();
                Ok((meas, initial, refined))
            };
            let (meas, initial, refined) = run(&s)?;
            let (_, _, refined_m) = run(&MIRROR.sample(&s)?)?;
            let flipped_back = mirrored_back(&refined_m, grid)?;
            let (w, h) = (c.width as usize, c.height as usize);
            let avg = TriMesh::new(refined.vertices.iter().zip(&flipped_back.vertices).map(|(a, b)| (*a + *b) * 0.5).collect(), initial.faces.clone())?;
            let l2 = |m: &TriMesh| terramesh_loss::l2(m, &c, &s.depth.depth_m).map(|l| l.value).unwrap_or(f64::NAN);
            let gcfg = GateConfig::default();
            let gated = terramesh_refine::gate::gate(&initial, &refined, &c, grid, &meas, &gcfg)?.0;
            let avg_gated = terramesh_refine::gate::gate(&initial, &avg, &c, grid, &meas, &gcfg)?.0;
            let (li, lr) = (l2(&initial), l2(&refined));
            l_init += li; l_ref += lr; l_avg += l2(&avg); l_flip += l2(&flipped_back); l_gated += l2(&gated); l_avg_gated += l2(&avg_gated); nf += 1.0;
            let mut dis = 0.0; let mut mv = 0.0;
            for i in 0..grid * grid {
                let uv = g.vertex_uv(i);
                let (col, row) = ((uv.x as usize).min(w - 1), (uv.y as usize).min(h - 1));
                let zt = s.depth.depth_m[row * w + col];
                let d = (refined.vertices[i].z - flipped_back.vertices[i].z).abs();
                let m = (refined.vertices[i].z - initial.vertices[i].z).abs();
                dis += d; mv += m;
                if zt <= 0.0 { continue; }
                let (ei, er) = ((initial.vertices[i].z - zt).abs(), (refined.vertices[i].z - zt).abs());
                if (ei - er).abs() < 0.05 { continue; }
                per_vertex.push((d / m.max(1e-3), er > ei));
            }
            per_kf.push((dis / mv.max(1e-9), lr / li));
        }
    }
    println!("{nf} kf: init {:.3} refined {:.3} flipped-back {:.3} average {:.3}; gated {:.3} average gated {:.3}", l_init / nf, l_ref / nf, l_flip / nf, l_avg / nf, l_gated / nf, l_avg_gated / nf);
    per_vertex.sort_by(|a, b| b.0.total_cmp(&a.0));
    let base = per_vertex.iter().filter(|p| p.1).count() as f64 / per_vertex.len() as f64;
    for q in [0.1, 0.2, 0.5] {
        let k = (q * per_vertex.len() as f64) as usize;
        let top = per_vertex[..k].iter().filter(|p| p.1).count() as f64 / k as f64;
        let bottom = per_vertex[per_vertex.len() - k..].iter().filter(|p| p.1).count() as f64 / k as f64;
        println!("relative disagreement: top {:.0} % of moves harmful {:.0} %, bottom {:.0} % harmful {:.0} % (base {:.0} %)", 100.0 * q, 100.0 * top, 100.0 * q, 100.0 * bottom, 100.0 * base);
    }
    // Keyframe level: rank correlation of disagreement with refined/init.
    let n = per_kf.len();
    let rank = |v: Vec<f64>| { let mut idx: Vec<usize> = (0..v.len()).collect(); idx.sort_by(|&a, &b| v[a].total_cmp(&v[b])); let mut r = vec![0.0; v.len()]; for (k, &i) in idx.iter().enumerate() { r[i] = k as f64; } r };
    let (ra, rb) = (rank(per_kf.iter().map(|p| p.0).collect()), rank(per_kf.iter().map(|p| p.1).collect()));
    let m = (n as f64 - 1.0) / 2.0;
    let cov: f64 = ra.iter().zip(&rb).map(|(a, b)| (a - m) * (b - m)).sum();
    let var: f64 = ra.iter().map(|a| (a - m).powi(2)).sum();
    println!("keyframes: Spearman(disagreement / move, refined / init) = {:.2}", cov / var);
    Ok(())
}
