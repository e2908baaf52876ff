//! The `terramesh` command-line tool: reconstruct a keyframe mesh from sparse depth, evaluate any mesh
//! against ground-truth depth, evaluate whole datasets (the paper's Table I), fuse a sequence into the
//! global map (`map`) and draw the paper's Fig. 4 (`figure`).

mod bench;
mod cli_camera;
mod evaluate;
mod figure;
mod ingest_cmd;
mod map_cmd;
mod metrics;
mod methods;
mod sfm_cmd;
mod train;

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use terramesh_data::image_io::{image_size, read_depth_png, read_rgb, read_sparse_png};
use terramesh_mesh::io::{MeshFormat, read_mesh, write_mesh};

use crate::cli_camera::CameraArgs;
use crate::methods::{InitArgs, Method, ModelArgs, Reconstructor};

/// Metric terrain meshes from aerial keyframes (Feng & Atanasov, ICRA 2021, made fast).
#[derive(Parser)]
#[command(name = "terramesh", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Build the mesh of one keyframe from its sparse depth PNG (or a file of tracked points) and write it
    /// as OBJ, PLY or GLB.
    Reconstruct(ReconstructArgs),
    /// Score a mesh (camera frame; any OBJ / PLY / GLB) against a ground-truth depth PNG: l2, l3, coverage.
    Eval(EvalArgs),
    /// Reconstruct and score every keyframe of a dataset split with several methods; print Table I.
    Evaluate(evaluate::EvaluateArgs),
    /// Train the learned refiner on a dataset (train / val splits); writes checkpoints and a log.
    Train(train::TrainArgs),
    /// Reconstruct every keyframe of a sequence, move it to the world frame and fuse it into the global
    /// map: merged mesh (GLB), fused DSM (GeoTIFF + variance + JSON sidecar, GLB terrain), orthophoto.
    Map(map_cmd::MapArgs),
    /// Structure from motion (COLMAP through pycolmap) on a folder of drone images into WORKDIR/sparse/0,
    /// resuming a killed run; with --map it goes on into `terramesh map` (WORKDIR/map).
    Sfm(sfm_cmd::SfmArgs),
    /// Draw the paper's Fig. 4 for some keyframes: RGB, sparse depth, SD-tri, initialised, ground truth.
    Figure(figure::FigureArgs),
    /// Where TerraMesh stands: the paper's Table I on a dataset's test split (every column of the paper
    /// plus ours), the global map's DSM error, and per-stage timings against the original dense solver
    /// and the paper's gradient descent; writes results.md, results.json and plots.
    Bench(bench::BenchArgs),
}

#[derive(clap::Args)]
struct ReconstructArgs {
    /// Sparse depth: a 16-bit grey PNG, metres = value / depth-scale, 0 = no measurement. Its size is the image size.
    #[arg(long, value_name = "SPARSE.png", required_unless_present = "points", conflicts_with = "points")]
    sparse: Option<PathBuf>,
    /// Sparse depths as points instead of --sparse, what a feature tracker gives: a text file of one
    /// `u v depth_m` per line (comma or blank separated; pixel (row i, col j) spans u in [j, j + 1),
    /// v in [i, i + 1), so sub-pixel positions are kept); `#` comments and a header line are skipped.
    /// The image size is --image's, else the --camera file's, else --size.
    #[arg(long, value_name = "POINTS.csv")]
    points: Option<PathBuf>,
    /// Image size for --points with --intrinsics and no --image.
    #[arg(long, value_name = "W,H", requires = "points")]
    size: Option<String>,
    /// Depth PNG scale: metres = value / scale (64 for WHU-like data, 100 for SensatUrban-like data).
    #[arg(long, value_name = "S")]
    depth_scale: Option<f64>,
    #[command(flatten)]
    camera: CameraArgs,
    /// The keyframe's RGB image (PNG or JPEG, the sparse depth's size); the refiner needs it.
    #[arg(long, value_name = "RGB.png")]
    image: Option<PathBuf>,
    /// Reconstruction method: `refine` (the learned refiner on the initial mesh), `init` (fast
    /// sparse-linear initialiser on a regular grid), `sdtri` (Delaunay triangulation of the sparse
    /// pixels, the paper's baseline), or an `init-*` preset [default: refine when --image is given and
    /// a model is found, else init].
    #[arg(long)]
    method: Option<Method>,
    #[command(flatten)]
    init: InitArgs,
    #[command(flatten)]
    model: ModelArgs,
    /// Output mesh in the camera frame; the extension picks the format (.obj, .ply, .glb).
    #[arg(long, value_name = "MESH")]
    out: PathBuf,
}

#[derive(clap::Args)]
struct EvalArgs {
    /// The mesh to score, in the camera frame of the depth image (.obj, .ply or .glb).
    #[arg(long, value_name = "MESH")]
    mesh: PathBuf,
    /// Ground-truth depth: a 16-bit grey PNG, metres = value / depth-scale, 0 = invalid.
    #[arg(long, value_name = "DEPTH.png")]
    gt_depth: PathBuf,
    /// Depth PNG scale: metres = value / scale.
    #[arg(long, value_name = "S")]
    depth_scale: f64,
    #[command(flatten)]
    camera: CameraArgs,
    /// Print one JSON object with exactly the keys l2, l3 and coverage.
    #[arg(long)]
    json: bool,
    /// Chamfer samples on each side of l3.
    #[arg(long, default_value_t = terramesh_loss::DEFAULT_SAMPLES)]
    samples: usize,
    /// Seed of the l3 samples (fixed for evaluation so that numbers are comparable).
    #[arg(long, default_value_t = metrics::EVAL_SEED)]
    seed: u64,
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Reconstruct(a) => reconstruct(a),
        Command::Eval(a) => eval(a),
        Command::Evaluate(a) => evaluate::run(a),
        Command::Train(a) => train::run(a),
        Command::Map(a) => map_cmd::run(a),
        Command::Sfm(a) => sfm_cmd::run(a),
        Command::Figure(a) => figure::run(a),
        Command::Bench(a) => bench::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn check_scale(scale: f64) -> Result<()> {
    if !(scale.is_finite() && scale > 0.0) {
        bail!("--depth-scale must be a finite number > 0, got {scale}");
    }
    Ok(())
}

/// `--points`: one `u v depth_m` per line (comma or blank separated), `#` comments and a first line
/// that is not numbers (a header) skipped.
fn read_points(path: &std::path::Path) -> Result<Vec<terramesh_init::DepthMeasurement>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut points = Vec::new();
    let mut seen_data = false;
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(|c: char| c == ',' || c.is_whitespace()).filter(|f| !f.is_empty()).collect();
        let values: Option<Vec<f64>> = fields.iter().map(|f| f.parse::<f64>().ok()).collect();
        match values {
            Some(v) if v.len() == 3 => points.push(terramesh_init::DepthMeasurement::new(v[0], v[1], v[2])),
            Some(v) => bail!("{} line {}: want `u v depth_m`, got {} values", path.display(), n + 1, v.len()),
            None if !seen_data => {} // a header
            None => bail!("{} line {}: `{line}` is not three numbers `u v depth_m`", path.display(), n + 1),
        }
        seen_data = true;
    }
    if points.is_empty() {
        bail!("{} holds no points (one `u v depth_m` per line)", path.display());
    }
    Ok(points)
}

/// What `git ARGS` prints in the working directory, trimmed; `None` without git or outside a repository.
fn git_output(args: &[&str]) -> Option<String> {
    let out = std::process::Command::new("git").args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// `--size W,H`.
fn parse_size(text: &str) -> Result<(u32, u32)> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    match parts[..] {
        [w, h] => match (w.parse::<u32>(), h.parse::<u32>()) {
            (Ok(w), Ok(h)) if w > 0 && h > 0 => Ok((w, h)),
            _ => bail!("--size needs two whole numbers > 0 W,H, got `{text}`"),
        },
        _ => bail!("--size needs W,H, got `{text}`"),
    }
}

fn reconstruct(a: ReconstructArgs) -> Result<()> {
    if let Some(scale) = a.depth_scale {
        check_scale(scale)?;
    }
    // Refuse an unknown extension before doing any work, so nothing is half-written.
    MeshFormat::from_path(&a.out)?;
    let method = a.method.unwrap_or_else(|| methods::default_method(a.image.is_some(), &a.model));
    if method == Method::Refine {
        if a.image.is_none() {
            bail!("--method refine needs the keyframe's RGB image: give --image RGB.png");
        }
        methods::check_model_file(&a.model.path())?;
    }
    let rgb = match (&a.image, method.needs_image()) {
        (Some(path), true) => Some(read_rgb(path)?),
        _ => None,
    };
    let (source, measurements, size) = match (&a.sparse, &a.points) {
        (Some(path), _) => {
            let sparse = read_sparse_png(path, a.depth_scale.context("--sparse needs --depth-scale")?)?;
            (path, methods::measurements(&sparse), Some((sparse.width, sparse.height)))
        }
        (None, Some(path)) => {
            let size = match (&rgb, &a.image) {
                (Some(rgb), _) => Some((rgb.width, rgb.height)),
                // The method does not look at the image: its header gives the size, nothing is decoded.
                (None, Some(image)) => Some(image_size(image)?),
                (None, None) => None,
            };
            (path, read_points(path)?, size)
        }
        (None, None) => bail!("give --sparse SPARSE.png or --points POINTS.csv"),
    };
    // With --points and no image: the --camera file's size, else --size.
    let camera = a.camera.resolve_or(size, || {
        parse_size(a.size.as_deref().context("--points needs the image size: give --image, --camera Cams/NNNN.txt or --size W,H")?)
    })?;
    let (width, height) = (camera.width, camera.height);
    if let (Some(rgb), Some(path)) = (&rgb, &a.image)
        && (rgb.width, rgb.height) != (width, height)
    {
        bail!("{} is {} x {}, but the sparse depth {} is {width} x {height}", path.display(), rgb.width, rgb.height, source.display());
    }
    let refiner = methods::load_refiner(&[method], &a.model)?;
    let mut reconstructor = Reconstructor::new(method.into(), &a.init.options(), camera, refiner)?;
    let started = Instant::now();
    let out = reconstructor
        .reconstruct_keyframe(&measurements, rgb.as_ref().map(|r| r.pixels.as_slice()))
        .with_context(|| format!("reconstructing {}", source.display()))?;
    let elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
    write_mesh(&a.out, &out.mesh)?;
    eprintln!(
        "{}: {} vertices, {} faces from {} of {} measurements ({}) in {elapsed_ms:.2} ms -> {}",
        method,
        out.mesh.vertices.len(),
        out.mesh.faces.len(),
        out.used,
        measurements.len(),
        out.note,
        a.out.display()
    );
    Ok(())
}

fn eval(a: EvalArgs) -> Result<()> {
    check_scale(a.depth_scale)?;
    let mesh = read_mesh(&a.mesh)?;
    let depth = read_depth_png(&a.gt_depth, a.depth_scale)?;
    let camera = a.camera.resolve(depth.width, depth.height)?;
    let target = metrics::Target::new(&depth.depth_m, &camera, a.samples, a.seed)
        .with_context(|| format!("building the l3 target from {}", a.gt_depth.display()))?;
    let m = target.score(&mesh).with_context(|| format!("scoring {}", a.mesh.display()))?;
    if a.json {
        println!("{}", serde_json::to_string(&m)?);
    } else {
        println!("l2 {:.6}\nl3 {:.6}\ncoverage {:.6}", m.l2, m.l3, m.coverage);
    }
    Ok(())
}
