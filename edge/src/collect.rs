//! Teleoperated demonstration collection: the simulated operator drives the leader, the
//! follower copies it under 4-channel bilateral control at 1 kHz, and every tick, frame and
//! the instruction go to the recorder (MCAP + Zenoh, on its own thread).
//!
//! Collection runs in simulated time as fast as the CPU allows; the recorder applies
//! backpressure (the simulation waits for the disk, never drops data), which is safe because
//! no real-time deadline exists in simulation.

use std::path::{Path, PathBuf};
use std::time::Instant;

use bilat_schemas::SCHEMA_VERSION;
use bilat_schemas::keys::RobotId;
use bilat_schemas::msg::{EpisodeMeta, MODE_TELEOP};
use bilat_schemas::robot::{JointKind, RobotSpec};
use bilat_sim::bimanual::{BimanualOperator, BimanualParams};
use bilat_sim::camera::{Camera, Renderer, cup_cell_cameras};
use bilat_sim::cell::{Cell, StageTracker, TeleopOperator};
use bilat_sim::disturbance::Pushes;
use bilat_sim::omx;
use bilat_sim::operator::{GripIntent, Operator, OperatorParams};
use bilat_sim::sponge::{SpongeTwistingCell, sponge_cell_cameras};
use bilat_sim::stages::{CupStages, SPONGE_STAGE_NAMES, STAGE_NAMES, SpongeStages};
use bilat_sim::world::{ARM_DOF, CupStackingCell, Role, STEP_S};

use crate::EdgeError;
use crate::controller::{BilateralConfig, BilateralController};
use crate::recorder::{JointSample, Recorder, RecorderConfig, RecordingSummary, TapMsg};

/// The tasks a cell can run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    /// Unimanual cup stacking on an OpenManipulator-X.
    CupStacking,
    /// Bimanual sponge twisting on ALPHA-α (two 6-DOF + gripper arms).
    SpongeTwisting,
}

impl Task {
    /// Name as written in files and metadata.
    pub fn name(self) -> &'static str {
        match self {
            Task::CupStacking => "cup-stacking",
            Task::SpongeTwisting => "sponge-twisting",
        }
    }

    /// The robot of the task's cell.
    pub fn spec(self) -> RobotSpec {
        match self {
            Task::CupStacking => RobotSpec::open_manipulator_x(),
            Task::SpongeTwisting => RobotSpec::alpha_alpha(),
        }
    }

    /// Stage names in order.
    pub fn stage_names(self) -> &'static [&'static str] {
        match self {
            Task::CupStacking => &STAGE_NAMES,
            Task::SpongeTwisting => &SPONGE_STAGE_NAMES,
        }
    }

    /// The cell's cameras (names as in the spec).
    pub fn cameras(self) -> Vec<Camera> {
        match self {
            Task::CupStacking => cup_cell_cameras(),
            Task::SpongeTwisting => sponge_cell_cameras(),
        }
    }

    /// The grip the simulated operator reads from an instruction; the error names the forms it
    /// understands for this task.
    pub fn intent(self, instruction: &str) -> Result<GripIntent, String> {
        match self {
            Task::CupStacking => GripIntent::from_instruction(instruction),
            Task::SpongeTwisting => BimanualOperator::intent_from_instruction(instruction),
        }
    }

    /// What `collect` prints for a successful episode ("stacked the cup").
    pub fn success_text(self) -> &'static str {
        match self {
            Task::CupStacking => "stacked the cup",
            Task::SpongeTwisting => "twisted the sponge",
        }
    }
}

/// Settings of one collection run.
#[derive(Debug, Clone)]
pub struct CollectConfig {
    /// Task.
    pub task: Task,
    /// Operator instruction, e.g. "softly grasp the cup".
    pub instruction: String,
    /// Number of episodes.
    pub episodes: usize,
    /// Seed of the first episode; episode i uses seed + i.
    pub seed: u64,
    /// Output folder.
    pub out: PathBuf,
    /// Robot id (Zenoh key expressions, metadata).
    pub robot_id: RobotId,
    /// Camera frame width [px]. Default 64.
    pub camera_width: usize,
    /// Camera frame height [px]. Default 64.
    pub camera_height: usize,
    /// Camera rate [Hz]. Default 100.
    pub camera_rate_hz: f64,
    /// Longest episode [s] before it is cut off as failed. Default 20.
    pub max_duration_s: f64,
    /// Overwrite existing episode files.
    pub force: bool,
    /// Bilateral controller settings.
    pub controller: BilateralConfig,
    /// Peak acceleration of the random pushes on the follower's arm joints in free motion
    /// [rad/s²]: joint j is pushed with up to `push · 2·J_j` N·m, J_j the cell's nominal
    /// inertia, 2J that of the coupled leader–follower pair (`sim::disturbance`; DART-style
    /// recovery data). 0 = none.
    pub push_rad_s2: f64,
}

/// Mean pause between two pushes on the follower [s].
pub const PUSH_MEAN_PAUSE_S: f64 = 0.5;
/// Largest push accepted [rad/s²] (pushes this hard throw the arm about).
pub const MAX_PUSH_RAD_S2: f64 = 200.0;

impl CollectConfig {
    /// Defaults for a task and instruction.
    pub fn new(task: Task, instruction: &str, out: PathBuf, robot_id: RobotId) -> Self {
        Self {
            task,
            instruction: instruction.to_owned(),
            episodes: 1,
            seed: 0,
            out,
            robot_id,
            camera_width: 64,
            camera_height: 64,
            camera_rate_hz: 100.0,
            max_duration_s: 20.0,
            force: false,
            controller: BilateralConfig::default(),
            push_rad_s2: 0.0,
        }
    }

    /// Checks everything that can be checked before any simulation runs, including that the
    /// simulated operator understands the instruction.
    pub fn validate(&self) -> Result<GripIntent, EdgeError> {
        let intent = self
            .task
            .intent(&self.instruction)
            .map_err(EdgeError::Instruction)?;
        self.validate_cell()?;
        Ok(intent)
    }

    /// Checks the cell settings (not the instruction: in autonomous mode the edge does not
    /// interpret it).
    pub fn validate_cell(&self) -> Result<(), EdgeError> {
        if self.episodes == 0 {
            return Err(EdgeError::Config("--episodes must be at least 1".into()));
        }
        if self.instruction.trim().is_empty() {
            return Err(EdgeError::Config("the instruction is empty".into()));
        }
        if !(8..=1920).contains(&self.camera_width) || !(8..=1080).contains(&self.camera_height) {
            return Err(EdgeError::Config(format!(
                "camera size {}x{}: width must be 8–1920 and height 8–1080 px",
                self.camera_width, self.camera_height
            )));
        }
        let ticks_per_frame = 1.0 / (self.camera_rate_hz * self.controller.period_s);
        if !(ticks_per_frame >= 1.0 && (ticks_per_frame - ticks_per_frame.round()).abs() < 1e-9) {
            return Err(EdgeError::Config(format!(
                "camera rate {} Hz must divide the control rate {} Hz",
                self.camera_rate_hz,
                1.0 / self.controller.period_s
            )));
        }
        if (self.controller.period_s - STEP_S).abs() > 1e-12 {
            return Err(EdgeError::Config(format!(
                "period_s = {} s: the simulation steps at {STEP_S} s, the controller must run at the same period",
                self.controller.period_s
            )));
        }
        if !(0.0..=MAX_PUSH_RAD_S2).contains(&self.push_rad_s2) {
            return Err(EdgeError::Config(format!(
                "--push {}: the push peak is an acceleration, 0 to {MAX_PUSH_RAD_S2} rad/s² \
                 (0 = no pushes)",
                self.push_rad_s2
            )));
        }
        self.controller.validate(self.task.spec().dof())?;
        Ok(())
    }

    /// File of episode `i`.
    pub fn episode_path(&self, i: usize) -> PathBuf {
        self.named_path("", i)
    }

    /// File of episode `i` with a prefix, e.g. "run-" for autonomous trials.
    pub fn named_path(&self, prefix: &str, i: usize) -> PathBuf {
        let seed = self.seed + i as u64;
        self.out.join(format!(
            "{prefix}{}-{}-seed{seed}.mcap",
            self.task.name(),
            slug(&self.instruction)
        ))
    }
}

fn slug(text: &str) -> String {
    let s: String = text
        .to_lowercase()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    s.split('-')
        .filter(|w| !w.is_empty())
        .collect::<Vec<_>>()
        .join("-")
}

/// How one episode went.
#[derive(Debug, Clone)]
pub struct EpisodeOutcome {
    /// Seed.
    pub seed: u64,
    /// Stage names of the task, in order.
    pub stage_names: &'static [&'static str],
    /// Sim time each stage was reached [s].
    pub stages: Vec<Option<f64>>,
    /// All stages reached.
    pub success: bool,
    /// Grasp window [s].
    pub grasp_s: Option<(f64, f64)>,
    /// Sim duration [s].
    pub duration_s: f64,
    /// Wall time [s].
    pub wall_s: f64,
    /// Bilateral fidelity over the episode.
    pub fidelity: Fidelity,
    /// What was recorded.
    pub recording: RecordingSummary,
}

/// Bilateral fidelity figures of one episode.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Fidelity {
    /// RMS of θ_l − θ_f over the arm joints while no gripper is in contact [rad].
    pub free_motion_rms_rad: f64,
    /// Largest |θ_l − θ_f| of an arm joint at any time [rad].
    pub max_position_error_rad: f64,
    /// Mean |τ_l + τ_f| of the grippers in the grasp window [N·m].
    pub grasp_force_error_nm: f64,
    /// Mean follower gripper torque in the grasp window (over all grippers) [N·m].
    pub grasp_torque_nm: f64,
}

/// Progress callback: (episode index, sim time, phase).
pub type Progress<'a> = &'a dyn Fn(usize, f64, &str);

/// Runs one teleoperated episode and records it.
pub fn run_episode(
    cfg: &CollectConfig,
    intent: GripIntent,
    index: usize,
    zenoh: Option<zenoh::Session>,
    progress: Progress<'_>,
) -> Result<EpisodeOutcome, EdgeError> {
    let seed = cfg.seed + index as u64;
    let path = cfg.episode_path(index);
    if path.exists() && !cfg.force {
        return Err(EdgeError::Config(format!(
            "{} already exists: pass --force to overwrite it or choose another --out/--seed",
            path.display()
        )));
    }
    match cfg.task {
        Task::CupStacking => {
            let cell = CupStackingCell::new(seed);
            let operator = Operator::new(
                intent,
                &cell.layout(),
                seed,
                OperatorParams::default(),
                &omx::NOMINAL_INERTIA_KG_M2,
                cfg.controller.force_gain,
            )
            .map_err(EdgeError::Sim)?;
            let episode = Episode { index, seed, path };
            run_teleop(
                cfg,
                episode,
                cell,
                operator,
                CupStages::default(),
                zenoh,
                progress,
            )
        }
        Task::SpongeTwisting => {
            let cell = SpongeTwistingCell::new(seed);
            let inertia = cell.nominal_inertia_kg_m2();
            let operator = BimanualOperator::new(
                intent,
                &cell.layout(),
                seed,
                BimanualParams::default(),
                &inertia,
                cfg.controller.force_gain,
            )
            .map_err(EdgeError::Sim)?;
            let episode = Episode { index, seed, path };
            run_teleop(
                cfg,
                episode,
                cell,
                operator,
                SpongeStages::default(),
                zenoh,
                progress,
            )
        }
    }
}

/// Which episode of a run.
struct Episode {
    index: usize,
    seed: u64,
    path: PathBuf,
}

/// The teleoperation loop, the same for every cell: read both roles, 4ch control of every joint
/// (one controller over the spec's joints), the operator's hands on the leaders, record, step,
/// detect stages.
fn run_teleop<C, O, S>(
    cfg: &CollectConfig,
    episode: Episode,
    mut cell: C,
    mut operator: O,
    mut stages: S,
    zenoh: Option<zenoh::Session>,
    progress: Progress<'_>,
) -> Result<EpisodeOutcome, EdgeError>
where
    C: Cell,
    O: TeleopOperator,
    S: StageTracker<C>,
{
    let Episode { index, seed, path } = episode;
    let spec = cell.spec().clone();
    let n = spec.dof();
    let mut controller = BilateralController::new(
        &cfg.controller,
        &cell.nominal_inertia_kg_m2(),
        cell.viscous_friction_nm_s(),
    )?;
    let cameras = cfg.task.cameras();
    let mut renderer = Renderer::new(&cell, cfg.camera_width, cfg.camera_height);
    let recorder = Recorder::start(
        RecorderConfig::new(path, cfg.robot_id.clone(), spec.clone()),
        zenoh,
    )?;
    let tap = recorder.tap();
    let wall = Instant::now();

    let mut meta = begin_episode(&tap, cfg, &spec, &cameras, MODE_TELEOP, seed)?;

    let ticks_per_frame = (1.0 / (cfg.camera_rate_hz * cfg.controller.period_s)).round() as u64;
    let max_ticks = (cfg.max_duration_s / STEP_S) as u64;
    // Every per-joint buffer is allocated once, here.
    let zeros = vec![0.0; n];
    let (mut ql, mut vl, mut qf, mut vf) =
        (zeros.clone(), zeros.clone(), zeros.clone(), zeros.clone());
    let (mut gl, mut gf, mut hand) = (zeros.clone(), zeros.clone(), zeros.clone());
    let (mut leader_tau, mut follower_tau) = (zeros.clone(), zeros);
    let mut done_since: Option<u64> = None;
    let mut fid = FidelityAcc::new(&spec);
    let inertia = cell.nominal_inertia_kg_m2();
    let amplitude_nm = spec
        .joints()
        .zip(&inertia)
        .map(|(j, inertia)| match j.kind {
            JointKind::Revolute => (cfg.push_rad_s2 * 2.0 * inertia).min(j.max_torque_nm),
            JointKind::Gripper => 0.0,
        })
        .collect();
    let mut pushes = Pushes::new(seed, amplitude_nm, PUSH_MEAN_PAUSE_S);
    for tick in 0..max_ticks {
        let t = tick as f64 * STEP_S;
        cell.read_joints(Role::Leader, &mut ql, &mut vl);
        cell.read_joints(Role::Follower, &mut qf, &mut vf);
        cell.gravity_model_nm(&ql, &mut gl);
        cell.gravity_model_nm(&qf, &mut gf);
        let cmd = controller.tick(&ql, &qf, &gl, &gf);
        let l = *controller.leader.state();
        let f = *controller.follower.state();
        operator.hand_torques(t, &ql, &l.velocity[..n], STEP_S, &mut hand);
        for j in 0..n {
            leader_tau[j] = cmd.leader[j] + hand[j];
            follower_tau[j] = cmd.follower[j];
        }
        if cfg.push_rad_s2 > 0.0 {
            // Free motion only, never while the fingers touch something: the grip's force is
            // what the demonstrations teach, and a push there knocks the object over.
            let allowed = operator.free_motion() && !cell.gripper_contact();
            pushes.add_torques(t, allowed, &mut follower_tau);
        }
        cell.set_joint_torques(Role::Leader, &leader_tau);
        cell.set_joint_torques(Role::Follower, &follower_tau);

        let stamp_ns = tick * 1_000_000;
        tap.send(TapMsg::Joints {
            stamp_ns,
            leader: JointSample::from_slices(&l.angle[..n], &l.velocity[..n], &l.torque[..n]),
            follower: JointSample::from_slices(&f.angle[..n], &f.velocity[..n], &f.torque[..n]),
        })?;
        if tick % ticks_per_frame == 0 {
            for (k, cam) in cameras.iter().enumerate() {
                let mut rgb = vec![0u8; 3 * cfg.camera_width * cfg.camera_height];
                renderer.render(&cell, cam, &mut rgb);
                tap.send(TapMsg::Image {
                    stamp_ns,
                    camera: k,
                    width: cfg.camera_width as u32,
                    height: cfg.camera_height as u32,
                    rgb,
                })?;
            }
        }
        let (grasp_start, grasp_end) = stages.grasp_window_s();
        let in_grasp = grasp_start.is_some() && grasp_end.is_none();
        fid.add(
            &l.angle[..n],
            &f.angle[..n],
            &l.torque[..n],
            &f.torque[..n],
            cell.gripper_contact(),
            in_grasp,
        );

        cell.step_world();
        stages.update(&cell);
        if tick % 100 == 0 {
            progress(index, t, operator.phase_name());
        }
        if operator.finished() {
            let since = *done_since.get_or_insert(tick);
            if tick - since > 300 {
                break;
            }
        }
    }
    let duration_s = cell.time_s();
    let grasp_end = finish_meta(&mut meta, &stages, duration_s);
    tap.send(TapMsg::Meta {
        stamp_ns: (duration_s * 1e9) as u64,
        meta: Box::new(meta),
    })?;
    drop(tap);
    let recording = recorder.finish()?;
    Ok(EpisodeOutcome {
        seed,
        stage_names: stages.names(),
        stages: stages.reached_s(),
        success: stages.all_reached(),
        grasp_s: stages.grasp_window_s().0.zip(grasp_end),
        duration_s,
        wall_s: wall.elapsed().as_secs_f64(),
        fidelity: fid.finish(),
        recording,
    })
}

/// Starts an episode's recording: the metadata written at its start (teleop or autonomous; the
/// outcome fields are filled by [`finish_meta`]) and its instruction, both at t = 0, to the tap.
/// Returns the metadata, for [`finish_meta`].
pub fn begin_episode(
    tap: &crate::recorder::Tap,
    cfg: &CollectConfig,
    spec: &bilat_schemas::robot::RobotSpec,
    cameras: &[bilat_sim::camera::Camera],
    mode: &str,
    seed: u64,
) -> Result<EpisodeMeta, EdgeError> {
    let meta = EpisodeMeta {
        schema_version: SCHEMA_VERSION.to_owned(),
        task: cfg.task.name().to_owned(),
        robot_model: spec.model.clone(),
        robot_id: cfg.robot_id.as_str().to_owned(),
        instruction: cfg.instruction.clone(),
        mode: mode.to_owned(),
        seed,
        finished: false,
        joint_rate_hz: 1.0 / cfg.controller.period_s,
        camera_rate_hz: cfg.camera_rate_hz,
        camera_names: cameras.iter().map(|c| c.name.clone()).collect(),
        camera_width: cfg.camera_width as u32,
        camera_height: cfg.camera_height as u32,
        robot_spec_json: to_json(spec)?,
        controller_config_json: to_json(&cfg.controller)?,
        stage_names: cfg
            .task
            .stage_names()
            .iter()
            .map(|s| (*s).to_owned())
            .collect(),
        stage_reached: vec![false; cfg.task.stage_names().len()],
        stage_time_s: vec![f64::NAN; cfg.task.stage_names().len()],
        success: false,
        duration_s: 0.0,
        grasp_start_s: f64::NAN,
        grasp_end_s: f64::NAN,
    };
    tap.send(TapMsg::Meta {
        stamp_ns: 0,
        meta: Box::new(meta.clone()),
    })?;
    tap.send(TapMsg::Instruction {
        stamp_ns: 0,
        text: cfg.instruction.clone(),
    })?;
    Ok(meta)
}

/// Fills the outcome of an episode into its metadata (`finished = true`); returns the end of
/// the grasp window (the episode's end when the grip was never released).
pub fn finish_meta<C: ?Sized, S: StageTracker<C> + ?Sized>(
    meta: &mut EpisodeMeta,
    stages: &S,
    duration_s: f64,
) -> Option<f64> {
    let reached = stages.reached_s();
    meta.stage_reached = reached.iter().map(Option::is_some).collect();
    meta.stage_time_s = reached.iter().map(|t| t.unwrap_or(f64::NAN)).collect();
    meta.success = stages.all_reached();
    meta.finished = true;
    meta.duration_s = duration_s;
    let (start, end) = stages.grasp_window_s();
    let grasp_end = end.or(start.map(|_| duration_s));
    meta.grasp_start_s = start.unwrap_or(f64::NAN);
    meta.grasp_end_s = grasp_end.unwrap_or(f64::NAN);
    grasp_end
}

fn to_json<T: serde::Serialize>(v: &T) -> Result<String, EdgeError> {
    serde_json::to_string(v).map_err(|e| EdgeError::Config(e.to_string()))
}

/// Identified holding torques for joints 1–4 (Joint5 has none) [N·m].
pub fn gravity(angle: &[f64; ARM_DOF]) -> [f64; ARM_DOF] {
    let g = omx::gravity_torque_nm(&[angle[0], angle[1], angle[2], angle[3]], 9.81);
    [g[0], g[1], g[2], g[3], 0.0]
}

#[derive(Debug, Default)]
struct FidelityAcc {
    /// Stream indices of arm joints and of grippers.
    arm_joints: Vec<usize>,
    grippers: Vec<usize>,
    free_sq: f64,
    free_n: u64,
    max_err: f64,
    force_err: f64,
    torque: f64,
    grasp_n: u64,
}

impl FidelityAcc {
    fn new(spec: &RobotSpec) -> Self {
        let kinds: Vec<JointKind> = spec.joints().map(|j| j.kind).collect();
        Self {
            arm_joints: (0..kinds.len())
                .filter(|&i| kinds[i] == JointKind::Revolute)
                .collect(),
            grippers: spec.gripper_indices(),
            ..Self::default()
        }
    }

    fn add(
        &mut self,
        ql: &[f64],
        qf: &[f64],
        tau_l: &[f64],
        tau_f: &[f64],
        touching: bool,
        in_grasp: bool,
    ) {
        for &j in &self.arm_joints {
            let e = ql[j] - qf[j];
            self.max_err = self.max_err.max(e.abs());
            if !touching {
                self.free_sq += e * e;
                self.free_n += 1;
            }
        }
        if in_grasp {
            for &g in &self.grippers {
                self.force_err += (tau_l[g] + tau_f[g]).abs();
                self.torque += tau_f[g];
                self.grasp_n += 1;
            }
        }
    }

    fn finish(&self) -> Fidelity {
        let n = self.grasp_n.max(1) as f64;
        Fidelity {
            free_motion_rms_rad: (self.free_sq / self.free_n.max(1) as f64).sqrt(),
            max_position_error_rad: self.max_err,
            grasp_force_error_nm: self.force_err / n,
            grasp_torque_nm: self.torque / n,
        }
    }
}

/// Creates the output folder, with an error that says what to do.
pub fn prepare_out(out: &Path) -> Result<(), EdgeError> {
    std::fs::create_dir_all(out).map_err(|source| EdgeError::Io {
        path: out.to_owned(),
        source,
    })
}
