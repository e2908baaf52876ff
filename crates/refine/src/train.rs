//! Training (paper Sec. V-B, VI-B): every stage's mesh is scored with eq. (7) at the refine weights
//! against the ground-truth depth by `terramesh-loss`, whose vertex gradients enter autograd as
//! `sum(v * dL/dv)`; AMSGrad Adam with reduce-on-plateau on the validation l2; the best checkpoint by
//! validation l2; state saved every few steps so that a killed run resumes where it stopped.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};
use terramesh_data::{Dataset, Sample};
use terramesh_init::{DepthMeasurement as Measurement, Initializer};
use terramesh_loss::{L3Options, LossWeights, Objective, PointCloud, PseudoGtOptions};
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{Camera, CsrMatrix, GridMesh, TriMesh};

use crate::augment::AugmentConfig;
use crate::checkpoint::{self, CheckpointMeta, Precision, TrainingInfo};
use crate::config::ModelConfig;
use crate::tensors::{self, Batch, PreparedInput, RefineInput};
use crate::{Adam, RefineError, Refiner, Result};

/// Everything that determines a training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Preset name (recorded in checkpoints).
    pub preset: String,
    /// The model.
    pub model: ModelConfig,
    /// Epochs.
    pub epochs: usize,
    /// Keyframes per step.
    pub batch_size: usize,
    /// Initial learning rate (paper: 5e-4).
    pub lr: f64,
    /// Loss weights [w2, w3, wV, wE] on every stage (paper: [3, 1, 0.5, 0.01]; 3D-only: [0, 1, 0.5, 0.01]).
    pub weights: [f64; 4],
    /// Sparse points per keyframe (paper: 1000).
    pub sparse_points: usize,
    /// Train on the noisy (SfM) sparse depth.
    pub noisy: bool,
    /// Seed of the weights, the shuffles and the l3 samples.
    pub seed: u64,
    /// Chamfer samples per side of l3 (paper: 10 000).
    pub l3_samples: usize,
    /// Halve the learning rate after this many epochs without a better validation l2.
    pub plateau_patience: usize,
    /// Factor of each learning-rate reduction.
    pub plateau_factor: f64,
    /// Save the resumable state every this many steps (and at every epoch's end).
    pub state_every_steps: usize,
    /// Use at most this many training keyframes (spread over the split); `None`: all.
    pub max_train_frames: Option<usize>,
    /// Use at most this many validation keyframes.
    pub max_val_frames: Option<usize>,
    /// Score each keyframe's loss relative to its scale d (its mean initial depth) and pick the best
    /// checkpoint by the mean relative validation l2: without it, keyframes flown at 500 m outweigh
    /// those at 65 m about sevenfold and the model learns the high altitude at the low one's expense.
    pub relative_loss: bool,
    /// Augmentation of the training keyframes (absent in older training states: none).
    #[serde(default)]
    pub augment: AugmentConfig,
    /// Start from this checkpoint's weights (fine-tuning; the optimiser starts afresh) instead of weights
    /// drawn from `seed`. Its model config must equal `model`. A resumed run continues from its own state.
    #[serde(default)]
    pub init_from: Option<PathBuf>,
    /// Unrolled refinement passes: the share (0-1) of each step's training keyframes that start from the
    /// model's own refinement of their initial mesh (its current weights, no gradient), moved a random
    /// part of the way ([`UNROLL_BLEND_MIN`] to all of it, as the gate keeps part of each pass), instead of
    /// from the initial mesh: what a later inference pass ([`Refiner::with_passes`]) feeds it. 0 (absent in
    /// older training states): every keyframe from its initial mesh, the paper's training.
    #[serde(default)]
    pub unroll: f64,
    /// Train with the backbone's batch norms frozen: their running statistics normalise every training
    /// batch (as at inference) and are not updated; their scales and shifts still learn. Fine-tuning
    /// batches of 8 keyframes otherwise normalise by their own noisy statistics, which inference never
    /// sees, and move the running ones towards the fine-tuning data. False (absent in older training
    /// states): batch statistics, the paper's training.
    #[serde(default)]
    pub freeze_batch_norm: bool,
}

/// The least share of its own first-pass offsets an unrolled training keyframe ([`TrainConfig::unroll`])
/// starts from; each keyframe draws its share uniformly from this to 1.
pub const UNROLL_BLEND_MIN: f64 = 0.5;

impl TrainConfig {
    /// The paper's schedule: 512 px, 200 epochs, batch 8 (for a GPU).
    pub fn paper() -> Self {
        Self {
            preset: "paper".into(),
            model: ModelConfig::paper(),
            epochs: 200,
            batch_size: 8,
            lr: 5e-4,
            weights: [3.0, 1.0, 0.5, 0.01],
            sparse_points: 1000,
            noisy: true,
            seed: 0,
            l3_samples: terramesh_loss::DEFAULT_SAMPLES,
            plateau_patience: 10,
            plateau_factor: 0.5,
            state_every_steps: 20,
            max_train_frames: None,
            max_val_frames: None,
            relative_loss: true,
            augment: AugmentConfig::default(),
            init_from: None,
            unroll: 0.0,
            freeze_batch_norm: false,
        }
    }

    /// Two CPU cores in well under an hour: the 128 px backbone input of [`ModelConfig::cpu`], fewer
    /// epochs with a shorter plateau patience.
    pub fn cpu() -> Self {
        Self {
            preset: "cpu".into(),
            model: ModelConfig::cpu(),
            epochs: 20,
            plateau_patience: 2,
            state_every_steps: 25,
            ..Self::paper()
        }
    }

    /// Training for transfer to real images ([`ModelConfig::transfer`]: 256 px backbone input): every
    /// training keyframe augmented per step ([`AugmentConfig::transfer`]: the eight pixel-grid
    /// symmetries, photometric changes, 300-2000 sparse depths with region dropout and a randomised error
    /// level), 30 epochs with a patience of 3 (augmented epochs are noisier).
    pub fn transfer() -> Self {
        Self {
            preset: "transfer".into(),
            model: ModelConfig::transfer(),
            epochs: 30,
            plateau_patience: 3,
            augment: AugmentConfig::transfer(),
            ..Self::cpu()
        }
    }

    /// A preset by name (`paper`, `cpu`, `transfer`).
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "paper" => Ok(Self::paper()),
            "cpu" => Ok(Self::cpu()),
            "transfer" => Ok(Self::transfer()),
            _ => Err(RefineError::bad("preset", name, "one of paper, cpu, transfer")),
        }
    }

    /// The loss weights.
    pub fn loss_weights(&self) -> LossWeights {
        let [w2, w3, w_v, w_e] = self.weights;
        LossWeights { w2, w3, w_v, w_e }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        self.model.validate()?;
        self.loss_weights().validate()?;
        self.augment.validate()?;
        if self.batch_size == 0 || self.epochs == 0 || self.l3_samples == 0 || self.state_every_steps == 0 {
            return Err(RefineError::bad("batch_size / epochs / l3_samples / state_every_steps", 0, "must be > 0"));
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.plateau_factor > 0.0 && self.plateau_factor < 1.0) {
            return Err(RefineError::bad("lr / plateau_factor", self.lr, "lr > 0 and 0 < plateau_factor < 1"));
        }
        if !(0.0..=1.0).contains(&self.unroll) {
            return Err(RefineError::bad("unroll", self.unroll, "a share from 0 to 1"));
        }
        Ok(())
    }
}

/// One prepared keyframe: the model's input and what its meshes are scored against.
#[derive(Debug)]
pub struct TrainSample {
    /// `split/sequence/frame`.
    pub name: String,
    /// The model's input (CPU).
    pub prepared: PreparedInput,
    /// What its meshes are scored against (plain data, shared across threads).
    pub truth: Truth,
    /// The dataset keyframe it was prepared from, kept when training augments it (each step prepares a
    /// new augmented copy; see [`TrainSample::with_source`]).
    pub source: Option<Arc<Sample>>,
}

impl TrainSample {
    /// The same sample, keeping `source` for augmentation.
    pub fn with_source(self, source: Sample) -> Self {
        Self { source: Some(Arc::new(source)), ..self }
    }

    /// The dataset keyframe it was prepared from, which `training` (augmented, unrolled) prepares again;
    /// an error naming keep_source when it was not kept.
    fn dataset_source(&self, training: &str) -> Result<Arc<Sample>> {
        self.source.clone().ok_or_else(|| {
            RefineError::BadInput(format!(
                "{}: {training} training needs each keyframe's dataset sample (load the split with keep_source)",
                self.name
            ))
        })
    }
}

/// The ground truth of one keyframe and its initial mesh.
#[derive(Debug)]
pub struct Truth {
    /// Intrinsics.
    pub camera: Camera,
    /// Ground-truth depth per pixel (0 = none).
    pub gt_depth_m: Vec<f64>,
    /// Q_D of l3: samples of the ground-truth pseudo mesh.
    pub target: Arc<PointCloud>,
    /// The initial mesh (camera frame).
    pub initial: TriMesh,
}

/// Reports what a long library call is doing; binaries draw it.
pub trait TrainProgress: Sync {
    /// Keyframes of a split are being prepared.
    fn preparing(&self, _split: &str, _total: usize) {}
    /// One keyframe prepared.
    fn prepared_one(&self) {}
    /// An epoch starts with this many steps.
    fn epoch_start(&self, _epoch: usize, _steps: usize) {}
    /// A step finished with this batch loss.
    fn step(&self, _epoch: usize, _step: usize, _loss: f64) {}
    /// An epoch finished.
    fn epoch_end(&self, _record: &EpochRecord) {}
    /// Something worth a line.
    fn note(&self, _message: &str) {}
}

/// Reports nothing.
pub struct Silent;
impl TrainProgress for Silent {}

/// Mean loss terms over an epoch's training keyframes and stages.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TermMeans {
    /// Weighted total, summed over stages.
    pub total: f64,
    /// l2 of the last stage.
    pub l2: f64,
    /// l3 of the last stage.
    pub l3: f64,
    /// l_V of the last stage.
    pub l_v: f64,
    /// l_E of the last stage.
    pub l_e: f64,
}

/// One line of `train.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// Epoch (1-based).
    pub epoch: usize,
    /// Learning rate during the epoch.
    pub lr: f64,
    /// Training loss terms.
    pub train: TermMeans,
    /// Validation l2 / l3 / coverage of the last stage.
    pub val: EvalScores,
    /// Validation scores of the initial meshes (the baseline the refiner must beat).
    pub val_initial: EvalScores,
    /// Whether this epoch's model became `best`.
    pub best: bool,
    /// Wall time of the epoch, seconds.
    pub duration_secs: f64,
}

/// Mean l2 / l3 / coverage over keyframes (evaluation sampling, fixed seed).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalScores {
    /// l2 over the meshes that cover some valid pixel, metres.
    pub l2: f64,
    /// Mean of l2 / d over the same meshes (d = the keyframe's mean initial depth): comparable across altitudes.
    pub l2_rel: f64,
    /// Meshes that cover no valid pixel (no l2; coverage 0).
    pub lost: usize,
    /// l3, metres.
    pub l3: f64,
    /// l2's coverage.
    pub coverage: f64,
}

/// What the loop keeps across a kill (`state.json`; the tensors live in `state.safetensors`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct TrainState {
    config: TrainConfig,
    /// Epochs finished.
    epoch: usize,
    /// Steps finished within the current epoch.
    step_in_epoch: usize,
    lr: f64,
    /// Best validation l2 so far (relative when `relative_loss`).
    best_val_l2: Option<f64>,
    bad_epochs: usize,
    /// Lines of train.jsonl written by finished epochs.
    log_lines: usize,
    /// Running sums of the current epoch: [total, l2, l3, l_v, l_e] and the count.
    sums: [f64; 5],
    count: usize,
    /// Wall time already spent in the current epoch.
    epoch_secs: f64,
    /// The file in the run folder that holds this state's tensors. Every save writes a new file and only
    /// then replaces state.json, so a kill between the two leaves the old pair intact.
    #[serde(default = "first_state_weights")]
    weights: String,
    /// How the checkpoint a fine-tuning run started from was trained, read when the run began: a resumed
    /// run records this lineage even if the file at `init_from` has changed since (a new bundled model).
    #[serde(default)]
    parent: Option<TrainingInfo>,
}

/// The tensor file of states saved before `TrainState::weights` existed.
fn first_state_weights() -> String {
    "state.safetensors".to_string()
}

/// Where a training run writes: `best.*` and `last.*` checkpoints, `state.*`, `train.jsonl`.
#[derive(Clone, Debug)]
pub struct RunDir(pub PathBuf);

impl RunDir {
    /// The best checkpoint by validation l2.
    pub fn best(&self) -> PathBuf {
        self.0.join("best")
    }
    /// The latest epoch's checkpoint.
    pub fn last(&self) -> PathBuf {
        self.0.join("last")
    }
    fn state_json(&self) -> PathBuf {
        self.0.join("state.json")
    }
    /// The JSON-lines log.
    pub fn log(&self) -> PathBuf {
        self.0.join("train.jsonl")
    }
}

/// Keyframes with fewer sparse depths are left out of training and validation.
pub const MIN_SPARSE: usize = 10;

/// Builds the initial mesh of every keyframe of `split` in each of `roots` (a dataset root and its depth
/// scale; several are read as one split) with the model's initialiser on its `n`-point sparse depth, and
/// the model's inputs, in parallel. Keyframes without the sparse file or with fewer than [`MIN_SPARSE`]
/// depths are skipped; `max` keeps an evenly spread subset of all the roots' keyframes, chosen before any
/// is prepared.
pub fn load_split(
    roots: &[(&Path, f64)],
    split: &str,
    config: &TrainConfig,
    max: Option<usize>,
    progress: &dyn TrainProgress,
) -> Result<Vec<TrainSample>> {
    load_split_with(roots, split, config, max, false, progress)
}

/// [`load_split`], keeping each keyframe's dataset sample when `keep_source` (the training split of an
/// augmented run). Its sparse depths then come from the `Pcds_N` folder that can serve the augmentation's
/// largest draw (the smallest N >= `points_max`, else the largest N there is), so that density
/// randomisation can also add points; the prepared (unaugmented) input keeps `config.sparse_points`.
pub fn load_split_with(
    roots: &[(&Path, f64)],
    split: &str,
    config: &TrainConfig,
    max: Option<usize>,
    keep_source: bool,
    progress: &dyn TrainProgress,
) -> Result<Vec<TrainSample>> {
    let empty = |root: &Path| RefineError::EmptySplit(root.join(split), config.sparse_points);
    let &(first, _) = roots.first().ok_or_else(|| RefineError::BadInput(format!("no dataset root to read `{split}` from")))?;
    let mut frames = Vec::new();
    for &(data, depth_scale) in roots {
        let dataset = Dataset::open(data, depth_scale)?;
        let before = frames.len();
        for seq in dataset.sequences(split)? {
            for id in seq.frame_ids()? {
                if seq.sparse_path(&id, config.sparse_points, config.noisy).exists() {
                    frames.push((seq.clone(), id));
                }
            }
        }
        if frames.len() == before {
            return Err(empty(data));
        }
    }
    let frames = evenly_spread(frames, max);
    progress.preparing(split, frames.len());
    let model = config.model;
    let prepared: Vec<Option<TrainSample>> = frames
        .par_iter()
        .map_init(HashMap::new, |initialisers, (seq, id)| {
            let sample = seq.sample(id, config.sparse_points, config.noisy)?;
            progress.prepared_one();
            // A keyframe where structure from motion failed has (almost) no sparse depth: no input.
            if sample.sparse.len() < MIN_SPARSE {
                return Ok(None);
            }
            let prepared = prepare_sample(&model, &sample, initialisers)?;
            if !keep_source {
                return Ok(Some(prepared));
            }
            let want = config.augment.sparse.points_max;
            let counts = seq.sparse_counts(config.noisy)?;
            let source_n = counts.iter().copied().find(|&n| n >= want).or(counts.last().copied()).unwrap_or(config.sparse_points);
            let source = if source_n > config.sparse_points && seq.sparse_path(id, source_n, config.noisy).exists() {
                seq.sample(id, source_n, config.noisy)?
            } else {
                sample
            };
            Ok(Some(prepared.with_source(source)))
        })
        .collect::<Result<_>>()?;
    let prepared: Vec<TrainSample> = prepared.into_iter().flatten().collect();
    if prepared.is_empty() {
        return Err(empty(first));
    }
    Ok(prepared)
}

/// At most `max` of `items`, evenly spread over them (item `floor(i n / max)` for i < max), in order: how a
/// split is thinned to `--max-train-frames` / `--max-val-frames`.
fn evenly_spread<T>(items: Vec<T>, max: Option<usize>) -> Vec<T> {
    match max.filter(|&m| m < items.len()) {
        None => items,
        Some(m) => {
            let step = items.len() as f64 / m as f64;
            let mut next = 0;
            let mut kept = Vec::with_capacity(m);
            for (i, item) in items.into_iter().enumerate() {
                if next < m && i == (next as f64 * step) as usize {
                    kept.push(item);
                    next += 1;
                }
            }
            kept
        }
    }
}

/// Identifies a camera's intrinsics bit for bit (initialisers are cached per camera).
pub type CameraKey = [u64; 6];

pub(crate) fn camera_key(c: &Camera) -> CameraKey {
    [c.fx.to_bits(), c.fy.to_bits(), c.cx.to_bits(), c.cy.to_bits(), c.width as u64, c.height as u64]
}

/// The initialiser of `camera`'s `grid x grid` mesh from `initialisers`, built and kept there the first time.
pub(crate) fn cached_initialiser<'a>(
    initialisers: &'a mut HashMap<CameraKey, Initializer>,
    grid: usize,
    camera: &Camera,
) -> Result<&'a mut Initializer> {
    Ok(match initialisers.entry(camera_key(camera)) {
        std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
        std::collections::hash_map::Entry::Vacant(e) => e.insert(Initializer::new(GridMesh::new(grid, camera.width, camera.height)?, *camera)?),
    })
}

/// The initial mesh of a dataset keyframe (the model's initialiser), with an initialiser cached per camera.
pub fn initial_mesh(
    model: &ModelConfig,
    sample: &Sample,
    initialisers: &mut HashMap<CameraKey, Initializer>,
) -> Result<TriMesh> {
    let init = cached_initialiser(initialisers, model.grid, &sample.camera)?;
    let measurements: Vec<Measurement> =
        sample.sparse.points.iter().map(|p| Measurement::new(p.uv().x, p.uv().y, p.depth_m)).collect();
    Ok(init.initialize(&measurements, &model.initialiser.config())?.mesh)
}

/// Prepares one dataset keyframe: its default initial mesh, the model's inputs and the l3 target.
pub fn prepare_sample(
    model: &ModelConfig,
    sample: &Sample,
    initialisers: &mut HashMap<CameraKey, Initializer>,
) -> Result<TrainSample> {
    let initial = initial_mesh(model, sample, initialisers)?;
    let target = PointCloud::from_depth(&sample.depth.depth_m, &sample.camera, &PseudoGtOptions::default())?;
    prepare_from_mesh(model, sample, initial, Arc::new(target))
}

/// Prepares one dataset keyframe to be refined from `mesh` (its initial mesh, or a refinement of it)
/// and scored against `target`.
fn prepare_from_mesh(model: &ModelConfig, sample: &Sample, mesh: TriMesh, target: Arc<PointCloud>) -> Result<TrainSample> {
    let mask = sample.sparse.mask();
    let sparse: Vec<Measurement> = sample.sparse.points.iter().map(|p| Measurement::new(p.uv().x, p.uv().y, p.depth_m)).collect();
    let input = RefineInput { camera: &sample.camera, rgb: &sample.rgb.pixels, initial: &mesh, sparse_mask: &mask, sparse: &sparse };
    let prepared = tensors::prepare(model, &input)?;
    Ok(TrainSample {
        name: format!("{}/{}/{}", sample.split, sample.sequence, sample.frame_id),
        prepared,
        truth: Truth { camera: sample.camera, gt_depth_m: sample.depth.depth_m.clone(), target, initial: mesh },
        source: None,
    })
}

/// A number in [0, 1) from a seed (the top 53 bits of one more mixing round).
fn unit(seed: u64) -> f64 {
    let x = (seed ^ (seed >> 31)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((x ^ (x >> 32)) >> 11) as f64 / (1u64 << 53) as f64
}

/// Unrolled passes ([`TrainConfig::unroll`]): the keyframes of a step drawn to start from the model's
/// own refinement, refined by it (inference mode, current weights) and prepared again from a share of
/// that refinement; the others `None`. A draw of the run's seed and the position only, so that a resumed
/// run unrolls what the uninterrupted one did (from the same weights).
fn unrolled_batch(
    config: &TrainConfig,
    refiner: &Refiner,
    samples: &[&TrainSample],
    epoch: usize,
    step: usize,
) -> Result<Vec<Option<TrainSample>>> {
    let sources = samples.iter().map(|s| s.dataset_source("unrolled")).collect::<Result<Vec<_>>>()?;
    let drawn: Vec<Option<f64>> = (0..samples.len())
        .map(|k| {
            let seed = augment_seed(config.seed ^ 0x5EC0_4D9A_55E5_0001, epoch, step, k);
            (unit(seed) < config.unroll).then(|| UNROLL_BLEND_MIN + (1.0 - UNROLL_BLEND_MIN) * unit(seed ^ 0x00FF_A5A5_1234_5678))
        })
        .collect();
    let chosen: Vec<usize> = (0..samples.len()).filter(|&k| drawn[k].is_some()).collect();
    let mut out: Vec<Option<TrainSample>> = (0..samples.len()).map(|_| None).collect();
    if chosen.is_empty() {
        return Ok(out);
    }
    let prepared: Vec<&PreparedInput> = chosen.iter().map(|&k| &samples[k].prepared).collect();
    let refined = refiner.forward_prepared(&prepared)?;
    let meshes: Vec<(usize, TriMesh)> = chosen
        .iter()
        .zip(refined)
        .map(|(&k, stages)| {
            let share = drawn[k].expect("chosen keyframes drew a share");
            let start = &samples[k].truth.initial;
            let last = stages.last().expect("at least one stage");
            let moved = start.vertices.iter().zip(last).map(|(a, b)| *a + share * (*b - *a)).collect();
            Ok((k, TriMesh::new(moved, start.faces.clone())?))
        })
        .collect::<Result<_>>()?;
    // The samples hold tensors, which may not be shared across threads: hand the workers plain data.
    let jobs: Vec<(usize, TriMesh, Arc<PointCloud>)> =
        meshes.into_iter().map(|(k, mesh)| (k, mesh, samples[k].truth.target.clone())).collect();
    let again: Vec<(usize, TrainSample)> = jobs
        .into_par_iter()
        .map(|(k, mesh, target)| Ok((k, prepare_from_mesh(&config.model, &sources[k], mesh, target)?)))
        .collect::<Result<_>>()?;
    for (k, sample) in again {
        out[k] = Some(sample);
    }
    Ok(out)
}

/// The seed of the augmentation of the `k`-th keyframe of step `step` of epoch `epoch`: a function of the
/// run's seed and the position alone, so that a resumed run draws what the uninterrupted one drew.
pub fn augment_seed(seed: u64, epoch: usize, step: usize, k: usize) -> u64 {
    let mut x = seed ^ 0xA076_1D64_78BD_642F;
    for v in [epoch as u64, step as u64, k as u64] {
        x = (x ^ v).wrapping_mul(0xE703_7ED1_A0B4_28DB);
        x ^= x >> 29;
    }
    x
}

thread_local! {
    /// Initialisers per (grid, camera) of the augmented keyframes this worker thread has prepared
    /// (the symbolic factorisation is reused across steps; a quarter turn or mirror is a new camera).
    static AUGMENT_INITIALISERS: std::cell::RefCell<HashMap<usize, HashMap<CameraKey, Initializer>>> =
        std::cell::RefCell::new(HashMap::new());
}

/// Augmented copies of the training keyframes `idx`, prepared in parallel.
fn augmented_batch(config: &TrainConfig, train_set: &[TrainSample], idx: &[usize], epoch: usize, step: usize) -> Result<Vec<TrainSample>> {
    // The dataset samples only: a prepared sample's tensors stay on this thread.
    let sources: Vec<Arc<Sample>> = idx.iter().map(|&i| train_set[i].dataset_source("augmented")).collect::<Result<_>>()?;
    sources
        .par_iter()
        .enumerate()
        .map(|(k, source)| {
            let sample = config.augment.apply(source, augment_seed(config.seed, epoch, step, k))?;
            let prepared = AUGMENT_INITIALISERS.with(|cell| {
                let mut all = cell.borrow_mut();
                prepare_sample(&config.model, &sample, all.entry(config.model.grid).or_default())
            })?;
            // The augmented keyframe is what an unrolled pass prepares again.
            Ok(prepared.with_source(sample))
        })
        .collect()
}

/// Re-estimates the backbone's batch-norm running statistics as the mean of the batch statistics of
/// `batches` training batches (`config.batch_size` keyframes each, drawn in a shuffled order from
/// `config.seed` and augmented as `config` augments), changing no weight, then refreezes the model for
/// inference. A weight-space average ([`crate::checkpoint::average`]) needs it: its running statistics are
/// the average of its members' and not those of its own averaged convolutions (what SWA calls the batch
/// norm update). Returns the keyframes seen.
pub fn recalibrate_batch_norm(refiner: &mut Refiner, config: &TrainConfig, train_set: &[TrainSample], batches: usize) -> Result<usize> {
    if train_set.is_empty() || batches == 0 {
        return Err(RefineError::BadInput("batch-norm recalibration needs at least one training keyframe and one batch".into()));
    }
    let stats: Vec<Tensor> = refiner
        .var_store()
        .variables()
        .into_iter()
        .filter(|(name, _)| name.ends_with(".running_mean") || name.ends_with(".running_var"))
        .map(|(_, t)| t)
        .collect();
    if stats.is_empty() {
        return Err(RefineError::BadInput("the model has no batch norms to recalibrate".into()));
    }
    let _guard = tch::no_grad_guard();
    let mut sums: Vec<Tensor> = stats.iter().map(Tensor::zeros_like).collect();
    let mut order: Vec<usize> = Vec::new();
    let mut seen = 0;
    for step in 0..batches {
        let mut idx = Vec::with_capacity(config.batch_size);
        while idx.len() < config.batch_size.min(train_set.len()) {
            if order.is_empty() {
                // A new pass over the keyframes in a new order.
                order = (0..train_set.len()).collect();
                order.shuffle(&mut ChaCha8Rng::seed_from_u64(config.seed ^ 0xB47C_4E0B_0000_0000 ^ step as u64));
                order.reverse();
            }
            idx.push(order.pop().expect("refilled"));
        }
        let augmented = if config.augment.enabled { augmented_batch(config, train_set, &idx, usize::MAX, step)? } else { Vec::new() };
        let samples: Vec<&PreparedInput> =
            if config.augment.enabled { augmented.iter().map(|s| &s.prepared).collect() } else { idx.iter().map(|&i| &train_set[i].prepared).collect() };
        let batch = Batch::stack(&samples, refiner.device())?;
        // From zero, one training-mode forward leaves momentum x the batch's statistics.
        for t in &stats {
            let _ = t.shallow_clone().zero_();
        }
        refiner.net().forward_with_batch_norm(&batch, true, true)?;
        for (sum, t) in sums.iter_mut().zip(&stats) {
            *sum += t / crate::resnet::BN_MOMENTUM;
        }
        seen += samples.len();
    }
    for (t, sum) in stats.iter().zip(&sums) {
        t.shallow_clone().copy_(&(sum / batches as f64));
    }
    refiner.freeze();
    Ok(seen)
}

/// The shared topology every keyframe's loss needs.
struct Topology {
    laplacian: CsrMatrix,
    edges: Vec<[u32; 2]>,
}

impl Topology {
    fn new(grid: usize) -> Result<Self> {
        let g = GridMesh::new(grid, 64, 64)?;
        Ok(Self { laplacian: g.normalized_laplacian(), edges: g.edges().to_vec() })
    }
}

/// Scores every stage of every keyframe of a batch with eq. (7) and returns the autograd surrogate
/// `sum_s sum_b (v_sb * dL/dv_sb) / batch` (its gradient is the batch-mean loss gradient) and the mean terms.
fn batch_loss(
    samples: &[&TrainSample],
    stages: &[Tensor],
    weights: LossWeights,
    l3_samples: usize,
    l3_seed: u64,
    topology: &Topology,
    relative_loss: bool,
) -> Result<(Tensor, f64, TermMeans)> {
    let b = samples.len();
    let truths: Vec<&Truth> = samples.iter().map(|s| &s.truth).collect();
    let cpu: Vec<Vec<Vec<DVec3>>> = stages
        .iter()
        .map(|s| {
            let s = s.detach().to_device(Device::Cpu);
            (0..b).map(|i| tensors::tensor_to_vertices(&s.get(i as i64), samples[i].prepared.scale_m)).collect()
        })
        .collect::<Result<_>>()?;
    let jobs: Vec<(usize, usize)> = (0..stages.len()).flat_map(|s| (0..b).map(move |i| (s, i))).collect();
    let results = jobs
        .par_iter()
        .map(|&(s, i)| {
            let sample = truths[i];
            let mesh = TriMesh::new(cpu[s][i].clone(), sample.initial.faces.clone())?;
            let objective = Objective {
                camera: &sample.camera,
                target_depth_m: &sample.gt_depth_m,
                target_samples: Some(&sample.target),
                normalized_laplacian: &topology.laplacian,
                edges: &topology.edges,
                weights,
                l3: L3Options { samples: l3_samples, seed: l3_seed ^ ((s * 7919 + i) as u64) },
            };
            match objective.evaluate(&mesh, None) {
                // A stage that left the view has no l2; the 3-D terms still pull it back.
                Err(terramesh_loss::LossError::NoOverlap { .. }) => {
                    let weights = LossWeights { w2: 0.0, ..weights };
                    Ok(Objective { weights, ..objective }.evaluate(&mesh, None)?)
                }
                other => Ok(other?),
            }
        })
        .collect::<Result<Vec<_>>>()?;
    let device = stages[0].device();
    let mut surrogate = Tensor::zeros([], (Kind::Float, device));
    let mut total = 0.0;
    let mut last = TermMeans::default();
    for (s, stage) in stages.iter().enumerate() {
        let grads: Vec<Tensor> = (0..b)
            .map(|i| {
                let r = &results[s * b + i];
                // dL/dv_norm = dL/dv_metres * d; relative to the scale, (L / d) has dL/dv_metres; the
                // batch mean divides by b.
                let d = samples[i].prepared.scale_m;
                tensors::gradient_to_tensor(&r.grad, if relative_loss { 1.0 } else { d } / b as f64)
            })
            .collect();
        let g = Tensor::stack(&grads, 0).to_device(device);
        surrogate = &surrogate + (stage * g).sum(Kind::Float);
        for i in 0..b {
            let r = &results[s * b + i];
            total += r.total / b as f64;
            if s + 1 == stages.len() {
                let t = r.terms;
                last.l2 += t.l2.unwrap_or(0.0) / b as f64;
                last.l3 += t.l3.unwrap_or(0.0) / b as f64;
                last.l_v += t.l_v.unwrap_or(0.0) / b as f64;
                last.l_e += t.l_e.unwrap_or(0.0) / b as f64;
            }
        }
    }
    last.total = total;
    Ok((surrogate, total, last))
}

/// Mean l2 / l3 / coverage of `meshes[i]` against `samples[i]` (evaluation: 10 000 samples, seed 0);
/// a mesh that covers no valid pixel is counted in `lost`, with coverage 0 and no l2.
pub fn score(samples: &[TrainSample], meshes: &[TriMesh]) -> Result<EvalScores> {
    let truths: Vec<&Truth> = samples.iter().map(|s| &s.truth).collect();
    let per: Vec<(f64, f64, f64, f64)> = truths
        .par_iter()
        .zip(meshes.par_iter())
        .map(|(s, m)| {
            let l3 = terramesh_loss::l3(m, &s.target, &L3Options::default())?;
            let d = tensors::mean_depth(&s.initial.vertices)?;
            match terramesh_loss::l2(m, &s.camera, &s.gt_depth_m) {
                Ok(l2) => Ok((l2.value, l3.value, l2.coverage, d)),
                // A mesh that covers none of the valid pixels has no l2.
                Err(terramesh_loss::LossError::NoOverlap { .. }) => Ok((f64::NAN, l3.value, 0.0, d)),
                Err(e) => Err(e.into()),
            }
        })
        .collect::<Result<_>>()?;
    let n = per.len().max(1) as f64;
    let scored: Vec<(f64, f64)> = per.iter().filter(|p| !p.0.is_nan()).map(|p| (p.0, p.0 / p.3)).collect();
    let mean = |f: fn(&(f64, f64)) -> f64| {
        if scored.is_empty() { f64::MAX } else { scored.iter().map(f).sum::<f64>() / scored.len() as f64 }
    };
    Ok(EvalScores {
        l2: mean(|p| p.0),
        l2_rel: mean(|p| p.1),
        lost: per.len() - scored.len(),
        l3: per.iter().map(|p| p.1).sum::<f64>() / n,
        coverage: per.iter().map(|p| p.2).sum::<f64>() / n,
    })
}

/// Refines `samples` with `refiner` in batches of `batch` (inference mode): the final meshes.
pub fn refine_samples(refiner: &Refiner, samples: &[TrainSample], batch: usize) -> Result<Vec<TriMesh>> {
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(batch.max(1)) {
        let prepared: Vec<&PreparedInput> = chunk.iter().map(|s| &s.prepared).collect();
        for (s, stages) in chunk.iter().zip(refiner.forward_prepared(&prepared)?) {
            let last = stages.into_iter().last().expect("at least one stage");
            out.push(TriMesh::new(last, s.truth.initial.faces.clone())?);
        }
    }
    Ok(out)
}

/// Options of [`train`] that do not change its result.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Continue from `state.*` in the run folder when it is there.
    pub resume: bool,
    /// Stop (state saved) after this many steps in this call: how tests simulate a kill.
    pub stop_after_steps: Option<usize>,
    /// The code's git commit, recorded in checkpoints.
    pub git_commit: Option<String>,
    /// Whether the tracked files differed from `git_commit`, recorded in checkpoints.
    pub git_modified: Option<bool>,
    /// The dataset's name, recorded in checkpoints.
    pub data_name: String,
}

/// What [`train`] returns.
#[derive(Debug)]
pub struct TrainOutcome {
    /// Every finished epoch's record (also in `train.jsonl`), including those of earlier calls.
    pub records: Vec<EpochRecord>,
    /// Whether every epoch ran (false when `stop_after_steps` stopped it).
    pub finished: bool,
}

/// Trains a refiner on prepared keyframes, writing checkpoints, state and the log into `run`.
pub fn train(
    config: &TrainConfig,
    train_set: &[TrainSample],
    val_set: &[TrainSample],
    run: &RunDir,
    device: Device,
    options: &RunOptions,
    progress: &dyn TrainProgress,
) -> Result<TrainOutcome> {
    config.validate()?;
    if train_set.is_empty() || val_set.is_empty() {
        return Err(RefineError::BadInput("training needs at least one training and one validation keyframe".into()));
    }
    std::fs::create_dir_all(&run.0).map_err(|e| RefineError::io(&run.0, e))?;
    let refiner = Refiner::new(config.model, device, config.seed)?;
    let mut adam = Adam::new(refiner.var_store(), config.lr);
    let state_json = run.state_json();
    let resuming = options.resume && state_json.exists();
    // A resumed run's weights come from its state; its lineage too when the state recorded one.
    let parent = match &config.init_from {
        Some(path) if !resuming => {
            progress.note(&format!("fine-tuning: starting from the weights of {} (a fresh optimiser)", path.display()));
            Some(load_initial_weights(&refiner, path)?)
        }
        Some(path) => {
            progress.note(&format!("fine-tuning from {}: the weights and optimiser come from the run being resumed", path.display()));
            None
        }
        None => None,
    };
    let mut state = TrainState {
        config: config.clone(),
        epoch: 0,
        step_in_epoch: 0,
        lr: config.lr,
        best_val_l2: None,
        bad_epochs: 0,
        log_lines: 0,
        sums: [0.0; 5],
        count: 0,
        epoch_secs: 0.0,
        weights: first_state_weights(),
        parent,
    };
    if resuming {
        let text = std::fs::read_to_string(&state_json).map_err(|e| RefineError::io(&state_json, e))?;
        let saved: TrainState =
            serde_json::from_str(&text).map_err(|e| RefineError::Config { path: state_json.clone(), error: e })?;
        // Only the number of epochs may change: a finished run can be trained further (or stopped sooner).
        let extended = TrainConfig { epochs: config.epochs, ..saved.config.clone() };
        if extended != *config {
            return Err(RefineError::BadInput(format!(
                "{} was written by another training configuration; use a new run folder or drop --resume",
                state_json.display()
            )));
        }
        let state_weights = run.0.join(&saved.weights);
        let mut tensors = checkpoint::read_tensors(&state_weights)?;
        let mut model: BTreeMap<String, Tensor> = BTreeMap::new();
        for key in tensors.keys().filter(|k| k.starts_with("model.")).cloned().collect::<Vec<_>>() {
            let t = tensors.remove(&key).expect("listed key");
            model.insert(key["model.".len()..].to_string(), t);
        }
        checkpoint::load_into(refiner.var_store(), model, &state_weights)?;
        adam.load_state(&mut tensors)?;
        state = TrainState { config: extended, ..saved };
        if state.parent.is_none() {
            // States written before the lineage was kept in them: read it from init_from as then.
            state.parent = config.init_from.as_deref().map(|path| read_parent_training(&refiner, path)).transpose()?;
        }
        progress.note(&format!("resuming at epoch {} step {}", state.epoch + 1, state.step_in_epoch));
    } else if state_json.exists() {
        return Err(RefineError::BadInput(format!(
            "{} holds an earlier run; pass --resume to continue it or choose another folder",
            run.0.display()
        )));
    }
    adam.lr = state.lr;
    let mut records = read_log(&run.log(), state.log_lines)?;
    let topology = Topology::new(config.model.grid)?;
    let weights = config.loss_weights();
    let val_initial = score(val_set, &val_set.iter().map(|s| s.truth.initial.clone()).collect::<Vec<_>>())?;
    let steps_per_epoch = train_set.len().div_ceil(config.batch_size);
    let mut steps_this_call = 0usize;
    while state.epoch < config.epochs {
        let epoch = state.epoch + 1;
        let started = Instant::now();
        let mut order: Vec<usize> = (0..train_set.len()).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(config.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)));
        progress.epoch_start(epoch, steps_per_epoch);
        for step in state.step_in_epoch..steps_per_epoch {
            if options.stop_after_steps.is_some_and(|m| steps_this_call >= m) {
                state.epoch_secs += started.elapsed().as_secs_f64();
                save_state(&refiner, &adam, &state, run)?;
                return Ok(TrainOutcome { records, finished: false });
            }
            let idx = &order[step * config.batch_size..((step + 1) * config.batch_size).min(order.len())];
            let augmented: Vec<TrainSample> = if config.augment.enabled {
                augmented_batch(config, train_set, idx, epoch, step)?
            } else {
                Vec::new()
            };
            let mut samples: Vec<&TrainSample> =
                if config.augment.enabled { augmented.iter().collect() } else { idx.iter().map(|&i| &train_set[i]).collect() };
            let unrolled: Vec<Option<TrainSample>> = if config.unroll > 0.0 {
                unrolled_batch(config, &refiner, &samples, epoch, step)?
            } else {
                Vec::new()
            };
            for (slot, again) in samples.iter_mut().zip(&unrolled) {
                if let Some(again) = again {
                    *slot = again;
                }
            }
            let batch = Batch::stack(&samples.iter().map(|s| &s.prepared).collect::<Vec<_>>(), device)?;
            adam.zero_grad();
            let stages = refiner.net().forward_with_batch_norm(&batch, true, !config.freeze_batch_norm)?;
            let l3_seed = config.seed.wrapping_mul(1_000_003) ^ ((epoch * 100_000 + step) as u64);
            let (surrogate, total, terms) =
                batch_loss(&samples, &stages, weights, config.l3_samples, l3_seed, &topology, config.relative_loss)?;
            surrogate.backward();
            adam.step();
            for (acc, v) in state.sums.iter_mut().zip([terms.total, terms.l2, terms.l3, terms.l_v, terms.l_e]) {
                *acc += v * samples.len() as f64;
            }
            state.count += samples.len();
            state.step_in_epoch = step + 1;
            steps_this_call += 1;
            progress.step(epoch, step + 1, total);
            if state.step_in_epoch.is_multiple_of(config.state_every_steps) && state.step_in_epoch < steps_per_epoch {
                let mut s = state.clone();
                s.epoch_secs += started.elapsed().as_secs_f64();
                save_state(&refiner, &adam, &s, run)?;
            }
        }
        // Validation, schedule, checkpoints.
        let meshes = refine_samples(&refiner, val_set, config.batch_size)?;
        let val = score(val_set, &meshes)?;
        let n = state.count.max(1) as f64;
        let train_means =
            TermMeans { total: state.sums[0] / n, l2: state.sums[1] / n, l3: state.sums[2] / n, l_v: state.sums[3] / n, l_e: state.sums[4] / n };
        let selection = if config.relative_loss { val.l2_rel } else { val.l2 };
        let best = val.lost == 0 && state.best_val_l2.is_none_or(|b| selection < b);
        let record = EpochRecord {
            epoch,
            lr: state.lr,
            train: train_means,
            val,
            val_initial,
            best,
            duration_secs: state.epoch_secs + started.elapsed().as_secs_f64(),
        };
        let info = TrainingInfo {
            preset: config.preset.clone(),
            data: options.data_name.clone(),
            seed: config.seed,
            epochs: epoch,
            val_l2: Some(val.l2),
            val_l3: Some(val.l3),
            git_commit: options.git_commit.clone(),
            git_modified: options.git_modified,
            lr: Some(config.lr),
            augment: config.augment.enabled.then_some(config.augment),
            unroll: (config.unroll > 0.0).then_some(config.unroll),
            frozen_batch_norm: config.freeze_batch_norm.then_some(true),
            recalibrated_batch_norm: None,
            weights: config.weights,
            sparse_points: config.sparse_points,
            noisy: config.noisy,
            fine_tuned_from: state.parent.clone().map(Box::new),
            averaged: Vec::new(),
        };
        refiner.save(&run.last(), Precision::F32, Some(info.clone()))?;
        if best {
            state.best_val_l2 = Some(selection);
            state.bad_epochs = 0;
            refiner.save(&run.best(), Precision::F32, Some(info))?;
        } else {
            state.bad_epochs += 1;
            if state.bad_epochs > config.plateau_patience {
                state.lr *= config.plateau_factor;
                adam.lr = state.lr;
                state.bad_epochs = 0;
                progress.note(&format!("validation l2 plateaued: learning rate now {:.2e}", state.lr));
            }
        }
        append_log(&run.log(), state.log_lines, &record)?;
        state.log_lines += 1;
        state.epoch = epoch;
        state.step_in_epoch = 0;
        state.sums = [0.0; 5];
        state.count = 0;
        state.epoch_secs = 0.0;
        save_state(&refiner, &adam, &state, run)?;
        progress.epoch_end(&record);
        records.push(record);
    }
    Ok(TrainOutcome { records, finished: true })
}

/// Copies the weights of the checkpoint `path` into `refiner` and returns how that checkpoint was
/// trained, for the new one's lineage. The checkpoint's config must be the run's, except for the backbone's
/// input size, which no weight's shape depends on: a model can be fine-tuned to another resolution.
fn load_initial_weights(refiner: &Refiner, path: &Path) -> Result<TrainingInfo> {
    let (weights, _) = checkpoint::checkpoint_paths(path);
    let training = read_parent_training(refiner, path)?;
    checkpoint::load_into(refiner.var_store(), checkpoint::read_tensors(&weights)?, &weights)?;
    Ok(training)
}

/// The training record of the checkpoint `path`, after checking that its weights fit `refiner`.
fn read_parent_training(refiner: &Refiner, path: &Path) -> Result<TrainingInfo> {
    let (_, json) = checkpoint::checkpoint_paths(path);
    let meta = CheckpointMeta::read(&json)?;
    let ours = refiner.config();
    let resized = ModelConfig { backbone_px: ours.backbone_px, ..meta.model };
    if resized != *ours {
        return Err(RefineError::BadInput(format!(
            "{} is a model of another configuration than this training run's ({:?} against {:?}); fine-tune with the \
             options it was trained with (only --backbone-px may differ)",
            json.display(),
            meta.model,
            ours
        )));
    }
    Ok(meta.training.unwrap_or_default())
}

fn save_state(refiner: &Refiner, adam: &Adam, state: &TrainState, run: &RunDir) -> Result<()> {
    let mut state = state.clone();
    state.weights = format!("state-e{}-s{}.safetensors", state.epoch, state.step_in_epoch);
    let weights = run.0.join(&state.weights);
    let mut named: Vec<(String, Tensor)> = checkpoint::named_variables(refiner.var_store(), Precision::F32)
        .into_iter()
        .map(|(n, t)| (format!("model.{n}"), t))
        .collect();
    named.extend(adam.state());
    checkpoint::save_tensors(&named, &weights)?;
    let json = run.state_json();
    let text = serde_json::to_string_pretty(&state).expect("training state serialises");
    checkpoint::write_atomic(&json, |tmp| std::fs::write(tmp, text.as_bytes()).map_err(|e| RefineError::io(tmp, e)))?;
    // Only now is the previous state's tensor file unreferenced.
    let entries = std::fs::read_dir(&run.0).map_err(|e| RefineError::io(&run.0, e))?;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with("state") && name.ends_with(".safetensors") && name != state.weights {
            std::fs::remove_file(entry.path()).map_err(|e| RefineError::io(entry.path(), e))?;
        }
    }
    Ok(())
}

/// The first `lines` records of the log (a resumed run drops what a killed epoch may have appended).
fn read_log(path: &Path, lines: usize) -> Result<Vec<EpochRecord>> {
    if lines == 0 || !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(path).map_err(|e| RefineError::io(path, e))?;
    text.lines()
        .take(lines)
        .map(|l| serde_json::from_str(l).map_err(|e| RefineError::Config { path: path.to_path_buf(), error: e }))
        .collect()
}

/// Rewrites the log as its first `lines` lines plus `record` (atomically).
fn append_log(path: &Path, lines: usize, record: &EpochRecord) -> Result<()> {
    let old = if path.exists() { std::fs::read_to_string(path).map_err(|e| RefineError::io(path, e))? } else { String::new() };
    let mut text: String = old.lines().take(lines).flat_map(|l| [l, "\n"]).collect();
    text.push_str(&serde_json::to_string(record).expect("epoch record serialises"));
    text.push('\n');
    checkpoint::write_atomic(path, |tmp| {
        let mut f = std::fs::File::create(tmp).map_err(|e| RefineError::io(tmp, e))?;
        f.write_all(text.as_bytes()).map_err(|e| RefineError::io(tmp, e))
    })
}

#[cfg(test)]
mod tests {
    use super::evenly_spread;

    #[test]
    fn thinning_keeps_evenly_spread_items_in_order() {
        assert_eq!(evenly_spread((0..10).collect(), None), (0..10).collect::<Vec<_>>());
        assert_eq!(evenly_spread((0..10).collect(), Some(20)), (0..10).collect::<Vec<_>>());
        assert_eq!(evenly_spread((0..10).collect(), Some(4)), vec![0, 2, 5, 7]);
        assert_eq!(evenly_spread((0..9).collect(), Some(3)), vec![0, 3, 6]);
    }
}
