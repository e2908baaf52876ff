//! Structure from motion of a folder of drone images: COLMAP through pycolmap, run as a subprocess of
//! the shipped script (`python/sfm_folder.py`), with progress reported line by line and a work folder
//! whose stages (`features.db`, `database.db`, `sparse/0`) are each renamed into place when complete, so
//! a killed run resumes at the first unfinished stage.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use crate::{IngestError, Result};

/// The driver script, shipped inside the library so a binary needs no source tree.
pub const SFM_FOLDER_SCRIPT: &str = include_str!("../python/sfm_folder.py");

/// Image file extensions taken from a folder (case-insensitive).
pub const IMAGE_EXTENSIONS: [&str; 5] = ["jpg", "jpeg", "png", "tif", "tiff"];

/// How image pairs are chosen for matching.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Matching {
    /// Each image with the next `overlap` in name order (a flight's capture order): linear in the
    /// number of images.
    Sequential,
    /// Every pair: quadratic, for small or unordered sets.
    Exhaustive,
}

/// Settings of [`run_sfm`].
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SfmOptions {
    /// Python interpreter with pycolmap 4.2.1.
    pub python: String,
    /// Pair selection.
    pub matching: Matching,
    /// Neighbours per image of sequential matching.
    pub overlap: u32,
    /// COLMAP camera model of the images (SIMPLE_RADIAL by default, as COLMAP's own default).
    pub camera_model: String,
    /// Its parameters as COLMAP takes them (`f,cx,cy,k`); empty: the focal length from EXIF, else
    /// COLMAP's default, refined by bundle adjustment.
    pub camera_params: String,
    /// One camera shared by all images (one drone, one lens).
    pub single_camera: bool,
    /// Keep the camera (given, or from the EXIF focal length) fixed in bundle adjustment: for a
    /// calibrated camera, since nadir views over gentle relief trade focal length for flying height.
    pub fix_intrinsics: bool,
    /// SIFT features per image at most.
    pub max_num_features: u32,
    /// SIFT difference-of-Gaussians peak threshold (COLMAP's default 0.0067; lower finds more
    /// features in small or low-contrast images).
    pub peak_threshold: f64,
    /// Smallest triangulation angle of the initial pair, degrees.
    pub init_min_tri_angle_deg: f64,
    /// Seed of COLMAP's random choices (RANSAC, mapper).
    pub seed: u64,
    /// Threads (-1 = all cores).
    pub num_threads: i32,
}

impl Default for SfmOptions {
    fn default() -> Self {
        Self {
            python: default_python(),
            matching: Matching::Sequential,
            overlap: 10,
            camera_model: "SIMPLE_RADIAL".into(),
            camera_params: String::new(),
            single_camera: true,
            fix_intrinsics: false,
            max_num_features: 8192,
            peak_threshold: 0.0067,
            init_min_tri_angle_deg: 4.0,
            seed: 0,
            num_threads: -1,
        }
    }
}

/// The interpreter used when none is given: `$TERRAMESH_PYTHON`, else `python3`.
pub fn default_python() -> String {
    std::env::var("TERRAMESH_PYTHON").ok().filter(|s| !s.is_empty()).unwrap_or_else(|| "python3".to_string())
}

/// The stages of [`run_sfm`], in order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// SIFT extraction.
    Features,
    /// Matching and geometric verification.
    Matching,
    /// Incremental mapping.
    Mapping,
}

impl Stage {
    fn parse(s: &str) -> Option<Self> {
        match s {
            "features" => Some(Self::Features),
            "matching" => Some(Self::Matching),
            "mapping" => Some(Self::Mapping),
            _ => None,
        }
    }

    /// Lower-case name.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Features => "features",
            Self::Matching => "matching",
            Self::Mapping => "mapping",
        }
    }
}

/// Progress of [`run_sfm`].
#[derive(Clone, Debug, PartialEq)]
pub enum SfmEvent {
    /// A stage starts (`resumed`: it found its output, or part of it, from an earlier run).
    Stage {
        /// Which.
        stage: Stage,
        /// Units of work (images, pairs).
        total: u64,
        /// Whether earlier work was reused.
        resumed: bool,
    },
    /// Units of work done so far in a stage.
    Progress {
        /// Which.
        stage: Stage,
        /// Done.
        done: u64,
        /// Of.
        total: u64,
    },
    /// A stage finished (not sent for stages skipped on resume).
    Finished {
        /// Which.
        stage: Stage,
        /// Its time.
        seconds: f64,
    },
}

#[derive(serde::Deserialize)]
struct EventLine {
    event: String,
    #[serde(default)]
    stage: String,
    #[serde(default)]
    total: u64,
    #[serde(default)]
    done: u64,
    #[serde(default)]
    resumed: bool,
    #[serde(default)]
    seconds: f64,
}

/// What [`run_sfm`] produced.
#[derive(Clone, Debug, PartialEq)]
pub struct SfmResult {
    /// `WORK_DIR/sparse/0`, a binary COLMAP model.
    pub model_dir: PathBuf,
    /// Images in the folder.
    pub images: usize,
    /// Seconds of each stage run this time (0 for a stage skipped on resume).
    pub seconds: [f64; 3],
}

/// The image files of `dir` (by extension), sorted by name: a flight's capture order.
pub fn list_images(dir: &Path) -> Result<Vec<String>> {
    let entries = std::fs::read_dir(dir).map_err(|e| IngestError::io(dir, e))?;
    let mut names = Vec::new();
    for e in entries {
        let e = e.map_err(|e| IngestError::io(dir, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let ext = Path::new(&name).extension().map(|x| x.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
        if IMAGE_EXTENSIONS.contains(&ext.as_str()) && e.path().is_file() {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

/// Runs COLMAP on every image of `image_dir` into `work_dir` (features, matching, mapping), calling
/// `on_event` as it goes, and returns the model folder. Stages already complete in `work_dir` are
/// skipped, so calling it again after a kill resumes. An error from `on_event` stops the subprocess.
pub fn run_sfm(
    image_dir: &Path,
    work_dir: &Path,
    options: &SfmOptions,
    on_event: &mut dyn FnMut(SfmEvent) -> Result<()>,
) -> Result<SfmResult> {
    if !image_dir.is_dir() {
        return Err(IngestError::Sfm { message: format!("{}: no such images folder", image_dir.display()) });
    }
    let images = list_images(image_dir)?;
    if images.len() < 2 {
        return Err(IngestError::Sfm {
            message: format!("{}: {} image(s) (.jpg, .jpeg, .png, .tif, .tiff); structure from motion needs at least 2", image_dir.display(), images.len()),
        });
    }
    if !(options.peak_threshold > 0.0 && options.peak_threshold < 1.0) {
        return Err(IngestError::bad_parameter("peak_threshold", options.peak_threshold, "must be in (0, 1)"));
    }
    if options.overlap == 0 {
        return Err(IngestError::bad_parameter("overlap", 0, "sequential matching needs at least one neighbour"));
    }
    std::fs::create_dir_all(work_dir).map_err(|e| IngestError::io(work_dir, e))?;
    let abs = |p: &Path| std::path::absolute(p).map_err(|e| IngestError::io(p, e));
    let script = work_dir.join("sfm_folder.py");
    terramesh_data::image_io::write_file(&script, SFM_FOLDER_SCRIPT.as_bytes())?;
    let spec = serde_json::json!({
        "image_dir": abs(image_dir)?,
        "work_dir": abs(work_dir)?,
        "images": images,
        "matching": options.matching,
        "overlap": options.overlap,
        "camera_model": options.camera_model,
        "camera_params": options.camera_params,
        "single_camera": options.single_camera,
        "fix_intrinsics": options.fix_intrinsics,
        "max_num_features": options.max_num_features,
        "peak_threshold": options.peak_threshold,
        "init_min_tri_angle_deg": options.init_min_tri_angle_deg,
        // COLMAP's seeds are C ints.
        "seed": options.seed % (i32::MAX as u64),
        "num_threads": options.num_threads,
    });
    let spec_path = work_dir.join("sfm.json");
    let text = serde_json::to_string_pretty(&spec).map_err(|e| IngestError::parse(&spec_path, 0, e.to_string()))?;
    terramesh_data::image_io::write_file(&spec_path, text.as_bytes())?;
    let log_path = work_dir.join("sfm.log");
    let log = std::fs::File::create(&log_path).map_err(|e| IngestError::io(&log_path, e))?;
    let sfm_err = |message: String| IngestError::Sfm { message };
    let mut child = Command::new(&options.python)
        .arg(&script)
        .arg(&spec_path)
        .stdout(Stdio::piped())
        .stderr(Stdio::from(log))
        .spawn()
        .map_err(|e| sfm_err(format!("cannot run {}: {e}", options.python)))?;
    let stdout = child.stdout.take().ok_or_else(|| sfm_err("no stdout pipe".into()))?;
    let mut seconds = [0.0; 3];
    let mut failure = None;
    for line in BufReader::new(stdout).lines() {
        let line = line.map_err(|e| sfm_err(format!("reading the script's output: {e}")))?;
        let Ok(ev) = serde_json::from_str::<EventLine>(&line) else { continue };
        let Some(stage) = Stage::parse(&ev.stage) else { continue };
        let event = match ev.event.as_str() {
            "stage" => SfmEvent::Stage { stage, total: ev.total, resumed: ev.resumed },
            "progress" => SfmEvent::Progress { stage, done: ev.done, total: ev.total },
            "finished" => {
                seconds[stage as usize] = ev.seconds;
                SfmEvent::Finished { stage, seconds: ev.seconds }
            }
            _ => continue,
        };
        if let Err(e) = on_event(event) {
            failure = Some(e);
            break;
        }
    }
    if let Some(e) = failure {
        let _ = child.kill();
        let _ = child.wait();
        return Err(e);
    }
    let status = child.wait().map_err(|e| sfm_err(format!("waiting for the script: {e}")))?;
    if !status.success() {
        let log = std::fs::read_to_string(&log_path).unwrap_or_default();
        let line = log.lines().rev().find_map(|l| l.strip_prefix("error: ")).map(str::to_string);
        return Err(sfm_err(match line {
            Some(l) => l,
            None => format!("the pycolmap script failed ({status}), see {}", log_path.display()),
        }));
    }
    let model_dir = work_dir.join("sparse").join("0");
    if !model_dir.join("images.bin").is_file() {
        return Err(sfm_err(format!("{}: no model written", model_dir.display())));
    }
    Ok(SfmResult { model_dir, images: images.len(), seconds })
}
