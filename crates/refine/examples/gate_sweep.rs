//! The do-no-harm gate's parameters against a dataset split: per setting, the mean l2 of the initial,
//! refined and gated meshes and the share of keyframes more than 5 % worse than the initial mesh.
//!
//! `cargo run --release -p terramesh-refine --example gate_sweep -- DATA SPLIT DEPTH_SCALE [MODEL]`
//! (noisy 1000-point sparse depths; the bundled model by default).

use std::collections::HashMap;
use std::path::PathBuf;

use terramesh_data::Dataset;
use terramesh_init::{DepthMeasurement, Initializer};
use terramesh_mesh::GridMesh;
use terramesh_refine::checks::{CheckSummary, check_keyframe};
use terramesh_refine::tch::Device;
use terramesh_refine::{GateConfig, GateMode, RefineInput, Refiner};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 || args[0] == "--help" {
        eprintln!("usage: gate_sweep DATA SPLIT DEPTH_SCALE [MODEL]");
        return Ok(());
    }
    terramesh_refine::set_threads_from_cores();
    let model = args.get(3).map(PathBuf::from).unwrap_or_else(terramesh_refine::bundled_model);
    let refiner = Refiner::load(&model, Device::Cpu)?;
    let dataset = Dataset::open(std::path::Path::new(&args[0]), args[2].parse()?)?;
    let grid = refiner.config().grid;
    let mut inits: HashMap<[u64; 4], Initializer> = HashMap::new();
    // Prepared once: (initial mesh, rgb, mask, measurements, depth, camera).
    let mut frames = Vec::new();
    for seq in dataset.sequences(&args[1])? {
        for id in seq.frame_ids()? {
            let Ok(s) = seq.sample(&id, 1000, true) else { continue };
            if s.sparse.len() < 10 {
                continue;
            }
            let c = s.camera;
            let key = [c.fx.to_bits(), c.cx.to_bits(), c.width as u64, c.height as u64];
            let init = match inits.entry(key) {
                std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::hash_map::Entry::Vacant(e) => e.insert(Initializer::new(GridMesh::new(grid, c.width, c.height)?, c)?),
            };
            let meas: Vec<DepthMeasurement> = s.sparse.points.iter().map(|p| DepthMeasurement::new(p.uv().x, p.uv().y, p.depth_m)).collect();
            let initial = init.initialize(&meas, &refiner.config().initialiser.config())?.mesh;
            frames.push((s, meas, initial));
        }
    }
    println!("{} keyframes", frames.len());
    let base = GateConfig::default();
    let mut settings = vec![("default".to_string(), base)];
    for t in [0.1, 0.25, 0.5, 1.0, 2.0] {
        settings.push((format!("tolerance {t}"), GateConfig { tolerance: t, ..base }));
    }
    for r in [1.0, 3.0] {
        settings.push((format!("radius {r}"), GateConfig { radius_cells: r, ..base }));
    }
    settings.push(("cap 3, slope 0.2".into(), GateConfig { cap: 3.0, tail_slope: 0.2, ..base }));
    settings.push(("min points 8".into(), GateConfig { min_points: 8, ..base }));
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
    Ok(())
}
