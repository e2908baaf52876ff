//! Datasets for TerraMesh: reading and writing the published TerrainMesh_Data layout (RGB keyframes,
//! cameras, dense depth and sparse-depth images as PNGs at a per-dataset depth scale), and the exact
//! Euclidean distance transform used as the refiner's EDT input.
//!
//! This crate is not a training data loader (batching, augmentation and tensors belong to `refine`),
//! knows nothing of libtorch, and does not generate data: the synthetic dataset generator is
//! `terramesh-synth`.

pub mod edt;
mod error;
pub mod image_io;
pub mod layout;

pub use edt::{distance_transform, squared_distance_transform};
pub use error::{DataError, Result};
pub use image_io::{DepthImage, RgbImage, SparseDepthImage, SparsePoint};
pub use layout::{Dataset, SENSAT_DEPTH_SCALE, SPARSE_COUNTS, Sample, Sequence, WHU_DEPTH_SCALE};
