//! Typed errors of the pipeline; each message says its cause once (no `source()`), as the CLI prints them.

use std::path::PathBuf;

use terramesh_data::DataError;
use terramesh_init::InitError;
use terramesh_map::MapError;
use terramesh_mesh::MeshError;
use terramesh_refine::RefineError;

/// Everything that can go wrong reconstructing a keyframe or mapping a sequence.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// From the initialiser or SD-tri.
    #[error(transparent)]
    Init(#[from] InitError),
    /// From the refiner.
    #[error(transparent)]
    Refine(#[from] RefineError),
    /// From the map.
    #[error(transparent)]
    Map(#[from] MapError),
    /// From the dataset reader.
    #[error(transparent)]
    Data(#[from] DataError),
    /// From the mesh and camera types.
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// CUDA was asked for and libtorch sees none.
    #[error("--device cuda: libtorch sees no CUDA device")]
    NoCuda,
    /// A refiner checkpoint failed to load.
    #[error("loading the refiner model {}: {error}", path.display())]
    LoadModel {
        /// The checkpoint stem.
        path: PathBuf,
        /// Why.
        error: RefineError,
    },
    /// A checkpoint file named by the caller is not there.
    #[error("{}: no such refiner checkpoint file", path.display())]
    NoCheckpoint {
        /// The missing file.
        path: PathBuf,
    },
    /// [`crate::Method::Refine`] without a model.
    #[error("the refine method needs a loaded model")]
    NoModel,
    /// [`crate::Method::Refine`] without the keyframe's image.
    #[error("the refine method needs the keyframe's RGB image (--image)")]
    NoImage,
    /// A grid with fewer than two vertices per side.
    #[error("--grid must be at least 2, got {0}")]
    GridTooSmall(usize),
    /// A sequence without keyframes.
    #[error("{}: no keyframes (empty sequence)", images.display())]
    EmptySequence {
        /// Its `Images/` folder.
        images: PathBuf,
    },
    /// The sparse-depth folder asked for is not there.
    #[error("{}: no such folder (sparse depths with --points {points})", dir.display())]
    NoSparseFolder {
        /// The folder.
        dir: PathBuf,
        /// The `Pcds_N` count asked for.
        points: usize,
    },
    /// No keyframe of the sequence had enough sparse depths.
    #[error("{}: no keyframe had sparse depths to reconstruct", dir.display())]
    NothingToMap {
        /// The sparse-depth folder.
        dir: PathBuf,
    },
    /// A keyframe failed to reconstruct.
    #[error("reconstructing {}: {error}", path.display())]
    Reconstructing {
        /// Its sparse-depth file.
        path: PathBuf,
        /// Why.
        error: Box<PipelineError>,
    },
    /// A keyframe failed to fuse.
    #[error("fusing keyframe {}: {error}", path.display())]
    Fusing {
        /// Its camera file.
        path: PathBuf,
        /// Why.
        error: MapError,
    },
}

/// The pipeline's result type.
pub type Result<T, E = PipelineError> = std::result::Result<T, E>;
