//! The dataset generator: for every sequence a procedural world, a sweeping grid trajectory, rendered
//! keyframes (`Cams`, `Images`, `Depths`, optionally `Meshes`), the world's ground-truth DSM, and sparse
//! depth (`Pcds_N` from structure from motion, `Pcds_N_gt` from the ground truth at the same pixels),
//! with a manifest that records every parameter, the seed and the noise statistics.
//!
//! Long runs resume: every file is written atomically, each sequence keeps a record of what it wrote
//! (`generation.json`, with a fingerprint of the parameters each frame depends on), and a re-run skips
//! the frames whose files exist and whose fingerprint matches. Everything except `timing.json` is a
//! deterministic function of the configuration.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use terramesh_mesh::glam::DVec2;
use terramesh_mesh::{Camera, CamsFile, Pose};

use crate::capture::{CaptureSeeds, CaptureSpec, capture};
use crate::dsm::{Dsm, DsmMeta};
use terramesh_data::layout::{SPARSE_COUNTS, Sequence, frame_id};
use crate::noise::derive_seed;
use crate::render::{RenderSettings, SceneMotion, render_frame_moving, view_rect};
use crate::sfm::{SfmConfig, SfmEvent, SfmJob, SfmOutput};
use crate::realism::{ProfileAccumulator, ProfiledPoint, RealismAccumulator, RealismSummary};
use crate::sparse::{Dropped, Measurement, NoiseStats, pair_up, random_pixels, select};
use crate::trajectory::{Trajectory, TrajectorySpec};
use crate::world::{AppearanceFamily, Rect, SceneKind, SceneStats, World, WorldParams};
use crate::{SynthError, Result};

/// Bumped whenever generated content changes for the same parameters (it is part of every
/// fingerprint, so a re-run after such a change regenerates instead of mixing versions).
pub const GENERATOR_VERSION: u32 = 4;

/// Dataset sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// Tests and the demo: 2 sequences of 3 x 3 keyframes at 256 x 256 (under a minute with SfM).
    Tiny,
    /// CPU training: 8 sequences (5 / 1 / 2) of 6 x 5 keyframes at 256 x 256.
    Small,
    /// The paper: 20 sequences (14 / 2 / 4) of 10 x 20 keyframes at 512 x 512, WHU-like camera.
    Paper,
    /// The paper's sweep with a SensatUrban-like camera (512 x 512, f = 512, 50-90 m, scale 100), gimbal
    /// jitter and the drone capture model (sensor degradations, JPEG, photogrammetric holes), over
    /// urban, suburban and rural scenes, with campus worlds (as SensatUrban's Cambridge and Birmingham
    /// scans) held out for the cross-domain splits.
    Sensat,
    /// `sensat` with two sequences (train: campus, test: urban) of 3 x 3 keyframes: tests and quick
    /// looks.
    SensatTiny,
    /// CPU training data mixing both camera models at 256 x 256 (SensatUrban-like f = 256 at 50-80 m,
    /// WHU-like f = 1280 at ~500 m), one depth scale (100), the drone capture model: 22 sequences
    /// (10 / 2 / 4 in-domain, 2 / 4 cross-domain) of 6 x 5 keyframes, every split holding both cameras.
    TrainCpu,
}

impl Preset {
    /// Lower-case name.
    pub fn name(&self) -> &'static str {
        match self {
            Preset::Tiny => "tiny",
            Preset::Small => "small",
            Preset::Paper => "paper",
            Preset::Sensat => "sensat",
            Preset::SensatTiny => "sensat-tiny",
            Preset::TrainCpu => "train-cpu",
        }
    }
}

/// Camera intrinsics, flying height and depth encoding.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraSpec {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length, pixels (square pixels, principal point at the image centre).
    pub focal_px: f64,
    /// Flying height above z = 0 (about the mean terrain), metres: the nominal depth.
    pub altitude_m: f64,
    /// 16-bit depth values per metre.
    pub depth_scale: f64,
    /// Each sequence flies at a height drawn uniformly from this range (metres) instead of
    /// `altitude_m`; `None` flies every sequence at `altitude_m`.
    #[serde(default)]
    pub altitude_range_m: Option<[f64; 2]>,
}

impl CameraSpec {
    /// WHU-like: 512 x 512, f = 2560 px, ~500 m depth, depth scale 64 (1/64 m steps, at most 1024 m).
    pub fn whu() -> Self {
        Self { width: 512, height: 512, focal_px: 2560.0, altitude_m: 500.0, depth_scale: 64.0, altitude_range_m: None }
    }

    /// SensatUrban-like: 512 x 512, f = 512 px, ~65 m depth, depth scale 100.
    pub fn sensat() -> Self {
        Self { width: 512, height: 512, focal_px: 512.0, altitude_m: 65.0, depth_scale: 100.0, altitude_range_m: None }
    }

    /// Flying heights of the sequences: `altitude_range_m`, else `altitude_m` alone.
    pub fn altitude_bounds_m(&self) -> [f64; 2] {
        self.altitude_range_m.unwrap_or([self.altitude_m, self.altitude_m])
    }

    /// This camera with its flying height fixed for one sequence (drawn from `altitude_range_m` with
    /// `seed`).
    pub fn for_sequence(&self, seed: u64) -> Self {
        match self.altitude_range_m {
            Some([lo, hi]) => {
                let t = crate::noise::unit(crate::noise::mix64(seed));
                Self { altitude_m: lo + t * (hi - lo), altitude_range_m: None, ..*self }
            }
            None => *self,
        }
    }

    /// A short name of the intrinsics (`f512_512x512`), used to group statistics by camera model.
    pub fn model_name(&self) -> String {
        format!("f{}_{}x{}", self.focal_px, self.width, self.height)
    }

    /// The same field of view at another image size (focal length scaled with the width).
    pub fn resized(&self, width: u32, height: u32) -> Self {
        Self { width, height, focal_px: self.focal_px * width as f64 / self.width as f64, ..*self }
    }

    /// The pinhole camera.
    pub fn camera(&self) -> Result<Camera> {
        Camera::new(self.focal_px, self.focal_px, self.width as f64 / 2.0, self.height as f64 / 2.0, self.width, self.height)
            .map_err(|e| SynthError::mesh("<camera>", e))
    }

    /// Metres on the ground per pixel at the nominal depth.
    pub fn ground_sampling_m(&self) -> f64 {
        self.altitude_m / self.focal_px
    }
}

/// A split and how many sequences it gets.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SplitSpec {
    /// Folder name (`train`, `val`, `test`).
    pub name: String,
    /// Number of sequences.
    pub sequences: usize,
    /// Scene kinds of this split's sequences (cycled as [`GenConfig::scene_kinds`] are); empty: the
    /// dataset's. A cross-domain split names a kind that the training split never has.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub scene_kinds: Vec<SceneKind>,
    /// Appearance families of this split's sequences (cycled); empty: the dataset's
    /// [`GenConfig::families`].
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub families: Vec<AppearanceFamily>,
}

impl SplitSpec {
    /// A split of `sequences` sequences with the dataset's kinds and families.
    pub fn new(name: &str, sequences: usize) -> Self {
        Self { name: name.to_string(), sequences, scene_kinds: Vec::new(), families: Vec::new() }
    }

    /// A cross-domain split: only `scene_kinds` and `families`.
    pub fn held_out(name: &str, sequences: usize, scene_kinds: &[SceneKind], families: &[AppearanceFamily]) -> Self {
        Self { name: name.to_string(), sequences, scene_kinds: scene_kinds.to_vec(), families: families.to_vec() }
    }
}

/// The appearance families of the training presets' in-domain splits.
pub const TRAIN_FAMILIES: [AppearanceFamily; 4] =
    [AppearanceFamily::Summer, AppearanceFamily::Spring, AppearanceFamily::Autumn, AppearanceFamily::Overcast];

/// The families held out of training for the cross-domain splits (`val-xd`, `test-xd`): a dry summer
/// (bleached vegetation, hard shadows) and late winter (bare crowns, low sun, haze, low saturation).
pub const HELD_OUT_FAMILIES: [AppearanceFamily; 2] = [AppearanceFamily::Dry, AppearanceFamily::Winter];

/// The world kind held out of training for the cross-domain splits.
pub const HELD_OUT_KIND: SceneKind = SceneKind::Campus;

fn default_families() -> Vec<AppearanceFamily> {
    vec![AppearanceFamily::Summer]
}

/// Everything that determines a generated dataset.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GenConfig {
    /// Master seed: every random choice derives from it.
    pub seed: u64,
    /// Splits in order; sequences are numbered across them.
    pub splits: Vec<SplitSpec>,
    /// Scene kinds, cycled over the sequences (sequence i gets kinds[i % len]) of every split that
    /// names none of its own.
    pub scene_kinds: Vec<SceneKind>,
    /// Appearance families, cycled over the sequences (sequence i gets families[i % len]) of every
    /// split that names none of its own.
    #[serde(default = "default_families")]
    pub families: Vec<AppearanceFamily>,
    /// Camera and depth encoding. Its depth scale is the dataset's (one for all sequences).
    pub camera: CameraSpec,
    /// Camera models cycled over the sequences of each split (the `j`-th sequence of a split gets
    /// `camera_mix[j % len]`, so every split with two or more sequences holds both of two models);
    /// empty: every sequence uses `camera`. All must have `camera`'s depth scale.
    #[serde(default)]
    pub camera_mix: Vec<CameraSpec>,
    /// What the camera and the photogrammetric pipeline do to the clean renderings.
    #[serde(default = "CaptureSpec::clean")]
    pub capture: CaptureSpec,
    /// Trajectory shape and noise.
    pub trajectory: TrajectorySpec,
    /// Sparse-depth sizes N (`Pcds_N`, `Pcds_N_gt`).
    pub sparse_counts: Vec<usize>,
    /// Terrain grid spacing, metres.
    pub terrain_spacing_m: f64,
    /// Cell size of the ground-truth DSM, metres.
    pub dsm_resolution_m: f64,
    /// Rendering quality.
    pub render: RenderSettings,
    /// Structure from motion for the noisy sparse depth; `None` writes only the noiseless `Pcds_N_gt`
    /// (at seeded random pixels, as no feature positions exist).
    pub sfm: Option<SfmConfig>,
    /// Also write `Meshes/NNNN.ply`: the ground-truth surface each keyframe sees, in its camera frame.
    pub write_meshes: bool,
    /// Generate only these splits of the plan (empty: all). Their sequences keep the numbers, names and
    /// seeds they have in the whole plan, so one split of a larger dataset is regenerated byte for byte
    /// without the others (a test split without the training sequences before it).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub only_splits: Vec<String>,
}

impl GenConfig {
    /// A preset (WHU-like camera, structure from motion on).
    pub fn preset(preset: Preset) -> Self {
        let split = SplitSpec::new;
        // The cross-domain splits of the training presets: a world kind and families training never sees.
        let xd = |name: &str, sequences| SplitSpec::held_out(name, sequences, &[HELD_OUT_KIND], &HELD_OUT_FAMILIES);
        let paper = TrajectorySpec::paper();
        match preset {
            Preset::Tiny => Self {
                seed: 0,
                splits: vec![split("train", 1), split("test", 1)],
                scene_kinds: vec![SceneKind::Suburban, SceneKind::Urban],
                families: default_families(),
                camera: CameraSpec::whu().resized(256, 256),
                trajectory: TrajectorySpec { per_row: 3, rows: 3, ..paper },
                sparse_counts: SPARSE_COUNTS.to_vec(),
                terrain_spacing_m: 1.0,
                dsm_resolution_m: 0.5,
                render: RenderSettings { supersample: 2, shadow_map_px: 1024, parallel: true },
                sfm: Some(SfmConfig { image_scale: 2, ..SfmConfig::default() }),
                write_meshes: false,
                only_splits: Vec::new(),
                camera_mix: Vec::new(),
                capture: CaptureSpec::clean(),
            },
            // `small` is `tiny` with more, and more varied, sequences of longer sweeps.
            Preset::Small => Self {
                splits: vec![split("train", 5), split("val", 1), split("test", 2)],
                scene_kinds: SceneKind::ALL.to_vec(),
                trajectory: TrajectorySpec { per_row: 6, rows: 5, ..paper },
                ..Self::preset(Preset::Tiny)
            },
            Preset::Paper => Self {
                seed: 0,
                splits: vec![split("train", 14), split("val", 2), split("test", 4)],
                scene_kinds: SceneKind::ALL.to_vec(),
                families: TRAIN_FAMILIES.to_vec(),
                camera: CameraSpec::whu(),
                trajectory: paper,
                sparse_counts: SPARSE_COUNTS.to_vec(),
                terrain_spacing_m: 1.0,
                dsm_resolution_m: 0.25,
                render: RenderSettings { supersample: 2, shadow_map_px: 2048, parallel: true },
                sfm: Some(SfmConfig::default()),
                write_meshes: false,
                only_splits: Vec::new(),
                camera_mix: Vec::new(),
                capture: CaptureSpec::clean(),
            },
            // SensatUrban scanned Birmingham's and Cambridge's city centres and campuses.
            Preset::Sensat => Self {
                seed: 0,
                splits: vec![split("train", 14), split("val", 2), split("test", 4), xd("val-xd", 2), xd("test-xd", 4)],
                // Campus is held out for the cross-domain splits; urban blocks stand in for it in training.
                scene_kinds: vec![SceneKind::Urban, SceneKind::Suburban, SceneKind::Urban, SceneKind::Rural],
                families: TRAIN_FAMILIES.to_vec(),
                camera: CameraSpec { altitude_range_m: Some([50.0, 90.0]), ..CameraSpec::sensat() },
                trajectory: TrajectorySpec { attitude_noise_deg: 2.5, ..paper },
                sparse_counts: SPARSE_COUNTS.to_vec(),
                terrain_spacing_m: 0.5,
                dsm_resolution_m: 0.1,
                render: RenderSettings { supersample: 2, shadow_map_px: 2048, parallel: true },
                sfm: Some(SfmConfig::realistic()),
                write_meshes: false,
                only_splits: Vec::new(),
                camera_mix: Vec::new(),
                capture: CaptureSpec::drone(),
            },
            Preset::SensatTiny => Self {
                splits: vec![split("train", 1), split("test", 1)],
                scene_kinds: vec![SceneKind::Campus, SceneKind::Urban],
                families: vec![AppearanceFamily::Summer, AppearanceFamily::Autumn],
                trajectory: TrajectorySpec { per_row: 3, rows: 3, ..Self::preset(Preset::Sensat).trajectory },
                ..Self::preset(Preset::Sensat)
            },
            Preset::TrainCpu => {
                let sensat = CameraSpec { altitude_range_m: Some([50.0, 80.0]), ..CameraSpec::sensat() }.resized(256, 256);
                let whu = CameraSpec { depth_scale: 100.0, ..CameraSpec::whu() }.resized(256, 256);
                Self {
                    // 27 x 30 = 810 training keyframes: three times the 264 the v3 model learned from.
                    splits: vec![split("train", 27), split("val", 2), split("test", 4), xd("val-xd", 2), xd("test-xd", 4)],
                    // Three kinds against two cameras: every kind is flown with both; campus is held out.
                    scene_kinds: vec![SceneKind::Urban, SceneKind::Suburban, SceneKind::Rural],
                    camera: sensat,
                    camera_mix: vec![sensat, whu],
                    trajectory: TrajectorySpec { per_row: 6, rows: 5, ..Self::preset(Preset::Sensat).trajectory },
                    terrain_spacing_m: 1.0,
                    dsm_resolution_m: 0.25,
                    render: RenderSettings { supersample: 2, shadow_map_px: 1024, parallel: true },
                    sfm: Some(SfmConfig { image_scale: 2, ..SfmConfig::realistic() }),
                    ..Self::preset(Preset::Sensat)
                }
            }
        }
    }

    /// Checks every parameter.
    pub fn validate(&self) -> Result<()> {
        self.trajectory.validate()?;
        self.render.validate()?;
        self.capture.validate()?;
        terramesh_data::image_io::check_scale(self.camera.depth_scale)?;
        for c in std::iter::once(&self.camera).chain(&self.camera_mix) {
            c.camera()?;
            let [lo, hi] = c.altitude_bounds_m();
            if !(c.altitude_m > 5.0 && c.altitude_m.is_finite() && lo > 5.0 && hi >= lo && hi.is_finite()) {
                return Err(SynthError::bad_parameter("altitude_m", format!("{} in {:?}", c.altitude_m, c.altitude_range_m), "must be finite and > 5 m"));
            }
            if (c.altitude_m.max(hi) + 40.0) * c.depth_scale > 65535.0 {
                return Err(SynthError::bad_parameter(
                    "altitude_m",
                    c.altitude_m.max(hi),
                    "altitude + 40 m of relief must fit in 16 bits at the depth scale (65535 / scale metres)",
                ));
            }
            if c.depth_scale != self.camera.depth_scale {
                return Err(SynthError::bad_parameter("camera_mix depth_scale", c.depth_scale, "every camera of a dataset must use the dataset's depth scale (camera.depth_scale)"));
            }
        }
        if self.splits.is_empty() || self.splits.iter().all(|s| s.sequences == 0) {
            return Err(SynthError::bad_parameter("splits", format!("{:?}", self.splits), "need at least one sequence"));
        }
        for s in &self.splits {
            if s.name.is_empty() || s.name.contains(['/', '\\']) || s.name.starts_with('.') {
                return Err(SynthError::bad_parameter("split name", &s.name, "must be a plain folder name"));
            }
        }
        for name in &self.only_splits {
            if !self.splits.iter().any(|s| &s.name == name && s.sequences > 0) {
                let have: Vec<&str> = self.splits.iter().filter(|s| s.sequences > 0).map(|s| s.name.as_str()).collect();
                return Err(SynthError::bad_parameter("only_splits", format!("{name} (the plan's splits: {})", have.join(", ")), "must name splits of the plan that have sequences"));
            }
        }
        if self.scene_kinds.is_empty() {
            return Err(SynthError::bad_parameter("scene_kinds", "[]", "need at least one scene kind"));
        }
        if self.families.is_empty() {
            return Err(SynthError::bad_parameter("families", "[]", "need at least one appearance family"));
        }
        if self.sparse_counts.is_empty() || self.sparse_counts.contains(&0) {
            return Err(SynthError::bad_parameter("sparse_counts", format!("{:?}", self.sparse_counts), "need one or more N > 0"));
        }
        if let Some(sfm) = &self.sfm {
            if !(1..=4).contains(&sfm.image_scale) {
                return Err(SynthError::bad_parameter("sfm image_scale", sfm.image_scale, "must be 1, 2, 3 or 4"));
            }
            if sfm.max_alignment_rms_ratio.is_nan() || sfm.max_alignment_rms_ratio <= 0.0 || sfm.max_attempts == 0 {
                return Err(SynthError::bad_parameter("sfm", format!("{sfm:?}"), "needs max_alignment_rms_ratio > 0 and max_attempts >= 1"));
            }
            if let Some(extra) = &sfm.extra_noise {
                extra.validate()?;
            }
            if let Some(d) = &sfm.densify {
                d.validate()?;
            }
            if let Some(n) = &sfm.structured_noise {
                n.validate()?;
            }
        }
        if !(self.terrain_spacing_m >= 0.1 && self.terrain_spacing_m <= 20.0) {
            return Err(SynthError::bad_parameter("terrain_spacing_m", self.terrain_spacing_m, "must be in [0.1, 20] m"));
        }
        if !(self.dsm_resolution_m >= 0.02 && self.dsm_resolution_m <= 50.0) {
            return Err(SynthError::bad_parameter("dsm_resolution_m", self.dsm_resolution_m, "must be in [0.02, 50] m"));
        }
        Ok(())
    }

    /// The sequences this configuration generates, in order.
    pub fn sequences(&self) -> Vec<SequencePlan> {
        let mut out = Vec::new();
        for split in &self.splits {
            for j in 0..split.sequences {
                let index = out.len();
                let kinds = if split.scene_kinds.is_empty() { &self.scene_kinds } else { &split.scene_kinds };
                let families = if split.families.is_empty() { &self.families } else { &split.families };
                let kind = kinds[index % kinds.len()];
                let family = families[index % families.len()];
                let world_seed = derive_seed(self.seed, 1000 + index as u64);
                let model = if self.camera_mix.is_empty() { self.camera } else { self.camera_mix[j % self.camera_mix.len()] };
                out.push(SequencePlan {
                    index,
                    split: split.name.clone(),
                    name: format!("{index:03}_{}", kind.name()),
                    kind,
                    family,
                    world_seed,
                    camera: model.for_sequence(derive_seed(world_seed, 4)),
                });
            }
        }
        out
    }

    /// The sequences a run generates: [`GenConfig::sequences`], less those outside `only_splits`.
    pub fn planned(&self) -> Vec<SequencePlan> {
        let mut plans = self.sequences();
        if !self.only_splits.is_empty() {
            plans.retain(|p| self.only_splits.contains(&p.split));
        }
        plans
    }
}

/// One sequence to generate.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SequencePlan {
    /// Position across all splits.
    pub index: usize,
    /// Split folder.
    pub split: String,
    /// Sequence folder (`NNN_kind`).
    pub name: String,
    /// Scene kind.
    pub kind: SceneKind,
    /// Appearance family its capture conditions are drawn from.
    #[serde(default = "AppearanceFamily::default_family")]
    pub family: AppearanceFamily,
    /// Seed of its world, trajectory and sampling.
    pub world_seed: u64,
    /// Its camera, flying height fixed (see [`CameraSpec::for_sequence`]).
    pub camera: CameraSpec,
}

impl SequencePlan {
    /// Tallest building allowed: well below the camera.
    fn max_building_m(&self) -> f64 {
        (0.4 * self.camera.altitude_m).min(60.0)
    }
}

/// What the generator reports while it works (all methods default to doing nothing).
pub trait Progress: Sync {
    /// A stage of a sequence begins with `total` steps.
    fn begin(&self, _sequence: &str, _stage: Stage, _total: u64) {}
    /// `n` more steps of the current stage are done.
    fn advance(&self, _n: u64) {}
    /// The current stage is done.
    fn finish(&self) {}
    /// Something worth telling (a skipped frame, an SfM failure).
    fn note(&self, _message: &str) {}
    /// A sequence is complete.
    fn sequence_done(&self, _sequence: &str) {}
}

/// A progress sink that ignores everything.
pub struct NoProgress;

impl Progress for NoProgress {}

/// Stages of a sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Rendering keyframes.
    Render,
    /// Structure from motion (feature extraction, matching, mapping).
    Sfm,
    /// Writing sparse depth.
    Sparse,
    /// Rasterizing the DSM.
    Dsm,
}

impl Stage {
    /// Short name.
    pub fn name(&self) -> &'static str {
        match self {
            Stage::Render => "render",
            Stage::Sfm => "sfm",
            Stage::Sparse => "sparse",
            Stage::Dsm => "dsm",
        }
    }
}

/// Outcome of structure from motion for one keyframe.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SfmRecord {
    /// Whether it gave noisy sparse depth.
    pub ok: bool,
    /// Why not.
    pub reason: Option<String>,
    /// Attempts the script made.
    pub attempts: u32,
    /// Images registered (of the keyframe and its neighbours).
    pub registered: usize,
    /// Keyframe points triangulated.
    pub triangulated: usize,
    /// RMS of the aligned against the reference camera centres, metres.
    pub centre_rms_m: Option<f64>,
    /// Noise of all triangulated keyframe points after the centre similarity alone, against the
    /// ground truth at their pixels (what [`crate::sfm::Alignment::Centres`] would have written).
    pub centres_only_noise: Option<NoiseStats>,
    /// Noise of all triangulated keyframe points as aligned, before any top-up ([`crate::sfm::ExtraNoise`], [`crate::realism`]):
    /// what the pipeline alone measured.
    #[serde(default)]
    pub pipeline_noise: Option<NoiseStats>,
    /// The rigid correction of the depth refinement: translation (metres) and rotation (degrees).
    pub refinement: Option<[f64; 2]>,
    /// Points added by the [`crate::realism::Densify`] top-up.
    #[serde(default)]
    pub densified: usize,
}

/// What was written for one frame.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FrameRecord {
    /// Grid row.
    pub row: usize,
    /// Grid column.
    pub col: usize,
    /// Fingerprint of the parameters its rendering depends on.
    pub render_fingerprint: String,
    /// Fingerprint of the parameters its sparse depth depends on (`None` until written).
    pub sparse_fingerprint: Option<String>,
    /// Structure from motion outcome (`None` when SfM was skipped).
    pub sfm: Option<SfmRecord>,
    /// Points written per N.
    pub counts: BTreeMap<usize, usize>,
    /// Measurements dropped before subsampling.
    pub dropped: Option<Dropped>,
}

/// A sequence's generation record (`generation.json`).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SequenceState {
    /// Per frame id.
    pub frames: BTreeMap<String, FrameRecord>,
    /// Fingerprint of the written DSM.
    pub dsm_fingerprint: Option<String>,
}

/// Sparse-depth summary of a sequence for one N.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SparseSummary {
    /// Frames with N points.
    pub frames_full: usize,
    /// Frames with fewer than N (but some) points.
    pub frames_short: usize,
    /// Frames with no points (SfM failed).
    pub frames_empty: usize,
    /// Fewest points in a frame.
    pub min_points: usize,
    /// Mean points per frame.
    pub mean_points: f64,
    /// Noisy against noiseless depth over all frames (`None` without SfM).
    pub noise: Option<NoiseStats>,
}

/// World facts worth recording.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WorldSummary {
    /// Buildings (rooftop structures included).
    pub buildings: usize,
    /// Trees.
    pub trees: usize,
    /// Roads and tracks.
    pub roads: usize,
    /// Lowest terrain and highest point, metres.
    pub z_range_m: [f64; 2],
    /// Sun elevation, degrees.
    pub sun_elevation_deg: f64,
    /// Sun azimuth (counter-clockwise from east), degrees.
    pub sun_azimuth_deg: f64,
    /// Its elements counted (roof kinds, parapets, courtyards, tree heights, cars, ponds, lawns,
    /// footpaths, car parks, new asphalt, plazas, terrain range).
    #[serde(default)]
    pub elements: SceneStats,
}

/// A sequence's entry in the manifest.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SequenceManifest {
    /// The plan it was generated from.
    pub plan: SequencePlan,
    /// Keyframes.
    pub frames: usize,
    /// Grid rows and keyframes per row.
    pub grid: [usize; 2],
    /// The world.
    pub world: WorldSummary,
    /// The DSM files (relative to the sequence folder).
    pub dsm: DsmMeta,
    /// Keyframes whose SfM succeeded.
    pub sfm_succeeded: usize,
    /// Keyframes whose SfM failed, with the reason (they have empty `Pcds_*` files).
    pub sfm_failed: BTreeMap<String, String>,
    /// Per N.
    pub sparse: BTreeMap<usize, SparseSummary>,
    /// Median over the keyframes of their median |error| after the centre similarity alone, metres
    /// (see [`SfmRecord::centres_only_noise`]; `None` without SfM).
    pub centres_only_median_abs_error_m: Option<f64>,
    /// Fraction of the keyframes' pixels without data (depth 0, black RGB), as written.
    #[serde(default)]
    pub hole_fraction: f64,
    /// What the pipeline alone measured, before any top-up ([`crate::sfm::ExtraNoise`], [`crate::realism`]) (see
    /// [`SfmRecord::pipeline_noise`]): median over keyframes of their median relative error, and
    /// the fraction of all their points more than 5 % off. `None` without SfM.
    #[serde(default)]
    pub pipeline_noise: Option<PipelineNoise>,
    /// The real-data tables of DESIGN.md measured on the sequence as written (see
    /// [`crate::realism`]).
    #[serde(default)]
    pub realism: RealismSummary,
}

/// Summary of [`SfmRecord::pipeline_noise`] over a sequence.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PipelineNoise {
    /// Median over keyframes of the median relative error.
    pub median_rel_error: f64,
    /// Fraction of all triangulated points more than 5 % off.
    pub outlier_fraction: f64,
    /// Points-weighted mean of the keyframes' mean / median absolute error.
    pub mean_over_median: f64,
}

/// `manifest.json` at the dataset root.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Manifest {
    /// Always `terramesh-dataset`.
    pub format: String,
    /// [`GENERATOR_VERSION`].
    pub generator_version: u32,
    /// The configuration (every generation parameter and the seed).
    pub config: GenConfig,
    /// pycolmap version used (`None` without SfM).
    pub pycolmap_version: Option<String>,
    /// Definition of the outlier fraction in the noise statistics.
    pub outlier_rule: String,
    /// The sequences generated so far.
    pub sequences: Vec<SequenceManifest>,
    /// Noise over all sequences per N (empty without SfM).
    pub noise_total: BTreeMap<usize, NoiseStats>,
    /// The same per camera model ([`CameraSpec::model_name`]) and split: `"<split>/<model>"`.
    #[serde(default)]
    pub noise_by_split_and_camera: BTreeMap<String, BTreeMap<usize, NoiseStats>>,
    /// Fraction of all keyframe pixels without data.
    #[serde(default)]
    pub hole_fraction: f64,
    /// The depth scale of every depth PNG of the dataset (values per metre).
    #[serde(default)]
    pub depth_scale: f64,
    /// The real-data tables of DESIGN.md per split.
    #[serde(default)]
    pub realism_by_split: BTreeMap<String, RealismSummary>,
}

impl Manifest {
    /// The depth scale of the dataset's PNGs (manifests written before the field existed keep it in
    /// `config.camera.depth_scale`).
    pub fn dataset_depth_scale(&self) -> f64 {
        if self.depth_scale > 0.0 { self.depth_scale } else { self.config.camera.depth_scale }
    }
}

/// Wall-clock seconds per stage of a sequence (not deterministic; kept out of the manifest).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SequenceTiming {
    /// Sequence name.
    pub name: String,
    /// Keyframes rendered in this run (the others were already there).
    pub rendered: usize,
    /// Keyframes whose sparse depth was written in this run.
    pub sparse_written: usize,
    /// World generation.
    pub world_s: f64,
    /// Rendering.
    pub render_s: f64,
    /// Structure from motion and sparse depth.
    pub sparse_s: f64,
    /// DSM.
    pub dsm_s: f64,
}

/// What [`generate_dataset`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct GenReport {
    /// The manifest as written.
    pub manifest: Manifest,
    /// Per-sequence timings of this run. `timing.json` holds the same, except for sequences this run
    /// found complete: for those it keeps the timings of the run that generated them.
    pub timing: Vec<SequenceTiming>,
}

/// FNV-1a, 64 bit: a stable hash of names and configs (seeds, fingerprints) across runs and machines.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

fn fingerprint(value: &serde_json::Value) -> String {
    format!("{:016x}", fnv1a(value.to_string().as_bytes()))
}

fn to_json<T: serde::Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).unwrap_or(serde_json::Value::Null)
}

fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| SynthError::json(path, e))?;
    Ok(terramesh_data::image_io::write_file(path, text.as_bytes())?)
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Option<T> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

/// Removes the temporary files (`.<name>.tmp<pid>-<n>`, see `terramesh_mesh::io::write_atomic`) that a
/// run killed in the middle of a write leaves in a sequence folder and its layout folders, so a resumed
/// run ends with exactly the files of an uninterrupted one.
fn remove_stale_temporaries(seq_dir: &Path) {
    remove_stale_temporaries_in(seq_dir);
    for e in std::fs::read_dir(seq_dir).into_iter().flatten().flatten() {
        if e.path().is_dir() {
            remove_stale_temporaries_in(&e.path());
        }
    }
}

/// The same for the files directly in `dir`.
fn remove_stale_temporaries_in(dir: &Path) {
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        let temporary = p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with('.') && n.contains(".tmp"));
        if temporary && p.is_file() {
            let _ = std::fs::remove_file(&p);
        }
    }
}

/// Removes the sequences an earlier generation wrote into `out_dir` (their folder holds its
/// `generation.json`) that `config` does not plan, with their contact sheets: regenerating with another
/// preset, seed or generator version must not leave old sequences for training to pick up. Folders the
/// generator did not write are left alone.
fn remove_unplanned_sequences(config: &GenConfig, out_dir: &Path, progress: &dyn Progress) -> Result<()> {
    let planned: std::collections::BTreeSet<(String, String)> = config.planned().into_iter().map(|p| (p.split, p.name)).collect();
    let Ok(splits) = std::fs::read_dir(out_dir) else { return Ok(()) };
    for split in splits.flatten() {
        let split_name = split.file_name().to_string_lossy().into_owned();
        if !split.path().is_dir() || split_name.starts_with('.') || split_name == "preview" {
            continue;
        }
        let Ok(sequences) = std::fs::read_dir(split.path()) else { continue };
        for seq in sequences.flatten() {
            let name = seq.file_name().to_string_lossy().into_owned();
            let dir = seq.path();
            if planned.contains(&(split_name.clone(), name.clone())) || !dir.join("generation.json").is_file() {
                continue;
            }
            progress.note(&format!("removing {split_name}/{name}: written by an earlier generation, not part of this one"));
            std::fs::remove_dir_all(&dir).map_err(|e| SynthError::io(&dir, e))?;
            let sheet = crate::preview::sheet_path(out_dir, &split_name, &name);
            if sheet.is_file() {
                std::fs::remove_file(&sheet).map_err(|e| SynthError::io(&sheet, e))?;
            }
        }
    }
    Ok(())
}

/// A run limited to some splits (`only_splits`) plans only their sequences, so
/// [`remove_unplanned_sequences`] would delete the sequences of the plan's other splits that `out_dir`
/// already holds (an earlier run of the whole plan, or of another split): refused before any work, with
/// the way out, instead of losing finished data.
fn refuse_to_drop_other_splits(config: &GenConfig, out_dir: &Path) -> Result<()> {
    if config.only_splits.is_empty() {
        return Ok(());
    }
    let held: Vec<String> = config
        .sequences()
        .into_iter()
        .filter(|p| !config.only_splits.contains(&p.split))
        .map(|p| format!("{}/{}", p.split, p.name))
        .filter(|name| out_dir.join(name).join("generation.json").is_file())
        .collect();
    if held.is_empty() {
        return Ok(());
    }
    Err(SynthError::bad_parameter(
        "only_splits",
        format!("{} ({} already holds {})", config.only_splits.join(","), out_dir.display(), held.join(", ")),
        "would remove the plan's other splits that the folder already holds; generate the whole plan there (without --only-split: finished sequences are reused, missing ones added) or into another folder",
    ))
}

/// Generates (or completes) the dataset of `config` in `out_dir`.
pub fn generate_dataset(config: &GenConfig, out_dir: &Path, progress: &dyn Progress) -> Result<GenReport> {
    config.validate()?;
    refuse_to_drop_other_splits(config, out_dir)?;
    std::fs::create_dir_all(out_dir).map_err(|e| SynthError::io(out_dir, e))?;
    remove_stale_temporaries_in(out_dir);
    remove_unplanned_sequences(config, out_dir, progress)?;
    let pycolmap_version = match &config.sfm {
        Some(sfm) => Some(crate::sfm::pycolmap_version(&sfm.python)?),
        None => None,
    };
    let mut manifest = Manifest {
        format: "terramesh-dataset".to_string(),
        generator_version: GENERATOR_VERSION,
        config: config.clone(),
        pycolmap_version,
        outlier_rule: format!("|noisy - gt| / gt > {}", crate::sparse::OUTLIER_REL_ERROR),
        sequences: Vec::new(),
        noise_total: BTreeMap::new(),
        noise_by_split_and_camera: BTreeMap::new(),
        hole_fraction: 0.0,
        depth_scale: config.camera.depth_scale,
        realism_by_split: BTreeMap::new(),
    };
    let mut realism: BTreeMap<String, RealismAccumulator> = BTreeMap::new();
    let mut by_group: BTreeMap<String, BTreeMap<usize, Vec<(f64, f64)>>> = BTreeMap::new();
    let mut timing = Vec::new();
    // `timing.json` keeps, per sequence, the timings of the last run that generated any of its files: a
    // re-run that finds a sequence complete must not replace how long it took with zeros.
    let timing_path = out_dir.join("timing.json");
    let earlier: Vec<SequenceTiming> =
        std::fs::read(&timing_path).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default();
    let mut recorded = Vec::new();
    let mut all_pairs: BTreeMap<usize, Vec<(f64, f64)>> = BTreeMap::new();
    for plan in config.planned() {
        let (entry, t, pairs, seq_realism) = generate_sequence(config, &plan, out_dir, progress)?;
        realism.entry(plan.split.clone()).or_default().merge(&seq_realism);
        manifest.realism_by_split = realism.iter().map(|(k, v)| (k.clone(), v.finish())).collect();
        // A contact sheet drawn before frames were re-rendered or re-sampled shows the old data.
        let sheet = crate::preview::sheet_path(out_dir, &plan.split, &plan.name);
        if (t.rendered > 0 || t.sparse_written > 0) && sheet.is_file() {
            std::fs::remove_file(&sheet).map_err(|e| SynthError::io(&sheet, e))?;
        }
        manifest.sequences.push(entry);
        let did_work = t.rendered > 0 || t.sparse_written > 0;
        recorded.push(earlier.iter().find(|e| !did_work && e.name == t.name).cloned().unwrap_or_else(|| t.clone()));
        timing.push(t);
        progress.sequence_done(&plan.name);
        let group = format!("{}/{}", plan.split, plan.camera.model_name());
        for (n, p) in pairs {
            by_group.entry(group.clone()).or_default().entry(n).or_default().extend(p.iter().copied());
            all_pairs.entry(n).or_default().extend(p);
        }
        if config.sfm.is_some() {
            let stats = |m: &BTreeMap<usize, Vec<(f64, f64)>>| -> BTreeMap<usize, NoiseStats> {
                m.iter().map(|(n, p)| (*n, NoiseStats::from_pairs(p.iter().copied()))).collect()
            };
            manifest.noise_total = stats(&all_pairs);
            manifest.noise_by_split_and_camera = by_group.iter().map(|(g, m)| (g.clone(), stats(m))).collect();
        }
        let frames: usize = manifest.sequences.iter().map(|s| s.frames).sum();
        manifest.hole_fraction = manifest.sequences.iter().map(|s| s.hole_fraction * s.frames as f64).sum::<f64>() / frames.max(1) as f64;
        // Written after every sequence so an interrupted run still documents what exists.
        write_json(&out_dir.join("manifest.json"), &manifest)?;
        write_json(&timing_path, &recorded)?;
    }
    // The SfM work folders are removed sequence by sequence; drop their (now empty) parents too.
    let work = out_dir.join(".work");
    if let Ok(entries) = std::fs::read_dir(&work) {
        for e in entries.flatten() {
            let _ = std::fs::remove_dir(e.path());
        }
        let _ = std::fs::remove_dir(&work);
    }
    Ok(GenReport { manifest, timing })
}

type SequenceOutcome = (SequenceManifest, SequenceTiming, BTreeMap<usize, Vec<(f64, f64)>>, RealismAccumulator);

fn generate_sequence(config: &GenConfig, plan: &SequencePlan, out_dir: &Path, progress: &dyn Progress) -> Result<SequenceOutcome> {
    let camera = plan.camera.camera()?;
    let scale = config.camera.depth_scale;
    let seq = Sequence::create(out_dir, &plan.split, &plan.name, scale)?;
    let state_path = seq.dir().join("generation.json");
    remove_stale_temporaries(seq.dir());
    let mut state: SequenceState = read_json(&state_path).unwrap_or_default();
    let mut timing = SequenceTiming { name: plan.name.clone(), ..Default::default() };

    let t = Instant::now();
    let trajectory = Trajectory::sweep(&config.trajectory, &camera, DVec2::ZERO, plan.camera.altitude_m, derive_seed(plan.world_seed, 1))?;
    // The terrain never goes below -20 m (its relief amplitude is at most 16 m), so footprints on a
    // plane further down hold every view, with room for tilted corner rays.
    let extent = trajectory.ground_extent(&camera, -40.0)?.expand(20.0);
    let world = World::generate(&WorldParams {
        kind: plan.kind,
        seed: plan.world_seed,
        extent,
        terrain_spacing_m: config.terrain_spacing_m,
        max_building_m: plan.max_building_m(),
        family: plan.family,
    })?;
    timing.world_s = t.elapsed().as_secs_f64();

    let base = serde_json::json!({
        "generator_version": GENERATOR_VERSION,
        "seed": config.seed,
        "plan": to_json(plan),
        "camera": to_json(&plan.camera),
        "depth_scale": scale,
        "capture": to_json(&config.capture),
        "trajectory": to_json(&config.trajectory),
        "terrain_spacing_m": config.terrain_spacing_m,
        "render": {"supersample": config.render.supersample, "shadow_map_px": config.render.shadow_map_px},
        "write_meshes": config.write_meshes,
    });
    let ids: Vec<String> = trajectory.keyframes.iter().map(|k| frame_id(k.index)).collect();
    let motion = |k: usize| {
        (config.capture.canopy_sway_m > 0.0)
            .then(|| SceneMotion { seed: derive_seed(plan.world_seed, 30_000 + k as u64), canopy_sway_m: config.capture.canopy_sway_m })
    };
    let capture_seeds = |k: usize| CaptureSeeds { frame: derive_seed(plan.world_seed, 20_000 + k as u64), world: derive_seed(plan.world_seed, 3) };
    let render_fp: Vec<String> =
        ids.iter().map(|id| fingerprint(&serde_json::json!({"base": base, "frame": id}))).collect();

    // Keyframes.
    let t = Instant::now();
    progress.begin(&plan.name, Stage::Render, ids.len() as u64);
    for (k, key) in trajectory.keyframes.iter().enumerate() {
        let id = &ids[k];
        let mut files = vec![seq.cams_path(id), seq.image_path(id), seq.depth_path(id)];
        if config.write_meshes {
            files.push(seq.mesh_path(id, "ply"));
        }
        let done = state.frames.get(id).is_some_and(|r| r.render_fingerprint == render_fp[k]) && files.iter().all(|p| p.is_file());
        if !done {
            let frame = render_frame_moving(&world, &camera, &key.world_from_camera, &config.render, motion(k))?;
            let shot = capture(&config.capture, &frame, &camera, &key.world_from_camera, 1.0, capture_seeds(k))?;
            seq.write_cams(id, &CamsFile { camera, world_from_camera: key.world_from_camera })?;
            seq.write_image(id, &shot.rgb)?;
            seq.write_depth(id, &shot.depth)?;
            if config.write_meshes {
                let path = seq.mesh_path(id, "ply");
                if let Some(dir) = path.parent() {
                    std::fs::create_dir_all(dir).map_err(|e| SynthError::io(dir, e))?;
                }
                terramesh_mesh::io::write_ply(&path, &frame.visible_mesh, terramesh_mesh::io::PlyFormat::BinaryLittleEndian)
                    .map_err(|e| SynthError::mesh(&path, e))?;
            }
            state.frames.insert(
                id.clone(),
                FrameRecord {
                    row: key.row,
                    col: key.col,
                    render_fingerprint: render_fp[k].clone(),
                    sparse_fingerprint: None,
                    sfm: None,
                    counts: BTreeMap::new(),
                    dropped: None,
                },
            );
            write_json(&state_path, &state)?;
            timing.rendered += 1;
        }
        progress.advance(1);
    }
    progress.finish();
    timing.render_s = t.elapsed().as_secs_f64();

    // Sparse depth.
    let t = Instant::now();
    let neighbours: Vec<Vec<usize>> = (0..ids.len()).map(|k| trajectory.neighbours(k, 4)).collect();
    let sfm_fp = config.sfm.as_ref().map(|s| {
        let mut v = to_json(s);
        if let Some(obj) = v.as_object_mut() {
            // Which interpreter runs the script does not change what it computes.
            obj.remove("python");
        }
        v
    });
    let sparse_fp: Vec<String> = (0..ids.len())
        .map(|k| {
            let deps: Vec<&String> = std::iter::once(k).chain(neighbours[k].iter().copied()).map(|j| &render_fp[j]).collect();
            fingerprint(&serde_json::json!({"renders": deps, "sfm": sfm_fp, "counts": config.sparse_counts, "seed": config.seed}))
        })
        .collect();
    let sparse_files = |id: &str| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = config.sparse_counts.iter().map(|&n| seq.sparse_path(id, n, false)).collect();
        if config.sfm.is_some() {
            v.extend(config.sparse_counts.iter().map(|&n| seq.sparse_path(id, n, true)));
        }
        v
    };
    let pending: Vec<usize> = (0..ids.len())
        .filter(|&k| {
            let r = state.frames.get(&ids[k]);
            !(r.is_some_and(|r| r.sparse_fingerprint.as_deref() == Some(sparse_fp[k].as_str()))
                && sparse_files(&ids[k]).iter().all(|p| p.is_file()))
        })
        .collect();
    let poses: BTreeMap<String, Pose> =
        trajectory.keyframes.iter().map(|k| (format!("{}.png", ids[k.index]), k.world_from_camera)).collect();
    let mut writer =
        SparseWriter { config, seq: &seq, plan, ids: &ids, poses: &poses, world: &world, state: &mut state, state_path: &state_path, sparse_fp: &sparse_fp };
    if !pending.is_empty() {
        match &config.sfm {
            Some(sfm) => {
                let work = out_dir.join(".work").join(&plan.split).join(&plan.name);
                let jobs: Vec<SfmJob> = pending
                    .iter()
                    .map(|&k| SfmJob {
                        id: ids[k].clone(),
                        keyframe: format!("{}.png", ids[k]),
                        images: std::iter::once(k).chain(neighbours[k].iter().copied()).map(|j| format!("{}.png", ids[j])).collect(),
                        output: work.join(format!("{}.json", ids[k])),
                    })
                    .collect();
                let k_img = sfm.image_scale;
                let (image_dir, sfm_camera) = if k_img == 1 {
                    (seq.dir().join(terramesh_data::layout::dirs::IMAGES), camera)
                } else {
                    // Sharper renderings of the keyframes the jobs need, for SfM only.
                    let dir = work.join("images");
                    let sharp = camera.scaled(k_img as f64).map_err(|e| SynthError::mesh("<camera>", e))?;
                    let mut needed: Vec<usize> = jobs.iter().flat_map(|j| j.images.iter()).filter_map(|n| ids.iter().position(|id| format!("{id}.png") == *n)).collect();
                    needed.sort_unstable();
                    needed.dedup();
                    progress.begin(&plan.name, Stage::Render, needed.len() as u64);
                    for k in needed {
                        let path = dir.join(format!("{}.png", ids[k]));
                        if !path.is_file() {
                            let pose = &trajectory.keyframes[k].world_from_camera;
                            let frame = render_frame_moving(&world, &sharp, pose, &config.render, motion(k))?;
                            let shot = capture(&config.capture, &frame, &sharp, pose, k_img as f64, capture_seeds(k))?;
                            terramesh_data::image_io::write_rgb_png(&path, &shot.rgb)?;
                        }
                        progress.advance(1);
                    }
                    progress.finish();
                    (dir, sharp)
                };
                // Extraction and matching are two steps; each keyframe's mapping one more.
                progress.begin(&plan.name, Stage::Sfm, jobs.len() as u64 + 2);
                let outputs: BTreeMap<String, PathBuf> = jobs.iter().map(|j| (j.id.clone(), j.output.clone())).collect();
                crate::sfm::run_jobs(sfm, &sfm_camera, &image_dir, &work, derive_seed(plan.world_seed, 2), &jobs, &mut |ev| {
                    match ev {
                        SfmEvent::Extracted { .. } | SfmEvent::Matched { .. } => progress.advance(1),
                        SfmEvent::Job { id, .. } => {
                            let k = ids.iter().position(|x| *x == id).ok_or_else(|| SynthError::bad_parameter("sfm job id", &id, "unknown frame"))?;
                            let mut out = SfmOutput::read(&outputs[&id])?;
                            out.scale_image_positions(1.0 / k_img as f64);
                            writer.write_sfm_frame(k, &out, sfm, progress)?;
                            let _ = std::fs::remove_file(&outputs[&id]);
                            timing.sparse_written += 1;
                            progress.advance(1);
                        }
                    }
                    Ok(())
                })?;
                progress.finish();
                // Jobs the script never reported (it died between two jobs) stay pending for a re-run.
                let _ = std::fs::remove_dir_all(&work);
            }
            None => {
                progress.begin(&plan.name, Stage::Sparse, pending.len() as u64);
                for &k in &pending {
                    writer.write_gt_frame(k)?;
                    timing.sparse_written += 1;
                    progress.advance(1);
                }
                progress.finish();
            }
        }
    }
    timing.sparse_s = t.elapsed().as_secs_f64();

    // Ground-truth DSM over everything the keyframes see.
    let t = Instant::now();
    let dsm_fp = fingerprint(&serde_json::json!({"base": base, "dsm_resolution_m": config.dsm_resolution_m}));
    let mut area = Rect::EMPTY;
    for key in &trajectory.keyframes {
        area = area.union(view_rect(&world, &camera, &key.world_from_camera)?);
    }
    let res = config.dsm_resolution_m;
    let area = Rect::new((area.min / res).floor() * res, (area.max / res).ceil() * res);
    let dsm_meta_path = seq.dir().join("dsm.json");
    let dsm_meta: Option<DsmMeta> = read_json(&dsm_meta_path);
    let dsm_meta = match dsm_meta {
        Some(m) if state.dsm_fingerprint.as_deref() == Some(dsm_fp.as_str()) && seq.dir().join(&m.png).is_file() => m,
        _ => {
            progress.begin(&plan.name, Stage::Dsm, 1);
            let dsm = Dsm::from_mesh(&world.mesh().mesh, area, res)?;
            let meta = dsm.write(seq.dir(), "dsm", scale)?;
            state.dsm_fingerprint = Some(dsm_fp);
            write_json(&state_path, &state)?;
            progress.advance(1);
            progress.finish();
            meta
        }
    };
    timing.dsm_s = t.elapsed().as_secs_f64();

    // Summaries from the files as written (frames skipped by a resume count too).
    let mut sparse = BTreeMap::new();
    let mut pairs_by_n = BTreeMap::new();
    let mut empty_px = 0usize;
    for id in &ids {
        let d = seq.read_depth(id)?;
        empty_px += d.depth_m.len() - d.valid_count();
    }
    let hole_fraction = empty_px as f64 / (ids.len() * (camera.width * camera.height) as usize).max(1) as f64;
    let realism = realism_of(config, &seq, &ids, &trajectory, &camera)?;
    for &n in &config.sparse_counts {
        let mut s = SparseSummary { min_points: usize::MAX, ..Default::default() };
        let mut pairs = Vec::new();
        for id in &ids {
            let gt = seq.read_sparse(id, n, false)?;
            if config.sfm.is_some() {
                let noisy = seq.read_sparse(id, n, true)?;
                pairs.extend(pair_up(&noisy, &gt)?);
            }
            match gt.len() {
                0 => s.frames_empty += 1,
                c if c < n => s.frames_short += 1,
                _ => s.frames_full += 1,
            }
            s.min_points = s.min_points.min(gt.len());
            s.mean_points += gt.len() as f64 / ids.len() as f64;
        }
        if config.sfm.is_some() {
            s.noise = Some(NoiseStats::from_pairs(pairs.iter().copied()));
        }
        sparse.insert(n, s);
        pairs_by_n.insert(n, pairs);
    }
    let mut sfm_failed = BTreeMap::new();
    let mut sfm_succeeded = 0;
    for (id, r) in &state.frames {
        match &r.sfm {
            Some(s) if s.ok => sfm_succeeded += 1,
            Some(s) => {
                sfm_failed.insert(id.clone(), s.reason.clone().unwrap_or_default());
            }
            None => {}
        }
    }
    let mut frame_medians: Vec<f64> = state
        .frames
        .values()
        .filter_map(|r| r.sfm.as_ref()?.centres_only_noise.map(|n| n.median_abs_error_m))
        .collect();
    frame_medians.sort_by(f64::total_cmp);
    let centres_only_median_abs_error_m = (!frame_medians.is_empty()).then(|| frame_medians[frame_medians.len() / 2]);
    let pipeline: Vec<NoiseStats> = state.frames.values().filter_map(|r| r.sfm.as_ref()?.pipeline_noise).filter(|n| n.points > 0).collect();
    let pipeline_noise = (!pipeline.is_empty()).then(|| {
        let mut med: Vec<f64> = pipeline.iter().map(|n| n.median_rel_error).collect();
        med.sort_by(f64::total_cmp);
        let points: usize = pipeline.iter().map(|n| n.points).sum();
        let weighted = |f: &dyn Fn(&NoiseStats) -> f64| pipeline.iter().map(|n| f(n) * n.points as f64).sum::<f64>() / points as f64;
        PipelineNoise {
            median_rel_error: med[med.len() / 2],
            outlier_fraction: weighted(&|n| n.outlier_fraction),
            mean_over_median: weighted(&|n| n.mean_abs_error_m / n.median_abs_error_m.max(1e-9)),
        }
    });
    let to_sun = world.light.to_sun;
    let entry = SequenceManifest {
        plan: plan.clone(),
        frames: ids.len(),
        grid: [config.trajectory.rows, config.trajectory.per_row],
        world: WorldSummary {
            buildings: world.buildings.len(),
            trees: world.trees.len(),
            roads: world.roads.roads.len(),
            z_range_m: world.z_range().into(),
            sun_elevation_deg: to_sun.z.asin().to_degrees(),
            sun_azimuth_deg: to_sun.y.atan2(to_sun.x).to_degrees(),
            elements: world.stats(),
        },
        dsm: dsm_meta,
        sfm_succeeded,
        sfm_failed,
        sparse,
        centres_only_median_abs_error_m,
        hole_fraction,
        pipeline_noise,
        realism: realism.finish(),
    };
    Ok((entry, timing, pairs_by_n, realism))
}

/// The real-data tables of a sequence's files as written: its images, and, with SfM, where its
/// `Pcds_N` points are and how their errors are shaped (N = 1000 where generated, else the largest).
fn realism_of(config: &GenConfig, seq: &Sequence, ids: &[String], trajectory: &Trajectory, camera: &Camera) -> Result<RealismAccumulator> {
    let n = if config.sparse_counts.contains(&1000) { 1000 } else { config.sparse_counts.iter().copied().max().unwrap_or(0) };
    let mut acc = RealismAccumulator { points_n: n, profile: config.sfm.as_ref().map(|_| ProfileAccumulator::default()), ..Default::default() };
    for (k, id) in ids.iter().enumerate() {
        let depth = seq.read_depth(id)?;
        let image = seq.read_image(id)?;
        let valid: Vec<bool> = depth.depth_m.iter().map(|&d| d > 0.0).collect();
        acc.images.add(&image, Some(&valid));
        if let Some(profile) = &mut acc.profile {
            let noisy = seq.read_sparse(id, n, true)?;
            let gt = seq.read_sparse(id, n, false)?;
            let points: Vec<ProfiledPoint> = noisy
                .points
                .iter()
                .zip(&gt.points)
                .map(|(a, b)| ProfiledPoint { row: a.row, col: a.col, measured_m: a.depth_m, truth_m: b.depth_m })
                .collect();
            let structure = crate::realism::structure_mask(&depth, camera, &trajectory.keyframes[k].world_from_camera);
            profile.add(&points, &depth, &structure)?;
        }
    }
    Ok(acc)
}

/// Writes the sparse depth of one frame and records it.
struct SparseWriter<'a> {
    config: &'a GenConfig,
    seq: &'a Sequence,
    plan: &'a SequencePlan,
    ids: &'a [String],
    poses: &'a BTreeMap<String, Pose>,
    world: &'a World,
    state: &'a mut SequenceState,
    state_path: &'a Path,
    sparse_fp: &'a [String],
}

impl SparseWriter<'_> {
    fn frame_seed(&self, k: usize) -> u64 {
        derive_seed(self.plan.world_seed, 10_000 + k as u64)
    }

    fn gt_depth(&self, k: usize) -> Result<terramesh_data::image_io::DepthImage> {
        // As stored: exactly what a reader of Depths/ gets.
        Ok(self.seq.read_depth(&self.ids[k])?)
    }

    fn write_pairs(&mut self, k: usize, measurements: &[Measurement], noisy: bool, sfm: Option<SfmRecord>) -> Result<()> {
        let id = self.ids[k].clone();
        let gt = self.gt_depth(k)?;
        let scale = self.config.camera.depth_scale;
        let (pairs, dropped) = select(measurements, &gt, scale, &self.config.sparse_counts, self.frame_seed(k))?;
        let mut counts = BTreeMap::new();
        for p in &pairs {
            if noisy {
                self.seq.write_sparse(&id, p.n, true, &p.noisy)?;
            }
            self.seq.write_sparse(&id, p.n, false, &p.gt)?;
            counts.insert(p.n, p.gt.len());
        }
        let record = self.state.frames.get_mut(&id).ok_or_else(|| SynthError::bad_parameter("frame", &id, "rendered before its sparse depth"))?;
        record.sparse_fingerprint = Some(self.sparse_fp[k].clone());
        record.sfm = sfm;
        record.counts = counts;
        record.dropped = Some(dropped);
        write_json(self.state_path, &*self.state)
    }

    fn write_gt_frame(&mut self, k: usize) -> Result<()> {
        let gt = self.gt_depth(k)?;
        let max_n = self.config.sparse_counts.iter().copied().max().unwrap_or(0);
        let ms = random_pixels(&gt, max_n, self.frame_seed(k) ^ 0x5A);
        self.write_pairs(k, &ms, false, None)
    }

    fn write_sfm_frame(&mut self, k: usize, out: &SfmOutput, sfm: &SfmConfig, progress: &dyn Progress) -> Result<()> {
        let gt = self.gt_depth(k)?;
        let camera = self.plan.camera.camera()?;
        let aligned = crate::sfm::align(out, self.poses, sfm, &camera, &gt);
        let against_gt = |ms: &[crate::sparse::Measurement]| {
            NoiseStats::from_pairs(ms.iter().filter_map(|m| {
                let (col, row) = (m.uv.x.floor(), m.uv.y.floor());
                let inside = col >= 0.0 && row >= 0.0 && col < gt.width as f64 && row < gt.height as f64;
                let g = if inside { gt.get(row as u32, col as u32) } else { 0.0 };
                (g > 0.0).then_some((m.depth_m, g))
            }))
        };
        let centres_only_noise = aligned.as_ref().ok().map(|a| against_gt(&a.centres_only));
        let pipeline_noise = aligned.as_ref().ok().map(|a| against_gt(&a.measurements));
        let refinement = aligned.as_ref().ok().and_then(|a| a.refinement).map(|r| {
            let angle = ((r.rotation.x_axis.x + r.rotation.y_axis.y + r.rotation.z_axis.z - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
            [r.translation.length(), angle.to_degrees()]
        });
        let record = SfmRecord {
            ok: aligned.is_ok(),
            reason: aligned.as_ref().err().cloned(),
            attempts: out.attempts,
            registered: out.registered.len(),
            triangulated: out.points.len(),
            centre_rms_m: aligned.as_ref().ok().map(|a| a.centre_rms_m),
            centres_only_noise,
            pipeline_noise,
            refinement,
            densified: 0,
        };
        match aligned {
            Ok(mut a) => {
                let mut record = record;
                if let Some(extra) = &sfm.extra_noise {
                    extra.apply(&mut a.measurements, derive_seed(self.frame_seed(k), 7));
                }
                if sfm.densify.is_some() || sfm.structured_noise.is_some() {
                    let pose = self.poses[&format!("{}.png", self.ids[k])];
                    let image = self.seq.read_image(&self.ids[k])?;
                    let structure = crate::realism::structure_mask(&gt, &camera, &pose);
                    let surfaces = crate::render::surface_map(self.world, &camera, &pose)?;
                    let glass: Vec<bool> = surfaces.iter().map(|s| s.is_some_and(|s| self.world.is_glass(s))).collect();
                    let edges = crate::realism::edge_distance(&gt)?;
                    let scene = crate::realism::KeyframeScene {
                        depth: &gt,
                        image: &image,
                        structure: &structure,
                        edge_distance_px: &edges,
                        glass: &glass,
                    };
                    if let Some(d) = &sfm.densify {
                        record.densified = d.apply(&mut a.measurements, &scene, derive_seed(self.frame_seed(k), 8))?;
                    }
                    if let Some(noise) = &sfm.structured_noise {
                        noise.apply(&mut a.measurements, &scene, derive_seed(self.frame_seed(k), 9))?;
                    }
                }
                self.write_pairs(k, &a.measurements, true, Some(record))
            }
            Err(reason) => {
                // Reported, not faked: the frame gets empty sparse depth files.
                progress.note(&format!("{} frame {}: structure from motion failed: {reason}", self.plan.name, self.ids[k]));
                self.write_pairs(k, &[], true, Some(record))
            }
        }
    }
}

/// Reads `manifest.json` of a generated dataset.
pub fn read_manifest(dataset_dir: &Path) -> Result<Manifest> {
    let path = dataset_dir.join("manifest.json");
    let text = std::fs::read_to_string(&path).map_err(|e| SynthError::io(&path, e))?;
    parse_manifest(&text, &path)
}

/// Parses the text of a `manifest.json`; `path` only names it in errors.
pub fn parse_manifest(text: &str, path: &Path) -> Result<Manifest> {
    serde_json::from_str(text).map_err(|e| SynthError::json(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    #[test]
    fn cross_domain_splits_share_no_family_or_kind_with_training() {
        for preset in [Preset::Sensat, Preset::TrainCpu] {
            let c = GenConfig::preset(preset);
            c.validate().unwrap();
            let plans = c.sequences();
            let of = |split: &str| -> (BTreeSet<AppearanceFamily>, BTreeSet<SceneKind>) {
                let p: Vec<&SequencePlan> = plans.iter().filter(|p| p.split == split).collect();
                assert!(!p.is_empty(), "{preset:?} has no {split} sequences");
                (p.iter().map(|p| p.family).collect(), p.iter().map(|p| p.kind).collect())
            };
            let (train_f, train_k) = of("train");
            for split in ["val-xd", "test-xd"] {
                let (f, k) = of(split);
                assert!(f.is_disjoint(&train_f), "{preset:?} {split} families {f:?} meet training's {train_f:?}");
                assert!(k.is_disjoint(&train_k), "{preset:?} {split} kinds {k:?} meet training's {train_k:?}");
            }
            // The in-domain splits stay in the training domain, and training sees several families.
            for split in ["val", "test"] {
                let (f, k) = of(split);
                assert!(f.is_subset(&train_f) && k.is_subset(&train_k), "{preset:?} {split}");
            }
            assert!(train_f.len() >= 3, "{train_f:?}");
        }
        // A split may name its own kinds and families; the dataset's apply otherwise.
        let mut c = GenConfig::preset(Preset::Tiny);
        c.splits = vec![SplitSpec::new("train", 2), SplitSpec::held_out("val-xd", 1, &[SceneKind::Rural], &[AppearanceFamily::Winter])];
        let plans = c.sequences();
        assert_eq!(plans[2].kind, SceneKind::Rural);
        assert_eq!(plans[2].family, AppearanceFamily::Winter);
        assert_eq!(plans[0].family, AppearanceFamily::Summer);
        let mut bad = c.clone();
        bad.families.clear();
        assert!(bad.validate().is_err());
    }
}
