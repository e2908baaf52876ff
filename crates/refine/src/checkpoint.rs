//! Checkpoints: `NAME.safetensors` (every variable, batch-norm statistics included) beside `NAME.json`
//! (the model config and how it was trained), both written atomically. Loading converts every tensor to
//! the variable's own kind (f32), so a half-precision file never makes a half-precision model.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Kind, Tensor};

use crate::config::ModelConfig;
use crate::{RefineError, Result};

/// The value of [`CheckpointMeta::format`].
pub const FORMAT: &str = "terramesh-refiner";

/// Storage precision of the weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// 32-bit floats (training checkpoints).
    F32,
    /// 16-bit floats (the shipped model: half the size).
    F16,
}

/// How a checkpoint was trained (for the model card and reproducibility).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainingInfo {
    /// Training preset name.
    pub preset: String,
    /// The dataset it was trained on.
    pub data: String,
    /// Training seed.
    pub seed: u64,
    /// Epochs trained when this checkpoint was written.
    pub epochs: usize,
    /// Validation l2 of the last stage (metres) at this checkpoint.
    pub val_l2: Option<f64>,
    /// Validation l3 of the last stage (metres).
    pub val_l3: Option<f64>,
    /// Git commit of the code that trained it, when known.
    pub git_commit: Option<String>,
    /// Whether the tracked files differed from that commit when the training (or its last resume)
    /// started: the commit then names the code only approximately; absent in older records.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub git_modified: Option<bool>,
    /// The initial learning rate; absent in older records.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr: Option<f64>,
    /// The augmentation its training keyframes were drawn with; absent in older records.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub augment: Option<crate::augment::AugmentConfig>,
    /// The share of training keyframes that started from the model's own refinement
    /// ([`crate::train::TrainConfig::unroll`]); absent in older records and in runs without unrolling.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unroll: Option<f64>,
    /// Whether it trained with the backbone's batch norms frozen
    /// ([`crate::train::TrainConfig::freeze_batch_norm`]); absent in older records and in runs that
    /// trained them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frozen_batch_norm: Option<bool>,
    /// Keyframes its batch-norm running statistics were re-estimated on after training
    /// ([`crate::train::recalibrate_batch_norm`]); absent when they are the training's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recalibrated_batch_norm: Option<usize>,
    /// Loss weights [w2, w3, wV, wE].
    pub weights: [f64; 4],
    /// Sparse points per keyframe, and whether they were the noisy ones.
    pub sparse_points: usize,
    /// Noisy (SfM) sparse depth.
    pub noisy: bool,
    /// The checkpoint whose weights this training started from (fine-tuning), with its own record.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fine_tuned_from: Option<Box<TrainingInfo>>,
    /// A weight-space average ([`average`]): every checkpoint averaged, with its share; empty for a
    /// trained checkpoint (and absent from its JSON). The rest of an averaged record is its first
    /// member's.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub averaged: Vec<AveragedMember>,
}

/// One checkpoint of a weight-space average ([`TrainingInfo::averaged`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AveragedMember {
    /// Its share of the average (the shares sum to 1).
    pub share: f64,
    /// How it was trained, when its checkpoint recorded it.
    pub training: Option<TrainingInfo>,
}

/// The JSON half of a checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Always [`FORMAT`].
    pub format: String,
    /// Format version.
    pub version: u32,
    /// The model.
    pub model: ModelConfig,
    /// Precision of the stored weights.
    pub precision: Precision,
    /// How it was trained.
    pub training: Option<TrainingInfo>,
}

/// The two files of the checkpoint `path` names (either file, or the shared stem).
pub fn checkpoint_paths(path: &Path) -> (PathBuf, PathBuf) {
    let stem = match path.extension().and_then(|e| e.to_str()) {
        Some("safetensors" | "json") => path.with_extension(""),
        _ => path.to_path_buf(),
    };
    let with = |ext: &str| {
        let mut s = stem.clone().into_os_string();
        s.push(ext);
        PathBuf::from(s)
    };
    (with(".safetensors"), with(".json"))
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename.
pub(crate) fn write_atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| RefineError::io(dir, e))?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(format!(".{}.tmp", std::process::id()));
    let tmp = PathBuf::from(tmp);
    let result = write(&tmp).and_then(|()| std::fs::rename(&tmp, path).map_err(|e| RefineError::io(path, e)));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes every variable of `vs` (sorted by name) as safetensors at `path`, atomically.
pub fn save_tensors(named: &[(String, Tensor)], path: &Path) -> Result<()> {
    write_atomic(path, |tmp| Ok(Tensor::write_safetensors(named, tmp)?))
}

/// The variables of `vs`, sorted by name, converted to `precision` on the CPU.
pub fn named_variables(vs: &VarStore, precision: Precision) -> Vec<(String, Tensor)> {
    let kind = match precision {
        Precision::F32 => Kind::Float,
        Precision::F16 => Kind::Half,
    };
    let sorted: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    sorted.into_iter().map(|(n, t)| (n, t.detach().to_device(tch::Device::Cpu).to_kind(kind).contiguous())).collect()
}

/// Reads a safetensors file into a name -> tensor map.
pub fn read_tensors(path: &Path) -> Result<BTreeMap<String, Tensor>> {
    if !path.exists() {
        return Err(RefineError::io(path, std::io::Error::from(std::io::ErrorKind::NotFound)));
    }
    Ok(Tensor::read_safetensors(path)
        .map_err(|e| RefineError::Weights { path: path.to_path_buf(), what: e.to_string() })?
        .into_iter()
        .collect())
}

/// Copies every tensor of `file` into the variable of the same name in `vs`, converting to the
/// variable's kind and device. Every variable must be present with its shape; extra tensors are an error.
pub fn load_into(vs: &VarStore, mut file: BTreeMap<String, Tensor>, path: &Path) -> Result<()> {
    let bad = |what: String| RefineError::Weights { path: path.to_path_buf(), what };
    let _guard = tch::no_grad_guard();
    for (name, mut var) in vs.variables() {
        let t = file.remove(&name).ok_or_else(|| bad(format!("missing tensor `{name}`")))?;
        if t.size() != var.size() {
            return Err(bad(format!("`{name}` has shape {:?}, the model needs {:?}", t.size(), var.size())));
        }
        var.f_copy_(&t.to_kind(var.kind()).to_device(var.device()))?;
    }
    if let Some(extra) = file.keys().next() {
        return Err(bad(format!("unexpected tensor `{extra}` (a checkpoint of another model?)")));
    }
    Ok(())
}

/// The weight-space average of checkpoints of one model: every tensor (weights and batch-norm
/// statistics; the model holds no integer tensor) the `shares`-weighted mean of the members' (in f64,
/// stored as f32). Fine-tunings of one parent, or a fine-tuning and its parent, lie in one basin of the
/// loss, where the average is a model of its own (averaged weights, not averaged meshes: one forward).
/// Every member must have the first one's model config, tensor names and shapes; the shares must be
/// finite, non-negative and sum to more than 0 (they are normalised). Returns the averaged tensors
/// (sorted by name) and the metadata to save them with: the first member's, f32, its training record
/// (validation numbers included: they are the member's, not the average's) with
/// [`TrainingInfo::averaged`] listing every member.
pub fn average(members: &[&Path], shares: &[f64]) -> Result<(Vec<(String, Tensor)>, CheckpointMeta)> {
    let bad = |what: String| RefineError::BadInput(format!("averaging checkpoints: {what}"));
    if members.is_empty() || members.len() != shares.len() {
        return Err(bad(format!("{} checkpoints and {} shares", members.len(), shares.len())));
    }
    if shares.iter().any(|s| !s.is_finite() || *s < 0.0) || shares.iter().sum::<f64>() <= 0.0 {
        return Err(bad(format!("shares {shares:?} must be finite, non-negative and not all 0")));
    }
    let total: f64 = shares.iter().sum();
    let shares: Vec<f64> = shares.iter().map(|s| s / total).collect();
    let mut metas: Vec<CheckpointMeta> = Vec::with_capacity(members.len());
    let mut sum: BTreeMap<String, Tensor> = BTreeMap::new();
    let _guard = tch::no_grad_guard();
    for (k, (&member, &share)) in members.iter().zip(&shares).enumerate() {
        let (weights, json) = checkpoint_paths(member);
        let meta = CheckpointMeta::read(&json)?;
        let file = read_tensors(&weights)?;
        if k == 0 {
            for (name, t) in file {
                if !t.is_floating_point() {
                    return Err(bad(format!("`{name}` in {} is not a floating-point tensor", weights.display())));
                }
                sum.insert(name, t.to_kind(Kind::Double) * share);
            }
        } else {
            if meta.model != metas[0].model {
                return Err(bad(format!("{} is another model than {}", json.display(), members[0].display())));
            }
            if file.len() != sum.len() {
                return Err(bad(format!("{} holds {} tensors, {} holds {}", weights.display(), file.len(), members[0].display(), sum.len())));
            }
            for (name, t) in file {
                let acc = sum.get_mut(&name).ok_or_else(|| bad(format!("{} holds `{name}`, {} does not", weights.display(), members[0].display())))?;
                if acc.size() != t.size() {
                    return Err(bad(format!("`{name}` has shape {:?} in {} and {:?} in {}", t.size(), weights.display(), acc.size(), members[0].display())));
                }
                *acc += t.to_kind(Kind::Double) * share;
            }
        }
        metas.push(meta);
    }
    let named = sum.into_iter().map(|(n, t)| (n, t.to_kind(Kind::Float).contiguous())).collect();
    let mut meta = metas[0].clone();
    meta.precision = Precision::F32;
    let mut training = meta.training.clone().unwrap_or_default();
    training.averaged = metas.into_iter().zip(shares).map(|(m, share)| AveragedMember { share, training: m.training }).collect();
    meta.training = Some(training);
    Ok((named, meta))
}

/// [`average`] written as the checkpoint `to` (both files, atomically, f32; `ship` makes it half precision).
pub fn save_average(members: &[&Path], shares: &[f64], to: &Path) -> Result<CheckpointMeta> {
    let (named, meta) = average(members, shares)?;
    let (weights, json) = checkpoint_paths(to);
    save_tensors(&named, &weights)?;
    meta.write(&json)?;
    Ok(meta)
}

impl CheckpointMeta {
    /// Reads and checks the JSON half of a checkpoint.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| RefineError::io(path, e))?;
        Self::parse(&text, path)
    }

    /// Parses and checks the text of a checkpoint's JSON half; `path` only names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let meta: Self = serde_json::from_str(text).map_err(|e| RefineError::Config { path: path.to_path_buf(), error: e })?;
        if meta.format != FORMAT {
            return Err(RefineError::Weights { path: path.to_path_buf(), what: format!("format `{}`, want `{FORMAT}`", meta.format) });
        }
        meta.model.validate()?;
        Ok(meta)
    }

    /// Writes the JSON half atomically.
    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).expect("checkpoint metadata serialises");
        write_atomic(path, |tmp| std::fs::write(tmp, text.as_bytes()).map_err(|e| RefineError::io(tmp, e)))
    }
}
