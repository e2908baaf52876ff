//! Typed errors of the map crate; every variant names the rule that was broken and the value that broke it.

use std::path::PathBuf;

/// Everything that can go wrong building or exporting a map.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// A configuration value outside its valid range.
    #[error("map config `{name}` = {value}: {rule}")]
    BadConfig {
        /// The field.
        name: &'static str,
        /// Its value, as text.
        value: String,
        /// What it must satisfy.
        rule: &'static str,
    },
    /// A keyframe whose footprint on the grid is larger than [`crate::MapConfig::max_cells_per_frame`]
    /// (a mesh with a vertex far off, usually a broken reconstruction).
    #[error("keyframe footprint covers {cells} cells, more than max_cells_per_frame = {max}")]
    FrameTooLarge {
        /// Cells of the footprint's bounding box.
        cells: u64,
        /// The limit.
        max: u64,
    },
    /// An image that does not match the camera it is given with.
    #[error("image is {got_w} x {got_h} but the camera is {want_w} x {want_h}")]
    ImageSize {
        /// Image width.
        got_w: u32,
        /// Image height.
        got_h: u32,
        /// Camera width.
        want_w: u32,
        /// Camera height.
        want_h: u32,
    },
    /// More keyframes than a map's keys can number.
    #[error("{frames} keyframes: a map numbers at most 2^32 keyframes")]
    TooManyKeyframes {
        /// Keyframes fused.
        frames: usize,
    },
    /// Merging (or serialising) a map whose rule is sequential.
    #[error("a {fusion} map does not merge: only the robust rule is order-free")]
    NotMergeable {
        /// The rule.
        fusion: String,
    },
    /// Merging maps of different configurations.
    #[error("cannot merge maps of different configurations: {ours} vs {theirs}")]
    ConfigMismatch {
        /// This map's.
        ours: String,
        /// The other's.
        theirs: String,
    },
    /// Bytes that are not a map state written by [`crate::Map::to_bytes`].
    #[error("not a map state: at byte {at}: {rule}")]
    BadState {
        /// Where reading stopped.
        at: usize,
        /// What was wrong.
        rule: String,
    },
    /// Nothing has been fused yet, so there is no raster to export.
    #[error("the map is empty: no keyframe has covered any cell yet")]
    Empty,
    /// A mesh or file error from the mesh crate (invalid mesh, failed write).
    #[error(transparent)]
    Mesh(#[from] terramesh_mesh::MeshError),
    /// A file could not be written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause (in the message, so not also a `source`).
        error: std::io::Error,
    },
    /// A JSON sidecar could not be encoded.
    #[error("{path}: cannot encode JSON: {error}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The cause (in the message, so not also a `source`).
        error: serde_json::Error,
    },
}

impl MapError {
    pub(crate) fn bad_config(name: &'static str, value: impl std::fmt::Display, rule: &'static str) -> Self {
        Self::BadConfig { name, value: value.to_string(), rule }
    }

    pub(crate) fn bad_state(at: usize, rule: impl Into<String>) -> Self {
        Self::BadState { at, rule: rule.into() }
    }
}

/// `Result` with [`MapError`].
pub type Result<T, E = MapError> = std::result::Result<T, E>;
