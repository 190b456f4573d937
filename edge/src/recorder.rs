//! The tap: one MCAP file per episode, written on its own thread, with the same CDR bytes
//! published on Zenoh.
//!
//! The 1 kHz loop hands fixed-size samples ([`TapMsg`]) to a bounded queue through a [`Tap`];
//! the `bilat-recorder` thread encodes each message once (ROS 2 CDR, with the encapsulation
//! header), writes it to MCAP stamped with sim time, and, when a Zenoh session was given, puts the
//! same bytes on the stream's key expression (`bilat/<robot_id>/<stream>`). A recording is
//! therefore a faithful tap of the wire.
//!
//! Crash safety: chunks are closed every [`RecorderConfig::flush_every_messages`] messages, so
//! `kill -9` loses at most that many; a finished or dropped [`Recorder`] always writes the
//! summary and index. A write error (disk full) stops the thread; [`Tap::send`] then fails with
//! the path and [`Recorder::finish`] returns the error.
//!
//! ```no_run
//! use bilat_edge::recorder::{JointSample, Recorder, RecorderConfig, TapMsg};
//! use bilat_schemas::keys::RobotId;
//! use bilat_schemas::robot::RobotSpec;
//!
//! # fn main() -> Result<(), bilat_edge::EdgeError> {
//! let spec = RobotSpec::open_manipulator_x();
//! let cfg = RecorderConfig::new("episode.mcap".into(), RobotId::new("cell-1")?, spec);
//! let recorder = Recorder::start(cfg, None)?;
//! let tap = recorder.tap();
//! let sample = JointSample::from_slices(&[0.0; 5], &[0.0; 5], &[0.0; 5]);
//! tap.send(TapMsg::Joints { stamp_ns: 0, leader: sample, follower: sample })?;
//! let summary = recorder.finish()?;
//! println!("{} messages in {}", summary.messages, summary.path.display());
//! # Ok(())
//! # }
//! ```

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;

use bilat_schemas::cdr::{self, RosMessage};
use bilat_schemas::keys::{RobotId, Stream};
use bilat_schemas::msg::{
    ActionChunk, EdgeStatus, EpisodeMeta, Header, Image, JointState, Observation, StringMsg, Time,
};
use bilat_schemas::robot::RobotSpec;
use zenoh::Wait;

use crate::EdgeError;

/// Largest number of joints per role (leader or follower) a [`JointSample`] holds.
pub const MAX_JOINTS: usize = 16;

/// Default queue length between the control loop and the recorder thread, in messages.
pub const DEFAULT_QUEUE_CAPACITY: usize = 8192;
/// Default number of messages between chunk flushes (what a crash can lose at most).
pub const DEFAULT_FLUSH_EVERY_MESSAGES: usize = 500;
/// Default largest uncompressed chunk size [bytes].
pub const DEFAULT_CHUNK_SIZE_BYTES: u64 = 1 << 20;

/// Name of the MCAP metadata record that carries the final episode metadata as key/values.
pub const EPISODE_METADATA_NAME: &str = "bilat.episode";

/// Joint state of one role (all arms of the leader or of the follower) at one tick, in spec
/// joint order. Fixed size so that the control loop can send it without allocating.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointSample {
    /// Number of joints in use (the first `n` entries of each array).
    pub n: usize,
    /// θ [rad].
    pub angle: [f64; MAX_JOINTS],
    /// θ̇ [rad/s].
    pub velocity: [f64; MAX_JOINTS],
    /// τ [N·m].
    pub torque: [f64; MAX_JOINTS],
}

impl Default for JointSample {
    fn default() -> Self {
        Self {
            n: 0,
            angle: [0.0; MAX_JOINTS],
            velocity: [0.0; MAX_JOINTS],
            torque: [0.0; MAX_JOINTS],
        }
    }
}

impl JointSample {
    /// A sample from per-joint slices of equal length (at most [`MAX_JOINTS`]; longer input is
    /// cut to that).
    pub fn from_slices(angle: &[f64], velocity: &[f64], torque: &[f64]) -> Self {
        let n = angle
            .len()
            .min(velocity.len())
            .min(torque.len())
            .min(MAX_JOINTS);
        let mut s = Self {
            n,
            ..Self::default()
        };
        s.angle[..n].copy_from_slice(&angle[..n]);
        s.velocity[..n].copy_from_slice(&velocity[..n]);
        s.torque[..n].copy_from_slice(&torque[..n]);
        s
    }
}

/// What the control loop hands to the recorder.
///
/// Joint samples travel by value (about 800 bytes) so that the 1 kHz loop never allocates; the
/// queue's slots are allocated once, when the recorder starts.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // by value on purpose: no allocation per tick
pub enum TapMsg {
    /// Leader and follower joint states at one tick.
    Joints {
        /// Sim time [ns].
        stamp_ns: u64,
        /// Leader arm(s).
        leader: JointSample,
        /// Follower arm(s).
        follower: JointSample,
    },
    /// One camera frame.
    Image {
        /// Sim time [ns].
        stamp_ns: u64,
        /// Index into the robot spec's `cameras`.
        camera: usize,
        /// Width [px].
        width: u32,
        /// Height [px].
        height: u32,
        /// rgb8, row-major, `3 * width * height` bytes.
        rgb: Vec<u8>,
    },
    /// The operator's language instruction.
    Instruction {
        /// Sim time [ns].
        stamp_ns: u64,
        /// The instruction text.
        text: String,
    },
    /// An action chunk as received from the brain (CDR bytes, recorded as they came; MCAP
    /// only, never re-published). Autonomous recordings only.
    Chunk {
        /// Sim time of receipt [ns] (its header stamp is the observation it answers, so the
        /// latency is `stamp_ns − header.stamp`).
        stamp_ns: u64,
        /// The payload.
        bytes: Vec<u8>,
    },
    /// The autonomous controller's state (recorded and published). Autonomous recordings only.
    Status {
        /// Sim time [ns].
        stamp_ns: u64,
        /// The state.
        status: Box<EdgeStatus>,
    },
    /// Episode metadata: once at the start and once at the end with `finished = true` and the
    /// outcome; the final one is also written as the MCAP metadata record
    /// [`EPISODE_METADATA_NAME`].
    Meta {
        /// Sim time [ns].
        stamp_ns: u64,
        /// The metadata.
        meta: Box<EpisodeMeta>,
    },
}

/// Configuration of one recording.
#[derive(Debug, Clone)]
pub struct RecorderConfig {
    /// The MCAP file to create (overwritten if it exists).
    pub path: PathBuf,
    /// Robot id, used in the Zenoh key expressions.
    pub robot_id: RobotId,
    /// The robot: joint names and cameras.
    pub spec: RobotSpec,
    /// Queue length between the producers and the recorder thread [messages]; default 8192.
    pub queue_capacity: usize,
    /// Close the current chunk and flush the file every this many messages; bounds what a
    /// crash loses. Default 500.
    pub flush_every_messages: usize,
    /// Largest uncompressed chunk [bytes]; a chunk also closes when it reaches this. Default
    /// 1 MiB.
    pub chunk_size_bytes: u64,
    /// Autonomous mode: record `/action_chunk` and `/status` too, and publish an
    /// `Observation` (latest follower state + every camera's frame + the instruction) on
    /// Zenoh each time the last camera's frame of a tick arrives. Default false.
    pub autonomous: bool,
    /// Autonomous mode: publish the observation of every `observe_every`-th complete camera
    /// frame only (the first included); every frame is still recorded. Default 1.
    pub observe_every: u64,
}

impl RecorderConfig {
    /// A configuration with the default queue, flush cadence and chunk size.
    pub fn new(path: PathBuf, robot_id: RobotId, spec: RobotSpec) -> Self {
        Self {
            path,
            robot_id,
            spec,
            queue_capacity: DEFAULT_QUEUE_CAPACITY,
            flush_every_messages: DEFAULT_FLUSH_EVERY_MESSAGES,
            chunk_size_bytes: DEFAULT_CHUNK_SIZE_BYTES,
            autonomous: false,
            observe_every: 1,
        }
    }

    /// Rejects values that cannot work.
    pub fn validate(&self) -> Result<(), EdgeError> {
        if self.queue_capacity == 0 {
            return Err(EdgeError::Config(
                "recorder queue_capacity must be at least 1".into(),
            ));
        }
        if self.flush_every_messages == 0 {
            return Err(EdgeError::Config(
                "recorder flush_every_messages must be at least 1".into(),
            ));
        }
        if self.chunk_size_bytes == 0 {
            return Err(EdgeError::Config(
                "recorder chunk_size_bytes must be at least 1".into(),
            ));
        }
        let dof = self.spec.dof();
        if dof == 0 || dof > MAX_JOINTS {
            return Err(EdgeError::Config(format!(
                "robot {} has {dof} joints per role; the recorder supports 1 to {MAX_JOINTS}",
                self.spec.model
            )));
        }
        Ok(())
    }
}

/// What a finished recording holds.
#[derive(Debug, Clone)]
pub struct RecordingSummary {
    /// The MCAP file.
    pub path: PathBuf,
    /// Messages written.
    pub messages: u64,
    /// File size [bytes].
    pub bytes: u64,
    /// Messages per topic, in channel order.
    pub per_topic: Vec<(String, u64)>,
    /// Messages refused by [`Tap::try_send`] because the queue was full.
    pub dropped: u64,
    /// Zenoh puts that failed (recording went on).
    pub zenoh_errors: u64,
}

/// Queue item: a message, or the request to finish.
#[allow(clippy::large_enum_variant)] // see TapMsg
enum Envelope {
    Msg(TapMsg),
    Finish,
}

const STATE_RUNNING: u8 = 0;
const STATE_FINISHED: u8 = 1;
const STATE_FAILED: u8 = 2;

/// State shared by the taps and the recorder thread.
struct Shared {
    path: PathBuf,
    state: AtomicU8,
    failure: Mutex<Option<String>>,
    dropped: AtomicU64,
}

impl Shared {
    fn gone(&self) -> EdgeError {
        let failure = self
            .failure
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone();
        match failure {
            Some(why) => {
                EdgeError::RecorderGone(format!("writing {} failed: {why}", self.path.display()))
            }
            None => EdgeError::RecorderGone(format!(
                "the recording {} is finished",
                self.path.display()
            )),
        }
    }

    fn fail(&self, why: String) {
        *self.failure.lock().unwrap_or_else(PoisonError::into_inner) = Some(why);
        self.state.store(STATE_FAILED, Ordering::Release);
    }
}

/// A cheap, clonable handle for sending to the recorder.
#[derive(Clone)]
pub struct Tap {
    tx: SyncSender<Envelope>,
    shared: Arc<Shared>,
}

impl std::fmt::Debug for Tap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tap")
            .field("path", &self.shared.path)
            .field("dropped", &self.dropped())
            .finish_non_exhaustive()
    }
}

impl Tap {
    /// Queues a message, blocking while the queue is full (collection in sim time: the
    /// simulation waits for the disk). Fails once the recorder has stopped, naming the file
    /// and why.
    pub fn send(&self, m: TapMsg) -> Result<(), EdgeError> {
        if self.shared.state.load(Ordering::Acquire) != STATE_RUNNING {
            return Err(self.shared.gone());
        }
        self.tx
            .send(Envelope::Msg(m))
            .map_err(|_| self.shared.gone())
    }

    /// Queues a message if there is room, never blocking (real-time loops). Returns `false`
    /// and counts a drop when the queue is full or the recorder has stopped.
    pub fn try_send(&self, m: TapMsg) -> bool {
        if self.shared.state.load(Ordering::Acquire) == STATE_RUNNING {
            match self.tx.try_send(Envelope::Msg(m)) {
                Ok(()) => return true,
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {}
            }
        }
        self.shared.dropped.fetch_add(1, Ordering::Relaxed);
        false
    }

    /// [`Tap::send`] when `block` (a loop in sim time), else [`Tap::try_send`] (a real-time
    /// loop); a message either could not deliver is counted as dropped.
    pub fn put(&self, m: TapMsg, block: bool) -> bool {
        if !block {
            return self.try_send(m);
        }
        let ok = self.send(m).is_ok();
        if !ok {
            self.shared.dropped.fetch_add(1, Ordering::Relaxed);
        }
        ok
    }

    /// Messages refused by [`Tap::try_send`] so far.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// Whether the recorder is still accepting messages.
    pub fn is_running(&self) -> bool {
        self.shared.state.load(Ordering::Acquire) == STATE_RUNNING
    }
}

type ThreadResult = Result<RecordingSummary, EdgeError>;

/// The MCAP recorder: owns the writer thread. Finish it with [`Recorder::finish`]; dropping it
/// also finalises the file (errors are then only logged).
pub struct Recorder {
    tap: Tap,
    handle: Option<JoinHandle<ThreadResult>>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("path", &self.tap.shared.path)
            .finish_non_exhaustive()
    }
}

impl Recorder {
    /// Creates the file synchronously (an unwritable path is an error here, before any
    /// simulation runs), writes schemas and channels, declares the Zenoh publishers (once, with
    /// `CongestionControl::Drop` so a slow network never stalls recording, except for the
    /// episode metadata and instruction, a few messages per episode) and spawns the
    /// `bilat-recorder` thread.
    pub fn start(cfg: RecorderConfig, zenoh: Option<zenoh::Session>) -> Result<Self, EdgeError> {
        cfg.validate()?;
        let queue_capacity = cfg.queue_capacity;
        let path = cfg.path.clone();
        let sink = Sink::create(cfg, zenoh)?;
        let shared = Arc::new(Shared {
            path,
            state: AtomicU8::new(STATE_RUNNING),
            failure: Mutex::new(None),
            dropped: AtomicU64::new(0),
        });
        let (tx, rx) = sync_channel(queue_capacity);
        let thread_shared = Arc::clone(&shared);
        let handle = std::thread::Builder::new()
            .name("bilat-recorder".into())
            .spawn(move || run(sink, &rx, &thread_shared))
            .map_err(|e| {
                EdgeError::RecorderGone(format!("cannot start the recorder thread: {e}"))
            })?;
        Ok(Self {
            tap: Tap { tx, shared },
            handle: Some(handle),
        })
    }

    /// A sender handle; clone it freely.
    pub fn tap(&self) -> Tap {
        self.tap.clone()
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.tap.shared.path
    }

    /// Stops accepting messages, writes everything queued before this call, finalises the file
    /// (summary and index) and returns the counts, or the first write error.
    pub fn finish(mut self) -> Result<RecordingSummary, EdgeError> {
        self.stop()
    }

    fn stop(&mut self) -> ThreadResult {
        let Some(handle) = self.handle.take() else {
            return Err(self.tap.shared.gone());
        };
        // A failed thread has dropped its receiver; the send then fails and the join below
        // returns the error.
        let _ = self.tap.tx.send(Envelope::Finish);
        match handle.join() {
            Ok(result) => result,
            Err(_) => Err(EdgeError::RecorderGone(format!(
                "the recorder thread for {} panicked",
                self.tap.shared.path.display()
            ))),
        }
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if self.handle.is_some()
            && let Err(e) = self.stop()
        {
            tracing::error!("recorder dropped without finish: {e}");
        }
    }
}

/// How long the recorder thread sleeps when its queue is empty.
const POLL_INTERVAL: std::time::Duration = std::time::Duration::from_micros(500);

/// The recorder thread's loop.
fn run(mut sink: Sink, rx: &Receiver<Envelope>, shared: &Shared) -> ThreadResult {
    // Ends on the finish request, or when every sender is gone. An empty queue is polled
    // after a short sleep instead of a blocking `recv`: a parked receiver would make every
    // send from the control loop pay for a futex wake-up (measured: ~10 % of collection time).
    loop {
        match rx.try_recv() {
            Ok(Envelope::Msg(m)) => {
                if let Err(e) = sink.handle(m) {
                    shared.fail(e.to_string());
                    return Err(e);
                }
            }
            Ok(Envelope::Finish) | Err(std::sync::mpsc::TryRecvError::Disconnected) => break,
            Err(std::sync::mpsc::TryRecvError::Empty) => std::thread::sleep(POLL_INTERVAL),
        }
    }
    shared.state.store(STATE_FINISHED, Ordering::Release);
    // Whatever was queued before the finish request is written too.
    while let Ok(Envelope::Msg(m)) = rx.try_recv() {
        if let Err(e) = sink.handle(m) {
            shared.fail(e.to_string());
            return Err(e);
        }
    }
    match sink.finish(shared.dropped.load(Ordering::Relaxed)) {
        Ok(summary) => Ok(summary),
        Err(e) => {
            shared.fail(e.to_string());
            Err(e)
        }
    }
}

/// One channel: MCAP channel id, Zenoh publisher, count.
struct Slot {
    topic: String,
    channel_id: u16,
    publisher: Option<zenoh::pubsub::Publisher<'static>>,
    messages: u64,
}

const SLOT_LEADER: usize = 0;
const SLOT_FOLLOWER: usize = 1;
const SLOT_INSTRUCTION: usize = 2;
const SLOT_META: usize = 3;
const SLOT_FIRST_CAMERA: usize = 4;

/// Observation assembly (autonomous recordings).
struct Observer {
    publisher: Option<zenoh::pubsub::Publisher<'static>>,
    msg: Observation,
    /// Cameras filled for the current frame stamp.
    filled: usize,
    published: u64,
    /// Complete frames seen, and every how many one is published.
    frames: u64,
    every: u64,
}

/// The writer side, owned by the recorder thread.
struct Sink {
    path: PathBuf,
    mcap: mcap::Writer<BufWriter<File>>,
    slots: Vec<Slot>,
    camera_names: Vec<String>,
    /// Keeps the session alive for the publishers (they hold a weak reference).
    _session: Option<zenoh::Session>,
    flush_every: usize,
    since_flush: usize,
    sequence: u32,
    messages: u64,
    zenoh_errors: u64,
    /// Reused encode buffer.
    buf: Vec<u8>,
    /// Reused joint message: names are set once.
    joints: JointState,
    /// Reused image message.
    image: Image,
    /// Reused instruction message.
    text: StringMsg,
    /// Slots of `/action_chunk` and `/status` (autonomous recordings).
    chunk_slot: Option<usize>,
    status_slot: Option<usize>,
    observer: Option<Observer>,
}

fn mcap_error(path: &Path, what: &str, e: mcap::McapError) -> EdgeError {
    match e {
        mcap::McapError::Io(source) => EdgeError::Io {
            path: path.to_owned(),
            source,
        },
        other => EdgeError::Mcap(format!("{what} {}: {other}", path.display())),
    }
}

impl Sink {
    fn create(cfg: RecorderConfig, session: Option<zenoh::Session>) -> Result<Self, EdgeError> {
        let path = cfg.path;
        let file = File::create(&path).map_err(|source| EdgeError::Io {
            path: path.clone(),
            source,
        })?;
        let options = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("bilat-edge ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            // Compress on the recorder thread itself: zstd's own workers (default: one per
            // core) would be unnamed threads competing with the simulation on small machines.
            .compression_threads(0)
            .chunk_size(Some(cfg.chunk_size_bytes));
        let mut mcap = options
            .create(BufWriter::new(file))
            .map_err(|e| mcap_error(&path, "creating", e))?;

        let joint_schema = add_schema::<JointState>(&mut mcap, &path)?;
        let image_schema = add_schema::<Image>(&mut mcap, &path)?;
        let string_schema = add_schema::<StringMsg>(&mut mcap, &path)?;
        let meta_schema = add_schema::<EpisodeMeta>(&mut mcap, &path)?;

        let mut streams = vec![
            (Stream::LeaderJointState, joint_schema),
            (Stream::FollowerJointState, joint_schema),
            (Stream::Instruction, string_schema),
            (Stream::EpisodeMeta, meta_schema),
        ];
        for name in &cfg.spec.cameras {
            streams.push((Stream::camera(name)?, image_schema));
        }
        let (mut chunk_slot, mut status_slot) = (None, None);
        if cfg.autonomous {
            let chunk_schema = add_schema::<ActionChunk>(&mut mcap, &path)?;
            let status_schema = add_schema::<EdgeStatus>(&mut mcap, &path)?;
            chunk_slot = Some(streams.len());
            streams.push((Stream::ActionChunk, chunk_schema));
            status_slot = Some(streams.len());
            streams.push((Stream::Status, status_schema));
        }
        let mut slots = Vec::with_capacity(streams.len());
        for (stream, schema_id) in streams {
            let topic = stream.topic();
            let channel_id = mcap
                .add_channel(schema_id, &topic, "cdr", &BTreeMap::new())
                .map_err(|e| mcap_error(&path, &format!("adding channel {topic} to"), e))?;
            let publisher = match &session {
                // Chunks come from the brain: re-publishing them would loop back.
                Some(_) if stream == Stream::ActionChunk => None,
                Some(s) => {
                    let key = stream.key(&cfg.robot_id);
                    // The few messages that say what an episode is and how it ended wait for
                    // the link (this thread, never the control loop); the streams drop under
                    // congestion. With Drop the final outcome, put at the end of a burst at
                    // 20× real time, was lost now and then (dash_live in CI).
                    let congestion = match stream {
                        Stream::EpisodeMeta | Stream::Instruction => {
                            zenoh::qos::CongestionControl::Block
                        }
                        _ => zenoh::qos::CongestionControl::Drop,
                    };
                    let publisher = s
                        .declare_publisher(key.clone())
                        .congestion_control(congestion)
                        .wait()
                        .map_err(|e| {
                            EdgeError::Zenoh(format!("declaring a publisher on {key}: {e}"))
                        })?;
                    Some(publisher)
                }
                None => None,
            };
            slots.push(Slot {
                topic,
                channel_id,
                publisher,
                messages: 0,
            });
        }
        // Put the header, schemas and channels on disk now: a full disk shows here, before any
        // simulation runs, and a crashed file always has its channel definitions.
        mcap.flush()
            .map_err(|e| mcap_error(&path, "writing the header of", e))?;

        let joints = JointState {
            name: cfg.spec.joint_names(),
            ..JointState::default()
        };
        let image = Image {
            encoding: "rgb8".to_owned(),
            ..Image::default()
        };
        let observer = if cfg.autonomous {
            let publisher = match &session {
                Some(s) => {
                    let key = Stream::Observation.key(&cfg.robot_id);
                    Some(
                        s.declare_publisher(key.clone())
                            .congestion_control(zenoh::qos::CongestionControl::Drop)
                            .wait()
                            .map_err(|e| {
                                EdgeError::Zenoh(format!("declaring a publisher on {key}: {e}"))
                            })?,
                    )
                }
                None => None,
            };
            let mut msg = Observation {
                robot_model: cfg.spec.model.clone(),
                follower: joints.clone(),
                ..Observation::default()
            };
            cfg.robot_id.as_str().clone_into(&mut msg.header.frame_id);
            "follower".clone_into(&mut msg.follower.header.frame_id);
            msg.images = cfg
                .spec
                .cameras
                .iter()
                .map(|name| Image {
                    header: Header {
                        frame_id: name.clone(),
                        ..Header::default()
                    },
                    encoding: "rgb8".to_owned(),
                    ..Image::default()
                })
                .collect();
            Some(Observer {
                publisher,
                msg,
                filled: 0,
                published: 0,
                frames: 0,
                every: cfg.observe_every.max(1),
            })
        } else {
            None
        };
        Ok(Self {
            path,
            mcap,
            slots,
            camera_names: cfg.spec.cameras,
            _session: session,
            flush_every: cfg.flush_every_messages,
            since_flush: 0,
            sequence: 0,
            messages: 0,
            zenoh_errors: 0,
            buf: Vec::with_capacity(4096),
            joints,
            image,
            text: StringMsg::default(),
            chunk_slot,
            status_slot,
            observer,
        })
    }

    fn handle(&mut self, m: TapMsg) -> Result<(), EdgeError> {
        match m {
            TapMsg::Joints {
                stamp_ns,
                leader,
                follower,
            } => {
                self.encode_joints(stamp_ns, &leader, "leader")?;
                self.write(SLOT_LEADER, stamp_ns)?;
                self.encode_joints(stamp_ns, &follower, "follower")?;
                if let Some(o) = &mut self.observer {
                    let f = &mut o.msg.follower;
                    let n = f.name.len();
                    f.header.stamp = Time::from_nanos(stamp_ns);
                    f.position.clear();
                    f.position.extend_from_slice(&follower.angle[..n]);
                    f.velocity.clear();
                    f.velocity.extend_from_slice(&follower.velocity[..n]);
                    f.effort.clear();
                    f.effort.extend_from_slice(&follower.torque[..n]);
                }
                self.write(SLOT_FOLLOWER, stamp_ns)
            }
            TapMsg::Image {
                stamp_ns,
                camera,
                width,
                height,
                rgb,
            } => {
                if camera >= self.camera_names.len() {
                    return Err(EdgeError::Config(format!(
                        "image for camera index {camera}, but the robot has {} cameras ({})",
                        self.camera_names.len(),
                        self.camera_names.join(", ")
                    )));
                }
                let expected = 3 * width as usize * height as usize;
                if rgb.len() != expected {
                    return Err(EdgeError::Config(format!(
                        "camera {} frame of {width}×{height} rgb8 needs {expected} bytes, got {}",
                        self.camera_names[camera],
                        rgb.len()
                    )));
                }
                self.image.header.stamp = Time::from_nanos(stamp_ns);
                self.image.width = width;
                self.image.height = height;
                self.image.step = 3 * width;
                self.image.is_bigendian = 0;
                if let Some(o) = &mut self.observer {
                    let img = &mut o.msg.images[camera];
                    img.header.stamp = Time::from_nanos(stamp_ns);
                    img.width = width;
                    img.height = height;
                    img.step = 3 * width;
                    img.data.clear();
                    img.data.extend_from_slice(&rgb);
                    o.filled += 1;
                }
                self.image.data = rgb;
                cdr::encode_into(&self.image, &mut self.buf)?;
                self.write(SLOT_FIRST_CAMERA + camera, stamp_ns)?;
                if camera + 1 == self.camera_names.len() {
                    self.publish_observation(stamp_ns)?;
                }
                Ok(())
            }
            TapMsg::Chunk { stamp_ns, bytes } => {
                let Some(slot) = self.chunk_slot else {
                    return Err(EdgeError::Config(
                        "an action chunk sent to a recorder not configured as autonomous".into(),
                    ));
                };
                self.buf.clear();
                self.buf.extend_from_slice(&bytes);
                self.write(slot, stamp_ns)
            }
            TapMsg::Status { stamp_ns, status } => {
                let Some(slot) = self.status_slot else {
                    return Err(EdgeError::Config(
                        "a status sent to a recorder not configured as autonomous".into(),
                    ));
                };
                cdr::encode_into(status.as_ref(), &mut self.buf)?;
                self.write(slot, stamp_ns)
            }
            TapMsg::Instruction { stamp_ns, text } => {
                if let Some(o) = &mut self.observer {
                    o.msg.instruction.clone_from(&text);
                }
                self.text.data = text;
                cdr::encode_into(&self.text, &mut self.buf)?;
                self.write(SLOT_INSTRUCTION, stamp_ns)
            }
            TapMsg::Meta { stamp_ns, meta } => {
                cdr::encode_into(meta.as_ref(), &mut self.buf)?;
                self.write(SLOT_META, stamp_ns)?;
                if meta.finished {
                    let record = mcap::records::Metadata {
                        name: EPISODE_METADATA_NAME.to_owned(),
                        metadata: meta_key_values(&meta),
                    };
                    self.mcap
                        .write_metadata(&record)
                        .map_err(|e| mcap_error(&self.path, "writing metadata to", e))?;
                    // The outcome goes to disk at once.
                    self.since_flush = 0;
                    self.mcap
                        .flush()
                        .map_err(|e| mcap_error(&self.path, "flushing", e))?;
                }
                Ok(())
            }
        }
    }

    /// Publishes the assembled observation if every camera's frame of this stamp is in.
    fn publish_observation(&mut self, stamp_ns: u64) -> Result<(), EdgeError> {
        let Some(o) = &mut self.observer else {
            return Ok(());
        };
        let complete = o.filled == o.msg.images.len();
        o.filled = 0;
        if !complete {
            return Ok(());
        }
        let due = o.frames.is_multiple_of(o.every);
        o.frames += 1;
        if !due {
            return Ok(());
        }
        o.msg.header.stamp = Time::from_nanos(stamp_ns);
        o.msg.seq = o.published;
        o.msg.sent_wall_ns = wall_clock_ns();
        cdr::encode_into(&o.msg, &mut self.buf)?;
        o.published += 1;
        if let Some(p) = &o.publisher
            && let Err(e) = p.put(self.buf.as_slice()).wait()
        {
            if self.zenoh_errors == 0 {
                tracing::warn!("Zenoh put of an observation failed: {e}");
            }
            self.zenoh_errors += 1;
        }
        Ok(())
    }

    fn encode_joints(
        &mut self,
        stamp_ns: u64,
        s: &JointSample,
        role: &str,
    ) -> Result<(), EdgeError> {
        let n = self.joints.name.len();
        if s.n != n {
            return Err(EdgeError::Config(format!(
                "{role} joint sample has {} joints, the robot spec has {n} ({})",
                s.n,
                self.joints.name.join(", ")
            )));
        }
        let msg = &mut self.joints;
        msg.header.stamp = Time::from_nanos(stamp_ns);
        msg.position.clear();
        msg.position.extend_from_slice(&s.angle[..n]);
        msg.velocity.clear();
        msg.velocity.extend_from_slice(&s.velocity[..n]);
        msg.effort.clear();
        msg.effort.extend_from_slice(&s.torque[..n]);
        cdr::encode_into(&*msg, &mut self.buf)?;
        Ok(())
    }

    /// Writes `self.buf` to the slot's channel and publishes it.
    fn write(&mut self, slot: usize, stamp_ns: u64) -> Result<(), EdgeError> {
        let s = &mut self.slots[slot];
        let header = mcap::records::MessageHeader {
            channel_id: s.channel_id,
            sequence: self.sequence,
            log_time: stamp_ns,
            publish_time: stamp_ns,
        };
        self.mcap
            .write_to_known_channel(&header, &self.buf)
            .map_err(|e| mcap_error(&self.path, "writing to", e))?;
        if let Some(p) = &s.publisher
            && let Err(e) = p.put(self.buf.as_slice()).wait()
        {
            if self.zenoh_errors == 0 {
                tracing::warn!("Zenoh put on {} failed (recording goes on): {e}", s.topic);
            }
            self.zenoh_errors += 1;
        }
        s.messages += 1;
        self.messages += 1;
        self.sequence = self.sequence.wrapping_add(1);
        self.since_flush += 1;
        if self.since_flush >= self.flush_every {
            self.since_flush = 0;
            self.mcap
                .flush()
                .map_err(|e| mcap_error(&self.path, "flushing", e))?;
        }
        Ok(())
    }

    fn finish(mut self, dropped: u64) -> ThreadResult {
        self.mcap
            .finish()
            .map_err(|e| mcap_error(&self.path, "finishing", e))?;
        // Flush the buffered file and release it before measuring it.
        let file = self.mcap.into_inner();
        file.into_inner().map_err(|e| EdgeError::Io {
            path: self.path.clone(),
            source: e.into_error(),
        })?;
        let bytes = std::fs::metadata(&self.path)
            .map_err(|source| EdgeError::Io {
                path: self.path.clone(),
                source,
            })?
            .len();
        Ok(RecordingSummary {
            path: self.path,
            messages: self.messages,
            bytes,
            per_topic: self
                .slots
                .iter()
                .map(|s| (s.topic.clone(), s.messages))
                .collect(),
            dropped,
            zenoh_errors: self.zenoh_errors,
        })
    }
}

/// Wall clock [ns since the Unix epoch] (0 if the clock is before it).
pub fn wall_clock_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

fn add_schema<M: RosMessage>(
    mcap: &mut mcap::Writer<BufWriter<File>>,
    path: &Path,
) -> Result<u16, EdgeError> {
    mcap.add_schema(M::TYPE_NAME, "ros2msg", M::schema_text().as_bytes())
        .map_err(|e| mcap_error(path, &format!("adding schema {} to", M::TYPE_NAME), e))
}

/// The final episode metadata as MCAP metadata key/values: numbers in Rust's shortest
/// round-trip form (`NaN` where a time does not apply), lists as JSON.
pub fn meta_key_values(m: &EpisodeMeta) -> BTreeMap<String, String> {
    fn json<T: serde::Serialize>(v: &T) -> String {
        serde_json::to_string(v).unwrap_or_default()
    }
    let pairs = [
        ("schema_version", m.schema_version.clone()),
        ("task", m.task.clone()),
        ("robot_model", m.robot_model.clone()),
        ("robot_id", m.robot_id.clone()),
        ("instruction", m.instruction.clone()),
        ("mode", m.mode.clone()),
        ("seed", m.seed.to_string()),
        ("finished", m.finished.to_string()),
        ("joint_rate_hz", m.joint_rate_hz.to_string()),
        ("camera_rate_hz", m.camera_rate_hz.to_string()),
        ("camera_names", json(&m.camera_names)),
        ("camera_width", m.camera_width.to_string()),
        ("camera_height", m.camera_height.to_string()),
        ("robot_spec_json", m.robot_spec_json.clone()),
        ("controller_config_json", m.controller_config_json.clone()),
        ("stage_names", json(&m.stage_names)),
        ("stage_reached", json(&m.stage_reached)),
        (
            "stage_time_s",
            json(
                &m.stage_time_s
                    .iter()
                    .map(|t| t.is_finite().then_some(*t))
                    .collect::<Vec<_>>(),
            ),
        ),
        ("success", m.success.to_string()),
        ("duration_s", m.duration_s.to_string()),
        ("grasp_start_s", m.grasp_start_s.to_string()),
        ("grasp_end_s", m.grasp_end_s.to_string()),
    ];
    pairs.into_iter().map(|(k, v)| (k.to_owned(), v)).collect()
}

/// Synthetic episodes for the tests of this module and of `inspect`.
#[cfg(test)]
pub(crate) mod testing {
    use std::path::{Path, PathBuf};

    use bilat_schemas::keys::RobotId;
    use bilat_schemas::msg::EpisodeMeta;
    use bilat_schemas::robot::RobotSpec;

    use super::{JointSample, Recorder, RecorderConfig, RecordingSummary, TapMsg};

    /// Joint ticks (1 kHz for 2 s).
    pub const TICKS: u64 = 2000;
    /// Camera frame size [px].
    pub const WIDTH: u32 = 8;
    /// Camera frame size [px].
    pub const HEIGHT: u32 = 6;
    /// Grasp window [s].
    pub const GRASP: (f64, f64) = (0.5, 1.5);
    /// Stage names, times.
    pub const STAGES: [(&str, f64); 4] = [
        ("pick", 0.6),
        ("move", 1.2),
        ("place", 1.7),
        ("success", f64::NAN),
    ];
    /// Messages per topic of the synthetic episode.
    pub const LEADER: u64 = TICKS;
    /// Images per camera (100 Hz).
    pub const FRAMES: u64 = TICKS / 10;
    /// All messages: 2 joint streams, 3 cameras, 1 instruction, 2 metas.
    pub const TOTAL: u64 = 2 * TICKS + 3 * FRAMES + 1 + 2;

    /// A fresh directory for one test.
    pub fn tmp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("bilat-edge-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("create temp dir");
        dir
    }

    /// The metadata of the synthetic episode.
    pub fn meta(finished: bool) -> EpisodeMeta {
        let spec = RobotSpec::open_manipulator_x();
        EpisodeMeta {
            schema_version: bilat_schemas::SCHEMA_VERSION.to_owned(),
            task: "cup-stacking".to_owned(),
            robot_model: spec.model.clone(),
            robot_id: "test-cell".to_owned(),
            instruction: "softly grasp the cup".to_owned(),
            mode: "teleop".to_owned(),
            seed: 7,
            finished,
            joint_rate_hz: 1000.0,
            camera_rate_hz: 100.0,
            camera_names: spec.cameras.clone(),
            camera_width: WIDTH,
            camera_height: HEIGHT,
            robot_spec_json: serde_json::to_string(&spec).expect("spec serialises"),
            controller_config_json: "{}".to_owned(),
            stage_names: STAGES.iter().map(|(n, _)| (*n).to_owned()).collect(),
            stage_reached: STAGES
                .iter()
                .map(|(_, t)| finished && t.is_finite())
                .collect(),
            stage_time_s: STAGES
                .iter()
                .map(|(_, t)| if finished { *t } else { f64::NAN })
                .collect(),
            success: false,
            duration_s: if finished { 2.0 } else { 0.0 },
            grasp_start_s: if finished { GRASP.0 } else { f64::NAN },
            grasp_end_s: if finished { GRASP.1 } else { f64::NAN },
        }
    }

    /// The follower at tick `k`: joint5 angle = t [rad] and torque = −t [N·m] (a ramp, so the
    /// grasp-phase percentiles are hand-checkable); the other joints small.
    pub fn follower(k: u64) -> JointSample {
        let t = k as f64 * 1e-3;
        let mut s = JointSample::from_slices(&[0.1 * t; 5], &[0.1; 5], &[0.01; 5]);
        s.angle[4] = t;
        s.torque[4] = -t;
        s
    }

    /// Sends the whole synthetic episode to a started recorder (without finishing it).
    pub fn send_episode(recorder: &Recorder) {
        let tap = recorder.tap();
        tap.send(TapMsg::Meta {
            stamp_ns: 0,
            meta: Box::new(meta(false)),
        })
        .expect("send");
        tap.send(TapMsg::Instruction {
            stamp_ns: 0,
            text: "softly grasp the cup".to_owned(),
        })
        .expect("send");
        for k in 0..TICKS {
            let stamp_ns = k * 1_000_000;
            let leader = JointSample::from_slices(&[0.2; 5], &[0.0; 5], &[-0.01; 5]);
            tap.send(TapMsg::Joints {
                stamp_ns,
                leader,
                follower: follower(k),
            })
            .expect("send");
            if k % 10 == 0 {
                for camera in 0..3 {
                    let rgb = (0..3 * WIDTH * HEIGHT)
                        .map(|i| (i as u64 + k + camera as u64) as u8)
                        .collect();
                    tap.send(TapMsg::Image {
                        stamp_ns,
                        camera,
                        width: WIDTH,
                        height: HEIGHT,
                        rgb,
                    })
                    .expect("send");
                }
            }
        }
        tap.send(TapMsg::Meta {
            stamp_ns: TICKS * 1_000_000,
            meta: Box::new(meta(true)),
        })
        .expect("send");
    }

    /// A recorder configuration for `path`.
    pub fn config(path: &Path) -> RecorderConfig {
        RecorderConfig::new(
            path.to_owned(),
            RobotId::new("test-cell").expect("valid id"),
            RobotSpec::open_manipulator_x(),
        )
    }

    /// Records the synthetic episode to `path`; copies it to `$BILAT_KEEP_MCAP` if set (to try
    /// external readers on it by hand).
    pub fn record(path: &Path) -> RecordingSummary {
        let recorder = Recorder::start(config(path), None).expect("start");
        send_episode(&recorder);
        let summary = recorder.finish().expect("finish");
        if let Some(keep) = std::env::var_os("BILAT_KEEP_MCAP") {
            std::fs::copy(path, &keep).expect("copy to BILAT_KEEP_MCAP");
        }
        summary
    }
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use bilat_schemas::cdr;
    use bilat_schemas::keys::Stream;
    use bilat_schemas::msg::{Image, JointState};

    use super::testing::{self, TICKS, TOTAL};
    use super::*;
    use crate::inspect::read_messages;

    #[test]
    fn records_every_message_with_the_right_topics_and_encoding() {
        let dir = testing::tmp_dir("rec-all");
        let path = dir.join("ep.mcap");
        let summary = testing::record(&path);
        assert_eq!(summary.messages, TOTAL);
        assert_eq!(summary.dropped, 0);
        assert_eq!(summary.bytes, std::fs::metadata(&path).expect("stat").len());
        let count = |topic: &str| {
            summary
                .per_topic
                .iter()
                .find(|(t, _)| t == topic)
                .map(|(_, n)| *n)
        };
        assert_eq!(count(&Stream::LeaderJointState.topic()), Some(TICKS));
        assert_eq!(count("/camera/gripper"), Some(TICKS / 10));

        // The follower stream decodes to what was sent, stamped with sim time.
        let mut k = 0u64;
        let mut images = 0;
        let outcome = read_messages::<EdgeError>(&path, |m| {
            if m.topic == "/follower/joint_state" {
                assert_eq!(m.schema_name, "sensor_msgs/msg/JointState");
                assert_eq!(m.log_time_ns, k * 1_000_000);
                let js: JointState = cdr::decode(m.data)?;
                assert_eq!(js.name, ["joint1", "joint2", "joint3", "joint4", "joint5"]);
                assert_eq!(js.header.stamp.as_nanos(), k * 1_000_000);
                assert!(js.header.frame_id.is_empty());
                let want = testing::follower(k);
                assert_eq!(js.position, want.angle[..5]);
                assert_eq!(js.velocity, want.velocity[..5]);
                assert_eq!(js.effort, want.torque[..5]);
                k += 1;
            } else if m.topic == "/camera/side" {
                let img: Image = cdr::decode(m.data)?;
                assert_eq!((img.width, img.height, img.step), (8, 6, 24));
                assert_eq!(img.encoding, "rgb8");
                assert_eq!(img.data.len(), 144);
                images += 1;
            }
            Ok(())
        })
        .expect("read");
        assert_eq!(k, TICKS);
        assert_eq!(images, TICKS / 10);
        assert!(outcome.finalised);
        assert!(outcome.truncated.is_none(), "{:?}", outcome.truncated);
        let kv = crate::inspect::episode_metadata(&outcome).expect("bilat.episode metadata");
        assert_eq!(kv["task"], "cup-stacking");
        assert_eq!(kv["seed"], "7");
        assert_eq!(kv["stage_time_s"], "[0.6,1.2,1.7,null]");
        assert_eq!(kv["grasp_start_s"], "0.5");
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    #[test]
    fn the_file_uses_the_ros2_profile_and_ros2msg_schemas() {
        let dir = testing::tmp_dir("rec-profile");
        let path = dir.join("ep.mcap");
        testing::record(&path);
        let bytes = std::fs::read(&path).expect("read");
        let summary = mcap::Summary::read(&bytes)
            .expect("summary")
            .expect("has one");
        for ch in summary.channels.values() {
            assert_eq!(ch.message_encoding, "cdr", "{}", ch.topic);
            let schema = ch.schema.as_ref().expect("schema");
            assert_eq!(schema.encoding, "ros2msg");
        }
        assert_eq!(summary.channels.len(), 7);
        let stats = summary.stats.expect("statistics");
        assert_eq!(stats.message_count, TOTAL);
        assert!(
            stats.chunk_count >= 9,
            "flushed every 500 messages: {}",
            stats.chunk_count
        );
        // The header's profile.
        let header = mcap::read::LinearReader::new(&bytes)
            .expect("reader")
            .find_map(|r| match r {
                Ok(mcap::records::Record::Header(h)) => Some(h),
                _ => None,
            })
            .expect("header");
        assert_eq!(header.profile, "ros2");
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    #[test]
    fn unwritable_paths_are_io_errors_that_name_the_path() {
        let dir = testing::tmp_dir("rec-unwritable");
        let file = dir.join("a-file");
        std::fs::write(&file, b"x").expect("write");
        for path in [
            PathBuf::from("/proc/nonexistent/x.mcap"),
            file.join("x.mcap"),
        ] {
            let err = Recorder::start(testing::config(&path), None).expect_err("must fail");
            assert!(matches!(err, EdgeError::Io { .. }), "{err:?}");
            let text = err.to_string();
            assert!(text.contains(&path.display().to_string()), "{text}");
            assert!(text.contains("writable"), "{text}");
        }
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    #[test]
    fn a_full_disk_is_an_error_at_start() {
        // /dev/full answers every write with ENOSPC.
        let path = Path::new("/dev/full");
        if !path.exists() {
            return;
        }
        let err = Recorder::start(testing::config(path), None).expect_err("disk full");
        assert!(
            matches!(&err, EdgeError::Io { source, .. } if source.raw_os_error() == Some(28)),
            "{err:?}"
        );
        assert!(err.to_string().contains("/dev/full"), "{err}");
    }

    #[test]
    fn a_failed_recorder_refuses_sends_and_finish_returns_the_error() {
        let dir = testing::tmp_dir("rec-fail");
        let path = dir.join("ep.mcap");
        let recorder = Recorder::start(testing::config(&path), None).expect("start");
        let tap = recorder.tap();
        let good = testing::follower(0);
        tap.send(TapMsg::Joints {
            stamp_ns: 0,
            leader: good,
            follower: good,
        })
        .expect("send");
        // A sample with the wrong number of joints stops the recorder.
        let bad = JointSample::from_slices(&[0.0; 3], &[0.0; 3], &[0.0; 3]);
        tap.send(TapMsg::Joints {
            stamp_ns: 1,
            leader: bad,
            follower: bad,
        })
        .expect("queued");
        let mut refused = None;
        for _ in 0..1000 {
            if let Err(e) = tap.send(TapMsg::Joints {
                stamp_ns: 2,
                leader: good,
                follower: good,
            }) {
                refused = Some(e);
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        let refused = refused.expect("sends are refused after the failure");
        assert!(matches!(refused, EdgeError::RecorderGone(_)), "{refused:?}");
        let text = refused.to_string();
        assert!(
            text.contains(&path.display().to_string()) && text.contains("3 joints"),
            "{text}"
        );
        assert!(!tap.is_running());
        assert!(!tap.try_send(TapMsg::Instruction {
            stamp_ns: 3,
            text: String::new()
        }));
        assert_eq!(tap.dropped(), 1);
        let err = recorder.finish().expect_err("finish reports the failure");
        assert!(matches!(err, EdgeError::Config(_)), "{err:?}");
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    #[test]
    fn a_dropped_recorder_still_finalises_the_file() {
        let dir = testing::tmp_dir("rec-drop");
        let path = dir.join("ep.mcap");
        let recorder = Recorder::start(testing::config(&path), None).expect("start");
        testing::send_episode(&recorder);
        let tap = recorder.tap();
        drop(recorder);
        let outcome = read_messages::<EdgeError>(&path, |_| Ok(())).expect("read");
        assert!(
            outcome.finalised && outcome.truncated.is_none(),
            "{outcome:?}"
        );
        assert_eq!(outcome.messages, TOTAL);
        let err = tap
            .send(TapMsg::Instruction {
                stamp_ns: 0,
                text: String::new(),
            })
            .expect_err("finished");
        assert!(err.to_string().contains("finished"), "{err}");
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    #[test]
    fn a_killed_recorder_loses_at_most_one_flush_interval() {
        let dir = testing::tmp_dir("rec-kill");
        let path = dir.join("ep.mcap");
        let recorder = Recorder::start(testing::config(&path), None).expect("start");
        testing::send_episode(&recorder);
        // What kill -9 leaves: the thread never finishes the file. Leak the recorder so that
        // neither `finish` nor `Drop` runs; the thread keeps waiting for more messages.
        std::mem::forget(recorder);
        let bound = TOTAL - DEFAULT_FLUSH_EVERY_MESSAGES as u64;
        let mut seen = 0;
        for _ in 0..500 {
            let outcome =
                read_messages::<EdgeError>(&path, |_| Ok(())).expect("a crashed file is readable");
            assert!(!outcome.finalised);
            assert!(outcome.truncated.is_some());
            seen = outcome.messages;
            if seen >= bound {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        assert!(
            (bound..=TOTAL).contains(&seen),
            "{seen} of {TOTAL} readable"
        );
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    #[test]
    fn try_send_counts_drops_when_the_queue_is_full() {
        let dir = testing::tmp_dir("rec-drops");
        let path = dir.join("ep.mcap");
        let mut cfg = testing::config(&path);
        cfg.queue_capacity = 1;
        let recorder = Recorder::start(cfg, None).expect("start");
        let tap = recorder.tap();
        let s = testing::follower(0);
        let mut accepted = 0;
        for k in 0..5000 {
            if tap.try_send(TapMsg::Joints {
                stamp_ns: k,
                leader: s,
                follower: s,
            }) {
                accepted += 1;
            }
        }
        let summary = recorder.finish().expect("finish");
        assert_eq!(accepted + summary.dropped, 5000);
        assert_eq!(tap.dropped(), summary.dropped);
        assert_eq!(summary.messages, 2 * accepted);
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    /// (key expression, payload) pairs a subscriber received.
    type Received = Arc<Mutex<Vec<(String, Vec<u8>)>>>;

    /// A Zenoh session listening on a free loopback port, without scouting.
    fn loopback_session() -> zenoh::Session {
        let mut config = zenoh::Config::default();
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .expect("config");
        config
            .insert_json5("listen/endpoints", r#"["tcp/127.0.0.1:0"]"#)
            .expect("config");
        zenoh::open(config).wait().expect("open a zenoh session")
    }

    #[test]
    fn zenoh_carries_the_same_bytes_as_the_file() {
        let session = loopback_session();
        let got: Received = Arc::default();
        let sink = Arc::clone(&got);
        let _sub = session
            .declare_subscriber("bilat/test-cell/**")
            .callback(move |s| {
                sink.lock().expect("lock").push((
                    s.key_expr().to_string(),
                    s.payload().to_bytes().into_owned(),
                ));
            })
            .wait()
            .expect("subscribe");

        let dir = testing::tmp_dir("rec-zenoh");
        let path = dir.join("ep.mcap");
        let recorder =
            Recorder::start(testing::config(&path), Some(session.clone())).expect("start");
        testing::send_episode(&recorder);
        recorder.finish().expect("finish");

        let mut from_file = Vec::new();
        read_messages::<EdgeError>(&path, |m| {
            if m.topic == "/follower/joint_state" || m.topic == "/camera/overhead" {
                from_file.push((m.topic.to_owned(), m.data.to_vec()));
            }
            Ok(())
        })
        .expect("read");
        let got = got.lock().expect("lock");
        let on_wire = |key: &str| -> Vec<&Vec<u8>> {
            got.iter()
                .filter(|(k, _)| k == key)
                .map(|(_, b)| b)
                .collect()
        };
        let follower = on_wire("bilat/test-cell/follower/joint_state");
        let camera = on_wire("bilat/test-cell/camera/overhead");
        let file_follower: Vec<&Vec<u8>> = from_file
            .iter()
            .filter(|(t, _)| t == "/follower/joint_state")
            .map(|(_, b)| b)
            .collect();
        let file_camera: Vec<&Vec<u8>> = from_file
            .iter()
            .filter(|(t, _)| t == "/camera/overhead")
            .map(|(_, b)| b)
            .collect();
        assert_eq!(follower.len(), TICKS as usize);
        assert_eq!(follower, file_follower);
        assert_eq!(camera, file_camera);
        let id = RobotId::new("test-cell").expect("valid id");
        assert_eq!(on_wire(&Stream::EpisodeMeta.key(&id)).len(), 2);
        assert_eq!(on_wire(&Stream::Instruction.key(&id)).len(), 1);
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    #[test]
    fn an_autonomous_recorder_publishes_every_nth_frame_as_an_observation() {
        let session = loopback_session();
        let id = RobotId::new("test-cell").expect("valid id");
        let got: Received = Arc::default();
        let sink = Arc::clone(&got);
        let _sub = session
            .declare_subscriber(Stream::Observation.key(&id))
            .callback(move |s| {
                sink.lock()
                    .expect("lock")
                    .push((String::new(), s.payload().to_bytes().into_owned()));
            })
            .wait()
            .expect("subscribe");
        let dir = testing::tmp_dir("rec-observe");
        let mut cfg = testing::config(&dir.join("ep.mcap"));
        cfg.autonomous = true;
        cfg.observe_every = 3;
        let recorder = Recorder::start(cfg, Some(session.clone())).expect("start");
        testing::send_episode(&recorder);
        recorder.finish().expect("finish");
        let frames = TICKS.div_ceil(10);
        let want: Vec<u64> = (0..frames).step_by(3).map(|f| f * 10_000_000).collect();
        let got: Vec<u64> = got
            .lock()
            .expect("lock")
            .iter()
            .map(|(_, b)| {
                cdr::decode::<bilat_schemas::msg::Observation>(b)
                    .expect("an observation")
                    .header
                    .stamp
                    .as_nanos()
            })
            .collect();
        assert_eq!(got, want);
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    #[test]
    fn config_validation_rejects_impossible_values() {
        let mut cfg = testing::config(Path::new("/tmp/never-written.mcap"));
        cfg.flush_every_messages = 0;
        assert!(matches!(cfg.validate(), Err(EdgeError::Config(_))));
        let mut cfg = testing::config(Path::new("/tmp/never-written.mcap"));
        cfg.queue_capacity = 0;
        assert!(Recorder::start(cfg, None).is_err());
    }
}
