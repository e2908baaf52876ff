//! `terramesh train`: the learned refiner on a dataset's train / val splits, with a progress bar,
//! checkpoints, a JSON-lines log and `--resume`.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use terramesh_refine::train::{EpochRecord, RunDir, RunOptions, TrainConfig, TrainProgress, load_split, load_split_with, train};
use terramesh_refine::{Channels, Precision, Refiner};

use crate::methods::DeviceArg;

/// `--loss` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum LossArg {
    /// The paper's 3D+2D loss, [w2, w3, wV, wE] = [3, 1, 0.5, 0.01].
    Both,
    /// 3D only, [0, 1, 0.5, 0.01].
    ThreeD,
}

/// `--offsets` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum OffsetsArg {
    /// Free 3-D offsets (the paper's).
    Free3d,
    /// Along each vertex's camera ray.
    AlongRay,
}

/// Options of `terramesh train`.
#[derive(clap::Args)]
pub struct TrainArgs {
    /// Dataset root in the TerrainMesh_Data layout with `train` and `val` splits. Repeat it to train on
    /// several (`--data ours --data generated`): the training keyframes of every root, checkpoints chosen
    /// on the validation split of every root that has it (a root without `train` serves validation only),
    /// each root read with its own depth scale.
    #[arg(long, value_name = "DIR", required = true)]
    data: Vec<PathBuf>,
    /// Depth PNG scale (metres = value / scale) of every --data root; default: each root's manifest.json.
    #[arg(long, value_name = "S")]
    depth_scale: Option<f64>,
    /// Run folder: best.* and last.* checkpoints, state.* (for --resume), train.jsonl.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// `cpu` (128 px backbone input, 20 epochs: two CPU cores in well under an hour on `train-cpu`),
    /// `transfer` (256 px, every extra input, augmented training keyframes, 30 epochs) or `paper` (512 px,
    /// 200 epochs, for a GPU).
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// Input variant: rgb, rgb-rd, rgb-rd-edt [default: the preset's, rgb-rd-edt].
    #[arg(long)]
    channels: Option<String>,
    /// Loss: `both` (3D+2D) or `three-d` (3D only).
    #[arg(long, default_value = "both")]
    loss: LossArg,
    /// How stages move vertices: `free3d` (the paper's 3-D offsets) or `along-ray` [default: the preset's].
    #[arg(long)]
    offsets: Option<OffsetsArg>,
    /// Initialiser of the meshes the model refines: `robust` (TerraMesh's default) or `original` (the
    /// original code's linear solver, as in the paper's Table I).
    #[arg(long, default_value = "robust")]
    initialiser: String,
    /// Grid vertices per side [default: the preset's, 32].
    #[arg(long)]
    grid: Option<usize>,
    /// Epochs [default: the preset's].
    #[arg(long)]
    epochs: Option<usize>,
    /// Keyframes per step [default: 8].
    #[arg(long)]
    batch_size: Option<usize>,
    /// Initial learning rate [default: the paper's 5e-4].
    #[arg(long)]
    lr: Option<f64>,
    /// Seed of the weights, shuffles and loss samples.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Use at most this many training keyframes (evenly spread).
    #[arg(long)]
    max_train_frames: Option<usize>,
    /// Use at most this many validation keyframes.
    #[arg(long)]
    max_val_frames: Option<usize>,
    /// The split that picks the best checkpoint and drives the learning-rate schedule. Default: the
    /// cross-domain `val-xd` (a world kind and appearance families training never sees, the stand-in for
    /// real images) when the dataset has one, else `val`.
    #[arg(long, value_name = "SPLIT")]
    val_split: Option<String>,
    /// Start from this checkpoint's weights instead of fresh ones (fine-tuning; the optimiser starts
    /// afresh): a checkpoint path or stem, or `bundled` for the bundled model. It must have the run's
    /// model options (for the bundled model: the `transfer` preset's), except --backbone-px, which no
    /// weight depends on: `--init-from bundled --backbone-px 192` fine-tunes the model to a smaller input.
    #[arg(long, value_name = "MODEL")]
    init_from: Option<PathBuf>,
    /// Continue the run in --out where it stopped, with the options it was started with; --epochs may
    /// differ, so a finished run can be trained further (optimiser state and learning rate kept).
    #[arg(long)]
    resume: bool,
    /// Device: `auto` (CUDA when available), `cpu` or `cuda`.
    #[arg(long, default_value = "auto")]
    device: DeviceArg,
    /// Score losses in metres (the paper's) instead of relative to each keyframe's depth.
    #[arg(long)]
    absolute_loss: bool,
    /// Also write the best checkpoint in half precision here (the form TerraMesh ships).
    #[arg(long, value_name = "PATH")]
    ship: Option<PathBuf>,
    /// Side of the square image the backbone sees, px [default: the preset's; 256 for `transfer`].
    #[arg(long, value_name = "PX")]
    backbone_px: Option<i64>,
    /// Inputs beyond the variant's: `none`, `all`, or a `+`-list of `residual` (sparse-residual channel),
    /// `vertex-residuals` (per-vertex residual features), `gradients` (image gradients) [default: the
    /// preset's; `all` for `transfer`].
    #[arg(long, value_name = "LIST")]
    inputs: Option<terramesh_refine::config::ExtraInputs>,
    /// Augment the training keyframes (`on`: the transfer ranges; `off`) [default: the preset's].
    #[arg(long, value_name = "ON|OFF")]
    augment: Option<OnOff>,
    /// With --augment on: leave out the geometric part (rotations and mirror).
    #[arg(long)]
    no_symmetries: bool,
    /// With --augment on: leave out the photometric part.
    #[arg(long)]
    no_photometric: bool,
    /// With --augment on: the range of the sparse-depth count drawn per keyframe, `MIN-MAX`
    /// [default: 300-2000].
    #[arg(long, value_name = "MIN-MAX")]
    points_range: Option<String>,
    /// With --augment on: the range of the factor on the SfM error, `MIN-MAX` [default: 0.5-1.5].
    #[arg(long, value_name = "MIN-MAX")]
    noise_range: Option<String>,
    /// With --augment on: the probability per keyframe of removing the sparse depths on one roof (as
    /// real SfM loses glass and untextured roofs) [default: 0.3].
    #[arg(long, value_name = "P")]
    structure_dropout: Option<f64>,
    /// Unrolled refinement passes: the share (0-1) of each step's keyframes that the model first refines
    /// itself (current weights, no gradient; half to all of its move kept) and then learns to refine
    /// from, as the default two-pass inference feeds it its own gated mesh [default: 0, every keyframe
    /// from its initial mesh].
    #[arg(long, value_name = "SHARE")]
    unroll: Option<f64>,
    /// Train with the backbone's batch norms frozen: their running statistics normalise every batch, as
    /// at inference, and stay as they are (their scales and shifts still learn); for fine-tuning, where
    /// batches of 8 keyframes give noisy statistics inference never sees [default: off, batch statistics].
    #[arg(long)]
    freeze_batch_norm: bool,
}

/// `on` / `off`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum OnOff {
    /// On.
    On,
    /// Off.
    Off,
}

/// Parses `MIN-MAX`.
fn range<T: std::str::FromStr + PartialOrd + Copy>(s: &str, what: &str) -> Result<(T, T)> {
    let parsed = s.split_once('-').and_then(|(a, b)| Some((a.trim().parse::<T>().ok()?, b.trim().parse::<T>().ok()?)));
    match parsed {
        Some((a, b)) if a <= b => Ok((a, b)),
        _ => anyhow::bail!("{what} `{s}`: want MIN-MAX with MIN <= MAX"),
    }
}

struct Bars {
    bar: Mutex<Option<ProgressBar>>,
    style: ProgressStyle,
}

impl TrainProgress for Bars {
    fn preparing(&self, split: &str, total: usize) {
        let bar = ProgressBar::new(total as u64).with_style(self.style.clone());
        bar.set_message(format!("prepare {split}"));
        *self.bar.lock().unwrap() = Some(bar);
    }
    fn prepared_one(&self) {
        if let Some(b) = &*self.bar.lock().unwrap() {
            b.inc(1);
        }
    }
    fn epoch_start(&self, epoch: usize, steps: usize) {
        let bar = ProgressBar::new(steps as u64).with_style(self.style.clone());
        bar.set_message(format!("epoch {epoch}"));
        if let Some(old) = self.bar.lock().unwrap().replace(bar) {
            old.finish_and_clear();
        }
    }
    fn step(&self, epoch: usize, _step: usize, loss: f64) {
        if let Some(b) = &*self.bar.lock().unwrap() {
            b.set_message(format!("epoch {epoch} loss {loss:.3}"));
            b.inc(1);
        }
    }
    fn epoch_end(&self, r: &EpochRecord) {
        if let Some(b) = self.bar.lock().unwrap().take() {
            b.finish_and_clear();
        }
        eprintln!(
            "epoch {:>3}: train loss {:.3} (l2 {:.3}, l3 {:.3}) | val l2 {:.3} ({:.3} %) l3 {:.3} (initial {:.3} ({:.3} %) / {:.3}) | lr {:.1e} | {:.0} s{}",
            r.epoch,
            r.train.total,
            r.train.l2,
            r.train.l3,
            r.val.l2,
            100.0 * r.val.l2_rel,
            r.val.l3,
            r.val_initial.l2,
            100.0 * r.val_initial.l2_rel,
            r.val_initial.l3,
            r.lr,
            r.duration_secs,
            if r.best { " | best" } else { "" }
        );
    }
    fn note(&self, message: &str) {
        eprintln!("{message}");
    }
}

fn git_commit() -> Option<String> {
    crate::git_output(&["rev-parse", "HEAD"])
}

/// Whether tracked files differ from HEAD (untracked files, such as datasets and runs, do not count).
fn git_modified() -> Option<bool> {
    crate::git_output(&["status", "--porcelain", "--untracked-files=no"]).map(|s| !s.is_empty())
}

/// Runs the training.
pub fn run(a: TrainArgs) -> Result<()> {
    let mut config = TrainConfig::preset(&a.preset)?;
    if let Some(c) = &a.channels {
        config.model.channels = c.parse::<Channels>()?;
    }
    if let Some(o) = a.offsets {
        config.model.offsets = match o {
            OffsetsArg::Free3d => terramesh_refine::Offsets::Free3d,
            OffsetsArg::AlongRay => terramesh_refine::Offsets::AlongRay,
        };
    }
    config.model.initialiser = a.initialiser.parse()?;
    if let Some(g) = a.grid {
        config.model.grid = g;
    }
    if let Some(e) = a.epochs {
        config.epochs = e;
    }
    if let Some(b) = a.batch_size {
        config.batch_size = b;
    }
    if let Some(lr) = a.lr {
        config.lr = lr;
    }
    if a.loss == LossArg::ThreeD {
        config.weights[0] = 0.0;
    }
    config.seed = a.seed;
    config.relative_loss = !a.absolute_loss;
    config.max_train_frames = a.max_train_frames;
    config.max_val_frames = a.max_val_frames;
    if let Some(px) = a.backbone_px {
        config.model.backbone_px = px;
    }
    if let Some(x) = a.inputs {
        config.model.extra = x;
    }
    match a.augment {
        Some(OnOff::On) if !config.augment.enabled => config.augment = terramesh_refine::AugmentConfig::transfer(),
        Some(OnOff::Off) => config.augment = terramesh_refine::AugmentConfig::default(),
        _ => {}
    }
    let tuning =
        a.no_symmetries || a.no_photometric || a.points_range.is_some() || a.noise_range.is_some() || a.structure_dropout.is_some();
    if tuning && !config.augment.enabled {
        anyhow::bail!(
            "--no-symmetries, --no-photometric, --points-range, --noise-range and --structure-dropout need --augment on (or the transfer preset)"
        );
    }
    if let Some(p) = a.structure_dropout {
        config.augment.sparse.structure_dropout_p = p;
    }
    if a.no_symmetries {
        config.augment.symmetries = false;
    }
    if a.no_photometric {
        config.augment.photometric = terramesh_refine::augment::Photometric::none();
    }
    if let Some(r) = &a.points_range {
        (config.augment.sparse.points_min, config.augment.sparse.points_max) = range(r, "--points-range")?;
    }
    if let Some(r) = &a.noise_range {
        (config.augment.sparse.noise_scale_min, config.augment.sparse.noise_scale_max) = range(r, "--noise-range")?;
    }
    if let Some(u) = a.unroll {
        config.unroll = u;
    }
    if a.freeze_batch_norm {
        config.freeze_batch_norm = true;
    }
    config.init_from = a.init_from.as_ref().map(|m| {
        if m.as_os_str() == "bundled" { terramesh_refine::bundled_model() } else { m.clone() }
    });
    config.validate()?;
    let threads = terramesh_refine::set_threads_from_cores();
    let device = a.device.device()?;
    let scales = a
        .data
        .iter()
        .map(|root| {
            let scale = match a.depth_scale {
                Some(s) => s,
                None => crate::evaluate::manifest_depth_scale(root)?,
            };
            crate::check_scale(scale)?;
            Ok(scale)
        })
        .collect::<Result<Vec<f64>>>()?;
    let with_split = |split: &str| -> Vec<(&Path, f64)> {
        a.data.iter().map(PathBuf::as_path).zip(scales.iter().copied()).filter(|(root, _)| root.join(split).is_dir()).collect()
    };
    let train_roots = with_split("train");
    if train_roots.is_empty() {
        anyhow::bail!("no --data root has a `train` split");
    }
    let val_split = validation_split(&a.data, a.val_split.as_deref());
    let val_roots = with_split(&val_split);
    if val_roots.is_empty() {
        anyhow::bail!("no --data root has a `{val_split}` split to choose checkpoints on (--val-split names another)");
    }
    let bars = Bars {
        bar: Mutex::new(None),
        style: ProgressStyle::with_template("{msg:>24} [{bar:30}] {pos}/{len} {per_sec} (eta {eta})")?
            .progress_chars("=> "),
    };
    eprintln!(
        "training the {} refiner ({}, extra inputs {}, {} vertices, {} initial meshes, {} px backbone input, augmentation {}) on {} with {threads} threads on {device:?}",
        config.preset,
        config.model.channels.name(),
        config.model.extra.name(),
        config.model.vertices(),
        config.model.initialiser.name(),
        config.model.backbone_px,
        if config.augment.enabled { "on" } else { "off" },
        a.data.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(" + ")
    );
    let train_set = load_split_with(&train_roots, "train", &config, config.max_train_frames, config.augment.enabled || config.unroll > 0.0, &bars)?;
    let val_set = load_split(&val_roots, &val_split, &config, config.max_val_frames, &bars)?;
    eprintln!("{} training and {} validation keyframes (checkpoints chosen on `{val_split}`)", train_set.len(), val_set.len());
    let run = RunDir(a.out.clone());
    let options = RunOptions {
        resume: a.resume,
        stop_after_steps: None,
        git_commit: git_commit(),
        git_modified: git_modified(),
        data_name: format!(
            "{}, validated on {val_split}",
            a.data.iter().map(|d| dataset_description(d)).collect::<Vec<_>>().join(" + ")
        ),
    };
    let outcome = train(&config, &train_set, &val_set, &run, device, &options, &bars)?;
    let best = outcome.records.iter().rfind(|r| r.best).context("no epoch finished")?;
    eprintln!(
        "best epoch {}: val l2 {:.3} m, l3 {:.3} m (initial meshes {:.3} / {:.3}); checkpoint {}",
        best.epoch,
        best.val.l2,
        best.val.l3,
        best.val_initial.l2,
        best.val_initial.l3,
        run.best().display()
    );
    if let Some(ship) = &a.ship {
        let model = Refiner::load(&run.best(), terramesh_refine::tch::Device::Cpu)?;
        model.save(ship, Precision::F16, None)?;
        eprintln!("half-precision copy written to {}", ship.display());
    }
    Ok(())
}

/// How a checkpoint names its training data: the dataset folder's name, plus the generator version and
/// seed from its manifest.json when it has one (not the absolute path, which only means something on the
/// machine that trained it).
/// The split that chooses checkpoints: `given`, else the cross-domain `val-xd` where one of the roots
/// has one, else `val`.
fn validation_split(roots: &[PathBuf], given: Option<&str>) -> String {
    match given {
        Some(s) => s.to_string(),
        None if roots.iter().any(|r| r.join("val-xd").is_dir()) => "val-xd".to_string(),
        None => "val".to_string(),
    }
}

fn dataset_description(root: &Path) -> String {
    let name = root
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .or_else(|| root.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| root.display().to_string());
    let manifest: Option<serde_json::Value> =
        std::fs::read_to_string(root.join("manifest.json")).ok().and_then(|t| serde_json::from_str(&t).ok());
    let version = manifest.as_ref().and_then(|m| m.get("generator_version")).and_then(serde_json::Value::as_u64);
    let seed = manifest.as_ref().and_then(|m| m.pointer("/config/seed")).and_then(serde_json::Value::as_u64);
    match (version, seed) {
        (Some(v), Some(s)) => format!("{name} (terramesh-gen-dataset, generator version {v}, seed {s})"),
        (Some(v), None) => format!("{name} (terramesh-gen-dataset, generator version {v})"),
        _ => name,
    }
}

#[cfg(test)]
mod dataset_tests {
    use super::*;

    #[test]
    fn a_checkpoint_names_its_data_by_folder_and_generator_not_by_absolute_path() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("train-cpu");
        std::fs::create_dir_all(&root).unwrap();
        assert_eq!(dataset_description(&root), "train-cpu");
        std::fs::write(root.join("manifest.json"), br#"{"generator_version": 3, "config": {"seed": 0}}"#).unwrap();
        assert_eq!(dataset_description(&root), "train-cpu (terramesh-gen-dataset, generator version 3, seed 0)");
    }

    #[test]
    fn checkpoints_are_chosen_on_the_cross_domain_split_when_there_is_one() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        std::fs::create_dir_all(a.join("val")).unwrap();
        std::fs::create_dir_all(b.join("val")).unwrap();
        let roots = [a.clone(), b.clone()];
        assert_eq!(validation_split(&roots[..1], None), "val");
        assert_eq!(validation_split(&roots, None), "val");
        // One root with a cross-domain split is enough: checkpoints are chosen on it.
        std::fs::create_dir_all(b.join("val-xd")).unwrap();
        assert_eq!(validation_split(&roots[..1], None), "val");
        assert_eq!(validation_split(&roots, None), "val-xd");
        assert_eq!(validation_split(&roots, Some("val")), "val");
    }
}
