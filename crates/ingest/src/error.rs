//! The one error type of the crate: each variant names the rule that was broken and the value that
//! broke it.

use std::path::{Path, PathBuf};

/// Result with [`IngestError`].
pub type Result<T, E = IngestError> = std::result::Result<T, E>;

/// What can go wrong reading a reconstruction or a flight.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// A file or folder could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The OS error.
        error: std::io::Error,
    },
    /// A model folder lacks one of its files.
    #[error("{dir}: not a COLMAP model, it has no {file} (.bin or .txt)")]
    MissingModelFile {
        /// The model folder.
        dir: PathBuf,
        /// The file stem, e.g. `points3D`.
        file: &'static str,
    },
    /// A binary file ended before its records did.
    #[error("{path}: truncated at byte {offset}, expected {what}")]
    Truncated {
        /// The file.
        path: PathBuf,
        /// Where it ended.
        offset: usize,
        /// What was being read.
        what: String,
    },
    /// A text or JSON record could not be parsed.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line (0 for JSON without line information).
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// A camera model outside the supported six.
    #[error("camera model {model} is not supported (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV or FULL_OPENCV)")]
    UnsupportedCameraModel {
        /// The model's name or id.
        model: String,
    },
    /// A camera with the wrong number of parameters.
    #[error("camera model {model} takes {expected} parameters, found {got}")]
    CameraParams {
        /// The model.
        model: String,
        /// What it takes.
        expected: usize,
        /// What was given.
        got: usize,
    },
    /// A camera parameter is NaN or infinite.
    #[error("camera model {model} has a parameter that is not a finite number")]
    CameraParamsNotFinite {
        /// The model.
        model: String,
    },
    /// A record refers to something the model does not have.
    #[error("{path}: {what} {id} refers to {target} {target_id}, which the model does not have")]
    DanglingReference {
        /// The file holding the record.
        path: PathBuf,
        /// The kind of record (`image`, `point`).
        what: &'static str,
        /// Its id.
        id: u64,
        /// The kind of thing referred to.
        target: &'static str,
        /// Its id.
        target_id: u64,
    },
    /// The model has no image with a pose.
    #[error("{path}: no registered images")]
    NoRegisteredImages {
        /// The model folder.
        path: PathBuf,
    },
    /// The registered images do not all have one size.
    #[error("images of mixed sizes: {first} is {first_w} x {first_h} but {other} is {other_w} x {other_h}; ingest one size at a time")]
    MixedImageSizes {
        /// The first image.
        first: String,
        /// Its width.
        first_w: u32,
        /// Its height.
        first_h: u32,
        /// An image of another size.
        other: String,
        /// Its width.
        other_w: u32,
        /// Its height.
        other_h: u32,
    },
    /// An image file does not have the size its camera says.
    #[error("{path}: image is {got_w} x {got_h}, its camera says {want_w} x {want_h}")]
    ImageSize {
        /// The file.
        path: PathBuf,
        /// Its width.
        got_w: u32,
        /// Its height.
        got_h: u32,
        /// The camera's width.
        want_w: u32,
        /// The camera's height.
        want_h: u32,
    },
    /// An image could not be decoded.
    #[error("{path}: cannot decode image: {message}")]
    Image {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// A parameter outside its range.
    #[error("{name} = {value}: {rule}")]
    BadParameter {
        /// The parameter.
        name: &'static str,
        /// Its value.
        value: String,
        /// The rule.
        rule: &'static str,
    },
    /// A geodetic coordinate outside what the UTM projection covers.
    #[error("latitude {lat_deg} deg, longitude {lon_deg} deg: {rule}")]
    BadCoordinate {
        /// Latitude, degrees.
        lat_deg: f64,
        /// Longitude, degrees.
        lon_deg: f64,
        /// The rule.
        rule: &'static str,
    },
    /// Too few or degenerate correspondences for an alignment.
    #[error("cannot align the reconstruction to GPS: {reason}")]
    Alignment {
        /// Why.
        reason: String,
    },
    /// Structure from motion (the pycolmap subprocess) failed.
    #[error("structure from motion: {message}")]
    Sfm {
        /// What failed.
        message: String,
    },
    /// An error of the dataset layout while writing the sequence.
    #[error(transparent)]
    Data(#[from] terramesh_data::DataError),
    /// An error of the geometry crate.
    #[error(transparent)]
    Mesh(#[from] terramesh_mesh::MeshError),
}

impl IngestError {
    /// An IO error at `path`.
    pub fn io(path: &Path, error: std::io::Error) -> Self {
        Self::Io { path: path.to_path_buf(), error }
    }

    /// A parse error at `path:line`.
    pub fn parse(path: &Path, line: usize, message: impl Into<String>) -> Self {
        Self::Parse { path: path.to_path_buf(), line, message: message.into() }
    }

    /// A parameter outside its range.
    pub fn bad_parameter(name: &'static str, value: impl std::fmt::Display, rule: &'static str) -> Self {
        Self::BadParameter { name, value: value.to_string(), rule }
    }
}
