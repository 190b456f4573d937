//! Zenoh key expressions and MCAP topics: the only place they are built and parsed.
//!
//! Shape (DESIGN.md §2): `bilat/<robot_id>/<stream>`, e.g. `bilat/cell-3/follower/joint_state`,
//! `bilat/cell-3/camera/overhead`; presence by liveliness tokens `bilat/<robot_id>/@edge` and
//! `bilat/@brain/<brain_id>`. An MCAP file holds one robot's episode, so its topics drop the
//! robot: `/follower/joint_state`, `/camera/overhead`, ….
//!
//! ```
//! use bilat_schemas::keys::{RobotId, Stream};
//!
//! let robot = RobotId::new("cell-3").unwrap();
//! let key = Stream::FollowerJointState.key(&robot);
//! assert_eq!(key, "bilat/cell-3/follower/joint_state");
//! assert_eq!(Stream::parse_key(&key), Some((robot, Stream::FollowerJointState)));
//! assert_eq!(Stream::Camera("overhead".into()).topic(), "/camera/overhead");
//! assert_eq!(Stream::ActionChunk.any_robot(), "bilat/*/action_chunk");
//! ```
//!
//! Note on Zenoh wildcards: chunks that start with `@` are *verbatim* in Zenoh, so `*` and `**`
//! never match them. [`ALL`] (`bilat/**`) therefore matches every data stream but not the
//! liveliness tokens; subscribe to [`ANY_EDGE_LIVELINESS`] / [`ANY_BRAIN_LIVELINESS`] for those.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::SchemaError;

/// First chunk of every Bi-LAT key expression.
pub const ROOT: &str = "bilat";

/// Every Bi-LAT data stream of every robot (not the `@` liveliness tokens, see the module docs).
pub const ALL: &str = "bilat/**";

/// Liveliness tokens of all edges: `bilat/*/@edge`.
pub const ANY_EDGE_LIVELINESS: &str = "bilat/*/@edge";

/// Liveliness tokens of all brains: `bilat/@brain/*`.
pub const ANY_BRAIN_LIVELINESS: &str = "bilat/@brain/*";

/// Checks that `value` is a single key chunk of `[A-Za-z0-9_-]`.
fn check_name(what: &'static str, value: &str) -> Result<(), SchemaError> {
    let reason = if value.is_empty() {
        "it is empty".to_owned()
    } else if let Some(c) = value
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '_' || *c == '-'))
    {
        format!("it contains {c:?}")
    } else {
        return Ok(());
    };
    Err(SchemaError::InvalidName {
        what,
        value: value.to_owned(),
        reason,
    })
}

/// A robot (cell) id: one key chunk of `[A-Za-z0-9_-]`, e.g. `cell-3`.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct RobotId(String);

impl RobotId {
    /// Validates `s`: non-empty, only ASCII letters, digits, `_` and `-`.
    pub fn new(s: &str) -> Result<Self, SchemaError> {
        check_name("robot id", s)?;
        Ok(Self(s.to_owned()))
    }

    /// The id as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for RobotId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for RobotId {
    type Err = SchemaError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::new(s)
    }
}

impl TryFrom<String> for RobotId {
    type Error = SchemaError;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        check_name("robot id", &s)?;
        Ok(Self(s))
    }
}

impl From<RobotId> for String {
    fn from(id: RobotId) -> Self {
        id.0
    }
}

impl AsRef<str> for RobotId {
    fn as_ref(&self) -> &str {
        &self.0
    }
}

/// One stream of a robot, with the message type it carries.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Stream {
    /// Leader joint states, `sensor_msgs/msg/JointState` (remote teleop).
    LeaderJointState,
    /// Follower joint states, `sensor_msgs/msg/JointState`.
    FollowerJointState,
    /// A camera, `sensor_msgs/msg/Image`. The name must be one key chunk of `[A-Za-z0-9_-]`
    /// (see [`Stream::camera`]); other names do not parse back.
    Camera(String),
    /// The instruction, `std_msgs/msg/String`.
    Instruction,
    /// Episode metadata, `bilat_msgs/msg/EpisodeMeta`.
    EpisodeMeta,
    /// Action chunks from the brain, `bilat_msgs/msg/ActionChunk`.
    ActionChunk,
    /// Observations for the brain (follower state + images + instruction),
    /// `bilat_msgs/msg/Observation`.
    Observation,
    /// The edge's autonomous-mode (watchdog) state, `bilat_msgs/msg/EdgeStatus`.
    Status,
}

impl Stream {
    /// A camera stream, with the name checked.
    pub fn camera(name: &str) -> Result<Self, SchemaError> {
        check_name("camera name", name)?;
        Ok(Self::Camera(name.to_owned()))
    }

    /// The stream's path below the robot: "leader/joint_state", "follower/joint_state",
    /// `camera/<name>`, "instruction", "episode/meta", "action_chunk", "observation", "status".
    pub fn path(&self) -> String {
        match self {
            Self::LeaderJointState => "leader/joint_state".to_owned(),
            Self::FollowerJointState => "follower/joint_state".to_owned(),
            Self::Camera(name) => format!("camera/{name}"),
            Self::Instruction => "instruction".to_owned(),
            Self::EpisodeMeta => "episode/meta".to_owned(),
            Self::ActionChunk => "action_chunk".to_owned(),
            Self::Observation => "observation".to_owned(),
            Self::Status => "status".to_owned(),
        }
    }

    /// The Zenoh key expression of this stream of `robot`: `bilat/<robot>/<path>`.
    pub fn key(&self, robot: &RobotId) -> String {
        format!("{ROOT}/{robot}/{}", self.path())
    }

    /// The MCAP topic: "/" + path.
    pub fn topic(&self) -> String {
        format!("/{}", self.path())
    }

    /// This stream of every robot: `bilat/*/<path>`.
    pub fn any_robot(&self) -> String {
        format!("{ROOT}/*/{}", self.path())
    }

    /// The stream of a path as [`Stream::path`] writes it.
    fn from_path(path: &str) -> Option<Self> {
        Some(match path {
            "leader/joint_state" => Self::LeaderJointState,
            "follower/joint_state" => Self::FollowerJointState,
            "instruction" => Self::Instruction,
            "episode/meta" => Self::EpisodeMeta,
            "action_chunk" => Self::ActionChunk,
            "observation" => Self::Observation,
            "status" => Self::Status,
            _ => {
                let name = path.strip_prefix("camera/")?;
                check_name("camera name", name).ok()?;
                Self::Camera(name.to_owned())
            }
        })
    }

    /// Parses a concrete key such as "bilat/cell-3/camera/overhead"; `None` for anything else
    /// (wildcards, liveliness tokens, foreign keys).
    pub fn parse_key(key: &str) -> Option<(RobotId, Stream)> {
        let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
        let (robot, path) = rest.split_once('/')?;
        let robot = RobotId::new(robot).ok()?;
        Some((robot, Self::from_path(path)?))
    }

    /// Parses an MCAP topic such as "/follower/joint_state".
    pub fn parse_topic(topic: &str) -> Option<Stream> {
        Self::from_path(topic.strip_prefix('/')?)
    }
}

impl fmt::Display for Stream {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.path())
    }
}

/// Liveliness token of a robot's edge process: `bilat/<robot>/@edge`.
pub fn edge_liveliness(robot: &RobotId) -> String {
    format!("{ROOT}/{robot}/@edge")
}

/// Liveliness token of a brain: `bilat/@brain/<id>`. `brain_id` should be one key chunk of
/// `[A-Za-z0-9_-]` (check with [`check_brain_id`]); it is inserted as given.
pub fn brain_liveliness(brain_id: &str) -> String {
    format!("{ROOT}/@brain/{brain_id}")
}

/// Checks a brain id with the same rule as [`RobotId::new`].
pub fn check_brain_id(brain_id: &str) -> Result<(), SchemaError> {
    check_name("brain id", brain_id)
}

/// The robot of an edge liveliness token `bilat/<robot>/@edge`.
pub fn parse_edge_liveliness(key: &str) -> Option<RobotId> {
    let robot = key
        .strip_prefix(ROOT)?
        .strip_prefix('/')?
        .strip_suffix("/@edge")?;
    RobotId::new(robot).ok()
}

/// The brain id of a brain liveliness token `bilat/@brain/<id>`.
pub fn parse_brain_liveliness(key: &str) -> Option<String> {
    let id = key.strip_prefix(ROOT)?.strip_prefix("/@brain/")?;
    check_name("brain id", id).ok()?;
    Some(id.to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all_streams() -> Vec<Stream> {
        vec![
            Stream::LeaderJointState,
            Stream::FollowerJointState,
            Stream::Camera("overhead".to_owned()),
            Stream::Camera("left_gripper".to_owned()),
            Stream::Instruction,
            Stream::EpisodeMeta,
            Stream::ActionChunk,
            Stream::Observation,
            Stream::Status,
        ]
    }

    #[test]
    fn known_keys_and_topics() {
        let r = RobotId::new("cell-3").unwrap();
        assert_eq!(
            Stream::LeaderJointState.key(&r),
            "bilat/cell-3/leader/joint_state"
        );
        assert_eq!(
            Stream::FollowerJointState.key(&r),
            "bilat/cell-3/follower/joint_state"
        );
        assert_eq!(
            Stream::Camera("overhead".into()).key(&r),
            "bilat/cell-3/camera/overhead"
        );
        assert_eq!(Stream::Instruction.key(&r), "bilat/cell-3/instruction");
        assert_eq!(Stream::EpisodeMeta.key(&r), "bilat/cell-3/episode/meta");
        assert_eq!(Stream::ActionChunk.key(&r), "bilat/cell-3/action_chunk");
        assert_eq!(Stream::EpisodeMeta.topic(), "/episode/meta");
        assert_eq!(
            Stream::FollowerJointState.any_robot(),
            "bilat/*/follower/joint_state"
        );
        assert_eq!(edge_liveliness(&r), "bilat/cell-3/@edge");
        assert_eq!(brain_liveliness("b0"), "bilat/@brain/b0");
    }

    #[test]
    fn keys_and_topics_round_trip() {
        for id in ["cell-3", "A_9", "x"] {
            let r = RobotId::new(id).unwrap();
            for s in all_streams() {
                assert_eq!(Stream::parse_key(&s.key(&r)), Some((r.clone(), s.clone())));
                assert_eq!(Stream::parse_topic(&s.topic()), Some(s.clone()));
            }
            assert_eq!(parse_edge_liveliness(&edge_liveliness(&r)), Some(r.clone()));
        }
        assert_eq!(
            parse_brain_liveliness(&brain_liveliness("brain-1")).as_deref(),
            Some("brain-1")
        );
    }

    #[test]
    fn foreign_keys_do_not_parse() {
        for key in [
            "",
            "bilat",
            "bilat/",
            "bilat/cell-3",
            "bilat/cell-3/",
            "bilat/cell-3/unknown",
            "bilat/cell-3/camera/",
            "bilat/cell-3/camera/a/b",
            "bilat/*/instruction",
            "bilat/cell-3/@edge",
            "bilat/@brain/b0",
            "other/cell-3/instruction",
            "bilatx/cell-3/instruction",
            "bilat/cell 3/instruction",
        ] {
            assert_eq!(Stream::parse_key(key), None, "{key}");
        }
        assert_eq!(Stream::parse_topic("follower/joint_state"), None);
        assert_eq!(Stream::parse_topic("/camera/a b"), None);
        assert_eq!(parse_edge_liveliness("bilat/*/@edge"), None);
        assert_eq!(parse_brain_liveliness("bilat/@brain/*"), None);
    }

    #[test]
    fn invalid_robot_ids_say_what_is_allowed() {
        for bad in ["", "cell/3", "cell 3", "*", "@edge", "zelle-ü", "a.b"] {
            let e = RobotId::new(bad).unwrap_err().to_string();
            assert!(
                e.contains("use 1 or more characters from A-Z, a-z, 0-9, '_' and '-'"),
                "{e}"
            );
            assert!(e.starts_with("invalid robot id"), "{e}");
        }
        let e = RobotId::new("cell/3").unwrap_err().to_string();
        assert!(e.contains("it contains '/'"), "{e}");
        let e = RobotId::new("").unwrap_err().to_string();
        assert!(e.contains("it is empty"), "{e}");
        assert!(Stream::camera("a/b").is_err());
        assert!(check_brain_id("b 1").is_err());
    }

    #[test]
    fn robot_id_serde_validates() {
        let r: RobotId = serde_json::from_str("\"cell-3\"").unwrap();
        assert_eq!(r.as_str(), "cell-3");
        assert_eq!(serde_json::to_string(&r).unwrap(), "\"cell-3\"");
        let e = serde_json::from_str::<RobotId>("\"a/b\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("invalid robot id"), "{e}");
        assert_eq!("x-1".parse::<RobotId>().unwrap().to_string(), "x-1");
    }
}
