//! The one error type of the crate. Every failure a user can cause (a bad file, a wrong shape, no
//! adapter) is an `Error` whose message names the file / op / tensor and what was expected; nothing
//! user-reachable panics.

use std::fmt;
use std::path::Path;

/// What went wrong, with a message that names the file, tensor or op involved.
#[derive(Debug)]
pub enum Error {
    /// An OS-level I/O failure on `path`.
    Io {
        path: String,
        source: std::io::Error,
    },
    /// A file that exists but is malformed or does not match what was expected
    /// (checkpoint, mesh, image, contact file, JSON config ...).
    Format { path: String, msg: String },
    /// Op inputs whose shapes do not fit together (names the op and the shapes).
    Shape { op: String, msg: String },
    /// No usable GPU adapter, or a device/buffer limit exceeded.
    Gpu(String),
    /// Bad command-line usage.
    Usage(String),
    /// Anything else (an invalid parameter value, an unsupported configuration).
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().display().to_string(),
            source,
        }
    }
    pub fn format(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Format {
            path: path.as_ref().display().to_string(),
            msg: msg.into(),
        }
    }
    pub fn shape(op: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Shape {
            op: op.into(),
            msg: msg.into(),
        }
    }
    pub fn invalid(msg: impl Into<String>) -> Self {
        Error::Invalid(msg.into())
    }
    pub fn usage(msg: impl Into<String>) -> Self {
        Error::Usage(msg.into())
    }
    pub fn gpu(msg: impl Into<String>) -> Self {
        Error::Gpu(msg.into())
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Io { path, source } => write!(f, "{path}: {source}"),
            Error::Format { path, msg } => write!(f, "{path}: {msg}"),
            Error::Shape { op, msg } => write!(f, "{op}: shape mismatch: {msg}"),
            Error::Gpu(m) => write!(f, "gpu: {m}"),
            Error::Usage(m) => write!(f, "usage: {m}"),
            Error::Invalid(m) => write!(f, "{m}"),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// Shorthand for a shape error: `shape_err!("matmul", "x {:?} vs w {:?}", a, b)`.
#[macro_export]
macro_rules! shape_err {
    ($op:expr, $($arg:tt)*) => { $crate::error::Error::shape($op, format!($($arg)*)) };
}
