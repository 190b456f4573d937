//! Reading episode recordings: every message of an MCAP file, in file order, tolerant of a
//! truncated tail (a crashed or killed writer loses at most its last chunk).
//!
//! ```no_run
//! use bilat_schemas::{cdr::decode, episode::read_messages, msg::JointState, SchemaError};
//! let mut n = 0;
//! read_messages::<SchemaError>(std::path::Path::new("episode.mcap"), |m| {
//!     if m.topic == "/follower/joint_state" {
//!         let _js: JointState = decode(m.data)?;
//!         n += 1;
//!     }
//!     Ok(())
//! })?;
//! # Ok::<(), SchemaError>(())
//! ```

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::SchemaError;
use crate::cdr::decode;
use crate::keys::Stream;
use crate::msg::{EpisodeMeta, JointState};
use crate::robot::RobotSpec;

/// The `*.mcap` files of a folder, sorted by name, or `path` itself when it is a file (an
/// empty list when the folder holds none: callers say what to do about that in their words).
///
/// # Errors
/// The folder cannot be read (missing, not a folder, no permission).
pub fn mcap_files(path: &Path) -> std::io::Result<Vec<PathBuf>> {
    if path.is_file() {
        return Ok(vec![path.to_owned()]);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(path)?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    Ok(files)
}

/// The samples `(t, angle, torque)` inside `meta`'s grasp window, as `(angle, torque)`; none
/// when the episode had no grasp.
pub fn in_grasp_window(meta: &EpisodeMeta, samples: &[(f64, f64, f64)]) -> Vec<(f64, f64)> {
    if !(meta.grasp_start_s.is_finite() && meta.grasp_end_s.is_finite()) {
        return Vec::new();
    }
    samples
        .iter()
        .filter(|(t, _, _)| *t >= meta.grasp_start_s && *t <= meta.grasp_end_s)
        .map(|&(_, a, tq)| (a, tq))
        .collect()
}

/// `(angle [rad], torque [N·m])` samples of a gripper joint.
pub type GripSamples = Vec<(f64, f64)>;

/// A recording's final [`EpisodeMeta`] and its follower's gripper `(angle, torque)` samples
/// inside the grasp window, every gripper of the robot pooled (one on OpenManipulator-X, both
/// on ALPHA-α, in spec order): the grasp-phase samples of the force histograms and the
/// evaluation. `None` when the file has no finished `EpisodeMeta` (the writer died).
/// [`read_grasp_grippers`] keeps them apart.
///
/// # Errors
/// As [`read_grasp_grippers`].
pub fn read_grasp(path: &Path) -> Result<Option<(EpisodeMeta, GripSamples)>, SchemaError> {
    read_grasp_with(path, |_| {})
}

/// [`read_grasp`], handing every follower joint state to `on_follower` on the way (one pass
/// over the file for whatever else a caller wants of the follower, e.g. its arm path).
///
/// # Errors
/// As [`read_grasp_grippers`].
pub fn read_grasp_with(
    path: &Path,
    on_follower: impl FnMut(&JointState),
) -> Result<Option<(EpisodeMeta, GripSamples)>, SchemaError> {
    Ok(
        read_grasp_grippers_with(path, on_follower)?.map(|(meta, per)| {
            let pooled = per.into_iter().flat_map(|(_, s)| s).collect();
            (meta, pooled)
        }),
    )
}

/// Grasp-phase samples per gripper joint, with its name.
pub type NamedGrips = Vec<(String, GripSamples)>;

/// A recording's final [`EpisodeMeta`] and, for **every** gripper joint of its robot spec (in
/// spec order, e.g. `left_joint7` and `right_joint7` on ALPHA-α), the follower's `(angle,
/// torque)` samples inside the grasp window, with the joint names. `None` when the file has no
/// finished `EpisodeMeta`.
///
/// # Errors
/// The file cannot be read, a message does not decode, or the metadata's robot spec does not
/// parse.
pub fn read_grasp_grippers(path: &Path) -> Result<Option<(EpisodeMeta, NamedGrips)>, SchemaError> {
    read_grasp_grippers_with(path, |_| {})
}

/// [`read_grasp_grippers`], handing every follower joint state to `on_follower` on the way.
fn read_grasp_grippers_with(
    path: &Path,
    mut on_follower: impl FnMut(&JointState),
) -> Result<Option<(EpisodeMeta, NamedGrips)>, SchemaError> {
    let meta_topic = Stream::EpisodeMeta.topic();
    let follower_topic = Stream::FollowerJointState.topic();
    let mut meta: Option<EpisodeMeta> = None;
    let mut grippers: Vec<(String, usize)> = Vec::new();
    let mut samples: Vec<Vec<(f64, f64, f64)>> = Vec::new();
    read_messages::<SchemaError>(path, |m| {
        if m.topic == meta_topic {
            let me: EpisodeMeta = decode(m.data)?;
            if grippers.is_empty() {
                let spec: RobotSpec = serde_json::from_str(&me.robot_spec_json).map_err(|e| {
                    SchemaError::decode(
                        "bilat_msgs/msg/EpisodeMeta",
                        format!("robot_spec_json is not a robot spec: {e}"),
                    )
                })?;
                let names = spec.joint_names();
                grippers = spec
                    .gripper_indices()
                    .into_iter()
                    .map(|i| (names[i].clone(), i))
                    .collect();
                samples = vec![Vec::new(); grippers.len()];
            }
            meta = Some(me);
        } else if m.topic == follower_topic {
            let js: JointState = decode(m.data)?;
            on_follower(&js);
            let t = js.header.stamp.as_secs_f64();
            for (k, (_, i)) in grippers.iter().enumerate() {
                if let (Some(a), Some(tq)) = (js.position.get(*i), js.effort.get(*i)) {
                    samples[k].push((t, *a, *tq));
                }
            }
        }
        Ok(())
    })?;
    Ok(meta.filter(|m| m.finished).map(|m| {
        let per = grippers
            .iter()
            .zip(&samples)
            .map(|((name, _), s)| (name.clone(), in_grasp_window(&m, s)))
            .collect();
        (m, per)
    }))
}

/// One message as stored: borrowed from the reader, valid during the callback.
#[derive(Debug, Clone, Copy)]
pub struct RawMessage<'a> {
    /// Channel topic, e.g. `/follower/joint_state`.
    pub topic: &'a str,
    /// Schema name, e.g. `sensor_msgs/msg/JointState` (empty if the channel has none).
    pub schema_name: &'a str,
    /// Log time [ns] (sim time in our recordings).
    pub log_time_ns: u64,
    /// The message bytes (CDR with its encapsulation header in our recordings).
    pub data: &'a [u8],
}

/// What a linear read found besides the messages.
#[derive(Debug, Clone, Default)]
pub struct ReadOutcome {
    /// File size [bytes].
    pub file_size_bytes: u64,
    /// Messages passed to the callback.
    pub messages: u64,
    /// Whether the file ends with a footer (the writer finished it).
    pub finalised: bool,
    /// Why reading stopped early, if it did (crash, kill -9, copy cut short).
    pub truncated: Option<String>,
    /// Metadata records, in file order.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
}

/// Streams every message of an MCAP file, in file order, to `on_message`.
///
/// A file that ends early (no footer, a chunk cut short) is not an error: every complete record
/// before the damage is delivered and [`ReadOutcome::truncated`] says what stopped the read. A
/// file that is not MCAP at all, or cannot be read, is an error; so is an error returned by
/// `on_message`, which stops the read.
pub fn read_messages<E: From<SchemaError>>(
    path: &Path,
    mut on_message: impl FnMut(RawMessage<'_>) -> Result<(), E>,
) -> Result<ReadOutcome, E> {
    let read_error = |source| SchemaError::Read {
        path: path.to_owned(),
        source,
    };
    let mut file = File::open(path).map_err(read_error)?;
    let file_size_bytes = file.metadata().map_err(read_error)?.len();
    // No record can be longer than the file: a corrupt length then fails instead of allocating.
    let limit = usize::try_from(file_size_bytes).unwrap_or(usize::MAX);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default().with_record_length_limit(limit),
    );
    let mut schemas: HashMap<u16, String> = HashMap::new();
    let mut channels: HashMap<u16, (String, u16)> = HashMap::new();
    let mut out = ReadOutcome {
        file_size_bytes,
        ..ReadOutcome::default()
    };
    let mut records = 0u64;
    let stopped = loop {
        let Some(event) = reader.next_event() else {
            break None;
        };
        match event {
            Ok(LinearReadEvent::ReadRequest(n)) => {
                let got = read_some(&mut file, reader.insert(n)).map_err(read_error)?;
                reader.notify_read(got);
            }
            Ok(LinearReadEvent::Record { opcode, data }) => {
                records += 1;
                match mcap::parse_record(opcode, data) {
                    Ok(Record::Schema { header, .. }) => {
                        schemas.insert(header.id, header.name);
                    }
                    Ok(Record::Channel(c)) => {
                        channels.insert(c.id, (c.topic, c.schema_id));
                    }
                    Ok(Record::Message { header, data }) => {
                        let Some((topic, schema_id)) = channels.get(&header.channel_id) else {
                            break Some(format!(
                                "message on channel {} before its channel record",
                                header.channel_id
                            ));
                        };
                        let schema_name = schemas.get(schema_id).map_or("", String::as_str);
                        on_message(RawMessage {
                            topic,
                            schema_name,
                            log_time_ns: header.log_time,
                            data: &data,
                        })?;
                        out.messages += 1;
                    }
                    Ok(Record::Metadata(m)) => out.metadata.push((m.name, m.metadata)),
                    Ok(Record::Footer(_)) => out.finalised = true,
                    Ok(_) => {}
                    Err(e) => break Some(format!("a damaged record ({e})")),
                }
            }
            Err(e) => {
                if records == 0 {
                    return Err(SchemaError::Mcap(format!(
                        "{} is not a readable MCAP file: {e}",
                        path.display()
                    ))
                    .into());
                }
                break Some(match e {
                    mcap::McapError::UnexpectedEof => "the file ends inside a record".to_owned(),
                    mcap::McapError::UnexpectedEoc | mcap::McapError::BadChunkLength { .. } => {
                        "the file ends in an unfinished chunk".to_owned()
                    }
                    other => format!("a damaged record ({other})"),
                });
            }
        }
    };
    out.truncated = stopped.map(|why| {
        format!(
            "reading stopped after {} messages: {why}; {} (a crash or kill -9 loses the \
             last chunk, everything before it was read)",
            out.messages,
            if out.finalised {
                "the file has a footer"
            } else {
                "the file has no footer, so its writer did not finish"
            }
        )
    });
    Ok(out)
}

/// Reads until `buf` is full or the file ends; returns the bytes read (0 only at the end).
fn read_some(file: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    loop {
        match file.read(buf) {
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            other => return other,
        }
    }
}
