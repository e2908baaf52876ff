//! Datasets for TerraMesh: reading and writing the published TerrainMesh_Data layout (RGB keyframes,
//! cameras, dense and sparse depth PNGs at a per-dataset depth scale), the exact Euclidean distance
//! transform used as the refiner's EDT input, and a generator of synthetic aerial datasets in that
//! layout: procedural worlds rendered along the paper's sweeping grid trajectories, with noisy sparse
//! depth from real structure from motion (COLMAP through pycolmap) and noiseless sparse depth at the
//! same pixels.
//!
//! This crate is not a training data loader (batching, augmentation and tensors belong to `refine`)
//! and knows nothing of libtorch; its only external program is the Python SfM script it ships.

pub mod align;
pub mod capture;
pub mod dsm;
pub mod edt;
mod error;
pub mod generate;
pub mod image_io;
pub mod layout;
pub mod noise;
pub mod preview;
pub mod render;
pub mod sfm;
pub mod sparse;
pub mod trajectory;
pub mod world;

pub use edt::{distance_transform, squared_distance_transform};
pub use error::{DataError, Result};
pub use generate::{GenConfig, GenReport, NoProgress, Preset, Progress, generate_dataset};
pub use image_io::{DepthImage, RgbImage, SparseDepth, SparsePoint};
pub use layout::{Dataset, SENSAT_DEPTH_SCALE, SPARSE_COUNTS, Sample, Sequence, WHU_DEPTH_SCALE};
