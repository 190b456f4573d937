//! `bilat-edge run`: autonomous trials. The cell runs in real time (1 kHz paced to the wall
//! clock), publishes an observation at the camera rate, executes the brain's action chunks
//! through [`crate::autonomous`], holds when none is valid, and records every trial to MCAP
//! like a demonstration (leader = the reference the follower tracked) plus the chunks received
//! and the controller state.
//!
//! With [`RunConfig::lockstep`] ([`Lockstep`]) the cell runs in sim time instead: as fast as it can, and at
//! every observation it waits for the chunk answering it before stepping on, so a trial's
//! outcome no longer depends on how busy the machine is (a policy-development tool for
//! simulated cells; a real arm cannot wait, and the default loop never does).
//!
//! One trial loop serves every cell: it runs over [`bilat_sim::cell::Cell`] and
//! [`bilat_sim::cell::StageTracker`], sized from the robot spec (5 joints for the cup cell, 14
//! for the bimanual ALPHA-α sponge cell), exactly as collection does.

use std::collections::HashSet;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, sync_channel};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use bilat_schemas::keys::{ANY_BRAIN_LIVELINESS, RobotId, Stream};
use bilat_schemas::msg::{EdgeStatus, Header, MODE_AUTONOMOUS, Time};
use bilat_schemas::robot::RobotSpec;
use bilat_sim::bimanual::{BimanualOperator, BimanualParams};
use bilat_sim::camera::{Camera, Renderer};
use bilat_sim::cell::{Cell, StageTracker, TeleopOperator};
use bilat_sim::omx;
use bilat_sim::operator::{Operator, OperatorParams};
use bilat_sim::sponge::SpongeTwistingCell;
use bilat_sim::stages::{CupStages, SpongeStages};
use bilat_sim::world::{ARM_DOF, CupStackingCell, Role, STEP_S};
use zenoh::Wait as _;

use crate::EdgeError;
use crate::autonomous::{Blend, Blender, Chunk, check_chunk};
use crate::collect::{CollectConfig, Task, begin_episode, finish_meta};
use crate::controller::{BilateralController, Reference};
use crate::recorder::{
    JointSample, Recorder, RecorderConfig, RecordingSummary, Tap, TapMsg, wall_clock_ns,
};
use crate::takeover::{
    Planner, SYNC_MAX_S, TakeoverConfig, TakeoverOutcome, Teleop, sync_hold, sync_leader, synced,
};

/// Settings of an autonomous run.
#[derive(Debug, Clone)]
pub struct RunConfig {
    /// The cell: task, instruction (forwarded, never interpreted), trials (`episodes`), seeds,
    /// output folder, robot id, cameras, controller, longest trial.
    pub cell: CollectConfig,
    /// How overlapping chunks are blended.
    pub blend: Blend,
    /// How long to wait for a brain before a trial starts [s]. Default 60.
    pub wait_brain_s: f64,
    /// Chunks kept for blending (the newest; `--blend-chunks`). Default 32.
    pub chunk_capacity: usize,
    /// Blend only the chunks answering the last this many seconds of observations (and the
    /// newest; `--blend-window-ms`). Default `None`: every chunk kept.
    pub blend_window_s: Option<f64>,
    /// A trial ends this long after its last stage is reached [s]. Default 0.5.
    pub settle_s: f64,
    /// Ask the brain for a chunk every this many camera frames (an observation is published
    /// on those frames only). Default 1: every frame, as temporal ensembling expects.
    pub query_every: u64,
    /// Sim-time trials instead of real time. Default `None` (real time).
    pub lockstep: Option<Lockstep>,
    /// The simulated operator takes each trial over at a set time and records the rest as a
    /// demonstration ([`crate::takeover`]). Default `None`.
    pub takeover: Option<TakeoverConfig>,
}

/// Sim-time trials: no pacing to the wall clock; at every observation the loop waits (up to
/// [`LOCKSTEP_WAIT_S`]) for the chunk answering it, which then applies from the next tick (1 ms
/// of latency in sim time), or `latency_s` after its observation. Recording messages are queued
/// blocking, never dropped.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Lockstep {
    /// Each chunk applies this long (sim time) after the observation it answers, a fixed
    /// stand-in for a real round trip; 0 = from the next tick [s].
    pub latency_s: f64,
}

/// Longest wait of a lockstep trial for the chunk answering one observation [s]; after it the
/// trial goes on without (and holds once no chunk covers the present).
pub const LOCKSTEP_WAIT_S: f64 = 10.0;

impl RunConfig {
    /// Defaults around a cell configuration.
    pub fn new(cell: CollectConfig) -> Self {
        Self {
            cell,
            blend: Blend::default(),
            wait_brain_s: 60.0,
            chunk_capacity: 32,
            blend_window_s: None,
            settle_s: 0.5,
            query_every: 1,
            lockstep: None,
            takeover: None,
        }
    }

    /// Checks the settings.
    pub fn validate(&self) -> Result<(), EdgeError> {
        self.cell.validate_cell()?;
        if let Blend::Ensemble { m } = self.blend
            && !m.is_finite()
        {
            return Err(EdgeError::Config(format!(
                "ensembling m = {m}: must be a finite number"
            )));
        }
        if !(self.wait_brain_s.is_finite() && self.wait_brain_s >= 0.0) {
            return Err(EdgeError::Config("--wait-brain-s must be ≥ 0".into()));
        }
        if self.chunk_capacity == 0 {
            return Err(EdgeError::Config(
                "--blend-chunks must be ≥ 1 (the chunks kept for blending)".into(),
            ));
        }
        if let Some(w) = self.blend_window_s
            && !(w.is_finite() && w > 0.0)
        {
            return Err(EdgeError::Config(
                "--blend-window-ms must be > 0 (the span of observations blended)".into(),
            ));
        }
        if let Some(l) = self.lockstep
            && !(l.latency_s.is_finite() && l.latency_s >= 0.0)
        {
            return Err(EdgeError::Config(
                "--lockstep-latency-ms must be ≥ 0".into(),
            ));
        }
        if self.query_every == 0 {
            return Err(EdgeError::Config(
                "--query-every must be ≥ 1 (camera frames between observations)".into(),
            ));
        }
        if let Some(k) = &self.takeover {
            k.validate()?;
            // The takeover's operator is the simulated human, who reads the instruction.
            self.cell.validate()?;
        }
        Ok(())
    }
}

/// How one trial went.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrialOutcome {
    /// Seed.
    pub seed: u64,
    /// The task's stage names, in order (`pick, move, place`; `grab, lift, twist`).
    pub stage_names: &'static [&'static str],
    /// Sim time each stage was reached [s], one per stage name.
    pub stages: Vec<Option<f64>>,
    /// All stages reached.
    pub success: bool,
    /// Grasp window [s].
    pub grasp_s: Option<(f64, f64)>,
    /// Trial duration [s].
    pub duration_s: f64,
    /// Chunks accepted / rejected.
    pub chunks_accepted: u64,
    /// Chunks rejected (undecodable, wrong robot or shape, NaN, limits at the first action,
    /// from another trial).
    pub chunks_rejected: u64,
    /// Chunks cut short at their first action beyond the limits (counted as they are queued
    /// for the loop; a chunk the queue could not take counts as rejected only).
    pub chunks_cut: u64,
    /// Time in hold [s].
    pub hold_s: f64,
    /// Round trip observation → chunk (edge wall clock): p50, p99 [s].
    pub round_trip_s: Option<(f64, f64)>,
    /// The wire share of it (round trip − brain queue − model): p50, p99 [s].
    pub wire_s: Option<(f64, f64)>,
    /// Ticks that started more than one period late (0 in lockstep).
    pub late_ticks: u64,
    /// Whether the trial ran in lockstep (sim time).
    pub lockstep: bool,
    /// The MCAP file.
    pub path: std::path::PathBuf,
    /// Messages the recorder could not take (queue full) — should be 0.
    pub dropped: u64,
    /// The operator's takeover, when the trial was taken over (its stages above include what
    /// the operator did).
    pub takeover: Option<TakeoverOutcome>,
    /// Why the operator could not take the trial over (it could not re-plan from the state,
    /// e.g. the cup out of reach); the policy went on with the trial.
    pub takeover_refused: Option<String>,
}

/// Counters shared with the Zenoh callback.
#[derive(Debug, Default)]
struct ChunkStats {
    accepted: AtomicU64,
    rejected: AtomicU64,
    cut: AtomicU64,
    last_rejection: Mutex<String>,
}

impl ChunkStats {
    fn reject(&self, why: String) {
        let n = self.rejected.fetch_add(1, Ordering::Relaxed);
        if n < 5 || n.is_power_of_two() {
            tracing::warn!("rejected action chunk #{}: {why}", n + 1);
        }
        *self
            .last_rejection
            .lock()
            .unwrap_or_else(PoisonError::into_inner) = why;
    }

    fn cut(&self, why: &str) {
        let n = self.cut.fetch_add(1, Ordering::Relaxed);
        if n < 3 || n.is_power_of_two() {
            tracing::info!("action chunk #{} cut short: {why}", n + 1);
        }
    }
}

/// The brains alive, from their liveliness tokens.
#[derive(Debug, Clone)]
pub struct BrainWatch {
    alive: Arc<Mutex<HashSet<String>>>,
    count: Arc<AtomicU64>,
    /// Wall clock when the last brain went [ns since the epoch].
    gone_wall_ns: Arc<AtomicU64>,
    _sub: Arc<zenoh::pubsub::Subscriber<()>>,
}

impl BrainWatch {
    /// Subscribes to `bilat/@brain/*` (with history: brains already up count at once).
    pub fn start(session: &zenoh::Session) -> Result<Self, EdgeError> {
        let alive = Arc::new(Mutex::new(HashSet::new()));
        let count = Arc::new(AtomicU64::new(0));
        let gone_wall_ns = Arc::new(AtomicU64::new(0));
        let (a, c, g) = (alive.clone(), count.clone(), gone_wall_ns.clone());
        let sub = session
            .liveliness()
            .declare_subscriber(ANY_BRAIN_LIVELINESS)
            .history(true)
            .callback(move |sample| {
                let key = sample.key_expr().as_str().to_owned();
                let mut set = a.lock().unwrap_or_else(PoisonError::into_inner);
                match sample.kind() {
                    zenoh::sample::SampleKind::Put => {
                        if set.insert(key.clone()) {
                            tracing::info!("brain up: {key}");
                        }
                    }
                    zenoh::sample::SampleKind::Delete => {
                        if set.remove(&key) {
                            tracing::warn!("brain gone: {key}");
                        }
                    }
                }
                if set.is_empty() {
                    g.store(wall_clock_ns(), Ordering::Release);
                }
                c.store(set.len() as u64, Ordering::Release);
            })
            .wait()
            .map_err(|e| EdgeError::Zenoh(format!("subscribing to {ANY_BRAIN_LIVELINESS}: {e}")))?;
        Ok(Self {
            alive,
            count,
            gone_wall_ns,
            _sub: Arc::new(sub),
        })
    }

    /// Number of brains alive.
    pub fn count(&self) -> u64 {
        self.count.load(Ordering::Acquire)
    }

    /// How long ago the last brain went [ms] (meaningful while none is alive).
    pub fn gone_ms_ago(&self) -> f64 {
        wall_clock_ns().saturating_sub(self.gone_wall_ns.load(Ordering::Acquire)) as f64 * 1e-6
    }

    /// Names of the brains alive.
    pub fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .alive
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .iter()
            .cloned()
            .collect();
        v.sort();
        v
    }

    /// Waits up to `timeout` for at least one brain.
    pub fn wait(&self, timeout: Duration) -> bool {
        let t0 = Instant::now();
        while self.count() == 0 {
            if t0.elapsed() >= timeout {
                return false;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        true
    }
}

/// Progress callback: (trial index, sim time, mode text).
pub type Progress<'a> = &'a dyn Fn(usize, f64, &str);

fn percentiles(v: &mut [f64]) -> Option<(f64, f64)> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    Some((at(0.5), at(0.99)))
}

/// The controller's mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    Autonomous,
    Hold,
}

/// Runs one autonomous trial of the configured task and records it.
pub fn run_trial(
    cfg: &RunConfig,
    index: usize,
    session: &zenoh::Session,
    brains: &BrainWatch,
    progress: Progress<'_>,
) -> Result<TrialOutcome, EdgeError> {
    let seed = cfg.cell.seed + index as u64;
    let trial = Trial {
        cfg,
        index,
        seed,
        session,
        brains,
        progress,
    };
    match cfg.cell.task {
        Task::CupStacking => {
            let planner = |cell: &CupStackingCell, t_s: f64, leader: &[f64]| {
                cup_takeover(cfg, seed, cell, t_s, leader)
            };
            trial.run(
                CupStackingCell::new(seed),
                CupStages::default(),
                Some(&planner),
            )
        }
        Task::SpongeTwisting => {
            let planner = |cell: &SpongeTwistingCell, t_s: f64, leader: &[f64]| {
                sponge_takeover(cfg, seed, cell, t_s, leader)
            };
            trial.run(
                SpongeTwistingCell::new(seed),
                SpongeStages::default(),
                Some(&planner),
            )
        }
    }
}

/// The cup operator taking over from the cell's state (see [`crate::takeover`]).
fn cup_takeover(
    cfg: &RunConfig,
    seed: u64,
    cell: &CupStackingCell,
    t_s: f64,
    leader: &[f64],
) -> Result<Box<dyn TeleopOperator>, String> {
    let intent = cfg.cell.task.intent(&cfg.cell.instruction)?;
    let angle: [f64; ARM_DOF] = std::array::from_fn(|j| leader[j]);
    let (mut follower, mut velocity) = ([0.0; ARM_DOF], [0.0; ARM_DOF]);
    cell.read(Role::Follower, &mut follower, &mut velocity);
    let op = Operator::take_over(
        intent,
        &cell.layout(),
        cell.cup_centre_m(),
        cell.cup_gripped(),
        seed,
        OperatorParams::default(),
        &omx::NOMINAL_INERTIA_KG_M2,
        cfg.cell.controller.force_gain,
        t_s,
        &angle,
        &follower,
    )?;
    Ok(Box::new(op))
}

/// The bimanual operator taking over from the cell's state (see [`crate::takeover`]).
fn sponge_takeover(
    cfg: &RunConfig,
    seed: u64,
    cell: &SpongeTwistingCell,
    t_s: f64,
    leader: &[f64],
) -> Result<Box<dyn TeleopOperator>, String> {
    let intent = cfg.cell.task.intent(&cfg.cell.instruction)?;
    let n = cell.spec().dof();
    let (mut follower, mut velocity) = (vec![0.0; n], vec![0.0; n]);
    cell.read_joints(Role::Follower, &mut follower, &mut velocity);
    let op = BimanualOperator::take_over(
        intent,
        cell.sponge_centre_m(),
        SpongeStages::grips(cell).iter().all(|g| *g),
        seed,
        BimanualParams::default(),
        &cell.nominal_inertia_kg_m2(),
        cfg.cell.controller.force_gain,
        t_s,
        leader,
        &follower,
    )?;
    Ok(Box::new(op))
}

/// What one trial needs besides its cell and stage tracker.
struct Trial<'a> {
    cfg: &'a RunConfig,
    index: usize,
    seed: u64,
    session: &'a zenoh::Session,
    brains: &'a BrainWatch,
    progress: Progress<'a>,
}

impl Trial<'_> {
    /// The trial on any cell: the same chunk path, watchdog, controller and recording for every
    /// robot, sized from the cell's spec.
    fn run<C, S>(
        self,
        mut cell: C,
        stages: S,
        planner: Option<Planner<'_, C>>,
    ) -> Result<TrialOutcome, EdgeError>
    where
        C: Cell,
        S: StageTracker<C> + Default,
    {
        let cfg = self.cfg;
        let cell_cfg = &cfg.cell;
        let seed = self.seed;
        let path = cell_cfg.named_path("run-", self.index);
        if path.exists() && !cell_cfg.force {
            return Err(EdgeError::Config(format!(
                "{} already exists: pass --force to overwrite it or choose another --out/--seed",
                path.display()
            )));
        }
        let robot = cell_cfg.robot_id.clone();
        let spec: RobotSpec = cell.spec().clone();
        let limits: Vec<f64> = spec.joints().map(|j| j.max_torque_nm).collect();
        let mut controller = BilateralController::new(
            &cell_cfg.controller,
            &cell.nominal_inertia_kg_m2(),
            cell.viscous_friction_nm_s(),
        )?;
        let cameras = cell_cfg.task.cameras();
        let mut renderer = Renderer::new(&cell, cell_cfg.camera_width, cell_cfg.camera_height);
        let mut rcfg = RecorderConfig::new(path.clone(), robot.clone(), spec.clone());
        rcfg.autonomous = true;
        rcfg.observe_every = cfg.query_every;
        let recorder = Recorder::start(rcfg, Some(self.session.clone()))?;
        let tap = recorder.tap();

        // Chunks: Zenoh callback → check → bounded queue → this loop.
        let stats = Arc::new(ChunkStats::default());
        let (tx, rx) = sync_channel::<Chunk>(64);
        let trial_wall_ns = wall_clock_ns();
        let sub = {
            let (stats, robot, spec) = (stats.clone(), robot.clone(), spec.clone());
            let key = Stream::ActionChunk.key(&robot);
            self.session
                .declare_subscriber(key.clone())
                .callback(move |sample| {
                    let bytes = sample.payload().to_bytes();
                    match check_chunk(&bytes, &robot, &spec, wall_clock_ns()) {
                        Ok(c) if c.observation_sent_wall_ns < trial_wall_ns => {
                            stats.reject("answers an observation of an earlier trial".into());
                        }
                        Ok(c) => {
                            let cut = c.cut.clone();
                            if tx.try_send(c).is_err() {
                                stats.reject("edge chunk queue full".into());
                            } else if let Some(why) = cut {
                                stats.cut(&why);
                            }
                        }
                        Err(why) => stats.reject(why),
                    }
                })
                .wait()
                .map_err(|e| EdgeError::Zenoh(format!("subscribing to {key}: {e}")))?
        };

        let mut meta = begin_episode(&tap, cell_cfg, &spec, &cameras, MODE_AUTONOMOUS, seed)?;

        let mut lp = Loop {
            blender: Blender::new(cfg.blend, spec.dof(), cfg.chunk_capacity)
                .with_window(cfg.blend_window_s),
            delayed: std::collections::VecDeque::new(),
            latency_s: cfg.lockstep.map_or(0.0, |l| l.latency_s),
            mode: Mode::Hold,
            reason: "no chunk yet".to_owned(),
            hold: Reference::zeros(spec.dof()),
            hold_ticks: 0,
            round_trips: Vec::with_capacity(4096),
            wire: Vec::with_capacity(4096),
            last_rtt: f64::NAN,
            max_ratio: 0.0,
            stats,
            robot,
            takeover_refused: None,
        };
        let io = LoopIo {
            cameras: &cameras,
            limits: &limits,
            tap: &tap,
            rx: &rx,
            brains: self.brains,
            index: self.index,
            progress: self.progress,
            lockstep: cfg.lockstep.is_some(),
        };
        let takeover = match (&cfg.takeover, planner) {
            (Some(k), Some(planner)) => Some(TakeoverIo {
                cfg: k,
                planner,
                seed,
                spec: &spec,
            }),
            _ => None,
        };
        let LoopEnd {
            stages,
            duration_s,
            late_ticks,
            teleop,
        } = lp.run(
            cfg,
            &mut cell,
            stages,
            &mut controller,
            &mut renderer,
            &io,
            takeover.as_ref(),
        )?;
        drop(sub);
        let takeover = match (teleop, &cfg.takeover) {
            (Some(t), Some(k)) => {
                Some(t.finish::<C>(duration_s, &k.path(cell_cfg, self.index, true))?)
            }
            _ => None,
        };

        let grasp_end = finish_meta(&mut meta, &stages, duration_s);
        tap.send(TapMsg::Meta {
            stamp_ns: (duration_s * 1e9) as u64,
            meta: Box::new(meta),
        })?;
        drop(tap);
        let recording: RecordingSummary = recorder.finish()?;
        Ok(TrialOutcome {
            seed,
            stage_names: stages.names(),
            stages: stages.reached_s(),
            success: stages.all_reached(),
            grasp_s: stages.grasp_window_s().0.zip(grasp_end),
            duration_s,
            chunks_accepted: lp.stats.accepted.load(Ordering::Relaxed),
            chunks_rejected: lp.stats.rejected.load(Ordering::Relaxed),
            chunks_cut: lp.stats.cut.load(Ordering::Relaxed),
            hold_s: lp.hold_ticks as f64 * STEP_S,
            round_trip_s: percentiles(&mut lp.round_trips),
            wire_s: percentiles(&mut lp.wire),
            late_ticks,
            lockstep: cfg.lockstep.is_some(),
            path,
            dropped: recording.dropped,
            takeover,
            takeover_refused: lp.takeover_refused.take(),
        })
    }
}

/// What the 1 kHz loop reads and writes besides the cell and the controller.
struct LoopIo<'a> {
    cameras: &'a [Camera],
    /// Torque limit of every joint, spec order [N·m].
    limits: &'a [f64],
    tap: &'a crate::recorder::Tap,
    rx: &'a Receiver<Chunk>,
    brains: &'a BrainWatch,
    index: usize,
    progress: Progress<'a>,
    /// Recording messages are queued blocking (lockstep).
    lockstep: bool,
}

/// What a takeover needs in the loop.
struct TakeoverIo<'a, C> {
    cfg: &'a TakeoverConfig,
    planner: Planner<'a, C>,
    seed: u64,
    spec: &'a RobotSpec,
}

/// How the loop ended.
struct LoopEnd<S> {
    stages: S,
    /// The trial's sim duration [s].
    duration_s: f64,
    late_ticks: u64,
    /// The operator's part, when the trial was taken over (its demonstration still to be
    /// finished).
    teleop: Option<Box<Teleop<S>>>,
}

/// Who drives the trial.
enum Control<S> {
    /// The policy's chunks (or the watchdog's hold).
    Policy,
    /// The follower holds while the leader comes over (since sim time `since_s`).
    Sync { since_s: f64, hold: Box<Reference> },
    /// The operator, by teleoperation, recording a demonstration.
    Teleop(Box<Teleop<S>>),
}

/// The state of the 1 kHz loop.
struct Loop {
    blender: Blender,
    /// Lockstep with a latency: chunks taken, not yet due (in observation order).
    delayed: std::collections::VecDeque<Chunk>,
    /// [`Lockstep::latency_s`] (0 in real time).
    latency_s: f64,
    mode: Mode,
    reason: String,
    hold: Reference,
    hold_ticks: u64,
    round_trips: Vec<f64>,
    wire: Vec<f64>,
    last_rtt: f64,
    max_ratio: f64,
    stats: Arc<ChunkStats>,
    robot: RobotId,
    /// Why the operator could not take the trial over, when it could not.
    takeover_refused: Option<String>,
}

impl Loop {
    fn status(&mut self, t: f64) -> TapMsg {
        let status = EdgeStatus {
            header: Header {
                stamp: Time::from_secs_f64(t),
                frame_id: self.robot.as_str().to_owned(),
            },
            mode: match self.mode {
                Mode::Autonomous => "autonomous".to_owned(),
                Mode::Hold => "hold".to_owned(),
            },
            reason: self.reason.clone(),
            chunks_accepted: self.stats.accepted.load(Ordering::Relaxed),
            chunks_rejected: self.stats.rejected.load(Ordering::Relaxed),
            last_rejection: self
                .stats
                .last_rejection
                .try_lock()
                .map(|s| s.clone())
                .unwrap_or_default(),
            last_round_trip_s: self.last_rtt,
            hold_s: self.hold_ticks as f64 * STEP_S,
            max_torque_ratio: self.max_ratio,
        };
        self.max_ratio = 0.0;
        TapMsg::Status {
            stamp_ns: (t * 1e9).round() as u64,
            status: Box::new(status),
        }
    }

    /// Checks a received chunk against the present and, when it may apply, records it and
    /// hands it to the blender. Returns whether it was accepted.
    fn take(&mut self, mut chunk: Chunk, t: f64, stamp_ns: u64, tap: &Tap, block: bool) -> bool {
        if chunk.t0_s > t + 0.05 {
            self.stats.reject(format!(
                "answers an observation at {:.3} s, later than now ({t:.3} s)",
                chunk.t0_s
            ));
            return false;
        }
        self.stats.accepted.fetch_add(1, Ordering::Relaxed);
        let rtt = chunk.round_trip_s();
        self.last_rtt = rtt;
        self.round_trips.push(rtt);
        self.wire.push(rtt - chunk.queue_s - chunk.model_s);
        tap.put(
            TapMsg::Chunk {
                stamp_ns,
                bytes: std::mem::take(&mut chunk.bytes),
            },
            block,
        );
        if self.latency_s > 0.0 {
            self.delayed.push_back(chunk);
        } else {
            self.blender.push(chunk);
        }
        true
    }

    /// Lockstep: waits until the chunk answering the observation of sim time `t` has been
    /// taken, a chunk has been rejected (the answer, unusable: the watchdog holds once no chunk
    /// covers the present), the brain is gone, or [`LOCKSTEP_WAIT_S`] has passed (then warns,
    /// and the trial goes on). A recorder that has stopped publishes no observation to wait
    /// for: the trial goes on, and ends with the recorder's error.
    fn await_answer(&mut self, t: f64, stamp_ns: u64, io: &LoopIo<'_>) {
        let give_up = Instant::now() + Duration::from_secs_f64(LOCKSTEP_WAIT_S);
        let rejected = self.stats.rejected.load(Ordering::Relaxed);
        loop {
            if io.brains.count() == 0
                || !io.tap.is_running()
                || self.stats.rejected.load(Ordering::Relaxed) > rejected
            {
                return;
            }
            let now = Instant::now();
            if now >= give_up {
                tracing::warn!(
                    "{}: lockstep: no chunk answered the observation at {t:.3} s within {LOCKSTEP_WAIT_S} s; going on",
                    self.robot
                );
                return;
            }
            let slice = (give_up - now).min(Duration::from_millis(50));
            if let Ok(chunk) = io.rx.recv_timeout(slice) {
                let answers = (chunk.t0_s - t).abs() < 0.5 * STEP_S;
                if self.take(chunk, t, stamp_ns, io.tap, true) && answers {
                    return;
                }
            }
        }
    }

    /// The trial loop on any cell.
    #[allow(clippy::too_many_arguments, clippy::too_many_lines)]
    fn run<C, S>(
        &mut self,
        cfg: &RunConfig,
        cell: &mut C,
        mut stages: S,
        controller: &mut BilateralController,
        renderer: &mut Renderer,
        io: &LoopIo<'_>,
        takeover: Option<&TakeoverIo<'_, C>>,
    ) -> Result<LoopEnd<S>, EdgeError>
    where
        C: Cell,
        S: StageTracker<C> + Default,
    {
        let c = &cfg.cell;
        let ticks_per_frame = (1.0 / (c.camera_rate_hz * c.controller.period_s)).round() as u64;
        let mut max_ticks = (c.max_duration_s / STEP_S) as u64;
        let n = cell.spec().dof();
        let (tap, limits) = (io.tap, io.limits);
        let inertia = cell.nominal_inertia_kg_m2();
        // Every per-joint buffer is allocated once, here.
        let zeros = vec![0.0; n];
        let (mut ql, mut vl, mut qf, mut vf) =
            (zeros.clone(), zeros.clone(), zeros.clone(), zeros.clone());
        let (mut gl, mut gf, mut leader_tau) = (zeros.clone(), zeros.clone(), zeros.clone());
        let mut hand = zeros;
        let mut reference = Reference::zeros(n);
        let mut late = 0u64;
        let mut success_since: Option<f64> = None;
        let mut brain_was_alive = io.brains.count() > 0;
        let lockstep = cfg.lockstep.is_some();
        let mut control: Control<S> = Control::Policy;
        // Ticks between observations (the recorder publishes every `query_every`-th frame).
        let ticks_per_observation = ticks_per_frame * cfg.query_every.max(1);
        cell.read_joints(Role::Follower, &mut qf, &mut vf);
        self.hold = Reference::hold(&qf);
        tap.put(self.status(0.0), lockstep);
        let start = Instant::now();
        let mut tick = 0u64;
        while tick < max_ticks {
            let t = tick as f64 * STEP_S;
            if !lockstep {
                let deadline = start + Duration::from_micros(tick * 1000);
                let now = Instant::now();
                if deadline > now {
                    std::thread::sleep(deadline - now);
                } else if now - deadline > Duration::from_millis(1) {
                    late += 1;
                }
            }
            let stamp_ns = tick * 1_000_000;
            cell.read_joints(Role::Leader, &mut ql, &mut vl);
            cell.read_joints(Role::Follower, &mut qf, &mut vf);

            while let Ok(chunk) = io.rx.try_recv() {
                self.take(chunk, t, stamp_ns, tap, lockstep);
            }
            let latency_s = self.latency_s;
            while let Some(c) = self
                .delayed
                .pop_front_if(|c| c.t0_s + latency_s <= t + 1e-9)
            {
                self.blender.push(c);
            }
            self.blender.prune(t);

            cell.gravity_model_nm(&ql, &mut gl);
            cell.gravity_model_nm(&qf, &mut gf);
            if let (Control::Policy, Some(k)) = (&control, takeover)
                && t >= k.cfg.after_s
                && self.takeover_refused.is_none()
            {
                let last = (self.mode == Mode::Autonomous).then_some(&reference);
                control = Control::Sync {
                    since_s: t,
                    hold: Box::new(sync_hold(&qf, last)),
                };
                tracing::info!("{}: the operator takes over at {t:.3} s", self.robot);
            }
            if let Control::Sync { since_s, hold } = &control {
                let target = &hold.angle[..n];
                let on_frame = tick.is_multiple_of(ticks_per_frame);
                if on_frame
                    && (synced(target, &ql, &vl) || t - since_s >= SYNC_MAX_S)
                    && let Some(k) = takeover
                {
                    match (k.planner)(cell, t, &ql) {
                        Ok(operator) => {
                            let path = k.cfg.path(c, io.index, false);
                            let teleop = Teleop::start(
                                c,
                                k.spec,
                                io.cameras,
                                k.seed,
                                operator,
                                S::default(),
                                *since_s,
                                tick,
                                path,
                            )?;
                            control = Control::Teleop(Box::new(teleop));
                            // The operator finishes the task from here: a trial's time more.
                            max_ticks = max_ticks.max(tick + (c.max_duration_s / STEP_S) as u64);
                        }
                        Err(why) => {
                            // E.g. the cup knocked out of reach: no demonstration from here;
                            // the policy goes on with the trial.
                            tracing::warn!(
                                "{}: the operator cannot take over at {t:.3} s: {why}",
                                self.robot
                            );
                            self.takeover_refused = Some(format!("at {t:.2} s: {why}"));
                            control = Control::Policy;
                        }
                    }
                }
            }

            let mut follower_cmd = [0.0; crate::controller::MAX_JOINTS];
            match &mut control {
                Control::Policy => {
                    self.policy_reference(t, &qf, io, &mut brain_was_alive, &mut reference);
                    follower_cmd = controller.follow(&reference, &qf, &gf, limits);
                    // The leader arms are unused in autonomous mode: hold them up, damped.
                    for j in 0..n {
                        leader_tau[j] = gl[j] - 0.01 * vl[j];
                    }
                }
                Control::Sync { hold, .. } => {
                    reference = **hold;
                    follower_cmd = controller.follow(&reference, &qf, &gf, limits);
                    sync_leader(
                        controller,
                        &inertia,
                        &hold.angle[..n],
                        &ql,
                        &gl,
                        &mut leader_tau,
                    );
                }
                Control::Teleop(teleop) => {
                    let cmd = controller.tick(&ql, &qf, &gl, &gf);
                    let l = *controller.leader.state();
                    teleop
                        .operator
                        .hand_torques(t, &ql, &l.velocity[..n], STEP_S, &mut hand);
                    for j in 0..n {
                        leader_tau[j] = cmd.leader[j] + hand[j];
                    }
                    follower_cmd[..n].copy_from_slice(&cmd.follower[..n]);
                }
            }
            for (i, lim) in limits.iter().enumerate() {
                self.max_ratio = self.max_ratio.max(follower_cmd[i].abs() / lim);
            }
            cell.set_joint_torques(Role::Follower, &follower_cmd[..n]);
            cell.set_joint_torques(Role::Leader, &leader_tau);

            let f = *controller.follower.state();
            let follower =
                JointSample::from_slices(&f.angle[..n], &f.velocity[..n], &f.torque[..n]);
            let leader = if let Control::Teleop(teleop) = &control {
                let l = *controller.leader.state();
                let leader =
                    JointSample::from_slices(&l.angle[..n], &l.velocity[..n], &l.torque[..n]);
                teleop.joints(tick, leader, follower)?;
                leader
            } else {
                JointSample::from_slices(
                    &reference.angle[..n],
                    &reference.velocity[..n],
                    &reference.torque[..n],
                )
            };
            tap.put(
                TapMsg::Joints {
                    stamp_ns,
                    leader,
                    follower,
                },
                lockstep,
            );
            if tick.is_multiple_of(ticks_per_frame) {
                for (k, cam) in io.cameras.iter().enumerate() {
                    let mut rgb = vec![0u8; 3 * c.camera_width * c.camera_height];
                    renderer.render(cell, cam, &mut rgb);
                    let (width, height) = (c.camera_width as u32, c.camera_height as u32);
                    if let Control::Teleop(teleop) = &control {
                        teleop.image(tick, k, width, height, rgb.clone())?;
                    }
                    tap.put(
                        TapMsg::Image {
                            stamp_ns,
                            camera: k,
                            width,
                            height,
                            rgb,
                        },
                        lockstep,
                    );
                }
            }
            if lockstep
                && matches!(control, Control::Policy)
                && tick.is_multiple_of(ticks_per_observation)
            {
                self.await_answer(t, stamp_ns, io);
            }
            cell.step_world();
            stages.update(cell);
            let mode = match &control {
                Control::Policy => match self.mode {
                    Mode::Autonomous => "autonomous",
                    Mode::Hold => "hold",
                },
                Control::Sync { .. } => "takeover",
                Control::Teleop(teleop) => teleop.operator.phase_name(),
            };
            if tick.is_multiple_of(100) {
                tap.put(self.status(t), lockstep);
                (io.progress)(io.index, t, mode);
            }
            tick += 1;
            match &mut control {
                Control::Teleop(teleop) => {
                    if teleop.after_step(cell, tick) {
                        break;
                    }
                }
                Control::Sync { .. } => {}
                Control::Policy => {
                    if stages.all_reached() {
                        let since = *success_since.get_or_insert(t);
                        if t - since >= cfg.settle_s {
                            break;
                        }
                    }
                }
            }
        }
        let end = cell.time_s();
        tap.put(self.status(end), lockstep);
        let teleop = match control {
            Control::Teleop(t) => Some(t),
            _ => None,
        };
        Ok(LoopEnd {
            stages,
            duration_s: end,
            late_ticks: late,
            teleop,
        })
    }

    /// The policy's reference for sim time `t` (the blended chunks, or the watchdog's hold when
    /// no valid chunk covers now or the brain is gone); switches and reports the mode.
    fn policy_reference(
        &mut self,
        t: f64,
        qf: &[f64],
        io: &LoopIo<'_>,
        brain_was_alive: &mut bool,
        reference: &mut Reference,
    ) {
        let lockstep = io.lockstep;
        let alive = io.brains.count() > 0;
        if *brain_was_alive && !alive {
            self.blender.clear();
            self.delayed.clear();
        }
        *brain_was_alive = alive;
        let valid = alive && self.blender.reference(t, reference);
        let new_mode = if valid { Mode::Autonomous } else { Mode::Hold };
        if new_mode != self.mode {
            if new_mode == Mode::Hold {
                self.hold = Reference::hold(qf);
                self.reason = if alive {
                    match self.blender.horizon_s() {
                        Some(h) => {
                            format!("no valid chunk covers {t:.3} s (latest ends {h:.3} s)")
                        }
                        None => format!("no valid chunk covers {t:.3} s"),
                    }
                } else {
                    format!(
                        "brain gone: no brain liveliness token at {t:.3} s ({:.2} ms after the token was lost)",
                        io.brains.gone_ms_ago()
                    )
                };
                tracing::warn!("{}: hold: {}", self.robot, self.reason);
            } else {
                self.reason.clear();
                tracing::info!("{}: autonomous at {t:.3} s", self.robot);
            }
            self.mode = new_mode;
            io.tap.put(self.status(t), lockstep);
        }
        if self.mode == Mode::Hold {
            *reference = self.hold;
            self.hold_ticks += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> RunConfig {
        let robot = RobotId::new("cell-1").expect("robot id");
        RunConfig::new(CollectConfig::new(
            Task::CupStacking,
            "softly grasp the cup",
            std::path::PathBuf::from("runs"),
            robot,
        ))
    }

    #[test]
    fn a_lockstep_latency_must_be_non_negative() {
        let mut cfg = config();
        cfg.validate().expect("defaults are valid");
        for ok in [0.0, 0.012] {
            cfg.lockstep = Some(Lockstep { latency_s: ok });
            cfg.validate().expect("lockstep with a latency");
        }
        for bad in [-0.001, f64::NAN, f64::INFINITY] {
            cfg.lockstep = Some(Lockstep { latency_s: bad });
            let e = cfg.validate().expect_err("bad latency").to_string();
            assert!(e.contains("must be ≥ 0"), "{bad}: {e}");
        }
    }

    #[test]
    fn a_blend_window_must_be_positive() {
        let mut cfg = config();
        cfg.blend_window_s = Some(0.32);
        cfg.validate().expect("a 320 ms window");
        for bad in [0.0, -0.1, f64::NAN, f64::INFINITY] {
            cfg.blend_window_s = Some(bad);
            let e = cfg.validate().expect_err("bad window").to_string();
            assert!(e.contains("--blend-window-ms must be > 0"), "{bad}: {e}");
        }
    }
}
