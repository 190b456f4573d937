//! `bilat-brain serve`: the policy as a Zenoh service for any number of robots (DESIGN.md §2, §7).
//!
//! ```text
//!  bilat/<robot>/observation ──Zenoh callback──► decode + check + prepare (normalised state,
//!                                                 CHW f32 images) ──► pending: newest per robot
//!                                                                      │ Condvar
//!  bilat/<robot>/action_chunk ◄── CDR encode ◄── denormalise ◄── ONE forward pass over all
//!                                                               pending robots (≤ max batch)
//! ```
//!
//! * The Zenoh callback never waits on the model: it decodes, checks and prepares the
//!   observation (tens of µs at the demo's shapes), replaces that robot's pending observation
//!   (an older one still waiting is *superseded*: the robot wants an answer to its newest
//!   state), wakes the inference thread and returns.
//! * Observations that cannot be used (undecodable, a key that is not `bilat/<robot>/observation`,
//!   `frame_id` ≠ the key's robot, another robot model, joints or cameras other than the
//!   policy's, images of another size or encoding, non-finite values, an instruction over
//!   [`MAX_INSTRUCTION_BYTES`]) are rejected: counted, the last reason kept in [`ServeStats`],
//!   logged at warn at most once per [`WARN_INTERVAL`] (with the number suppressed since).
//! * The inference thread takes every pending robot (oldest first, at most `max_batch`) into one
//!   batched [`Act::predict`](crate::act::Act::predict); the language input is each
//!   observation's own instruction through the [`EmbeddingCache`], so an edge may change its
//!   instruction at any time (`none` encoder: no language input).
//! * Each robot's [`ActionChunk`] goes to `bilat/<robot>/action_chunk` (one publisher per robot,
//!   declared on first use, `CongestionControl::Drop`, express), stamped with the observation's
//!   stamp, seq and wall time, the model id `<checkpoint folder>@<sha256(weights)[..8]>`,
//!   `queue_s` (arrival in the callback → start of the pass), `model_s` (embedding lookup, the
//!   pass and (de)normalisation) and the batch size.
//! * The brain announces itself with the liveliness token `bilat/@brain/<id>` for as long as the
//!   [`Server`] lives.

use std::collections::{HashMap, VecDeque};
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use bilat_schemas::cdr;
use bilat_schemas::keys::{self, RobotId, Stream};
use bilat_schemas::msg::{ActionChunk, Header, Observation, Time};
use bilat_schemas::robot::RobotSpec;
use candle_core::{Device, Tensor};
use sha2::{Digest, Sha256};
use zenoh::Wait as _;

use crate::BrainError;
use crate::checkpoint::{self, CheckpointMeta, Policy, WEIGHTS};
use crate::dataset::Normalization;
use crate::text::{self, EmbeddingCache, EncoderConfig, EncoderKind};

/// Longest instruction accepted [bytes]: every distinct text is embedded once and kept, so an
/// edge sending ever new, huge texts could otherwise grow the brain without bound.
pub const MAX_INSTRUCTION_BYTES: usize = 1024;

/// Rejections are logged at most this often (the count in between is in the next line).
pub const WARN_INTERVAL: Duration = Duration::from_secs(2);

/// Time between actions when nothing else is known: 1 / the 100 Hz camera rate the dataset
/// samples at (DABI sequences are at the camera rate).
pub const DEFAULT_PERIOD_S: f64 = 0.01;

/// What can stop the server from starting.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServeError {
    /// The checkpoint, the encoder or a tensor operation.
    #[error(transparent)]
    Brain(#[from] BrainError),
    /// A Zenoh declaration failed, or an option is unusable.
    #[error("{0}")]
    Setup(String),
}

/// Loads the text encoder a checkpoint was trained with, as recorded in its metadata (kind,
/// prompt template), from `encoder_dir` or the Hugging Face cache, and refuses any other. The
/// cache centres embeddings on the checkpoint's training-instruction mean, as in training.
pub fn encoder_for(
    meta: &CheckpointMeta,
    encoder_dir: Option<PathBuf>,
) -> Result<EmbeddingCache, BrainError> {
    let kind = EncoderKind::from_identity_name(&meta.encoder.name).ok_or_else(|| {
        BrainError::Checkpoint(format!(
            "unknown encoder {} in the checkpoint",
            meta.encoder.name
        ))
    })?;
    let mut cfg = EncoderConfig::new(kind);
    cfg.model_dir = encoder_dir;
    cfg.prompt_template
        .clone_from(&meta.encoder.prompt_template);
    let enc = text::load(&cfg)?;
    meta.check_encoder(enc.identity())?;
    let mut cache = EmbeddingCache::new(enc);
    cache.set_center(meta.norm.language_mean.clone())?;
    Ok(cache)
}

/// `<checkpoint folder name>@<first 8 hex digits of the SHA-256 of model.safetensors>`; for an
/// ensemble, of its members' weights files one after the other.
pub fn model_id(dir: &Path) -> Result<String, BrainError> {
    let mut hasher = Sha256::new();
    for member in checkpoint::member_dirs(dir)? {
        let weights = member.join(WEIGHTS);
        let bytes = std::fs::read(&weights).map_err(|error| BrainError::Io {
            path: weights.clone(),
            error,
        })?;
        hasher.update(&bytes);
    }
    let hash = hasher.finalize();
    let hex: String = hash[..4].iter().fold(String::new(), |mut h, b| {
        use std::fmt::Write as _;
        let _ = write!(h, "{b:02x}");
        h
    });
    let name = std::fs::canonicalize(dir)
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .or_else(|| dir.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| "model".to_owned());
    Ok(format!("{name}@{hex}"))
}

/// Why an observation was not used.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rejection {
    /// The robot of the key expression, when it parsed.
    pub robot: Option<RobotId>,
    /// What is wrong, for people.
    pub reason: String,
}

impl fmt::Display for Rejection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.robot {
            Some(r) => write!(f, "observation from {r} rejected: {}", self.reason),
            None => write!(f, "observation rejected: {}", self.reason),
        }
    }
}

/// An observation checked and converted into model inputs.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// Robot (from the key expression, equal to `header.frame_id`).
    pub robot: RobotId,
    /// The observation's stamp (edge time).
    pub stamp: Time,
    /// The observation's seq.
    pub seq: u64,
    /// The observation's `sent_wall_ns`.
    pub sent_wall_ns: u64,
    /// The instruction in force.
    pub instruction: String,
    /// Normalised follower state `[θ, θ̇, τ]`, `state_dim` values.
    pub state: Vec<f32>,
    /// The same state, raw (what relative actions are measured from).
    pub state_raw: Vec<f32>,
    /// `cameras × 3 × H × W` f32 in `[0, 1]`.
    pub images: Vec<f32>,
    /// When the observation reached the brain (start of the Zenoh callback).
    pub arrived: Instant,
}

/// Checks observations against a policy's robot spec, cameras and image size, and prepares its
/// inputs. Cheap to share with the Zenoh callback.
#[derive(Debug, Clone)]
pub struct ObservationCheck {
    spec: RobotSpec,
    joint_names: Vec<String>,
    cameras: Vec<String>,
    height: usize,
    width: usize,
    norm: Normalization,
    /// Each robot's recent states, for a policy that takes its recent motion.
    history: Option<History>,
    /// Whether the policy takes the time since the trial began.
    elapsed_time: bool,
    /// Each robot's rest clock, for a policy that takes how long its arm has been at rest.
    rest: Option<RestClock>,
}

/// Per robot, the stamp of the last observation and of the last one not at rest
/// ([`crate::dataset::RestRule`]): the serving side of [`crate::dataset::DatasetConfig::rest_clock`]
/// (shared by the clones of one model's [`ObservationCheck`]).
#[derive(Debug, Clone)]
struct RestClock {
    /// What counts as at rest, as in training.
    rule: crate::dataset::RestRule,
    robots: Arc<Mutex<HashMap<String, RestStamps>>>,
}

/// One robot's (last observation stamp, last moving observation's stamp) [ns].
type RestStamps = (u64, Option<u64>);

impl RestClock {
    /// How long (at `t_ns`) the arm of `robot`, in raw state `state_raw`, has been at rest:
    /// the time since its last moving observation, or since the trial began (stamp 0) if none
    /// moved yet. A stamp earlier than the last one is a new trial.
    fn rest_s(&self, robot: &RobotId, t_ns: u64, state_raw: &[f32]) -> f64 {
        let at_rest = self.rule.at_rest(state_raw);
        let mut map = self
            .robots
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let entry = map.entry(robot.as_str().to_owned()).or_insert((t_ns, None));
        if entry.0 > t_ns {
            *entry = (t_ns, None);
        }
        entry.0 = t_ns;
        if !at_rest {
            entry.1 = Some(t_ns);
        }
        t_ns.saturating_sub(entry.1.unwrap_or(0)) as f64 * 1e-9
    }
}

/// Per robot, the raw follower states of the last `span_ns` of edge time: what a policy
/// trained with `history_frames` compares the present with (shared by the clones of one
/// model's [`ObservationCheck`]).
#[derive(Debug, Clone)]
struct History {
    span_ns: u64,
    states: Arc<Mutex<HashMap<String, StateLog>>>,
}

/// One robot's recent `(stamp [ns], raw state)`, oldest first.
type StateLog = VecDeque<(u64, Vec<f32>)>;

impl History {
    /// Records `now` at `t_ns` and returns the state `span_ns` earlier: the newest one
    /// recorded at or before then, or the robot's first (as training clamps to the episode's
    /// start). A stamp earlier than the last one is a new trial (the edge clock restarted).
    fn past(&self, robot: &RobotId, t_ns: u64, now: &[f32]) -> Vec<f32> {
        let mut map = self
            .states
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let q = map.entry(robot.as_str().to_owned()).or_default();
        if q.back().is_some_and(|(t, _)| *t > t_ns) {
            q.clear();
        }
        q.push_back((t_ns, now.to_vec()));
        let target = t_ns.saturating_sub(self.span_ns);
        while q.len() >= 2 && q[1].0 <= target {
            q.pop_front();
        }
        q.front().map_or_else(|| now.to_vec(), |(_, s)| s.clone())
    }
}

impl ObservationCheck {
    /// The checks for a checkpoint (a policy with recent motion gets an empty history).
    pub fn new(meta: &CheckpointMeta, period_s: f64) -> Self {
        let frames = meta.dataset.history_frames;
        Self {
            spec: meta.spec.clone(),
            joint_names: meta.spec.joint_names(),
            cameras: meta.cameras.clone(),
            height: meta.act.image_height,
            width: meta.act.image_width,
            norm: meta.norm.clone(),
            history: (frames > 0).then(|| History {
                span_ns: (frames as f64 * period_s * 1e9).round() as u64,
                states: Arc::default(),
            }),
            elapsed_time: meta.dataset.elapsed_time,
            rest: meta.dataset.rest_clock.then(|| RestClock {
                rule: crate::dataset::RestRule::new(&meta.spec, &meta.dataset),
                robots: Arc::default(),
            }),
        }
    }

    /// Decodes, checks and prepares the payload of a sample received on `key`.
    pub fn prepare_bytes(
        &self,
        key: &str,
        payload: &[u8],
        arrived: Instant,
    ) -> Result<Prepared, Rejection> {
        let Some((robot, Stream::Observation)) = Stream::parse_key(key) else {
            return Err(Rejection {
                robot: None,
                reason: format!("key expression {key} is not bilat/<robot>/observation"),
            });
        };
        let obs: Observation = cdr::decode(payload).map_err(|e| Rejection {
            robot: Some(robot.clone()),
            reason: format!("undecodable ({} bytes): {e}", payload.len()),
        })?;
        self.prepare(robot, &obs, arrived)
    }

    /// Checks a decoded observation of `robot` and prepares its inputs.
    pub fn prepare(
        &self,
        robot: RobotId,
        obs: &Observation,
        arrived: Instant,
    ) -> Result<Prepared, Rejection> {
        match self.inputs(&robot, obs) {
            Ok((state_raw, state, images)) => Ok(Prepared {
                robot,
                stamp: obs.header.stamp,
                seq: obs.seq,
                sent_wall_ns: obs.sent_wall_ns,
                instruction: obs.instruction.clone(),
                state,
                state_raw,
                images,
                arrived,
            }),
            Err(reason) => Err(Rejection {
                robot: Some(robot),
                reason,
            }),
        }
    }

    /// Raw state, normalised state and images of an observation.
    #[allow(clippy::type_complexity)]
    fn inputs(
        &self,
        robot: &RobotId,
        obs: &Observation,
    ) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>), String> {
        if obs.header.frame_id != robot.as_str() {
            return Err(format!(
                "frame_id {:?} is not the robot of the key expression ({robot})",
                obs.header.frame_id
            ));
        }
        if obs.robot_model != self.spec.model {
            return Err(format!(
                "robot model {:?}, the policy drives {:?}",
                obs.robot_model, self.spec.model
            ));
        }
        if obs.instruction.len() > MAX_INSTRUCTION_BYTES {
            return Err(format!(
                "instruction of {} bytes (at most {MAX_INSTRUCTION_BYTES})",
                obs.instruction.len()
            ));
        }
        let js = &obs.follower;
        if js.name != self.joint_names {
            return Err(format!(
                "follower joints {:?}, the policy's robot has {:?}",
                js.name, self.joint_names
            ));
        }
        let dof = self.joint_names.len();
        if js.position.len() != dof || js.velocity.len() != dof || js.effort.len() != dof {
            return Err(format!(
                "follower has {}/{}/{} position/velocity/effort values for {dof} joints",
                js.position.len(),
                js.velocity.len(),
                js.effort.len()
            ));
        }
        let mut state: Vec<f32> = js
            .position
            .iter()
            .chain(&js.velocity)
            .chain(&js.effort)
            .map(|v| *v as f32)
            .collect();
        if let Some(i) = state.iter().position(|v| !v.is_finite()) {
            return Err(format!("follower state value {i} is not finite"));
        }
        let state_raw = state.clone();
        self.norm.normalize_state(&mut state);
        let (h, w) = (self.height, self.width);
        let mut images = vec![0.0_f32; self.cameras.len() * 3 * h * w];
        for (c, name) in self.cameras.iter().enumerate() {
            // By name: the policy may see fewer cameras than the edge sends (`train --cameras`).
            let Some(img) = obs.images.iter().find(|i| i.header.frame_id == *name) else {
                return Err(format!(
                    "no image from camera {name:?}, which the policy takes (the observation has {})",
                    obs.images
                        .iter()
                        .map(|i| format!("{:?}", i.header.frame_id))
                        .collect::<Vec<_>>()
                        .join(", ")
                ));
            };
            if img.encoding != "rgb8" {
                return Err(format!(
                    "camera {name}: encoding {:?}, the policy takes rgb8",
                    img.encoding
                ));
            }
            if img.height as usize != h || img.width as usize != w {
                return Err(format!(
                    "camera {name}: {}×{} px, the policy takes {w}×{h}",
                    img.width, img.height
                ));
            }
            if img.step as usize != 3 * w || img.data.len() != 3 * w * h {
                return Err(format!(
                    "camera {name}: step {} and {} bytes for {w}×{h} rgb8 (want step {} and {} bytes)",
                    img.step,
                    img.data.len(),
                    3 * w,
                    3 * w * h
                ));
            }
            let plane = 3 * h * w;
            crate::dataset::rgb8_to_chw(&img.data, &mut images[c * plane..(c + 1) * plane]);
        }
        // Last, so that only observations that pass every check enter the history.
        if let Some(h) = &self.history {
            let past = h.past(robot, obs.header.stamp.as_nanos(), &state_raw);
            crate::dataset::push_motion(&mut state, &past, &state_raw, &self.norm);
        }
        if self.elapsed_time {
            // The edge's clock restarts at every trial, as a recording's does.
            let t_s = obs.header.stamp.as_nanos() as f64 * 1e-9;
            crate::dataset::push_elapsed(&mut state, t_s);
        }
        if let Some(clock) = &self.rest {
            let rest_s = clock.rest_s(robot, obs.header.stamp.as_nanos(), &state_raw);
            crate::dataset::push_rest_clock(&mut state, rest_s);
        }
        Ok((state_raw, state, images))
    }
}

/// The policy (one checkpoint, or the members of an ensemble, whose predictions are
/// averaged), its text encoder and what an [`ActionChunk`] needs besides the prediction.
pub struct Model {
    /// At least one; the members agree in everything but their weights
    /// ([`checkpoint::read_meta`]).
    members: Vec<Policy>,
    cache: EmbeddingCache,
    id: String,
    period_s: f64,
    joint_names: Vec<String>,
    device: Device,
    workers: usize,
    check: ObservationCheck,
}

/// The outcome of one forward pass.
#[derive(Debug, Clone, Default)]
pub struct Pass {
    /// One chunk per robot answered, in input order (frame_id = robot id).
    pub chunks: Vec<(RobotId, ActionChunk)>,
    /// Inputs left out because their instruction could not be embedded.
    pub rejected: Vec<Rejection>,
}

impl Model {
    /// Wraps a loaded policy and the encoder it was trained with (refused otherwise);
    /// `period_s` is the time between actions written into each chunk. The model id hashes
    /// the checkpoint's weights file.
    pub fn new(policy: Policy, cache: EmbeddingCache, period_s: f64) -> Result<Self, BrainError> {
        let dir = policy.dir.clone();
        Self::ensemble(&dir, vec![policy], cache, period_s)
    }

    /// The members of the model folder `dir` ([`checkpoint::load_members`]; one member is
    /// a plain checkpoint): each chunk is the mean of the members' predictions. The model id
    /// names the folder and hashes every member's weights.
    pub fn ensemble(
        dir: &Path,
        members: Vec<Policy>,
        cache: EmbeddingCache,
        period_s: f64,
    ) -> Result<Self, BrainError> {
        let Some(policy) = members.first() else {
            return Err(BrainError::Checkpoint("an ensemble without members".into()));
        };
        for m in &members[1..] {
            if let Some(what) = checkpoint::member_difference(&policy.meta, &m.meta) {
                return Err(BrainError::Checkpoint(format!(
                    "ensemble member {} differs from {} in its {what}",
                    m.dir.display(),
                    policy.dir.display()
                )));
            }
        }
        policy.meta.check_encoder(cache.identity())?;
        if cache.dim() != policy.meta.act.language_dim {
            return Err(BrainError::Checkpoint(format!(
                "the encoder gives {} dims, the model takes {}",
                cache.dim(),
                policy.meta.act.language_dim
            )));
        }
        if !(period_s.is_finite() && period_s > 0.0) {
            return Err(BrainError::Config(format!(
                "period {period_s} s: must be positive"
            )));
        }
        let id = model_id(dir)?;
        let joint_names = policy.meta.spec.joint_names();
        let check = ObservationCheck::new(&policy.meta, period_s);
        Ok(Self {
            check,
            members,
            cache,
            id,
            period_s,
            joint_names,
            device: Device::Cpu,
            workers: 1,
        })
    }

    /// Splits each batched pass over up to `workers` threads (default 1; see
    /// `act::parallel`).
    #[must_use]
    pub fn with_workers(mut self, workers: usize) -> Self {
        self.workers = workers.max(1);
        self
    }

    /// `<folder>@<sha8>`.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// The checkpoint's metadata (an ensemble's first member's).
    pub fn meta(&self) -> &CheckpointMeta {
        &self.members[0].meta
    }

    /// How many models are averaged (1 for a plain checkpoint).
    pub fn members(&self) -> usize {
        self.members.len()
    }

    /// The encoder's identity.
    pub fn encoder(&self) -> &text::EncoderIdentity {
        self.cache.identity()
    }

    /// How many distinct instructions have been embedded so far.
    pub fn instructions_embedded(&self) -> usize {
        self.cache.len()
    }

    /// The checks for this model's observations; the clones of one share the robots'
    /// recent states (a policy with recent motion).
    pub fn check(&self) -> ObservationCheck {
        self.check.clone()
    }

    /// One batched forward pass over `inputs` (any number ≥ 1): a chunk per input, with
    /// `queue_s` measured from each input's arrival to the start of this call and `model_s`
    /// the duration of the whole call.
    pub fn infer(&mut self, inputs: &[Prepared]) -> Result<Pass, BrainError> {
        let start = Instant::now();
        let mut pass = Pass::default();
        let lang_dim = self.cache.dim();
        let mut language = Vec::with_capacity(inputs.len() * lang_dim);
        let mut used: Vec<&Prepared> = Vec::with_capacity(inputs.len());
        for p in inputs {
            if lang_dim > 0 {
                match self.cache.get(&p.instruction) {
                    Ok(v) => language.extend_from_slice(v),
                    Err(e) => {
                        pass.rejected.push(Rejection {
                            robot: Some(p.robot.clone()),
                            reason: format!(
                                "instruction {:?} cannot be embedded: {e}",
                                p.instruction
                            ),
                        });
                        continue;
                    }
                }
            }
            used.push(p);
        }
        let b = used.len();
        if b == 0 {
            return Ok(pass);
        }
        let meta = &self.members[0].meta;
        let cfg = &meta.act;
        let d = cfg.state_dim;
        let state: Vec<f32> = used.iter().flat_map(|p| p.state.iter().copied()).collect();
        let images: Vec<f32> = used.iter().flat_map(|p| p.images.iter().copied()).collect();
        let state = Tensor::from_vec(state, (b, d), &self.device)?;
        let images = Tensor::from_vec(
            images,
            (b, cfg.cameras, 3, cfg.image_height, cfg.image_width),
            &self.device,
        )?;
        let language = if lang_dim == 0 {
            None
        } else {
            Some(Tensor::from_vec(language, (b, lang_dim), &self.device)?)
        };
        // The members share one normalisation, so their mean is taken in normalised units.
        let mut out: Option<Tensor> = None;
        for m in &self.members {
            let y = m
                .model
                .predict_parallel(&state, &images, language.as_ref(), self.workers)?;
            out = Some(match out {
                Some(sum) => (sum + y)?,
                None => y,
            });
        }
        let out = out.ok_or_else(|| BrainError::Checkpoint("no members".into()))?;
        let out = if self.members.len() > 1 {
            (out / self.members.len() as f64)?
        } else {
            out
        };
        let (_, k, a) = out.dims3()?;
        let mut values: Vec<f32> = out.flatten_all()?.to_vec1()?;
        for (chunk, p) in values.chunks_exact_mut(k * a).zip(&used) {
            for row in chunk.chunks_exact_mut(a) {
                meta.norm.denormalize_action(row, &p.state_raw);
            }
        }
        let dof = self.joint_names.len();
        let model_s = start.elapsed().as_secs_f64();
        for (i, p) in used.iter().enumerate() {
            let chunk = &values[i * k * a..(i + 1) * k * a];
            let mut angle = Vec::with_capacity(k * dof);
            let mut velocity = Vec::with_capacity(k * dof);
            let mut torque = Vec::with_capacity(k * dof);
            for step in chunk.chunks_exact(a) {
                angle.extend(step[..dof].iter().map(|v| f64::from(*v)));
                velocity.extend(step[dof..2 * dof].iter().map(|v| f64::from(*v)));
                torque.extend(step[2 * dof..3 * dof].iter().map(|v| f64::from(*v)));
            }
            pass.chunks.push((
                p.robot.clone(),
                ActionChunk {
                    header: Header {
                        stamp: p.stamp,
                        frame_id: p.robot.to_string(),
                    },
                    observation_seq: p.seq,
                    observation_sent_wall_ns: p.sent_wall_ns,
                    model_id: self.id.clone(),
                    period_s: self.period_s,
                    steps: k as u32,
                    joint_names: self.joint_names.clone(),
                    angle,
                    velocity,
                    torque,
                    queue_s: start.saturating_duration_since(p.arrived).as_secs_f64(),
                    model_s,
                    batch_size: b as u32,
                },
            ));
        }
        Ok(pass)
    }
}

/// Options of [`Server::start`].
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Robots served: comma-separated robot ids or globs (`*` = any characters, e.g. `cell-*`);
    /// `*` = every robot.
    pub robots: String,
    /// Brain id for the liveliness token `bilat/@brain/<id>`.
    pub brain_id: String,
    /// At most this many robots per forward pass (≥ 1).
    pub max_batch: usize,
    /// Log a stats line at info this often (`None`: never).
    pub stats_every: Option<Duration>,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            robots: "*".to_owned(),
            brain_id: format!("brain-{}", std::process::id()),
            max_batch: 16,
            stats_every: Some(Duration::from_secs(10)),
        }
    }
}

/// Zenoh key expressions of the observations of `robots` (see [`ServeOptions::robots`]).
pub fn observation_keys(robots: &str) -> Result<Vec<String>, ServeError> {
    let mut keys = Vec::new();
    for pat in robots.split(',').map(str::trim) {
        let bad = |why: &str| {
            ServeError::Setup(format!(
                "--robots {pat:?}: {why} (use robot ids or globs of A-Z, a-z, 0-9, '_', '-' and '*', separated by commas)"
            ))
        };
        if pat.is_empty() {
            return Err(bad("empty"));
        }
        let chunk = if pat == "*" {
            "*".to_owned()
        } else if pat.contains('*') {
            if pat.contains("**") {
                return Err(bad("`**` is not a robot glob"));
            }
            keys::RobotId::new(&pat.replace('*', "x")).map_err(|e| bad(&e.to_string()))?;
            // Zenoh: `*` is a whole chunk, `$*` any characters within one.
            pat.replace('*', "$*")
        } else {
            RobotId::new(pat).map_err(|e| bad(&e.to_string()))?;
            pat.to_owned()
        };
        let key = format!("{}/{chunk}/{}", keys::ROOT, Stream::Observation.path());
        zenoh::key_expr::KeyExpr::try_from(key.clone()).map_err(|e| bad(&e.to_string()))?;
        keys.push(key);
    }
    Ok(keys)
}

/// Counters of a running server.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ServeStats {
    /// Observation samples received.
    pub received: u64,
    /// Of those, rejected (see the module docs).
    pub rejected: u64,
    /// Valid observations replaced by a newer one of the same robot before a pass took them.
    pub superseded: u64,
    /// Action chunks published.
    pub published: u64,
    /// Zenoh put failures.
    pub publish_errors: u64,
    /// Forward passes run.
    pub passes: u64,
    /// Forward passes that failed (logged at error; their observations are dropped).
    pub failed_passes: u64,
    /// Observations answered in all passes (mean batch = `batched / passes`).
    pub batched: u64,
    /// Sum of the durations of the passes [s].
    pub model_s: f64,
    /// Distinct robots answered so far.
    pub robots: usize,
    /// Distinct instructions embedded so far.
    pub instructions: usize,
    /// The last rejection, for people.
    pub last_rejection: Option<String>,
}

impl ServeStats {
    /// Mean robots per pass.
    pub fn mean_batch(&self) -> f64 {
        if self.passes == 0 {
            0.0
        } else {
            self.batched as f64 / self.passes as f64
        }
    }

    /// Mean pass duration [ms].
    pub fn mean_model_ms(&self) -> f64 {
        if self.passes == 0 {
            0.0
        } else {
            self.model_s * 1e3 / self.passes as f64
        }
    }
}

impl fmt::Display for ServeStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} observations ({} rejected, {} superseded), {} chunks to {} robots in {} passes (mean batch {:.2}, {:.1} ms per pass){}",
            self.received,
            self.rejected,
            self.superseded,
            self.published,
            self.robots,
            self.passes,
            self.mean_batch(),
            self.mean_model_ms(),
            match self.publish_errors + self.failed_passes {
                0 => String::new(),
                _ => format!(
                    ", {} put errors, {} failed passes",
                    self.publish_errors, self.failed_passes
                ),
            }
        )
    }
}

#[derive(Default)]
struct Pending {
    by_robot: HashMap<RobotId, Prepared>,
    stop: bool,
}

struct WarnLimit {
    last: Option<Instant>,
    suppressed: u64,
}

struct Shared {
    pending: Mutex<Pending>,
    wake: Condvar,
    stats: Mutex<ServeStats>,
    warn: Mutex<WarnLimit>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // Nothing here can leave the data inconsistent when a holder panics: keep serving.
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Shared {
    fn reject(&self, r: &Rejection) {
        {
            let mut s = lock(&self.stats);
            s.rejected += 1;
            s.last_rejection = Some(r.to_string());
        }
        let mut w = lock(&self.warn);
        let now = Instant::now();
        if w.last
            .is_none_or(|t| now.duration_since(t) >= WARN_INTERVAL)
        {
            if w.suppressed > 0 {
                tracing::warn!("{r} ({} more rejections not logged)", w.suppressed);
            } else {
                tracing::warn!("{r}");
            }
            w.last = Some(now);
            w.suppressed = 0;
        } else {
            w.suppressed += 1;
        }
    }

    fn on_sample(&self, check: &ObservationCheck, key: &str, payload: &[u8]) {
        let arrived = Instant::now();
        lock(&self.stats).received += 1;
        match check.prepare_bytes(key, payload, arrived) {
            Ok(p) => {
                let replaced = lock(&self.pending)
                    .by_robot
                    .insert(p.robot.clone(), p)
                    .is_some();
                if replaced {
                    lock(&self.stats).superseded += 1;
                }
                self.wake.notify_one();
            }
            Err(r) => self.reject(&r),
        }
    }
}

/// A running server: the subscribers, the liveliness token and the inference thread. Dropping
/// it stops it (as [`Server::stop`] does).
pub struct Server {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    token: Option<zenoh::liveliness::LivelinessToken>,
    keys: Vec<String>,
    liveliness: String,
}

impl Server {
    /// Declares the liveliness token, the observation subscribers and starts the inference
    /// thread. Returns once all are declared.
    pub fn start(
        model: Model,
        session: &zenoh::Session,
        opts: &ServeOptions,
    ) -> Result<Self, ServeError> {
        keys::check_brain_id(&opts.brain_id)
            .map_err(|e| ServeError::Setup(format!("--brain-id: {e}")))?;
        if opts.max_batch == 0 {
            return Err(ServeError::Setup("--max-batch must be at least 1".into()));
        }
        let keys = observation_keys(&opts.robots)?;
        let shared = Arc::new(Shared {
            pending: Mutex::new(Pending::default()),
            wake: Condvar::new(),
            stats: Mutex::new(ServeStats::default()),
            warn: Mutex::new(WarnLimit {
                last: None,
                suppressed: 0,
            }),
        });
        let check = Arc::new(model.check());
        let thread = {
            let shared = Arc::clone(&shared);
            let session = session.clone();
            let (max_batch, every) = (opts.max_batch, opts.stats_every);
            std::thread::Builder::new()
                .name("bilat-serve".into())
                .spawn(move || inference_loop(model, &session, &shared, max_batch, every))
                .map_err(|e| ServeError::Setup(format!("cannot spawn the inference thread: {e}")))?
        };
        let mut server = Self {
            shared,
            thread: Some(thread),
            subscribers: Vec::new(),
            token: None,
            keys: keys.clone(),
            liveliness: keys::brain_liveliness(&opts.brain_id),
        };
        for key in keys {
            let shared = Arc::clone(&server.shared);
            let check = Arc::clone(&check);
            let sub = session
                .declare_subscriber(key.clone())
                .callback(move |sample| {
                    let payload = sample.payload().to_bytes();
                    shared.on_sample(&check, sample.key_expr().as_str(), &payload);
                })
                .wait()
                .map_err(|e| ServeError::Setup(format!("cannot subscribe to {key}: {e}")))?;
            server.subscribers.push(sub);
        }
        let token = session
            .liveliness()
            .declare_token(server.liveliness.clone())
            .wait()
            .map_err(|e| {
                ServeError::Setup(format!(
                    "cannot declare the liveliness token {}: {e}",
                    server.liveliness
                ))
            })?;
        server.token = Some(token);
        Ok(server)
    }

    /// The counters so far.
    pub fn stats(&self) -> ServeStats {
        lock(&self.shared.stats).clone()
    }

    /// The key expressions subscribed to.
    pub fn keys(&self) -> &[String] {
        &self.keys
    }

    /// The liveliness token's key expression.
    pub fn liveliness_key(&self) -> &str {
        &self.liveliness
    }

    /// Stops: undeclares the subscribers and the token, lets the pass in progress finish,
    /// joins the inference thread; returns the final counters.
    pub fn stop(mut self) -> ServeStats {
        self.shutdown();
        self.stats()
    }

    fn shutdown(&mut self) {
        for s in self.subscribers.drain(..) {
            if let Err(e) = s.undeclare().wait() {
                tracing::debug!("undeclaring a subscriber: {e}");
            }
        }
        if let Some(t) = self.token.take()
            && let Err(e) = t.undeclare().wait()
        {
            tracing::debug!("undeclaring the liveliness token: {e}");
        }
        lock(&self.shared.pending).stop = true;
        self.shared.wake.notify_all();
        if let Some(t) = self.thread.take()
            && t.join().is_err()
        {
            tracing::error!("the inference thread panicked");
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Takes the oldest pending observations (at most `max`); waits until there is one, the stop
/// flag, or `until`. `None` = stop.
fn take_batch(shared: &Shared, max: usize, until: Option<Instant>) -> Option<Vec<Prepared>> {
    let mut p = lock(&shared.pending);
    loop {
        if p.stop {
            return None;
        }
        if !p.by_robot.is_empty() {
            let mut robots: Vec<(Instant, RobotId)> = p
                .by_robot
                .values()
                .map(|x| (x.arrived, x.robot.clone()))
                .collect();
            robots.sort();
            return Some(
                robots
                    .into_iter()
                    .take(max)
                    .filter_map(|(_, r)| p.by_robot.remove(&r))
                    .collect(),
            );
        }
        match until {
            None => p = shared.wake.wait(p).unwrap_or_else(PoisonError::into_inner),
            Some(t) => {
                let now = Instant::now();
                if now >= t {
                    return Some(Vec::new());
                }
                p = shared
                    .wake
                    .wait_timeout(p, t - now)
                    .unwrap_or_else(PoisonError::into_inner)
                    .0;
            }
        }
    }
}

fn inference_loop(
    mut model: Model,
    session: &zenoh::Session,
    shared: &Shared,
    max_batch: usize,
    stats_every: Option<Duration>,
) {
    let mut publishers: HashMap<RobotId, zenoh::pubsub::Publisher<'static>> = HashMap::new();
    let mut buf = Vec::new();
    let mut next_stats = stats_every.map(|d| Instant::now() + d);
    let mut logged = ServeStats::default();
    while let Some(batch) = take_batch(shared, max_batch, next_stats) {
        if let (Some(t), Some(every)) = (next_stats, stats_every)
            && Instant::now() >= t
        {
            let s = lock(&shared.stats).clone();
            if s != logged {
                tracing::info!("serve: {s}");
                logged = s;
            }
            next_stats = Some(Instant::now() + every);
        }
        if batch.is_empty() {
            continue;
        }
        let n = batch.len() as u64;
        let pass = match model.infer(&batch) {
            Ok(p) => p,
            Err(e) => {
                tracing::error!("forward pass over {n} observations failed: {e}");
                let mut s = lock(&shared.stats);
                s.passes += 1;
                s.failed_passes += 1;
                continue;
            }
        };
        for r in &pass.rejected {
            shared.reject(r);
        }
        let mut published = 0;
        let mut errors = 0;
        let model_s = pass.chunks.first().map_or(0.0, |(_, c)| c.model_s);
        let answered = pass.chunks.len() as u64;
        for (robot, chunk) in &pass.chunks {
            if !publishers.contains_key(robot) {
                let key = Stream::ActionChunk.key(robot);
                match session
                    .declare_publisher(key.clone())
                    .congestion_control(zenoh::qos::CongestionControl::Drop)
                    .express(true)
                    .wait()
                {
                    Ok(p) => {
                        publishers.insert(robot.clone(), p);
                    }
                    Err(e) => {
                        tracing::error!("cannot declare a publisher on {key}: {e}");
                        errors += 1;
                        continue;
                    }
                }
            }
            let Some(p) = publishers.get(robot) else {
                continue;
            };
            if let Err(e) = cdr::encode_into(chunk, &mut buf) {
                tracing::error!("cannot encode a chunk for {robot}: {e}");
                errors += 1;
                continue;
            }
            match p.put(buf.as_slice()).wait() {
                Ok(()) => published += 1,
                Err(e) => {
                    tracing::warn!("put on {}: {e}", p.key_expr());
                    errors += 1;
                }
            }
        }
        let mut s = lock(&shared.stats);
        s.passes += u64::from(answered > 0);
        s.batched += answered;
        s.model_s += model_s;
        s.published += published;
        s.publish_errors += errors;
        s.robots = publishers.len();
        s.instructions = model.instructions_embedded();
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use std::net::TcpListener;

    use bilat_schemas::msg::{Image, JointState};
    use bilat_schemas::net::{NetArgs, open_session};
    use candle_nn::{VarBuilder, VarMap};

    use super::*;
    use crate::act::{Act, ActConfig, Backbone};
    use crate::checkpoint::FORMAT_VERSION;
    use crate::dataset::DatasetConfig;

    const CAMS: [&str; 2] = ["overhead", "side"];
    const HW: usize = 16;

    fn tiny_checkpoint(name: &str, encoder: EncoderKind) -> PathBuf {
        tiny_policy(name, encoder, &CAMS, DatasetConfig::default())
    }

    /// A tiny policy that sees `cameras` (the observations carry [`CAMS`]) and the extra
    /// inputs `dataset` asks for (recent motion, elapsed time).
    fn tiny_policy(
        name: &str,
        encoder: EncoderKind,
        cameras: &[&str],
        dataset: DatasetConfig,
    ) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("bilat-serve-{name}-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        let spec = RobotSpec::open_manipulator_x();
        let d = spec.state_dim();
        let enc = text::load(&EncoderConfig::new(encoder)).unwrap();
        let identity = enc.identity().clone();
        let act = ActConfig {
            hidden: 16,
            heads: 2,
            encoder_layers: 1,
            decoder_layers: 1,
            cvae_layers: 1,
            feedforward: 32,
            chunk: 4,
            latent: 4,
            backbone: Backbone::Narrow {
                channels: vec![4, 8],
            },
            image_height: HW,
            image_width: HW,
            cameras: cameras.len(),
            state_dim: crate::dataset::input_dim(d, &dataset),
            action_dim: d,
            language_dim: identity.dim,
            ..ActConfig::cpu()
        };
        let meta = CheckpointMeta {
            format_version: FORMAT_VERSION,
            act,
            norm: Normalization {
                state_mean: (0..d).map(|i| 0.1 * i as f32).collect(),
                state_std: vec![2.0; d],
                action_mean: (0..d).map(|i| -0.05 * i as f32).collect(),
                action_std: vec![3.0; d],
                // Angles and velocities relative to the follower, torques absolute.
                action_relative: (0..d).map(|i| i < 2 * d / 3).collect(),
                language_mean: Vec::new(),
            },
            encoder: identity,
            spec,
            cameras: cameras.iter().map(|s| (*s).to_owned()).collect(),
            instructions: vec!["softly grasp the cup".into()],
            dataset,
            step: 1,
            val_l1: None,
        };
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &Device::Cpu);
        Act::new(&meta.act, vb).unwrap();
        checkpoint::save(&dir, &varmap, &meta).unwrap();
        dir
    }

    fn model(dir: &Path) -> Model {
        let policy = checkpoint::load(dir, &Device::Cpu).unwrap();
        let cache = encoder_for(&policy.meta, None).unwrap();
        Model::new(policy, cache, DEFAULT_PERIOD_S).unwrap()
    }

    fn observation(robot: &str, seq: u64, instruction: &str) -> Observation {
        let spec = RobotSpec::open_manipulator_x();
        let dof = spec.dof();
        let f = |k: usize| {
            (0..dof)
                .map(|j| ((seq as usize * 7 + j * 3 + k) as f64 * 0.3).sin())
                .collect::<Vec<_>>()
        };
        Observation {
            header: Header {
                stamp: Time::from_secs_f64(seq as f64 * 0.01),
                frame_id: robot.to_owned(),
            },
            seq,
            sent_wall_ns: 1_000 + seq,
            instruction: instruction.to_owned(),
            robot_model: spec.model.clone(),
            follower: JointState {
                header: Header::default(),
                name: spec.joint_names(),
                position: f(0),
                velocity: f(1),
                effort: f(2),
            },
            images: CAMS
                .iter()
                .enumerate()
                .map(|(c, name)| Image {
                    header: Header {
                        stamp: Time::default(),
                        frame_id: (*name).to_owned(),
                    },
                    height: HW as u32,
                    width: HW as u32,
                    encoding: "rgb8".into(),
                    is_bigendian: 0,
                    step: 3 * HW as u32,
                    data: (0..3 * HW * HW)
                        .map(|i| ((i * 31 + c * 17 + seq as usize * 5) % 256) as u8)
                        .collect(),
                })
                .collect(),
        }
    }

    fn prepared(m: &Model, robot: &str, seq: u64, instruction: &str) -> Prepared {
        m.check()
            .prepare(
                RobotId::new(robot).unwrap(),
                &observation(robot, seq, instruction),
                Instant::now(),
            )
            .unwrap()
    }

    /// The chunk `m` answers `p` with, alone in its pass.
    fn chunk_for(m: &mut Model, p: &Prepared) -> ActionChunk {
        m.infer(std::slice::from_ref(p)).unwrap().chunks.remove(0).1
    }

    fn max_diff(a: &ActionChunk, b: &ActionChunk) -> f64 {
        a.angle
            .iter()
            .chain(&a.velocity)
            .chain(&a.torque)
            .zip(b.angle.iter().chain(&b.velocity).chain(&b.torque))
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    }

    /// An ensemble's chunk is the mean of its members' chunks (relative actions are
    /// denormalised against the same follower state, so the mean commutes with it), and its
    /// id names the ensemble's folder.
    #[test]
    fn an_ensemble_serves_the_mean_of_its_members() {
        let a = tiny_checkpoint("member-a", EncoderKind::Hashed);
        let b = tiny_checkpoint("member-b", EncoderKind::Hashed);
        let dir = std::env::temp_dir().join(format!("bilat-serve-ens-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let rel = |p: &Path| Path::new("..").join(p.file_name().unwrap());
        checkpoint::write_ensemble(&dir, &[rel(&a), rel(&b)]).unwrap();
        let members = checkpoint::load_members(&dir, &Device::Cpu).unwrap();
        let cache = encoder_for(&members[0].meta, None).unwrap();
        let mut ens = Model::ensemble(&dir, members, cache, DEFAULT_PERIOD_S).unwrap();
        assert_eq!(ens.members(), 2);
        let (mut ma, mut mb) = (model(&a), model(&b));
        let input = prepared(&ens, "cell-1", 3, "softly grasp the cup");
        let mean = chunk_for(&mut ens, &input);
        let ca = chunk_for(&mut ma, &input);
        let cb = chunk_for(&mut mb, &input);
        assert!(
            max_diff(&ca, &cb) > 1e-3,
            "the members must differ for this test"
        );
        let halfway = ActionChunk {
            angle: ca
                .angle
                .iter()
                .zip(&cb.angle)
                .map(|(x, y)| 0.5 * (x + y))
                .collect(),
            velocity: ca
                .velocity
                .iter()
                .zip(&cb.velocity)
                .map(|(x, y)| 0.5 * (x + y))
                .collect(),
            torque: ca
                .torque
                .iter()
                .zip(&cb.torque)
                .map(|(x, y)| 0.5 * (x + y))
                .collect(),
            ..ca.clone()
        };
        let diff = max_diff(&mean, &halfway);
        assert!(diff < 1e-4, "ensemble vs mean of members: {diff}");
        assert!(
            mean.model_id.starts_with("bilat-serve-ens-"),
            "{}",
            mean.model_id
        );
        assert_ne!(mean.model_id, ca.model_id);
        for d in [&a, &b, &dir] {
            std::fs::remove_dir_all(d).ok();
        }
    }

    #[test]
    fn a_batched_pass_gives_the_same_chunks_as_one_by_one() {
        let dir = tiny_checkpoint("batch", EncoderKind::Hashed);
        let mut m = model(&dir);
        let inputs = vec![
            prepared(&m, "cell-1", 3, "softly grasp the cup"),
            prepared(&m, "cell-2", 9, "strongly grasp the cup"),
            prepared(&m, "cell-3", 20, "softly grasp the cup"),
        ];
        let all = m.infer(&inputs).unwrap();
        assert!(all.rejected.is_empty());
        assert_eq!(all.chunks.len(), 3);
        let dof = 5;
        for (input, (robot, chunk)) in inputs.iter().zip(&all.chunks) {
            assert_eq!(robot, &input.robot);
            assert_eq!(chunk.header.frame_id, input.robot.as_str());
            assert_eq!(chunk.header.stamp, input.stamp);
            assert_eq!(chunk.observation_seq, input.seq);
            assert_eq!(chunk.observation_sent_wall_ns, input.sent_wall_ns);
            assert_eq!(chunk.batch_size, 3);
            assert_eq!(chunk.steps, 4);
            assert_eq!(chunk.period_s, DEFAULT_PERIOD_S);
            assert_eq!(chunk.joint_names.len(), dof);
            for v in [&chunk.angle, &chunk.velocity, &chunk.torque] {
                assert_eq!(v.len(), 4 * dof);
                assert!(v.iter().all(|x| x.is_finite()));
            }
            let (name, hash) = chunk.model_id.split_once('@').unwrap();
            assert!(name.starts_with("bilat-serve-batch"), "{}", chunk.model_id);
            assert_eq!(hash.len(), 8);
            let one = m.infer(std::slice::from_ref(input)).unwrap();
            assert_eq!(one.chunks[0].1.batch_size, 1);
            let diff = max_diff(&one.chunks[0].1, chunk);
            assert!(diff < 1e-4, "batched vs alone differ by {diff}");
        }
        // Different robots' observations give different chunks (the batch is not mixed up).
        assert!(max_diff(&all.chunks[0].1, &all.chunks[1].1) > 1e-4);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_policy_seeing_fewer_cameras_takes_them_by_name() {
        let all_dir = tiny_checkpoint("cams-all", EncoderKind::None);
        let all = model(&all_dir);
        let plane = 3 * HW * HW;
        let full = prepared(&all, "cell-1", 5, "x");
        for (name, cameras) in [("cams-side", vec!["side"]), ("cams-none", vec![])] {
            let dir = tiny_policy(name, EncoderKind::None, &cameras, DatasetConfig::default());
            let mut m = model(&dir);
            let p = prepared(&m, "cell-1", 5, "x");
            let want: &[f32] = if cameras.is_empty() {
                &[]
            } else {
                &full.images[plane..2 * plane]
            };
            assert_eq!(p.images, want, "{name}");
            let out = m.infer(std::slice::from_ref(&p)).unwrap();
            assert_eq!(out.chunks.len(), 1, "{name}");
            assert!(out.chunks[0].1.angle.iter().all(|x| x.is_finite()));
            std::fs::remove_dir_all(&dir).ok();
        }
        std::fs::remove_dir_all(&all_dir).ok();
    }

    #[test]
    fn a_policy_with_recent_motion_gets_each_robots_state_of_n_frames_ago() {
        let dir = tiny_policy(
            "history",
            EncoderKind::None,
            &CAMS,
            DatasetConfig {
                history_frames: 3,
                ..DatasetConfig::default()
            },
        );
        let mut m = model(&dir);
        let d = RobotSpec::open_manipulator_x().state_dim();
        // Every `prepared` takes a fresh clone of the model's check: the clones share one
        // history, or none of the motions below would be measured from earlier frames.
        let at = |robot: &str, seq: u64| prepared(&m, robot, seq, "x");
        let std = &m.meta().norm.state_std;
        let motion = |p: &Prepared, past: &Prepared| -> Vec<f32> {
            assert_eq!(p.state.len(), 2 * d);
            (0..d)
                .map(|i| p.state[d + i] - (past.state_raw[i] - p.state_raw[i]) / std[i])
                .collect()
        };
        let zero = |v: Vec<f32>| v.iter().all(|x| x.abs() < 1e-6);
        // Frames 0–2: the past is frame 0 (the start); from frame 3 on, three frames back.
        let p: Vec<Prepared> = (0..6).map(|k| at("cell-1", k)).collect();
        assert!(zero(motion(&p[0], &p[0])) && zero(motion(&p[2], &p[0])));
        assert!(zero(motion(&p[5], &p[2])));
        // Another robot has its own history; a stamp going back is a new trial.
        assert!(zero(motion(&at("cell-2", 4), &at("cell-2", 4))));
        let restart = at("cell-1", 1);
        assert!(zero(motion(&restart, &restart)));
        // The model runs on the wider input.
        let again = at("cell-1", 4);
        assert!(zero(motion(&again, &restart)));
        let out = m.infer(std::slice::from_ref(&again)).unwrap();
        assert_eq!(out.chunks.len(), 1);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_policy_with_elapsed_time_gets_the_observation_stamp() {
        let dir = tiny_policy(
            "elapsed",
            EncoderKind::None,
            &CAMS,
            DatasetConfig {
                elapsed_time: true,
                ..DatasetConfig::default()
            },
        );
        let mut m = model(&dir);
        let d = RobotSpec::open_manipulator_x().state_dim();
        for seq in [0, 150, 3] {
            // Stamps seq × 10 ms (a stamp going back is simply an earlier time of a new trial).
            let p = prepared(&m, "cell-1", seq, "x");
            let mut want = Vec::new();
            crate::dataset::push_elapsed(&mut want, seq as f64 * 0.01);
            assert_eq!(p.state.len(), d + want.len());
            assert_eq!(p.state[d..], want[..]);
            assert_eq!(m.infer(std::slice::from_ref(&p)).unwrap().chunks.len(), 1);
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A policy with a rest clock gets, per robot, the time since its arm last moved (or
    /// since the trial began): a moving gripper does not count, a stamp going back is a new
    /// trial, and the model runs on the wider input.
    #[test]
    fn a_policy_with_a_rest_clock_gets_each_robots_time_at_rest() {
        let dir = tiny_policy(
            "rest",
            EncoderKind::None,
            &CAMS,
            DatasetConfig {
                rest_clock: true,
                ..DatasetConfig::default()
            },
        );
        let mut m = model(&dir);
        let spec = RobotSpec::open_manipulator_x();
        let (d, dof) = (spec.state_dim(), spec.dof());
        let gripper = spec.gripper_indices()[0];
        // Arm joints at 0.5 rad/s (moving) or still; the gripper at 1 rad/s either way.
        let at = |m: &Model, robot: &str, seq: u64, moving: bool| -> Prepared {
            let mut obs = observation(robot, seq, "x");
            obs.follower.velocity = (0..dof)
                .map(|j| match (j == gripper, moving) {
                    (true, _) => 1.0,
                    (false, true) => 0.5,
                    (false, false) => 0.0,
                })
                .collect();
            m.check()
                .prepare(RobotId::new(robot).unwrap(), &obs, Instant::now())
                .unwrap()
        };
        let clock = |p: &Prepared| p.state[d..].to_vec();
        let close = |got: Vec<f32>, rest_s: f64| {
            let mut want = Vec::new();
            crate::dataset::push_rest_clock(&mut want, rest_s);
            assert_eq!(got.len(), want.len());
            assert!(
                got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5),
                "{got:?} against {want:?} for {rest_s} s"
            );
        };
        // Still from the start: the trial's time.
        close(clock(&at(&m, "cell-1", 0, false)), 0.0);
        close(clock(&at(&m, "cell-1", 5, false)), 0.05);
        // Moving: zero; then at rest since the last moving observation.
        close(clock(&at(&m, "cell-1", 6, true)), 0.0);
        close(clock(&at(&m, "cell-1", 10, false)), 0.04);
        close(clock(&at(&m, "cell-1", 250, false)), 2.0);
        // Another robot has its own clock; a stamp going back is a new trial.
        close(clock(&at(&m, "cell-2", 8, false)), 0.08);
        let restart = at(&m, "cell-1", 3, false);
        close(clock(&restart), 0.03);
        assert_eq!(
            m.infer(std::slice::from_ref(&restart))
                .unwrap()
                .chunks
                .len(),
            1
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_chunk_is_denormalised_and_split_by_joint() {
        let dir = tiny_checkpoint("denorm", EncoderKind::None);
        let mut m = model(&dir);
        assert_eq!(m.encoder().dim, 0);
        let p = prepared(&m, "cell-1", 1, "ignored by Bi-ACT");
        let chunk = chunk_for(&mut m, &p);
        // The raw (normalised) prediction, denormalised by hand.
        let meta = m.meta().clone();
        let d = meta.act.state_dim;
        let state = Tensor::from_vec(p.state.clone(), (1, d), &Device::Cpu).unwrap();
        let images = Tensor::from_vec(p.images.clone(), (1, 2, 3, HW, HW), &Device::Cpu).unwrap();
        let raw: Vec<f32> = m.members[0]
            .model
            .predict(&state, &images, None)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let dof = 5;
        let obs = observation("cell-1", 1, "");
        let follower: Vec<f64> = [
            &obs.follower.position,
            &obs.follower.velocity,
            &obs.follower.effort,
        ]
        .into_iter()
        .flatten()
        .copied()
        .collect();
        assert!(follower.iter().any(|v| v.abs() > 1e-3), "a state to add");
        for step in 0..4 {
            for j in 0..dof {
                let want = |part: usize| {
                    let i = part * dof + j;
                    // Angles and velocities are predicted relative to the observed follower.
                    let reference = if part < 2 { follower[i] } else { 0.0 };
                    f64::from(
                        raw[step * d + i] * meta.norm.action_std[i] + meta.norm.action_mean[i],
                    ) + reference
                };
                assert!((chunk.angle[step * dof + j] - want(0)).abs() < 1e-5);
                assert!((chunk.velocity[step * dof + j] - want(1)).abs() < 1e-5);
                assert!((chunk.torque[step * dof + j] - want(2)).abs() < 1e-5);
            }
        }
        // And the state was normalised with the checkpoint's statistics.
        let s0 =
            (obs.follower.position[0] as f32 - meta.norm.state_mean[0]) / meta.norm.state_std[0];
        assert!((p.state[0] - s0).abs() < 1e-6);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn an_instruction_change_changes_the_embedding_and_the_chunk() {
        let dir = tiny_checkpoint("instr", EncoderKind::Hashed);
        let mut m = model(&dir);
        let a = m
            .infer(&[prepared(&m, "cell-1", 5, "softly grasp the cup")])
            .unwrap();
        assert_eq!(m.instructions_embedded(), 1);
        let b = m
            .infer(&[prepared(&m, "cell-1", 5, "strongly grasp the cup")])
            .unwrap();
        assert_eq!(m.instructions_embedded(), 2);
        let again = m
            .infer(&[prepared(&m, "cell-1", 5, "softly grasp the cup")])
            .unwrap();
        assert_eq!(
            m.instructions_embedded(),
            2,
            "embedded once per distinct text"
        );
        assert!(max_diff(&a.chunks[0].1, &b.chunks[0].1) > 1e-6);
        assert!(max_diff(&a.chunks[0].1, &again.chunks[0].1) < 1e-6);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn wrong_observations_are_rejected_with_the_reason() {
        let dir = tiny_checkpoint("reject", EncoderKind::Hashed);
        let m = model(&dir);
        let check = m.check();
        let key = "bilat/cell-1/observation";
        let good = observation("cell-1", 0, "softly grasp the cup");
        let bytes = cdr::encode(&good).unwrap();
        assert!(check.prepare_bytes(key, &bytes, Instant::now()).is_ok());
        let reason = |k: &str, b: &[u8]| {
            check
                .prepare_bytes(k, b, Instant::now())
                .unwrap_err()
                .to_string()
        };
        assert!(reason(key, b"garbage").contains("undecodable"));
        assert!(reason(key, &bytes[..bytes.len() / 2]).contains("undecodable"));
        assert!(
            reason("bilat/cell-1/action_chunk", &bytes).contains("not bilat/<robot>/observation")
        );
        assert!(reason("bilat/cell-2/observation", &bytes).contains("frame_id"));
        // Cameras are found by name, in any order.
        let mut swapped = good.clone();
        swapped.images.swap(0, 1);
        let prepared = check
            .prepare_bytes(key, &cdr::encode(&swapped).unwrap(), Instant::now())
            .unwrap();
        let original = check.prepare_bytes(key, &bytes, Instant::now()).unwrap();
        assert_eq!(prepared.images, original.images);
        let cases: Vec<(&str, Mutation)> = vec![
            (
                "robot model",
                Box::new(|o| o.robot_model = "other-arm".into()),
            ),
            ("follower joints", Box::new(|o| o.follower.name.reverse())),
            (
                "position/velocity/effort",
                Box::new(|o| {
                    o.follower.effort.pop();
                }),
            ),
            (
                "not finite",
                Box::new(|o| o.follower.velocity[2] = f64::NAN),
            ),
            (
                "no image from camera \"side\"",
                Box::new(|o| {
                    o.images.pop();
                }),
            ),
            (
                "no image from camera \"overhead\"",
                Box::new(|o| o.images[0].header.frame_id = "gripper".into()),
            ),
            (
                "encoding",
                Box::new(|o| o.images[1].encoding = "bgr8".into()),
            ),
            ("px", Box::new(|o| o.images[0].width = 8)),
            (
                "bytes",
                Box::new(|o| {
                    o.images[0].data.pop();
                }),
            ),
            (
                "instruction of",
                Box::new(|o| o.instruction = "x".repeat(MAX_INSTRUCTION_BYTES + 1)),
            ),
        ];
        for (want, mutate) in cases {
            let mut o = good.clone();
            mutate(&mut o);
            let r = reason(key, &cdr::encode(&o).unwrap());
            assert!(r.contains(want), "want {want:?} in {r:?}");
            assert!(r.contains("cell-1"), "{r}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn robot_globs_become_key_expressions() {
        assert_eq!(observation_keys("*").unwrap(), ["bilat/*/observation"]);
        assert_eq!(
            observation_keys("cell-1, cell-*").unwrap(),
            ["bilat/cell-1/observation", "bilat/cell-$*/observation"]
        );
        for bad in ["", "a/b", "**", "cell 1", "a,,b"] {
            assert!(observation_keys(bad).is_err(), "{bad}");
        }
    }

    type Mutation = Box<dyn Fn(&mut Observation)>;

    fn free_port() -> u16 {
        TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port()
    }

    #[test]
    fn over_zenoh_each_robot_gets_its_own_chunks() {
        let dir = tiny_checkpoint("zenoh", EncoderKind::Hashed);
        let port = free_port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let brain = open_session(&NetArgs {
            listen: vec![endpoint.clone()],
            ..NetArgs::default()
        })
        .unwrap();
        let edge = open_session(&NetArgs {
            connect: vec![endpoint],
            listen: vec!["tcp/127.0.0.1:0".into()],
            ..NetArgs::default()
        })
        .unwrap();
        let opts = ServeOptions {
            brain_id: "test-brain".into(),
            max_batch: 4,
            stats_every: None,
            ..ServeOptions::default()
        };
        let server = Server::start(model(&dir), &brain, &opts).unwrap();
        let got: Arc<Mutex<Vec<(String, ActionChunk)>>> = Arc::default();
        let sink = Arc::clone(&got);
        let _sub = edge
            .declare_subscriber(Stream::ActionChunk.any_robot())
            .callback(move |s| {
                let c: ActionChunk = cdr::decode(&s.payload().to_bytes()).unwrap();
                lock(&sink).push((s.key_expr().to_string(), c));
            })
            .wait()
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(20);
        // Phase 0: both robots answered with the first instruction; phase 1 (seq from 1000):
        // the same edges switch to another instruction mid-session.
        let answered = |from: u64| {
            let g = lock(&got);
            ["cell-a", "cell-b"].iter().all(|r| {
                g.iter()
                    .filter(|(_, c)| c.header.frame_id == *r && c.observation_seq >= from)
                    .count()
                    >= 2
            })
        };
        let mut seq = 0;
        for (from, instruction) in [
            (0, "softly grasp the cup"),
            (1000, "strongly grasp the cup"),
        ] {
            seq = seq.max(from);
            while !answered(from) {
                assert!(Instant::now() < deadline, "no chunks: {:?}", server.stats());
                for robot in ["cell-a", "cell-b"] {
                    let key = Stream::Observation.key(&RobotId::new(robot).unwrap());
                    let obs = cdr::encode(&observation(robot, seq, instruction)).unwrap();
                    edge.put(key, obs).wait().unwrap();
                }
                // Garbage, and cell-a's observation on cell-c's key.
                edge.put("bilat/cell-c/observation", b"garbage".to_vec())
                    .wait()
                    .unwrap();
                let foreign = cdr::encode(&observation("cell-a", seq, instruction)).unwrap();
                edge.put("bilat/cell-c/observation", foreign)
                    .wait()
                    .unwrap();
                seq += 1;
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        // The brain is announced.
        let replies: Vec<_> = edge
            .liveliness()
            .get(keys::ANY_BRAIN_LIVELINESS)
            .timeout(Duration::from_secs(2))
            .wait()
            .unwrap()
            .iter()
            .filter_map(|r| r.result().ok().map(|s| s.key_expr().to_string()))
            .collect();
        assert!(
            replies.contains(&"bilat/@brain/test-brain".to_owned()),
            "{replies:?}"
        );
        let stats = server.stop();
        let got = lock(&got).clone();
        for (key, chunk) in &got {
            let robot = chunk.header.frame_id.as_str();
            assert!(robot == "cell-a" || robot == "cell-b", "chunk for {robot}");
            assert_eq!(key, &format!("bilat/{robot}/action_chunk"));
            assert!(chunk.batch_size >= 1 && chunk.batch_size <= 2);
            // Each chunk answers the observation of that robot it echoes.
            assert_eq!(
                chunk.header.stamp,
                Time::from_secs_f64(chunk.observation_seq as f64 * 0.01)
            );
            assert_eq!(
                chunk.observation_sent_wall_ns,
                1_000 + chunk.observation_seq
            );
        }
        // Both instructions were embedded, once each.
        assert_eq!(stats.instructions, 2, "{stats:?}");
        assert!(stats.rejected >= 2, "{stats:?}");
        assert!(
            stats
                .last_rejection
                .as_deref()
                .unwrap_or("")
                .contains("cell-c")
        );
        assert_eq!(stats.robots, 2);
        assert_eq!(stats.published as usize, got.len());
        std::fs::remove_dir_all(&dir).ok();
    }
}
