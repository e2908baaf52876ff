//! The learned refiner of TerraMesh (paper Sec. V-B): ResNet-18 features of RGB + rendered initial
//! depth + distance transform, sampled at the projected grid vertices, three stages of graph
//! convolution that predict vertex offsets, the training loop that scores every stage with the
//! project's own losses, and checkpoints. This is the only library crate that links libtorch.
//!
//! It is not the initialiser (that is `terramesh-init`, which needs no libtorch) and it computes no
//! geometry gradients itself: the losses and their vertex gradients come from `terramesh-loss` and
//! `terramesh-render`, and enter autograd as `sum(v * dL/dv)`.

/// `FromStr` (any of `$t::NAMES`, case-insensitive) and `Display` (`$t::name`) for a mode the CLI and the
/// Python package name; `$what` is the option in errors, `$expected` the names it lists.
macro_rules! named_mode {
    ($t:ty, $what:literal, $expected:literal) => {
        impl std::str::FromStr for $t {
            type Err = crate::RefineError;
            fn from_str(s: &str) -> crate::Result<Self> {
                let lower = s.to_ascii_lowercase();
                Self::NAMES
                    .iter()
                    .find(|(name, _)| *name == lower)
                    .map(|&(_, mode)| mode)
                    .ok_or_else(|| crate::RefineError::bad($what, s, $expected))
            }
        }

        impl std::fmt::Display for $t {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}

mod adam;
pub mod augment;
pub mod bundled;
pub mod checkpoint;
pub mod checks;
pub mod compute;
pub mod config;
pub mod consensus;
mod error;
pub mod gate;
pub mod model;
mod refiner;
pub mod resnet;
pub mod tensors;
pub mod train;
pub mod turns;

pub use adam::Adam;
pub use augment::AugmentConfig;
pub use checkpoint::{CheckpointMeta, Precision, TrainingInfo};
pub use compute::ComputePrecision;
pub use config::{Channels, Initialiser, ModelConfig, Normalisation, Offsets};
pub use consensus::{Consensus, ConsensusConfig, ConsensusMode, ConsensusReport};
pub use error::{RefineError, Result};
pub use gate::{GateConfig, GateMode, GateReport};
pub use model::RefinerNet;
pub use refiner::{DEFAULT_PASSES, DOF_PROBES, Gated, LaterPass, MAX_PASSES, Refined, Refiner};
pub use tch;
pub use tensors::{PreparedInput, RefineInput};

/// Sets libtorch's intra-op thread count to the machine's cores (call before any tensor work; the
/// default can oversubscribe a small machine).
pub fn set_threads_from_cores() -> usize {
    let n = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    tch::set_num_threads(n as i32);
    n
}

/// The model shipped with TerraMesh (`crates/refine/models/refiner.{safetensors,json}`, compiled in; see
/// docs/MODEL.md and [`bundled`]), as a checkpoint stem.
pub use bundled::bundled_model;
