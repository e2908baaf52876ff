//! The do-no-harm gate with and without an allowance for the initial fit's advantage at its own sparse
//! depths ([`terramesh_refine::GateConfig::fit_allowance`]), on a dataset split at a chosen sparse-depth
//! count, noisy or exact: per setting the mean l2 of the gated mesh, the offsets kept, the keyframes
//! harmed (gated l2 more than 5 % above the initial mesh's), and the same for another keyframe's offsets
//! transplanted (offsets that do not fit the keyframe: what the gate must stop). The refiner's mesh is
//! judged as shipped (with the mirror consensus), the transplanted offsets are the previous keyframe's
//! refiner offsets (as `terramesh bench` transplants them). A first table gives, per keyframe, the fit's
//! effective number of parameters p, its advantage a (none included) and the keyframe decision's cost
//! increase for the grid at the ground truth (the oracle), the refiner's mesh and the transplanted one;
//! the second the oracle's gated l2 too (a gate should keep the truth).
//!
//! `cargo run --release -p terramesh-refine --example gate_dof -- DATA SPLIT DEPTH_SCALE POINTS noisy|exact [MODEL]`

use std::collections::HashMap;
use std::path::PathBuf;

use terramesh_data::Dataset;
use terramesh_init::{DepthMeasurement, Initializer};
use terramesh_mesh::{GridMesh, TriMesh};
use terramesh_refine::checks::probes;
use terramesh_refine::gate::gate_fitted;
use terramesh_refine::tch::Device;
use terramesh_refine::{GateConfig, RefineInput, Refiner, consensus};

struct Frame {
    camera: terramesh_mesh::Camera,
    depth: Vec<f64>,
    sparse: Vec<DepthMeasurement>,
    initial: TriMesh,
    fit_dof: f64,
    judged: TriMesh,
    raw: TriMesh,
    oracle: TriMesh,
}

fn l2(mesh: &TriMesh, f: &Frame) -> f64 {
    terramesh_loss::l2(mesh, &f.camera, &f.depth).map(|l| l.value).unwrap_or(f64::NAN)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 5 || args[0] == "--help" {
        eprintln!("usage: gate_dof DATA SPLIT DEPTH_SCALE POINTS noisy|exact [MODEL]");
        return Ok(());
    }
    terramesh_refine::set_threads_from_cores();
    let model = args.get(5).map(PathBuf::from).unwrap_or_else(terramesh_refine::bundled_model);
    let refiner = Refiner::load(&model, Device::Cpu)?;
    let grid = refiner.config().grid;
    let init_config = refiner.config().initialiser.config();
    let (points, noisy): (usize, bool) = (args[3].parse()?, args[4] == "noisy");
    let dataset = Dataset::open(&args[0], args[2].parse()?)?;
    let mut inits: HashMap<(u32, u32, u64), Initializer> = HashMap::new();
    let mut frames = Vec::new();
    for seq in dataset.sequences(&args[1])? {
        for id in seq.frame_ids()? {
            let Ok(sparse) = seq.read_sparse(&id, points, noisy) else { continue };
            let camera = seq.read_cams(&id)?.camera;
            let sparse: Vec<DepthMeasurement> = sparse.points.iter().map(|p| DepthMeasurement::new(p.uv().x, p.uv().y, p.depth_m)).collect();
            if sparse.len() < 10 {
                continue;
            }
            let key = (camera.width, camera.height, camera.fx.to_bits());
            let init = match inits.entry(key) {
                std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::hash_map::Entry::Vacant(e) => e.insert(Initializer::new(GridMesh::new(grid, camera.width, camera.height)?, camera)?),
            };
            let fit = init.initialize_with_dof(&sparse, &init_config, terramesh_refine::DOF_PROBES)?;
            let depth = seq.read_depth(&id)?.depth_m;
            let rgb = seq.read_image(&id)?;
            let mut mask = vec![false; (camera.width * camera.height) as usize];
            for m in &sparse {
                let (c, r) = (m.u.floor() as usize, m.v.floor() as usize);
                if c < camera.width as usize && r < camera.height as usize {
                    mask[r * camera.width as usize + c] = true;
                }
            }
            let input = RefineInput { camera: &camera, rgb: &rgb.pixels, initial: &fit.mesh, sparse_mask: &mask, sparse: &sparse };
            let (refined, cons) = refiner.refine_with_consensus(&input, &init_config)?;
            let judged = consensus::judged(&refined, cons.as_ref()).clone();
            let raw = refined.mesh().clone();
            let oracle = probes::oracle(&fit.mesh, &camera, grid, &depth)?;
            frames.push(Frame { camera, depth, sparse, fit_dof: fit.diagnostics.effective_dof.unwrap_or(f64::NAN), initial: fit.mesh, judged, raw, oracle });
        }
    }
    println!("{} keyframes, {points} {} sparse depths", frames.len(), if noisy { "noisy" } else { "exact" });
    let transplants: Vec<Option<TriMesh>> = (0..frames.len())
        .map(|k| {
            (k > 0 && frames[k - 1].initial.vertices.len() == frames[k].initial.vertices.len())
                .then(|| probes::transplanted(&frames[k].initial, &frames[k - 1].initial, &frames[k - 1].raw).ok())
                .flatten()
        })
        .collect();
    let one = GateConfig { fit_advantage_included: 0.0, ..GateConfig::default() };
    println!("| keyframe | n | p | p / n | sigma % | allowance | d oracle | d refined | d transplanted | l2 init | refined | oracle |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (k, f) in frames.iter().enumerate() {
        let d = |m: &TriMesh| -> Result<(f64, f64, f64), Box<dyn std::error::Error>> {
            let (_, r) = gate_fitted(&f.initial, m, &f.camera, grid, &f.sparse, Some(f.fit_dof), &one)?;
            Ok((r.cost_refined - r.cost_initial, r.allowance, r.sigma))
        };
        let (d_o, a, sigma) = d(&f.oracle)?;
        let (d_r, _, _) = d(&f.judged)?;
        let d_t = match &transplants[k] {
            Some(t) => d(t)?.0,
            None => f64::NAN,
        };
        println!(
            "| {k} | {} | {:.0} | {:.2} | {:.2} | {a:.3} | {d_o:.3} | {d_r:.3} | {d_t:.3} | {:.3} | {:.3} | {:.3} |",
            f.sparse.len(),
            f.fit_dof,
            f.fit_dof / f.sparse.len() as f64,
            100.0 * sigma,
            l2(&f.initial, f),
            l2(&f.judged, f),
            l2(&f.oracle, f)
        );
    }
    let base = GateConfig::default();
    let mut settings: Vec<(String, GateConfig)> = vec![
        ("off".into(), GateConfig::off()),
        ("no allowance (the earlier default)".into(), GateConfig { fit_allowance: 0.0, ..base }),
        ("default".into(), base),
        ("full allowance (none included)".into(), GateConfig { fit_advantage_included: 0.0, ..base }),
    ];
    // The grid the default was chosen from: the advantage the tolerances include, and the keyframe's
    // tolerance.
    for a0 in [0.1, 0.15, 0.2, 0.25] {
        for kt in [0.3, 0.35] {
            settings.push((format!("allowance beyond {a0}, keyframe {kt}"), GateConfig { fit_advantage_included: a0, keyframe_share: kt / base.tolerance, ..base }));
        }
    }
    // The per-vertex tolerance (the keyframe's kept at 0.35).
    for t in [1.5, 2.0, 3.0] {
        settings.push((format!("per vertex {t}"), GateConfig { tolerance: t, keyframe_share: 0.35 / t, ..base }));
    }
    // Which decision holds the refiner back: the keyframe's alone, the per-vertex one alone.
    settings.push(("keyframe decision alone (global)".into(), GateConfig { mode: terramesh_refine::GateMode::Global, ..base }));
    settings.push(("per-vertex decision alone".into(), GateConfig { keyframe_share: 1e3, ..base }));
    // The noise scale's floor (relative inverse depth), which decides with exact sparse depths.
    for floor in [2e-3, 3e-3, 5e-3] {
        settings.push((format!("sigma floor {floor}"), GateConfig { sigma_floor: floor, ..base }));
    }
    println!();
    println!("| setting | initial | gated | kept | harmed | transplanted gated | transplanted harmed | oracle gated | oracle kept |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for (name, cfg) in &settings {
        let (mut init, mut gated, mut kept, mut harmed) = (0.0, 0.0, 0.0, 0usize);
        let (mut t_sum, mut t_harmed, mut t_n) = (0.0, 0usize, 0usize);
        let (mut o_sum, mut o_kept) = (0.0, 0.0);
        for (k, f) in frames.iter().enumerate() {
            let li = l2(&f.initial, f);
            let (m, r) = gate_fitted(&f.initial, &f.judged, &f.camera, grid, &f.sparse, Some(f.fit_dof), cfg)?;
            let lg = l2(&m, f);
            init += li;
            gated += lg;
            kept += r.mean_weight();
            harmed += (lg > 1.05 * li) as usize;
            let (m, r) = gate_fitted(&f.initial, &f.oracle, &f.camera, grid, &f.sparse, Some(f.fit_dof), cfg)?;
            o_sum += l2(&m, f);
            o_kept += r.mean_weight();
            if let Some(t) = &transplants[k] {
                let (m, _) = gate_fitted(&f.initial, t, &f.camera, grid, &f.sparse, Some(f.fit_dof), cfg)?;
                let lt = l2(&m, f);
                t_sum += lt;
                t_n += 1;
                t_harmed += (lt > 1.05 * li) as usize;
            }
        }
        let n = frames.len() as f64;
        println!(
            "| {name} | {:.3} | {:.3} | {:.0} % | {:.1} % | {:.3} | {:.1} % | {:.3} | {:.0} % |",
            init / n,
            gated / n,
            100.0 * kept / n,
            100.0 * harmed as f64 / n,
            t_sum / t_n.max(1) as f64,
            100.0 * t_harmed as f64 / t_n.max(1) as f64,
            o_sum / n,
            100.0 * o_kept / n
        );
    }
    Ok(())
}
