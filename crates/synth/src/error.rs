//! Typed errors of the generator. Every variant that concerns a file names it; dataset IO errors come
//! from `terramesh-data` unchanged.

use std::path::PathBuf;

use terramesh_data::DataError;

/// Everything that can go wrong generating a dataset.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// Reading or writing the dataset layout failed.
    #[error(transparent)]
    Data(#[from] DataError),
    /// A file or folder could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause (in the message, so not also a `source`).
        error: std::io::Error,
    },
    /// An image could not be encoded or decoded in memory.
    #[error("{what}: cannot encode/decode image: {error}")]
    Image {
        /// What was being encoded.
        what: &'static str,
        /// The cause (in the message, so not also a `source`).
        error: image::ImageError,
    },
    /// A camera or pose from the mesh crate was rejected.
    #[error("{what}: {error}")]
    Mesh {
        /// Which camera, pose or mesh (or its file).
        what: PathBuf,
        /// The cause (in the message, so not also a `source`).
        error: terramesh_mesh::MeshError,
    },
    /// The renderer rejected a mesh or camera.
    #[error("rendering {what}: {message}")]
    Render {
        /// What was being rendered.
        what: String,
        /// The renderer's message.
        message: String,
    },
    /// A generator parameter outside its valid range.
    #[error("generator parameter `{name}` = {value}: {rule}")]
    BadParameter {
        /// Parameter name.
        name: &'static str,
        /// Its value, printed.
        value: String,
        /// The rule it breaks.
        rule: &'static str,
    },
    /// A JSON file (manifest, DSM metadata, SfM output) that cannot be parsed or written.
    #[error("{path}: JSON: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// Parser message.
        message: String,
    },
    /// The structure-from-motion helper could not be run at all (interpreter, pycolmap import).
    #[error("structure from motion with `{python}`: {message}")]
    Sfm {
        /// The Python interpreter used.
        python: String,
        /// What went wrong.
        message: String,
    },
}

impl SynthError {
    pub(crate) fn io(path: impl Into<PathBuf>, error: std::io::Error) -> Self {
        let path = path.into();
        if error.kind() == std::io::ErrorKind::NotFound {
            return Self::Data(DataError::Missing { path });
        }
        Self::Io { path, error }
    }

    pub(crate) fn json(path: impl Into<PathBuf>, message: impl ToString) -> Self {
        Self::Json { path: path.into(), message: message.to_string() }
    }

    pub(crate) fn bad_parameter(name: &'static str, value: impl ToString, rule: &'static str) -> Self {
        Self::BadParameter { name, value: value.to_string(), rule }
    }

    pub(crate) fn mesh(what: impl Into<PathBuf>, error: terramesh_mesh::MeshError) -> Self {
        Self::Mesh { what: what.into(), error }
    }
}

/// Result alias of this crate.
pub type Result<T, E = SynthError> = std::result::Result<T, E>;
