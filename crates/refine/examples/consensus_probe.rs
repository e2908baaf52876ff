//! The mirror consensus (`terramesh_refine::consensus`) against a dataset split: per keyframe the refiner
//! runs on the keyframe and on its mirror image in one batch ([`Refiner::refine_gated`]); prints the mean l2
//! of the initial mesh, the refiner's own mesh, the mirrored run mirrored back, their consensus, and the
//! gated meshes with and without the consensus (keyframes more than 5 % worse than their initial mesh in
//! brackets); then whether the two runs' disagreement at a vertex, relative to its move, flags the moves
//! that took the vertex away from the truth (the share harmful among the most and the least disputed moves,
//! against the base rate), and per keyframe the rank correlation of the relative disagreement with refined /
//! initial l2.
//!
//! `cargo run --release -p terramesh-refine --example consensus_probe -- DATA SPLIT DEPTH_SCALE [exact]`
//! (1000-point sparse depths, noisy unless `exact`; the bundled model).
use terramesh_mesh::{GridMesh, TriMesh};
use terramesh_refine::tch::Device;
use terramesh_refine::{ConsensusConfig, RefineInput, Refiner};

#[path = "common/keyframes.rs"]
mod keyframes;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 || args[0] == "--help" {
        eprintln!("usage: consensus_probe DATA SPLIT DEPTH_SCALE [exact]");
        return Ok(());
    }
    let noisy = args.get(3).map(String::as_str) != Some("exact");
    terramesh_refine::set_threads_from_cores();
    let refiner = Refiner::load(&terramesh_refine::bundled_model(), Device::Cpu)?;
    let plain = Refiner::load(&terramesh_refine::bundled_model(), Device::Cpu)?.with_consensus(ConsensusConfig::off())?;
    let grid = refiner.config().grid;
    // Sums of l2 (and counts of harmed keyframes) per mesh: init, refined, mirrored, consensus, gated
    // consensus, gated plain.
    let names = ["initial", "refined", "mirrored run", "consensus", "gated, consensus", "gated, no consensus"];
    let mut sums = [0.0; 6];
    let mut harmed = [0usize; 6];
    let mut frames = 0usize;
    let mut per_vertex: Vec<(f64, bool)> = Vec::new();
    let mut per_kf: Vec<(f64, f64)> = Vec::new();
    for keyframes::Keyframe { sample: s, sparse: meas, initial } in keyframes::keyframes(&refiner, std::path::Path::new(&args[0]), &args[1], args[2].parse()?, noisy)? {
        {
            let c = s.camera;
            let mask = s.sparse.mask();
            let input = RefineInput { camera: &c, rgb: &s.rgb.pixels, initial: &initial, sparse_mask: &mask, sparse: &meas };
            let gated = refiner.refine_gated(&input)?;
            let both = gated.consensus.as_ref().expect("the default refiner runs the consensus");
            let (mirrored, consensus, report) = (&both.mirrored, &both.mesh, &both.report);
            let gated_plain = plain.refine_gated(&input)?.mesh;
            let refined = gated.refined.mesh();
            let meshes: [&TriMesh; 6] = [&initial, refined, mirrored, consensus, &gated.mesh, &gated_plain];
            let l2 = |m: &TriMesh| terramesh_loss::l2(m, &c, &s.depth.depth_m).map(|l| l.value).unwrap_or(f64::NAN);
            let l: Vec<f64> = meshes.iter().map(|m| l2(m)).collect();
            for k in 0..6 {
                sums[k] += l[k];
                harmed[k] += usize::from(l[k] > 1.05 * l[0]);
            }
            frames += 1;
            let g = GridMesh::new(grid, c.width, c.height)?;
            let (w, h) = (c.width as usize, c.height as usize);
            for i in 0..grid * grid {
                let uv = g.vertex_uv(i);
                let (col, row) = ((uv.x.max(0.0) as usize).min(w - 1), (uv.y.max(0.0) as usize).min(h - 1));
                let truth = s.depth.depth_m[row * w + col];
                let (z0, zr) = (initial.vertices[i].z, refined.vertices[i].z);
                if truth <= 0.0 || ((z0 - truth).abs() - (zr - truth).abs()).abs() < 0.05 {
                    continue;
                }
                let disagreement = (zr - mirrored.vertices[i].z).abs();
                per_vertex.push((disagreement / (zr - z0).abs().max(1e-3), (zr - truth).abs() > (z0 - truth).abs()));
            }
            per_kf.push((report.relative_disagreement(), l[1] / l[0]));
        }
    }
    let n = frames.max(1) as f64;
    println!("{frames} keyframes, {} sparse depths", if noisy { "noisy" } else { "exact" });
    for k in 0..6 {
        println!("{:>22}: l2 {:.3} m ({} harmed)", names[k], sums[k] / n, harmed[k]);
    }
    per_vertex.sort_by(|a, b| b.0.total_cmp(&a.0));
    let base = per_vertex.iter().filter(|p| p.1).count() as f64 / per_vertex.len().max(1) as f64;
    for q in [0.1, 0.2, 0.5] {
        let k = ((q * per_vertex.len() as f64) as usize).max(1);
        let share = |v: &[(f64, bool)]| v.iter().filter(|p| p.1).count() as f64 / v.len().max(1) as f64;
        println!(
            "relative disagreement: the {:.0} % most disputed moves harmful {:.0} %, the {:.0} % least {:.0} % (all moves {:.0} %)",
            100.0 * q,
            100.0 * share(&per_vertex[..k.min(per_vertex.len())]),
            100.0 * q,
            100.0 * share(&per_vertex[per_vertex.len().saturating_sub(k)..]),
            100.0 * base
        );
    }
    let rank = |v: Vec<f64>| {
        let mut idx: Vec<usize> = (0..v.len()).collect();
        idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
        let mut r = vec![0.0; v.len()];
        for (k, &i) in idx.iter().enumerate() {
            r[i] = k as f64;
        }
        r
    };
    let (ra, rb) = (rank(per_kf.iter().map(|p| p.0).collect()), rank(per_kf.iter().map(|p| p.1).collect()));
    let m = (per_kf.len() as f64 - 1.0) / 2.0;
    let cov: f64 = ra.iter().zip(&rb).map(|(a, b)| (a - m) * (b - m)).sum();
    let var: f64 = ra.iter().map(|a| (a - m).powi(2)).sum();
    println!("keyframes: Spearman(relative disagreement, refined / initial l2) = {:.2}", cov / var.max(1e-12));
    Ok(())
}
