//! `terramesh bench`: where TerraMesh stands, in one report. The paper's Table I on a dataset's test
//! split (every column of the paper plus ours, per camera model), the global map's DSM error per test
//! sequence, and per-stage timings measured in the same run as the references they replace (the
//! original dense least-squares solver and the paper's 100 Adam steps), written as `results.md`,
//! `results.json` and two PNG plots.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use terramesh_data::{Dataset, Sequence};
use terramesh_init::synthetic::{NoiseModel, SyntheticScene};
use terramesh_init::{DepthMeasurement, GradientDescentConfig, InitConfig, Initializer, gradient_descent_init, sd_tri};
use terramesh_loss::{L3Options, PointCloud, PseudoGtOptions};
use terramesh_map::{Fusion, Map, MapConfig};
use terramesh_mesh::io::write_atomic;
use terramesh_mesh::{Camera, GridMesh, Pose};
use terramesh_refine::tch::Device;
use terramesh_pipeline::{InitOptions, SharedRefiner};
use terramesh_refine::{ModelConfig, RefineInput, Refiner};
use terramesh_synth::dsm::Dsm;

use crate::figure::Canvas;
use crate::map_cmd::{DsmError, default_resolution, dsm_error};
use crate::methods::{Method, ModelArgs, Reconstructor, measurement_mask, measurements};
use crate::evaluate::median;
use crate::metrics::{EVAL_SEED, Target};

/// Options of `terramesh bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// Dataset root in the TerrainMesh_Data layout; its test split is scored (skip with --skip-accuracy
    /// and --skip-map to time only).
    #[arg(long, value_name = "DIR")]
    data: Option<PathBuf>,
    /// Folder of trained variants, one run folder each (`v576-rgb-rd`, `v576-rgb-rd-edt`, `v1024-rgb`,
    /// `v1024-rgb-rd-3d`, `v1024-rgb-rd`, `v1024-rgb-rd-edt`, each with `best.safetensors` / `best.json`,
    /// as `cargo xtask bench` trains them); a missing one leaves its column empty and says so.
    #[arg(long, value_name = "DIR")]
    models: Option<PathBuf>,
    /// Where results.md, results.json, l2-vs-points.png and timings.png go.
    #[arg(long, value_name = "DIR", default_value = "docs")]
    out: PathBuf,
    /// Split to score.
    #[arg(long, default_value = "test")]
    split: String,
    /// Sparse-depth counts N (the `Pcds_N` folders).
    #[arg(long, value_delimiter = ',', default_value = "500,1000,2000")]
    points: Vec<usize>,
    /// Score at most this many keyframes per sequence (0 = all).
    #[arg(long, default_value_t = 0)]
    max_frames: usize,
    /// Depth PNG scale; default: the dataset's manifest.json.
    #[arg(long, value_name = "S")]
    depth_scale: Option<f64>,
    /// Name of the preset the run used (recorded in the report).
    #[arg(long, default_value = "custom")]
    preset: String,
    /// Seconds this run spent before `terramesh bench` started (data generation, training), added to the
    /// reported wall time.
    #[arg(long, default_value_t = 0.0)]
    elapsed_before_secs: f64,
    /// criterion's output folder (`target/criterion`): collect every benchmark's median into the report.
    #[arg(long, value_name = "DIR")]
    criterion: Option<PathBuf>,
    /// Skip Table I.
    #[arg(long)]
    skip_accuracy: bool,
    /// Skip the global-map rows.
    #[arg(long)]
    skip_map: bool,
    /// Skip the timings.
    #[arg(long)]
    skip_timing: bool,
    /// Skip the refiner checks (do-no-harm shares with and without the gate; the image-use check with
    /// the right, a black and a mirrored image).
    #[arg(long)]
    skip_refiner_checks: bool,
    /// Refiner checks on keyframes that lost a roof: first remove the sparse depths on one raised
    /// surface per keyframe (found in the ground truth, drawn from a seed per keyframe), as real SfM
    /// loses glass and untextured roofs, and score only the keyframes where one was found. Does the
    /// model lift a roof the sparse depths say nothing of, as the initial mesh cannot?
    #[arg(long)]
    drop_roofs: bool,
    /// Seconds to spend on each timed stage (at least 5 runs each).
    #[arg(long, default_value_t = 1.0)]
    stage_secs: f64,
    #[command(flatten)]
    model: ModelArgs,
}

/// The trained variants of the paper's Table I (run-folder name, vertices, label).
pub const VARIANTS: [(&str, usize, &str); 6] = [
    ("v576-rgb-rd", 24, "RGB+RD (3D+2D)"),
    ("v576-rgb-rd-edt", 24, "RGB+RD+EDT (3D+2D)"),
    ("v1024-rgb", 32, "RGB (3D+2D)"),
    ("v1024-rgb-rd-3d", 32, "RGB+RD (3D)"),
    ("v1024-rgb-rd", 32, "RGB+RD (3D+2D)"),
    ("v1024-rgb-rd-edt", 32, "RGB+RD+EDT (3D+2D)"),
];

/// How a column builds its meshes.
enum Kind {
    Sdtri,
    Init { method: Method, grid: usize },
    Refine(SharedRefiner),
}

/// One column of Table I.
struct Column {
    key: String,
    group: &'static str,
    label: String,
    kind: Kind,
}

impl Column {
    /// The heading the tables and plots print: group and label, e.g. `1024 v: RGB (3D+2D)`.
    fn title(&self) -> String {
        format!("{} {}", self.group, self.label).trim().to_string()
    }
}

/// One score of Table I.
#[derive(Clone, Debug, Serialize)]
struct Score {
    camera: String,
    method: String,
    points: usize,
    noisy: bool,
    keyframes: usize,
    /// Mean number of sparse depths the keyframes actually have in `Pcds_N` (SfM may track fewer than N).
    points_mean: f64,
    l2: f64,
    l3: f64,
    coverage: f64,
    millis_median: f64,
}

/// One global-map row.
#[derive(Clone, Debug, Serialize)]
struct MapRow {
    sequence: String,
    method: String,
    noisy: bool,
    keyframes: usize,
    refused: usize,
    resolution_m: f64,
    merged_mesh: DsmError,
    kalman: DsmError,
    robust: DsmError,
}

/// One timed stage.
#[derive(Clone, Debug, Serialize)]
struct Stage {
    key: String,
    what: String,
    median_ms: f64,
    p10_ms: f64,
    p90_ms: f64,
    runs: usize,
    budget_ms: Option<f64>,
}

/// `results.json`.
#[derive(Serialize)]
struct Results {
    preset: String,
    commit: Option<String>,
    machine: String,
    data: Option<String>,
    eval_seed: u64,
    wall_secs: f64,
    columns: Vec<(String, String)>,
    table1: Vec<Score>,
    map: Vec<MapRow>,
    timings: Vec<Stage>,
    refiner_checks: Option<RefinerChecks>,
    ratios: Vec<(String, f64)>,
    criterion: BTreeMap<String, f64>,
    notes: Vec<String>,
}

/// Runs `terramesh bench`.
pub fn run(a: BenchArgs) -> Result<()> {
    let started = Instant::now();
    terramesh_refine::set_threads_from_cores();
    let device = a.model.device()?;
    let mut notes = Vec::new();
    if a.max_frames > 0 && !(a.skip_accuracy && a.skip_map) {
        notes.push(format!("at most {} keyframes per test sequence scored (`--max-frames`), the first of each sequence", a.max_frames));
    }
    let ours = a.model.load()?;
    let dataset = match &a.data {
        Some(root) => {
            let scale = match a.depth_scale {
                Some(s) => s,
                None => crate::evaluate::manifest_depth_scale(root)?,
            };
            crate::check_scale(scale)?;
            Some(Dataset::open(root, scale)?)
        }
        None if a.skip_accuracy && a.skip_map => None,
        None => bail!("--data is needed for Table I and the map rows (or pass --skip-accuracy --skip-map)"),
    };
    let columns = if a.skip_accuracy && a.skip_map { Vec::new() } else { columns(&a, &ours, device, &mut notes)? };
    let table1 = match (&dataset, a.skip_accuracy) {
        (Some(d), false) => accuracy(d, &a, &columns, &mut notes)?,
        _ => Vec::new(),
    };
    let maps = match (&dataset, a.skip_map) {
        // A failure here must not cost the Table I already computed.
        (Some(d), false) => map_rows(d, &a, &columns).unwrap_or_else(|e| {
            notes.push(format!("the map rows failed: {e:#}"));
            Vec::new()
        }),
        _ => Vec::new(),
    };
    let refiner_checks = match (&dataset, a.skip_refiner_checks) {
        (Some(d), false) => Some(refiner_checks(d, &a, &ours)?),
        _ => None,
    };
    let timings = if a.skip_timing { Vec::new() } else { timings(&ours, a.stage_secs, &mut notes)? };
    let criterion = match &a.criterion {
        Some(dir) => collect_criterion(dir)?,
        None => BTreeMap::new(),
    };
    let results = Results {
        preset: a.preset.clone(),
        commit: git_commit(),
        machine: machine(),
        data: a.data.as_ref().map(|d| d.display().to_string()),
        eval_seed: EVAL_SEED,
        wall_secs: a.elapsed_before_secs + started.elapsed().as_secs_f64(),
        columns: columns.iter().map(|c| (c.key.clone(), c.title())).collect(),
        ratios: ratios(&timings),
        table1,
        map: maps,
        timings,
        refiner_checks,
        criterion,
        notes,
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let markdown = report(&results, &columns);
    write_atomic(&a.out.join("results.md"), markdown.as_bytes())?;
    write_atomic(&a.out.join("results.json"), serde_json::to_string_pretty(&results)?.as_bytes())?;
    if !results.table1.is_empty() {
        write_atomic(&a.out.join("l2-vs-points.png"), &plot_l2(&results, &columns)?)?;
    }
    if !results.timings.is_empty() {
        write_atomic(&a.out.join("timings.png"), &plot_timings(&results.timings)?)?;
    }
    print!("{markdown}");
    eprintln!("bench: wrote {}/results.{{md,json}} and the plots in {:.0} s", a.out.display(), started.elapsed().as_secs_f64());
    Ok(())
}

/// The paper's nine columns and our two: SD-tri; per grid, the original initialiser and the refiners
/// trained on it; the robust initialiser and the shipped refiner on top of it.
fn columns(a: &BenchArgs, ours: &SharedRefiner, device: Device, notes: &mut Vec<String>) -> Result<Vec<Column>> {
    let mut out = vec![Column { key: "sdtri".into(), group: "", label: "SD-tri".into(), kind: Kind::Sdtri }];
    // Read once: a guard held by a temporary lives to the end of its statement, and a second lock in
    // the same statement would wait on it for ever.
    let (gate, consensus, precision) = {
        let r = ours.lock();
        (*r.gate(), *r.consensus(), r.precision())
    };
    for (grid, group) in [(24usize, "576 v:"), (32, "1024 v:")] {
        out.push(Column {
            key: format!("init{}", grid * grid),
            group,
            label: "Initialized".into(),
            kind: Kind::Init { method: Method::InitOriginal, grid },
        });
        for (name, g, label) in VARIANTS.iter().filter(|v| v.1 == grid) {
            let path = a.models.as_ref().map(|m| m.join(name).join("best"));
            let loaded = match &path {
                // Every refiner column passes the same gate as ours (`--gate`; `off` for the paper's table).
                Some(p) if crate::methods::check_model_file(p).is_ok() => Some(
                    Refiner::load(p, device)
                        .with_context(|| format!("loading the variant {}", p.display()))?
                        .with_gate(gate)?
                        .with_consensus(consensus)?
                        .with_precision(precision),
                ),
                _ => None,
            };
            match loaded {
                Some(r) => {
                    if r.config().grid != *g {
                        bail!("variant {name} has {} vertices, the table wants {}", r.config().vertices(), g * g);
                    }
                    out.push(Column { key: (*name).into(), group, label: (*label).into(), kind: Kind::Refine(SharedRefiner::new(r)) });
                }
                None => notes.push(format!("variant `{name}` ({label}) has no trained model; its column is left out")),
            }
        }
    }
    out.push(Column {
        key: "ours-init".into(),
        group: "ours:",
        label: "robust init".into(),
        kind: Kind::Init { method: Method::Init, grid: 32 },
    });
    out.push(Column { key: "ours-refine".into(), group: "ours:", label: "refined".into(), kind: Kind::Refine(ours.clone()) });
    Ok(out)
}

/// The reconstructor of `column` for `camera`.
fn reconstructor(column: &Column, camera: Camera) -> Result<Reconstructor> {
    let options = |grid| InitOptions { grid, ..InitOptions::default() };
    Ok(match &column.kind {
        Kind::Sdtri => Reconstructor::new(Method::Sdtri.into(), &options(32), camera, None),
        Kind::Init { method, grid } => Reconstructor::new((*method).into(), &options(*grid), camera, None),
        Kind::Refine(r) => Reconstructor::new(Method::Refine.into(), &options(r.config().grid), camera, Some(r.clone())),
    }?)
}

/// The camera model of a keyframe, as the tables name it.
fn camera_label(c: &Camera) -> String {
    let kind = if c.fx / f64::from(c.width) < 2.0 { "SensatUrban-like" } else { "WHU-like" };
    format!("{kind} ({} x {} px, f = {:.0} px)", c.width, c.height, c.fx)
}

fn frames_of(d: &Dataset, a: &BenchArgs) -> Result<Vec<(Sequence, String)>> {
    let mut frames = Vec::new();
    for seq in d.sequences(&a.split)? {
        let mut ids = seq.frame_ids()?;
        if a.max_frames > 0 {
            ids.truncate(a.max_frames);
        }
        frames.extend(ids.into_iter().map(|id| (seq.clone(), id)));
    }
    if frames.is_empty() {
        bail!("split `{}` has no keyframes", a.split);
    }
    Ok(frames)
}

fn bar(len: usize, what: &str) -> Result<ProgressBar> {
    let bar = ProgressBar::new(len as u64)
        .with_style(ProgressStyle::with_template("{msg:>8} [{bar:40}] {pos}/{len} {elapsed} (eta {eta})")?.progress_chars("=> "));
    bar.set_message(what.to_string());
    Ok(bar)
}

/// Table I: means over keyframes per (camera, method, N, noise).
fn accuracy(d: &Dataset, a: &BenchArgs, columns: &[Column], notes: &mut Vec<String>) -> Result<Vec<Score>> {
    let frames = frames_of(d, a)?;
    let bar = bar(frames.len(), "table I")?;
    type Key = (String, String, usize, bool);
    let mut sums: BTreeMap<Key, (usize, [f64; 4], Vec<f64>)> = BTreeMap::new();
    let mut recs: Vec<Reconstructor> = Vec::new();
    let mut skipped: BTreeMap<String, usize> = BTreeMap::new();
    // Cases left out, per column (or per keyframe setting when its sparse depth is unreadable).
    let mut unscored: BTreeMap<String, usize> = BTreeMap::new();
    for (seq, id) in &frames {
        let camera = seq.read_cams(id)?.camera;
        let depth = seq.read_depth(id)?;
        let rgb = seq.read_image(id)?;
        let target = Target::new(&depth.depth_m, &camera, terramesh_loss::DEFAULT_SAMPLES, EVAL_SEED)
            .with_context(|| format!("{}/{id}: building the l3 target", seq.name()))?;
        if recs.first().is_none_or(|r| *r.camera() != camera) {
            recs = columns.iter().map(|c| reconstructor(c, camera)).collect::<Result<_>>()?;
        }
        let label = camera_label(&camera);
        for &n in &a.points {
            for noisy in [false, true] {
                let sparse = match seq.read_sparse(id, n, noisy) {
                    Ok(s) => s,
                    Err(e) => {
                        let case = format!("{} N = {n} noisy = {noisy}", seq.name());
                        *skipped.entry(format!("{case}: {e}")).or_default() += 1;
                        *unscored.entry(case).or_default() += 1;
                        continue;
                    }
                };
                let meas = measurements(&sparse);
                for (column, rec) in columns.iter().zip(recs.iter_mut()) {
                    let t = Instant::now();
                    let out = rec.reconstruct_keyframe(&meas, Some(&rgb.pixels));
                    let ms = t.elapsed().as_secs_f64() * 1e3;
                    let m = match out.map_err(anyhow::Error::from).and_then(|o| target.score(&o.mesh)) {
                        Ok(m) => m,
                        Err(e) => {
                            *skipped.entry(format!("{}: {e:#}", column.key)).or_default() += 1;
                            *unscored.entry(column.key.clone()).or_default() += 1;
                            continue;
                        }
                    };
                    let e = sums.entry((label.clone(), column.key.clone(), n, noisy)).or_insert((0, [0.0; 4], Vec::new()));
                    e.0 += 1;
                    e.1[0] += m.l2;
                    e.1[1] += m.l3;
                    e.1[2] += m.coverage;
                    e.1[3] += meas.len() as f64;
                    e.2.push(ms);
                }
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    for (why, count) in &skipped {
        eprintln!("table I: skipped {count} x {why}");
    }
    // Said once in the report: how many (keyframe, N, noise) cases a method could not score.
    if let Some(most) = unscored.values().max() {
        notes.push(format!(
            "Table I leaves out up to {most} (keyframe, N, noise) cases per method in which the keyframe has no usable sparse depth (SfM tracked fewer than 3 points); `terramesh bench` prints each on stderr"
        ));
    }
    Ok(sums
        .into_iter()
        .map(|((camera, method, points, noisy), (k, s, ms))| Score {
            camera,
            method,
            points,
            noisy,
            keyframes: k,
            points_mean: s[3] / k as f64,
            l2: s[0] / k as f64,
            l3: s[1] / k as f64,
            coverage: s[2] / k as f64,
            millis_median: median(ms),
        })
        .collect())
}

/// The refiner checks of `terramesh bench` on the split: per camera and over all keyframes.
#[derive(Clone, Debug, Serialize)]
struct RefinerChecks {
    /// The sparse depths they ran on.
    points: usize,
    noisy: bool,
    /// The sparse depths on one roof per keyframe were removed first (`--drop-roofs`).
    dropped_roofs: bool,
    /// (camera label or `all`, summary).
    rows: Vec<(String, terramesh_refine::checks::CheckSummary)>,
}

/// Runs [`terramesh_refine::checks::check_keyframe`] with the shipped (or `--model`) refiner on every
/// keyframe of the split with noisy 1000-point sparse depths (the first of `--points` when 1000 is not
/// among them; the noiseless ones where a dataset has no noisy ones).
fn refiner_checks(d: &Dataset, a: &BenchArgs, ours: &SharedRefiner) -> Result<RefinerChecks> {
    use terramesh_refine::checks::{CheckSummary, check_keyframe_after};
    let n = if a.points.contains(&1000) { 1000 } else { *a.points.first().context("--points is empty")? };
    let frames = frames_of(d, a)?;
    let bar = bar(frames.len(), "checks")?;
    let mut per_camera: BTreeMap<String, Vec<terramesh_refine::checks::KeyframeCheck>> = BTreeMap::new();
    let mut init: Option<(Camera, Initializer)> = None;
    let grid = ours.config().grid;
    let mut clean = 0usize;
    // The previous keyframe's initial and refined meshes, whose offsets are transplanted onto the next.
    let mut previous: Option<(terramesh_mesh::TriMesh, terramesh_mesh::TriMesh)> = None;
    for (seq, id) in &frames {
        bar.inc(1);
        let mut sparse = match seq.read_sparse(id, n, true) {
            Ok(s) => s,
            Err(_) => match seq.read_sparse(id, n, false) {
                Ok(s) => {
                    clean += 1;
                    s
                }
                Err(_) => continue,
            },
        };
        let depth = seq.read_depth(id)?;
        if a.drop_roofs {
            let key = terramesh_synth::generate::fnv1a(format!("{}/{id}", seq.name()).as_bytes());
            let Some(fewer) = terramesh_refine::augment::without_a_roof(&depth, &sparse, EVAL_SEED ^ key) else {
                continue;
            };
            sparse = fewer;
        }
        let meas = measurements(&sparse);
        if meas.len() < terramesh_refine::train::MIN_SPARSE {
            continue;
        }
        let camera = seq.read_cams(id)?.camera;
        let rgb = seq.read_image(id)?;
        if init.as_ref().is_none_or(|(c, _)| *c != camera) {
            init = Some((camera, Initializer::new(GridMesh::new(grid, camera.width, camera.height)?, camera)?));
        }
        let (_, initializer) = init.as_mut().expect("set above");
        let initial = initializer.initialize(&meas, &ours.config().initialiser.config())?.mesh;
        let mask = measurement_mask(&meas, &camera);
        let input = RefineInput { camera: &camera, rgb: &rgb.pixels, initial: &initial, sparse_mask: &mask, sparse: &meas };
        let model = ours.lock();
        let (check, refined) = check_keyframe_after(&model, &input, &depth.depth_m, model.gate(), previous.as_ref().map(|(a, b)| (a, b)))
            .with_context(|| format!("{}/{id}: refiner checks", seq.name()))?;
        per_camera.entry(camera_label(&camera)).or_default().push(check);
        previous = Some((initial, refined));
    }
    bar.finish_and_clear();
    let all: Vec<_> = per_camera.values().flatten().copied().collect();
    if all.is_empty() {
        bail!(
            "refiner checks: no keyframe of split `{}` could be scored{}",
            a.split,
            if a.drop_roofs { " (--drop-roofs found no raised surface with sparse depths on it in any)" } else { "" }
        );
    }
    let mut rows: Vec<(String, CheckSummary)> = per_camera.iter().map(|(k, v)| (k.clone(), CheckSummary::of(v))).collect();
    rows.push(("all".into(), CheckSummary::of(&all)));
    Ok(RefinerChecks { points: n, noisy: clean == 0, dropped_roofs: a.drop_roofs, rows })
}

/// Map rows: per test sequence and method (the original initialiser, the paper's best refiner, ours),
/// the DSM error of the merged mesh (the paper's map: local meshes moved by their poses, no fusion; its
/// top surface per cell), of the Kalman-fused and of our robust-fused grid. Noisy 1000 points (the
/// noiseless ones where a dataset has no SfM depths).
fn map_rows(d: &Dataset, a: &BenchArgs, columns: &[Column]) -> Result<Vec<MapRow>> {
    let wanted = ["init1024", "v1024-rgb-rd-edt", "ours-init", "ours-refine"];
    let picked: Vec<&Column> = wanted.iter().filter_map(|k| columns.iter().find(|c| c.key == *k)).collect();
    let sequences = d.sequences(&a.split)?;
    let bar = bar(sequences.len() * picked.len(), "map")?;
    let mut rows = Vec::new();
    for seq in &sequences {
        if !seq.dir().join("dsm.json").is_file() {
            eprintln!("map: {} has no ground-truth DSM (dsm.json); skipped", seq.dir().display());
            continue;
        }
        let truth = Dsm::read(seq.dir(), "dsm")?;
        let mut ids = seq.frame_ids()?;
        if a.max_frames > 0 {
            ids.truncate(a.max_frames);
        }
        // Noisy SfM depths where the dataset has them, else the noiseless ones (recorded in the row).
        let noisy = ids.first().is_some_and(|id| seq.sparse_path(id, 1000, true).exists());
        for column in &picked {
            let mut maps: Option<(Map, Map)> = None;
            let mut rec: Option<Reconstructor> = None;
            let (mut used, mut refused) = (0, 0);
            for id in &ids {
                let sample = seq.sample(id, 1000, noisy)?;
                let meas = measurements(&sample.sparse);
                if meas.len() < 3 {
                    continue;
                }
                if rec.as_ref().is_none_or(|r| *r.camera() != sample.camera) {
                    rec = Some(reconstructor(column, sample.camera)?);
                }
                let mesh = rec.as_mut().expect("set above").reconstruct_keyframe(&meas, Some(&sample.rgb.pixels))?.mesh;
                let (kalman, robust) = match &mut maps {
                    Some(m) => m,
                    None => {
                        let mut depths: Vec<f64> = meas.iter().map(|m| m.depth_m).collect();
                        let resolution_m = default_resolution(median(std::mem::take(&mut depths)) / sample.camera.fx);
                        let config = |fusion, keep_merged_mesh| MapConfig { resolution_m, fusion, keep_merged_mesh, ..MapConfig::default() };
                        maps.insert((Map::new(config(Fusion::Kalman, false))?, Map::new(config(Fusion::Robust, true))?))
                    }
                };
                // A keyframe the map refuses (e.g. a mesh flung kilometres by outliers spans more cells
                // than a keyframe may) is left out and counted, as a mapping run would.
                if kalman.insert(&mesh, &sample.world_from_camera).is_err() || robust.insert(&mesh, &sample.world_from_camera).is_err() {
                    refused += 1;
                    continue;
                }
                used += 1;
            }
            let Some((kalman, robust)) = maps else {
                continue;
            };
            // The merged mesh's top surface: the whole merged mesh (world frame) rasterised once.
            let mut merged = Map::new(MapConfig { fusion: Fusion::Kalman, keep_merged_mesh: false, ..*robust.config() })?;
            merged.insert(robust.merged_mesh(), &Pose::IDENTITY)?;
            rows.push(MapRow {
                sequence: seq.name().to_string(),
                method: column.key.clone(),
                noisy,
                keyframes: used,
                refused,
                resolution_m: robust.config().resolution_m,
                merged_mesh: dsm_error(&merged.dsm()?, &truth),
                kalman: dsm_error(&kalman.dsm()?, &truth),
                robust: dsm_error(&robust.dsm()?, &truth),
            });
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    Ok(rows)
}

/// Runs `f` for about `secs` (at least 5 runs, after one warm-up) and returns its run times in ms.
fn time_runs(secs: f64, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    f()?;
    let mut runs = Vec::new();
    let start = Instant::now();
    while runs.len() < 5 || (start.elapsed().as_secs_f64() < secs && runs.len() < 10_000) {
        let t = Instant::now();
        f()?;
        runs.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(runs)
}

fn stage(key: &str, what: &str, budget_ms: Option<f64>, runs: Vec<f64>) -> Stage {
    let mut sorted = runs;
    sorted.sort_by(f64::total_cmp);
    let pick = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
    Stage {
        key: key.into(),
        what: what.into(),
        median_ms: median(sorted.clone()),
        p10_ms: pick(0.1),
        p90_ms: pick(0.9),
        runs: sorted.len(),
        budget_ms,
    }
}

/// A deterministic aerial-looking RGB image for the timing keyframe (texture only matters for speed
/// through its size).
fn synthetic_rgb(scene: &SyntheticScene, camera: &Camera) -> Vec<[u8; 3]> {
    let depth = scene.depth_image();
    depth
        .iter()
        .enumerate()
        .map(|(i, &z)| {
            let (x, y) = ((i % camera.width as usize) as f64, (i / camera.width as usize) as f64);
            let t = (z * 3.0).fract();
            let g = 0.5 + 0.25 * (x / 7.0).sin() * (y / 5.0).cos();
            [(80.0 + 100.0 * t) as u8, (90.0 + 120.0 * g) as u8, (60.0 + 40.0 * t * g) as u8]
        })
        .collect()
}

/// Per-stage timings of one 512 x 512 keyframe (f = 512, a synthetic city at 65 m, 1000 SfM-like
/// points, 1024 vertices) and the references, all in this process on this machine.
fn timings(ours: &SharedRefiner, secs: f64, notes: &mut Vec<String>) -> Result<Vec<Stage>> {
    let camera = Camera::new(512.0, 512.0, 256.0, 256.0, 512, 512)?;
    let scene = SyntheticScene::city(camera, 65.0, 10, 4);
    let sparse: Vec<DepthMeasurement> = scene.sample(1000, &NoiseModel::sfm_like(), 5);
    let grid = GridMesh::new(32, 512, 512)?;
    let mut init = Initializer::new(grid.clone(), camera)?;
    let gt = scene.depth_image();
    let rgb = synthetic_rgb(&scene, &camera);
    let mask = measurement_mask(&sparse, &camera);
    let mut out = Vec::new();
    let bar = bar(18, "timing")?;
    let mut push = |s: Stage| {
        bar.inc(1);
        out.push(s);
    };

    push(stage("sdtri", "SD-tri, 1000 points", Some(0.5), time_runs(secs, || Ok(sd_tri(&sparse, &camera).map(|_| ())?))?));
    for (key, what, config, budget) in [
        ("init_least_squares", "init, least squares in depth (1024 v, 1000 p)", InitConfig::least_squares(), Some(0.5)),
        ("init_original", "init, the original system (inverse depth, squared)", InitConfig::original(), Some(0.5)),
        ("init_robust", "init, robust default (skewed Huber, l2,1, 2 IRLS)", InitConfig::default(), Some(2.0)),
    ] {
        push(stage(key, what, budget, time_runs(secs, || Ok(init.initialize(&sparse, &config).map(|_| ())?))?));
    }
    push(stage(
        "init_robust_dof",
        "init, robust default + its effective number of parameters (32 probes, for the gate)",
        None,
        time_runs(secs, || Ok(init.initialize_with_dof(&sparse, &InitConfig::default(), terramesh_refine::DOF_PROBES).map(|_| ())?))?,
    ));
    push(stage(
        "ref_dense_lstsq",
        "reference: original code's dense least squares ([B; L] by QR)",
        None,
        time_runs(secs, || Ok(init.initialize_dense_reference(&sparse, &InitConfig::original()).map(|_| ())?))?,
    ));
    push(stage(
        "ref_adam_100",
        "reference: the paper's 100 Adam steps through the renderer",
        None,
        time_runs(secs, || Ok(gradient_descent_init(&grid, &camera, &sparse, &GradientDescentConfig::default()).map(|_| ())?))?,
    ));
    let initial = init.initialize(&sparse, &InitConfig::default())?.mesh;
    push(stage(
        "render_depth",
        "depth render, 32 x 32 grid at 512 x 512",
        Some(1.0),
        time_runs(secs, || Ok(terramesh_render::render_depth(&initial, &camera).map(|_| ())?))?,
    ));
    let frags = terramesh_render::rasterize(&initial, &camera)?;
    let grad: Vec<f64> = (0..frags.len()).map(|i| ((i * 7919) % 13) as f64 / 13.0 - 0.5).collect();
    push(stage(
        "render_backward",
        "depth render backward (d rho / d vertex)",
        Some(1.0),
        time_runs(secs, || Ok(frags.backward_depth(&initial, &camera, &grad).map(|_| ())?))?,
    ));
    push(stage(
        "loss_l2",
        "l2 with gradient (render + backward)",
        None,
        time_runs(secs, || Ok(terramesh_loss::l2(&initial, &camera, &gt).map(|_| ())?))?,
    ));
    let target = PointCloud::from_depth(&gt, &camera, &PseudoGtOptions::default())?;
    let samples = terramesh_loss::SurfaceSamples::draw(&initial, terramesh_loss::DEFAULT_SAMPLES, 1)?;
    let points = samples.points(&initial)?;
    push(stage(
        "chamfer_10k",
        "chamfer 10k x 10k with gradient",
        Some(5.0),
        time_runs(secs, || Ok(terramesh_loss::chamfer(&points, &target).map(|_| ())?))?,
    ));
    push(stage(
        "loss_l3",
        "l3 with gradient (10k samples + chamfer)",
        None,
        time_runs(secs, || Ok(terramesh_loss::l3(&initial, &target, &L3Options::default()).map(|_| ())?))?,
    ));
    let lap = grid.normalized_laplacian();
    push(stage(
        "loss_regularisers",
        "l_V and l_E with gradients",
        None,
        time_runs(secs, || {
            terramesh_loss::laplacian_loss(&initial.vertices, &lap)?;
            terramesh_loss::edge_loss(&initial.vertices, grid.edges())?;
            Ok(())
        })?,
    ));
    push(stage(
        "edt",
        "distance transform of the sparse mask, 512 x 512",
        None,
        time_runs(secs, || Ok(terramesh_data::edt::distance_transform(&mask, 512, 512).map(|_| ())?))?,
    ));
    let input = RefineInput { camera: &camera, rgb: &rgb, initial: &initial, sparse_mask: &mask, sparse: &sparse };
    push(stage("refine_prepare", "refiner input preparation (RGB, RD, EDT tensors)", None, time_runs(secs, || Ok(ours.prepare(&input).map(|_| ())?))?));
    let prepared = ours.prepare(&input)?;
    push(stage(
        "refine_forward_cpu",
        &format!("refine forward, shipped model ({} px backbone, {}), CPU", ours.config().backbone_px, ours.backbone_precision()),
        Some(150.0),
        time_runs(secs, || Ok(ours.forward_prepared(&[&prepared]).map(|_| ())?))?,
    ));
    let paper = Refiner::new(ModelConfig::paper(), Device::Cpu, 0)?;
    let paper_prepared = paper.prepare(&input)?;
    push(stage(
        "refine_forward_paper_cpu",
        "refine forward, paper's model (512 px backbone), CPU",
        Some(150.0),
        time_runs(secs, || Ok(paper.forward_prepared(&[&paper_prepared]).map(|_| ())?))?,
    ));
    if terramesh_refine::tch::Cuda::is_available() {
        let gpu = Refiner::new(ModelConfig::paper(), Device::Cuda(0), 0)?;
        push(stage(
            "refine_forward_paper_cuda",
            "refine forward, paper's model, CUDA",
            Some(10.0),
            time_runs(secs, || {
                gpu.forward_prepared(&[&paper_prepared])?;
                terramesh_refine::tch::Cuda::synchronize(0);
                Ok(())
            })?,
        ));
    } else {
        notes.push("no CUDA device: the GPU forward pass was not timed".into());
    }
    let mut map = Map::new(MapConfig { resolution_m: 0.2, keep_merged_mesh: false, ..MapConfig::default() })?;
    let refined = ours.refine(&input)?.mesh().clone();
    let look_down = look_down_pose();
    push(stage("map_update", "map update, one keyframe into the robust fused grid", Some(20.0), time_runs(secs, || {
        map.insert(&refined, &look_down)?;
        Ok(())
    })?));
    let mut map = Map::new(MapConfig { resolution_m: 0.2, keep_merged_mesh: false, ..MapConfig::default() })?;
    let (consensus, passes) = {
        let r = ours.lock();
        (r.consensus().mode, r.passes())
    };
    push(stage(
        "keyframe_total",
        &format!(
            "whole keyframe: robust init (with its effective number of parameters) + prepare + refine (consensus {consensus}, {passes} pass(es), {} backbone) + gate + map update, CPU",
            ours.backbone_precision()
        ),
        // DESIGN.md's whole-keyframe budget (a drone takes a keyframe about every second).
        Some(100.0),
        time_runs(secs, || {
            // As the pipeline runs a keyframe: the fit gives the gate its effective number of parameters.
            let fit = init.initialize_with_dof(&sparse, &InitConfig::default(), terramesh_refine::DOF_PROBES)?;
            let input = RefineInput { camera: &camera, rgb: &rgb, initial: &fit.mesh, sparse_mask: &mask, sparse: &sparse };
            let gated = ours.refine_gated_fitted(&input, &InitConfig::default(), fit.diagnostics.effective_dof)?;
            map.insert(&gated.mesh, &look_down)?;
            Ok(())
        })?,
    ));
    bar.finish_and_clear();
    Ok(out)
}

/// A nadir camera 65 m above the world origin (camera z down, x east, y south).
fn look_down_pose() -> Pose {
    use terramesh_mesh::glam::{DMat3, DVec3};
    Pose { rotation: DMat3::from_cols(DVec3::X, -DVec3::Y, -DVec3::Z), translation: DVec3::new(0.0, 0.0, 65.0) }
}

/// The speed-ups the report prints, from stages of the same run.
fn ratios(t: &[Stage]) -> Vec<(String, f64)> {
    let get = |k: &str| t.iter().find(|s| s.key == k).map(|s| s.median_ms);
    let mut out = Vec::new();
    for (name, num, den) in [
        ("dense lstsq / ours, same system (original)", "ref_dense_lstsq", "init_original"),
        ("dense lstsq / ours robust default", "ref_dense_lstsq", "init_robust"),
        ("Adam x 100 / ours, least squares", "ref_adam_100", "init_least_squares"),
        ("Adam x 100 / ours robust default", "ref_adam_100", "init_robust"),
        ("paper model / shipped model, CPU forward", "refine_forward_paper_cpu", "refine_forward_cpu"),
    ] {
        if let (Some(n), Some(d)) = (get(num), get(den)) {
            out.push((name.to_string(), n / d));
        }
    }
    out
}

/// Every criterion benchmark's median (ns -> ms), keyed by its folder path under `dir`.
fn collect_criterion(dir: &Path) -> Result<BTreeMap<String, f64>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                if p.file_name().is_some_and(|n| n == "new") {
                    let file = p.join("estimates.json");
                    if let Ok(text) = std::fs::read_to_string(&file) {
                        let json: serde_json::Value =
                            serde_json::from_str(&text).with_context(|| format!("{} is not JSON", file.display()))?;
                        if let Some(ns) = json.pointer("/median/point_estimate").and_then(serde_json::Value::as_f64) {
                            let key = d.strip_prefix(dir).unwrap_or(&d).display().to_string();
                            out.insert(key, ns / 1e6);
                        }
                    }
                } else if p.file_name().is_none_or(|n| n != "base" && n != "report" && n != "change") {
                    stack.push(p);
                }
            }
        }
    }
    Ok(out)
}

fn git_commit() -> Option<String> {
    crate::git_output(&["rev-parse", "--short=12", "HEAD"])
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| t.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string()))
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {cores} cores available, {}", std::env::consts::OS)
}

/// The paper's Table I as printed (its WHU-derived data, not ours): rows (metric, N, noisy), columns in
/// the paper's order: SD-tri; Regular-576 Initialized, RGB+RD, RGB+RD+EDT; Regular-1024 Initialized, RGB,
/// RGB+RD (3D), RGB+RD (3D+2D), RGB+RD+EDT.
const PAPER_TABLE1: [(&str, usize, bool, [f64; 9]); 12] = [
    ("l2", 500, false, [1.492, 2.069, 1.670, 1.637, 1.861, 1.575, 1.382, 1.289, 1.252]),
    ("l2", 1000, false, [1.172, 1.834, 1.596, 1.546, 1.535, 1.298, 1.193, 1.124, 1.097]),
    ("l2", 2000, false, [0.916, 1.941, 1.551, 1.511, 1.344, 1.144, 1.092, 1.045, 1.024]),
    ("l3", 500, false, [9.815, 18.278, 13.438, 13.763, 13.799, 7.242, 5.412, 5.647, 6.352]),
    ("l3", 1000, false, [6.494, 17.762, 12.938, 13.574, 11.872, 5.876, 4.538, 4.911, 5.703]),
    ("l3", 2000, false, [4.649, 17.130, 12.483, 13.506, 10.859, 5.131, 4.069, 4.477, 5.291]),
    ("l2", 500, true, [1.865, 2.294, 1.809, 1.768, 2.155, 1.828, 1.571, 1.486, 1.456]),
    ("l2", 1000, true, [1.632, 2.056, 1.701, 1.685, 1.826, 1.535, 1.360, 1.319, 1.308]),
    ("l2", 2000, true, [1.485, 1.717, 1.655, 1.654, 1.629, 1.364, 1.243, 1.236, 1.241]),
    ("l3", 500, true, [19.737, 18.392, 12.974, 13.532, 14.887, 8.351, 6.063, 6.157, 6.865]),
    ("l3", 1000, true, [22.189, 17.693, 12.258, 13.161, 12.480, 6.447, 4.904, 5.266, 6.075]),
    ("l3", 2000, true, [18.545, 17.256, 11.856, 12.988, 11.147, 5.452, 4.343, 4.793, 5.620]),
];

fn report(r: &Results, columns: &[Column]) -> String {
    let mut o = String::new();
    let _ = writeln!(o, "# TerraMesh results\n");
    let _ = writeln!(
        o,
        "Written by `cargo xtask bench --preset {}` (`terramesh bench`). Commit `{}`, {}. Data: `{}`. Evaluation seed {} (l3 samples); two runs print the same accuracy tables. Wall time of the whole run (data, training, evaluation, timing): {:.0} s ({:.1} h).\n",
        r.preset,
        r.commit.as_deref().unwrap_or("unknown"),
        r.machine,
        r.data.as_deref().unwrap_or("none"),
        r.eval_seed,
        r.wall_secs,
        r.wall_secs / 3600.0
    );
    for n in &r.notes {
        let _ = writeln!(o, "- {n}");
    }
    if !r.notes.is_empty() {
        o.push('\n');
    }
    if !r.table1.is_empty() {
        let _ = writeln!(o, "## Table I: accuracy on the generated test split\n");
        let _ = writeln!(
            o,
            "Means over keyframes, metres; `l2 (coverage)` and l3 as DESIGN.md defines them. Columns as in the paper: SD-tri, then per grid the original initialiser (`InitConfig::original`, the linear system of the paper's eq. (8)) and the refiners trained on its meshes (1000 noisy points, 1024 or 576 vertices, applied unchanged to every row), then ours: the robust initialiser and the shipped refiner applied to its meshes (docs/MODEL.md says which initialiser it was trained on).\n"
        );
        let cameras: Vec<String> = {
            let mut c: Vec<String> = r.table1.iter().map(|s| s.camera.clone()).collect();
            c.dedup();
            c.sort();
            c.dedup();
            c
        };
        for camera in &cameras {
            let frames = r.table1.iter().filter(|s| s.camera == *camera).map(|s| s.keyframes).max().unwrap_or(0);
            let _ = writeln!(o, "### {camera}: {frames} keyframes\n");
            let _ = writeln!(o, "| metric | N | {} |", columns.iter().map(Column::title).collect::<Vec<_>>().join(" | "));
            let _ = writeln!(o, "|---|---|{}", "---|".repeat(columns.len()));
            for (metric, pick) in [("l2", 0usize), ("l3", 1)] {
                for noisy in [false, true] {
                    let mut points: Vec<usize> = r.table1.iter().map(|s| s.points).collect();
                    points.sort_unstable();
                    points.dedup();
                    for n in points {
                        let row: Vec<Option<&Score>> = columns
                            .iter()
                            .map(|c| r.table1.iter().find(|s| s.camera == *camera && s.method == c.key && s.points == n && s.noisy == noisy))
                            .collect();
                        let values: Vec<f64> = row.iter().flatten().map(|s| if pick == 0 { s.l2 } else { s.l3 }).collect();
                        let best = values.iter().copied().fold(f64::INFINITY, f64::min);
                        let cells: Vec<String> = row
                            .iter()
                            .map(|s| match s {
                                Some(s) => {
                                    let v = if pick == 0 { s.l2 } else { s.l3 };
                                    let text = if pick == 0 { format!("{v:.3} ({:.2})", s.coverage) } else { format!("{v:.3}") };
                                    if v == best { format!("**{text}**") } else { text }
                                }
                                None => "—".into(),
                            })
                            .collect();
                        let have = row.iter().flatten().map(|s| s.points_mean).next().unwrap_or(0.0);
                        let label = if noisy { format!("{n} + noise ({have:.0})") } else { format!("{n} ({have:.0})") };
                        let _ = writeln!(o, "| {metric} | {label} | {} |", cells.join(" | "));
                    }
                }
            }
            let _ = writeln!(
                o,
                "\n{frames} keyframes. Bold: the lowest in the row. N: the `Pcds_N` folder and, in brackets, the mean number of sparse depths its keyframes hold; SfM tracks fewer points than 2000 on these images, so rows whose means agree differ only where a keyframe has more.\n"
            );
        }
        let _ = writeln!(o, "### For reference: the paper's Table I (its WHU-derived data, not ours)\n");
        let _ = writeln!(
            o,
            "As printed in the paper; a different dataset (WHU MVS renders, 512 x 512, f = 2560 px, ~500 m, OpenSfM depths), so read it beside ours, not cell by cell. The paper does not say how its l3 is reduced; its values are several times its l2.\n"
        );
        let _ = writeln!(o, "| metric | N | SD-tri | 576 v: Initialized | RGB+RD (3D+2D) | RGB+RD+EDT (3D+2D) | 1024 v: Initialized | RGB (3D+2D) | RGB+RD (3D) | RGB+RD (3D+2D) | RGB+RD+EDT (3D+2D) |");
        let _ = writeln!(o, "|---|---|---|---|---|---|---|---|---|---|---|");
        for (metric, n, noisy, v) in PAPER_TABLE1 {
            let label = if noisy { format!("{n} + noise") } else { n.to_string() };
            let _ = writeln!(o, "| {metric} | {label} | {} |", v.map(|x| format!("{x:.3}")).join(" | "));
        }
        let _ = writeln!(o, "\n![l2 against the number of sparse points](l2-vs-points.png)\n");
    }
    if let Some(c) = &r.refiner_checks {
        let _ = writeln!(o, "## Refiner checks: does it help, does it harm, does it look at the image\n");
        let _ = writeln!(
            o,
            "Mean l2 (metres) over the split's keyframes with {} {} sparse depths; the shipped (or `--model`) refiner on the robust initial mesh. *Consensus*: the mirror consensus (`--consensus mirror`, the default of every command: the keyframe refined a second time mirrored left-right, offsets kept where the two runs agree; no gate). *Gated*: the do-no-harm gate on the consensus mesh (`--gate per-vertex`, the default of every command; *global*: one decision per keyframe). *Passes*: the default path, the gated mesh refined again from where it is (`--passes`, 2 by default; each later pass judged by the first pass's mirrored run and gated against the mesh it started from); what every command returns. *Harmed*: the share of keyframes whose l2 is more than 5 % above the initial mesh's. *Black* / *mirrored*: the same keyframe refined (no gate) from an all-black image and from the image mirrored left-right (its content where the sparse depths say nothing of it): a model that uses the image is clearly worse with either. *Transplanted*: the previous keyframe's offsets applied to this one and gated, a refiner that does not see the image it is given; a gate that protects keeps its l2 near the initial mesh's (mean over the keyframes after the first, the initial mesh's over the same in brackets, and the share of them harmed).\n",
            c.points,
            if c.noisy { "noisy" } else { "noiseless" }
        );
        if c.dropped_roofs {
            let _ = writeln!(
                o,
                "`--drop-roofs`: in every keyframe scored, the sparse depths on one roof (a raised patch of nearly equal true depth) were removed first; keyframes without one are left out.\n"
            );
        }
        let _ = writeln!(o, "| keyframes | n | initial | refined | consensus | gated | gated (global) | passes | offsets kept | harmed: refined / gated / global / passes | right image | black | mirrored | transplanted, gated (initial; harmed) |");
        let _ = writeln!(o, "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
        for (label, s) in &c.rows {
            let _ = writeln!(
                o,
                "| {label} | {} | {:.3} | {:.3} | {} | {:.3} | {:.3} | {:.3} | {:.0} % | {:.1} % / {:.1} % / {:.1} % / {:.1} % | {:.3} | {:.3} | {:.3} | {} |",
                s.keyframes,
                s.initial,
                s.refined,
                if s.consensus.is_finite() { format!("{:.3}", s.consensus) } else { "–".to_string() },
                s.gated,
                s.gated_global,
                s.passes,
                100.0 * s.kept,
                100.0 * s.harmed,
                100.0 * s.harmed_gated,
                100.0 * s.harmed_gated_global,
                100.0 * s.harmed_passes,
                s.refined,
                s.black,
                s.mirrored,
                if s.transplant_keyframes == 0 {
                    "–".to_string()
                } else {
                    format!("{:.3} ({:.3}; {:.1} %)", s.transplanted, s.transplant_initial, 100.0 * s.harmed_transplanted)
                }
            );
        }
        o.push('\n');
    }
    if !r.map.is_empty() {
        let _ = writeln!(o, "## The global map: DSM error per test sequence\n");
        let _ = writeln!(
            o,
            "Every keyframe of the sequence (noisy 1000 points unless marked *clean*) reconstructed, moved by its pose and fused; the DSM is compared with the generator's ground-truth DSM at every true cell. *merged mesh*: the paper's map (local meshes merged, no fusion), its top surface per cell; *Kalman*: the reference per-cell filter; *robust*: ours, the default. MAE / RMSE metres, coverage of the true cells.\n"
        );
        let _ = writeln!(o, "| sequence | method | keyframes (refused) | cell (m) | merged mesh MAE / RMSE / cov | Kalman MAE / RMSE / cov | robust MAE / RMSE / cov | flat plane MAE |");
        let _ = writeln!(o, "|---|---|---|---|---|---|---|---|");
        let cell = |e: &DsmError| format!("{:.3} / {:.3} / {:.3}", e.mae_m, e.rmse_m, e.coverage);
        for m in &r.map {
            let label = columns.iter().find(|c| c.key == m.method).map_or(m.method.clone(), Column::title);
            let _ = writeln!(
                o,
                "| {}{} | {label} | {} ({}) | {} | {} | {} | {} | {:.3} |",
                m.sequence,
                if m.noisy { "" } else { " (clean)" },
                m.keyframes,
                m.refused,
                m.resolution_m,
                cell(&m.merged_mesh),
                cell(&m.kalman),
                cell(&m.robust),
                m.robust.flat_mae_m
            );
        }
        o.push('\n');
    }
    if !r.timings.is_empty() {
        let _ = writeln!(o, "## Speed: per-stage medians, this run\n");
        let _ = writeln!(
            o,
            "One 512 x 512 keyframe (f = 512 px, a synthetic city 65 m below, 1000 SfM-like points, 1024 vertices), every stage timed in the same process after a warm-up; p10 / p90 show the spread on this shared machine.\n"
        );
        let _ = writeln!(o, "| stage | median (ms) | p10 - p90 (ms) | runs | budget (ms) |");
        let _ = writeln!(o, "|---|---|---|---|---|");
        for s in &r.timings {
            let budget = match s.budget_ms {
                Some(b) if s.median_ms <= b => format!("{b} (met)"),
                Some(b) => format!("{b} (**over**)"),
                None => "—".into(),
            };
            let _ = writeln!(o, "| {} | {:.3} | {:.3} - {:.3} | {} | {budget} |", s.what, s.median_ms, s.p10_ms, s.p90_ms, s.runs);
        }
        let _ = writeln!(o, "\n| speed-up (same run) | ratio |\n|---|---|");
        for (name, v) in &r.ratios {
            let _ = writeln!(o, "| {name} | {v:.0}x |");
        }
        let _ = writeln!(o, "\n![time per stage](timings.png)\n");
    }
    if !r.criterion.is_empty() {
        let _ = writeln!(o, "## criterion medians (`--micro`)\n\n| benchmark | median (ms) |\n|---|---|");
        for (k, v) in &r.criterion {
            let _ = writeln!(o, "| `{k}` | {v:.4} |");
        }
        o.push('\n');
    }
    o
}

const PALETTE: [[u8; 3]; 11] = [
    [0, 0, 0],
    [230, 159, 0],
    [86, 180, 233],
    [0, 158, 115],
    [213, 94, 0],
    [0, 114, 178],
    [204, 121, 167],
    [120, 120, 120],
    [160, 60, 60],
    [60, 160, 60],
    [200, 0, 0],
];

/// l2 against N, one panel per (camera, noise), one line per column.
fn plot_l2(r: &Results, columns: &[Column]) -> Result<Vec<u8>> {
    let mut cameras: Vec<String> = r.table1.iter().map(|s| s.camera.clone()).collect();
    cameras.sort();
    cameras.dedup();
    let (pw, ph, margin) = (560usize, 360usize, 70usize);
    let legend_h = 18 * columns.len().div_ceil(2) + 10;
    let width = 2 * (pw + margin) + margin;
    let height = cameras.len() * (ph + 2 * margin) + legend_h + 20;
    let mut c = Canvas::new(width, height);
    for (ci, camera) in cameras.iter().enumerate() {
        for (ni, noisy) in [false, true].into_iter().enumerate() {
            let x0 = margin + ni * (pw + margin);
            let y0 = ci * (ph + 2 * margin) + margin;
            let scores: Vec<&Score> = r.table1.iter().filter(|s| s.camera == *camera && s.noisy == noisy).collect();
            let mut ns: Vec<usize> = scores.iter().map(|s| s.points).collect();
            ns.sort_unstable();
            ns.dedup();
            let hi = scores.iter().map(|s| s.l2).fold(0.0f64, f64::max) * 1.1;
            let title = format!("{} {}", camera.split(' ').next().unwrap_or(""), if noisy { "noisy" } else { "noiseless" });
            c.text_small(x0, y0 - 24, &format!("{title}: l2 (m) vs sparse points"));
            c.rect(x0, y0, pw, ph, [0, 0, 0]);
            for k in 0..=4 {
                let v = hi * k as f64 / 4.0;
                let y = y0 + ph - (ph as f64 * k as f64 / 4.0) as usize;
                c.text_small(x0.saturating_sub(60), y.saturating_sub(4), &format!("{v:6.2}"));
                c.hline(x0, x0 + 6, y, [0, 0, 0]);
            }
            let xs = |i: usize| x0 + 30 + (pw - 60) * i / (ns.len().max(2) - 1);
            for (i, n) in ns.iter().enumerate() {
                c.text_small(xs(i).saturating_sub(16), y0 + ph + 8, &n.to_string());
            }
            for (k, col) in columns.iter().enumerate() {
                let pts: Vec<(usize, usize)> = ns
                    .iter()
                    .enumerate()
                    .filter_map(|(i, n)| {
                        scores.iter().find(|s| s.method == col.key && s.points == *n).map(|s| (xs(i), y0 + ph - ((s.l2 / hi) * ph as f64) as usize))
                    })
                    .collect();
                for w in pts.windows(2) {
                    c.line(w[0], w[1], PALETTE[k % PALETTE.len()]);
                }
                for &(x, y) in &pts {
                    c.dot(x, y, PALETTE[k % PALETTE.len()]);
                }
            }
        }
    }
    let ly = cameras.len() * (ph + 2 * margin) + 10;
    for (k, col) in columns.iter().enumerate() {
        let (x, y) = (margin + (k % 2) * (pw + margin), ly + 18 * (k / 2));
        c.fill(x, y + 2, 24, 6, PALETTE[k % PALETTE.len()]);
        c.text_small(x + 32, y, &col.title());
    }
    c.png()
}

/// Horizontal bars of each stage's median, log scale (0.01 ms to 10 s).
fn plot_timings(t: &[Stage]) -> Result<Vec<u8>> {
    let (label_w, bar_w, row_h) = (520usize, 600usize, 20usize);
    let width = label_w + bar_w + 120;
    let height = t.len() * row_h + 70;
    let mut c = Canvas::new(width, height);
    c.text_small(10, 8, "median time per stage (ms, log scale); | = budget");
    let (lo, hi) = (1e-2f64.log10(), 1e4f64.log10());
    let x_of = |ms: f64| label_w + ((ms.max(1e-2).log10() - lo) / (hi - lo) * bar_w as f64) as usize;
    for k in 0..=6 {
        let ms = 10f64.powi(k - 2);
        let x = x_of(ms);
        c.vline(x, 28, height - 30, [200, 200, 200]);
        c.text_small(x.saturating_sub(12), height - 24, &format!("{ms}"));
    }
    for (i, s) in t.iter().enumerate() {
        let y = 34 + i * row_h;
        let text: String = s.what.chars().take(64).collect();
        c.text_small(10, y, &text);
        let colour = if s.key.starts_with("ref_") { [213, 94, 0] } else { [0, 114, 178] };
        c.fill(label_w, y, x_of(s.median_ms) - label_w, row_h - 6, colour);
        if let Some(b) = s.budget_ms {
            c.vline(x_of(b), y - 2, y + row_h - 4, [0, 0, 0]);
        }
    }
    c.png()
}
