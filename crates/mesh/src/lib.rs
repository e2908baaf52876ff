//! The geometric vocabulary of TerraMesh: the pinhole camera and its pixel-centre convention, rigid
//! poses, indexed triangle meshes, the regular grid mesh whose fixed topology every keyframe shares
//! (faces, edges, adjacency, uniform Laplacian, O(1) point location), and mesh file IO (OBJ, PLY, GLB).
//!
//! This crate is pure geometry and IO: it knows nothing of rendering, solvers (faer) or learning (tch).
//! Conventions (DESIGN.md): metres; camera frame x right, y down, z forward; pixel (row i, col j) has its
//! centre at (u, v) = (j + 0.5, i + 0.5); poses are named `a_from_b`.

mod camera;
mod error;
mod grid;
pub mod io;
mod pose;
pub mod similarity;
mod sparse;
mod trimesh;

pub use camera::{Camera, CamsFile};
pub use error::{MeshError, Result};
pub use glam;
pub use grid::{GRID_MARGIN_HIGH, GRID_MARGIN_LOW, GridLocation, GridMesh};
pub use pose::Pose;
pub use sparse::CsrMatrix;
pub use trimesh::{Aabb, TriMesh};
