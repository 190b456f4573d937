//! The one error type of this crate.

use std::path::PathBuf;

/// Everything that can go wrong in `bilat-dashboards`; every message says what to change.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DashError {
    /// A schema-level error (decode, key, Zenoh session, MCAP read).
    #[error(transparent)]
    Schema(#[from] bilat_schemas::SchemaError),

    /// A file or folder could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },

    /// A recording has no finished episode metadata (not a Bi-LAT episode, or cut short).
    #[error("{} has no finished bilat_msgs/EpisodeMeta: not a complete Bi-LAT episode recording", .0.display())]
    NoEpisodeMeta(PathBuf),

    /// A folder holds no `*.mcap` files.
    #[error("no *.mcap recordings in {}", .0.display())]
    NoRecordings(PathBuf),

    /// A robot filter is not a valid glob.
    #[error("invalid --robots glob {pattern:?}: {reason}")]
    Glob {
        /// The pattern given.
        pattern: String,
        /// What is wrong with it.
        reason: String,
    },

    /// The Rerun SDK refused (sink could not be opened, viewer not found, ...).
    #[error("{what}: {reason}")]
    Rerun {
        /// What was being done.
        what: String,
        /// The SDK's message.
        reason: String,
    },

    /// An `.rrd` file could not be decoded.
    #[error("{} is not a readable Rerun .rrd file: {reason}", path.display())]
    Rrd {
        /// The file.
        path: PathBuf,
        /// What the decoder said.
        reason: String,
    },

    /// A PNG or JSON report file could not be written.
    #[error("cannot write {}: {reason}", path.display())]
    Png {
        /// The file.
        path: PathBuf,
        /// What the encoder said.
        reason: String,
    },

    /// A message decoded but its data cannot be shown (wrong sizes, unknown encoding).
    #[error("{0}")]
    BadData(String),

    /// Zenoh refused a subscription.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

impl DashError {
    /// A Rerun SDK error while doing `what`.
    pub fn rerun(what: impl Into<String>, e: impl std::fmt::Display) -> Self {
        Self::Rerun {
            what: what.into(),
            reason: e.to_string(),
        }
    }
}
