//! One keyframe's reconstruction by any TerraMesh method (SD-tri, the fast initialiser and its presets,
//! the learned refiner on top of it) and a sequence's mapping (every keyframe reconstructed, moved to the
//! world frame and fused into the global map in delivery order), exactly as the `terramesh` CLI, the
//! Python bindings and distributed tasks all run them, so that no front end writes the pipeline twice.
//! Every type here is `Send` (the refiner is shared behind a mutex, not an `Rc`), so a caller can run it
//! on another thread or with Python's GIL released.
//!
//! This crate parses no command line (clap stays in the binary), draws no progress bar (callers get a
//! [`MapProgress`] callback), writes no output folder and knows nothing of any distributed engine.

mod error;
mod method;
mod model;
mod reconstruct;
mod sequence;

pub use error::{PipelineError, Result};
pub use method::{DataLossKind, InitOptions, Method, measurement_mask, measurements};
pub use model::{DeviceChoice, ModelSource, SharedRefiner, check_model_file, default_method};
pub use reconstruct::{KeyframeDecision, Reconstruction, Reconstructor, RefinerDecision, RefinerSummary};
pub use sequence::{
    Keyframe, KeyframeOutcome, MapOptions, MapProgress, Mapped, Mapper, NoMapProgress, OpenedSequence, default_resolution,
    map_sequence, map_sequences, resolution_for,
};
