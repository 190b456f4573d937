//! The one error type of this crate.

use std::path::PathBuf;

/// Everything that can go wrong in `bilat-schemas`.
///
/// Every message says what was being done and, where there is one, what to change. Bad bytes
/// from the network or a file always come back as [`SchemaError::Decode`], never as a panic.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SchemaError {
    /// A message could not be CDR-encoded.
    #[error("cannot encode {type_name} as CDR: {reason}")]
    Encode {
        /// ROS 2 type name, e.g. `sensor_msgs/msg/JointState`.
        type_name: String,
        /// What went wrong.
        reason: String,
    },

    /// Bytes could not be decoded as a message of the named type.
    #[error("cannot decode {type_name}: {reason}")]
    Decode {
        /// ROS 2 type name, e.g. `sensor_msgs/msg/JointState`.
        type_name: String,
        /// What was wrong with the bytes.
        reason: String,
    },

    /// A `ros2msg` definition text could not be parsed or resolved.
    #[error("invalid ros2msg definition of {type_name}: {reason}")]
    MsgDefinition {
        /// The type whose definition is wrong (or the root type of the schema text).
        type_name: String,
        /// What is wrong, with the line where it applies.
        reason: String,
    },

    /// A robot id (or another key-expression chunk) is not allowed.
    #[error(
        "invalid {what} {value:?}: {reason}; use 1 or more characters from A-Z, a-z, 0-9, '_' and '-'"
    )]
    InvalidName {
        /// What the name is for, e.g. "robot id" or "camera name".
        what: &'static str,
        /// The rejected value.
        value: String,
        /// Why it was rejected.
        reason: String,
    },

    /// A Zenoh config file could not be loaded.
    #[error("cannot load Zenoh config file {}: {reason}; check its path and JSON5 syntax", path.display())]
    ZenohConfig {
        /// The file given with `--zenoh-config`.
        path: PathBuf,
        /// Zenoh's reason.
        reason: String,
    },

    /// A `--connect`/`--listen` endpoint was rejected.
    #[error(
        "invalid Zenoh {what} endpoint {endpoint:?}: {reason}; endpoints look like tcp/10.0.0.2:7447"
    )]
    ZenohEndpoint {
        /// "connect" or "listen".
        what: &'static str,
        /// The rejected endpoint.
        endpoint: String,
        /// Zenoh's reason.
        reason: String,
    },

    /// Zenoh refused to open a session.
    #[error("cannot open Zenoh session: {reason}; check --connect/--listen or the config file")]
    ZenohOpen {
        /// What Zenoh said.
        reason: String,
    },

    /// A recording could not be opened or read.
    #[error("cannot read {}: {source} (does the file exist and is it readable?)", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },

    /// A file is not MCAP, or its records are damaged beyond the first one.
    #[error("MCAP: {0}")]
    Mcap(String),
}

impl SchemaError {
    /// A [`SchemaError::Decode`] for `type_name`.
    pub(crate) fn decode(type_name: &str, reason: impl Into<String>) -> Self {
        Self::Decode {
            type_name: type_name.to_owned(),
            reason: reason.into(),
        }
    }

    /// A [`SchemaError::MsgDefinition`] for `type_name`.
    pub(crate) fn definition(type_name: &str, reason: impl Into<String>) -> Self {
        Self::MsgDefinition {
            type_name: type_name.to_owned(),
            reason: reason.into(),
        }
    }
}
