//! Re-estimates a checkpoint's batch-norm running statistics on training keyframes
//! (`train::recalibrate_batch_norm`), for a weight-space average (`average`), whose statistics are its
//! members' averaged and not its own:
//! `cargo run --release -p terramesh-refine --example recalibrate -- OUT MODEL BATCHES [--plain] DATA [DATA ...]`
//! (each DATA a dataset root whose `train` split is read, its depth scale from its manifest; keyframes
//! augmented as the model's training record says, or as they are with `--plain`, batches of 8 drawn
//! from the record's seed). OUT is an
//! f32 checkpoint recording the recalibration; `ship` makes it the half-precision one TerraMesh ships.

use std::path::{Path, PathBuf};

use terramesh_refine::tch::Device;
use terramesh_refine::train::{Silent, TrainConfig, load_split_with, recalibrate_batch_norm};
use terramesh_refine::{Precision, Refiner};

fn depth_scale(root: &Path) -> Result<f64, Box<dyn std::error::Error>> {
    let path = root.join("manifest.json");
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?)?;
    json.pointer("/config/camera/depth_scale")
        .or_else(|| json.get("depth_scale"))
        .and_then(serde_json::Value::as_f64)
        .ok_or_else(|| format!("{} has no numeric depth_scale", path.display()).into())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: recalibrate OUT MODEL BATCHES [--plain] DATA [DATA ...]";
    let [out, model, batches, data @ ..] = args.as_slice() else {
        return Err(usage.into());
    };
    let (plain, data) = match data.split_first() {
        Some((flag, rest)) if flag == "--plain" => (true, rest),
        _ => (false, data),
    };
    if data.is_empty() {
        return Err(format!("{usage} (no DATA given)").into());
    }
    let batches: usize = batches.parse().map_err(|e| format!("BATCHES `{batches}`: {e}"))?;
    terramesh_refine::set_threads_from_cores();
    let mut refiner = Refiner::load(Path::new(model), Device::Cpu)?;
    let record = refiner.training().cloned().unwrap_or_default();
    let mut config = TrainConfig { model: *refiner.config(), seed: record.seed, ..TrainConfig::transfer() };
    config.augment = match (plain, record.augment) {
        (false, Some(augment)) => augment,
        _ => terramesh_refine::AugmentConfig::default(),
    };
    let roots: Vec<(PathBuf, f64)> = data.iter().map(|d| Ok((PathBuf::from(d), depth_scale(Path::new(d))?))).collect::<Result<_, Box<dyn std::error::Error>>>()?;
    let refs: Vec<(&Path, f64)> = roots.iter().map(|(p, s)| (p.as_path(), *s)).collect();
    let train_set = load_split_with(&refs, "train", &config, None, config.augment.enabled, &Silent)?;
    let seen = recalibrate_batch_norm(&mut refiner, &config, &train_set, batches)?;
    let mut info = record;
    info.recalibrated_batch_norm = Some(seen);
    refiner.save(Path::new(out), Precision::F32, Some(info))?;
    eprintln!("{model}: batch norms re-estimated on {seen} keyframes ({} in the split) -> {out} (f32)", train_set.len());
    Ok(())
}
