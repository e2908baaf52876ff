//! The do-no-harm gate's parameters against a dataset split: per setting, the mean l2 of the initial,
//! refined and gated meshes and the share of keyframes more than 5 % worse than the initial mesh. The
//! gate judges the refiner's own mesh here (one forward, no mirror consensus: `--consensus off`;
//! `examples/consensus_probe.rs` measures the two together).
//!
//! A second table gates refinements of known quality (`checks::probes`): the oracle (the grid at the
//! ground truth), the refiner's offsets negated and another keyframe's offsets transplanted, and says of
//! the refiner's vertex moves (those changing the vertex's depth error by 5 cm or more) how many the gate
//! rejects (weight < 0.5) and how many of those moved away from the truth: a gate that can tell a right
//! move from a wrong one rejects harmful moves more often than their base rate.
//!
//! `cargo run --release -p terramesh-refine --example gate_sweep -- DATA SPLIT DEPTH_SCALE [MODEL]`
//! (noisy 1000-point sparse depths; the bundled model by default).

use std::path::PathBuf;

use terramesh_mesh::TriMesh;
use terramesh_refine::checks::{CheckSummary, check_keyframe, probes};
use terramesh_refine::tch::Device;
use terramesh_refine::{GateConfig, GateMode, RefineInput, Refiner};

#[path = "common/keyframes.rs"]
mod keyframes;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 || args[0] == "--help" {
        eprintln!("usage: gate_sweep DATA SPLIT DEPTH_SCALE [MODEL]");
        return Ok(());
    }
    terramesh_refine::set_threads_from_cores();
    let model = args.get(3).map(PathBuf::from).unwrap_or_else(terramesh_refine::bundled_model);
    let refiner = Refiner::load(&model, Device::Cpu)?;
    let grid = refiner.config().grid;
    // Prepared once: (sample, measurements, initial mesh).
    let frames: Vec<_> = keyframes::keyframes(&refiner, std::path::Path::new(&args[0]), &args[1], args[2].parse()?, true)?
        .into_iter()
        .map(|k| (k.sample, k.sparse, k.initial))
        .collect();
    println!("{} keyframes", frames.len());
    // The refiner's own mesh (no gate) and the oracle, once per keyframe.
    let mut refined = Vec::new();
    let mut oracles = Vec::new();
    for (s, meas, initial) in &frames {
        let mask = s.sparse.mask();
        let input = RefineInput { camera: &s.camera, rgb: &s.rgb.pixels, initial, sparse_mask: &mask, sparse: meas };
        refined.push(refiner.refine(&input)?.mesh().clone());
        oracles.push(probes::oracle(initial, &s.camera, grid, &s.depth.depth_m)?);
    }
    let base = GateConfig::default();
    let mut settings = vec![("default".to_string(), base), ("no allowance for the fit's advantage".to_string(), GateConfig { fit_allowance: 0.0, ..base })];
    for t in [0.1, 0.25, 0.5, 1.0, 2.0] {
        settings.push((format!("tolerance {t}"), GateConfig { tolerance: t, ..base }));
    }
    for k in [0.25, 0.5] {
        settings.push((format!("keyframe share {k}"), GateConfig { keyframe_share: k, ..base }));
    }
    // The grid the default was chosen from: per-vertex t and the keyframe's tolerance (share x t).
    for t in [0.5, 0.75, 1.0] {
        for kt in [0.35, 0.5, 0.75] {
            settings.push((format!("per vertex {t}, keyframe {kt}"), GateConfig { tolerance: t, keyframe_share: kt / t, ..base }));
        }
    }
    settings.push(("per vertex only, tolerance 0.5 (the earlier default)".into(), GateConfig { keyframe_share: 1e3, tolerance: 0.5, ..base }));
    settings.push(("per vertex only, tolerance 1".into(), GateConfig { keyframe_share: 1e3, ..base }));
    for r in [1.0, 3.0] {
        settings.push((format!("radius {r}"), GateConfig { radius_cells: r, ..base }));
    }
    settings.push(("cap 3, slope 0.2".into(), GateConfig { cap: 3.0, tail_slope: 0.2, ..base }));
    settings.push(("min points 8".into(), GateConfig { min_points: 8, ..base }));
    // The initial fits' effective numbers of parameters, for the gate's allowance.
    let mut fit_dofs = Vec::new();
    for (s, meas, initial) in &frames {
        let mask = s.sparse.mask();
        let input = RefineInput { camera: &s.camera, rgb: &s.rgb.pixels, initial, sparse_mask: &mask, sparse: meas };
        fit_dofs.push(refiner.fit_dof(&input, &refiner.config().initialiser.config())?);
    }
    let probe_rows = probe_table(&frames, &refined, &oracles, &fit_dofs, grid, &settings)?;
    println!("| setting | initial | refined | gated | global | kept | harmed refined / gated / global |");
    println!("|---|---|---|---|---|---|---|");
    for (name, cfg) in settings {
        let mut checks = Vec::new();
        for (s, meas, initial) in &frames {
            let mask = s.sparse.mask();
            let input = RefineInput { camera: &s.camera, rgb: &s.rgb.pixels, initial, sparse_mask: &mask, sparse: meas };
            checks.push(check_keyframe(&refiner, &input, &s.depth.depth_m, &GateConfig { mode: GateMode::PerVertex, ..cfg })?);
        }
        let m = CheckSummary::of(&checks);
        println!(
            "| {name} | {:.3} | {:.3} | {:.3} | {:.3} | {:.0} % | {:.0} % / {:.0} % / {:.0} % |",
            m.initial, m.refined, m.gated, m.gated_global, 100.0 * m.kept, 100.0 * m.harmed, 100.0 * m.harmed_gated, 100.0 * m.harmed_gated_global
        );
    }
    println!();
    println!("Probes, gated per vertex (the global rows: per keyframe): mean l2 (share of the offsets kept, keyframes harmed); the refiner's vertex moves the gate rejects, and the share of those that were harmful");
    println!("| setting | oracle | negated | transplanted | refiner: moves rejected | harmful among rejected (all moves) |");
    println!("|---|---|---|---|---|---|");
    for row in probe_rows {
        println!("{row}");
    }
    Ok(())
}

type Frame = (terramesh_data::Sample, Vec<terramesh_init::DepthMeasurement>, TriMesh);

/// One line per setting (and one ungated) of the probe table.
fn probe_table(
    frames: &[Frame],
    refined: &[TriMesh],
    oracles: &[TriMesh],
    fit_dofs: &[Option<f64>],
    grid: usize,
    settings: &[(String, GateConfig)],
) -> Result<Vec<String>, Box<dyn std::error::Error>> {
    let n = frames.len();
    let l2 = |m: &TriMesh, s: &terramesh_data::Sample| terramesh_loss::l2(m, &s.camera, &s.depth.depth_m).map(|l| l.value).unwrap_or(f64::NAN);
    let mut probe_meshes = Vec::new();
    for k in 0..n {
        let o = (k + 1) % n;
        probe_meshes.push([
            oracles[k].clone(),
            probes::negated(&frames[k].2, &refined[k])?,
            probes::transplanted(&frames[k].2, &frames[o].2, &refined[o])?,
        ]);
    }
    let mut rows = Vec::new();
    let mut configs: Vec<(String, Option<GateConfig>)> = vec![("off".into(), None)];
    configs.extend(settings.iter().map(|(name, c)| (name.clone(), Some(GateConfig { mode: GateMode::PerVertex, ..*c }))));
    configs.push(("global (default)".into(), Some(GateConfig { mode: GateMode::Global, ..GateConfig::default() })));
    for (name, cfg) in configs {
        let mut cells = Vec::new();
        for p in [0usize, 1, 2] {
            let (mut sum, mut kept, mut harmed) = (0.0, 0.0, 0);
            for (k, (s, meas, initial)) in frames.iter().enumerate() {
                let (mesh, weight) = match cfg {
                    None => (probe_meshes[k][p].clone(), 1.0),
                    Some(c) => {
                        let (m, r) = terramesh_refine::gate::gate_fitted(initial, &probe_meshes[k][p], &s.camera, grid, meas, fit_dofs[k], &c)?;
                        (m, r.mean_weight())
                    }
                };
                let (l, li) = (l2(&mesh, s), l2(initial, s));
                sum += l;
                kept += weight;
                harmed += usize::from(l > 1.05 * li);
            }
            cells.push(format!("{:.3} ({:.0} %, {harmed})", sum / n as f64, 100.0 * kept / n as f64));
        }
        // The refiner's vertex moves: rejected, and harmful.
        let (mut moves, mut harmful, mut rejected, mut harmful_rejected) = (0usize, 0usize, 0usize, 0usize);
        for (k, (s, meas, initial)) in frames.iter().enumerate() {
            let weights = match cfg {
                None => vec![1.0; initial.vertices.len()],
                Some(c) => terramesh_refine::gate::gate_fitted(initial, &refined[k], &s.camera, grid, meas, fit_dofs[k], &c)?.1.weights,
            };
            for (i, v) in initial.vertices.iter().enumerate() {
                // The truth at the vertex's pixel is the oracle's depth there (the initial one over holes).
                let zt = oracles[k].vertices[i].z;
                let (ei, er) = ((v.z - zt).abs(), (refined[k].vertices[i].z - zt).abs());
                if (ei - er).abs() < 0.05 {
                    continue;
                }
                moves += 1;
                let bad = er > ei;
                harmful += usize::from(bad);
                if weights[i] < 0.5 {
                    rejected += 1;
                    harmful_rejected += usize::from(bad);
                }
            }
        }
        let pct = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
        rows.push(format!(
            "| {name} | {} | {} | {} | {:.0} % | {:.0} % ({:.0} %) |",
            cells[0],
            cells[1],
            cells[2],
            pct(rejected, moves),
            pct(harmful_rejected, rejected),
            pct(harmful, moves)
        ));
    }
    Ok(rows)
}
