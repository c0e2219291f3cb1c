//! The library's one error type. Every message says what went wrong and, where there is one,
//! what to do about it; paths are always named.

use std::path::PathBuf;

/// Result with the library's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in `aegis`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No Vulkan adapter at all.
    #[error("no Vulkan adapter found: install a driver, e.g. Mesa's lavapipe (Debian/Ubuntu: apt-get install mesa-vulkan-drivers; Debian 12 needs version 25 from bookworm-backports)")]
    NoAdapter,

    /// `--adapter` / `AEGIS_ADAPTER` matched nothing.
    #[error("no adapter matches {requested:?}; available adapters: {}", available.join(", "))]
    AdapterNotFound {
        /// What the user asked for.
        requested: String,
        /// Names of the adapters that exist.
        available: Vec<String>,
    },

    /// The device could not be created.
    #[error("could not open device on {adapter}: {message}")]
    DeviceRequest {
        /// Adapter name.
        adapter: String,
        /// wgpu's message.
        message: String,
    },

    /// A wgpu validation error (a bug in aegis or an input the kernels cannot take).
    #[error("GPU validation error in {context}: {message}")]
    Gpu {
        /// What aegis was doing.
        context: String,
        /// wgpu's message.
        message: String,
    },

    /// The device ran out of memory.
    #[error("GPU out of memory in {context}: use a smaller batch (--batch where the command takes one), fewer points per cloud, or another adapter (aegis devices)")]
    OutOfMemory {
        /// What aegis was doing.
        context: String,
    },

    /// The device was lost (driver reset, hang, or removal).
    #[error("GPU device lost ({message}): the driver reset or crashed; rerun, or pick another adapter with --adapter")]
    DeviceLost {
        /// wgpu's message.
        message: String,
    },

    /// A buffer or tensor exceeds what the device can hold or bind.
    #[error("{what} needs {bytes} bytes, over the device limit of {limit} bytes: {remedy}")]
    TooLarge {
        /// What is too large.
        what: String,
        /// Requested size.
        bytes: u64,
        /// The limit.
        limit: u64,
        /// What to do.
        remedy: String,
    },

    /// A file could not be read or written. The OS error is part of the message and not a
    /// `source()`, so that a report of the error chain (anyhow's `{:#}`) says it once.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        error: std::io::Error,
    },

    /// A PLY file that cannot be used.
    #[error("{}: {problem}", path.display())]
    Ply {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },

    /// A data set (ScanNetPR layout) that cannot be used.
    #[error("{}: {problem}", path.display())]
    Dataset {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },

    /// A checkpoint or weights file that does not fit the model.
    #[error("{}: {problem}", path.display())]
    Checkpoint {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },

    /// An argument or input that the operation cannot take.
    #[error("{0}")]
    Invalid(String),
}

impl Error {
    /// An [`Error::Io`] for `path`.
    pub fn io(path: impl Into<PathBuf>, error: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            error,
        }
    }

    /// An [`Error::Ply`] for `path`.
    pub fn ply(path: impl Into<PathBuf>, problem: impl Into<String>) -> Self {
        Error::Ply {
            path: path.into(),
            problem: problem.into(),
        }
    }

    /// An [`Error::Dataset`] for `path`.
    pub fn dataset(path: impl Into<PathBuf>, problem: impl Into<String>) -> Self {
        Error::Dataset {
            path: path.into(),
            problem: problem.into(),
        }
    }

    /// An [`Error::Checkpoint`] for `path`.
    pub fn checkpoint(path: impl Into<PathBuf>, problem: impl Into<String>) -> Self {
        Error::Checkpoint {
            path: path.into(),
            problem: problem.into(),
        }
    }
}
