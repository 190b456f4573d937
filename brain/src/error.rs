//! The brain library's error type.

use std::path::PathBuf;

/// Everything that can go wrong in the brain library; messages say what to do.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BrainError {
    /// A recording, schema or message problem.
    #[error(transparent)]
    Schema(#[from] bilat_schemas::SchemaError),
    /// A tensor operation failed.
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
    /// Reading or writing a file failed.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said (part of the message, so not repeated as a cause).
        error: std::io::Error,
    },
    /// A dataset file or folder is unusable; the text names it.
    #[error("dataset: {0}")]
    Dataset(String),
    /// A configuration is invalid or contradicts itself.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A text encoder could not be loaded or run; the text says where it looked.
    #[error("text encoder: {0}")]
    Encoder(String),
    /// A checkpoint is missing, damaged, or does not match what it is loaded for.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// A child process (`bilat-edge`, `bilat-brain serve`, `bilat-dash`) could not be started
    /// or failed; the text names it and quotes its log.
    #[error("{0}")]
    Process(String),
    /// Stopped by Ctrl-C or SIGTERM.
    #[error("interrupted (Ctrl-C or SIGTERM); child processes were stopped")]
    Interrupted,
}
