//! Typed errors of the data crate. Every variant that concerns a file names it.

use std::path::PathBuf;

/// Everything that can go wrong reading or writing a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file that was asked for (by path or by the dataset layout) is not there.
    #[error("{path}: no such file or folder")]
    Missing {
        /// The file that was looked for.
        path: PathBuf,
    },
    /// A sequence folder that was asked for is not there.
    #[error("{path}: no such sequence folder")]
    NoSequence {
        /// The folder.
        path: PathBuf,
    },
    /// A folder is not a sequence of the dataset layout.
    #[error("{path}: not a sequence folder (it has no Images/)")]
    NotASequence {
        /// The folder.
        path: PathBuf,
    },
    /// A file or folder could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause (in the message, so not also a `source`).
        error: std::io::Error,
    },
    /// An image file could not be decoded or encoded.
    #[error("{path}: cannot decode/encode image: {error}")]
    Image {
        /// The file.
        path: PathBuf,
        /// The cause (in the message, so not also a `source`).
        error: image::ImageError,
    },
    /// An image file whose header declares no pixels, or more than [`crate::image_io::MAX_IMAGE_PIXELS`].
    #[error("{path}: image is {width} x {height} pixels; readers accept 1 to {max_pixels} pixels")]
    BadImageSize {
        /// The file.
        path: PathBuf,
        /// Width in its header.
        width: u32,
        /// Height in its header.
        height: u32,
        /// The limit.
        max_pixels: u64,
    },
    /// A depth or sparse-depth PNG that is not 16-bit single-channel.
    #[error("{path}: depth images must be 16-bit grey PNG, found {found}")]
    NotSixteenBitGrey {
        /// The file.
        path: PathBuf,
        /// What the file holds (colour type as the decoder reports it).
        found: String,
    },
    /// An image whose size does not match the camera (or another image of the frame).
    #[error("{path}: image is {got_w} x {got_h}, but the frame's camera is {want_w} x {want_h}")]
    SizeMismatch {
        /// The file.
        path: PathBuf,
        /// Width found.
        got_w: u32,
        /// Height found.
        got_h: u32,
        /// Width expected.
        want_w: u32,
        /// Height expected.
        want_h: u32,
    },
    /// A buffer whose length does not match its stated image size.
    #[error("{what}: buffer has {got} entries, but {width} x {height} needs {expected}")]
    BufferSize {
        /// Which buffer.
        what: &'static str,
        /// Image width.
        width: u32,
        /// Image height.
        height: u32,
        /// Entries needed.
        expected: usize,
        /// Entries given.
        got: usize,
    },
    /// A depth that cannot be stored as a 16-bit value at the dataset's scale.
    #[error("{path}: depth {depth_m} m at pixel {pixel} cannot be stored at scale {scale} (valid: (0.5/scale, 65535/scale] m, or 0 for none)")]
    DepthOutOfRange {
        /// The file being written (or `<memory>`).
        path: PathBuf,
        /// The offending depth (metres).
        depth_m: f64,
        /// Pixel index (row * width + col).
        pixel: usize,
        /// The depth scale (values per metre).
        scale: f64,
    },
    /// The depth scale must be finite and positive.
    #[error("depth scale must be finite and > 0 (values per metre), got {0}")]
    BadDepthScale(f64),
    /// A camera or pose from the mesh crate was rejected, with the file it came from.
    #[error("{path}: {error}")]
    Camera {
        /// The Cams file (or `<memory>`).
        path: PathBuf,
        /// The cause (in the message, so not also a `source`).
        error: terramesh_mesh::MeshError,
    },
    /// A malformed Cams file.
    #[error("{path}:{line}: {message}")]
    CamsParse {
        /// The Cams file.
        path: PathBuf,
        /// 1-based line number (0 when unknown).
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// A dataset folder that does not follow the layout.
    #[error("{path}: {message}")]
    Layout {
        /// The folder or file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// A parameter outside its valid range.
    #[error("parameter `{name}` = {value}: {rule}")]
    BadParameter {
        /// Parameter name.
        name: &'static str,
        /// Its value, printed.
        value: String,
        /// The rule it breaks.
        rule: &'static str,
    },
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>, error: std::io::Error) -> Self {
        let path = path.into();
        if error.kind() == std::io::ErrorKind::NotFound {
            return Self::Missing { path };
        }
        Self::Io { path, error }
    }

    pub(crate) fn bad_parameter(name: &'static str, value: impl ToString, rule: &'static str) -> Self {
        Self::BadParameter { name, value: value.to_string(), rule }
    }

    pub(crate) fn mesh(path: impl Into<PathBuf>, error: terramesh_mesh::MeshError) -> Self {
        // The mesh crate's IO and parse errors already carry the path; keep the missing-file case typed.
        match error {
            terramesh_mesh::MeshError::Io { path, error } => Self::io(path, error),
            terramesh_mesh::MeshError::Parse { path, line, message } => Self::CamsParse { path, line, message },
            error => Self::Camera { path: path.into(), error },
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;
