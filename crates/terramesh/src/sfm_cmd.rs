//! `terramesh sfm IMAGES_DIR --out WORKDIR [--map]`: COLMAP (through pycolmap, `terramesh-ingest`'s
//! driver) on a folder of drone images into `WORKDIR/sparse/0`, with a progress bar per stage; a killed
//! run resumes at the first unfinished stage. With `--map` it goes on to `terramesh map --colmap
//! WORKDIR/sparse/0 --images IMAGES_DIR --out WORKDIR/map`, options after `--` passed to the map.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use terramesh_ingest::sfm::{Matching, SfmEvent, SfmOptions, run_sfm};

/// Options of `terramesh sfm`.
#[derive(clap::Args)]
pub struct SfmArgs {
    /// Folder of the flight's images (.jpg, .jpeg, .png, .tif, .tiff), taken in name order.
    #[arg(value_name = "IMAGES_DIR")]
    pub images: PathBuf,
    /// Work folder: `features.db`, `database.db`, `sparse/0` (the COLMAP model), `sfm.log`, and with
    /// --map `map/`. Stages already complete there are not run again.
    #[arg(long, value_name = "WORKDIR")]
    pub out: PathBuf,
    /// Go on to `terramesh map --colmap WORKDIR/sparse/0 --images IMAGES_DIR --out WORKDIR/map`.
    #[arg(long)]
    pub map: bool,
    /// Pair selection: `sequential` (each image with the next --overlap, linear) or `exhaustive`
    /// (every pair, quadratic).
    #[arg(long, default_value = "sequential")]
    pub matching: MatchingArg,
    /// Neighbours per image of sequential matching.
    #[arg(long, default_value_t = 10, value_name = "N")]
    pub overlap: u32,
    /// COLMAP camera model of the images.
    #[arg(long, default_value = "SIMPLE_RADIAL", value_name = "MODEL")]
    pub camera_model: String,
    /// The camera's parameters in COLMAP's order (e.g. `f,cx,cy,k`) [default: focal length from EXIF,
    /// refined].
    #[arg(long, value_name = "P,P,..")]
    pub camera_params: Option<String>,
    /// Keep the camera (--camera-params, or the EXIF 35 mm focal length) fixed in bundle adjustment:
    /// for calibrated cameras, as nadir views trade focal length for flying height.
    #[arg(long)]
    pub fix_intrinsics: bool,
    /// SIFT features per image at most.
    #[arg(long, default_value_t = 8192, value_name = "N")]
    pub max_features: u32,
    /// SIFT peak threshold (lower finds more features in small or low-contrast images).
    #[arg(long, default_value_t = 0.0067, value_name = "T")]
    pub peak_threshold: f64,
    /// Seed of COLMAP's random choices.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Threads (-1 = all cores).
    #[arg(long, default_value_t = -1, allow_negative_numbers = true)]
    pub threads: i32,
    /// Python interpreter with pycolmap 4.2.1 [default: $TERRAMESH_PYTHON, else python3].
    #[arg(long, value_name = "PYTHON")]
    pub python: Option<String>,
    /// Options for the map after `--` (e.g. `-- --method init --width 256`).
    #[arg(last = true, value_name = "MAP_OPTIONS")]
    pub map_options: Vec<String>,
}

/// `--matching` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum MatchingArg {
    /// Each image with its next neighbours.
    Sequential,
    /// Every pair.
    Exhaustive,
}

/// `terramesh map`'s arguments, parsed from a command line built here.
#[derive(Parser)]
#[command(name = "terramesh map")]
struct MapCommand {
    #[command(flatten)]
    map: crate::map_cmd::MapArgs,
}

/// Runs `terramesh sfm`.
pub fn run(a: SfmArgs) -> Result<()> {
    if !a.map && !a.map_options.is_empty() {
        anyhow::bail!("options after `--` are for the map; give --map too");
    }
    // The map's options are checked before the long SfM runs.
    let map_args = a.map.then(|| {
        let mut argv: Vec<std::ffi::OsString> = vec!["terramesh map".into(), "--colmap".into()];
        argv.push(a.out.join("sparse").join("0").into());
        argv.extend(["--images".into(), a.images.clone().into_os_string(), "--out".into(), a.out.join("map").into()]);
        argv.extend(a.map_options.iter().map(Into::into));
        MapCommand::try_parse_from(argv).map(|c| c.map).map_err(|e| anyhow::anyhow!("map options: {}", e.to_string().lines().next().unwrap_or("").trim_start_matches("error: ")))
    });
    let map_args = map_args.transpose()?;
    let options = SfmOptions {
        python: a.python.clone().unwrap_or_else(terramesh_ingest::sfm::default_python),
        matching: match a.matching {
            MatchingArg::Sequential => Matching::Sequential,
            MatchingArg::Exhaustive => Matching::Exhaustive,
        },
        overlap: a.overlap,
        camera_model: a.camera_model.clone(),
        camera_params: a.camera_params.clone().unwrap_or_default(),
        max_num_features: a.max_features,
        peak_threshold: a.peak_threshold,
        fix_intrinsics: a.fix_intrinsics,
        seed: a.seed,
        num_threads: a.threads,
        ..SfmOptions::default()
    };
    let start = Instant::now();
    let style = ProgressStyle::with_template("{msg:>9} [{bar:40}] {pos}/{len}, {elapsed} (eta {eta})")?.progress_chars("=> ");
    let mut bar: Option<ProgressBar> = None;
    let result = run_sfm(&a.images, &a.out, &options, &mut |event| {
        match event {
            SfmEvent::Stage { stage, total, resumed } => {
                if let Some(b) = bar.take() {
                    b.finish();
                }
                let b = ProgressBar::new(total).with_style(style.clone()).with_message(stage.name());
                if resumed {
                    b.suspend(|| eprintln!("{}: resuming from {}", stage.name(), a.out.display()));
                }
                bar = Some(b);
            }
            SfmEvent::Progress { done, .. } => {
                if let Some(b) = &bar {
                    b.set_position(done);
                }
            }
            SfmEvent::Finished { .. } => {
                if let Some(b) = &bar {
                    b.set_position(b.length().unwrap_or(0));
                }
            }
        }
        Ok(())
    });
    if let Some(b) = bar.take() {
        b.finish_and_clear();
    }
    let result = result?;
    let sfm_s = start.elapsed().as_secs_f64();
    let model = terramesh_ingest::colmap::read_model(&result.model_dir).with_context(|| format!("reading {}", result.model_dir.display()))?;
    let registered = model.registered().len();
    eprintln!(
        "sfm: {registered} of {} images registered, {} points, {:.1} s ({:.2} s per image; features {:.1} s, matching {:.1} s, mapping {:.1} s) -> {}",
        result.images,
        model.points.len(),
        sfm_s,
        sfm_s / result.images as f64,
        result.seconds[0],
        result.seconds[1],
        result.seconds[2],
        result.model_dir.display()
    );
    if let Some(m) = map_args {
        let t = Instant::now();
        crate::map_cmd::run(m)?;
        let map_s = t.elapsed().as_secs_f64();
        eprintln!("sfm --map: structure from motion {sfm_s:.1} s, mapping {map_s:.1} s ({:.2} s per image in all)", (sfm_s + map_s) / result.images as f64);
    }
    Ok(())
}
