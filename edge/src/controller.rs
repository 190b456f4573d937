//! 4-channel bilateral control with a disturbance observer (DOB) and a reaction-force observer
//! (RFOB) per joint — DESIGN §5.
//!
//! Per joint, with nominal inertia J, position gain Kp, velocity gain Kd and force gain Kf:
//!
//! ```text
//! τ_l_ref = (J/2)·[Kp(θ_f − θ_l) + Kd(θ̇_f − θ̇_l)] − (Kf/2)·(τ̂_l + τ̂_f)
//! τ_f_ref = (J/2)·[Kp(θ_l − θ_f) + Kd(θ̇_l − θ̇_f)] − (Kf/2)·(τ̂_l + τ̂_f)
//! τ_cmd   = τ_ref + τ̂_dis                                  (DOB compensation)
//! ```
//!
//! so the difference mode θ_l − θ_f is position-controlled (natural frequency √Kp) and the
//! sum mode τ̂_l + τ̂_f is force-controlled to zero: the operator feels the follower's contact.
//!
//! **Velocity** θ̇ is pseudo-differentiated from the angle (as from an encoder):
//! `θ̇ = g_v·s/(s + g_v)·θ`, discretised as a first-order low-pass (α = e^{−g_v·T}) of the
//! backward difference.
//!
//! **DOB.** The plant is `J·θ̈ = τ_cmd − τ_dis` with everything that is not the nominal
//! inertia lumped into τ_dis (gravity, friction, coupling, contact). The observer
//! `τ̂_dis = g/(s+g)·(τ_cmd + J·g·θ̇) − J·g·θ̇` needs no acceleration; discretised with the
//! exact first-order hold-free low-pass `y_k = α·y_{k−1} + (1−α)·u_k`, α = e^{−g·T}.
//!
//! **RFOB.** The same observer with the identified gravity τ_g(θ) (the torque that holds the
//! arm still) and viscous friction b·θ̇ removed: `τ̂ = g_r/(s+g_r)·(τ_cmd + J·g_r·θ̇ − τ_g −
//! b·θ̇) − J·g_r·θ̇`. τ̂ is the external (reaction) torque, positive when the joint pushes
//! against its environment in the positive direction; it is what is recorded as τ. No force
//! sensor is used.
//!
//! Everything is preallocated: [`BilateralController::tick`] does not allocate.

use serde::{Deserialize, Serialize};

use crate::EdgeError;

/// Most joints one role (leader or follower) may have (shared with the recorder's samples).
pub use crate::recorder::MAX_JOINTS;

/// Gains, cut-offs and the control period. All defaults keep both OpenManipulator-X arms
/// stable through the whole cup-stacking task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BilateralConfig {
    /// Control period [s]. Default 0.001 (1 kHz).
    pub period_s: f64,
    /// Position gain Kp [1/s²]. Default 1600 (difference mode at 40 rad/s).
    pub position_gain_1_s2: f64,
    /// Velocity gain Kd [1/s]. Default 80 (critically damped with Kp).
    pub velocity_gain_1_s: f64,
    /// Force gain Kf [–]. Default 1.0.
    pub force_gain: f64,
    /// Pseudo-differentiation cut-off g_v [rad/s]. Default 600.
    pub velocity_cutoff_rad_s: f64,
    /// DOB cut-off g_dis [rad/s]. Default 300.
    pub dob_cutoff_rad_s: f64,
    /// RFOB cut-off g_reac [rad/s]. Default 300.
    pub rfob_cutoff_rad_s: f64,
    /// Nominal inertia per joint [kg·m²]; empty = the robot model's values.
    pub nominal_inertia_kg_m2: Vec<f64>,
    /// Viscous friction modelled in the RFOB [N·m·s/rad]; negative = the robot model's value.
    pub viscous_friction_nm_s: f64,
}

impl Default for BilateralConfig {
    fn default() -> Self {
        Self {
            period_s: 0.001,
            position_gain_1_s2: 1600.0,
            velocity_gain_1_s: 80.0,
            force_gain: 1.0,
            velocity_cutoff_rad_s: 600.0,
            dob_cutoff_rad_s: 300.0,
            rfob_cutoff_rad_s: 300.0,
            nominal_inertia_kg_m2: Vec::new(),
            viscous_friction_nm_s: -1.0,
        }
    }
}

impl BilateralConfig {
    /// Rejects contradictory or unsafe settings with a message that names the field.
    /// (Negated comparisons on purpose: NaN must be rejected too.)
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    pub fn validate(&self, dof: usize) -> Result<(), EdgeError> {
        let bad = |m: String| Err(EdgeError::Config(m));
        if !(self.period_s > 0.0 && self.period_s <= 0.01) {
            return bad(format!(
                "period_s = {} s: must be in (0, 0.01]",
                self.period_s
            ));
        }
        let nyquist = std::f64::consts::PI / self.period_s;
        for (name, g) in [
            ("velocity_cutoff_rad_s", self.velocity_cutoff_rad_s),
            ("dob_cutoff_rad_s", self.dob_cutoff_rad_s),
            ("rfob_cutoff_rad_s", self.rfob_cutoff_rad_s),
        ] {
            if !(g > 0.0 && g < nyquist) {
                return bad(format!(
                    "{name} = {g} rad/s: must be positive and below the Nyquist rate π/period_s = {nyquist:.0} rad/s"
                ));
            }
        }
        for (name, g) in [
            ("position_gain_1_s2", self.position_gain_1_s2),
            ("velocity_gain_1_s", self.velocity_gain_1_s),
            ("force_gain", self.force_gain),
        ] {
            if !(g.is_finite() && g >= 0.0) {
                return bad(format!(
                    "{name} = {g}: must be a finite, non-negative number"
                ));
            }
        }
        if !self.nominal_inertia_kg_m2.is_empty() && self.nominal_inertia_kg_m2.len() != dof {
            return bad(format!(
                "nominal_inertia_kg_m2 has {} values but the robot has {dof} joints per arm",
                self.nominal_inertia_kg_m2.len()
            ));
        }
        if self.nominal_inertia_kg_m2.iter().any(|j| !(*j > 0.0)) {
            return bad("nominal_inertia_kg_m2: every value must be positive".to_owned());
        }
        if dof > MAX_JOINTS {
            return bad(format!(
                "{dof} joints per role: at most {MAX_JOINTS} are supported"
            ));
        }
        Ok(())
    }
}

/// First-order low-pass `y_k = α·y_{k−1} + (1−α)·u_k` with α = e^{−g·T}.
#[derive(Debug, Clone, Copy)]
struct LowPass {
    alpha: f64,
}

impl LowPass {
    fn new(cutoff_rad_s: f64, period_s: f64) -> Self {
        Self {
            alpha: (-cutoff_rad_s * period_s).exp(),
        }
    }

    fn step(self, y: &mut f64, u: f64) {
        *y = self.alpha * *y + (1.0 - self.alpha) * u;
    }
}

/// One arm's measured state for a tick, and its observers' outputs.
#[derive(Debug, Clone, Copy)]
pub struct ArmState {
    /// Number of joints in use.
    pub n: usize,
    /// θ [rad] (measured).
    pub angle: [f64; MAX_JOINTS],
    /// θ̇ [rad/s] (pseudo-differentiated).
    pub velocity: [f64; MAX_JOINTS],
    /// τ̂ [N·m] (RFOB: external reaction torque).
    pub torque: [f64; MAX_JOINTS],
    /// τ̂_dis [N·m] (DOB: total disturbance).
    pub disturbance: [f64; MAX_JOINTS],
}

impl ArmState {
    fn new(n: usize) -> Self {
        Self {
            n,
            angle: [0.0; MAX_JOINTS],
            velocity: [0.0; MAX_JOINTS],
            torque: [0.0; MAX_JOINTS],
            disturbance: [0.0; MAX_JOINTS],
        }
    }
}

/// Velocity estimator, DOB and RFOB for every joint of one arm.
#[derive(Debug, Clone)]
pub struct ArmObserver {
    state: ArmState,
    last_angle: [f64; MAX_JOINTS],
    dob_y: [f64; MAX_JOINTS],
    rfob_y: [f64; MAX_JOINTS],
    /// Torque commanded in the previous tick (the one the plant just experienced).
    last_command: [f64; MAX_JOINTS],
    inertia: [f64; MAX_JOINTS],
    friction: f64,
    period_s: f64,
    g_dis: f64,
    g_reac: f64,
    lp_v: LowPass,
    lp_dis: LowPass,
    lp_reac: LowPass,
    started: bool,
}

impl ArmObserver {
    /// Observers for `inertia.len()` joints.
    pub fn new(cfg: &BilateralConfig, inertia: &[f64], friction_nm_s: f64) -> Self {
        let mut j = [1.0; MAX_JOINTS];
        j[..inertia.len()].copy_from_slice(inertia);
        Self {
            state: ArmState::new(inertia.len()),
            last_angle: [0.0; MAX_JOINTS],
            dob_y: [0.0; MAX_JOINTS],
            rfob_y: [0.0; MAX_JOINTS],
            last_command: [0.0; MAX_JOINTS],
            inertia: j,
            friction: friction_nm_s,
            period_s: cfg.period_s,
            g_dis: cfg.dob_cutoff_rad_s,
            g_reac: cfg.rfob_cutoff_rad_s,
            lp_v: LowPass::new(cfg.velocity_cutoff_rad_s, cfg.period_s),
            lp_dis: LowPass::new(cfg.dob_cutoff_rad_s, cfg.period_s),
            lp_reac: LowPass::new(cfg.rfob_cutoff_rad_s, cfg.period_s),
            started: false,
        }
    }

    /// Updates θ̇, τ̂_dis and τ̂ from a new angle sample and the identified gravity torque
    /// (the torque that would hold each joint still) [N·m].
    pub fn observe(&mut self, angle: &[f64], gravity_nm: &[f64]) -> &ArmState {
        let n = self.state.n;
        if !self.started {
            self.last_angle[..n].copy_from_slice(&angle[..n]);
            self.started = true;
        }
        for i in 0..n {
            let s = &mut self.state;
            s.angle[i] = angle[i];
            let diff = (angle[i] - self.last_angle[i]) / self.period_s;
            self.lp_v.step(&mut s.velocity[i], diff);
            self.last_angle[i] = angle[i];
            let jw = self.inertia[i] * s.velocity[i];
            self.lp_dis
                .step(&mut self.dob_y[i], self.last_command[i] + jw * self.g_dis);
            s.disturbance[i] = self.dob_y[i] - jw * self.g_dis;
            let model = gravity_nm[i] + self.friction * s.velocity[i];
            self.lp_reac.step(
                &mut self.rfob_y[i],
                self.last_command[i] + jw * self.g_reac - model,
            );
            s.torque[i] = self.rfob_y[i] - jw * self.g_reac;
        }
        &self.state
    }

    /// Records the torque commanded for the coming period (the DOB/RFOB input next tick).
    pub fn commanded(&mut self, torque_nm: &[f64]) {
        let n = self.state.n;
        self.last_command[..n].copy_from_slice(&torque_nm[..n]);
    }

    /// The latest estimates.
    pub fn state(&self) -> &ArmState {
        &self.state
    }
}

/// Per-joint 4-channel bilateral controller for a leader–follower pair.
#[derive(Debug, Clone)]
pub struct BilateralController {
    cfg: BilateralConfig,
    /// Leader observers.
    pub leader: ArmObserver,
    /// Follower observers.
    pub follower: ArmObserver,
    inertia: [f64; MAX_JOINTS],
    n: usize,
}

/// Torque commands of one tick [N·m].
#[derive(Debug, Clone, Copy)]
pub struct Commands {
    /// Leader motor torques.
    pub leader: [f64; MAX_JOINTS],
    /// Follower motor torques.
    pub follower: [f64; MAX_JOINTS],
}

impl BilateralController {
    /// A controller for arms with the given nominal inertia per joint [kg·m²] and modelled
    /// viscous friction [N·m·s/rad] (config values override both when set).
    pub fn new(
        cfg: &BilateralConfig,
        model_inertia: &[f64],
        model_friction_nm_s: f64,
    ) -> Result<Self, EdgeError> {
        cfg.validate(model_inertia.len())?;
        let inertia_src = if cfg.nominal_inertia_kg_m2.is_empty() {
            model_inertia
        } else {
            &cfg.nominal_inertia_kg_m2
        };
        let friction = if cfg.viscous_friction_nm_s < 0.0 {
            model_friction_nm_s
        } else {
            cfg.viscous_friction_nm_s
        };
        let mut inertia = [1.0; MAX_JOINTS];
        inertia[..inertia_src.len()].copy_from_slice(inertia_src);
        Ok(Self {
            leader: ArmObserver::new(cfg, inertia_src, friction),
            follower: ArmObserver::new(cfg, inertia_src, friction),
            cfg: cfg.clone(),
            inertia,
            n: inertia_src.len(),
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &BilateralConfig {
        &self.cfg
    }

    /// One control period: observe both arms, compute the 4ch torques, remember them as the
    /// observers' input. `gravity_*` are the identified holding torques [N·m].
    pub fn tick(
        &mut self,
        leader_angle: &[f64],
        follower_angle: &[f64],
        gravity_l: &[f64],
        gravity_f: &[f64],
    ) -> Commands {
        let l = *self.leader.observe(leader_angle, gravity_l);
        let f = *self.follower.observe(follower_angle, gravity_f);
        let mut out = Commands {
            leader: [0.0; MAX_JOINTS],
            follower: [0.0; MAX_JOINTS],
        };
        let (kp, kd, kf) = (
            self.cfg.position_gain_1_s2,
            self.cfg.velocity_gain_1_s,
            self.cfg.force_gain,
        );
        for i in 0..self.n {
            let half_j = 0.5 * self.inertia[i];
            let pos = kp * (f.angle[i] - l.angle[i]) + kd * (f.velocity[i] - l.velocity[i]);
            let force = 0.5 * kf * (l.torque[i] + f.torque[i]);
            out.leader[i] = half_j * pos - force + l.disturbance[i];
            out.follower[i] = -half_j * pos - force + f.disturbance[i];
        }
        self.leader.commanded(&out.leader);
        self.follower.commanded(&out.follower);
        out
    }
}

/// A leader reference for one tick: θ [rad], θ̇ [rad/s], τ [N·m] per joint, e.g. the policy's
/// predicted leader in autonomous mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    /// Number of joints in use.
    pub n: usize,
    /// θ [rad].
    pub angle: [f64; MAX_JOINTS],
    /// θ̇ [rad/s].
    pub velocity: [f64; MAX_JOINTS],
    /// τ [N·m], with the sign of a recorded leader τ̂.
    pub torque: [f64; MAX_JOINTS],
}

impl Reference {
    /// All zeros for `n` joints.
    pub fn zeros(n: usize) -> Self {
        Self {
            n,
            angle: [0.0; MAX_JOINTS],
            velocity: [0.0; MAX_JOINTS],
            torque: [0.0; MAX_JOINTS],
        }
    }

    /// Hold `angle` still with no force reference.
    pub fn hold(angle: &[f64]) -> Self {
        let mut r = Self::zeros(angle.len());
        r.angle[..angle.len()].copy_from_slice(angle);
        r
    }
}

impl BilateralController {
    /// Autonomous mode (DESIGN §5): the follower half of the 4ch law with the leader terms
    /// replaced by `reference`: τ_f = (J/2)·[Kp(θ_r − θ_f) + Kd(θ̇_r − θ̇_f)] −
    /// (Kf/2)·(τ_r + τ̂_f) + τ̂_dis, each joint clamped to ±`limit_nm[i]`. The clamped value is
    /// what the observers see as commanded. Allocation-free.
    pub fn follow(
        &mut self,
        reference: &Reference,
        follower_angle: &[f64],
        gravity_f: &[f64],
        limit_nm: &[f64],
    ) -> [f64; MAX_JOINTS] {
        let f = *self.follower.observe(follower_angle, gravity_f);
        let mut out = [0.0; MAX_JOINTS];
        let (kp, kd, kf) = (
            self.cfg.position_gain_1_s2,
            self.cfg.velocity_gain_1_s,
            self.cfg.force_gain,
        );
        for i in 0..self.n {
            let half_j = 0.5 * self.inertia[i];
            let pos = kp * (reference.angle[i] - f.angle[i])
                + kd * (reference.velocity[i] - f.velocity[i]);
            let force = 0.5 * kf * (reference.torque[i] + f.torque[i]);
            let lim = limit_nm[i].abs();
            out[i] = (half_j * pos - force + f.disturbance[i]).clamp(-lim, lim);
        }
        self.follower.commanded(&out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// With the reference equal to what a leader would have been, `follow` commands exactly the
    /// follower torque of the full 4ch `tick`.
    #[test]
    fn follow_matches_the_follower_half_of_tick() {
        let cfg = BilateralConfig::default();
        let inertia = [0.01, 0.02];
        let mut full = BilateralController::new(&cfg, &inertia, 0.0).expect("controller");
        let mut half = BilateralController::new(&cfg, &inertia, 0.0).expect("controller");
        let mut leader_obs = ArmObserver::new(&cfg, &inertia, 0.0);
        let limits = [100.0, 100.0];
        for k in 0..50 {
            let t = f64::from(k) * 1e-3;
            let ql = [0.3 * t, -0.1 + t];
            let qf = [0.29 * t, -0.1 + 0.9 * t];
            let g = [0.01, -0.02];
            let cmd = full.tick(&ql, &qf, &g, &g);
            // The leader the full controller saw, as a reference.
            let l = *leader_obs.observe(&ql, &g);
            leader_obs.commanded(&cmd.leader);
            let r = Reference {
                n: 2,
                angle: l.angle,
                velocity: l.velocity,
                torque: l.torque,
            };
            let f = half.follow(&r, &qf, &g, &limits);
            for (i, (a, b)) in f.iter().zip(&cmd.follower).take(2).enumerate() {
                assert!((a - b).abs() < 1e-12, "{k} {i}");
            }
        }
    }

    #[test]
    fn follow_clamps_to_the_limits() {
        let cfg = BilateralConfig::default();
        let mut c = BilateralController::new(&cfg, &[0.01], 0.0).expect("controller");
        let r = Reference::hold(&[3.0]);
        for _ in 0..10 {
            let out = c.follow(&r, &[0.0], &[0.0], &[0.25]);
            assert!(out[0].abs() <= 0.25 + 1e-15);
        }
    }

    /// A joint squeezing a rigid object (the grasp): the motor commands 0.2 N·m, the object
    /// pushes back with the same, the joint does not move. The RFOB converges to 0.2 N·m with
    /// the observer's first-order response: 1 − e^{−1} ≈ 63 % after 1/g = 10 ms.
    #[test]
    fn rfob_step_response_is_first_order() {
        let cfg = BilateralConfig {
            rfob_cutoff_rad_s: 100.0,
            dob_cutoff_rad_s: 100.0,
            ..BilateralConfig::default()
        };
        let mut obs = ArmObserver::new(&cfg, &[0.01], 0.0);
        let mut estimates = Vec::new();
        for _ in 0..100 {
            estimates.push(obs.observe(&[0.3], &[0.0]).torque[0]);
            obs.commanded(&[0.2]);
        }
        // estimates[k] has seen k samples of the step.
        let at_tau = estimates[10] / 0.2;
        assert!((at_tau - (1.0 - (-1.0_f64).exp())).abs() < 0.03, "{at_tau}");
        assert!(
            (estimates[99] / 0.2 - 1.0).abs() < 1e-3,
            "{}",
            estimates[99]
        );
    }

    /// A free inertia pushed by a constant load: the estimate follows it (the velocity lag of
    /// pseudo-differentiation leaves a small bias while the joint keeps accelerating).
    #[test]
    fn rfob_tracks_a_load_on_a_moving_joint() {
        let cfg = BilateralConfig::default();
        let j = 0.01;
        let mut obs = ArmObserver::new(&cfg, &[j], 0.0);
        let (mut theta, mut omega) = (0.0_f64, 0.0_f64);
        let load = 0.2;
        let mut last = 0.0;
        for _ in 0..200 {
            last = obs.observe(&[theta], &[0.0]).torque[0];
            obs.commanded(&[0.0]);
            omega += -load / j * cfg.period_s;
            theta += omega * cfg.period_s;
        }
        // Bias ≈ load·g·(T/2 + 1/g_v) while accelerating: ~15 % at the default cut-offs.
        assert!((last / load - 1.0).abs() < 0.2, "{last}");
    }

    /// DOB compensation makes a plant with an unknown constant disturbance follow an
    /// acceleration reference as the nominal inertia would.
    #[test]
    fn dob_cancels_constant_disturbance() {
        let cfg = BilateralConfig::default();
        let j = 0.02;
        let mut obs = ArmObserver::new(&cfg, &[j], 0.0);
        let (mut theta, mut omega) = (0.0_f64, 0.0_f64);
        for _ in 0..2000 {
            let s = *obs.observe(&[theta], &[0.0]);
            // Hold θ = 0 with a PD reference; disturbance 0.5 N·m pushes.
            let tau = j * (-400.0 * s.angle[0] - 40.0 * s.velocity[0]) + s.disturbance[0];
            obs.commanded(&[tau]);
            omega += (tau - 0.5) / j * cfg.period_s;
            theta += omega * cfg.period_s;
        }
        assert!(theta.abs() < 1e-3, "steady error {theta}");
        assert!((obs.state().disturbance[0] - 0.5).abs() < 1e-3);
    }

    #[test]
    fn validate_rejects_cutoff_above_nyquist_and_wrong_lengths() {
        let cfg = BilateralConfig {
            dob_cutoff_rad_s: 5000.0,
            ..BilateralConfig::default()
        };
        let e = cfg.validate(5).expect_err("above nyquist").to_string();
        assert!(
            e.contains("dob_cutoff_rad_s") && e.contains("Nyquist"),
            "{e}"
        );
        let cfg = BilateralConfig {
            nominal_inertia_kg_m2: vec![0.1; 3],
            ..BilateralConfig::default()
        };
        assert!(cfg.validate(5).is_err());
        assert!(BilateralConfig::default().validate(5).is_ok());
    }
}
