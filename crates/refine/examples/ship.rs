//! Writes a checkpoint in the form TerraMesh ships (half-precision weights, the training record kept):
//! `cargo run --release -p terramesh-refine --example ship -- RUN/best crates/refine/models/refiner`.
//! What `terramesh train --ship` does at the end of a run, for a run stopped before its last epoch.

use std::path::PathBuf;

use terramesh_refine::tch::Device;
use terramesh_refine::{Precision, Refiner};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    let [from, to] = args.as_slice() else {
        return Err("usage: ship FROM_CHECKPOINT TO_STEM".into());
    };
    let model = Refiner::load(from, Device::Cpu)?;
    model.save(to, Precision::F16, None)?;
    eprintln!("{} -> {} (half precision)", from.display(), to.display());
    Ok(())
}
