//! The crate's error type. Every variant names what was wrong (file, line, field, PSD) so the CLI
//! can print it and the service can turn it into an RFC 9457 problem body.

use thiserror::Error;

/// Errors raised while reading inputs or running the pipeline.
#[derive(Debug, Error)]
pub enum Error {
    /// Malformed input: `source` names the file or upload part, `location` the line/field/sample.
    #[error("{source_name}: {location}: {message}")]
    Input {
        source_name: String,
        location: String,
        message: String,
    },
    /// A PSD's calibration cannot be used (degenerate or non-finite pairs).
    #[error("calibration of PSD '{psd}': {message}")]
    Calibration { psd: String, message: String },
    /// The PSD data cannot determine the motion (for example no valid sample at all).
    #[error("motion: {0}")]
    Motion(String),
    /// Unsupported or corrupt image, or one over a limit.
    #[error("image {source_name}: {message}")]
    Image {
        source_name: String,
        message: String,
    },
    /// A numerical failure a solver detected (non-finite values, breakdown).
    #[error("numerics: {0}")]
    Numerics(String),
    /// The job was cancelled through its cancellation flag.
    #[error("cancelled")]
    Cancelled,
    /// A failure of the service or of talking to it that is not the input's fault: its
    /// database, its runtime, an HTTP request and its answer. `context` names what was being
    /// done, `message` what went wrong.
    #[error("{context}: {message}")]
    Service { context: String, message: String },
    #[error("{context}: {source}")]
    Io {
        context: String,
        #[source]
        source: std::io::Error,
    },
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// Shorthand for [`Error::Input`].
    pub fn input(
        source_name: impl Into<String>,
        location: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Error::Input {
            source_name: source_name.into(),
            location: location.into(),
            message: message.into(),
        }
    }

    /// Shorthand for [`Error::Service`]: `context` is what was being done, `failure` what went
    /// wrong (any error or message).
    pub fn service(context: impl Into<String>, failure: impl std::fmt::Display) -> Self {
        Error::Service {
            context: context.into(),
            message: failure.to_string(),
        }
    }

    /// Whether this is a write that failed for want of space (ENOSPC): the work may succeed
    /// once space is freed, so a service retries it rather than failing the job.
    pub fn is_storage_full(&self) -> bool {
        match self {
            Error::Io { source, .. } => {
                source.kind() == std::io::ErrorKind::StorageFull
                    || source.raw_os_error() == Some(libc::ENOSPC)
            }
            _ => false,
        }
    }

    /// Shorthand for [`Error::Io`] with the path or action that failed.
    pub fn io(context: impl Into<String>, source: std::io::Error) -> Self {
        Error::Io {
            context: context.into(),
            source,
        }
    }
}
