//! Noisy sparse depth from real structure from motion: runs the shipped Python script
//! (`python/sfm_keyframe.py`, COLMAP through pycolmap) on every keyframe with its grid neighbours,
//! aligns each reconstruction to the reference poses with a similarity (Umeyama on camera centres) and
//! turns the keyframe's triangulated features into depth measurements at their feature positions.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use terramesh_mesh::glam::{DMat3, DVec2, DVec3};
use terramesh_mesh::{Camera, Pose};

use terramesh_mesh::similarity::{Similarity, rigid, umeyama};
use terramesh_data::image_io::DepthImage;
use crate::sparse::Measurement;
use crate::{SynthError, Result};

/// The SfM script, shipped inside the library so a binary needs no source tree.
pub const SFM_SCRIPT: &str = include_str!("../python/sfm_keyframe.py");

/// The interpreter used when none is given: `$TERRAMESH_PYTHON`, else `python3`.
pub fn default_python() -> String {
    std::env::var("TERRAMESH_PYTHON").ok().filter(|s| !s.is_empty()).unwrap_or_else(|| "python3".to_string())
}

/// How a reconstruction, which comes out in an arbitrary similarity frame, is put into the world.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Alignment {
    /// A similarity from the camera centres to the reference centres (Umeyama) only. With a narrow
    /// field of view (the WHU camera's is 11 degrees) nadir views leave the ratio of depth to baseline
    /// poorly determined (the bas-relief ambiguity), so whole keyframes come out metres too near or too
    /// far.
    Centres,
    /// The centre similarity, then a rigid refinement of the keyframe's points against the
    /// ground-truth depth (trimmed point-to-surface fit along the pixel rays), as the paper's pipeline
    /// refined its OpenSfM alignment with coloured ICP against the ground-truth RGB-D image. What remains
    /// is the reconstruction's own noise: feature localisation, mismatches, triangulation, bundle
    /// adjustment.
    CentresThenDepth,
}

/// Settings of the structure-from-motion step.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SfmConfig {
    /// Python interpreter with pycolmap 4.2.1.
    pub python: String,
    /// SIFT features per image at most.
    pub max_num_features: u32,
    /// SIFT difference-of-Gaussians peak threshold (COLMAP's default is 0.0067; lower finds more).
    pub peak_threshold: f64,
    /// Smallest triangulation angle of the initial image pair, degrees (COLMAP's default 16 never
    /// holds for nadir neighbours a few degrees apart).
    pub init_min_tri_angle_deg: f64,
    /// Reconstruction attempts per keyframe (keyframe forced into the initial pair, COLMAP's choice,
    /// other seeds).
    pub max_attempts: u32,
    /// Fewest keyframe points an attempt must triangulate to count as a success.
    pub min_points: usize,
    /// Threads for feature extraction and matching (-1 = all cores); mapping always uses one. One
    /// keeps the output bit-identical from run to run (more threads reorder COLMAP's floating-point
    /// work) and costs about 10 % more time on two cores.
    pub num_threads: i32,
    /// A reconstruction whose aligned camera centres miss the reference centres by more than this
    /// fraction of their spread (RMS) is rejected as a failure.
    pub max_alignment_rms_ratio: f64,
    /// How reconstructions are put into the world frame.
    pub alignment: Alignment,
    /// SfM sees each keyframe rendered this many times sharper (1-4), as a drone's camera has more
    /// pixels than the network input; feature positions are scaled back to the keyframe's pixels.
    /// Small images (256 px) give SIFT too few features for 1000-2000 points otherwise.
    pub image_scale: u32,
    /// A top-up of the reconstruction's noise to the statistics of real photogrammetric sparse depth
    /// (see [`ExtraNoise`]); `None` (the default) writes what COLMAP measured.
    #[serde(default)]
    pub extra_noise: Option<ExtraNoise>,
    /// Tracked-feature points added where COLMAP found too few, in proportion to the area of
    /// structures and ground (see [`crate::realism::Densify`]); `None` (the default) adds none.
    #[serde(default)]
    pub densify: Option<crate::realism::Densify>,
    /// Errors shaped like real SfM's, by distance to depth edges, behind the surface, clustered, bad on
    /// glass (see [`crate::realism::StructuredNoise`]); applied after `extra_noise`. `None` (the
    /// default) writes what COLMAP measured.
    #[serde(default)]
    pub structured_noise: Option<crate::realism::StructuredNoise>,
}

/// An extra-noise model applied to every aligned SfM depth, fitted to a real SensatUrban-derived
/// keyframe's statistics (median relative error 0.52 %, 17 % of the points more than 5 % off,
/// mean / median absolute error 5.7). It exists because the synthetic worlds, however degraded their
/// capture, give COLMAP an easier job than real ones do (on `sensat-tiny`: median relative error
/// 0.09-0.18 %, 0.1 % of the points more than 5 % off), and a model trained on that learns that sparse
/// depths are nearly exact. Two parts, each seeded per keyframe:
/// - Gaussian relative noise, depth *= 1 + `relative_sigma` * N(0, 1) (feature localisation and
///   triangulation at real image quality);
/// - with probability `outlier_probability`, depth *= 1 +- r with r log-uniform in
///   `outlier_relative_range` (points on the wrong side of a depth edge, mismatches on repetitive
///   texture and foliage, which real reconstructions have in these proportions).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ExtraNoise {
    /// Standard deviation of the multiplicative Gaussian part.
    pub relative_sigma: f64,
    /// Fraction of the points made outliers.
    pub outlier_probability: f64,
    /// Smallest and largest relative error of an outlier.
    pub outlier_relative_range: [f64; 2],
}

impl ExtraNoise {
    /// Fitted to the real SensatUrban-derived keyframe (see the type's documentation): with 16 % of
    /// the points outliers, the median of all errors is the 60th percentile of the inliers', so
    /// 0.52 % / 0.84 (|N(0,1)| at 0.595) gives sigma 0.6 %; outliers of 5-30 % (mean 14 %) at 16 %
    /// give mean / median near 5.5.
    pub fn sensat() -> Self {
        Self { relative_sigma: 0.006, outlier_probability: 0.16, outlier_relative_range: [0.05, 0.3] }
    }

    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        let [lo, hi] = self.outlier_relative_range;
        if !((0.0..=0.2).contains(&self.relative_sigma) && (0.0..=1.0).contains(&self.outlier_probability) && lo > 0.0 && hi >= lo && hi < 0.9) {
            return Err(SynthError::bad_parameter("extra_noise", format!("{self:?}"), "needs sigma in [0, 0.2], probability in [0, 1], 0 < lo <= hi < 0.9"));
        }
        Ok(())
    }

    /// Applies the model to `measurements` with `seed`.
    pub fn apply(&self, measurements: &mut [Measurement], seed: u64) {
        use rand::Rng;
        use rand_chacha::rand_core::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let [lo, hi] = self.outlier_relative_range;
        for m in measurements {
            let u: f64 = rng.random();
            let v: f64 = rng.random();
            let gaussian = (-2.0 * (1.0 - u).ln()).sqrt() * (std::f64::consts::TAU * v).cos();
            let mut factor = 1.0 + self.relative_sigma * gaussian;
            if rng.random::<f64>() < self.outlier_probability {
                let r = lo * (hi / lo).powf(rng.random::<f64>());
                factor *= if rng.random::<bool>() { 1.0 + r } else { 1.0 - r };
            }
            m.depth_m *= factor;
        }
    }
}

impl Default for SfmConfig {
    fn default() -> Self {
        Self {
            python: default_python(),
            max_num_features: 8192,
            peak_threshold: 0.003,
            init_min_tri_angle_deg: 1.0,
            max_attempts: 3,
            min_points: 50,
            num_threads: 1,
            max_alignment_rms_ratio: 0.25,
            alignment: Alignment::CentresThenDepth,
            image_scale: 1,
            extra_noise: None,
            densify: None,
            structured_noise: None,
        }
    }
}

impl SfmConfig {
    /// For the degraded drone capture: COLMAP's own mapper and filtering thresholds except the initial
    /// pair's triangulation angle (4 degrees: neighbouring nadir views are 10-15 degrees apart at best,
    /// never COLMAP's 16); two-view tracks kept, as COLMAP keeps them; SIFT's peak threshold lowered
    /// to 0.002 (COLMAP's 0.0067 finds only 250-450 points per noisy 256-512 px keyframe, short of
    /// the 1000 the layout wants).
    pub fn drone() -> Self {
        Self { peak_threshold: 0.002, max_num_features: 8192, init_min_tri_angle_deg: 4.0, ..Self::default() }
    }

    /// [`SfmConfig::drone`] with the top-ups that give real SfM's statistics where COLMAP on generated
    /// worlds cannot: [`crate::realism::Densify::sensat`] and [`crate::realism::StructuredNoise::sensat`].
    pub fn realistic() -> Self {
        Self {
            densify: Some(crate::realism::Densify::sensat()),
            structured_noise: Some(crate::realism::StructuredNoise::sensat()),
            ..Self::drone()
        }
    }
}

/// Asks `python` for its pycolmap version (fails with a typed error when it cannot import it).
pub fn pycolmap_version(python: &str) -> Result<String> {
    let out = Command::new(python)
        .args(["-c", "import pycolmap; print(pycolmap.__version__)"])
        .output()
        .map_err(|e| SynthError::Sfm { python: python.to_string(), message: format!("cannot run the interpreter: {e}") })?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let last = err.lines().last().unwrap_or("").to_string();
        return Err(SynthError::Sfm { python: python.to_string(), message: format!("cannot import pycolmap: {last}") });
    }
    Ok(String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// One keyframe's reconstruction request.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SfmJob {
    /// Frame id of the keyframe.
    pub id: String,
    /// File name of the keyframe image (in the image folder).
    pub keyframe: String,
    /// File names of the keyframe and its neighbours.
    pub images: Vec<String>,
    /// Where the script writes the result JSON.
    pub output: PathBuf,
}

/// A camera pose of a reconstruction, `cam_from_world` in its own frame.
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
pub struct SfmPose {
    /// Rotation matrix, rows.
    pub rotation: [[f64; 3]; 3],
    /// Translation.
    pub translation: [f64; 3],
}

impl SfmPose {
    /// The camera centre in the reconstruction frame, -Rᵀ t.
    pub fn centre(&self) -> DVec3 {
        let r = DMat3::from_cols_array_2d(&self.rotation).transpose();
        -(r.transpose() * DVec3::from_array(self.translation))
    }
}

/// What the script wrote for one keyframe.
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
pub struct SfmOutput {
    /// Whether a usable reconstruction with the keyframe was found.
    pub ok: bool,
    /// Why not.
    pub error: Option<String>,
    /// pycolmap version that produced it.
    pub pycolmap: String,
    /// The keyframe's image name.
    pub keyframe: String,
    /// Reconstruction attempts made.
    #[serde(default)]
    pub attempts: u32,
    /// Registered image names.
    pub registered: Vec<String>,
    /// Poses of the registered images.
    pub cam_from_world: BTreeMap<String, SfmPose>,
    /// Keyframe observations: u, v, X, Y, Z, reprojection error (px), track length.
    pub points: Vec<[f64; 7]>,
    /// 3-D points in the whole reconstruction.
    pub num_points3d: usize,
}

impl SfmOutput {
    /// Multiplies the keypoint positions by `factor` (from an SfM image `1 / factor` times larger to
    /// the keyframe's pixels; the pixel-centre convention scales linearly).
    pub fn scale_image_positions(&mut self, factor: f64) {
        for p in &mut self.points {
            p[0] *= factor;
            p[1] *= factor;
        }
    }

    /// Reads a result file.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| SynthError::io(path, e))?;
        serde_json::from_str(&text).map_err(|e| SynthError::json(path, e))
    }
}

/// Progress reported while the script runs.
#[derive(Clone, Debug, PartialEq)]
pub enum SfmEvent {
    /// Features were extracted from this many images.
    Extracted {
        /// Images.
        images: usize,
    },
    /// This many image pairs were matched.
    Matched {
        /// Pairs.
        pairs: usize,
    },
    /// A job finished (its output file is written).
    Job {
        /// Frame id.
        id: String,
        /// Whether it succeeded.
        ok: bool,
    },
}

#[derive(serde::Deserialize)]
struct EventLine {
    event: String,
    #[serde(default)]
    images: usize,
    #[serde(default)]
    pairs: usize,
    #[serde(default)]
    id: String,
    #[serde(default)]
    ok: bool,
}

/// Runs `jobs` in one process of the script (features extracted once per image, matched once per
/// pair), calling `on_event` as it progresses. `work_dir` receives the script, its job file, its
/// database and its log (`sfm.log`).
pub fn run_jobs(
    config: &SfmConfig,
    camera: &Camera,
    image_dir: &Path,
    work_dir: &Path,
    seed: u64,
    jobs: &[SfmJob],
    on_event: &mut dyn FnMut(SfmEvent) -> Result<()>,
) -> Result<()> {
    if jobs.is_empty() {
        return Ok(());
    }
    std::fs::create_dir_all(work_dir).map_err(|e| SynthError::io(work_dir, e))?;
    let abs = |p: &Path| std::path::absolute(p).map_err(|e| SynthError::io(p, e));
    let script = work_dir.join("sfm_keyframe.py");
    terramesh_data::image_io::write_file(&script, SFM_SCRIPT.as_bytes())?;
    let spec = serde_json::json!({
        "image_dir": abs(image_dir)?,
        "work_dir": abs(work_dir)?,
        "camera": {"f": camera.fx, "cx": camera.cx, "cy": camera.cy, "width": camera.width, "height": camera.height},
        // COLMAP's seeds are C ints.
        "seed": seed % (i32::MAX as u64),
        "num_threads": config.num_threads,
        "max_num_features": config.max_num_features,
        "peak_threshold": config.peak_threshold,
        "init_min_tri_angle_deg": config.init_min_tri_angle_deg,
        "max_attempts": config.max_attempts,
        "min_points": config.min_points,
        "jobs": jobs.iter().map(|j| Ok(serde_json::json!({
            "id": j.id, "keyframe": j.keyframe, "images": j.images, "output": abs(&j.output)?,
        }))).collect::<Result<Vec<_>>>()?,
    });
    let jobs_path = work_dir.join("jobs.json");
    let text = serde_json::to_string_pretty(&spec).map_err(|e| SynthError::json(&jobs_path, e))?;
    terramesh_data::image_io::write_file(&jobs_path, text.as_bytes())?;
    let log_path = work_dir.join("sfm.log");
    let log = std::fs::File::create(&log_path).map_err(|e| SynthError::io(&log_path, e))?;
    let python = config.python.clone();
    let sfm_err = |message: String| SynthError::Sfm { python: python.clone(), message };
    let mut child = Command::new(&config.python)
        .arg(&script)
        .arg(&jobs_path)
        .stdout(Stdio::piped())
        .stderr(Stdio::from(log))
        .spawn()
        .map_err(|e| sfm_err(format!("cannot start {}: {e}", script.display())))?;
    let stdout = child.stdout.take().ok_or_else(|| sfm_err("no stdout pipe".into()))?;
    let mut failure = None;
    for line in BufReader::new(stdout).lines() {
        let line = line.map_err(|e| sfm_err(format!("reading the script's output: {e}")))?;
        let Ok(ev) = serde_json::from_str::<EventLine>(&line) else { continue };
        let event = match ev.event.as_str() {
            "extracted" => SfmEvent::Extracted { images: ev.images },
            "matched" => SfmEvent::Matched { pairs: ev.pairs },
            "job" => SfmEvent::Job { id: ev.id, ok: ev.ok },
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
        let tail: Vec<&str> = log.lines().rev().take(8).collect();
        let tail: Vec<&str> = tail.into_iter().rev().collect();
        return Err(sfm_err(format!("script failed ({status}); last lines of {}:\n{}", log_path.display(), tail.join("\n"))));
    }
    Ok(())
}

/// A reconstruction brought into the world frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Aligned {
    /// The keyframe's depth measurements (aligned point's camera z at its feature position).
    pub measurements: Vec<Measurement>,
    /// The same after the centre similarity alone (equal to `measurements` with
    /// [`Alignment::Centres`]).
    pub centres_only: Vec<Measurement>,
    /// World from reconstruction (the centre similarity).
    pub world_from_sfm: Similarity,
    /// The rigid correction in the keyframe's camera frame applied after it, if any.
    pub refinement: Option<Similarity>,
    /// RMS distance between aligned and reference camera centres, metres.
    pub centre_rms_m: f64,
    /// Images used for the alignment.
    pub registered: usize,
}

/// Aligns `output` to the reference poses (`world_from_camera` per image name) with Umeyama on the
/// camera centres, and expresses the keyframe's triangulated points as depths in the keyframe's
/// reference camera; with [`Alignment::CentresThenDepth`] the points are then fitted rigidly to
/// `gt_depth` (the keyframe's ground truth). Errors are the reason the reconstruction cannot be used.
pub fn align(
    output: &SfmOutput,
    reference: &BTreeMap<String, Pose>,
    config: &SfmConfig,
    camera: &Camera,
    gt_depth: &DepthImage,
) -> std::result::Result<Aligned, String> {
    if !output.ok {
        return Err(output.error.clone().unwrap_or_else(|| "reconstruction failed".into()));
    }
    let key_pose = reference.get(&output.keyframe).ok_or_else(|| format!("no reference pose for {}", output.keyframe))?;
    let (mut src, mut dst) = (Vec::new(), Vec::new());
    for (name, pose) in &output.cam_from_world {
        if let Some(r) = reference.get(name) {
            src.push(pose.centre());
            dst.push(r.translation);
        }
    }
    let sim = umeyama(&src, &dst).ok_or_else(|| format!("{} camera centres do not fix a similarity", src.len()))?;
    let rms = (src.iter().zip(&dst).map(|(s, d)| sim.apply(*s).distance_squared(*d)).sum::<f64>() / src.len() as f64).sqrt();
    let mu = dst.iter().copied().sum::<DVec3>() / dst.len() as f64;
    let spread = (dst.iter().map(|d| d.distance_squared(mu)).sum::<f64>() / dst.len() as f64).sqrt();
    if rms > config.max_alignment_rms_ratio * spread {
        return Err(format!("aligned camera centres are off by {rms:.3} m RMS (spread {spread:.3} m)"));
    }
    let camera_from_world = key_pose.inverse();
    let in_camera: Vec<DVec3> =
        output.points.iter().map(|p| camera_from_world.transform_point(sim.apply(DVec3::new(p[2], p[3], p[4])))).collect();
    let to_measurements = |points: &[DVec3]| -> Vec<Measurement> {
        output
            .points
            .iter()
            .zip(points)
            .map(|(p, q)| Measurement { uv: DVec2::new(p[0], p[1]), depth_m: q.z, reprojection_error_px: p[5] })
            .collect()
    };
    let centres_only = to_measurements(&in_camera);
    let (measurements, refinement) = match config.alignment {
        Alignment::Centres => (centres_only.clone(), None),
        Alignment::CentresThenDepth => {
            let fix = refine_to_depth(&in_camera, camera, gt_depth, 0.8, 20)
                .ok_or_else(|| "too few points over ground-truth depth to refine the alignment".to_string())?;
            let moved: Vec<DVec3> = in_camera.iter().map(|&p| fix.apply(p)).collect();
            (to_measurements(&moved), Some(fix))
        }
    };
    Ok(Aligned { measurements, centres_only, world_from_sfm: sim, refinement, centre_rms_m: rms, registered: src.len() })
}

/// The rigid transform (camera frame) that best moves `points` onto the surface of `depth`: each
/// point is paired with the ground-truth point on the ray through the pixel it projects into, the
/// `keep` fraction of pairs nearest to each other is fitted ([`rigid`]), and that repeats `iterations`
/// times or until it stops moving. `None` with fewer than 10 usable pairs.
pub fn refine_to_depth(points: &[DVec3], camera: &Camera, depth: &DepthImage, keep: f64, iterations: usize) -> Option<Similarity> {
    let mut total = Similarity { scale: 1.0, rotation: DMat3::IDENTITY, translation: DVec3::ZERO };
    let mut moved = points.to_vec();
    for _ in 0..iterations {
        let mut pairs: Vec<(f64, DVec3, DVec3)> = Vec::with_capacity(moved.len());
        for &p in &moved {
            let Some(uv) = camera.project(p) else { continue };
            if !camera.contains(uv) {
                continue;
            }
            let d = depth.get(uv.y.floor() as u32, uv.x.floor() as u32);
            if d > 0.0 {
                let q = camera.unproject(uv, d);
                pairs.push((p.distance(q), p, q));
            }
        }
        if pairs.len() < 10 {
            return None;
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        pairs.truncate(((pairs.len() as f64 * keep).ceil() as usize).max(10));
        let (src, dst): (Vec<DVec3>, Vec<DVec3>) = pairs.iter().map(|&(_, p, q)| (p, q)).unzip();
        let step = rigid(&src, &dst)?;
        moved.iter_mut().for_each(|p| *p = step.apply(*p));
        total = Similarity {
            scale: 1.0,
            rotation: step.rotation * total.rotation,
            translation: step.rotation * total.translation + step.translation,
        };
        let angle = (step.rotation - DMat3::IDENTITY).to_cols_array().iter().fold(0.0f64, |a, v| a.max(v.abs()));
        if step.translation.length() < 1e-6 && angle < 1e-9 {
            break;
        }
    }
    Some(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A synthetic reconstruction: reference cameras and points mapped into an arbitrary similarity
    /// frame must come back as the true depths.
    #[test]
    fn alignment_recovers_depths_from_a_similarity_frame() {
        let nadir = crate::trajectory::nadir_rotation();
        let names = ["0004.png", "0001.png", "0003.png", "0005.png", "0007.png"];
        let offsets = [DVec2::ZERO, DVec2::new(0.0, -20.0), DVec2::new(-25.0, 0.0), DVec2::new(25.0, 0.0), DVec2::new(0.0, 20.0)];
        let mut reference = BTreeMap::new();
        for (n, o) in names.iter().zip(offsets) {
            reference.insert(n.to_string(), Pose::new(nadir, DVec3::new(o.x, o.y, 500.0)).unwrap());
        }
        let sfm_from_world = Similarity {
            scale: 0.013,
            rotation: DMat3::from_axis_angle(DVec3::new(0.2, 0.9, -0.3).normalize(), 2.0),
            translation: DVec3::new(1.0, -2.0, 0.5),
        };
        let mut cam_from_world = BTreeMap::new();
        for (n, pose) in &reference {
            // cam_from_sfm = cam_from_world * world_from_sfm; with a similarity the camera frame is
            // scaled, so express the centre and orientation directly.
            let c = sfm_from_world.apply(pose.translation);
            let r_sfm_from_cam = sfm_from_world.rotation * pose.rotation;
            let r = r_sfm_from_cam.transpose();
            let t = -(r * c);
            cam_from_world.insert(n.clone(), SfmPose { rotation: r.transpose().to_cols_array_2d(), translation: t.to_array() });
        }
        let camera = Camera::new(2560.0, 2560.0, 256.0, 256.0, 512, 512).unwrap();
        let key = reference["0004.png"];
        let truth = [DVec3::new(3.0, 4.0, 12.0), DVec3::new(-20.0, 11.0, 0.5), DVec3::new(40.0, -30.0, -3.0)];
        let points = truth
            .iter()
            .map(|&w| {
                let uv = camera.project(key.inverse().transform_point(w)).unwrap();
                let s = sfm_from_world.apply(w);
                [uv.x, uv.y, s.x, s.y, s.z, 0.4, 3.0]
            })
            .collect();
        let out = SfmOutput {
            ok: true,
            error: None,
            pycolmap: "4.2.1".into(),
            keyframe: "0004.png".into(),
            attempts: 1,
            registered: names.iter().map(|s| s.to_string()).collect(),
            cam_from_world,
            points,
            num_points3d: 3,
        };
        let config = SfmConfig { alignment: Alignment::Centres, ..SfmConfig::default() };
        let no_depth = DepthImage::new(512, 512, vec![0.0; 512 * 512]).unwrap();
        let a = align(&out, &reference, &config, &camera, &no_depth).unwrap();
        assert_eq!(a.registered, 5);
        assert!(a.centre_rms_m < 1e-9);
        assert!(a.refinement.is_none());
        for (m, w) in a.measurements.iter().zip(truth) {
            let z = key.inverse().transform_point(w).z;
            assert!((m.depth_m - z).abs() < 1e-8, "{} vs {z}", m.depth_m);
        }
        // Refinement needs ground truth under the points.
        let refine = SfmConfig { alignment: Alignment::CentresThenDepth, ..config.clone() };
        assert!(align(&out, &reference, &refine, &camera, &no_depth).is_err());
        let failed = SfmOutput { ok: false, error: Some("keyframe not registered".into()), ..out };
        assert_eq!(align(&failed, &reference, &config, &camera, &no_depth).unwrap_err(), "keyframe not registered");
    }

    #[test]
    fn depth_refinement_undoes_a_rigid_offset() {
        // A tilted plane with a box on it as ground truth; points on it displaced by a known rigid
        // motion must be moved back.
        let camera = Camera::new(500.0, 500.0, 100.0, 100.0, 200, 200).unwrap();
        let surface = |uv: DVec2| {
            let base = 100.0 + 0.05 * uv.x + 0.02 * uv.y;
            if (60.0..120.0).contains(&uv.x) && (50.0..90.0).contains(&uv.y) { base - 8.0 } else { base }
        };
        let depth_m = (0..200 * 200).map(|i| surface(Camera::pixel_center(i / 200, i % 200))).collect();
        let depth = DepthImage::new(200, 200, depth_m).unwrap();
        let mut truth = Vec::new();
        for i in 0..400 {
            let uv = Camera::pixel_center((i * 37) % 197 + 1, (i * 53) % 193 + 3);
            truth.push(camera.unproject(uv, depth.get(uv.y as u32, uv.x as u32)));
        }
        let motion = Similarity {
            scale: 1.0,
            rotation: DMat3::from_axis_angle(DVec3::new(1.0, 0.4, 0.2).normalize(), 0.004),
            translation: DVec3::new(0.3, -0.2, 2.5),
        };
        let displaced: Vec<DVec3> = truth.iter().map(|&p| motion.apply(p)).collect();
        let fix = refine_to_depth(&displaced, &camera, &depth, 0.8, 50).unwrap();
        let err: f64 = displaced.iter().zip(&truth).map(|(p, t)| (fix.apply(*p).z - t.z).abs()).sum::<f64>() / truth.len() as f64;
        let before: f64 = displaced.iter().zip(&truth).map(|(p, t)| (p.z - t.z).abs()).sum::<f64>() / truth.len() as f64;
        assert!(before > 2.0 && err < 0.1, "mean depth error {before} m before, {err} m after");
    }
}
