//! The edge library's error type: one enum, each variant with a message a user can act on.

use std::path::PathBuf;

use bilat_schemas::SchemaError;

/// Everything that can go wrong in the edge library.
///
/// Messages name the file, key expression or setting involved and, where there is one, the
/// likely fix. The 1 kHz control loop never returns these upward: a fault there becomes a
/// decision (hold, damp, stop); these errors come from setup, recording and file tools.
#[derive(Debug, thiserror::Error)]
pub enum EdgeError {
    /// Creating or writing a file failed (recordings, reports).
    #[error("cannot write {}: {source} (is --out writable? is the disk full?)", path.display())]
    Io {
        /// The file being written.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
    /// The MCAP library rejected a write or a file is not MCAP; the text says which file and
    /// which step.
    #[error("MCAP: {0}")]
    Mcap(String),
    /// Encoding or decoding a message failed.
    #[error(transparent)]
    Schema(#[from] SchemaError),
    /// Opening a Zenoh session or declaring a publisher or subscriber failed.
    #[error("Zenoh: {0} (check --connect/--listen endpoints and the Zenoh config file)")]
    Zenoh(String),
    /// A configuration value is missing, out of range or contradicts another.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// The operator instruction is not one the simulated operator understands.
    #[error("instruction not understood: {0}")]
    Instruction(String),
    /// The simulation could not be built or stepped.
    #[error("simulation: {0}")]
    Sim(String),
    /// The recorder thread has stopped (after a write error, or after `finish`); nothing more
    /// is recorded.
    #[error("the recorder has stopped: {0}")]
    RecorderGone(String),
}
