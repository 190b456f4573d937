//! The simulated human operator: an impedance-controlled hand on the leader arm that follows
//! the cup-stacking script and squeezes with the grip its instruction asks for.
//!
//! * Arm joints: `τ_hand = K·(q_d(t) − q_l) − D·q̇_l` with a minimum-jerk reference between
//!   waypoints solved by inverse kinematics, physiological tremor (8–12 Hz) on the reference,
//!   and per-episode variation of timing, path and force from the seed.
//! * Gripper: pushes towards closed with a torque ceiling — the grip force the operator intends
//!   (soft or strong). Through 4-channel control the follower squeezes the cup until its
//!   reaction balances the hand, which the operator feels as the leader stalling; the script
//!   moves on only once it feels the grip settle (reactive, not a replay).
//!
//! The hand stiffness is expressed as a bandwidth of the coupled pair: a 4ch pair with DOB
//! behaves like an inertia 2J/Kf driven by the hand, so `K = ω_h²·2J/Kf`.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::omx;
use crate::physics::min_jerk;
use crate::world::{ARM_DOF, CupLayout};

/// The grip an instruction asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GripIntent {
    /// "softly grasp the cup".
    Soft,
    /// "strongly grasp the cup".
    Strong,
}

/// Words the operator understands, by intent.
pub const SOFT_WORDS: &[&str] = &["softly", "soft", "gently", "gentle", "lightly", "light"];
/// Words the operator understands for a strong grip.
pub const STRONG_WORDS: &[&str] = &[
    "strongly", "strong", "firmly", "firm", "tightly", "tight", "hard",
];

impl GripIntent {
    /// Reads the intended grip from an instruction, e.g. "softly grasp the cup". Unknown or
    /// contradictory wording is an error that lists what is understood.
    pub fn from_instruction(text: &str) -> Result<Self, String> {
        Self::from_instruction_with_examples(
            text,
            ["softly grasp the cup", "strongly grasp the cup"],
        )
    }

    /// As [`GripIntent::from_instruction`], naming `examples` (soft, strong) in the error.
    pub fn from_instruction_with_examples(text: &str, examples: [&str; 2]) -> Result<Self, String> {
        let lower = text.to_lowercase();
        let words: Vec<&str> = lower
            .split(|c: char| !c.is_alphanumeric())
            .filter(|w| !w.is_empty())
            .collect();
        let soft = words.iter().any(|w| SOFT_WORDS.contains(w));
        let strong = words.iter().any(|w| STRONG_WORDS.contains(w));
        match (soft, strong) {
            (true, false) => Ok(Self::Soft),
            (false, true) => Ok(Self::Strong),
            _ => Err(format!(
                "{text:?}: the simulated operator needs exactly one grip word; soft: {}; strong: {} (e.g. {:?}, {:?})",
                SOFT_WORDS.join(", "),
                STRONG_WORDS.join(", "),
                examples[0],
                examples[1]
            )),
        }
    }
}

/// Operator parameters (the defaults are what the calibration was done with).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorParams {
    /// Bandwidth of the hand on the coupled pair [rad/s].
    pub hand_bandwidth_rad_s: f64,
    /// Damping ratio of the hand [–].
    pub hand_damping_ratio: f64,
    /// Soft grip torque range at Joint5 [N·m].
    pub soft_grip_nm: (f64, f64),
    /// Strong grip torque range at Joint5 [N·m].
    pub strong_grip_nm: (f64, f64),
    /// Tremor amplitude on the arm reference [rad].
    pub tremor_rad: f64,
    /// Tremor of the grip torque, relative [–].
    pub grip_tremor: f64,
}

impl Default for OperatorParams {
    fn default() -> Self {
        Self {
            hand_bandwidth_rad_s: 12.0,
            hand_damping_ratio: 0.9,
            soft_grip_nm: (0.018, 0.032),
            strong_grip_nm: (0.168, 0.186),
            tremor_rad: 0.001,
            grip_tremor: 0.03,
        }
    }
}

/// How far inside every arm joint limit the scripts' waypoints stay (cup and sponge) [rad].
/// The hand is held level where it can be and tilted down just enough where a level hand would
/// need a joint past its stop (behind the cup or sponge, low and close to the base). The level
/// waypoints drove the arm into its stops: the cup leader was pinned at joint3's and joint4's
/// limits for 1.3–1.7 s per episode, the hand pushing down on something (follower joint2 up
/// to 13 N·m, 0.17 N·m since), the ALPHA-α wrists for ~1 s (elbows up to 35 N·m, ≤ 4 since),
/// a motion no policy should learn and one that put its chunks past the limits.
pub const WAYPOINT_LIMIT_MARGIN_RAD: f64 = 0.1;
/// Height of the reach waypoint behind the cup above the grasp height [m]. A policy that cuts
/// the corner from here straight into the approach arrives high (measured: one policy's hand
/// came in 2.4–4 cm above the grasp height, onto the rim, in 5 of 6 trials). 0.035 m was tried
/// (24/24 demonstrations on seeds 0–11 still stack; at 0.02 m the tilted fingers touch the
/// table in some layouts): the policies trained on it picked nothing either (0/6, 0/6, 0/20),
/// so the demonstrations stay as they were.
pub const REACH_HEIGHT_M: f64 = 0.07;

/// Height above the cup's bottom at which the operator grips it (the grip centre) [m].
pub const GRASP_HEIGHT_M: f64 = 0.045;

/// Speed at which the operator closes the gripper in free space [rad/s of Joint5].
pub const CLOSE_SPEED_RAD_S: f64 = 1.5;
/// How hard the hand pushes per rad/s short of that speed [N·m·s/rad].
pub const CLOSE_GAIN_NM_S: f64 = 0.05;
/// Damping of the squeezing hand on the gripper [N·m·s/rad]: a hand squeezing something does
/// not bounce. Without it the coupled gripper pair rang at ~4 Hz on the cup wall's (and the
/// sponge's) stiffness for ~3 s, so the cup operator, waiting to feel the grip settle, held
/// still until its 4 s timeout in every demonstration.
pub const SQUEEZE_DAMPING_NM_S: f64 = 0.03;
/// Time constant over which the hand feels the gripper's motion [s]: the grip is felt to
/// settle when the fingers stop closing, not when the 8–12 Hz tremor of the squeeze stops
/// (it never does; with the raw velocity the strong grip was never felt to settle).
pub const FEEL_TIME_CONSTANT_S: f64 = 0.1;
/// Time over which the squeeze builds up to the intended grip after contact [s].
pub const SQUEEZE_RAMP_S: f64 = 0.3;

/// How far past its open angle a gripper must have closed [rad], and how slowly it must move
/// [rad/s], for the hand to feel the fingers meet the object.
pub const CONTACT_CLOSED_RAD: f64 = 1.0;
/// See [`CONTACT_CLOSED_RAD`].
pub const CONTACT_VELOCITY_RAD_S: f64 = 0.2;

/// The squeezing hand on one gripper (cup and sponge operators): before contact it closes at
/// a steady finger speed ([`CLOSE_SPEED_RAD_S`], velocity-controlled hand), never pushing
/// harder than the grip; once it feels the fingers stop on the object it builds the squeeze up
/// to the grip over [`SQUEEZE_RAMP_S`], damped by the hand.
#[derive(Debug, Clone, Copy, Default)]
pub struct Squeeze {
    /// When the contact was felt [s]; `None` before.
    contact_since_s: Option<f64>,
}

impl Squeeze {
    /// The hand's torque on the gripper this tick [N·m]; `closed_rad` is the gripper angle
    /// past its open angle.
    pub fn torque_nm(&mut self, t_s: f64, closed_rad: f64, velocity: f64, grip_nm: f64) -> f64 {
        if self.contact_since_s.is_none()
            && closed_rad > CONTACT_CLOSED_RAD
            && velocity < CONTACT_VELOCITY_RAD_S
        {
            self.contact_since_s = Some(t_s);
        }
        match self.contact_since_s {
            Some(since) => {
                let ramp = ((t_s - since) / SQUEEZE_RAMP_S).clamp(0.0, 1.0);
                ramp * grip_nm - SQUEEZE_DAMPING_NM_S * velocity
            }
            None => (CLOSE_GAIN_NM_S * (CLOSE_SPEED_RAD_S - velocity)).min(grip_nm),
        }
    }

    /// A hand that felt the contact at `since_s`: from then on it squeezes, at the full grip
    /// once [`SQUEEZE_RAMP_S`] has passed (a takeover's hand on a gripper already closed on
    /// the object).
    pub fn felt_since(since_s: f64) -> Self {
        Self {
            contact_since_s: Some(since_s),
        }
    }

    /// The hand lets go: the next squeeze starts by closing again.
    pub fn release(&mut self) {
        self.contact_since_s = None;
    }
}

/// Where phase `phase` (called `name`) stands in a script of (phase, target, duration)
/// waypoints: a takeover starts the script there.
pub(crate) fn phase_position<P: PartialEq + Copy, Q>(
    waypoints: &[(P, Q, f64)],
    phase: P,
    name: &str,
) -> Result<usize, String> {
    waypoints
        .iter()
        .position(|w| w.0 == phase)
        .ok_or_else(|| format!("operator: the script has no {name} phase"))
}

/// Script phases, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Phase {
    /// Hold still at the start.
    Settle,
    /// Move above and behind the cup, opening the gripper.
    Reach,
    /// Down to the grasp height behind the cup.
    PreGrasp,
    /// Forward around the cup.
    Approach,
    /// Close until the grip is felt to settle.
    Close,
    /// Lift the cup.
    Lift,
    /// Carry it above the base cups.
    Carry,
    /// Lower it onto them.
    Lower,
    /// Open the gripper until released.
    Release,
    /// Back away.
    Retreat,
    /// Return home.
    Home,
    /// Script finished.
    Done,
}

impl Phase {
    /// Name for progress displays.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Settle => "settle",
            Phase::Reach => "reach",
            Phase::PreGrasp => "pre-grasp",
            Phase::Approach => "approach",
            Phase::Close => "close",
            Phase::Lift => "lift",
            Phase::Carry => "carry",
            Phase::Lower => "lower",
            Phase::Release => "release",
            Phase::Retreat => "retreat",
            Phase::Home => "home",
            Phase::Done => "done",
        }
    }
}

/// Where the script's cup is: the cup to pick (its centre's xy), and where it sits in the grip
/// once held (the cup's centre less the grip centre; zero for the operator's own grasp).
#[derive(Debug, Clone, Copy)]
struct Target {
    pick_xy_m: [f64; 2],
    held_offset_m: Vector3<f64>,
}

/// The simulated operator.
#[derive(Debug, Clone)]
pub struct Operator {
    intent: GripIntent,
    grip_nm: f64,
    params: OperatorParams,
    stiffness: [f64; 4],
    damping: [f64; 4],
    gripper_k: f64,
    gripper_d: f64,
    waypoints: Vec<(Phase, [f64; 4], f64)>,
    phase_index: usize,
    phase_start_s: f64,
    from: [f64; 4],
    tremor_phase: [f64; 5],
    tremor_hz: [f64; 5],
    stall_s: f64,
    /// The hand's squeeze on the gripper.
    squeeze: Squeeze,
    /// Gripper velocity as the hand feels it: low-passed over [`FEEL_TIME_CONSTANT_S`] [rad/s].
    felt_grip_velocity: f64,
}

impl Operator {
    /// Plans the script for a layout. `inertia` are the controller's nominal inertias
    /// [kg·m²] and `force_gain` its Kf (the hand is tuned to the coupled pair).
    pub fn new(
        intent: GripIntent,
        layout: &CupLayout,
        seed: u64,
        params: OperatorParams,
        inertia: &[f64; ARM_DOF],
        force_gain: f64,
    ) -> Result<Self, String> {
        let at = Target {
            pick_xy_m: layout.pick_m,
            held_offset_m: Vector3::zeros(),
        };
        Self::plan(intent, layout, at, seed, params, inertia, force_gain)
    }

    /// The operator taking over a cell that something else (a policy) has driven to some
    /// state (`bilat-edge run --takeover-after`, DAgger-style corrections): it re-plans the
    /// rest of the script around the cup where it is now (`cup_xy_m`) and starts it at sim
    /// time `t_s` from `leader_angle`, where the leader has been brought to the follower's
    /// pose. With the cup `gripped` it starts at the close — holding the cup where it is (the
    /// follower's pose), squeezing with the intended grip at once, until it feels the grip
    /// settle, as after its own grasp — then lifts, and it carries and places the *cup* where
    /// the script would: the hand's targets from the lift on are shifted by where the cup sits
    /// in this grip (the point [`GRASP_HEIGHT_M`] above the bottom of the cup centred at
    /// `cup_m`, less the grip centre of `follower_angle`), which a policy's grasp leaves off the
    /// operator's own. Otherwise it starts at the reach, the gripper opening on the way.
    #[allow(clippy::too_many_arguments)]
    pub fn take_over(
        intent: GripIntent,
        layout: &CupLayout,
        cup_m: Vector3<f64>,
        gripped: bool,
        seed: u64,
        params: OperatorParams,
        inertia: &[f64; ARM_DOF],
        force_gain: f64,
        t_s: f64,
        leader_angle: &[f64; ARM_DOF],
        follower_angle: &[f64; ARM_DOF],
    ) -> Result<Self, String> {
        let grip = omx::grip_centre_m(&std::array::from_fn(|j| follower_angle[j]));
        let at = Target {
            pick_xy_m: [cup_m.x, cup_m.y],
            held_offset_m: if gripped {
                cup_m + Vector3::new(0.0, 0.0, GRASP_HEIGHT_M - crate::world::CUP_HEIGHT_M / 2.0)
                    - grip
            } else {
                Vector3::zeros()
            },
        };
        let mut op = Self::plan(intent, layout, at, seed, params, inertia, force_gain)?;
        // With the cup in the grip the operator does what it does after its own grasp: it
        // holds until it feels the grip settle, then lifts. Lifting at once taught a policy to
        // lift from the grasp pose before its fingers had closed (session 28).
        let first = if gripped { Phase::Close } else { Phase::Reach };
        op.phase_index = phase_position(&op.waypoints, first, first.name())?;
        op.phase_start_s = t_s;
        op.from = std::array::from_fn(|j| leader_angle[j]);
        if gripped {
            // The close holds the cup where it is (the follower's pose), squeezing at once.
            op.waypoints[op.phase_index].1 = std::array::from_fn(|j| follower_angle[j]);
            op.squeeze = Squeeze::felt_since(t_s - SQUEEZE_RAMP_S);
        }
        Ok(op)
    }

    /// The script for a layout, the cup to pick and hold as `at` says.
    fn plan(
        intent: GripIntent,
        layout: &CupLayout,
        at: Target,
        seed: u64,
        params: OperatorParams,
        inertia: &[f64; ARM_DOF],
        force_gain: f64,
    ) -> Result<Self, String> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0DE7_A70E);
        let (lo, hi) = match intent {
            GripIntent::Soft => params.soft_grip_nm,
            GripIntent::Strong => params.strong_grip_nm,
        };
        let grip_nm = rng.random_range(lo..hi);
        let w = params.hand_bandwidth_rad_s;
        let kf = force_gain.max(1e-3);
        let stiffness = std::array::from_fn(|j| w * w * 2.0 * inertia[j] / kf);
        let damping =
            std::array::from_fn(|j| 2.0 * params.hand_damping_ratio * w * 2.0 * inertia[j] / kf);
        let gw = 2.0 * w;
        let gripper_k = gw * gw * 2.0 * inertia[4] / kf;
        let gripper_d = 2.0 * gw * 2.0 * inertia[4] / kf;

        let mut jitter = |m: f64| {
            Vector3::new(
                rng.random_range(-m..m),
                rng.random_range(-m..m),
                rng.random_range(-m..m) * 0.3,
            )
        };
        let cup = Vector3::new(at.pick_xy_m[0], at.pick_xy_m[1], GRASP_HEIGHT_M);
        // The grip centre's targets while the cup is held: the cup's, less where it sits in the
        // grip.
        let held = |p: Vector3<f64>| p - at.held_offset_m;
        let radial = Vector3::new(cup.x, cup.y, 0.0).normalize();
        let place = Vector3::new(layout.place_m[0], layout.place_m[1], 0.0);
        let place_radial = place.normalize();
        let rest_z = crate::world::BASE_CUP_HEIGHT_M + GRASP_HEIGHT_M;
        let pts: Vec<(Phase, Vector3<f64>, f64)> = vec![
            (
                Phase::Reach,
                cup - 0.08 * radial + Vector3::new(0.0, 0.0, REACH_HEIGHT_M) + jitter(0.01),
                1.3,
            ),
            (Phase::PreGrasp, cup - 0.075 * radial + jitter(0.004), 0.9),
            (Phase::Approach, cup + 0.002 * radial, 0.9),
            (Phase::Close, cup + 0.002 * radial, 0.6),
            (
                Phase::Lift,
                held(cup + Vector3::new(0.0, 0.0, 0.105) + jitter(0.005)),
                1.0,
            ),
            (
                Phase::Carry,
                held(place + Vector3::new(0.0, 0.0, rest_z + 0.025)),
                1.6,
            ),
            (
                Phase::Lower,
                held(place + Vector3::new(0.0, 0.0, rest_z + 0.001)),
                0.9,
            ),
            (
                Phase::Release,
                held(place + Vector3::new(0.0, 0.0, rest_z + 0.001)),
                0.5,
            ),
            (
                Phase::Retreat,
                place - 0.08 * place_radial + Vector3::new(0.0, 0.0, rest_z + 0.02),
                0.9,
            ),
            (Phase::Home, Vector3::new(0.2, 0.0, 0.17), 1.0),
        ];
        let mut waypoints = vec![(Phase::Settle, [0.0; 4], 0.3)];
        for (phase, p, duration) in pts {
            let (q, _pitch) = omx::inverse_kinematics_within_limits(&p, WAYPOINT_LIMIT_MARGIN_RAD)
                .ok_or_else(|| {
                    format!(
                        "operator: waypoint {p:?} for {phase:?} is out of reach within the \
                             joint limits"
                    )
                })?;
            let scale = rng.random_range(0.88..1.12);
            waypoints.push((phase, q, duration * scale));
        }
        let tremor_phase = std::array::from_fn(|_| rng.random_range(0.0..std::f64::consts::TAU));
        let tremor_hz = std::array::from_fn(|_| rng.random_range(8.0..12.0));
        Ok(Self {
            intent,
            grip_nm,
            params,
            stiffness,
            damping,
            gripper_k,
            gripper_d,
            waypoints,
            phase_index: 0,
            phase_start_s: 0.0,
            from: [0.0; 4],
            tremor_phase,
            tremor_hz,
            stall_s: 0.0,
            squeeze: Squeeze::default(),
            felt_grip_velocity: 0.0,
        })
    }

    /// The intended grip.
    pub fn intent(&self) -> GripIntent {
        self.intent
    }

    /// The grip torque this operator aims for in this episode [N·m].
    pub fn grip_target_nm(&self) -> f64 {
        self.grip_nm
    }

    /// Current phase.
    pub fn phase(&self) -> Phase {
        self.waypoints
            .get(self.phase_index)
            .map_or(Phase::Done, |w| w.0)
    }

    /// Hand torques on the leader [N·m] for this tick, from what the operator sees and feels:
    /// the leader's angles and velocities.
    pub fn hand_torque(
        &mut self,
        t_s: f64,
        angle: &[f64; ARM_DOF],
        velocity: &[f64; ARM_DOF],
        dt_s: f64,
    ) -> [f64; ARM_DOF] {
        let mut out = [0.0; ARM_DOF];
        let Some(&(phase, goal, duration)) = self.waypoints.get(self.phase_index) else {
            // Done: hold the home pose, gripper open.
            let last = self.waypoints.last().map_or([0.0; 4], |w| w.1);
            for j in 0..4 {
                out[j] = self.stiffness[j] * (last[j] - angle[j]) - self.damping[j] * velocity[j];
            }
            out[4] = self.gripper_open(angle[4], velocity[4]);
            return out;
        };
        let s = min_jerk((t_s - self.phase_start_s) / duration);
        for j in 0..4 {
            let tremor = self.params.tremor_rad
                * (std::f64::consts::TAU * self.tremor_hz[j] * t_s + self.tremor_phase[j]).sin();
            let qd = self.from[j] + s * (goal[j] - self.from[j]) + tremor;
            out[j] = self.stiffness[j] * (qd - angle[j]) - self.damping[j] * velocity[j];
        }
        self.felt_grip_velocity +=
            (velocity[4] - self.felt_grip_velocity) * (dt_s / FEEL_TIME_CONSTANT_S).min(1.0);
        let squeezing = matches!(
            phase,
            Phase::Close | Phase::Lift | Phase::Carry | Phase::Lower
        );
        out[4] = if squeezing {
            let tremor = 1.0
                + self.params.grip_tremor
                    * (std::f64::consts::TAU * self.tremor_hz[4] * t_s + self.tremor_phase[4])
                        .sin();
            // On contact the fingers stop and the squeeze settles at the intended torque.
            self.squeeze.torque_nm(
                t_s,
                angle[4] - omx::GRIPPER_OPEN_RAD,
                velocity[4],
                self.grip_nm * tremor,
            )
        } else {
            self.squeeze.release();
            self.gripper_open(angle[4], velocity[4])
        };
        // Phase transitions: timed, except closing (until the grip is felt to settle) and
        // releasing (until the gripper is felt open).
        let elapsed = t_s - self.phase_start_s;
        let done = match phase {
            Phase::Close => {
                let stalled =
                    self.felt_grip_velocity.abs() < 0.05 && angle[4] > omx::GRIPPER_OPEN_RAD + 0.8;
                self.stall_s = if stalled { self.stall_s + dt_s } else { 0.0 };
                elapsed >= duration && self.stall_s > 0.25 || elapsed > 4.0
            }
            Phase::Release => elapsed >= duration && angle[4] < 1.6 || elapsed > 3.0,
            _ => elapsed >= duration,
        };
        if done {
            self.from = goal;
            self.phase_index += 1;
            self.phase_start_s = t_s;
        }
        out
    }

    fn gripper_open(&self, angle: f64, velocity: f64) -> f64 {
        (self.gripper_k * (1.3 - angle) - self.gripper_d * velocity).clamp(-0.15, 0.15)
    }
}

impl crate::cell::TeleopOperator for Operator {
    fn hand_torques(
        &mut self,
        t_s: f64,
        angle: &[f64],
        velocity: &[f64],
        dt_s: f64,
        out: &mut [f64],
    ) {
        let q: [f64; ARM_DOF] = std::array::from_fn(|j| angle[j]);
        let v: [f64; ARM_DOF] = std::array::from_fn(|j| velocity[j]);
        let tau = self.hand_torque(t_s, &q, &v, dt_s);
        out[..ARM_DOF].copy_from_slice(&tau);
    }
    fn phase_name(&self) -> &'static str {
        self.phase().name()
    }
    fn finished(&self) -> bool {
        self.phase() == Phase::Done
    }
    fn free_motion(&self) -> bool {
        matches!(
            self.phase(),
            Phase::Reach | Phase::PreGrasp | Phase::Retreat | Phase::Home
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instructions_map_to_intent_and_unknown_wording_is_explained() {
        assert_eq!(
            GripIntent::from_instruction("softly grasp the cup"),
            Ok(GripIntent::Soft)
        );
        assert_eq!(
            GripIntent::from_instruction("Strongly grasp the cup."),
            Ok(GripIntent::Strong)
        );
        let e = GripIntent::from_instruction("grasp the cup").expect_err("no grip word");
        assert!(e.contains("softly") && e.contains("strongly"), "{e}");
        assert!(GripIntent::from_instruction("softly and firmly").is_err());
    }

    #[test]
    fn grip_targets_vary_per_seed_within_the_intent_range() {
        let layout = CupLayout::from_seed(1);
        let j = omx::NOMINAL_INERTIA_KG_M2;
        let a = Operator::new(
            GripIntent::Soft,
            &layout,
            1,
            OperatorParams::default(),
            &j,
            1.0,
        )
        .expect("plan");
        let b = Operator::new(
            GripIntent::Soft,
            &layout,
            2,
            OperatorParams::default(),
            &j,
            1.0,
        )
        .expect("plan");
        let s = Operator::new(
            GripIntent::Strong,
            &layout,
            1,
            OperatorParams::default(),
            &j,
            1.0,
        )
        .expect("plan");
        assert_ne!(a.grip_target_nm(), b.grip_target_nm());
        assert!(a.grip_target_nm() < 0.05 && s.grip_target_nm() > 0.15);
    }

    /// The waypoint of `phase`: its angles' grip centre [m].
    fn waypoint_m(op: &Operator, phase: Phase) -> Vector3<f64> {
        let w = op.waypoints.iter().find(|w| w.0 == phase).expect("phase");
        omx::grip_centre_m(&w.1)
    }

    fn take_over(gripped: bool, cup_m: Vector3<f64>, follower: &[f64; ARM_DOF]) -> Operator {
        let layout = CupLayout::from_seed(4);
        Operator::take_over(
            GripIntent::Strong,
            &layout,
            cup_m,
            gripped,
            4,
            OperatorParams::default(),
            &omx::NOMINAL_INERTIA_KG_M2,
            1.0,
            7.5,
            follower,
            follower,
        )
        .expect("plan")
    }

    #[test]
    fn a_takeover_with_the_cup_gripped_closes_and_lifts_from_where_the_arm_is_and_places_the_cup() {
        let layout = CupLayout::from_seed(4);
        let own = Operator::new(
            GripIntent::Strong,
            &layout,
            4,
            OperatorParams::default(),
            &omx::NOMINAL_INERTIA_KG_M2,
            1.0,
        )
        .expect("plan");
        // A policy's grasp: the grip centre 2 cm below and 1 cm beside the operator's own
        // grasp point of a cup lifted 3 cm.
        let grasp_point = Vector3::new(layout.pick_m[0], layout.pick_m[1], GRASP_HEIGHT_M + 0.03);
        let cup_m =
            grasp_point - Vector3::new(0.0, 0.0, GRASP_HEIGHT_M - crate::world::CUP_HEIGHT_M / 2.0);
        let grip = grasp_point + Vector3::new(0.01, 0.0, -0.02);
        let (q, _) = omx::inverse_kinematics_within_limits(&grip, 0.0).expect("reachable");
        let follower = [q[0], q[1], q[2], q[3], 2.6];
        let op = take_over(true, cup_m, &follower);
        assert_eq!(op.phase(), Phase::Close);
        assert_eq!(op.phase_start_s, 7.5);
        assert_eq!(op.from, q, "the script starts where the leader is");
        assert_eq!(
            op.waypoints[op.phase_index].1, q,
            "the close holds the cup where it is (here 3 cm up), not back at the table"
        );
        // Every held target is shifted by where the cup sits in this grip, so the cup goes
        // where the operator's own grasp would take it.
        let offset = grasp_point - grip;
        for phase in [Phase::Lift, Phase::Carry, Phase::Lower, Phase::Release] {
            let shifted = waypoint_m(&op, phase) + offset;
            let e = (shifted - waypoint_m(&own, phase)).norm();
            assert!(e < 1e-3, "{phase:?}: {e} m off the operator's own target");
        }
        // The hand squeezes at once, as it was when it took the leader (no ramp from zero).
        let mut op = op;
        let velocity = [0.0; ARM_DOF];
        let tau = op.hand_torque(7.5, &follower, &velocity, 0.001);
        let grip_nm = op.grip_target_nm();
        assert!(
            (tau[4] - grip_nm).abs() < 0.05 * grip_nm,
            "{} N·m against {grip_nm}",
            tau[4]
        );
    }

    #[test]
    fn a_takeover_with_the_cup_not_gripped_reaches_for_it_where_it_stands() {
        // The cup pushed 2 cm along +y from its layout position; the arm somewhere above.
        let layout = CupLayout::from_seed(4);
        let cup_m = Vector3::new(layout.pick_m[0], layout.pick_m[1] + 0.02, 0.04);
        let follower = [0.3, -0.5, 0.3, 0.2, 1.0];
        let op = take_over(false, cup_m, &follower);
        assert_eq!(op.phase(), Phase::Reach);
        let approach = waypoint_m(&op, Phase::Approach);
        let radial = Vector3::new(cup_m.x, cup_m.y, 0.0).normalize();
        let expected = Vector3::new(cup_m.x, cup_m.y, GRASP_HEIGHT_M) + 0.002 * radial;
        assert!(
            (approach - expected).norm() < 1e-3,
            "approach {approach:?}, the cup's grasp point {expected:?}"
        );
        assert!(op.squeeze.contact_since_s.is_none());
        // A cup knocked against the robot's base is out of the script's reach: an error that
        // says which waypoint (the edge then leaves the trial to the policy).
        let layout = CupLayout::from_seed(4);
        let e = Operator::take_over(
            GripIntent::Soft,
            &layout,
            Vector3::new(0.01, 0.004, 0.04),
            false,
            4,
            OperatorParams::default(),
            &omx::NOMINAL_INERTIA_KG_M2,
            1.0,
            10.0,
            &follower,
            &follower,
        )
        .expect_err("out of reach");
        assert!(e.contains("out of reach"), "{e}");
    }
}
