//! Synthetic aerial datasets for TerraMesh in the published TerrainMesh_Data layout: procedural worlds
//! (urban, suburban, rural and campus scenes: terrain with hills and slopes, buildings with parapeted
//! flat, gabled and hipped roofs and courtyards, trees of 5-25 m, cars, roads, ponds, lawns with
//! footpaths, car parks, plazas) rendered along the paper's sweeping grid trajectories, a drone
//! capture model (sensor noise, blur, vignetting, exposure, JPEG, photogrammetric holes), noisy sparse
//! depth from real structure from motion (COLMAP through pycolmap) with noiseless sparse depth at the
//! same pixels, presets (`tiny`, `small`, `paper`, `sensat`, `sensat-tiny`, `train-cpu`), contact sheets,
//! and the `terramesh-gen-dataset` binary.
//!
//! A user who only reads a dataset or trains the refiner needs `terramesh-data`, not this crate. It
//! knows nothing of libtorch; its only external program is the Python SfM script it ships.

pub mod capture;
pub mod dsm;
mod error;
pub mod generate;
pub mod noise;
pub mod preview;
pub mod realism;
pub mod render;
pub mod sfm;
pub mod sparse;
pub mod trajectory;
pub mod world;

pub use error::{Result, SynthError};
pub use generate::{GenConfig, GenReport, NoProgress, Preset, Progress, generate_dataset};
