//! The message types: standard ROS 2 ones where they fit, and the project's own `bilat_msgs`.
//!
//! Field names are exactly those of the `.msg` files in `schemas/msg/<pkg>/<Type>.msg`, which are
//! compiled in ([`DEFINITIONS`]) and are the single source of truth for the `ros2msg` schema text
//! written into MCAP ([`RosMessage::schema_text`]). A test decodes the bytes of every type with a
//! decoder driven only by that text ([`crate::dynamic`]), so the two cannot drift apart.
//!
//! Units in joint states follow DESIGN.md: `position` = angle θ \[rad\], `velocity` = θ̇ \[rad/s\],
//! `effort` = torque τ \[N·m\].

use std::sync::LazyLock;

use serde::{Deserialize, Serialize};

use crate::cdr::RosMessage;
use crate::dynamic;

/// The compiled-in `.msg` files: (`pkg/Type`, file text).
pub const DEFINITIONS: &[(&str, &str)] = &[
    (
        "builtin_interfaces/Time",
        include_str!("../msg/builtin_interfaces/Time.msg"),
    ),
    (
        "std_msgs/Header",
        include_str!("../msg/std_msgs/Header.msg"),
    ),
    (
        "std_msgs/String",
        include_str!("../msg/std_msgs/String.msg"),
    ),
    (
        "sensor_msgs/JointState",
        include_str!("../msg/sensor_msgs/JointState.msg"),
    ),
    (
        "sensor_msgs/Image",
        include_str!("../msg/sensor_msgs/Image.msg"),
    ),
    (
        "bilat_msgs/EpisodeMeta",
        include_str!("../msg/bilat_msgs/EpisodeMeta.msg"),
    ),
    (
        "bilat_msgs/Observation",
        include_str!("../msg/bilat_msgs/Observation.msg"),
    ),
    (
        "bilat_msgs/ActionChunk",
        include_str!("../msg/bilat_msgs/ActionChunk.msg"),
    ),
    (
        "bilat_msgs/EdgeStatus",
        include_str!("../msg/bilat_msgs/EdgeStatus.msg"),
    ),
];

/// The `.msg` text of a compiled-in type, by `pkg/Type` or `pkg/msg/Type`.
pub fn definition(type_name: &str) -> Option<&'static str> {
    let short = dynamic::normalize_type_name(type_name);
    DEFINITIONS
        .iter()
        .find(|(name, _)| *name == short)
        .map(|(_, text)| *text)
}

macro_rules! ros_message {
    ($ty:ty, $name:literal) => {
        impl RosMessage for $ty {
            const TYPE_NAME: &'static str = $name;

            fn schema_text() -> &'static str {
                static TEXT: LazyLock<String> = LazyLock::new(|| {
                    dynamic::full_text($name, definition)
                        .expect("the compiled-in .msg files resolve (checked by the tests)")
                });
                &TEXT
            }
        }
    };
}

const NANOS_PER_SEC: u64 = 1_000_000_000;

/// `builtin_interfaces/msg/Time`: a point in time, `sec` + `nanosec` · 1e-9 seconds.
///
/// Bi-LAT stamps with simulation time from the episode start (or wall time for real robots).
/// `nanosec` is in `[0, 1e9)`; -1.7 s is `{ sec: -2, nanosec: 300_000_000 }`.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, Default,
)]
pub struct Time {
    /// Whole seconds \[s\].
    pub sec: i32,
    /// Nanoseconds to add to `sec` \[ns\], in `[0, 1e9)`.
    pub nanosec: u32,
}

impl Time {
    /// From nanoseconds since the epoch; saturates at `i32::MAX` seconds.
    pub fn from_nanos(ns: u64) -> Self {
        let sec = ns / NANOS_PER_SEC;
        if sec > i32::MAX as u64 {
            return Self {
                sec: i32::MAX,
                nanosec: (NANOS_PER_SEC - 1) as u32,
            };
        }
        Self {
            sec: sec as i32,
            nanosec: (ns % NANOS_PER_SEC) as u32,
        }
    }

    /// Nanoseconds since the epoch; a time before the epoch saturates to 0.
    pub fn as_nanos(&self) -> u64 {
        if self.sec < 0 {
            return 0;
        }
        (self.sec as u64 * NANOS_PER_SEC).saturating_add(u64::from(self.nanosec))
    }

    /// From seconds, rounded to the nearest nanosecond; may be negative. Saturates at the `i32`
    /// seconds range; NaN gives zero.
    pub fn from_secs_f64(s: f64) -> Self {
        // f64 -> i128 casts saturate and map NaN to 0.
        let ns = (s * NANOS_PER_SEC as f64).round() as i128;
        let sec = ns.div_euclid(i128::from(NANOS_PER_SEC));
        let nanosec = ns.rem_euclid(i128::from(NANOS_PER_SEC));
        if sec > i128::from(i32::MAX) {
            Self {
                sec: i32::MAX,
                nanosec: (NANOS_PER_SEC - 1) as u32,
            }
        } else if sec < i128::from(i32::MIN) {
            Self {
                sec: i32::MIN,
                nanosec: 0,
            }
        } else {
            Self {
                sec: sec as i32,
                nanosec: nanosec as u32,
            }
        }
    }

    /// Seconds as `f64` (exact to about 0.2 µs over 30 years).
    pub fn as_secs_f64(&self) -> f64 {
        f64::from(self.sec) + f64::from(self.nanosec) * 1e-9
    }
}

/// `std_msgs/msg/Header`: a timestamp and a coordinate frame.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct Header {
    /// Acquisition time of the data.
    pub stamp: Time,
    /// Coordinate frame (or, for joint states, the arm role such as "follower").
    pub frame_id: String,
}

/// `sensor_msgs/msg/JointState`: θ, θ̇, τ of a set of joints at one instant.
///
/// In Bi-LAT: `position` = angle θ \[rad\], `velocity` = θ̇ \[rad/s\], `effort` = torque τ \[N·m\], all
/// of the same length as `name`, in robot-spec order ([`crate::robot::RobotSpec::joint_names`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct JointState {
    /// Stamp of the sample; `frame_id` is unused by ROS for joint states.
    pub header: Header,
    /// Joint names.
    pub name: Vec<String>,
    /// Joint angles θ \[rad\].
    pub position: Vec<f64>,
    /// Joint velocities θ̇ \[rad/s\].
    pub velocity: Vec<f64>,
    /// Joint torques τ \[N·m\].
    pub effort: Vec<f64>,
}

/// `sensor_msgs/msg/Image`: an uncompressed image; Bi-LAT cameras send `rgb8`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct Image {
    /// Acquisition time; `frame_id` is the camera name.
    pub header: Header,
    /// Number of rows \[px\].
    pub height: u32,
    /// Number of columns \[px\].
    pub width: u32,
    /// Pixel encoding, e.g. `rgb8`.
    pub encoding: String,
    /// 1 if multi-byte pixel values are big-endian, else 0.
    pub is_bigendian: u8,
    /// Length of one row \[bytes\], `width * 3` for `rgb8`.
    pub step: u32,
    /// Pixel data, `step * height` bytes, row-major from the top-left corner.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `std_msgs/msg/String`: the instruction stream carries one of these.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct StringMsg {
    /// The text, UTF-8.
    pub data: String,
}

impl From<&str> for StringMsg {
    fn from(data: &str) -> Self {
        Self {
            data: data.to_owned(),
        }
    }
}

/// [`EpisodeMeta::mode`] of a teleoperated demonstration (`bilat-edge collect`).
pub const MODE_TELEOP: &str = "teleop";
/// [`EpisodeMeta::mode`] of a policy's trial (`bilat-edge run`).
pub const MODE_AUTONOMOUS: &str = "autonomous";
/// [`EpisodeMeta::mode`] of a demonstration the operator finished from a state a policy
/// reached (`bilat-edge run --takeover-after`).
pub const MODE_TAKEOVER: &str = "takeover";

/// `bilat_msgs/msg/EpisodeMeta`: what an episode was and how it ended. See
/// `schemas/msg/bilat_msgs/EpisodeMeta.msg` for each field's meaning and unit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct EpisodeMeta {
    /// [`crate::SCHEMA_VERSION`] of the writer.
    pub schema_version: String,
    /// Task name, e.g. "cup_stacking".
    pub task: String,
    /// Robot model, e.g. "open_manipulator_x".
    pub robot_model: String,
    /// Robot (cell) id of the key expressions.
    pub robot_id: String,
    /// Natural-language instruction.
    pub instruction: String,
    /// How the episode was driven: [`MODE_TELEOP`], [`MODE_AUTONOMOUS`] or [`MODE_TAKEOVER`].
    pub mode: String,
    /// Simulation and operator seed.
    pub seed: u64,
    /// False in the first copy written at episode start, true in the final one.
    pub finished: bool,
    /// Joint stream rate \[Hz\].
    pub joint_rate_hz: f64,
    /// Camera stream rate \[Hz\].
    pub camera_rate_hz: f64,
    /// Camera names, as in the `/camera/<name>` topics.
    pub camera_names: Vec<String>,
    /// Image width \[px\].
    pub camera_width: u32,
    /// Image height \[px\].
    pub camera_height: u32,
    /// `serde_json` of [`crate::robot::RobotSpec`].
    pub robot_spec_json: String,
    /// Controller configuration as JSON.
    pub controller_config_json: String,
    /// Task stages in order.
    pub stage_names: Vec<String>,
    /// Whether each stage was reached.
    pub stage_reached: Vec<bool>,
    /// Time from episode start each stage was reached \[s\]; NaN when not reached.
    pub stage_time_s: Vec<f64>,
    /// Whether the task succeeded.
    pub success: bool,
    /// Episode duration \[s\].
    pub duration_s: f64,
    /// Time from episode start of the first grasp \[s\]; NaN when no grasp.
    pub grasp_start_s: f64,
    /// Time from episode start of the release \[s\]; NaN when no grasp.
    pub grasp_end_s: f64,
}

/// `bilat_msgs/msg/Observation`: what an edge sends its brain at the camera rate. See
/// `schemas/msg/bilat_msgs/Observation.msg`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Observation {
    /// Edge time of the observation; `frame_id` = robot id.
    pub header: Header,
    /// Counter of the edge's observations.
    pub seq: u64,
    /// Edge wall clock at put \[ns since the Unix epoch\].
    pub sent_wall_ns: u64,
    /// The instruction in force.
    pub instruction: String,
    /// Robot model.
    pub robot_model: String,
    /// Follower θ, θ̇, τ.
    pub follower: JointState,
    /// One image per camera, in robot-spec order.
    pub images: Vec<Image>,
}

/// `bilat_msgs/msg/ActionChunk`: the predicted leader trajectory answering one observation.
/// See `schemas/msg/bilat_msgs/ActionChunk.msg`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct ActionChunk {
    /// Stamp of the observation answered; `frame_id` = robot id.
    pub header: Header,
    /// `seq` of that observation.
    pub observation_seq: u64,
    /// `sent_wall_ns` of that observation.
    pub observation_sent_wall_ns: u64,
    /// Model identity.
    pub model_id: String,
    /// Time between actions \[s\].
    pub period_s: f64,
    /// Number of actions.
    pub steps: u32,
    /// Joint names in robot-spec order.
    pub joint_names: Vec<String>,
    /// Predicted leader θ \[rad\], steps × joints.
    pub angle: Vec<f64>,
    /// Predicted leader θ̇ \[rad/s\], steps × joints.
    pub velocity: Vec<f64>,
    /// Predicted leader τ \[N·m\], steps × joints.
    pub torque: Vec<f64>,
    /// Wait at the brain before the forward pass \[s\].
    pub queue_s: f64,
    /// Forward pass duration \[s\].
    pub model_s: f64,
    /// Robots in that forward pass.
    pub batch_size: u32,
}

/// `bilat_msgs/msg/EdgeStatus`: the autonomous controller's (watchdog's) state. See
/// `schemas/msg/bilat_msgs/EdgeStatus.msg`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct EdgeStatus {
    /// Edge time; `frame_id` = robot id.
    pub header: Header,
    /// "teleop", "autonomous" or "hold".
    pub mode: String,
    /// Why the edge holds (empty otherwise).
    pub reason: String,
    /// Chunks accepted so far.
    pub chunks_accepted: u64,
    /// Chunks rejected so far.
    pub chunks_rejected: u64,
    /// Why the last chunk was rejected.
    pub last_rejection: String,
    /// Round trip of the latest accepted chunk \[s\]; NaN before the first.
    pub last_round_trip_s: f64,
    /// Time spent in hold so far \[s\].
    pub hold_s: f64,
    /// Largest |commanded torque| / limit since the previous status.
    pub max_torque_ratio: f64,
}

ros_message!(Time, "builtin_interfaces/msg/Time");
ros_message!(Header, "std_msgs/msg/Header");
ros_message!(JointState, "sensor_msgs/msg/JointState");
ros_message!(Image, "sensor_msgs/msg/Image");
ros_message!(StringMsg, "std_msgs/msg/String");
ros_message!(EpisodeMeta, "bilat_msgs/msg/EpisodeMeta");
ros_message!(Observation, "bilat_msgs/msg/Observation");
ros_message!(ActionChunk, "bilat_msgs/msg/ActionChunk");
ros_message!(EdgeStatus, "bilat_msgs/msg/EdgeStatus");

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cdr::tests::{sample_episode_meta, sample_image, sample_joint_state};
    use crate::cdr::{decode, encode};
    use crate::dynamic::Schema;

    #[test]
    fn time_conversions() {
        assert_eq!(
            Time::from_nanos(1_500_000_123),
            Time {
                sec: 1,
                nanosec: 500_000_123
            }
        );
        assert_eq!(Time::from_nanos(1_500_000_123).as_nanos(), 1_500_000_123);
        assert_eq!(
            Time::from_secs_f64(-1.7),
            Time {
                sec: -2,
                nanosec: 300_000_000
            }
        );
        assert_eq!(
            Time::from_secs_f64(1.7),
            Time {
                sec: 1,
                nanosec: 700_000_000
            }
        );
        assert_eq!(Time::from_secs_f64(2.5).as_secs_f64(), 2.5);
        assert_eq!(Time::from_secs_f64(f64::NAN), Time::default());
        assert_eq!(Time::from_secs_f64(1e30).sec, i32::MAX);
        assert_eq!(Time::from_secs_f64(-1e30).sec, i32::MIN);
        assert_eq!(Time::from_nanos(u64::MAX).sec, i32::MAX);
        assert_eq!(
            Time {
                sec: -1,
                nanosec: 0
            }
            .as_nanos(),
            0
        );
        // 0.999_999_999_6 s rounds up into the next second, not to nanosec = 1e9.
        assert_eq!(
            Time::from_secs_f64(0.999_999_999_6),
            Time { sec: 1, nanosec: 0 }
        );
    }

    #[test]
    fn schema_texts_are_rosbag2_shaped() {
        let sep = "=".repeat(80);
        let expected = format!(
            "std_msgs/Header header\n\nstring[] name\nfloat64[] position\nfloat64[] velocity\n\
             float64[] effort\n\n{sep}\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\n\
             string frame_id\n\n{sep}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
        );
        assert_eq!(JointState::schema_text(), expected);
        assert_eq!(StringMsg::schema_text(), "string data\n");
        assert_eq!(Time::schema_text(), "int32 sec\nuint32 nanosec\n");
        assert!(
            EpisodeMeta::schema_text().starts_with("# Metadata of one Bi-LAT episode"),
            "{}",
            EpisodeMeta::schema_text()
        );
        assert!(!EpisodeMeta::schema_text().contains("MSG:"));
        assert_eq!(Image::schema_text().matches(&sep).count(), 2);
    }

    #[test]
    fn definitions_lookup() {
        assert_eq!(definition("std_msgs/msg/String"), Some("string data\n"));
        assert_eq!(definition("std_msgs/String"), Some("string data\n"));
        assert_eq!(definition("std_msgs/msg/Bool"), None);
    }

    /// Encodes `msg`, decodes the bytes with a decoder driven only by `M::schema_text()` and
    /// checks that every field name and value agrees with the Rust value.
    fn matches_its_msg_definition<M: RosMessage>(msg: &M) {
        let schema = Schema::parse(M::TYPE_NAME, M::schema_text()).unwrap();
        let bytes = encode(msg).unwrap();
        let dynamic = schema.decode(&bytes).unwrap();
        let from_rust = serde_json::to_value(msg).unwrap();
        assert_eq!(dynamic.to_json(), from_rust, "{}", M::TYPE_NAME);
        // And the field order of the definition is the order of the Rust struct: the dynamic
        // decoder's field names, in order, are the keys serde writes in order.
        let rust_keys: Vec<String> = serde_json::to_string(msg)
            .map(|s| top_level_keys(&s))
            .unwrap();
        let dyn_keys: Vec<String> = schema
            .root()
            .fields
            .iter()
            .map(|f| f.name.clone())
            .collect();
        assert_eq!(dyn_keys, rust_keys, "{}", M::TYPE_NAME);
    }

    /// The top-level keys of a JSON object text, in order of appearance.
    fn top_level_keys(json: &str) -> Vec<String> {
        // serde_json::Value sorts keys; read them in order with a streaming visitor instead.
        struct Keys(Vec<String>);
        impl<'de> serde::Deserialize<'de> for Keys {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                struct V;
                impl<'de> serde::de::Visitor<'de> for V {
                    type Value = Keys;
                    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                        f.write_str("an object")
                    }
                    fn visit_map<A: serde::de::MapAccess<'de>>(
                        self,
                        mut map: A,
                    ) -> Result<Keys, A::Error> {
                        let mut keys = Vec::new();
                        while let Some((k, _)) =
                            map.next_entry::<String, serde::de::IgnoredAny>()?
                        {
                            keys.push(k);
                        }
                        Ok(Keys(keys))
                    }
                }
                d.deserialize_map(V)
            }
        }
        serde_json::from_str::<Keys>(json).unwrap().0
    }

    #[test]
    fn every_type_matches_its_msg_definition() {
        matches_its_msg_definition(&Time {
            sec: -5,
            nanosec: 123,
        });
        matches_its_msg_definition(&Header {
            stamp: Time { sec: 1, nanosec: 2 },
            frame_id: "side".to_owned(),
        });
        matches_its_msg_definition(&sample_joint_state());
        matches_its_msg_definition(&sample_image());
        matches_its_msg_definition(&StringMsg::from("softly grasp the cup"));
        matches_its_msg_definition(&sample_episode_meta());
        matches_its_msg_definition(&EpisodeMeta::default());
        let obs = sample_observation();
        matches_its_msg_definition(&obs);
        matches_its_msg_definition(&sample_chunk());
        matches_its_msg_definition(&EdgeStatus {
            header: Header {
                stamp: Time { sec: 3, nanosec: 5 },
                frame_id: "cell-1".into(),
            },
            mode: "hold".into(),
            reason: "no chunk yet".into(),
            chunks_accepted: 7,
            chunks_rejected: 2,
            last_rejection: "NaN in torque".into(),
            last_round_trip_s: 0.004,
            hold_s: 0.25,
            max_torque_ratio: 0.5,
        });
    }

    fn sample_observation() -> Observation {
        Observation {
            header: Header {
                stamp: Time {
                    sec: 1,
                    nanosec: 10_000_000,
                },
                frame_id: "cell-1".into(),
            },
            seq: 101,
            sent_wall_ns: 1_700_000_000_123_456_789,
            instruction: "strongly grasp the cup".into(),
            robot_model: "open_manipulator_x".into(),
            follower: sample_joint_state(),
            images: vec![sample_image(), sample_image()],
        }
    }

    fn sample_chunk() -> ActionChunk {
        ActionChunk {
            header: Header {
                stamp: Time { sec: 2, nanosec: 0 },
                frame_id: "cell-1".into(),
            },
            observation_seq: 200,
            observation_sent_wall_ns: 99,
            model_id: "cup-hashed@0123abcd".into(),
            period_s: 0.01,
            steps: 2,
            joint_names: vec!["joint1".into(), "joint2".into()],
            angle: vec![0.1, 0.2, 0.3, 0.4],
            velocity: vec![0.0, -1.0, 1.0, 0.5],
            torque: vec![0.01, 0.02, -0.03, 0.04],
            queue_s: 0.001,
            model_s: 0.008,
            batch_size: 3,
        }
    }

    #[test]
    fn nested_messages_round_trip() {
        let obs = sample_observation();
        let back: Observation = decode(&encode(&obs).unwrap()).unwrap();
        assert_eq!(back, obs);
        let c = sample_chunk();
        let back: ActionChunk = decode(&encode(&c).unwrap()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn every_definition_parses_and_resolves() {
        for (name, _) in DEFINITIONS {
            let text = dynamic::full_text(name, definition).unwrap();
            Schema::parse(name, &text).unwrap();
        }
    }

    #[test]
    fn sample_decodes_through_typed_path() {
        let m = sample_episode_meta();
        let back: EpisodeMeta = decode(&encode(&m).unwrap()).unwrap();
        assert_eq!(back.stage_reached, m.stage_reached);
        assert!(back.grasp_end_s.is_nan());
    }
}
