//! Bi-LAT schemas: the messages every process exchanges, their bytes, their names on the
//! network and the robot specs.
//!
//! - [`msg`]: ROS 2 message types (`sensor_msgs/JointState`, `sensor_msgs/Image`,
//!   `std_msgs/String`, our `bilat_msgs/EpisodeMeta`), defined by the `.msg` files in
//!   `schemas/msg/`, which are also the schema text written into MCAP.
//! - [`cdr`]: ROS 2 CDR encoding — the same bytes travel on Zenoh and land in MCAP.
//! - [`dynamic`]: a `ros2msg` parser and a schema-driven CDR decoder (for tests and inspection).
//! - [`keys`]: the Zenoh key expressions (`bilat/<robot_id>/<stream>`) and MCAP topics; the
//!   only place they are built.
//! - [`robot`]: robot specs (arms, joints, limits, units).
//! - `net` (feature `net`): opening a Zenoh session the same way in every binary.
//!
//! ```
//! use bilat_schemas::cdr::{decode, encode, RosMessage};
//! use bilat_schemas::keys::{RobotId, Stream};
//! use bilat_schemas::msg::{Header, JointState, Time};
//!
//! let robot = RobotId::new("cell-3")?;
//! let state = JointState {
//!     header: Header { stamp: Time::from_secs_f64(0.001), frame_id: "follower".into() },
//!     name: vec!["joint1".into()],
//!     position: vec![0.5],  // angle θ [rad]
//!     velocity: vec![0.0],  // θ̇ [rad/s]
//!     effort: vec![0.02],   // torque τ [N·m]
//! };
//! let bytes = encode(&state)?; // publish on `key`, write to MCAP on `topic`
//! let key = Stream::FollowerJointState.key(&robot);
//! assert_eq!(key, "bilat/cell-3/follower/joint_state");
//! assert_eq!(Stream::FollowerJointState.topic(), "/follower/joint_state");
//! assert_eq!(JointState::TYPE_NAME, "sensor_msgs/msg/JointState");
//! assert_eq!(decode::<JointState>(&bytes)?, state);
//! # Ok::<(), bilat_schemas::SchemaError>(())
//! ```
#![warn(missing_docs)]
// Tests report failures by panicking; the library build (also linted) keeps `unwrap_used`.
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod cdr;
pub mod dynamic;
#[cfg(feature = "mcap")]
pub mod episode;
pub mod error;
pub mod keys;
pub mod msg;
#[cfg(feature = "net")]
pub mod net;
pub mod robot;

pub use error::SchemaError;

/// Version of the message schemas (`bilat_msgs` and the choice of standard types); written into
/// every episode's [`msg::EpisodeMeta::schema_version`].
pub const SCHEMA_VERSION: &str = "1";
