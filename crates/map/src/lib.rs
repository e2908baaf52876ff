//! The global terrain map of TerraMesh: keyframe meshes (camera frame) moved to the world frame with
//! their `world_from_camera` poses and fused, as they arrive, into (1) the paper's merged mesh (its
//! Fig. 6: the concatenation of the local meshes) and (2) a height grid (DSM) held in tiles that are
//! allocated when a keyframe first touches them, so memory grows with the mapped area and not with the
//! number of keyframes. Each cell keeps a height and its variance, fused by either the reference rule (a
//! per-cell 1-D Kalman filter with range-dependent measurement variance and outlier gating, as robot
//! elevation mappers do) or ours (a weighted median of each cell's best views, weighted by range and by
//! where in the image the cell was seen, with a per-keyframe consistency gate). Exports: float32 GeoTIFF
//! DSM and variance (tiled, Deflate, GeoTIFF keys, GDAL nodata) with a JSON sidecar, the DSM as a
//! coloured GLB terrain mesh (glTF y-up), the merged mesh, an orthophoto and a hillshade PNG.
//!
//! This crate is not a reconstruction method (keyframe meshes come from `init` or `refine`), reads no
//! dataset (the caller feeds meshes, poses, cameras and images) and knows nothing of faer or tch.
//!
//! ```
//! use terramesh_map::{Map, MapConfig};
//! use terramesh_mesh::{Pose, TriMesh, glam::{DMat3, DVec3}};
//! // A 20 m square 100 m in front of a camera looking straight down from 100 m.
//! let mesh = TriMesh::new(
//!     vec![DVec3::new(-10.0, -10.0, 100.0), DVec3::new(10.0, -10.0, 100.0), DVec3::new(10.0, 10.0, 100.0), DVec3::new(-10.0, 10.0, 100.0)],
//!     vec![[0, 2, 1], [0, 3, 2]],
//! ).unwrap();
//! // Camera x east, y south, z down.
//! let down = DMat3::from_cols(DVec3::X, -DVec3::Y, -DVec3::Z);
//! let world_from_camera = Pose::new(down, DVec3::new(0.0, 0.0, 100.0)).unwrap();
//! let mut map = Map::new(MapConfig { resolution_m: 1.0, ..MapConfig::default() }).unwrap();
//! map.insert(&mesh, &world_from_camera).unwrap();
//! assert_eq!(map.height_at(0.5, 0.5), Some(0.0));
//! assert_eq!(map.dsm().unwrap().width, 20);
//! ```

mod error;
pub mod export;
pub mod fusion;
pub mod geotiff;
mod map;
mod raster;

pub use error::{MapError, Result};
pub use export::{DsmSidecar, ExportOptions, ExportReport, NoProgress, Progress, write_outputs};
pub use fusion::{Fusion, FusionParams, View};
pub use map::{GateSamples, InsertStats, Map, MapConfig, TILE_CELLS};
pub use raster::DsmRaster;
