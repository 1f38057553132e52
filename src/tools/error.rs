//! The tools' error: what went wrong, with the file it concerns and its cause.

use std::path::{Path, PathBuf};

use crate::physics::PhysicsError;
use crate::run::checkpoint::CheckpointError;
use crate::run::probes::ProbeTableError;
use crate::run::{OutputError, RunError};

/// Why a tool could not do its work.
#[derive(Debug, thiserror::Error)]
pub enum ToolError {
    /// A file could not be read, made, written or renamed.
    #[error("{what} {}", path.display())]
    Io {
        /// What was being done (`reading`, `writing`, `creating`, `renaming to`).
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// What failed.
        #[source]
        source: std::io::Error,
    },
    /// An MCAP file could not be read or written.
    #[error("MCAP in {}", path.display())]
    Mcap {
        /// The file.
        path: PathBuf,
        /// What failed.
        #[source]
        source: mcap::McapError,
    },
    /// An input that is not what the tool takes (the message says what and where).
    #[error("{0}")]
    Invalid(String),
    /// A run the tool drove did not finish.
    #[error(transparent)]
    Run(#[from] RunError),
    /// A scene the tool built was refused or became unstable.
    #[error(transparent)]
    Physics(#[from] PhysicsError),
    /// An output could not be written.
    #[error(transparent)]
    Output(#[from] OutputError),
    /// A checkpoint could not be read.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// An input file could not be read or is larger than its kind can be.
    #[error(transparent)]
    File(#[from] crate::files::ReadError),
    /// A probe table could not be read.
    #[error(transparent)]
    Table(#[from] ProbeTableError),
    /// What the tool was doing when a cause below failed.
    #[error("{context}")]
    Context {
        /// What it was doing.
        context: String,
        /// Why it failed.
        #[source]
        source: Box<ToolError>,
    },
}

impl ToolError {
    /// An I/O error of `what` (`reading`, …) on `path`.
    pub fn io(what: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> ToolError {
        let path = path.to_path_buf();
        move |source| ToolError::Io { what, path, source }
    }

    /// An MCAP error on `path`.
    pub fn mcap(path: &Path) -> impl FnOnce(mcap::McapError) -> ToolError {
        let path = path.to_path_buf();
        move |source| ToolError::Mcap { path, source }
    }

    /// An input the tool does not take.
    pub fn invalid(message: impl Into<String>) -> ToolError {
        ToolError::Invalid(message.into())
    }

    /// This error as the cause of `context`.
    pub fn context(self, context: impl Into<String>) -> ToolError {
        ToolError::Context {
            context: context.into(),
            source: Box::new(self),
        }
    }
}

/// A tool's result.
pub type Result<T, E = ToolError> = std::result::Result<T, E>;

/// An error with its chain of causes, `: `-separated (as a log line or a diagnostics entry).
pub fn report(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        out.push_str(": ");
        out.push_str(&c.to_string());
        cause = c.source();
    }
    out
}
