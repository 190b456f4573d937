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
use bilat_schemas::msg::EpisodeMeta;
use bilat_sim::camera::{Renderer, cup_cell_cameras};
use bilat_sim::omx;
use bilat_sim::operator::{GripIntent, Operator, OperatorParams, Phase};
use bilat_sim::stages::{CupStages, STAGE_NAMES};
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
}

impl Task {
    /// Name as written in files and metadata.
    pub fn name(self) -> &'static str {
        match self {
            Task::CupStacking => "cup-stacking",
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
}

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
        }
    }

    /// Checks everything that can be checked before any simulation runs, including that the
    /// simulated operator understands the instruction.
    pub fn validate(&self) -> Result<GripIntent, EdgeError> {
        let intent =
            GripIntent::from_instruction(&self.instruction).map_err(EdgeError::Instruction)?;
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
        self.controller.validate(ARM_DOF)?;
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
    /// Sim time each stage was reached [s].
    pub stages: [Option<f64>; 3],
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
    /// RMS of θ_l − θ_f over the arm joints while the gripper is not in contact [rad].
    pub free_motion_rms_rad: f64,
    /// Largest |θ_l − θ_f| of an arm joint at any time [rad].
    pub max_position_error_rad: f64,
    /// Mean |τ_l + τ_f| of the gripper in the grasp window [N·m].
    pub grasp_force_error_nm: f64,
    /// Mean follower gripper torque in the grasp window [N·m].
    pub grasp_torque_nm: f64,
}

/// Progress callback: (episode index, sim time, phase).
pub type Progress<'a> = &'a dyn Fn(usize, f64, Phase);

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
    let mut cell = CupStackingCell::new(seed);
    let spec = cell.spec().clone();
    let mut controller = BilateralController::new(
        &cfg.controller,
        &omx::NOMINAL_INERTIA_KG_M2,
        omx::VISCOUS_FRICTION_NM_S,
    )?;
    let mut operator = Operator::new(
        intent,
        &cell.layout(),
        seed,
        OperatorParams::default(),
        &omx::NOMINAL_INERTIA_KG_M2,
        cfg.controller.force_gain,
    )
    .map_err(EdgeError::Sim)?;
    let cameras = cup_cell_cameras();
    let mut renderer = Renderer::new(&cell, cfg.camera_width, cfg.camera_height);
    let recorder = Recorder::start(
        RecorderConfig::new(path, cfg.robot_id.clone(), spec.clone()),
        zenoh,
    )?;
    let tap = recorder.tap();
    let wall = Instant::now();

    let mut meta = start_meta(cfg, &spec, &cameras, "teleop", seed)?;
    tap.send(TapMsg::Meta {
        stamp_ns: 0,
        meta: Box::new(meta.clone()),
    })?;
    tap.send(TapMsg::Instruction {
        stamp_ns: 0,
        text: cfg.instruction.clone(),
    })?;

    let ticks_per_frame = (1.0 / (cfg.camera_rate_hz * cfg.controller.period_s)).round() as u64;
    let max_ticks = (cfg.max_duration_s / STEP_S) as u64;
    let mut stages = CupStages::default();
    let (mut ql, mut vl, mut qf, mut vf) = (
        [0.0; ARM_DOF],
        [0.0; ARM_DOF],
        [0.0; ARM_DOF],
        [0.0; ARM_DOF],
    );
    let mut done_since: Option<u64> = None;
    let mut fid = FidelityAcc::default();
    for tick in 0..max_ticks {
        let t = tick as f64 * STEP_S;
        cell.read(Role::Leader, &mut ql, &mut vl);
        cell.read(Role::Follower, &mut qf, &mut vf);
        let gl = gravity(&ql);
        let gf = gravity(&qf);
        let cmd = controller.tick(&ql, &qf, &gl, &gf);
        let l = *controller.leader.state();
        let f = *controller.follower.state();
        let lv: [f64; ARM_DOF] = std::array::from_fn(|j| l.velocity[j]);
        let hand = operator.hand_torque(t, &ql, &lv, STEP_S);
        let leader_tau: [f64; ARM_DOF] = std::array::from_fn(|j| cmd.leader[j] + hand[j]);
        let follower_tau: [f64; ARM_DOF] = std::array::from_fn(|j| cmd.follower[j]);
        cell.set_torques(Role::Leader, &leader_tau);
        cell.set_torques(Role::Follower, &follower_tau);

        let stamp_ns = tick * 1_000_000;
        tap.send(TapMsg::Joints {
            stamp_ns,
            leader: JointSample::from_slices(
                &l.angle[..ARM_DOF],
                &l.velocity[..ARM_DOF],
                &l.torque[..ARM_DOF],
            ),
            follower: JointSample::from_slices(
                &f.angle[..ARM_DOF],
                &f.velocity[..ARM_DOF],
                &f.torque[..ARM_DOF],
            ),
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
        let in_grasp = stages.grasp_start_s.is_some() && stages.grasp_end_s.is_none();
        let touching = cell.fingers_on_cup().iter().any(|b| *b);
        fid.add(
            &l.angle,
            &f.angle,
            l.torque[4],
            f.torque[4],
            touching,
            in_grasp,
        );

        cell.step();
        stages.update(&cell);
        if tick % 100 == 0 {
            progress(index, t, operator.phase());
        }
        if operator.phase() == Phase::Done {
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
        stages: stages.reached_s,
        success: stages.success(),
        grasp_s: stages.grasp_start_s.zip(grasp_end),
        duration_s,
        wall_s: wall.elapsed().as_secs_f64(),
        fidelity: fid.finish(),
        recording,
    })
}

/// The metadata written at the start of an episode (teleop or autonomous); the outcome fields
/// are filled by [`finish_meta`].
pub fn start_meta(
    cfg: &CollectConfig,
    spec: &bilat_schemas::robot::RobotSpec,
    cameras: &[bilat_sim::camera::Camera],
    mode: &str,
    seed: u64,
) -> Result<EpisodeMeta, EdgeError> {
    Ok(EpisodeMeta {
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
        stage_names: STAGE_NAMES.iter().map(|s| (*s).to_owned()).collect(),
        stage_reached: vec![false; 3],
        stage_time_s: vec![f64::NAN; 3],
        success: false,
        duration_s: 0.0,
        grasp_start_s: f64::NAN,
        grasp_end_s: f64::NAN,
    })
}

/// Fills the outcome of an episode into its metadata (`finished = true`); returns the end of
/// the grasp window (the episode's end when the grip was never released).
pub fn finish_meta(meta: &mut EpisodeMeta, stages: &CupStages, duration_s: f64) -> Option<f64> {
    for k in 0..3 {
        meta.stage_reached[k] = stages.reached_s[k].is_some();
        meta.stage_time_s[k] = stages.reached_s[k].unwrap_or(f64::NAN);
    }
    meta.success = stages.success();
    meta.finished = true;
    meta.duration_s = duration_s;
    let grasp_end = stages
        .grasp_end_s
        .or(stages.grasp_start_s.map(|_| duration_s));
    meta.grasp_start_s = stages.grasp_start_s.unwrap_or(f64::NAN);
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
    free_sq: f64,
    free_n: u64,
    max_err: f64,
    force_err: f64,
    torque: f64,
    grasp_n: u64,
}

impl FidelityAcc {
    fn add(
        &mut self,
        ql: &[f64],
        qf: &[f64],
        tau_l5: f64,
        tau_f5: f64,
        touching: bool,
        in_grasp: bool,
    ) {
        for j in 0..4 {
            let e = ql[j] - qf[j];
            self.max_err = self.max_err.max(e.abs());
            if !touching {
                self.free_sq += e * e;
                self.free_n += 1;
            }
        }
        if in_grasp {
            self.force_err += (tau_l5 + tau_f5).abs();
            self.torque += tau_f5;
            self.grasp_n += 1;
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
