//! `terramesh-gen-dataset`: generates a synthetic aerial dataset in the TerrainMesh_Data layout.

use std::path::PathBuf;
use std::sync::Mutex;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use terramesh_synth::capture::CaptureSpec;
use terramesh_synth::generate::{CameraSpec, GenConfig, Preset, Progress, SplitSpec, Stage};
use terramesh_synth::sfm::{Alignment, default_python};
use terramesh_synth::world::{AppearanceFamily, SceneKind};

#[derive(Clone, Copy, Debug, ValueEnum)]
enum PresetArg {
    /// 2 sequences (train, test) of 3 x 3 keyframes at 256 x 256: tests and the demo, under a minute.
    Tiny,
    /// 8 sequences (5 / 1 / 2) of 6 x 5 keyframes at 256 x 256: training on a CPU.
    Small,
    /// The paper's 20 sequences (14 / 2 / 4) of 10 x 20 keyframes at 512 x 512.
    Paper,
    /// The paper's sweep with a SensatUrban-like camera (512 x 512, f = 512, 50-90 m, scale 100) and
    /// the drone capture model (noise, blur, vignetting, exposure, JPEG 90, photogrammetric holes),
    /// over urban, suburban and rural scenes, with campus held out for val-xd / test-xd.
    Sensat,
    /// `sensat` with 2 sequences (train: campus, test: urban) of 3 x 3 keyframes.
    SensatTiny,
    /// CPU training: 39 sequences (27 / 2 / 4 and 2 / 4 cross-domain) of 6 x 5 keyframes at 256 x 256,
    /// SensatUrban-like and WHU-like cameras mixed in every split, depth scale 100, the drone capture model.
    TrainCpu,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum CaptureArg {
    /// The rendering as it is (no noise, blur, JPEG or holes).
    Clean,
    /// A small drone camera and a photogrammetric render (noise, blur, vignetting, exposure and white
    /// balance jitter, JPEG 90, holes).
    Drone,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum CameraArg {
    /// WHU-like: f = 2560 px at 512 px, ~500 m depth, depth scale 64.
    Whu,
    /// SensatUrban-like: f = 512 px at 512 px, ~65 m depth, depth scale 100.
    Sensat,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum AlignArg {
    /// Umeyama similarity on the camera centres only.
    Centres,
    /// Centres, then rigid refinement of the points against the ground-truth depth.
    CentresThenDepth,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum KindArg {
    Urban,
    Suburban,
    Rural,
    Campus,
}

/// Generate a synthetic aerial dataset in the TerrainMesh_Data layout
/// (split/seq/{Cams,Images,Depths,Pcds_N,Pcds_N_gt}/NNNN.*, plus dsm.png/dsm.json per sequence and
/// manifest.json at the root).
///
/// Every sequence is a procedural world (urban, suburban, rural or campus; terrain relief with hills and
/// slopes, buildings with flat parapeted, gabled and hipped roofs, courtyard buildings, trees of mixed
/// height with irregular crowns, roads, cars, ponds, lawns with footpaths, car parks, plazas) flown in the paper's sweeping grid pattern (75 % row and 80 %
/// column overlap, near-nadir with small attitude noise). Noisy sparse depth comes from COLMAP
/// (pycolmap 4.2.1) run on each keyframe and its four grid neighbours, aligned to the reference poses
/// (Umeyama on the camera centres, then by default a rigid refinement against the ground-truth depth,
/// as the paper's pipeline refined its OpenSfM alignment); Pcds_N_gt holds the ground-truth depth at
/// the same pixels. In sensat, sensat-tiny and train-cpu two named top-ups give the SfM depths real SfM's
/// statistics: densification to the full N with structures in proportion to their area, and errors
/// shaped like real ones (by distance to depth edges, behind the surface, clustered, bad on glass).
/// Every sequence draws its sun, skylight, season, haze and camera response from an appearance family;
/// the training presets' cross-domain splits (val-xd, test-xd) hold a world kind (campus) and families
/// (dry, winter) that no other split has. SfM needs a Python with pycolmap 4.2.1 (--python or $TERRAMESH_PYTHON). The same
/// options and seed reproduce the same files byte for byte (all but timing.json); an interrupted run
/// resumes where it stopped.
#[derive(Debug, Parser)]
#[command(name = "terramesh-gen-dataset", version, verbatim_doc_comment)]
struct Args {
    /// Output folder (created if needed; an existing generation there is resumed).
    #[arg(long, short)]
    out: PathBuf,
    /// Size preset; the options below override its parts.
    #[arg(long, value_enum, default_value = "tiny")]
    preset: PresetArg,
    /// Master seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Camera model (intrinsics, flying height, depth scale).
    #[arg(long, value_enum)]
    camera: Option<CameraArg>,
    /// Image size in pixels (square); the focal length scales with it to keep the field of view.
    #[arg(long)]
    size: Option<u32>,
    /// Flying height above the mean terrain, metres.
    #[arg(long)]
    altitude: Option<f64>,
    /// 16-bit depth values per metre in the PNGs (64 WHU, 100 SensatUrban).
    #[arg(long)]
    depth_scale: Option<f64>,
    /// Sequences in the train split.
    #[arg(long)]
    train: Option<usize>,
    /// Sequences in the val split.
    #[arg(long)]
    val: Option<usize>,
    /// Sequences in the test split.
    #[arg(long)]
    test: Option<usize>,
    /// Sequences in the cross-domain validation split (val-xd: the held-out world kind, campus, and
    /// appearance families, dry and winter, that the other splits never have).
    #[arg(long)]
    val_xd: Option<usize>,
    /// Sequences in the cross-domain test split (test-xd, as val-xd).
    #[arg(long)]
    test_xd: Option<usize>,
    /// Scene kinds cycled over the sequences of the in-domain splits (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',')]
    kinds: Option<Vec<KindArg>>,
    /// Appearance families cycled over the sequences of the in-domain splits (comma-separated: summer,
    /// spring, autumn, dry, overcast, winter). Each fixes the ranges of sun elevation, skylight (shadow
    /// darkness), season of the vegetation, haze and camera response.
    #[arg(long, value_delimiter = ',')]
    families: Option<Vec<AppearanceFamily>>,
    /// Keyframes per row of the sweep.
    #[arg(long)]
    per_row: Option<usize>,
    /// Rows of the sweep (keyframes per column).
    #[arg(long)]
    rows: Option<usize>,
    /// Sparse-depth sizes N (comma-separated).
    #[arg(long, value_delimiter = ',')]
    counts: Option<Vec<usize>>,
    /// Supersampling factor for anti-aliased RGB (1-4).
    #[arg(long)]
    supersample: Option<u32>,
    /// Also write Meshes/NNNN.ply (the visible ground-truth surface in the camera frame).
    #[arg(long)]
    meshes: bool,
    /// Skip structure from motion: write only the noiseless Pcds_N_gt, at random pixels.
    #[arg(long)]
    no_sfm: bool,
    /// Python interpreter with pycolmap 4.2.1 [default: $TERRAMESH_PYTHON, else python3].
    #[arg(long)]
    python: Option<String>,
    /// Threads for SfM feature extraction and matching (-1 = all; the default 1 keeps the output
    /// bit-identical from run to run).
    #[arg(long)]
    sfm_threads: Option<i32>,
    /// SfM sees keyframes rendered this many times sharper (1-4; feature positions scale back).
    #[arg(long)]
    sfm_image_scale: Option<u32>,
    /// How SfM reconstructions are aligned: camera centres only (Umeyama), or centres then a rigid
    /// refinement against the ground-truth depth (as the paper's pipeline did with coloured ICP).
    #[arg(long, value_enum)]
    sfm_alignment: Option<AlignArg>,
    /// Capture model (the preset's by default).
    #[arg(long, value_enum)]
    capture: Option<CaptureArg>,
    /// No photogrammetric holes (keeps the rest of the capture model).
    #[arg(long)]
    no_holes: bool,
    /// Also write one contact sheet PNG per sequence (preview/<split>_<seq>.png in the output folder).
    #[arg(long)]
    preview: bool,
    /// No top-ups of the SfM depths (no densification to the full N, no real-shaped structured errors,
    /// no i.i.d. extra noise): write what COLMAP measured.
    #[arg(long)]
    no_extra_noise: bool,
    /// Generate only these splits of the plan (comma-separated, e.g. `val-xd,test-xd`): their sequences
    /// get the numbers, worlds and files they would have in the whole dataset, without generating the
    /// others first. Refused when the output folder already holds sequences of the plan's other
    /// splits (the run would remove them): run the whole plan there instead, which reuses finished
    /// sequences and adds the missing ones.
    #[arg(long, value_delimiter = ',')]
    only_split: Option<Vec<String>>,
    /// Print the configuration as JSON and exit.
    #[arg(long)]
    print_config: bool,
}

fn config(args: &Args) -> GenConfig {
    let preset = match args.preset {
        PresetArg::Tiny => Preset::Tiny,
        PresetArg::Small => Preset::Small,
        PresetArg::Paper => Preset::Paper,
        PresetArg::Sensat => Preset::Sensat,
        PresetArg::SensatTiny => Preset::SensatTiny,
        PresetArg::TrainCpu => Preset::TrainCpu,
    };
    let mut c = GenConfig::preset(preset);
    if let Some(s) = args.seed {
        c.seed = s;
    }
    if let Some(cam) = args.camera {
        let size = c.camera.width;
        c.camera = match cam {
            CameraArg::Whu => CameraSpec::whu(),
            CameraArg::Sensat => CameraSpec::sensat(),
        }
        .resized(size, size);
        // One named camera replaces a preset's mix.
        c.camera_mix.clear();
    }
    if let Some(size) = args.size {
        c.camera = c.camera.resized(size, size);
        for m in &mut c.camera_mix {
            *m = m.resized(size, size);
        }
    }
    if let Some(cap) = args.capture {
        c.capture = match cap {
            CaptureArg::Clean => CaptureSpec::clean(),
            CaptureArg::Drone => CaptureSpec::drone(),
        };
    }
    if args.no_holes {
        c.capture.holes = None;
    }
    if let Some(a) = args.altitude {
        c.camera.altitude_m = a;
    }
    if let Some(s) = args.depth_scale {
        c.camera.depth_scale = s;
        for m in &mut c.camera_mix {
            m.depth_scale = s;
        }
    }
    for (name, n) in [("train", args.train), ("val", args.val), ("test", args.test), ("val-xd", args.val_xd), ("test-xd", args.test_xd)] {
        if let Some(n) = n {
            match c.splits.iter_mut().find(|s| s.name == name) {
                Some(s) => s.sequences = n,
                None if name.ends_with("-xd") => c.splits.push(SplitSpec::held_out(
                    name,
                    n,
                    &[terramesh_synth::generate::HELD_OUT_KIND],
                    &terramesh_synth::generate::HELD_OUT_FAMILIES,
                )),
                None => c.splits.push(SplitSpec::new(name, n)),
            }
        }
    }
    if let Some(f) = &args.families {
        c.families = f.clone();
    }
    let order = |s: &SplitSpec| ["train", "val", "test", "val-xd", "test-xd"].iter().position(|&k| k == s.name).unwrap_or(5);
    c.splits.sort_by_key(order);
    c.splits.retain(|s| s.sequences > 0);
    if let Some(kinds) = &args.kinds {
        c.scene_kinds = kinds
            .iter()
            .map(|k| match k {
                KindArg::Urban => SceneKind::Urban,
                KindArg::Suburban => SceneKind::Suburban,
                KindArg::Rural => SceneKind::Rural,
                KindArg::Campus => SceneKind::Campus,
            })
            .collect();
    }
    if let Some(n) = args.per_row {
        c.trajectory.per_row = n;
    }
    if let Some(n) = args.rows {
        c.trajectory.rows = n;
    }
    if let Some(counts) = &args.counts {
        c.sparse_counts = counts.clone();
    }
    if let Some(s) = args.supersample {
        c.render.supersample = s;
    }
    c.write_meshes = args.meshes;
    if let Some(only) = &args.only_split {
        c.only_splits = only.clone();
    }
    c.sfm = if args.no_sfm {
        None
    } else {
        let mut s = c.sfm.clone().unwrap_or_default();
        s.python = args.python.clone().unwrap_or_else(default_python);
        if let Some(t) = args.sfm_threads {
            s.num_threads = t;
        }
        if args.no_extra_noise {
            s.extra_noise = None;
            s.densify = None;
            s.structured_noise = None;
        }
        if let Some(k) = args.sfm_image_scale {
            s.image_scale = k;
        }
        if let Some(a) = args.sfm_alignment {
            s.alignment = match a {
                AlignArg::Centres => Alignment::Centres,
                AlignArg::CentresThenDepth => Alignment::CentresThenDepth,
            };
        }
        Some(s)
    };
    c
}

/// The real-data tables of DESIGN.md per split, beside the real SensatUrban keyframe's numbers.
fn print_realism(by_split: &std::collections::BTreeMap<String, terramesh_synth::realism::RealismSummary>) {
    let pct = |v: f64| format!("{:.1} %", 100.0 * v);
    println!("  against real capture (real SensatUrban keyframe / 7 real photos in brackets):");
    for (split, r) in by_split {
        let i = &r.images;
        println!(
            "  {split:<8} images: dark {} (15 / 7.3), gradient median {:.3} p90 {:.3} (0.021-0.022 / 0.088-0.092), |laplacian| {:.3} (0.071-0.084), saturation {:.2} (0.41 / 0.20)",
            pct(i.dark_share),
            i.median_gradient,
            i.p90_gradient,
            i.mean_abs_laplacian,
            i.mean_saturation
        );
        if let Some(p) = &r.profile {
            let b = |v: [f64; 4]| v.map(pct).join(" / ");
            println!(
                "  {split:<8} Pcds_{}: {} points; structures {} of the pixels (45 %) carry {} of the points (54 %)",
                r.points_n,
                p.points,
                pct(p.structure_pixel_share),
                pct(p.structure_point_share)
            );
            println!(
                "  {split:<8} by distance to a depth edge (0-2 / 2-5 / 5-10 / >10 px): share {} (26 / 22 / 19 / 33 %), > 5 % off {} (28 / 20 / 18 / 7 %), median rel {} (1.5 / 0.9 / 0.56 / 0.21 %)",
                b(p.band_share),
                b(p.band_outlier_rate),
                p.band_median_rel_error.map(|v| format!("{:.2} %", 100.0 * v)).join(" / ")
            );
            println!(
                "  {split:<8} outliers {} (17 %), behind the surface {} (91 %), nearest neighbour also an outlier {} (55 %)",
                pct(p.outlier_rate),
                pct(p.behind_share),
                pct(p.outlier_neighbour_rate)
            );
        }
    }
}

/// indicatif bars: one per stage of the current sequence under an overall sequence counter.
struct Bars {
    multi: MultiProgress,
    overall: ProgressBar,
    current: Mutex<Option<ProgressBar>>,
}

impl Progress for Bars {
    fn begin(&self, sequence: &str, stage: Stage, total: u64) {
        let bar = self.multi.add(ProgressBar::new(total));
        bar.set_style(
            ProgressStyle::with_template("{prefix:>16} {msg:>6} [{bar:32}] {pos}/{len} {elapsed_precise} eta {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_prefix(sequence.to_string());
        bar.set_message(stage.name());
        if let Ok(mut c) = self.current.lock() {
            *c = Some(bar);
        }
    }
    fn advance(&self, n: u64) {
        if let Some(b) = self.current.lock().ok().as_ref().and_then(|c| c.as_ref()) {
            b.inc(n);
        }
    }
    fn finish(&self) {
        if let Some(b) = self.current.lock().ok().and_then(|mut c| c.take()) {
            b.finish();
        }
    }
    fn note(&self, message: &str) {
        let _ = self.multi.println(message);
    }
    fn sequence_done(&self, _sequence: &str) {
        self.overall.inc(1);
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let config = config(&args);
    if args.print_config {
        println!("{}", serde_json::to_string_pretty(&config)?);
        return Ok(());
    }
    config.validate().context("invalid generator options")?;
    let sequences = config.planned();
    let multi = MultiProgress::new();
    let overall = multi.add(ProgressBar::new(sequences.len() as u64));
    overall.set_style(ProgressStyle::with_template("{msg:>23} [{bar:32}] {pos}/{len} sequences").unwrap_or_else(|_| ProgressStyle::default_bar()));
    overall.set_message("dataset");
    let bars = Bars { multi, overall: overall.clone(), current: Mutex::new(None) };
    let start = std::time::Instant::now();
    let report = terramesh_synth::generate_dataset(&config, &args.out, &bars)
        .with_context(|| format!("generating the dataset in {}", args.out.display()))?;
    overall.finish();
    println!("wrote {} sequences to {} in {:.1} s", report.manifest.sequences.len(), args.out.display(), start.elapsed().as_secs_f64());
    for t in &report.timing {
        println!(
            "  {:<16} world {:>6.2} s  render {:>7.2} s ({} frames)  sparse {:>7.2} s ({} frames)  dsm {:>5.2} s",
            t.name, t.world_s, t.render_s, t.rendered, t.sparse_s, t.sparse_written, t.dsm_s
        );
    }
    for (n, s) in &report.manifest.noise_total {
        println!(
            "  N = {n:>5}: {} points, median |error| {:.3} m, mean |error| {:.3} m (mean/median {:.2}), median rel {:.4}, outliers (>5 %) {:.3}",
            s.points,
            s.median_abs_error_m,
            s.mean_abs_error_m,
            s.mean_abs_error_m / s.median_abs_error_m,
            s.median_rel_error,
            s.outlier_fraction
        );
    }
    println!("  pixels without data: {:.2} %", 100.0 * report.manifest.hole_fraction);
    print_realism(&report.manifest.realism_by_split);
    if args.preview {
        let written = terramesh_synth::preview::write_previews(&args.out, &report.manifest)
            .with_context(|| format!("writing contact sheets in {}", args.out.display()))?;
        for p in written {
            println!("  preview {}", p.display());
        }
    }
    Ok(())
}
