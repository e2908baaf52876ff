//! The real-flight half of `terramesh map`: `--colmap` / `--opensfm` reconstructions converted by
//! `terramesh-ingest` into a sequence (beside `--out`, removed afterwards), the georeferencing it found
//! (or a sequence's own `georef.json`), `--crs local` and `--cog`. The mapping itself is `map_cmd`'s.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use terramesh_ingest::{CrsChoice, FlightOptions, GeorefSidecar, KeyframeOptions, Selection, Source, ingest_flight};

/// Options of `terramesh map` for real flights.
#[derive(clap::Args, Clone, Debug)]
pub struct IngestArgs {
    /// A COLMAP sparse model folder (`cameras`, `images`, `points3D` as .bin or .txt) to map instead of
    /// a sequence; needs --images. Repeat it to fuse several models (flights, or the parts of one)
    /// into one map: each is georeferenced by its images' GPS into the first one's UTM frame.
    #[arg(long, value_name = "MODEL_DIR", conflicts_with = "opensfm")]
    pub colmap: Vec<PathBuf>,
    /// An OpenSfM / OpenDroneMap project (`opensfm/reconstruction.json` + `tracks.csv`, images in
    /// `images/` unless --images says otherwise) to map instead of a sequence; repeatable as --colmap.
    #[arg(long, value_name = "DIR")]
    pub opensfm: Vec<PathBuf>,
    /// The folder of the reconstruction's images (names as the model gives them): one for every
    /// model, or one per model in the order of the models.
    #[arg(long, value_name = "IMAGES_DIR")]
    pub images: Vec<PathBuf>,
    /// World frame: `auto` (UTM of the images' EXIF GPS when three or more have it, the rasters then
    /// carry the zone's EPSG code; else a levelled local frame) or `local` (never use GPS).
    #[arg(long, default_value = "auto")]
    pub crs: CrsArg,
    /// Width of the working images (undistorted, pinhole, square pixels; height from the aspect ratio).
    #[arg(long, default_value_t = 512, value_name = "PX")]
    pub width: u32,
    /// Fewest images a 3-D point must be seen in to give a sparse depth.
    #[arg(long, default_value_t = 3, value_name = "N")]
    pub min_track_length: usize,
    /// Largest mean reprojection error of a point that gives a sparse depth, pixels.
    #[arg(long, default_value_t = 2.0, value_name = "PX")]
    pub max_error_px: f64,
    /// Which registered images become keyframes: `all`, or `auto` (in capture order, a new keyframe
    /// once the baseline to the last reaches 20 % of its median depth or fewer than 60 % of its points
    /// are still seen; for dense flights).
    #[arg(long, default_value = "all")]
    pub keyframes: KeyframesArg,
    /// Write the DSM and variance as cloud-optimised GeoTIFFs (internal overviews).
    #[arg(long)]
    pub cog: bool,
}

/// `--keyframes` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum KeyframesArg {
    /// Every registered image.
    All,
    /// By baseline and overlap.
    Auto,
}

/// `--crs` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum CrsArg {
    /// UTM from EXIF GPS when there is enough of it.
    Auto,
    /// The reconstruction's (or sequence's) own frame.
    Local,
}

/// Removes the converted sequence when mapping is over.
struct Cleanup(PathBuf);
impl Drop for Cleanup {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The sequence `terramesh map` is to read and how its world lies.
pub struct Prepared {
    /// The sequence folder.
    pub seq_dir: PathBuf,
    /// Its depth scale, when known without a manifest lookup.
    pub depth_scale: Option<f64>,
    /// How its world frame relates to the Earth (none for a plain sequence).
    pub georef: Option<GeorefSidecar>,
    _cleanup: Option<Cleanup>,
}

impl Prepared {
    /// The EPSG code to write, unless --crs local.
    pub fn epsg(&self) -> Option<u16> {
        self.georef.as_ref().and_then(|g| g.epsg)
    }
    /// CRS coordinates of the world origin.
    pub fn crs_origin_m(&self) -> [f64; 2] {
        self.georef.as_ref().map_or([0.0, 0.0], |g| g.crs_origin_m)
    }
    /// RMS residual of the GPS alignment.
    pub fn alignment_rms_m(&self) -> Option<f64> {
        self.georef.as_ref().and_then(|g| g.alignment_rms_m)
    }
}

/// Checks the sequence folders, or converts the reconstructions named by `args` into sequences beside
/// `out`: the first in its own UTM frame (or local without GPS), every further one into the first's
/// frame, so that all of them fuse into one map.
pub fn prepare(seqs: &[PathBuf], args: &IngestArgs, out: &Path, points: usize) -> Result<Vec<Prepared>> {
    let sources: Vec<Source> = args.colmap.iter().map(|d| Source::Colmap(d.clone())).chain(args.opensfm.iter().map(|d| Source::OpenSfm(d.clone()))).collect();
    if sources.is_empty() {
        if seqs.is_empty() {
            bail!("give a sequence folder, --colmap MODEL_DIR or --opensfm DIR");
        }
        let mut prepared: Vec<Prepared> = Vec::new();
        for seq in seqs {
            terramesh_data::layout::check_sequence_dir(seq)?;
            let georef = if args.crs == CrsArg::Local { None } else { GeorefSidecar::read(seq)?.filter(|g| g.epsg.is_some()) };
            let this = Prepared { seq_dir: seq.clone(), depth_scale: None, georef, _cleanup: None };
            if let Some(first) = prepared.first()
                && (this.epsg() != first.epsg() || this.crs_origin_m() != first.crs_origin_m())
            {
                bail!("{}: its georeference differs from {}'s: map sequences of one frame together", seq.display(), seqs[0].display());
            }
            prepared.push(this);
        }
        return Ok(prepared);
    }
    if !seqs.is_empty() {
        bail!("give either sequence folders or --colmap / --opensfm, not both");
    }
    if args.images.len() > 1 && args.images.len() != sources.len() {
        bail!("{} --images folders for {} models: give one for all, or one per model in their order", args.images.len(), sources.len());
    }
    let mut images = Vec::with_capacity(sources.len());
    for (i, source) in sources.iter().enumerate() {
        let dir = match (args.images.get(i).or(args.images.first()), source) {
            (Some(d), _) => d.clone(),
            (None, Source::OpenSfm(d)) => d.join("images"),
            (None, Source::Colmap(_)) => bail!("--colmap needs --images IMAGES_DIR (the folder the model's image names are relative to)"),
        };
        if !dir.is_dir() {
            bail!("{}: no such images folder", dir.display());
        }
        images.push(dir);
    }
    if sources.len() > 1 && args.crs == CrsArg::Local {
        bail!("several models fuse only in a georeferenced frame: --crs local gives each its own, so map them one at a time");
    }
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent)?;
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "map".into());
    // Converted sequences that killed runs left beside `out` (their process has ended) go first.
    let prefix = format!(".{name}.ingest-");
    if let Ok(entries) = std::fs::read_dir(parent) {
        for e in entries.flatten() {
            let file = e.file_name().to_string_lossy().into_owned();
            let ended = file.strip_prefix(&prefix).and_then(|pid| pid.parse::<u32>().ok()).is_some_and(|pid| Path::new("/proc/self").exists() && !Path::new("/proc").join(pid.to_string()).exists());
            if ended {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    let root = parent.join(format!(".{name}.ingest-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let mut cleanup = Some(Cleanup(root.clone()));
    let mut options = FlightOptions {
        keyframes: KeyframeOptions {
            width: Some(args.width),
            min_track_length: args.min_track_length,
            max_error_px: args.max_error_px,
            selection: match args.keyframes {
                KeyframesArg::All => Selection::All,
                KeyframesArg::Auto => Selection::auto(),
            },
        },
        crs: if args.crs == CrsArg::Local { CrsChoice::Local } else { CrsChoice::Auto },
        points,
        ..FlightOptions::default()
    };
    let mut prepared = Vec::with_capacity(sources.len());
    for (i, (source, images)) in sources.iter().zip(&images).enumerate() {
        // Each model its own dataset root (each root has one manifest with its depth scale).
        let report = ingest_flight(source, Some(images), &root.join(i.to_string()), "flight", &options)?;
        let g = &report.georef;
        let which = if sources.len() > 1 { format!("{}: ", source.path().display()) } else { String::new() };
        match (g.epsg, &g.note) {
            (Some(epsg), _) => eprintln!(
                "{which}georeferenced to EPSG:{epsg}: {} of {} images with GPS, alignment RMS {:.2} m (max {:.2} m), {} fixes rejected",
                g.images_with_gps,
                g.images,
                g.alignment_rms_m.unwrap_or(f64::NAN),
                g.alignment_max_m.unwrap_or(f64::NAN),
                g.rejected_fixes.len()
            ),
            (None, Some(note)) => eprintln!("{which}{note}"),
            (None, None) => {}
        }
        if i == 0 && sources.len() > 1 {
            let Some(zone) = g.epsg.and_then(terramesh_ingest::UtmZone::from_epsg) else {
                bail!("{}: several models fuse only in a georeferenced frame, and this one has none ({})", source.path().display(), g.note.as_deref().unwrap_or("no GPS"));
            };
            options.frame = Some(terramesh_ingest::UtmFrame { zone, origin_m: g.crs_origin_m });
        }
        prepared.push(Prepared { seq_dir: report.sequence_dir, depth_scale: Some(report.depth_scale), georef: Some(report.georef), _cleanup: cleanup.take() });
    }
    Ok(prepared)
}
