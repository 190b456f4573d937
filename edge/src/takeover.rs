//! Takeovers of autonomous trials (`bilat-edge run --takeover-after SECONDS`): DAgger-style
//! demonstrations from the states a policy reaches.
//!
//! A policy fails in states no demonstration passes through (an arm held still off the
//! demonstrated path, the cup in the grip); the demonstrations cannot teach it what to do
//! there. Here the simulated operator takes over a trial at a set sim time: the follower holds
//! where the policy left it (its last torque reference kept, so a grip does not loosen) while
//! the leader is brought to the follower's pose ([`sync_leader`]); then the operator re-plans
//! the rest of the task from that state and finishes it by 4ch teleoperation, recorded as a
//! demonstration of its own (stamps from the takeover, the same schemas as `bilat-edge
//! collect`), which `bilat-brain train --data` takes as any other. A takeover that does not
//! finish the task is kept under `failed/`, out of the folder's training files.
//!
//! The operator is the simulated human: it reads the instruction, as in collection. The policy
//! part of the trial still gets the text only through the brain.
//!
//! Data flow per tick once the operator has taken over: cell → [`BilateralController::tick`]
//! → the operator's hand on the leader → both arms; the joint states and frames go to the
//! trial's recording and to the demonstration's ([`Teleop`]).

use std::path::{Path, PathBuf};

use bilat_schemas::msg::MODE_TAKEOVER;
use bilat_sim::cell::{StageTracker, TeleopOperator};
use bilat_sim::world::STEP_S;

use crate::EdgeError;
use crate::collect::{CollectConfig, begin_episode, finish_meta};
use crate::controller::{BilateralController, Reference};
use crate::recorder::{JointSample, Recorder, RecorderConfig, Tap, TapMsg};

/// When and where trials are taken over.
#[derive(Debug, Clone, PartialEq)]
pub struct TakeoverConfig {
    /// Sim time at which the operator begins to take over [s] (a trial that has reached every
    /// stage before ends as usual).
    pub after_s: f64,
    /// Folder of the demonstrations the takeovers record; the failed ones go to `failed/`
    /// inside it.
    pub out: PathBuf,
}

impl TakeoverConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), EdgeError> {
        if !(self.after_s.is_finite() && self.after_s >= 0.0) {
            return Err(EdgeError::Config(format!(
                "--takeover-after {}: must be a sim time ≥ 0 [s]",
                self.after_s
            )));
        }
        Ok(())
    }

    /// The demonstration file of a takeover, named like a collected episode with a
    /// `takeover-` prefix; under `failed/` when the takeover did not finish the task.
    pub fn path(&self, cell: &CollectConfig, index: usize, failed: bool) -> PathBuf {
        let name = cell.named_path("takeover-", index);
        let file = name.file_name().map(PathBuf::from).unwrap_or_default();
        if failed {
            self.out.join("failed").join(file)
        } else {
            self.out.join(file)
        }
    }
}

/// Builds the operator that takes a cell over at sim time `t_s` with the leader at
/// `leader_angle` (already brought to the follower's pose), re-planning from the cell's state.
pub type Planner<'a, C> = &'a dyn Fn(&C, f64, &[f64]) -> Result<Box<dyn TeleopOperator>, String>;

/// Bandwidth of the drive that brings the leader to the follower's pose [rad/s].
pub const SYNC_BANDWIDTH_RAD_S: f64 = 25.0;
/// The leader counts as brought over within this angle of the follower, every joint [rad]…
pub const SYNC_TOLERANCE_RAD: f64 = 0.01;
/// …and slower than this [rad/s].
pub const SYNC_STILL_RAD_S: f64 = 0.05;
/// Longest the leader is given to come over; the operator takes over then regardless [s].
pub const SYNC_MAX_S: f64 = 1.5;

/// Torques that bring the leader to `target` (the follower's held pose), critically damped
/// at [`SYNC_BANDWIDTH_RAD_S`] on the nominal inertia, over the gravity model `gravity`; the
/// leader's observers are told the command, so its force estimate is current when the
/// operator's hand takes over.
pub fn sync_leader(
    controller: &mut BilateralController,
    inertia: &[f64],
    target: &[f64],
    angle: &[f64],
    gravity: &[f64],
    out: &mut [f64],
) {
    let l = *controller.leader.observe(angle, gravity);
    let w = SYNC_BANDWIDTH_RAD_S;
    for j in 0..out.len() {
        out[j] =
            gravity[j] + inertia[j] * (w * w * (target[j] - l.angle[j]) - 2.0 * w * l.velocity[j]);
    }
    controller.leader.commanded(out);
}

/// Whether the leader has come over to `target`: every joint within [`SYNC_TOLERANCE_RAD`] and
/// slower than [`SYNC_STILL_RAD_S`].
pub fn synced(target: &[f64], angle: &[f64], velocity: &[f64]) -> bool {
    target
        .iter()
        .zip(angle)
        .zip(velocity)
        .all(|((t, a), v)| (t - a).abs() < SYNC_TOLERANCE_RAD && v.abs() < SYNC_STILL_RAD_S)
}

/// What the follower holds while the leader comes over: its pose at the takeover, still, with
/// the torque the last reference asked for (a grip stays a grip).
pub fn sync_hold(follower_angle: &[f64], last: Option<&Reference>) -> Reference {
    let mut hold = Reference::hold(follower_angle);
    if let Some(r) = last {
        hold.torque[..hold.n].copy_from_slice(&r.torque[..hold.n]);
    }
    hold
}

/// A stage tracker whose times count from `t0_s` (the demonstration's own clock).
#[derive(Debug, Clone)]
pub struct Rebased<S> {
    inner: S,
    t0_s: f64,
}

impl<S> Rebased<S> {
    /// `inner`'s times less `t0_s`.
    pub fn new(inner: S, t0_s: f64) -> Self {
        Self { inner, t0_s }
    }
}

impl<C: ?Sized, S: StageTracker<C>> StageTracker<C> for Rebased<S> {
    fn update(&mut self, cell: &C) {
        self.inner.update(cell);
    }
    fn names(&self) -> &'static [&'static str] {
        self.inner.names()
    }
    fn reached_s(&self) -> Vec<Option<f64>> {
        let t0 = self.t0_s;
        self.inner
            .reached_s()
            .into_iter()
            .map(|t| t.map(|t| t - t0))
            .collect()
    }
    fn grasp_window_s(&self) -> (Option<f64>, Option<f64>) {
        let (a, b) = self.inner.grasp_window_s();
        (a.map(|t| t - self.t0_s), b.map(|t| t - self.t0_s))
    }
    fn all_reached(&self) -> bool {
        self.inner.all_reached()
    }
}

/// How a takeover went.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TakeoverOutcome {
    /// Sim time the follower began to hold for the takeover [s].
    pub began_s: f64,
    /// Sim time the operator's hand took the leader (the demonstration's time 0) [s].
    pub at_s: f64,
    /// The script phase the operator started at (`close` with the cup in the grip, else
    /// `reach`).
    pub phase: &'static str,
    /// Each stage's time in the demonstration (from its start) [s].
    pub stages: Vec<Option<f64>>,
    /// The demonstration finished the task (every stage reached, the operator's script done).
    pub success: bool,
    /// The demonstration's file (under `failed/` when it did not succeed).
    pub path: PathBuf,
}

/// The operator's part of a taken-over trial: its hand, and the demonstration it records.
pub struct Teleop<S> {
    /// The operator re-planned from the takeover state.
    pub operator: Box<dyn TeleopOperator>,
    recorder: Recorder,
    tap: Tap,
    meta: bilat_schemas::msg::EpisodeMeta,
    stages: Rebased<S>,
    began_s: f64,
    at_s: f64,
    start_tick: u64,
    phase: &'static str,
    done_since: Option<u64>,
    path: PathBuf,
}

impl<S> std::fmt::Debug for Teleop<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Teleop")
            .field("at_s", &self.at_s)
            .field("phase", &self.phase)
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

impl<S> Teleop<S> {
    /// Starts the demonstration at tick `tick` (sim time `at_s`, a camera frame's tick): the
    /// recording at `path` and its metadata (mode `takeover`).
    #[allow(clippy::too_many_arguments)]
    pub fn start(
        cell: &CollectConfig,
        spec: &bilat_schemas::robot::RobotSpec,
        cameras: &[bilat_sim::camera::Camera],
        seed: u64,
        operator: Box<dyn TeleopOperator>,
        stages: S,
        began_s: f64,
        tick: u64,
        path: PathBuf,
    ) -> Result<Self, EdgeError> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)
                .map_err(|e| EdgeError::Config(format!("cannot create {}: {e}", dir.display())))?;
        }
        let recorder = Recorder::start(
            RecorderConfig::new(path.clone(), cell.robot_id.clone(), spec.clone()),
            None,
        )?;
        let tap = recorder.tap();
        let meta = begin_episode(&tap, cell, spec, cameras, MODE_TAKEOVER, seed)?;
        let at_s = tick as f64 * STEP_S;
        let phase = operator.phase_name();
        Ok(Self {
            operator,
            recorder,
            tap,
            meta,
            stages: Rebased::new(stages, at_s),
            began_s,
            at_s,
            start_tick: tick,
            phase,
            done_since: None,
            path,
        })
    }

    /// The demonstration's stamp of trial tick `tick` [ns].
    fn stamp_ns(&self, tick: u64) -> u64 {
        (tick - self.start_tick) * 1_000_000
    }

    /// Records one tick's joint states.
    pub fn joints(
        &self,
        tick: u64,
        leader: JointSample,
        follower: JointSample,
    ) -> Result<(), EdgeError> {
        self.tap.send(TapMsg::Joints {
            stamp_ns: self.stamp_ns(tick),
            leader,
            follower,
        })
    }

    /// Records one camera frame of tick `tick`.
    pub fn image(
        &self,
        tick: u64,
        camera: usize,
        width: u32,
        height: u32,
        rgb: Vec<u8>,
    ) -> Result<(), EdgeError> {
        self.tap.send(TapMsg::Image {
            stamp_ns: self.stamp_ns(tick),
            camera,
            width,
            height,
            rgb,
        })
    }

    /// After the cell has stepped: the demonstration's stages. Returns true once the operator's
    /// script has been done for 0.3 s (the trial ends there, as a collected episode does).
    pub fn after_step<C: ?Sized>(&mut self, cell: &C, tick: u64) -> bool
    where
        S: StageTracker<C>,
    {
        self.stages.update(cell);
        if self.operator.finished() {
            let since = *self.done_since.get_or_insert(tick);
            return tick - since > 300;
        }
        false
    }

    /// Finalises the demonstration at sim time `end_s`; one that did not finish the task is
    /// moved to `failed` (the path `failed` names).
    pub fn finish<C: ?Sized>(
        mut self,
        end_s: f64,
        failed: &Path,
    ) -> Result<TakeoverOutcome, EdgeError>
    where
        S: StageTracker<C>,
    {
        let duration_s = end_s - self.at_s;
        finish_meta(&mut self.meta, &self.stages, duration_s);
        let success = self.stages.all_reached() && self.operator.finished();
        self.tap.send(TapMsg::Meta {
            stamp_ns: (duration_s * 1e9) as u64,
            meta: Box::new(self.meta),
        })?;
        drop(self.tap);
        self.recorder.finish()?;
        let mut path = self.path;
        if !success {
            if let Some(dir) = failed.parent() {
                std::fs::create_dir_all(dir).map_err(|e| {
                    EdgeError::Config(format!("cannot create {}: {e}", dir.display()))
                })?;
            }
            std::fs::rename(&path, failed).map_err(|e| {
                EdgeError::Config(format!(
                    "cannot move the failed takeover {} to {}: {e}",
                    path.display(),
                    failed.display()
                ))
            })?;
            failed.clone_into(&mut path);
        }
        Ok(TakeoverOutcome {
            began_s: self.began_s,
            at_s: self.at_s,
            phase: self.phase,
            stages: self.stages.reached_s(),
            success,
            path,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hold_keeps_the_last_torque_and_zero_velocity() {
        let mut last = Reference::hold(&[0.1, 0.2]);
        last.velocity[0] = 1.0;
        last.torque[1] = 0.17;
        let h = sync_hold(&[0.3, 0.4], Some(&last));
        assert_eq!(&h.angle[..2], &[0.3, 0.4]);
        assert_eq!(&h.velocity[..2], &[0.0, 0.0]);
        assert_eq!(&h.torque[..2], &[0.0, 0.17]);
        assert_eq!(sync_hold(&[0.3, 0.4], None).torque[1], 0.0);
    }

    #[test]
    fn synced_needs_every_joint_close_and_still() {
        assert!(synced(&[0.0, 1.0], &[0.005, 0.995], &[0.01, -0.01]));
        assert!(!synced(&[0.0, 1.0], &[0.02, 1.0], &[0.0, 0.0]));
        assert!(!synced(&[0.0, 1.0], &[0.0, 1.0], &[0.0, 0.1]));
    }

    #[test]
    fn rebased_stages_count_from_the_takeover() {
        struct Fixed;
        impl StageTracker<()> for Fixed {
            fn update(&mut self, (): &()) {}
            fn names(&self) -> &'static [&'static str] {
                &["a", "b"]
            }
            fn reached_s(&self) -> Vec<Option<f64>> {
                vec![Some(9.5), None]
            }
            fn grasp_window_s(&self) -> (Option<f64>, Option<f64>) {
                (Some(8.0), Some(12.0))
            }
        }
        let r = Rebased::new(Fixed, 8.0);
        assert_eq!(StageTracker::<()>::reached_s(&r), vec![Some(1.5), None]);
        assert_eq!(
            StageTracker::<()>::grasp_window_s(&r),
            (Some(0.0), Some(4.0))
        );
    }

    #[test]
    fn takeover_times_must_be_finite_and_non_negative() {
        let ok = TakeoverConfig {
            after_s: 7.5,
            out: PathBuf::from("t"),
        };
        ok.validate().expect("valid");
        for bad in [-1.0, f64::NAN, f64::INFINITY] {
            let e = TakeoverConfig {
                after_s: bad,
                ..ok.clone()
            }
            .validate()
            .expect_err("invalid")
            .to_string();
            assert!(e.contains("--takeover-after"), "{e}");
        }
    }
}
