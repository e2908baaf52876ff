//! Real flights into TerraMesh: sparse reconstructions that users already have (COLMAP binary or text
//! models, OpenSfM / OpenDroneMap projects) read into one checked [`Reconstruction`], the COLMAP camera models drone pipelines produce
//! (projection, iterative undistortion, resampling to a pinhole camera at a working size), and the
//! conversion into the keyframes the mapping path consumes (image, camera, `world_from_camera`, sparse
//! depth), written in the TerrainMesh layout so that nothing of the mapping is done twice; and the
//! georeferencing of a flight: EXIF GPS, WGS 84 to UTM, the zone's EPSG code, and the robust
//! similarity that puts a reconstruction's camera centres onto their GPS positions.
//!
//! This crate reads and converts; it reconstructs nothing itself (structure from motion is COLMAP's,
//! which [`sfm`] drives through pycolmap in a Python subprocess), knows nothing of libtorch, and never panics on a malformed file: every bad input
//! is one [`IngestError`] naming the file and the rule it broke.

pub mod align;
mod camera_model;
pub mod colmap;
mod error;
pub mod flight;
pub mod georef;
pub mod gps;
pub mod keyframes;
pub mod opensfm;
mod reconstruction;
pub mod sfm;
pub mod utm;

pub use camera_model::CameraModel;
pub use error::{IngestError, Result};
pub use keyframes::{Keyframe, KeyframeOptions, Selection, keyframes, select_keyframes, write_sequence};
pub use reconstruction::{ModelCamera, ModelImage, Point2D, Point3D, Reconstruction};
pub use utm::UtmZone;
pub use georef::{Georeference, UtmFrame, georeference, georeference_in};
pub use gps::{GpsFix, read_gps};
pub use flight::{CrsChoice, FlightOptions, FlightReport, GeorefSidecar, Source, ingest_flight};
