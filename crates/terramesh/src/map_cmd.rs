//! `terramesh map`: every keyframe of a sequence reconstructed, moved to the world frame and fused into
//! the global map in delivery order, as a drone would feed it; outputs appear all at once or not at all.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use terramesh_synth::dsm::Dsm;
use terramesh_map::{DsmRaster, ExportOptions, Fusion, write_outputs};
use terramesh_pipeline::{MapOptions, MapProgress, Mapped, OpenedSequence, map_sequences};

use crate::methods::{InitArgs, Method, ModelArgs, load_refiner};

pub use terramesh_pipeline::default_resolution;

/// Options of `terramesh map`.
#[derive(clap::Args)]
pub struct MapArgs {
    /// Sequence folders in the TerrainMesh layout (`Cams/`, `Images/`, `Pcds_N/` ...); several are mapped
    /// into one map, their keyframes in the order given; or give --colmap / --opensfm.
    #[arg(value_name = "SEQ_DIR", required_unless_present_any = ["colmap", "opensfm"])]
    pub seq: Vec<PathBuf>,
    /// Map on the Ray cluster at ADDRESS (e.g. `127.0.0.1:6379`, `ray://head:10001`, `auto`) with the
    /// Python package's `terramesh.distributed.map_sequences` (run by $TERRAMESH_PYTHON, else python3):
    /// the same DSM, robust fusion only, no merged mesh; report.json holds the run's summary and the
    /// refiner's decisions (no DSM error); the model and gate options reach the workers, which refine
    /// on their CPUs.
    #[arg(long, value_name = "ADDRESS")]
    pub ray: Option<String>,
    /// Output folder, replaced as a whole once every product is written: a failure leaves no partial
    /// DIR (a killed run may leave a hidden `.DIR.partial-PID` folder beside it, never DIR itself; the
    /// next run for DIR removes it).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Reconstruction method per keyframe [default: refine when a trained model and the images are
    /// present, else init].
    #[arg(long)]
    pub method: Option<Method>,
    /// Cell size of the fused height grid, metres [default: twice the ground sampling distance of the
    /// first keyframe, rounded down to 1, 2 or 5 x 10^k (0.5 m for the tiny preset)].
    #[arg(long, value_name = "M")]
    pub resolution: Option<f64>,
    /// Per-cell fusion rule: `robust` (ours: weighted median of the best views, image-position weights,
    /// keyframe gate) or `kalman` (the reference 1-D Kalman filter with range variance and gating).
    #[arg(long, default_value = "robust")]
    pub fusion: FusionArg,
    /// Also write hillshade.png, a shaded relief of the DSM.
    #[arg(long)]
    pub preview: bool,
    /// Depth PNG scale (metres = value / scale); default: the one in the dataset's manifest.json two
    /// folders up.
    #[arg(long, value_name = "S")]
    pub depth_scale: Option<f64>,
    /// Sparse depths to use: the `Pcds_N` folder's N.
    #[arg(long, default_value_t = 1000)]
    pub points: usize,
    /// Use the noiseless `Pcds_N_gt` sparse depths instead of the structure-from-motion ones.
    #[arg(long)]
    pub clean: bool,
    /// EPSG code of the world frame, when the poses are in a known projected CRS (recorded in the GeoTIFF).
    #[arg(long)]
    pub epsg: Option<u16>,
    /// Do not keep or write the merged keyframe meshes (merged.glb grows with the number of keyframes).
    #[arg(long)]
    pub no_merged_mesh: bool,
    #[command(flatten)]
    pub ingest: crate::ingest_cmd::IngestArgs,
    #[command(flatten)]
    pub init: InitArgs,
    #[command(flatten)]
    pub model: ModelArgs,
}

/// `--fusion` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum FusionArg {
    /// Ours.
    Robust,
    /// The reference.
    Kalman,
}


/// The DSM error of a map against a ground-truth DSM, over the ground-truth cells with a surface.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct DsmError {
    /// Mean |map - truth| over the cells both have, metres.
    pub mae_m: f64,
    /// Root mean square of the same, metres.
    pub rmse_m: f64,
    /// Cells both have / cells the truth has.
    pub coverage: f64,
    /// MAE of a flat plane at the mean true height over the same cells (what a map must beat).
    pub flat_mae_m: f64,
    /// RMSE of that plane.
    pub flat_rmse_m: f64,
    /// Cells compared.
    pub cells: usize,
}

/// Compares at the centre of every ground-truth cell: the map's cell containing it.
pub fn dsm_error(map: &DsmRaster, truth: &Dsm) -> DsmError {
    let mut pairs = Vec::new();
    let mut valid = 0usize;
    for row in 0..truth.height {
        for col in 0..truth.width {
            let t = truth.heights[(row * truth.width + col) as usize];
            if t.is_nan() {
                continue;
            }
            valid += 1;
            let p = truth.cell_centre(row, col);
            if let Some(m) = map.height_at(p.x, p.y) {
                pairs.push((m, t));
            }
        }
    }
    let n = pairs.len().max(1) as f64;
    let mean_t = pairs.iter().map(|p| p.1).sum::<f64>() / n;
    let mae = pairs.iter().map(|(m, t)| (m - t).abs()).sum::<f64>() / n;
    let rmse = (pairs.iter().map(|(m, t)| (m - t).powi(2)).sum::<f64>() / n).sqrt();
    let flat_mae = pairs.iter().map(|(_, t)| (mean_t - t).abs()).sum::<f64>() / n;
    let flat_rmse = (pairs.iter().map(|(_, t)| (mean_t - t).powi(2)).sum::<f64>() / n).sqrt();
    let (mae, rmse) = if pairs.is_empty() { (f64::NAN, f64::NAN) } else { (mae, rmse) };
    DsmError { mae_m: mae, rmse_m: rmse, coverage: pairs.len() as f64 / valid.max(1) as f64, flat_mae_m: flat_mae, flat_rmse_m: flat_rmse, cells: pairs.len() }
}

/// The progress bar, told by the pipeline.
struct Bar(ProgressBar);

impl MapProgress for Bar {
    fn skipped(&self, _id: &str, message: &str) {
        self.0.println(message);
    }

    fn keyframe_done(&self) {
        self.0.inc(1);
    }
}

/// `report.json`.
#[derive(serde::Serialize)]
struct Report {
    sequence: String,
    method: String,
    fusion: String,
    resolution_m: f64,
    points: usize,
    noisy: bool,
    frames: usize,
    frames_skipped: Vec<String>,
    tiles: usize,
    seconds: f64,
    frames_per_second: f64,
    map_update_ms_mean: f64,
    dsm_error: Option<DsmError>,
    /// What the learned refiner's mirror consensus and do-no-harm gate let through (method `refine`).
    #[serde(skip_serializing_if = "Option::is_none")]
    refiner: Option<terramesh_pipeline::RefinerSummary>,
    /// How the world frame was put on the Earth (a real flight's GPS alignment), when it was.
    georeference: Option<terramesh_ingest::GeorefSidecar>,
    /// Every input's georeference, in input order, when several were fused (the first is `georeference`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    flights: Vec<terramesh_ingest::GeorefSidecar>,
    files: Vec<String>,
}

/// Removes a partial output folder unless the map completed.
struct TempDir(Option<PathBuf>);
impl Drop for TempDir {
    fn drop(&mut self) {
        if let Some(p) = self.0.take() {
            let _ = std::fs::remove_dir_all(p);
        }
    }
}

/// Whether the process `pid` is known to have ended (only where `/proc` tells; elsewhere nothing is).
fn has_ended(pid: u32) -> bool {
    let proc = Path::new("/proc");
    proc.join("self").exists() && !proc.join(pid.to_string()).exists()
}

/// Tidies what killed runs for `out` left in `parent`: a `.NAME.partial-PID` folder is removed, and a
/// `.NAME.old-PID` folder (the previous output, moved aside just before a kill) goes back to `out` when
/// nothing took its place, else is removed. Folders of runs still going are left alone.
fn recover_from_killed_runs(parent: &Path, name: &str, out: &Path) {
    let Ok(entries) = std::fs::read_dir(parent) else { return };
    let mut left: Vec<(PathBuf, bool)> = entries
        .flatten()
        .filter_map(|e| {
            let file = e.file_name().to_string_lossy().into_owned();
            let rest = file.strip_prefix('.')?.strip_prefix(name)?;
            let (old, pid) = match (rest.strip_prefix(".partial-"), rest.strip_prefix(".old-")) {
                (Some(pid), _) => (false, pid),
                (None, Some(pid)) => (true, pid),
                (None, None) => return None,
            };
            has_ended(pid.parse().ok()?).then(|| (e.path(), old))
        })
        .collect();
    left.sort();
    for (path, old) in left {
        if old && !out.exists() && std::fs::rename(&path, out).is_ok() {
            continue;
        }
        let _ = std::fs::remove_dir_all(&path);
    }
}

/// `--ray`: the Python entry point with the same options; its output goes where `--out` says.
fn run_on_ray(a: &MapArgs, address: &str) -> Result<()> {
    if !a.ingest.colmap.is_empty() || !a.ingest.opensfm.is_empty() {
        bail!("--ray maps sequence folders; convert --colmap / --opensfm with `terramesh ingest` first");
    }
    if a.fusion != FusionArg::Robust {
        bail!("--ray maps with the robust fusion only (the kalman filter is sequential)");
    }
    if a.model.device == crate::methods::DeviceArg::Cuda {
        bail!("--ray refines on the workers' CPUs; leave out --device cuda");
    }
    // The same default as without --ray: the refiner where a model is at hand (every sequence has images).
    let method = a.method.unwrap_or_else(|| crate::methods::default_method(true, &a.model));
    let method = terramesh_pipeline::Method::from(method).to_string();
    if method == "refine" {
        a.model.source().gate_config().validate()?;
        if let Some(model) = &a.model.model {
            terramesh_pipeline::check_model_file(model)?;
        }
    }
    let init = a.init.options();
    let options = serde_json::json!({
        "sequences": a.seq, "out": a.out, "address": address, "method": method, "resolution": a.resolution,
        "depth_scale": a.depth_scale, "points": a.points, "clean": a.clean, "grid": init.grid, "epsg": a.epsg,
        "cog": a.ingest.cog, "model": a.model.model, "gate": a.model.gate.name(), "gate_tolerance": a.model.gate_tolerance, "consensus": a.model.consensus.name(),
        "passes": a.model.passes, "turns": a.model.turns,
    });
    let python = std::env::var_os("TERRAMESH_PYTHON").unwrap_or_else(|| "python3".into());
    let script = "import json, sys\nfrom terramesh import distributed\no = json.loads(sys.argv[1])\n\
        s = distributed.map_sequences(o.pop('sequences'), o.pop('out'), **o)\n\
        r = s['refiner']\n\
        kept = f\", refiner's offsets kept {100 * r['mean_kept']:.0f} % (least {100 * r['min_kept']:.0f} %, {len(r['mostly_rejected'])} keyframes under half)\" if r else ''\n\
        print(f\"map: {s['fused']} keyframes on Ray ({s['mosaic']} mosaic, {s['tiles']} tiles) in {s['seconds']['total']:.2f} s{kept}\", file=sys.stderr)\n";
    let status = std::process::Command::new(&python)
        .args(["-c", script, &options.to_string()])
        .status()
        .with_context(|| format!("cannot run {} (set TERRAMESH_PYTHON to the Python with the terramesh package)", Path::new(&python).display()))?;
    if !status.success() {
        bail!("terramesh.distributed.map_sequences failed ({status})");
    }
    Ok(())
}

/// Runs `terramesh map`.
pub fn run(a: MapArgs) -> Result<()> {
    if let Some(address) = &a.ray {
        return run_on_ray(&a, address);
    }
    let inputs = crate::ingest_cmd::prepare(&a.seq, &a.ingest, &a.out, a.points)?;
    let input = &inputs[0];
    let noisy = !a.clean;
    let mut seqs = Vec::with_capacity(inputs.len());
    for this in &inputs {
        let scale = match a.depth_scale.or(this.depth_scale) {
            Some(s) => s,
            None => {
                let root = this.seq_dir.parent().and_then(Path::parent).unwrap_or(Path::new("."));
                crate::evaluate::manifest_depth_scale(root)?
            }
        };
        crate::check_scale(scale)?;
        seqs.push(OpenedSequence::open(&this.seq_dir, scale, a.points, noisy)?);
    }
    let n_ids: usize = seqs.iter().map(|s| s.ids().len()).sum();
    let method = a.method.unwrap_or_else(|| crate::methods::default_method(true, &a.model));
    let refiner = load_refiner(&[method], &a.model)?;

    let out = a.out.clone();
    if out.exists() && !out.is_dir() {
        bail!("--out {} is a file; it must name a folder (replaced as a whole)", out.display());
    }
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).with_context(|| format!("cannot create {}", parent.display()))?;
    let name = out.file_name().with_context(|| format!("--out {} has no folder name", out.display()))?;
    recover_from_killed_runs(parent, &name.to_string_lossy(), &out);
    let tmp = parent.join(format!(".{}.partial-{}", name.to_string_lossy(), std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    let mut guard = TempDir(Some(tmp.clone()));

    let bar = ProgressBar::new(n_ids as u64).with_style(
        ProgressStyle::with_template("{msg:>6} [{bar:40}] {pos}/{len} keyframes, {per_sec}, {elapsed} (eta {eta})")?.progress_chars("=> "),
    );
    bar.set_message("map");
    let started = Instant::now();
    let fusion = match a.fusion {
        FusionArg::Robust => Fusion::Robust,
        FusionArg::Kalman => Fusion::Kalman,
    };
    let options = MapOptions {
        method: method.into(),
        init: a.init.options(),
        resolution_m: a.resolution,
        fusion,
        epsg: a.epsg.or(input.epsg()),
        crs_origin_m: input.crs_origin_m(),
        alignment_rms_m: input.alignment_rms_m(),
        keep_merged_mesh: !a.no_merged_mesh,
    };
    let bar = Bar(bar);
    let mapped = map_sequences(&seqs, &options, refiner, &bar);
    bar.0.finish_and_clear();
    let Mapped { map, skipped, update_s, refiner: decisions } = mapped?;
    let seq = seqs[0].sequence();
    let fused_s = started.elapsed().as_secs_f64();
    let export = write_outputs(&map, &tmp, &ExportOptions { preview: a.preview, merged_mesh: !a.no_merged_mesh, cog: a.ingest.cog }, &terramesh_map::NoProgress)?;
    let dsm_error = if seqs.len() == 1 && seq.dir().join("dsm.json").is_file() {
        let truth = Dsm::read(seq.dir(), "dsm")?;
        Some(dsm_error(&map.dsm()?, &truth))
    } else {
        None
    };
    let fused = map.frames();
    let report = Report {
        sequence: seqs.iter().map(|s| s.sequence().dir().display().to_string()).collect::<Vec<_>>().join(", "),
        method: method.to_string(),
        fusion: map.config().fusion.to_string(),
        resolution_m: map.config().resolution_m,
        points: a.points,
        noisy,
        frames: fused,
        frames_skipped: skipped,
        tiles: map.tile_count(),
        seconds: fused_s,
        frames_per_second: n_ids as f64 / fused_s,
        map_update_ms_mean: 1e3 * update_s / fused.max(1) as f64,
        dsm_error,
        refiner: terramesh_pipeline::RefinerSummary::of(decisions),
        georeference: input.georef.clone(),
        flights: if inputs.len() > 1 { inputs.iter().filter_map(|p| p.georef.clone()).collect() } else { Vec::new() },
        files: export.files.iter().filter_map(|p| p.file_name()).map(|n| n.to_string_lossy().into_owned()).collect(),
    };
    terramesh_mesh::io::write_atomic(&tmp.join("report.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
    // Swap the finished folder in; an older output goes only once the new one is in place.
    let old = parent.join(format!(".{}.old-{}", name.to_string_lossy(), std::process::id()));
    let had_old = out.exists();
    if had_old {
        std::fs::rename(&out, &old).with_context(|| format!("cannot move the previous {} aside", out.display()))?;
    }
    std::fs::rename(&tmp, &out).with_context(|| format!("cannot rename {} to {}", tmp.display(), out.display()))?;
    guard.0 = None;
    if had_old {
        let _ = std::fs::remove_dir_all(&old);
    }
    let error = match &report.dsm_error {
        Some(e) => format!(
            ", DSM vs ground truth: MAE {:.3} m, RMSE {:.3} m, coverage {:.3} (flat plane: MAE {:.3} m)",
            e.mae_m, e.rmse_m, e.coverage, e.flat_mae_m
        ),
        None => String::new(),
    };
    let kept = match &report.refiner {
        Some(r) => format!(
            ", refiner's offsets kept {:.0} % (least {:.0} %, {} keyframes under half)",
            100.0 * r.mean_kept,
            100.0 * r.min_kept,
            r.mostly_rejected.len()
        ),
        None => String::new(),
    };
    eprintln!(
        "map: {fused} keyframes ({method}, {} fusion, {} m cells, {} tiles) in {fused_s:.2} s = {:.1} keyframes/s, map update {:.2} ms{kept}{error} -> {}",
        report.fusion,
        report.resolution_m,
        report.tiles,
        report.frames_per_second,
        report.map_update_ms_mean,
        out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dsm_error_is_zero_on_the_truth_itself() {
        let truth = Dsm { min_x: 0.0, max_y: 2.0, resolution_m: 1.0, width: 2, height: 2, heights: vec![1.0, 2.0, f64::NAN, 4.0] };
        let map = DsmRaster {
            min_x: 0.0,
            max_y: 2.0,
            resolution_m: 1.0,
            width: 2,
            height: 2,
            heights: vec![1.0, 2.0, 3.0, 4.0],
            variance: vec![0.0; 4],
            colors: vec![[0; 3]; 4],
            has_color: vec![false; 4],
        };
        let e = dsm_error(&map, &truth);
        assert_eq!((e.mae_m, e.cells, e.coverage), (0.0, 3, 1.0));
    }
}
