//! Overfits the synthetic test keyframe and prints every epoch: a quick look at how training behaves.
//! `cargo run --release -p terramesh-refine --example overfit -- [steps] [lr]`

#[path = "../tests/common/mod.rs"]
mod common;

use terramesh_refine::train::{EpochRecord, RunDir, RunOptions, TrainConfig, TrainProgress, train};

struct Print;
impl TrainProgress for Print {
    fn epoch_end(&self, r: &EpochRecord) {
        println!(
            "{:>4} train {:.3} l2 {:.3} l3 {:.3} | val l2 {:.3} lost {} (initial {:.3})",
            r.epoch, r.train.total, r.train.l2, r.train.l3, r.val.l2, r.val.lost, r.val_initial.l2
        );
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let steps: usize = args.get(1).map(|s| s.parse().unwrap()).unwrap_or(60);
    let lr: f64 = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(1e-3);
    tch::set_num_threads(2);
    let samples = common::train_samples(&common::small_model(), 1);
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        model: common::small_model(),
        epochs: steps,
        batch_size: 1,
        lr,
        l3_samples: 2000,
        plateau_patience: 1000,
        state_every_steps: 1000,
        ..TrainConfig::cpu()
    };
    train(&cfg, &samples, &samples, &RunDir(dir.path().to_path_buf()), tch::Device::Cpu, &RunOptions::default(), &Print).unwrap();
}
