//! `terramesh evaluate`: every keyframe of a split, every method, every sparse-depth variant, scored with
//! the DESIGN.md metrics and summarised as the paper's Table I.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use terramesh_data::Dataset;
use terramesh_mesh::Camera;
use terramesh_mesh::io::write_mesh;

use crate::methods::{InitArgs, Method, ModelArgs, Reconstructor, load_refiner, measurements};
use crate::metrics::{EVAL_SEED, Metrics, Target};

/// Which sparse depths to evaluate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Noise {
    /// `Pcds_N_gt`: ground-truth depth at the SfM feature pixels.
    Clean,
    /// `Pcds_N`: the structure-from-motion depths.
    Noisy,
    /// Both.
    Both,
}

/// Options of `terramesh evaluate`.
#[derive(clap::Args)]
pub struct EvaluateArgs {
    /// Dataset root in the TerrainMesh_Data layout (`split/seq/{Cams,Images,Depths,Pcds_N,Pcds_N_gt}`).
    #[arg(long, value_name = "DIR")]
    data: PathBuf,
    /// Depth PNG scale (metres = value / scale); default: the one in the dataset's manifest.json.
    #[arg(long, value_name = "S")]
    depth_scale: Option<f64>,
    /// Split to evaluate.
    #[arg(long, default_value = "test")]
    split: String,
    /// Methods, comma separated (sdtri, init, init-ls, init-original, init-huber, refine; refine reads
    /// `Images/`).
    #[arg(long, value_delimiter = ',', default_value = "sdtri,init")]
    methods: Vec<Method>,
    /// Sparse-depth counts N (the `Pcds_N` folders), comma separated.
    #[arg(long, value_delimiter = ',', default_value = "1000")]
    points: Vec<usize>,
    /// Noiseless (`Pcds_N_gt`), noisy SfM (`Pcds_N`) or both.
    #[arg(long, default_value = "both")]
    noise: Noise,
    #[command(flatten)]
    init: InitArgs,
    #[command(flatten)]
    model: ModelArgs,
    /// Write every reconstructed mesh (PLY, camera frame) under DIR/<method>/<N>[-noisy]/<seq>/NNNN.ply.
    #[arg(long, value_name = "DIR")]
    meshes: Option<PathBuf>,
    /// Write the summary table (Markdown) to this file.
    #[arg(long, value_name = "FILE")]
    table: Option<PathBuf>,
    /// Write every per-frame score (JSON) to this file.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Evaluate at most this many keyframes per sequence (0 = all).
    #[arg(long, default_value_t = 0)]
    max_frames: usize,
}

/// The score of one (frame, method, variant).
#[derive(serde::Serialize)]
struct FrameScore {
    sequence: String,
    frame: String,
    method: String,
    points: usize,
    noisy: bool,
    measurements: usize,
    vertices: usize,
    millis: f64,
    #[serde(flatten)]
    metrics: Metrics,
    /// l2 over the pixels the SD-tri mesh of the same keyframe covers (when sdtri is among the methods):
    /// SD-tri covers only the convex hull of its points, the grid meshes the whole image.
    #[serde(skip_serializing_if = "Option::is_none")]
    l2_sdtri_pixels: Option<f64>,
}

/// Reads the depth scale from `root/manifest.json` (`config.camera.depth_scale` as terramesh-gen-dataset
/// writes it, or a top-level `depth_scale`).
pub(crate) fn manifest_depth_scale(root: &Path) -> Result<f64> {
    let path = root.join("manifest.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("no --depth-scale given and cannot read {}", path.display()))?;
    let json: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    json.pointer("/config/camera/depth_scale")
        .or_else(|| json.get("depth_scale"))
        .and_then(serde_json::Value::as_f64)
        .with_context(|| format!("{} has no numeric `depth_scale`; pass --depth-scale", path.display()))
}

/// Runs the evaluation.
pub fn run(a: EvaluateArgs) -> Result<()> {
    let scale = match a.depth_scale {
        Some(s) => s,
        None => manifest_depth_scale(&a.data)?,
    };
    crate::check_scale(scale)?;
    let dataset = Dataset::open(&a.data, scale)?;
    let sequences = dataset.sequences(&a.split)?;
    if sequences.is_empty() {
        bail!("split `{}` of {} has no sequences", a.split, a.data.display());
    }
    let variants: Vec<(usize, bool)> = a
        .points
        .iter()
        .flat_map(|&n| match a.noise {
            Noise::Clean => vec![(n, false)],
            Noise::Noisy => vec![(n, true)],
            Noise::Both => vec![(n, false), (n, true)],
        })
        .collect();
    let mut frames = Vec::new();
    for seq in &sequences {
        let mut ids = seq.frame_ids()?;
        if a.max_frames > 0 {
            ids.truncate(a.max_frames);
        }
        frames.extend(ids.into_iter().map(|id| (seq, id)));
    }
    let refiner = load_refiner(&a.methods, &a.model)?;
    let bar = ProgressBar::new(frames.len() as u64).with_style(
        ProgressStyle::with_template("{msg:>10} [{bar:40}] {pos}/{len} keyframes, {elapsed} (eta {eta})")?
            .progress_chars("=> "),
    );
    bar.set_message("evaluate");
    let mut reconstructors: Vec<Reconstructor> = Vec::new();
    let mut cameras: Vec<Camera> = Vec::new();
    let mut scores = Vec::new();
    let mut skipped: BTreeMap<String, usize> = BTreeMap::new();
    for (seq, id) in &frames {
        let cams = seq.read_cams(id)?;
        let depth = seq.read_depth(id)?;
        let camera = cams.camera;
        if !cameras.contains(&camera) {
            cameras.push(camera);
        }
        let target = Target::new(&depth.depth_m, &camera, terramesh_loss::DEFAULT_SAMPLES, EVAL_SEED)
            .with_context(|| format!("{}/{id}: building the l3 target", seq.name()))?;
        if reconstructors.first().is_none_or(|r| r.camera() != &camera) {
            reconstructors =
                a.methods.iter().map(|&m| Reconstructor::new(m.into(), &a.init.options(), camera, refiner.clone()).map_err(anyhow::Error::from)).collect::<Result<_>>()?;
        }
        let rgb = if a.methods.iter().any(|m| m.needs_image()) { Some(seq.read_image(id)?) } else { None };
        for &(n, noisy) in &variants {
            let sparse = match seq.read_sparse(id, n, noisy) {
                Ok(s) => s,
                Err(e) => {
                    *skipped.entry(format!("{} (N = {n}, noisy = {noisy}): {e}", seq.name())).or_default() += 1;
                    continue;
                }
            };
            let meas = measurements(&sparse);
            let first = scores.len();
            let mut meshes = Vec::new();
            for r in reconstructors.iter_mut() {
                let started = Instant::now();
                let out = r.reconstruct_keyframe(&meas, rgb.as_ref().map(|i| i.pixels.as_slice()));
                let millis = started.elapsed().as_secs_f64() * 1e3;
                let out = match out {
                    Ok(o) => o,
                    Err(e) => {
                        *skipped.entry(format!("{} failed: {e:#}", r.method())).or_default() += 1;
                        continue;
                    }
                };
                let metrics = match target.score(&out.mesh) {
                    Ok(m) => m,
                    Err(e) => {
                        *skipped.entry(format!("{} not scorable: {e:#}", r.method())).or_default() += 1;
                        continue;
                    }
                };
                if let Some(dir) = &a.meshes {
                    let variant = if noisy { format!("{n}-noisy") } else { n.to_string() };
                    let path = dir.join(r.method().to_string()).join(variant).join(seq.name()).join(format!("{id}.ply"));
                    std::fs::create_dir_all(path.parent().expect("mesh path has a parent"))?;
                    write_mesh(&path, &out.mesh)?;
                }
                scores.push(FrameScore {
                    sequence: seq.name().to_string(),
                    frame: id.clone(),
                    method: r.method().to_string(),
                    points: n,
                    noisy,
                    measurements: meas.len(),
                    vertices: out.mesh.vertices.len(),
                    millis,
                    metrics,
                    l2_sdtri_pixels: None,
                });
                meshes.push((r.method(), out.mesh));
            }
            // Every method again, on the pixels SD-tri covers.
            if let Some((_, sdtri)) = meshes.iter().find(|(m, _)| *m == terramesh_pipeline::Method::Sdtri) {
                let mask = crate::metrics::covered_pixels(sdtri, &camera)?;
                for (score, (_, mesh)) in scores[first..].iter_mut().zip(&meshes) {
                    score.l2_sdtri_pixels = crate::metrics::l2_on(mesh, &camera, &depth.depth_m, &mask)?;
                }
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    for (why, count) in &skipped {
        eprintln!("skipped {count} x {why}");
    }
    if scores.is_empty() {
        bail!("nothing could be evaluated in split `{}` of {}", a.split, a.data.display());
    }
    let table = summary_table(&scores, &a, &cameras, frames.len());
    print!("{table}");
    if let Some(path) = &a.table {
        terramesh_mesh::io::write_atomic(path, table.as_bytes())?;
        eprintln!("table written to {}", path.display());
    }
    if let Some(path) = &a.json {
        terramesh_mesh::io::write_atomic(path, serde_json::to_string_pretty(&scores)?.as_bytes())?;
        eprintln!("per-frame scores written to {}", path.display());
    }
    Ok(())
}

/// The median of `v` (NaN when empty).
pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// ` of 512 x 512 px (f = 512 px)` for one camera model; a mixed split names every model, since the
/// means then pool keyframes of different scales.
fn camera_phrase(cameras: &[Camera]) -> String {
    let one = |c: &Camera| format!("{} x {} px (f = {:.0} px)", c.width, c.height, c.fx);
    match cameras {
        [] => String::new(),
        [c] => format!(" of {}", one(c)),
        several if several.len() <= 3 => {
            format!(" of {} camera models ({}; means pool them)", several.len(), several.iter().map(one).collect::<Vec<_>>().join("; "))
        }
        several => format!(" of {} camera models (means pool them)", several.len()),
    }
}

/// Table I layout: one row per (metric, N, noise), one column per method; means over keyframes.
fn summary_table(scores: &[FrameScore], a: &EvaluateArgs, cameras: &[Camera], frames: usize) -> String {
    let methods: Vec<String> = a.methods.iter().map(ToString::to_string).collect();
    let mut groups: BTreeMap<(usize, bool, String), Vec<&FrameScore>> = BTreeMap::new();
    for s in scores {
        groups.entry((s.points, s.noisy, s.method.clone())).or_default().push(s);
    }
    let mut rows: Vec<(usize, bool)> = groups.keys().map(|(n, noisy, _)| (*n, *noisy)).collect();
    rows.dedup();
    let mut out = String::new();
    let _ = writeln!(
        out,
        "Split `{}` of `{}`: {frames} keyframes{}; grid {} x {} for the initialiser. Means over keyframes (metres); time = median per keyframe{}.\n",
        a.split,
        a.data.display(),
        camera_phrase(cameras),
        a.init.grid,
        a.init.grid,
        if a.methods.contains(&Method::Sdtri) {
            "; *l2 on SD-tri's pixels*: every method scored only where the SD-tri mesh covers the image (the convex hull of its points), so that SD-tri's partial coverage is compared fairly"
        } else {
            ""
        },
    );
    let header = |out: &mut String, first: &str| {
        let _ = writeln!(out, "| {first} | sparse points | {} |", methods.join(" | "));
        let _ = writeln!(out, "|---|---|{}", "---|".repeat(methods.len()));
    };
    type Pick = fn(&FrameScore) -> f64;
    let with_sdtri = a.methods.contains(&Method::Sdtri);
    let blocks: [(&str, Pick, bool); 5] = [
        ("l2", |s| s.metrics.l2, true),
        ("l2 on SD-tri's pixels", |s| s.l2_sdtri_pixels.unwrap_or(f64::NAN), true),
        ("l3", |s| s.metrics.l3, true),
        ("coverage", |s| s.metrics.coverage, true),
        ("time (ms)", |s| s.millis, false),
    ];
    header(&mut out, "metric");
    for (name, pick, mean) in blocks {
        if name.starts_with("l2 on") && !with_sdtri {
            continue;
        }
        for &(n, noisy) in &rows {
            let cells: Vec<String> = methods
                .iter()
                .map(|m| match groups.get(&(n, noisy, m.clone())) {
                    Some(g) if g.iter().any(|s| pick(s).is_finite()) => {
                        // Keyframes where a value is undefined (no SD-tri pixel) are left out of its mean.
                        let v: Vec<f64> = g.iter().map(|s| pick(s)).filter(|v| v.is_finite()).collect();
                        let x = if mean { v.iter().sum::<f64>() / v.len() as f64 } else { median(v) };
                        format!("{x:.3}")
                    }
                    _ => "—".into(),
                })
                .collect();
            let label = if noisy { format!("{n}+noise") } else { n.to_string() };
            let _ = writeln!(out, "| {name} | {label} | {} |", cells.join(" | "));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A split flown with two camera models says so instead of naming the first keyframe's camera.
    #[test]
    fn the_table_header_names_every_camera_model() {
        let sensat = Camera::new(256.0, 256.0, 128.0, 128.0, 256, 256).unwrap();
        let whu = Camera::new(1280.0, 1280.0, 128.0, 128.0, 256, 256).unwrap();
        assert_eq!(camera_phrase(&[]), "");
        assert_eq!(camera_phrase(&[sensat]), " of 256 x 256 px (f = 256 px)");
        assert_eq!(
            camera_phrase(&[sensat, whu]),
            " of 2 camera models (256 x 256 px (f = 256 px); 256 x 256 px (f = 1280 px); means pool them)"
        );
        let many: Vec<Camera> = (0..4).map(|k| Camera::new(100.0 + f64::from(k), 100.0, 64.0, 64.0, 128, 128).unwrap()).collect();
        assert_eq!(camera_phrase(&many), " of 4 camera models (means pool them)");
    }
}
