//! Datasets from the edge's MCAP recordings, with DABI.
//!
//! * **Episode**: one MCAP file — follower and leader `JointState` at the joint rate (1 kHz),
//!   the cameras at the camera rate (100 Hz), the instruction and the final `EpisodeMeta` (robot
//!   spec, rates). Shapes come from the recorded robot spec, so any robot loads unchanged.
//! * **DABI** (downsampling-based augmentation for bilateral imitation): with r = joint rate /
//!   camera rate (10), the joint stream is split into r phase-offset sequences at the camera
//!   rate — sequence p takes joint ticks `p, p + r, p + 2r, …` and pairs tick `k·r + p` with
//!   camera frame k (the latest frame at or before it) — so N demonstrations give r·N training
//!   sequences aligned with the images.
//! * **Sample** at step t of a sequence: observation = follower state at t + the frame images +
//!   the instruction; action = the leader states at t, t+1, …, t+chunk−1 (the ACT convention:
//!   the chunk starts at the observation), padded past the end of the episode and marked in
//!   `action_pad`.
//! * **State layout** (follower and leader alike): `[θ of every joint, θ̇ of every joint, τ of
//!   every joint]` in spec joint order, units rad, rad/s, N·m.
//! * **Normalisation**: per-dimension mean and standard deviation (floored at `std_floor`) over
//!   the training split only, stored with the checkpoint.
//! * **Split by episode**, per instruction: each instruction keeps `val_fraction` of its
//!   episodes (at least one when it has two or more) for validation — never frames of one
//!   episode on both sides.
//! * **Bad files** (unfinished recording, missing channel, undecodable message, a robot spec
//!   that differs from the others) are reported by name and skipped, or rejected, per
//!   [`BadFiles`]. Nothing is dropped silently.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use bilat_schemas::cdr::decode;
use bilat_schemas::episode::read_messages;
use bilat_schemas::keys::Stream;
use bilat_schemas::msg::{EpisodeMeta, Image, JointState, MODE_TAKEOVER, StringMsg};
use bilat_schemas::robot::RobotSpec;
use serde::{Deserialize, Serialize};

use crate::BrainError;

/// What to do with a file that cannot be used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum BadFiles {
    /// Report it by name and go on without it.
    #[default]
    Skip,
    /// Stop with an error naming it.
    Reject,
}

/// How samples are cut from the recordings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[allow(clippy::struct_excessive_bools)] // independent options, each stored in the checkpoint
pub struct DatasetConfig {
    /// Action chunk length [camera-rate steps]. Default 20.
    pub chunk: usize,
    /// Use DABI (all phase offsets). Off: only phase 0 (plain downsampling). Default on.
    pub dabi: bool,
    /// Share of each instruction's episodes held out for validation. Default 0.34.
    pub val_fraction: f64,
    /// Bad-file policy. Default skip.
    pub bad_files: BadFiles,
    /// Smallest standard deviation used for normalisation [units of the dimension]. Default 0.01.
    pub std_floor: f32,
    /// Predict the joint angles and velocities relative to the observed follower state
    /// ([`Normalization`]; torques stay absolute). Default on.
    pub relative_actions: bool,
    /// With `relative_actions`: whether the velocities and the grippers are relative too.
    pub relative_scope: RelativeScope,
    /// The cameras the policy sees, by name, in this order: `None` = every recorded camera;
    /// empty = none (a state-only policy). Default `None`.
    pub cameras: Option<Vec<String>>,
    /// Recent motion as a second part of the observation: with `n > 0` the policy's state
    /// input is `[state(t), (state(t − n frames) − state(t)) / std]` (clamped to the episode's
    /// start), so it can tell how long it has been at rest. 0 = the state alone. Default 0.
    pub history_frames: usize,
    /// The time since the episode began as more state inputs ([`push_elapsed`]), so that
    /// at rest the policy can tell when the demonstrations moved on. Default off.
    pub elapsed_time: bool,
    /// How long the follower arm has been at rest as more state inputs ([`RestRule`],
    /// [`push_rest_clock`]): at rest the state does not say how long a pause has lasted, so
    /// a policy otherwise cannot tell a pause that has just begun from one about to end (the
    /// arm then holds the gripped cup and never lifts). Unlike [`DatasetConfig::elapsed_time`]
    /// it restarts at every stop, so a trial that runs late still sees its pauses end on
    /// time. Default off.
    #[serde(default)]
    pub rest_clock: bool,
    /// With [`DatasetConfig::rest_clock`]: the clock runs only while every gripper also
    /// squeezes something and is still ([`RestRule`]) — how long the gripped object has been
    /// held still, which ends the pause before the lift without ending the other pauses by
    /// time (the arm-only clock ended the approach's too, closing the gripper short of the
    /// cup). Default off.
    #[serde(default)]
    pub rest_clock_gripped: bool,
    /// Training data only: keep at most this much [s] of each pause of the demonstrator —
    /// a stretch where every leader joint is slower than [`REST_SPEED_RAD_S`] — and drop the
    /// rest of it, as if the operator had moved on sooner ([`kept_frames`]; a gripper whose
    /// torque still ramps towards the pause's final grip keeps its steps, and the stillness
    /// that ends an episode stays whole). In a pause the
    /// observation stands still while the time to the next motion runs down, so its samples
    /// teach "stay" on the very observation that must, a moment later, start the next
    /// motion. `None` keeps every step. Default `None`.
    #[serde(default)]
    pub trim_pauses_s: Option<f64>,
    /// Training data only: keep at most this much [s] of the arm's stillness an episode
    /// starts with (the operator's wait before the reach; its grippers may open meanwhile),
    /// whatever [`Self::trim_pauses_s`] says of the other pauses ([`kept_frames`]). The start
    /// pose is the same at every moment of that wait, so its samples teach "stay" where the
    /// reach must begin, and a policy starts late; unlike cutting every pause this leaves the
    /// stillness that stops the arm at the object alone. `None` keeps it. Default `None`.
    #[serde(default)]
    pub trim_start_s: Option<f64>,
}

/// With [`DatasetConfig::relative_actions`]: which targets besides the arm angles are
/// measured from the observed follower state too.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RelativeScope {
    /// The velocities. Default on. Off, the follower law's damping term Kd(θ̇_ref − θ̇) is no
    /// longer cancelled by a reference that moves with the observed velocity: on the cup
    /// (session 9, with angle and velocity noise) the reach then turned the base like the
    /// demonstrations instead of hesitating and running away — but nothing was picked either
    /// way, and on the sponge (with `grippers` off too) every trial failed to grab where the
    /// default grabbed 19/20.
    pub velocities: bool,
    /// The grippers' angles (and velocities). Default on. Off, a relative target's small bias
    /// no longer integrates (measured on the cup: the open gripper drifted shut at ~0.2 rad/s
    /// from the first second of every trial), but the absolute target regresses to between
    /// open and closed (cup: 1.7–2.0 rad at the grasp; sponge: closed from the first second).
    pub grippers: bool,
}

impl Default for RelativeScope {
    fn default() -> Self {
        Self {
            velocities: true,
            grippers: true,
        }
    }
}

impl Default for DatasetConfig {
    fn default() -> Self {
        Self {
            chunk: 20,
            dabi: true,
            val_fraction: 0.34,
            bad_files: BadFiles::Skip,
            std_floor: 0.01,
            relative_actions: true,
            relative_scope: RelativeScope::default(),
            cameras: None,
            history_frames: 0,
            elapsed_time: false,
            rest_clock: false,
            rest_clock_gripped: false,
            trim_pauses_s: None,
            trim_start_s: None,
        }
    }
}

/// Per-dimension mean and standard deviation of the follower state and the leader action.
///
/// Actions can be *relative*: for the dimensions marked in `action_relative` (by default the
/// joint angles and velocities, [`DatasetConfig`]) the network's target is the leader's value
/// minus the follower's value in the observation the chunk answers, so the targets are the motion still to come rather than
/// the whole trajectory's spread. Measured: with absolute angles the validation error of the
/// `cpu` config stayed larger than a chunk's own motion and every query decoded about the same
/// action (flat chunks). Torques stay absolute (the leader's torque mirrors the follower's, so
/// a difference would double it rather than cancel).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// Mean of the state vector.
    pub state_mean: Vec<f32>,
    /// Standard deviation of the state vector (floored).
    pub state_std: Vec<f32>,
    /// Mean of the (relative where marked) action vector.
    pub action_mean: Vec<f32>,
    /// Standard deviation of the (relative where marked) action vector (floored).
    pub action_std: Vec<f32>,
    /// Per action dimension: relative to the observed follower state (true) or absolute.
    /// Empty (checkpoints written before relative actions): all absolute.
    #[serde(default)]
    pub action_relative: Vec<bool>,
    /// Mean text embedding of the training instructions, subtracted from every embedding
    /// before the policy sees it ([`crate::text::EmbeddingCache::set_center`]). Empty: none
    /// (no language, or checkpoints written before centring).
    #[serde(default)]
    pub language_mean: Vec<f32>,
}

impl Normalization {
    /// The identity for `d` state and action values (mean 0, std 1, every action absolute, no
    /// language centring): for models that are timed or tested, not trained on data.
    pub fn identity(d: usize) -> Self {
        Self {
            state_mean: vec![0.0; d],
            state_std: vec![1.0; d],
            action_mean: vec![0.0; d],
            action_std: vec![1.0; d],
            action_relative: Vec::new(),
            language_mean: Vec::new(),
        }
    }

    /// `(x − mean) / std` in place.
    pub fn normalize_state(&self, x: &mut [f32]) {
        for (i, v) in x.iter_mut().enumerate() {
            *v = (*v - self.state_mean[i]) / self.state_std[i];
        }
    }

    /// Whether action dimension `i` is relative to the observed follower state.
    pub fn is_relative(&self, i: usize) -> bool {
        self.action_relative.get(i).copied().unwrap_or(false)
    }

    /// What action dimension `i` is measured from: the raw follower state's value where the
    /// dimension is relative, else 0.
    fn reference(&self, i: usize, state_raw: &[f32]) -> f32 {
        if self.is_relative(i) {
            state_raw[i]
        } else {
            0.0
        }
    }

    /// A raw leader action → the network's target, in place: `(x − ref − mean) / std`, where
    /// `ref` is the raw follower state the chunk answers (relative dimensions) or 0.
    pub fn normalize_action(&self, x: &mut [f32], state_raw: &[f32]) {
        for (i, v) in x.iter_mut().enumerate() {
            *v = (*v - self.reference(i, state_raw) - self.action_mean[i]) / self.action_std[i];
        }
    }

    /// The network's output → a raw leader action, in place: `x·std + mean + ref`.
    pub fn denormalize_action(&self, x: &mut [f32], state_raw: &[f32]) {
        for (i, v) in x.iter_mut().enumerate() {
            *v = *v * self.action_std[i] + self.action_mean[i] + self.reference(i, state_raw);
        }
    }
}

/// One recorded episode, decoded.
#[derive(Debug, Clone)]
pub struct Episode {
    /// The file.
    pub path: PathBuf,
    /// The instruction.
    pub instruction: String,
    /// The recorded robot spec.
    pub spec: RobotSpec,
    /// How it was driven ([`EpisodeMeta::mode`]): a demonstration is `teleop` or `takeover`.
    pub mode: String,
    /// Camera names in order.
    pub cameras: Vec<String>,
    /// Frame width [px].
    pub width: usize,
    /// Frame height [px].
    pub height: usize,
    /// Joint ticks per camera frame (r).
    pub ticks_per_frame: usize,
    /// Time between joint ticks [s].
    pub tick_period_s: f64,
    /// Follower state per joint tick, `state_dim` values each.
    pub follower: Vec<f32>,
    /// Leader state per joint tick.
    pub leader: Vec<f32>,
    /// Images per frame: `cameras × height × width × 3` bytes each (rgb8).
    pub frames: Vec<Vec<u8>>,
}

impl Episode {
    /// Keeps only the cameras `names`, in that order (empty: no images, the frame count
    /// stays). The error names the missing camera and the recorded ones.
    pub fn select_cameras(&mut self, names: &[String]) -> Result<(), BrainError> {
        let index: Vec<usize> = names
            .iter()
            .map(|n| {
                self.cameras.iter().position(|c| c == n).ok_or_else(|| {
                    BrainError::Dataset(format!(
                        "{}: no camera {n:?} recorded (it has {})",
                        self.path.display(),
                        self.cameras.join(", ")
                    ))
                })
            })
            .collect::<Result<_, _>>()?;
        let plane = self.width * self.height * 3;
        for frame in &mut self.frames {
            *frame = index
                .iter()
                .flat_map(|&c| frame[c * plane..(c + 1) * plane].iter().copied())
                .collect();
        }
        self.cameras = names.to_vec();
        Ok(())
    }

    /// Values per state vector (3 × joints).
    pub fn state_dim(&self) -> usize {
        self.spec.state_dim()
    }

    /// Joint ticks recorded.
    pub fn ticks(&self) -> usize {
        self.follower.len() / self.state_dim().max(1)
    }

    /// The joint tick of camera frame `frame` in the DABI sequence of phase `phase`:
    /// `frame·r + phase`, clamped to the last tick.
    pub fn tick_of(&self, frame: usize, phase: usize) -> usize {
        (frame * self.ticks_per_frame + phase).min(self.ticks() - 1)
    }
}

fn state_vector(js: &JointState, dof: usize, out: &mut Vec<f32>) -> Result<(), String> {
    if js.position.len() != dof || js.velocity.len() != dof || js.effort.len() != dof {
        return Err(format!(
            "a JointState has {}/{}/{} position/velocity/effort values, the robot spec has {dof} joints",
            js.position.len(),
            js.velocity.len(),
            js.effort.len()
        ));
    }
    out.extend(js.position.iter().map(|v| *v as f32));
    out.extend(js.velocity.iter().map(|v| *v as f32));
    out.extend(js.effort.iter().map(|v| *v as f32));
    Ok(())
}

/// Loads one episode; the error text says what is wrong with the file.
pub fn load_episode(path: &Path) -> Result<Episode, BrainError> {
    let mut meta: Option<EpisodeMeta> = None;
    let mut instruction: Option<String> = None;
    let mut follower_msgs: Vec<JointState> = Vec::new();
    let mut leader_msgs: Vec<JointState> = Vec::new();
    // Images by frame stamp, then camera topic.
    let mut images: BTreeMap<u64, BTreeMap<String, Image>> = BTreeMap::new();
    let outcome = read_messages::<BrainError>(path, |m| {
        match Stream::parse_topic(m.topic) {
            Some(Stream::FollowerJointState) => follower_msgs.push(decode(m.data)?),
            Some(Stream::LeaderJointState) => leader_msgs.push(decode(m.data)?),
            Some(Stream::EpisodeMeta) => meta = Some(decode(m.data)?),
            Some(Stream::Instruction) => instruction = Some(decode::<StringMsg>(m.data)?.data),
            Some(Stream::Camera(name)) => {
                images
                    .entry(m.log_time_ns)
                    .or_default()
                    .insert(name, decode(m.data)?);
            }
            _ => {}
        }
        Ok(())
    })?;
    let bad = |why: String| BrainError::Dataset(format!("{}: {why}", path.display()));
    if let Some(t) = outcome.truncated {
        return Err(bad(format!("the recording is incomplete ({t})")));
    }
    let meta =
        meta.ok_or_else(|| bad("no /episode/meta channel (not a bilat-edge recording?)".into()))?;
    if !meta.finished {
        return Err(bad(
            "the episode metadata was never finalised (the recorder stopped early)".into(),
        ));
    }
    let spec: RobotSpec = serde_json::from_str(&meta.robot_spec_json)
        .map_err(|e| bad(format!("its robot spec is not valid JSON: {e}")))?;
    let dof = spec.dof();
    if follower_msgs.is_empty() || leader_msgs.is_empty() {
        return Err(bad("no follower or leader joint states".into()));
    }
    let ratio = meta.joint_rate_hz / meta.camera_rate_hz;
    if !(ratio >= 1.0 && (ratio - ratio.round()).abs() < 1e-6) {
        return Err(bad(format!(
            "joint rate {} Hz is not a whole multiple of the camera rate {} Hz",
            meta.joint_rate_hz, meta.camera_rate_hz
        )));
    }
    let ticks = follower_msgs.len().min(leader_msgs.len());
    let mut follower = Vec::with_capacity(ticks * 3 * dof);
    let mut leader = Vec::with_capacity(ticks * 3 * dof);
    for k in 0..ticks {
        state_vector(&follower_msgs[k], dof, &mut follower).map_err(&bad)?;
        state_vector(&leader_msgs[k], dof, &mut leader).map_err(&bad)?;
    }
    let (width, height) = (meta.camera_width as usize, meta.camera_height as usize);
    let mut frames = Vec::with_capacity(images.len());
    for (stamp, by_camera) in &images {
        let mut frame = Vec::with_capacity(meta.camera_names.len() * width * height * 3);
        for cam in &meta.camera_names {
            let img = by_camera.get(cam).ok_or_else(|| {
                bad(format!(
                    "camera {cam} has no frame at {:.3} s",
                    *stamp as f64 / 1e9
                ))
            })?;
            if img.width as usize != width
                || img.height as usize != height
                || img.encoding != "rgb8"
            {
                return Err(bad(format!(
                    "camera {cam}: a {}x{} {} frame, the metadata says {width}x{height} rgb8",
                    img.width, img.height, img.encoding
                )));
            }
            frame.extend_from_slice(&img.data);
        }
        frames.push(frame);
    }
    if frames.is_empty() {
        return Err(bad("no camera frames".into()));
    }
    Ok(Episode {
        path: path.to_owned(),
        instruction: instruction.unwrap_or(meta.instruction),
        spec,
        mode: meta.mode,
        cameras: meta.camera_names,
        width,
        height,
        ticks_per_frame: ratio.round() as usize,
        tick_period_s: 1.0 / meta.joint_rate_hz,
        follower,
        leader,
        frames,
    })
}

/// One DABI sequence at the camera rate.
#[derive(Debug, Clone)]
pub struct Sequence {
    /// Index of the episode in [`Dataset::episodes`].
    pub episode: usize,
    /// Index into [`Dataset::instructions`].
    pub instruction: usize,
    /// Phase offset p (joint ticks).
    pub phase: usize,
    /// The episode's camera frame of each step: every frame, in order, unless
    /// [`DatasetConfig::trim_pauses_s`] dropped some.
    pub frames: Arc<[usize]>,
}

impl Sequence {
    /// Steps in this sequence.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// No steps (the loader never keeps such a sequence).
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The episode's joint tick of step `t`: frame `k` of phase `p` is tick `k·r + p`.
    pub fn tick(&self, e: &Episode, t: usize) -> usize {
        e.tick_of(self.frames[t], self.phase)
    }
}

/// The training and validation data of a folder of recordings.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The robot spec every episode shares.
    pub spec: RobotSpec,
    /// Episodes (decoded, shared by their sequences).
    pub episodes: Vec<Arc<Episode>>,
    /// Distinct instructions, sorted.
    pub instructions: Vec<String>,
    /// Training sequences.
    pub train: Vec<Sequence>,
    /// Validation sequences.
    pub val: Vec<Sequence>,
    /// Normalisation from the training split.
    pub norm: Normalization,
    /// Files that were skipped, with the reason.
    pub skipped: Vec<(PathBuf, String)>,
    /// Steps [`DatasetConfig::trim_pauses_s`] dropped, over both splits.
    pub trimmed_steps: usize,
    /// The configuration used.
    pub config: DatasetConfig,
}

/// One sample, normalised.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// The policy's state input (normalised): the follower state at t, `state_dim` values,
    /// then its recent motion (`state_dim` more, when `motion`) and the elapsed time.
    pub state: Vec<f32>,
    /// Whether `state` carries the recent motion after the state.
    pub motion: bool,
    /// The same state, raw (what relative actions are measured from).
    pub state_raw: Vec<f32>,
    /// Images at t: `cameras × 3 × H × W`, f32 in [0, 1] (channel-first).
    pub images: Vec<f32>,
    /// Index into [`Dataset::instructions`].
    pub instruction: usize,
    /// Leader states t..t+chunk, `chunk × state_dim`.
    pub actions: Vec<f32>,
    /// 1.0 where the action is past the end of the episode (padding), else 0.0; `chunk` values.
    pub action_pad: Vec<f32>,
}

impl Sample {
    /// Moves the observed value of state dimension `i` by `delta` (raw units), as if the
    /// follower had been there, and keeps the targets what they are in raw units: a relative
    /// target is re-measured from the moved state (it now also contains `−delta`, the way
    /// back to the demonstrated leader), an absolute one does not change. Training on such
    /// samples teaches the policy to steer back toward the demonstrations from where it
    /// finds itself, instead of only continuing from there.
    pub fn shift_state(&mut self, norm: &Normalization, i: usize, delta: f32) {
        let d = self.state_raw.len();
        self.state_raw[i] += delta;
        self.state[i] += delta / norm.state_std[i];
        if self.motion {
            // The recent motion is measured from the moved state too.
            self.state[d + i] -= delta / norm.state_std[i];
        }
        if norm.is_relative(i) {
            for a in self.actions.chunks_exact_mut(d) {
                a[i] -= delta / norm.action_std[i];
            }
        }
    }

    /// Translates each camera's image by `shifts[c] = (dx, dy)` pixels (content moves right and
    /// down for positive values), repeating the edge pixels into the uncovered border: the
    /// random-shift augmentation of DrQ (pad by replication, crop back to size). `images` is
    /// `cameras × 3 × h × w`; the state and targets are untouched.
    pub fn shift_images(&mut self, h: usize, w: usize, shifts: &[(i32, i32)]) {
        let plane = h * w;
        let mut src = vec![0.0f32; plane];
        let clamp = |v: i64, n: usize| v.clamp(0, n as i64 - 1) as usize;
        for (c, &(dx, dy)) in shifts.iter().enumerate() {
            if (dx, dy) == (0, 0) {
                continue;
            }
            for ch in 0..3 {
                let at = (c * 3 + ch) * plane;
                let img = &mut self.images[at..at + plane];
                src.copy_from_slice(img);
                for y in 0..h {
                    let sy = clamp(y as i64 - i64::from(dy), h);
                    for x in 0..w {
                        let sx = clamp(x as i64 - i64::from(dx), w);
                        img[y * w + x] = src[sy * w + sx];
                    }
                }
            }
        }
    }

    /// Adds observation noise `noise` (normalised units) to state dimensions `first..`, the
    /// targets unchanged: the policy sees a noisy reading of where it is. The recent motion,
    /// if any, is measured from the noisy reading too.
    pub fn add_observed_noise(&mut self, first: usize, noise: &[f32]) {
        let d = self.state_raw.len();
        for (k, e) in noise.iter().enumerate() {
            self.state[first + k] += e;
            if self.motion {
                self.state[d + first + k] -= e;
            }
        }
    }
}

/// The `.mcap` files in a folder (sorted), or the file itself.
pub fn episode_files(path: &Path) -> Result<Vec<PathBuf>, BrainError> {
    let io = |source| BrainError::Io {
        path: path.to_owned(),
        error: source,
    };
    if !path.exists() {
        return Err(BrainError::Dataset(format!(
            "{} does not exist: give --data a folder of .mcap recordings (from `bilat-edge collect`) or .mcap files",
            path.display()
        )));
    }
    let files = bilat_schemas::episode::mcap_files(path).map_err(io)?;
    if files.is_empty() {
        return Err(BrainError::Dataset(format!(
            "{} holds no .mcap recordings (collect some with `bilat-edge collect --out {}`)",
            path.display(),
            path.display()
        )));
    }
    Ok(files)
}

impl Dataset {
    /// Loads every recording under `paths` (folders or files).
    pub fn load(paths: &[PathBuf], config: DatasetConfig) -> Result<Self, BrainError> {
        Self::load_split(paths, &[], config)
    }

    /// Like [`Dataset::load`], but when `val_paths` is not empty its recordings are the
    /// validation split and every recording of `paths` trains (`val_fraction` is not used).
    pub fn load_split(
        paths: &[PathBuf],
        val_paths: &[PathBuf],
        config: DatasetConfig,
    ) -> Result<Self, BrainError> {
        if config.chunk == 0 {
            return Err(BrainError::Config("chunk must be at least 1".into()));
        }
        if !(0.0..1.0).contains(&config.val_fraction) {
            return Err(BrainError::Config(format!(
                "val_fraction = {}: must be in [0, 1)",
                config.val_fraction
            )));
        }
        let mut files = Vec::new();
        for (list, held_out) in [(paths, false), (val_paths, true)] {
            for p in list {
                files.extend(episode_files(p)?.into_iter().map(|f| (f, held_out)));
            }
        }
        let mut episodes: Vec<Arc<Episode>> = Vec::new();
        let mut held_out = Vec::new();
        let mut skipped = Vec::new();
        for (f, is_val) in files {
            let selected = load_episode(&f).and_then(|mut e| {
                if let Some(names) = &config.cameras {
                    e.select_cameras(names)?;
                }
                Ok(e)
            });
            let result = selected.and_then(|e| match episodes.first() {
                Some(first) if first.spec != e.spec || first.cameras != e.cameras || (first.width, first.height) != (e.width, e.height) => {
                    Err(BrainError::Dataset(format!(
                        "{}: robot {} with cameras {:?} at {}x{} differs from {} ({} with {:?} at {}x{})",
                        f.display(),
                        e.spec.model,
                        e.cameras,
                        e.width,
                        e.height,
                        first.path.display(),
                        first.spec.model,
                        first.cameras,
                        first.width,
                        first.height
                    )))
                }
                _ => Ok(e),
            });
            match result {
                Ok(e) => {
                    episodes.push(Arc::new(e));
                    held_out.push(is_val);
                }
                Err(e) if config.bad_files == BadFiles::Skip => {
                    tracing::warn!("skipping {}: {e}", f.display());
                    skipped.push((f, e.to_string()));
                }
                Err(e) => return Err(e),
            }
        }
        let Some(first) = episodes.first() else {
            return Err(BrainError::Dataset(format!(
                "no usable recording; skipped: {}",
                skipped
                    .iter()
                    .map(|(p, why)| format!("{} ({why})", p.display()))
                    .collect::<Vec<_>>()
                    .join("; ")
            )));
        };
        let spec = first.spec.clone();
        let mut instructions: Vec<String> =
            episodes.iter().map(|e| e.instruction.clone()).collect();
        instructions.sort();
        instructions.dedup();

        // Split by episode: the given validation recordings, or per instruction by fraction.
        let mut val_episode = held_out;
        let by_fraction = val_paths.is_empty();
        for instr in instructions.iter().filter(|_| by_fraction) {
            let mine: Vec<usize> = (0..episodes.len())
                .filter(|&i| &episodes[i].instruction == instr)
                .collect();
            let n_val = if mine.len() >= 2 {
                ((mine.len() as f64 * config.val_fraction).round() as usize)
                    .clamp(usize::from(config.val_fraction > 0.0), mine.len() - 1)
            } else {
                0
            };
            for &i in mine.iter().rev().take(n_val) {
                val_episode[i] = true;
            }
        }
        let mut train = Vec::new();
        let mut val = Vec::new();
        let mut trimmed = 0;
        for (i, e) in episodes.iter().enumerate() {
            let instruction = instructions
                .iter()
                .position(|s| *s == e.instruction)
                .unwrap_or(0);
            let phases = if config.dabi { e.ticks_per_frame } else { 1 };
            for phase in 0..phases {
                // Step k uses joint tick k·r + phase and frame k.
                let len = e
                    .frames
                    .len()
                    .min((e.ticks().saturating_sub(phase)).div_ceil(e.ticks_per_frame));
                if len == 0 {
                    continue;
                }
                let frames = kept_frames(e, phase, len, config.trim_pauses_s, config.trim_start_s);
                trimmed += len - frames.len();
                let s = Sequence {
                    episode: i,
                    instruction,
                    phase,
                    frames: frames.into(),
                };
                if val_episode[i] {
                    val.push(s);
                } else {
                    train.push(s);
                }
            }
        }
        if train.is_empty() {
            return Err(BrainError::Dataset(
                "no training sequences (every episode was held out?)".into(),
            ));
        }
        let norm = normalization(&episodes, &train, &config);
        Ok(Self {
            spec,
            episodes,
            instructions,
            train,
            val,
            norm,
            skipped,
            trimmed_steps: trimmed,
            config,
        })
    }

    /// Values per state (and per action step).
    pub fn state_dim(&self) -> usize {
        self.spec.state_dim()
    }

    /// Values of the policy's state input: the state, its recent motion when
    /// [`DatasetConfig::history_frames`] is set, and the elapsed time when
    /// [`DatasetConfig::elapsed_time`] is.
    pub fn input_dim(&self) -> usize {
        input_dim(self.state_dim(), &self.config)
    }

    /// Cameras.
    pub fn cameras(&self) -> usize {
        self.episodes[0].cameras.len()
    }

    /// (height, width) of the frames.
    pub fn image_size(&self) -> (usize, usize) {
        (self.episodes[0].height, self.episodes[0].width)
    }

    /// Number of samples in a split: every step of every sequence.
    pub fn len(&self, val: bool) -> usize {
        self.split(val).iter().map(Sequence::len).sum()
    }

    /// Whether a split is empty.
    pub fn is_empty(&self, val: bool) -> bool {
        self.len(val) == 0
    }

    /// The sequences of a split.
    pub fn split(&self, val: bool) -> &[Sequence] {
        if val { &self.val } else { &self.train }
    }

    /// Sample `index` of a split (0..len), normalised.
    pub fn sample(&self, val: bool, index: usize) -> Sample {
        let mut i = index;
        let seqs = self.split(val);
        let mut seq = &seqs[0];
        for s in seqs {
            if i < s.len() {
                seq = s;
                break;
            }
            i -= s.len();
        }
        self.sample_at(seq, i.min(seq.len() - 1))
    }

    /// Indices (into [`Dataset::sample`] of a split) of the *grip transitions*: samples whose
    /// action chunk changes the leader's gripper torque by more than `threshold_nm` [N·m]
    /// between its first and last step (any gripper of the spec). These are the moments a
    /// grip starts or ends — where, in a force task, the instruction decides what happens next
    /// while the observed follower state does not yet show it. A few per cent of the data.
    /// Takeover episodes ([`MODE_TAKEOVER`]) count only with `takeovers`: each begins with the
    /// operator closing on what the policy left, so their transitions are a larger share of
    /// their length than a whole demonstration's, and oversampled they outweigh it.
    pub fn grip_transitions(&self, val: bool, threshold_nm: f32, takeovers: bool) -> Vec<usize> {
        let dof = self.spec.dof();
        let grippers = self.spec.gripper_indices();
        self.chunks_where(val, |e, a, b| {
            (takeovers || e.mode != MODE_TAKEOVER)
                && grippers.iter().any(|&g| {
                    let j = 2 * dof + g;
                    (e.leader[b + j] - e.leader[a + j]).abs() > threshold_nm
                })
        })
    }

    /// Indices (into [`Dataset::sample`] of a split) of the *settled holds*: samples in which
    /// every gripper of the spec squeezes something (its observed follower torque above
    /// `min_nm` [N·m]) and the leader's grip torque stays within `settled_nm` of where it is
    /// over the whole chunk — the object held, the force no longer ramping. There the next
    /// grip torque equals the one the follower feels, so these are the samples on which a
    /// policy can learn to copy its felt grip ([`crate::train::felt_grip`] measures how much).
    pub fn grip_holds(&self, val: bool, min_nm: f32, settled_nm: f32) -> Vec<usize> {
        let dof = self.spec.dof();
        let grippers = self.spec.gripper_indices();
        self.chunks_where(val, |e, a, b| {
            !grippers.is_empty()
                && grippers.iter().all(|&g| {
                    let j = 2 * dof + g;
                    e.follower[a + j].abs() > min_nm
                        && (e.leader[b + j] - e.leader[a + j]).abs() < settled_nm
                })
        })
    }

    /// Indices (into [`Dataset::sample`] of a split) of the *motion onsets*: samples whose
    /// follower arm is at rest (every non-gripper joint slower than `rest_rad_s`) while the
    /// leader's chunk moves some arm joint by more than `move_rad` between its first and last
    /// step — the ends of the pauses (before the reach, with the cup gripped before the lift,
    /// above the base cups before the retreat). At rest the state does not say how long a
    /// pause has lasted, so these few samples are outnumbered by the pause's "stay" samples
    /// with the same observation, and a policy trained uniformly never leaves the pause.
    pub fn motion_onsets(&self, val: bool, rest_rad_s: f32, move_rad: f32) -> Vec<usize> {
        let dof = self.spec.dof();
        let arm = self.spec.arm_indices();
        self.chunks_where(val, |e, a, b| {
            arm.iter()
                .all(|&j| e.follower[a + dof + j].abs() < rest_rad_s)
                && arm
                    .iter()
                    .any(|&j| (e.leader[b + j] - e.leader[a + j]).abs() > move_rad)
        })
    }

    /// Indices (into [`Dataset::sample`] of a split) of the samples for which `keep(episode,
    /// a, b)` holds, `a` and `b` the offsets (into the episode's per-tick state arrays) of the
    /// sample's first and last chunk step.
    fn chunks_where(&self, val: bool, keep: impl Fn(&Episode, usize, usize) -> bool) -> Vec<usize> {
        let d = self.state_dim();
        let chunk = self.config.chunk;
        let mut out = Vec::new();
        let mut base = 0;
        for seq in self.split(val) {
            let e = &self.episodes[seq.episode];
            for t in 0..seq.len() {
                let last = (t + chunk - 1).min(seq.len() - 1);
                if keep(e, seq.tick(e, t) * d, seq.tick(e, last) * d) {
                    out.push(base + t);
                }
            }
            base += seq.len();
        }
        out
    }

    /// The sample at step `t` of a sequence.
    pub fn sample_at(&self, seq: &Sequence, t: usize) -> Sample {
        let e = &self.episodes[seq.episode];
        let d = self.state_dim();
        let tick = |k: usize| seq.tick(e, k);
        let state_raw = e.follower[tick(t) * d..(tick(t) + 1) * d].to_vec();
        let mut state = state_raw.clone();
        self.norm.normalize_state(&mut state);
        let h = self.config.history_frames;
        if h > 0 {
            // h camera frames ago in time (what serving keeps), even across a trimmed pause.
            let past = e.tick_of(seq.frames[t].saturating_sub(h), seq.phase) * d;
            push_motion(
                &mut state,
                &e.follower[past..past + d],
                &state_raw,
                &self.norm,
            );
        }
        if self.config.elapsed_time {
            push_elapsed(&mut state, tick(t) as f64 * e.tick_period_s);
        }
        if self.config.rest_clock {
            let rule = RestRule::new(&self.spec, &self.config);
            let moving = (0..=tick(t))
                .rev()
                .take(REST_CLOCK_MAX_TICKS)
                .find(|&k| !rule.at_rest(&e.follower[k * d..(k + 1) * d]));
            let rest_ticks = moving.map_or(tick(t), |k| tick(t) - k);
            push_rest_clock(&mut state, rest_ticks as f64 * e.tick_period_s);
        }
        let chunk = self.config.chunk;
        let mut actions = Vec::with_capacity(chunk * d);
        let mut action_pad = Vec::with_capacity(chunk);
        for k in t..t + chunk {
            let (kk, pad) = if k < seq.len() {
                (k, 0.0)
            } else {
                (seq.len() - 1, 1.0)
            };
            let mut a = e.leader[tick(kk) * d..(tick(kk) + 1) * d].to_vec();
            self.norm.normalize_action(&mut a, &state_raw);
            actions.extend_from_slice(&a);
            action_pad.push(pad);
        }
        Sample {
            state,
            motion: h > 0,
            state_raw,
            images: images_chw(e, seq.frames[t]),
            instruction: seq.instruction,
            actions,
            action_pad,
        }
    }
}

/// The frames a DABI sequence (phase `phase`, `len` frames) of `e` keeps: every one, or with
/// `trim_s` the pauses cut short ([`DatasetConfig::trim_pauses_s`]) and with `start_s` the
/// arm's stillness the sequence starts with ([`DatasetConfig::trim_start_s`]: the frames
/// before any leader arm joint, grippers aside, is faster than [`REST_SPEED_RAD_S`], of which
/// it keeps the first `start_s`; a sequence in which the arm never moves stays whole). A pause
/// is a run of frames at which every leader joint, grippers included, is slower than
/// [`REST_SPEED_RAD_S`]; of each it keeps the first `trim_s` and, after those, the frames at
/// which some gripper's leader torque still differs by more than [`GRIP_SQUEEZE_NM`] from
/// where it ends the pause (a squeeze still ramping up is part of the grip, not of the wait).
/// The stillness that ends the sequence is kept whole: nothing follows it, so staying is the
/// task's end, not a wait.
pub fn kept_frames(
    e: &Episode,
    phase: usize,
    len: usize,
    trim_s: Option<f64>,
    start_s: Option<f64>,
) -> Vec<usize> {
    if trim_s.is_none() && start_s.is_none() {
        return (0..len).collect();
    }
    let d = e.state_dim();
    let dof = e.spec.dof();
    let grippers = e.spec.gripper_indices();
    let leader = |k: usize| {
        let t = e.tick_of(k, phase);
        &e.leader[t * d..(t + 1) * d]
    };
    let still = |k: usize| (0..dof).all(|j| leader(k)[dof + j].abs() < REST_SPEED_RAD_S);
    let frame_s = e.tick_period_s * e.ticks_per_frame as f64;
    let steps = |s: f64| (s / frame_s).round() as usize;
    let mut out = Vec::with_capacity(len);
    let mut k = 0;
    if let Some(start_s) = start_s {
        // The start's wait is the arm's: the grippers may open meanwhile (the sponge
        // operator opens them as it waits).
        let arm_still = |k: usize| {
            (0..dof)
                .filter(|j| !grippers.contains(j))
                .all(|j| leader(k)[dof + j].abs() < REST_SPEED_RAD_S)
        };
        let end = (0..len).find(|&i| !arm_still(i)).unwrap_or(len);
        if end < len {
            out.extend(0..end.min(steps(start_s)));
            k = end;
        }
    }
    while k < len {
        if !still(k) {
            out.push(k);
            k += 1;
            continue;
        }
        let end = (k..len).find(|&i| !still(i)).unwrap_or(len);
        let Some(keep_steps) = trim_s.map(steps) else {
            out.extend(k..end);
            k = end;
            continue;
        };
        let last = leader(end - 1);
        out.extend((k..end).filter(|&i| {
            end == len
                || i < k + keep_steps
                || grippers
                    .iter()
                    .any(|&g| (leader(i)[2 * dof + g] - last[2 * dof + g]).abs() > GRIP_SQUEEZE_NM)
        }));
        k = end;
    }
    out
}

/// Values of a policy's state input for a robot state of `state_dim` values: doubled with
/// recent motion (`history_frames > 0`), [`ELAPSED_DIMS`] more with the elapsed time.
pub fn input_dim(state_dim: usize, config: &DatasetConfig) -> usize {
    let motion = if config.history_frames > 0 { 2 } else { 1 };
    motion * state_dim
        + if config.elapsed_time { ELAPSED_DIMS } else { 0 }
        + if config.rest_clock {
            REST_CLOCK_DIMS
        } else {
            0
        }
}

/// Arm-joint speed under which the follower arm counts as at rest for the rest clock
/// [rad/s]: above a demonstration's stillness (≤ 0.02 at a pause), below its motions except
/// their first and last few per cent, and above the ±0.1 rad/s a policy's arm trembles with
/// while it holds the cup.
pub const REST_SPEED_RAD_S: f32 = 0.2;

/// Longest rest the clock measures [s]; longer rests read the same.
pub const REST_CLOCK_MAX_S: f64 = 2.0;

/// [`REST_CLOCK_MAX_S`] in joint ticks at the recordings' 1 kHz (the scan bound in training).
const REST_CLOCK_MAX_TICKS: usize = 2000;

/// Values of the rest-clock input.
pub const REST_CLOCK_DIMS: usize = 2;

/// Time constant of the rest clock's decaying part [s]: about the demonstrations' pauses.
pub const REST_CLOCK_TAU_S: f64 = 0.3;

/// Gripper torque above which a still gripper counts as squeezing something for
/// [`DatasetConfig::rest_clock_gripped`] [N·m]: below the softest demonstrated grip (cup
/// 0.02–0.03), above an open or freely closing gripper's (~0).
pub const GRIP_SQUEEZE_NM: f32 = 0.01;

/// What counts as at rest for the rest clock of a robot: every arm joint slower than
/// [`REST_SPEED_RAD_S`] and, with [`DatasetConfig::rest_clock_gripped`], every gripper still
/// too and squeezing with more than [`GRIP_SQUEEZE_NM`]. Training and serving share it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RestRule {
    arm: Vec<usize>,
    /// The grippers that must squeeze, if the rule asks for a grip.
    grippers: Option<Vec<usize>>,
}

impl RestRule {
    /// The rule `config` asks for on `spec`.
    pub fn new(spec: &RobotSpec, config: &DatasetConfig) -> Self {
        Self {
            arm: spec.arm_indices(),
            grippers: config.rest_clock_gripped.then(|| spec.gripper_indices()),
        }
    }

    /// Whether a raw state `[θ, θ̇, τ]` is at rest.
    pub fn at_rest(&self, state_raw: &[f32]) -> bool {
        let dof = state_raw.len() / 3;
        let still = |j: usize| state_raw[dof + j].abs() < REST_SPEED_RAD_S;
        self.arm.iter().all(|&j| still(j))
            && self.grippers.as_ref().is_none_or(|g| {
                g.iter()
                    .all(|&j| still(j) && state_raw[2 * dof + j] > GRIP_SQUEEZE_NM)
            })
    }
}

/// Appends the rest-clock input for an arm at rest for `rest_s` seconds (0 = moving):
/// `min(rest, 2 s) / 1 s` and `exp(−rest / 0.3 s)`. Training and serving compute it the same way.
pub fn push_rest_clock(input: &mut Vec<f32>, rest_s: f64) {
    let r = rest_s.clamp(0.0, REST_CLOCK_MAX_S);
    input.push(r as f32);
    input.push((-r / REST_CLOCK_TAU_S).exp() as f32);
}

/// Seconds over which the elapsed-time input's linear part grows from 0 to 1 (about a
/// cup-stacking episode); later times keep growing linearly.
pub const ELAPSED_SCALE_S: f64 = 10.0;

/// Periods [s] of the elapsed-time input's sine and cosine pairs: from a quarter second
/// (sharp enough to place the end of a pause) to longer than an episode.
pub const ELAPSED_PERIODS_S: [f64; 6] = [0.25, 0.5, 1.0, 2.0, 4.0, 8.0];

/// Values of the elapsed-time input.
pub const ELAPSED_DIMS: usize = 1 + 2 * ELAPSED_PERIODS_S.len();

/// Appends the elapsed-time input for `t_s` seconds since the episode (or trial) began:
/// `t / 10 s`, then `sin(2πt/P), cos(2πt/P)` for every period of [`ELAPSED_PERIODS_S`] —
/// a Fourier embedding, as for a diffusion model's step, so that a linear projection can
/// resolve moments a quarter second apart (a bare `t / 10 s` left departures from rest
/// blurred). Training and serving compute it the same way.
pub fn push_elapsed(input: &mut Vec<f32>, t_s: f64) {
    input.push((t_s / ELAPSED_SCALE_S) as f32);
    for p in ELAPSED_PERIODS_S {
        let phase = std::f64::consts::TAU * t_s / p;
        input.push(phase.sin() as f32);
        input.push(phase.cos() as f32);
    }
}

/// Appends the recent motion `(past − now) / std` to a normalised state input (training and
/// serving measure it the same way).
pub fn push_motion(input: &mut Vec<f32>, past_raw: &[f32], now_raw: &[f32], norm: &Normalization) {
    input.extend(
        past_raw
            .iter()
            .zip(now_raw)
            .zip(&norm.state_std)
            .map(|((p, n), s)| (p - n) / s),
    );
}

/// Frame `t` of an episode as `cameras × 3 × H × W` f32 in [0, 1].
pub fn images_chw(e: &Episode, t: usize) -> Vec<f32> {
    let frame = &e.frames[t.min(e.frames.len() - 1)];
    let plane = 3 * e.height * e.width;
    let mut out = vec![0.0; e.cameras.len() * plane];
    for (rgb, chw) in frame.chunks_exact(plane).zip(out.chunks_exact_mut(plane)) {
        rgb8_to_chw(rgb, chw);
    }
    out
}

/// One rgb8 image (`H × W × 3` bytes, row-major) into `3 × H × W` f32 in [0, 1]; `out` has
/// the same length as `rgb`.
pub fn rgb8_to_chw(rgb: &[u8], out: &mut [f32]) {
    let plane = rgb.len() / 3;
    for (p, px) in rgb.chunks_exact(3).enumerate() {
        for ch in 0..3 {
            out[ch * plane + p] = f32::from(px[ch]) / 255.0;
        }
    }
}

/// Accumulates per-dimension sums for a mean and a floored standard deviation.
struct Moments {
    sum: Vec<f64>,
    sq: Vec<f64>,
    n: f64,
}

impl Moments {
    fn new(d: usize) -> Self {
        Self {
            sum: vec![0.0; d],
            sq: vec![0.0; d],
            n: 0.0,
        }
    }

    fn add(&mut self, x: impl Iterator<Item = f64>) {
        for (i, v) in x.enumerate() {
            self.sum[i] += v;
            self.sq[i] += v * v;
        }
        self.n += 1.0;
    }

    fn mean_std(&self, floor: f32) -> (Vec<f32>, Vec<f32>) {
        let n = self.n.max(1.0);
        let mean = self.sum.iter().map(|s| (s / n) as f32).collect();
        let std = self
            .sum
            .iter()
            .zip(&self.sq)
            .map(|(s, q)| ((q / n - (s / n).powi(2)).max(0.0).sqrt() as f32).max(floor))
            .collect();
        (mean, std)
    }
}

/// Statistics of the training split: the follower state over every step, the action over
/// every (step, chunk offset) pair — relative to the step's follower state where the config
/// asks for relative actions — exactly as [`Dataset::sample_at`] will present them.
fn normalization(
    episodes: &[Arc<Episode>],
    train: &[Sequence],
    config: &DatasetConfig,
) -> Normalization {
    let d = episodes[0].state_dim();
    let dof = episodes[0].spec.dof();
    // Arm angles relative to the follower where asked; velocities and grippers each by their
    // own flag (see [`RelativeScope`] for what each did in closed loop).
    let grippers = episodes[0].spec.gripper_indices();
    let scope = config.relative_scope;
    let action_relative: Vec<bool> = (0..d)
        .map(|i| {
            let joint = i % dof;
            config.relative_actions
                && (i < dof || (scope.velocities && i < 2 * dof))
                && (scope.grippers || !grippers.contains(&joint))
        })
        .collect();
    let (mut state, mut action) = (Moments::new(d), Moments::new(d));
    for s in train {
        let e = &episodes[s.episode];
        let tick = |k: usize| s.tick(e, k);
        for t in 0..s.len() {
            let obs = &e.follower[tick(t) * d..(tick(t) + 1) * d];
            state.add(obs.iter().map(|&v| f64::from(v)));
            for k in t..(t + config.chunk).min(s.len()) {
                let a = &e.leader[tick(k) * d..(tick(k) + 1) * d];
                action.add(
                    a.iter()
                        .zip(obs)
                        .zip(&action_relative)
                        .map(|((&a, &o), &rel)| f64::from(if rel { a - o } else { a })),
                );
            }
        }
    }
    let (state_mean, state_std) = state.mean_std(config.std_floor);
    let (action_mean, action_std) = action.mean_std(config.std_floor);
    Normalization {
        state_mean,
        state_std,
        action_mean,
        action_std,
        action_relative,
        language_mean: Vec::new(),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use bilat_schemas::cdr::{RosMessage, encode};
    use bilat_schemas::msg::{Header, Time};
    use std::collections::BTreeMap as Map;

    /// Writes a synthetic recording: follower θ of joint 0 = tick + offset, leader θ of joint 0 =
    /// tick + offset + 0.5, every pixel of frame k = k mod 256.
    pub(crate) fn write_episode(
        path: &Path,
        instruction: &str,
        ticks: usize,
        offset: f64,
        finished: bool,
    ) {
        let spec = RobotSpec::open_manipulator_x();
        let cams = ["overhead".to_owned(), "side".to_owned()];
        let (w, h) = (8u32, 6u32);
        let file = std::io::BufWriter::new(std::fs::File::create(path).expect("create"));
        let mut wr = mcap::WriteOptions::new()
            .profile("ros2")
            .create(file)
            .expect("writer");
        let channel = |wr: &mut mcap::Writer<_>, topic: &str, name: &str, text: &str| {
            let schema = wr
                .add_schema(name, "ros2msg", text.as_bytes())
                .expect("schema");
            wr.add_channel(schema, topic, "cdr", &Map::new())
                .expect("channel")
        };
        let ch_f = channel(
            &mut wr,
            "/follower/joint_state",
            JointState::TYPE_NAME,
            JointState::schema_text(),
        );
        let ch_l = channel(
            &mut wr,
            "/leader/joint_state",
            JointState::TYPE_NAME,
            JointState::schema_text(),
        );
        let ch_c: Vec<u16> = cams
            .iter()
            .map(|c| {
                channel(
                    &mut wr,
                    &format!("/camera/{c}"),
                    Image::TYPE_NAME,
                    Image::schema_text(),
                )
            })
            .collect();
        let ch_i = channel(
            &mut wr,
            "/instruction",
            StringMsg::TYPE_NAME,
            StringMsg::schema_text(),
        );
        let ch_m = channel(
            &mut wr,
            "/episode/meta",
            EpisodeMeta::TYPE_NAME,
            EpisodeMeta::schema_text(),
        );
        let put = |wr: &mut mcap::Writer<_>, ch: u16, seq: u32, t: u64, data: Vec<u8>| {
            let header = mcap::records::MessageHeader {
                channel_id: ch,
                sequence: seq,
                log_time: t,
                publish_time: t,
            };
            wr.write_to_known_channel(&header, &data).expect("write");
        };
        put(
            &mut wr,
            ch_i,
            0,
            0,
            encode(&StringMsg {
                data: instruction.into(),
            })
            .expect("enc"),
        );
        let names = spec.joint_names();
        for k in 0..ticks {
            let t = k as u64 * 1_000_000;
            for (ch, extra) in [(ch_f, 0.0), (ch_l, 0.5)] {
                let mut position = vec![0.1; 5];
                position[0] = k as f64 + offset + extra;
                let js = JointState {
                    header: Header {
                        stamp: Time::from_nanos(t),
                        frame_id: String::new(),
                    },
                    name: names.clone(),
                    position,
                    velocity: vec![0.0; 5],
                    effort: vec![0.01 * extra; 5],
                };
                put(&mut wr, ch, k as u32, t, encode(&js).expect("enc"));
            }
            if k % 10 == 0 {
                for &ch in &ch_c {
                    let img = Image {
                        header: Header {
                            stamp: Time::from_nanos(t),
                            frame_id: String::new(),
                        },
                        height: h,
                        width: w,
                        encoding: "rgb8".into(),
                        is_bigendian: 0,
                        step: 3 * w,
                        data: vec![(k / 10 % 256) as u8; (3 * w * h) as usize],
                    };
                    put(&mut wr, ch, k as u32, t, encode(&img).expect("enc"));
                }
            }
        }
        let meta = EpisodeMeta {
            schema_version: "1".into(),
            task: "cup-stacking".into(),
            robot_model: spec.model.clone(),
            robot_id: "t".into(),
            instruction: instruction.into(),
            mode: "teleop".into(),
            finished,
            joint_rate_hz: 1000.0,
            camera_rate_hz: 100.0,
            camera_names: cams.to_vec(),
            camera_width: w,
            camera_height: h,
            robot_spec_json: serde_json::to_string(&spec).expect("json"),
            ..EpisodeMeta::default()
        };
        put(
            &mut wr,
            ch_m,
            0,
            ticks as u64 * 1_000_000,
            encode(&meta).expect("enc"),
        );
        wr.finish().expect("finish");
    }

    /// A folder `name` with `episodes` synthetic 300-tick recordings (offsets 0, 1, …), loaded
    /// at 4-step chunks, no validation split and no DABI, plus `cfg`'s other settings.
    fn synthetic_dataset(name: &str, episodes: usize, cfg: DatasetConfig) -> (PathBuf, Dataset) {
        let d = dir(name);
        for i in 0..episodes {
            let path = d.join(format!("{i}.mcap"));
            write_episode(&path, "softly grasp the cup", 300, i as f64, true);
        }
        let cfg = DatasetConfig {
            chunk: 4,
            val_fraction: 0.0,
            dabi: false,
            ..cfg
        };
        let ds = Dataset::load(std::slice::from_ref(&d), cfg).expect("load");
        (d, ds)
    }

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("bilat-ds-{name}-{}", std::process::id()));
        std::fs::remove_dir_all(&d).ok();
        std::fs::create_dir_all(&d).expect("dir");
        d
    }

    /// Motion onsets are the samples with the follower arm at rest and the demonstration's
    /// arm about to move within the chunk; a moving follower, a static chunk and the gripper
    /// do not count.
    #[test]
    fn motion_onsets_are_the_ends_of_pauses() {
        let (d, mut ds) = synthetic_dataset("onsets", 1, DatasetConfig::default());
        assert_eq!(ds.train.len(), 1, "one sequence without DABI");
        let dof = ds.spec.dof();
        let sd = ds.state_dim();
        let e = Arc::get_mut(&mut ds.episodes[0]).expect("sole owner");
        // Joint 2 (index 1): the leader moves over ticks 0–50, pauses until 200, moves again;
        // the follower moves (velocity 0.5) until tick 60 and from 200. The gripper (index 4)
        // moves all the time and must not count.
        for k in 0..e.ticks() {
            let lead = if k < 50 {
                0.1 + 0.01 * k as f32
            } else if k <= 200 {
                0.6
            } else {
                0.6 + 0.01 * (k - 200) as f32
            };
            e.leader[k * sd] = 0.0; // the helper's joint 1 moves every tick
            e.leader[k * sd + 1] = lead;
            e.leader[k * sd + 4] = 0.01 * k as f32;
            let v = if (60..200).contains(&k) { 0.0 } else { 0.5 };
            for j in 0..dof {
                e.follower[k * sd + dof + j] = if j == 4 { 1.0 } else { v };
            }
        }
        // Frame t starts at tick 10 t; its chunk ends at frame t + 3.
        assert_eq!(ds.motion_onsets(false, 0.05, 0.02), vec![18, 19]);
        // With every sample counted at rest, every chunk that moves the arm is an onset
        // (the last frame's chunk is a single step and does not move).
        let all: Vec<usize> = (0..5).chain(18..29).collect();
        assert_eq!(ds.motion_onsets(false, 1.0, 0.02), all);
        assert!(ds.motion_onsets(false, 0.05, 1.0).is_empty());
        std::fs::remove_dir_all(&d).ok();
    }

    /// Grip transitions are the samples whose chunk changes a gripper's torque; those of a
    /// takeover episode count only when asked for.
    #[test]
    fn grip_transitions_leave_takeovers_out_unless_asked() {
        let (d, mut ds) = synthetic_dataset("transitions", 2, DatasetConfig::default());
        assert_eq!(ds.train.len(), 2, "one sequence per episode without DABI");
        let dof = ds.spec.dof();
        let sd = ds.state_dim();
        let g = ds.spec.gripper_indices()[0];
        for e in &mut ds.episodes {
            let e = Arc::get_mut(e).expect("sole owner");
            assert_eq!(e.mode, "teleop", "the recorded mode is read");
            // The grip tightens by 0.1 N·m over ticks 100–110, nothing else changes.
            for k in 0..e.ticks() {
                e.leader[k * sd + 2 * dof + g] = 0.01 * (k.clamp(100, 110) - 100) as f32;
            }
        }
        // Frame t's chunk runs from tick 10 t to tick 10 (t + 3): frames 8–10 span the ramp.
        let per_episode: Vec<usize> = (8..11).collect();
        let second: Vec<usize> = per_episode.iter().map(|i| i + 30).collect();
        let both: Vec<usize> = per_episode.iter().chain(&second).copied().collect();
        assert_eq!(ds.grip_transitions(false, 0.01, false), both);
        Arc::get_mut(&mut ds.episodes[1]).expect("sole owner").mode = MODE_TAKEOVER.into();
        assert_eq!(ds.grip_transitions(false, 0.01, false), per_episode);
        assert_eq!(ds.grip_transitions(false, 0.01, true), both);
        std::fs::remove_dir_all(&d).ok();
    }

    /// Settled holds are the samples whose follower squeezes (torque above the floor, either
    /// sign) while the leader's grip torque stays put over the chunk: not the ramp, not before
    /// the grip, not a grip too light to count.
    #[test]
    fn grip_holds_are_the_settled_squeezes() {
        let (d, mut ds) = synthetic_dataset("holds", 1, DatasetConfig::default());
        let dof = ds.spec.dof();
        let sd = ds.state_dim();
        let g = ds.spec.gripper_indices()[0];
        let e = Arc::get_mut(&mut ds.episodes[0]).expect("sole owner");
        // The leader's grip ramps to −0.1 N·m over ticks 100–110 and holds; the follower feels
        // +0.1 from tick 110 on, and only 0.005 from tick 250 (a grip too light to count).
        for k in 0..e.ticks() {
            e.leader[k * sd + 2 * dof + g] = -0.01 * (k.clamp(100, 110) - 100) as f32;
            e.follower[k * sd + 2 * dof + g] = match k {
                0..110 => 0.0,
                110..250 => 0.1,
                _ => 0.005,
            };
        }
        // Frame t starts at tick 10 t, its chunk ends at tick 10 (t + 3): frames 11–24 feel
        // the grip with the ramp behind them (frames 8–10 span the ramp).
        let holds: Vec<usize> = (11..25).collect();
        assert_eq!(ds.grip_holds(false, 0.015, 0.01), holds);
        assert!(
            ds.grip_holds(false, 0.2, 0.01).is_empty(),
            "a floor above the grip"
        );
        std::fs::remove_dir_all(&d).ok();
    }

    /// `trim_start_s` cuts only the stillness a sequence starts with; the pauses after it
    /// stay whole unless `trim_pauses_s` cuts them too.
    #[test]
    fn the_start_trim_cuts_the_first_stillness_only() {
        let (d, mut ds) = synthetic_dataset("trim-start", 1, DatasetConfig::default());
        let dof = ds.spec.dof();
        let sd = ds.state_dim();
        let e = Arc::get_mut(&mut ds.episodes[0]).expect("sole owner");
        // Frame k is tick 10 k. Still over ticks 0–99 (frames 0–9) and 150–249 (frames
        // 15–24); joint 0 moves at 0.5 rad/s otherwise; no grip torque anywhere.
        for k in 0..e.ticks() {
            let still = k < 100 || (150..250).contains(&k);
            for j in 0..dof {
                e.leader[k * sd + dof + j] = if still || j > 0 { 0.0 } else { 0.5 };
                e.leader[k * sd + 2 * dof + j] = 0.0;
            }
        }
        let frames = |trim, start| kept_frames(e, 0, 30, trim, start);
        let start_cut: Vec<usize> = (0..2).chain(10..30).collect();
        assert_eq!(frames(None, Some(0.02)), start_cut);
        // With both, the start keeps its 0.02 s and the later pause its 0.05 s.
        let both: Vec<usize> = (0..2).chain(10..20).chain(25..30).collect();
        assert_eq!(frames(Some(0.05), Some(0.02)), both);
        // The pause trim alone cuts the start to its own length.
        let pauses: Vec<usize> = (0..5).chain(10..20).chain(25..30).collect();
        assert_eq!(frames(Some(0.05), None), pauses);
        // A gripper opening during the arm's wait (as the sponge operator's does) leaves the
        // start's wait a wait for the start trim, and no pause for the pause trim.
        let g = ds.spec.gripper_indices()[0];
        let e = Arc::get_mut(&mut ds.episodes[0]).expect("sole owner");
        for k in 0..100 {
            e.leader[k * sd + dof + g] = 0.5;
        }
        let frames = |trim, start| kept_frames(e, 0, 30, trim, start);
        assert_eq!(frames(None, Some(0.02)), start_cut);
        let later: Vec<usize> = (0..20).chain(25..30).collect();
        assert_eq!(frames(Some(0.05), None), later);
        std::fs::remove_dir_all(&d).ok();
    }

    /// A pause cut by `trim_pauses_s` keeps its first frames and those of a squeeze still
    /// ramping; a pause that ends the sequence stays whole.
    #[test]
    fn trimmed_pauses_keep_their_start_and_the_squeeze_ramp() {
        let cfg = DatasetConfig {
            trim_pauses_s: Some(0.02),
            ..DatasetConfig::default()
        };
        let (d, mut ds) = synthetic_dataset("trim", 1, cfg);
        let dof = ds.spec.dof();
        let sd = ds.state_dim();
        let g = 2 * dof + ds.spec.gripper_indices()[0];
        let e = Arc::get_mut(&mut ds.episodes[0]).expect("sole owner");
        // Frame k is tick 10 k. The leader moves (joint 0 at 0.5 rad/s) except over ticks
        // 50–199 (frames 5–19), where every joint is still and the gripper's torque ramps
        // from 0 to 0.1 N·m over ticks 50–80, then holds.
        for k in 0..e.ticks() {
            let still = (50..200).contains(&k);
            for j in 0..dof {
                e.leader[k * sd + dof + j] = if still || j > 0 { 0.0 } else { 0.5 };
            }
            e.leader[k * sd + g] = (k.saturating_sub(50) as f32 / 30.0).min(1.0) * 0.1;
        }
        // The pause keeps its first 2 frames (0.02 s) and frame 7, where the squeeze is still
        // more than 0.01 N·m short of its hold; frames 8–19 go.
        let expect: Vec<usize> = (0..8).chain(20..30).collect();
        assert_eq!(kept_frames(e, 0, 30, Some(0.02), None), expect);
        assert_eq!(
            kept_frames(e, 0, 30, None, None),
            (0..30).collect::<Vec<_>>()
        );
        // Cut off at frame 15, the pause ends the sequence and stays whole.
        assert_eq!(
            kept_frames(e, 0, 15, Some(0.02), None),
            (0..15).collect::<Vec<_>>()
        );
        // A sequence over the kept frames skips the pause: a chunk that starts in it runs on
        // into the motion after it, and each step shows its own frame's images.
        let seq = Sequence {
            episode: 0,
            instruction: 0,
            phase: 0,
            frames: expect.clone().into(),
        };
        let sample = ds.sample_at(&seq, 7);
        let lead_theta0 = |frame: usize| {
            let e = &ds.episodes[0];
            let tick = e.tick_of(frame, 0);
            let mut a = e.leader[tick * sd..(tick + 1) * sd].to_vec();
            ds.norm.normalize_action(&mut a, &sample.state_raw);
            a[0]
        };
        for (k, frame) in [7, 20, 21, 22].into_iter().enumerate() {
            assert!(
                (sample.actions[k * sd] - lead_theta0(frame)).abs() < 1e-6,
                "chunk step {k} is frame {frame}"
            );
        }
        assert_eq!(sample.images, images_chw(&ds.episodes[0], 7));
        assert_eq!(
            ds.sample_at(&seq, 8).images,
            images_chw(&ds.episodes[0], 20)
        );
        std::fs::remove_dir_all(&d).ok();
    }

    /// A 300-tick recording loaded without DABI and with a rest clock (`gripped`: the
    /// gripped rule), in its scratch folder.
    fn rest_clock_dataset(name: &str, gripped: bool) -> (PathBuf, Dataset) {
        let cfg = DatasetConfig {
            rest_clock: true,
            rest_clock_gripped: gripped,
            ..DatasetConfig::default()
        };
        synthetic_dataset(name, 1, cfg)
    }

    /// The rest-clock input for `rest_s` seconds at rest.
    fn rest_clock_input(rest_s: f64) -> Vec<f32> {
        let mut v = Vec::new();
        push_rest_clock(&mut v, rest_s);
        v
    }

    /// The rest clock of a sample is the time since the follower arm last moved (the
    /// gripper does not count), or since the episode began.
    #[test]
    fn rest_clock_counts_from_the_last_moving_tick() {
        let (d, mut ds) = rest_clock_dataset("rest", false);
        let (dof, sd) = (ds.spec.dof(), ds.state_dim());
        let e = Arc::get_mut(&mut ds.episodes[0]).expect("sole owner");
        // The arm still until tick 100, moving over ticks 100–149, still again; the gripper
        // (index 4) always moving.
        for k in 0..e.ticks() {
            let v = if (100..150).contains(&k) { 0.5 } else { 0.0 };
            for j in 0..dof {
                e.follower[k * sd + dof + j] = if j == 4 { 1.0 } else { v };
            }
        }
        assert_eq!(ds.input_dim(), sd + REST_CLOCK_DIMS);
        let clock = |t: usize| ds.sample(false, t).state[sd..].to_vec();
        let want = rest_clock_input;
        assert_eq!(clock(0), want(0.0));
        assert_eq!(clock(5), want(0.05), "still since the episode began");
        assert_eq!(clock(12), want(0.0), "moving");
        assert_eq!(clock(20), want(0.051), "still since tick 149");
        std::fs::remove_dir_all(&d).ok();
    }

    /// With the gripped rule the clock runs only while the arm is still *and* the gripper
    /// is still and squeezing: a still arm with an open (unloaded) gripper, or a gripper
    /// still closing, reads as moving.
    #[test]
    fn gripped_rest_clock_counts_only_while_the_gripper_squeezes() {
        let (d, mut ds) = rest_clock_dataset("rest-gripped", true);
        let (dof, sd) = (ds.spec.dof(), ds.state_dim());
        let g = ds.spec.gripper_indices()[0];
        let e = Arc::get_mut(&mut ds.episodes[0]).expect("sole owner");
        // The arm still throughout; the gripper open and unloaded until tick 100, closing
        // over ticks 100–149 (moving, loaded), squeezing still from tick 150 on.
        for k in 0..e.ticks() {
            for j in 0..dof {
                let (v, tau) = match (j == g, k) {
                    (false, _) | (true, 0..100) => (0.0, 0.0),
                    (true, 100..150) => (1.5, 0.02),
                    (true, _) => (0.0, 0.03),
                };
                e.follower[k * sd + dof + j] = v;
                e.follower[k * sd + 2 * dof + j] = tau;
            }
        }
        let clock = |t: usize| ds.sample(false, t).state[sd..].to_vec();
        let want = rest_clock_input;
        assert_eq!(clock(5), want(0.0), "an unloaded gripper is not a grip");
        assert_eq!(clock(12), want(0.0), "closing");
        assert_eq!(clock(20), want(0.051), "squeezing still since tick 149");
        // The arm rule alone counts the open-gripper pause too.
        ds.config.rest_clock_gripped = false;
        assert_eq!(ds.sample(false, 5).state[sd..].to_vec(), want(0.05));
        std::fs::remove_dir_all(&d).ok();
    }

    /// The random-shift augmentation moves each camera's content by its own offset, repeats
    /// the edge into the uncovered border, and leaves the state and targets alone.
    #[test]
    fn image_shift_translates_each_camera_and_repeats_the_edge() {
        let (h, w) = (3, 4);
        let plane = h * w;
        // Two cameras; pixel value = camera·1000 + channel·100 + y·10 + x.
        let images: Vec<f32> = (0..2 * 3 * plane)
            .map(|i| {
                let (c, ch, p) = (i / (3 * plane), (i / plane) % 3, i % plane);
                (c * 1000 + ch * 100 + (p / w) * 10 + p % w) as f32
            })
            .collect();
        let mut s = Sample {
            state: vec![0.5; 2],
            motion: false,
            state_raw: vec![0.5; 2],
            images: images.clone(),
            instruction: 0,
            actions: vec![0.25; 2],
            action_pad: vec![0.0],
        };
        let px = |s: &Sample, c: usize, ch: usize, y: usize, x: usize| {
            s.images[(c * 3 + ch) * plane + y * w + x]
        };
        // Camera 0 right by 1 and up by 1; camera 1 not at all.
        s.shift_images(h, w, &[(1, -1), (0, 0)]);
        for ch in 0..3 {
            let base = (ch * 100) as f32;
            // (y, x) shows the source pixel (y + 1, x − 1), clamped to the image.
            assert_eq!(px(&s, 0, ch, 0, 0), base + 10.0);
            assert_eq!(px(&s, 0, ch, 0, 1), base + 10.0);
            assert_eq!(px(&s, 0, ch, 0, 3), base + 12.0);
            assert_eq!(px(&s, 0, ch, 1, 2), base + 21.0);
            assert_eq!(
                px(&s, 0, ch, 2, 3),
                base + 22.0,
                "bottom row repeats the last one"
            );
        }
        assert_eq!(&s.images[3 * plane..], &images[3 * plane..]);
        assert_eq!(
            (s.state.clone(), s.actions.clone()),
            (vec![0.5; 2], vec![0.25; 2])
        );
    }

    #[test]
    fn dabi_gives_ten_phase_offset_sequences_aligned_with_the_frames() {
        let d = dir("dabi");
        write_episode(&d.join("a.mcap"), "softly grasp the cup", 300, 0.0, true);
        let cfg = DatasetConfig {
            chunk: 4,
            val_fraction: 0.0,
            ..DatasetConfig::default()
        };
        let ds = Dataset::load(std::slice::from_ref(&d), cfg).expect("load");
        assert_eq!(ds.train.len(), 10);
        assert!(ds.train.iter().all(|s| s.len() == 30));
        assert_eq!(ds.len(false), 300);
        let seq = &ds.train[3];
        let s = ds.sample_at(seq, 7);
        // θ0 of the follower at tick 7·10 + 3 = 73.
        let theta = s.state[0] * ds.norm.state_std[0] + ds.norm.state_mean[0];
        assert!((theta - 73.0).abs() < 1e-3, "{theta}");
        // Frame 7: every pixel 7/255.
        assert!(s.images.iter().all(|v| (v - 7.0 / 255.0).abs() < 1e-6));
        assert_eq!(s.images.len(), 2 * 3 * 6 * 8);
        // Actions: leader θ0 at ticks 73, 83, 93, 103 (+0.5).
        // Angles and velocities are targets relative to the observed follower (θ0 = 73): the
        // first step's normalised θ0 is the leader's 0.5 lead. Torques stay absolute.
        assert_eq!(
            ds.norm.action_relative,
            (0..15).map(|i| i < 10).collect::<Vec<_>>()
        );
        let lead = s.actions[0] * ds.norm.action_std[0] + ds.norm.action_mean[0];
        assert!((lead - 0.5).abs() < 1e-3, "{lead}");
        // Torques stay absolute: the leader's effort 0.005.
        let tau = s.actions[10] * ds.norm.action_std[10] + ds.norm.action_mean[10];
        assert!((tau - 0.005).abs() < 1e-6, "{tau}");
        let mut a = s.actions.clone();
        for step in a.chunks_mut(15) {
            ds.norm.denormalize_action(step, &s.state_raw);
        }
        for (k, step) in a.chunks(15).enumerate() {
            assert!(
                (step[0] - (73.0 + 10.0 * k as f32 + 0.5)).abs() < 1e-3,
                "{k}: {}",
                step[0]
            );
        }
        assert_eq!(s.action_pad, vec![0.0; 4]);
        // A follower observed 0.2 off (θ0, and the absolute τ0): the relative θ0 targets now
        // include the way back; the absolute targets and the raw leader are unchanged.
        let mut shifted = s.clone();
        shifted.shift_state(&ds.norm, 0, 0.2);
        shifted.shift_state(&ds.norm, 10, 0.2);
        assert!((shifted.state_raw[0] - 73.2).abs() < 1e-4);
        let observed = shifted.state[0] * ds.norm.state_std[0] + ds.norm.state_mean[0];
        assert!((observed - 73.2).abs() < 1e-3, "{observed}");
        let lead = shifted.actions[0] * ds.norm.action_std[0] + ds.norm.action_mean[0];
        assert!((lead - 0.3).abs() < 1e-3, "{lead}");
        for (k, (a, b)) in s.actions.iter().zip(&shifted.actions).enumerate() {
            if k % 15 != 0 {
                assert_eq!(a, b, "target {k} moved");
            }
        }
        let mut back = shifted.actions.clone();
        for step in back.chunks_mut(15) {
            ds.norm.denormalize_action(step, &shifted.state_raw);
        }
        for (x, y) in back.iter().zip(&a) {
            assert!((x - y).abs() < 1e-3, "raw leader {x} != {y}");
        }
        // Absolute velocities and grippers (the options): only the arm angles stay relative.
        let arm_only = Dataset::load(
            std::slice::from_ref(&d),
            DatasetConfig {
                relative_scope: RelativeScope {
                    velocities: false,
                    grippers: false,
                },
                chunk: 4,
                val_fraction: 0.0,
                ..DatasetConfig::default()
            },
        )
        .expect("load");
        assert_eq!(
            arm_only.norm.action_relative,
            (0..15).map(|i| i < 4).collect::<Vec<_>>()
        );
        // Absolute actions (the option): the target is the leader's own value.
        let abs = Dataset::load(
            std::slice::from_ref(&d),
            DatasetConfig {
                relative_actions: false,
                chunk: 4,
                val_fraction: 0.0,
                ..DatasetConfig::default()
            },
        )
        .expect("load");
        let s_abs = abs.sample_at(&abs.train[3], 7);
        let mut first = s_abs.actions[..15].to_vec();
        abs.norm.denormalize_action(&mut first, &[1e6; 15]);
        assert!((first[0] - 73.5).abs() < 1e-3, "{}", first[0]);
        // The chunk runs past the end: padded and marked.
        let last = ds.sample_at(seq, 28);
        assert_eq!(last.action_pad, vec![0.0, 0.0, 1.0, 1.0]);
        // Recent motion (5 frames = 50 ticks back): (θ0 then − θ0 now) / std after the state,
        // clamped to the sequence's start, and re-measured when the state is shifted.
        let hist = Dataset::load(
            std::slice::from_ref(&d),
            DatasetConfig {
                history_frames: 5,
                chunk: 4,
                val_fraction: 0.0,
                ..DatasetConfig::default()
            },
        )
        .expect("load");
        assert_eq!(hist.input_dim(), 30);
        let motion = |s: &Sample| s.state[15] * hist.norm.state_std[0];
        let mut h7 = hist.sample_at(&hist.train[3], 7);
        assert_eq!(h7.state.len(), 30);
        assert_eq!(h7.state[..15], s.state[..15]);
        assert!(
            (motion(&h7) - (23.0 - 73.0)).abs() < 1e-3,
            "{}",
            motion(&h7)
        );
        let h2 = hist.sample_at(&hist.train[3], 2);
        assert!((motion(&h2) - (3.0 - 23.0)).abs() < 1e-3, "{}", motion(&h2));
        h7.shift_state(&hist.norm, 0, 0.2);
        assert!(
            (motion(&h7) - (23.0 - 73.2)).abs() < 1e-3,
            "{}",
            motion(&h7)
        );
        // Observation noise moves the reading and the motion measured from it, not the targets.
        let (before, targets) = (h7.state[0], h7.actions.clone());
        h7.add_observed_noise(0, &[0.5]);
        assert!((h7.state[0] - before - 0.5).abs() < 1e-6);
        let want = 23.0 - 73.2 - 0.5 * hist.norm.state_std[0];
        assert!((motion(&h7) - want).abs() < 1e-3, "{}", motion(&h7));
        assert_eq!(h7.actions, targets);
        // Elapsed time: tick 73 of a 1 kHz recording is 0.073 s, the last inputs; noise and a
        // shifted state leave them alone, with or without the recent motion before them.
        let mut want = Vec::new();
        push_elapsed(&mut want, 0.073);
        assert_eq!(want.len(), ELAPSED_DIMS);
        assert!((want[0] - 0.0073).abs() < 1e-7, "{}", want[0]);
        // The quarter-second pair: 0.073 s is 0.292 of its period.
        let phase = std::f32::consts::TAU * 0.292;
        assert!((want[1] - phase.sin()).abs() < 1e-5 && (want[2] - phase.cos()).abs() < 1e-5);
        for history_frames in [0, 5] {
            let timed = Dataset::load(
                std::slice::from_ref(&d),
                DatasetConfig {
                    history_frames,
                    elapsed_time: true,
                    chunk: 4,
                    val_fraction: 0.0,
                    ..DatasetConfig::default()
                },
            )
            .expect("load");
            let n = if history_frames > 0 { 30 } else { 15 };
            assert_eq!(timed.input_dim(), n + ELAPSED_DIMS);
            let mut t7 = timed.sample_at(&timed.train[3], 7);
            assert_eq!(t7.state[..15], s.state[..15]);
            assert_eq!(t7.state[n..], want[..]);
            t7.shift_state(&timed.norm, 0, 0.2);
            t7.add_observed_noise(0, &[0.5; 15]);
            assert_eq!(t7.state[n..], want[..]);
            // The first frame of phase 0 is t = 0: linear part 0, every sine 0, cosine 1.
            let t0 = timed.sample_at(&timed.train[0], 0);
            assert_eq!(t0.state[n], 0.0);
            assert!(t0.state[n + 1..].chunks(2).all(|sc| sc == [0.0, 1.0]));
        }
        // Without DABI: one sequence.
        let ds1 = Dataset::load(
            std::slice::from_ref(&d),
            DatasetConfig {
                dabi: false,
                val_fraction: 0.0,
                ..DatasetConfig::default()
            },
        )
        .expect("load");
        assert_eq!(ds1.train.len(), 1);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn split_is_by_episode_per_instruction_and_stats_come_from_training_only() {
        let d = dir("split");
        for i in 0..3 {
            write_episode(
                &d.join(format!("soft{i}.mcap")),
                "softly grasp the cup",
                100,
                1000.0 * i as f64,
                true,
            );
            write_episode(
                &d.join(format!("strong{i}.mcap")),
                "strongly grasp the cup",
                100,
                1000.0 * i as f64,
                true,
            );
        }
        let ds = Dataset::load(std::slice::from_ref(&d), DatasetConfig::default()).expect("load");
        assert_eq!(
            ds.instructions,
            vec![
                "softly grasp the cup".to_owned(),
                "strongly grasp the cup".to_owned()
            ]
        );
        let train_eps: std::collections::BTreeSet<usize> =
            ds.train.iter().map(|s| s.episode).collect();
        let val_eps: std::collections::BTreeSet<usize> = ds.val.iter().map(|s| s.episode).collect();
        assert!(train_eps.is_disjoint(&val_eps));
        assert_eq!(val_eps.len(), 2, "one held-out episode per instruction");
        let val_instr: std::collections::BTreeSet<usize> =
            ds.val.iter().map(|s| s.instruction).collect();
        assert_eq!(val_instr.len(), 2);
        // Held out: the last (offset 2000) of each; training mean of θ0 = mean over offsets 0 and 1000.
        let expected = 500.0 + 49.5; // mean of offsets 0 and 1000, plus the mean tick
        assert!(
            (ds.norm.state_mean[0] - expected).abs() < 1.0,
            "{}",
            ds.norm.state_mean[0]
        );
        // A constant dimension gets the floor, not zero.
        assert_eq!(ds.norm.state_std[5], 0.01);
        // Given validation recordings, those are the validation split and all of --data trains.
        let v = dir("split-val");
        write_episode(
            &v.join("held.mcap"),
            "softly grasp the cup",
            100,
            5000.0,
            true,
        );
        let ds = Dataset::load_split(
            std::slice::from_ref(&d),
            std::slice::from_ref(&v),
            DatasetConfig::default(),
        )
        .expect("load");
        let val_eps: std::collections::BTreeSet<usize> = ds.val.iter().map(|s| s.episode).collect();
        assert_eq!(val_eps.len(), 1);
        let held = ds.val[0].episode;
        assert!(ds.episodes[held].path.ends_with("held.mcap"));
        let train_eps: std::collections::BTreeSet<usize> =
            ds.train.iter().map(|s| s.episode).collect();
        assert_eq!(train_eps.len(), 6, "every --data recording trains");
        std::fs::remove_dir_all(&v).ok();
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn bad_files_are_reported_by_name_and_skipped_or_rejected() {
        let d = dir("bad");
        write_episode(&d.join("good.mcap"), "softly grasp the cup", 100, 0.0, true);
        write_episode(
            &d.join("unfinished.mcap"),
            "softly grasp the cup",
            100,
            0.0,
            false,
        );
        let full = std::fs::read(d.join("good.mcap")).expect("read");
        std::fs::write(d.join("truncated.mcap"), &full[..full.len() / 2]).expect("write");
        std::fs::write(d.join("garbage.mcap"), b"not an mcap file at all").expect("write");
        let ds = Dataset::load(std::slice::from_ref(&d), DatasetConfig::default()).expect("skips");
        let names: Vec<String> = ds
            .skipped
            .iter()
            .map(|(p, _)| p.file_name().expect("name").to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            vec!["garbage.mcap", "truncated.mcap", "unfinished.mcap"]
        );
        assert!(
            ds.skipped[1].1.contains("incomplete"),
            "{}",
            ds.skipped[1].1
        );
        assert_eq!(ds.episodes.len(), 1);
        let e = Dataset::load(
            std::slice::from_ref(&d),
            DatasetConfig {
                bad_files: BadFiles::Reject,
                ..DatasetConfig::default()
            },
        )
        .expect_err("rejects");
        assert!(e.to_string().contains("garbage.mcap"), "{e}");
        let e = Dataset::load(&[d.join("nothing-here")], DatasetConfig::default())
            .expect_err("missing");
        assert!(e.to_string().contains("nothing-here"), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }
}
