//! Errors of the refiner.

use std::path::PathBuf;

/// What can go wrong building, running, loading or training the refiner.
#[derive(Debug, thiserror::Error)]
pub enum RefineError {
    /// libtorch refused an operation (shape mismatch, device, out of memory).
    #[error(transparent)]
    Torch(#[from] tch::TchError),
    /// A file could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause (in the message, so not also a `source`: the CLI prints each cause once).
        error: std::io::Error,
    },
    /// A checkpoint's JSON config does not parse.
    #[error("{path}: not a TerraMesh refiner config: {error}")]
    Config {
        /// The file.
        path: PathBuf,
        /// The cause.
        error: serde_json::Error,
    },
    /// A checkpoint's weights do not fit the model its config describes.
    #[error("{path}: weights do not match the model: {what}")]
    Weights {
        /// The weights file.
        path: PathBuf,
        /// Which tensor and how.
        what: String,
    },
    /// A parameter is out of its range.
    #[error("{name} = {value}: {rule}")]
    BadParameter {
        /// The parameter.
        name: &'static str,
        /// Its value.
        value: String,
        /// The rule it breaks.
        rule: &'static str,
    },
    /// An input keyframe does not fit the model (vertex count, image size).
    #[error("input does not fit the model: {0}")]
    BadInput(String),
    /// A mesh stage produced a mesh the losses cannot score (non-finite vertices).
    #[error(transparent)]
    Loss(#[from] terramesh_loss::LossError),
    /// Rendering the initial mesh failed.
    #[error(transparent)]
    Render(#[from] terramesh_render::RenderError),
    /// The initialiser failed on a training keyframe.
    #[error(transparent)]
    Init(#[from] terramesh_init::InitError),
    /// Reading the dataset failed.
    #[error(transparent)]
    Data(#[from] terramesh_data::DataError),
    /// Building the grid or a mesh failed.
    #[error(transparent)]
    Mesh(#[from] terramesh_mesh::MeshError),
    /// The dataset has no keyframe to train or validate on.
    #[error("{0}: no keyframe with images, depth and {1}-point sparse depth")]
    EmptySplit(PathBuf, usize),
}

impl RefineError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), error: source }
    }

    pub(crate) fn bad(name: &'static str, value: impl std::fmt::Display, rule: &'static str) -> Self {
        Self::BadParameter { name, value: value.to_string(), rule }
    }
}

/// Result with [`RefineError`].
pub type Result<T, E = RefineError> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    /// What the CLI prints for an error (`{:#}`): its message and every `source()` after it.
    fn chain(e: &dyn std::error::Error) -> String {
        let mut text = e.to_string();
        let mut cause = e.source();
        while let Some(c) = cause {
            text.push_str(": ");
            text.push_str(&c.to_string());
            cause = c.source();
        }
        text
    }

    /// libtorch's errors reach the CLI through `RefineError::Torch`; each says its cause once.
    #[test]
    fn libtorch_errors_say_their_cause_once() {
        let io = std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "unexpected end of file");
        let cases: [(RefineError, &str); 3] = [
            (tch::TchError::Torch("shape '[2, 3]' is invalid".into()).into(), "shape '[2, 3]' is invalid"),
            (tch::TchError::Io(io).into(), "unexpected end of file"),
            (tch::TchError::FileFormat("no magic".into()).into(), "no magic"),
        ];
        for (e, cause) in cases {
            let text = chain(&e);
            assert_eq!(text.matches(cause).count(), 1, "{text}");
        }
        // Ours too: an I/O error keeps its cause in the message, not also in source().
        let e = RefineError::io("w.safetensors", std::io::Error::from(std::io::ErrorKind::NotFound));
        assert_eq!(chain(&e).matches("entity not found").count(), 1, "{}", chain(&e));
    }
}
