//! The simulated operator of the sponge cell: one person driving both ALPHA-α leaders — grab
//! the sponge's ends with both hands, lift it, twist the hands in opposite directions, hold —
//! squeezing with the grip the instruction asks for.
//!
//! The same human model as the cup operator (`operator`): per joint an impedance hand
//! `τ = K·(q_d(t) − q_l) − D·q̇_l` on a minimum-jerk reference between inverse-kinematics
//! waypoints, tremor, per-episode variation of timing, path, twist angle and grip from the seed;
//! each gripper closes at a steady speed until the fingers are felt to stop on the sponge, then
//! squeezes with the intended torque. The script moves on from closing only once both grips are
//! felt to settle, and while twisting it squeezes harder (up to the top of its intent's range)
//! when it feels a grip give (the gripper opening as the sponge turns in the fingers).

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::alpha::{self, ARM_JOINTS, REVOLUTE_JOINTS};
use crate::cell::TeleopOperator;
use crate::operator::{GripIntent, OperatorParams, SQUEEZE_RAMP_S, Squeeze, phase_position};
use crate::physics::min_jerk;
use crate::sponge::{SPONGE_REST_Z_M, SpongeLayout, to_base_frame};

/// Instructions the sponge operator is calibrated with (soft, strong).
pub const SPONGE_INSTRUCTIONS: [&str; 2] = ["softly twist the sponge", "strongly twist the sponge"];

/// Operator parameters (the defaults are what the calibration was done with).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BimanualParams {
    /// The hands, grip ranges (at joint7) and tremor, as the one-arm operator's.
    pub hand: OperatorParams,
    /// Range of the twist each hand turns (joint6) [rad].
    pub twist_rad: (f64, f64),
}

impl Default for BimanualParams {
    fn default() -> Self {
        Self {
            hand: OperatorParams {
                soft_grip_nm: (0.05, 0.075),
                // Strong grips of 0.19–0.25 N·m squeezed a half to about its height and it
                // turned over in the fingers as the twist began (measured over seeds 0–11:
                // 5/12 strong demonstrations twisted; with 0.16–0.19, 12/12).
                strong_grip_nm: (0.16, 0.19),
                ..OperatorParams::default()
            },
            twist_rad: (0.42, 0.52),
        }
    }
}

/// Hand bandwidth per joint relative to `hand_bandwidth_rad_s`: the operator holds the hand's
/// orientation (forearm roll, wrist pitch, hand roll) firmly, as people do when they twist
/// something — with the arm's compliance there the squeeze itself tilted the hands and the
/// block tipped in the fingers.
pub const WRIST_BANDWIDTH_FACTOR: [f64; REVOLUTE_JOINTS] = [3.0, 3.0, 3.0, 3.0, 3.0, 3.0];
/// A felt opening of the gripper this far below where it settled means the grip gives [rad].
pub const GIVE_RAD: f64 = 0.08;

/// Script phases, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum SpongePhase {
    /// Hold still at the start.
    Settle,
    /// Move above and behind the sponge's ends, opening the grippers.
    Reach,
    /// Down to the sponge's height behind its ends.
    PreGrasp,
    /// Forward around the ends.
    Approach,
    /// Close until both grips are felt to settle.
    Close,
    /// Lift the sponge.
    Lift,
    /// Turn the hands in opposite directions.
    Twist,
    /// Hold the twist.
    Hold,
    /// Script finished (keeps holding).
    Done,
}

impl SpongePhase {
    /// Name for progress displays.
    pub fn name(self) -> &'static str {
        match self {
            SpongePhase::Settle => "settle",
            SpongePhase::Reach => "reach",
            SpongePhase::PreGrasp => "pre-grasp",
            SpongePhase::Approach => "approach",
            SpongePhase::Close => "close",
            SpongePhase::Lift => "lift",
            SpongePhase::Twist => "twist",
            SpongePhase::Hold => "hold",
            SpongePhase::Done => "done",
        }
    }
}

/// Hands this close to their grip point (across the approach, and along it) count as there
/// for a takeover [m].
const AT_GRIP_M: f64 = 0.015;
/// How far behind the grip point the approach corridor reaches (the pre-grasp is 0.10 m
/// behind) [m].
const CORRIDOR_M: f64 = 0.12;
/// How far off the approach line the corridor reaches [m]: open (100 mm) fingers clear the
/// 59 mm sponge by 20 mm a side, and the approach from there ends at the grip point.
const CORRIDOR_ACROSS_M: f64 = 0.03;
/// A gripper closed further than this can no longer close around the sponge's 59 mm: its
/// fingers stand 62 mm apart (100 mm open at 1.0 rad, 20 mm/rad) [rad]. Policies close as
/// they arrive (session 30: 2.8 rad, 64 mm, at the grip point 1–2 cm off).
const STRADDLE_MAX_RAD: f64 = 2.9;

/// Where an operator taking over goes on from when the sponge is not in both grips: `offset`
/// is each hand's grip centre less its grip point (the approach's end; arm base frame, +x
/// towards the sponge), `gripper` each gripper's angle. Both hands at their grip points with
/// the fingers open enough to straddle the sponge: [`SpongePhase::Close`]; both in the
/// corridor behind the ends (within [`CORRIDOR_ACROSS_M`] of the approach line, at most
/// [`CORRIDOR_M`] behind): [`SpongePhase::Approach`]; else [`SpongePhase::Reach`].
fn ungripped_start(offset: [Vector3<f64>; 2], gripper: [f64; 2]) -> SpongePhase {
    let across = |d: &Vector3<f64>, m: f64| d.y.abs() < m && d.z.abs() < m;
    let in_corridor =
        |d: &Vector3<f64>| across(d, CORRIDOR_ACROSS_M) && d.x > -CORRIDOR_M && d.x < AT_GRIP_M;
    let at_grip = |d: &Vector3<f64>| across(d, AT_GRIP_M) && d.x.abs() < AT_GRIP_M;
    if offset.iter().all(at_grip) && gripper.iter().all(|g| *g < STRADDLE_MAX_RAD) {
        SpongePhase::Close
    } else if offset.iter().all(in_corridor) {
        SpongePhase::Approach
    } else {
        SpongePhase::Reach
    }
}

/// The bimanual simulated operator.
#[derive(Debug, Clone)]
pub struct BimanualOperator {
    intent: GripIntent,
    grip_nm: [f64; 2],
    grip_max_nm: f64,
    params: BimanualParams,
    stiffness: [f64; REVOLUTE_JOINTS],
    damping: [f64; REVOLUTE_JOINTS],
    gripper_k: f64,
    gripper_d: f64,
    waypoints: Vec<(SpongePhase, [[f64; REVOLUTE_JOINTS]; 2], f64)>,
    phase_index: usize,
    phase_start_s: f64,
    from: [[f64; REVOLUTE_JOINTS]; 2],
    tremor_phase: [[f64; ARM_JOINTS]; 2],
    tremor_hz: [[f64; ARM_JOINTS]; 2],
    stall_s: [f64; 2],
    /// Each hand's squeeze on its gripper.
    squeeze: [Squeeze; 2],
    settled_angle: [Option<f64>; 2],
    boost: [f64; 2],
}

impl BimanualOperator {
    /// Reads the intended grip from an instruction such as "softly twist the sponge"; unknown
    /// wording is an error that names the valid forms.
    pub fn intent_from_instruction(text: &str) -> Result<GripIntent, String> {
        GripIntent::from_instruction_with_examples(text, SPONGE_INSTRUCTIONS)
    }

    /// Plans the script for a layout. `inertia` are the controller's nominal inertias of one
    /// arm [kg·m²] and `force_gain` its Kf (the hands are tuned to the coupled pairs).
    pub fn new(
        intent: GripIntent,
        layout: &SpongeLayout,
        seed: u64,
        params: BimanualParams,
        inertia: &[f64],
        force_gain: f64,
    ) -> Result<Self, String> {
        let held = [Vector3::zeros(); 2];
        Self::plan(intent, layout, held, seed, params, inertia, force_gain)
    }

    /// The operator taking over a cell that something else (a policy) has driven to some
    /// state (`bilat-edge run --takeover-after`, DAgger-style corrections): it re-plans the
    /// rest of the script around the sponge where it is now (`sponge_m`, its centre) and
    /// starts it at sim time `t_s` from `leader_angle` (both arms, 7 joints each), where the
    /// leaders have been brought to the followers' pose. With the sponge `gripped` by both
    /// hands it starts at the close — holding the sponge where it is (the followers' pose),
    /// both hands squeezing with the intended grip at once, until it feels both grips settle,
    /// as after its own grasp — then lifts, twists and holds, each hand's targets from the lift
    /// on shifted by where the sponge sits in its grip (the operator's own grip point on the
    /// sponge as it lies now, less the grip centre of `follower_angle`). Otherwise it goes on
    /// from where the hands are ([`ungripped_start`]): both hands at the grip points with the
    /// fingers still open, from the close; both in the corridor behind the ends, from the
    /// approach (the fingers opening on the way); anywhere else from the reach. An operator
    /// whose hands are already around the sponge closes them — it does not back off and come
    /// again (session 30: backing off from there taught the policy to stall where the
    /// demonstrations close).
    #[allow(clippy::too_many_arguments)]
    pub fn take_over(
        intent: GripIntent,
        sponge_m: Vector3<f64>,
        gripped: bool,
        seed: u64,
        params: BimanualParams,
        inertia: &[f64],
        force_gain: f64,
        t_s: f64,
        leader_angle: &[f64],
        follower_angle: &[f64],
    ) -> Result<Self, String> {
        let n = 2 * ARM_JOINTS;
        if leader_angle.len() < n || follower_angle.len() < n {
            return Err(format!(
                "operator: {} leader and {} follower angles given, the two ALPHA-α arms have {n}",
                leader_angle.len(),
                follower_angle.len()
            ));
        }
        let arm_q = |angle: &[f64], arm: usize| -> [f64; REVOLUTE_JOINTS] {
            std::array::from_fn(|j| angle[arm * ARM_JOINTS + j])
        };
        let layout = SpongeLayout {
            centre_m: [sponge_m.x, sponge_m.y],
        };
        let held = if gripped {
            let lifted = Vector3::new(0.0, 0.0, sponge_m.z - SPONGE_REST_Z_M);
            [0, 1].map(|arm| {
                let own = to_base_frame(arm, &(layout.grip_point_m(arm) + lifted));
                own - alpha::grip_centre_m(&arm_q(follower_angle, arm))
            })
        } else {
            [Vector3::zeros(); 2]
        };
        let mut op = Self::plan(intent, &layout, held, seed, params, inertia, force_gain)?;
        let first = if gripped {
            SpongePhase::Close
        } else {
            let grasp = phase_position(&op.waypoints, SpongePhase::Approach, "approach")?;
            let grasp_q = op.waypoints[grasp].1;
            ungripped_start(
                [0, 1].map(|arm| {
                    alpha::grip_centre_m(&arm_q(follower_angle, arm))
                        - alpha::grip_centre_m(&grasp_q[arm])
                }),
                [0, 1].map(|arm| follower_angle[arm * ARM_JOINTS + 6]),
            )
        };
        op.phase_index = phase_position(&op.waypoints, first, first.name())?;
        op.phase_start_s = t_s;
        op.from = [0, 1].map(|arm| arm_q(leader_angle, arm));
        if gripped {
            // The close holds the sponge where it is, both hands squeezing at once.
            op.waypoints[op.phase_index].1 = [0, 1].map(|arm| arm_q(follower_angle, arm));
            op.squeeze = [Squeeze::felt_since(t_s - SQUEEZE_RAMP_S); 2];
        }
        Ok(op)
    }

    /// The script for a layout, each hand's targets from the lift on shifted by `held` (where
    /// the sponge sits in that hand's grip, in its arm's base frame; zero for the operator's
    /// own grasp).
    fn plan(
        intent: GripIntent,
        layout: &SpongeLayout,
        held: [Vector3<f64>; 2],
        seed: u64,
        params: BimanualParams,
        inertia: &[f64],
        force_gain: f64,
    ) -> Result<Self, String> {
        if inertia.len() < ARM_JOINTS {
            return Err(format!(
                "operator: {} nominal inertias given, an ALPHA-α arm has {ARM_JOINTS} joints",
                inertia.len()
            ));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0B1_3A7E);
        let (lo, hi) = match intent {
            GripIntent::Soft => params.hand.soft_grip_nm,
            GripIntent::Strong => params.hand.strong_grip_nm,
        };
        let base_grip = rng.random_range(lo..hi);
        let grip_nm = [0, 1].map(|_| (base_grip * rng.random_range(0.96..1.04)).clamp(lo, hi));
        let w = params.hand.hand_bandwidth_rad_s;
        let kf = force_gain.max(1e-3);
        let wj = |j: usize| w * WRIST_BANDWIDTH_FACTOR[j];
        let stiffness = std::array::from_fn(|j| wj(j) * wj(j) * 2.0 * inertia[j] / kf);
        let damping = std::array::from_fn(|j| {
            2.0 * params.hand.hand_damping_ratio * wj(j) * 2.0 * inertia[j] / kf
        });
        let gw = 2.0 * w;
        let gripper_k = gw * gw * 2.0 * inertia[6] / kf;
        let gripper_d = 2.0 * gw * 2.0 * inertia[6] / kf;
        let twist = rng.random_range(params.twist_rad.0..params.twist_rad.1);

        let mut jitter = |m: f64| {
            Vector3::new(
                rng.random_range(-m..m),
                rng.random_range(-m..m),
                rng.random_range(-m..m) * 0.3,
            )
        };
        // Per phase: (grip-point offset in the arm's base frame, hand roll, duration).
        let forward = Vector3::x();
        let up = Vector3::z();
        let plan: Vec<(SpongePhase, [Vector3<f64>; 2], f64, f64)> = vec![
            (
                SpongePhase::Reach,
                [0, 1].map(|_| -0.12 * forward + 0.08 * up + jitter(0.01)),
                0.0,
                1.3,
            ),
            (
                SpongePhase::PreGrasp,
                [0, 1].map(|_| -0.10 * forward + jitter(0.004)),
                0.0,
                0.9,
            ),
            (SpongePhase::Approach, [0.0 * forward; 2], 0.0, 0.9),
            (SpongePhase::Close, [0.0 * forward; 2], 0.0, 0.6),
            (SpongePhase::Lift, [0.0 * forward + 0.10 * up; 2], 0.0, 1.0),
            (
                SpongePhase::Twist,
                [0.0 * forward + 0.10 * up; 2],
                twist,
                1.0,
            ),
            (
                SpongePhase::Hold,
                [0.0 * forward + 0.10 * up; 2],
                twist,
                1.5,
            ),
        ];
        let mut waypoints = vec![(SpongePhase::Settle, [[0.0; REVOLUTE_JOINTS]; 2], 0.3)];
        // The lift jitters the same for both hands (one person lifting one sponge).
        let lift_jitter = jitter(0.004);
        for (phase, offsets, roll, duration) in plan {
            let mut q = [[0.0; REVOLUTE_JOINTS]; 2];
            for arm in 0..2 {
                let grip = to_base_frame(arm, &layout.grip_point_m(arm));
                let mut p = grip + offsets[arm];
                if phase >= SpongePhase::Lift {
                    p += Vector3::new(0.0, 0.0, lift_jitter.z) - held[arm];
                }
                q[arm] = alpha::inverse_kinematics_within_limits(
                    &p,
                    roll,
                    crate::operator::WAYPOINT_LIMIT_MARGIN_RAD,
                )
                .ok_or_else(|| {
                    format!(
                        "operator: waypoint {p:?} of arm {arm} for {phase:?} is out of reach \
                         within the joint limits"
                    )
                })?
                .0;
            }
            let scale = rng.random_range(0.88..1.12);
            waypoints.push((phase, q, duration * scale));
        }
        let tremor_phase = std::array::from_fn(|_| {
            std::array::from_fn(|_| rng.random_range(0.0..std::f64::consts::TAU))
        });
        let tremor_hz =
            std::array::from_fn(|_| std::array::from_fn(|_| rng.random_range(8.0..12.0)));
        Ok(Self {
            intent,
            grip_nm,
            grip_max_nm: hi,
            params,
            stiffness,
            damping,
            gripper_k,
            gripper_d,
            waypoints,
            phase_index: 0,
            phase_start_s: 0.0,
            from: [[0.0; REVOLUTE_JOINTS]; 2],
            tremor_phase,
            tremor_hz,
            stall_s: [0.0; 2],
            squeeze: [Squeeze::default(); 2],
            settled_angle: [None; 2],
            boost: [1.0; 2],
        })
    }

    /// The intended grip.
    pub fn intent(&self) -> GripIntent {
        self.intent
    }

    /// The grip torque each hand aims for in this episode [N·m] (left, right).
    pub fn grip_targets_nm(&self) -> [f64; 2] {
        self.grip_nm
    }

    /// Current phase.
    pub fn phase(&self) -> SpongePhase {
        self.waypoints
            .get(self.phase_index)
            .map_or(SpongePhase::Done, |w| w.0)
    }

    fn gripper_open(&self, angle: f64, velocity: f64) -> f64 {
        (self.gripper_k * (1.3 - angle) - self.gripper_d * velocity).clamp(-0.15, 0.15)
    }

    /// The squeeze of one hand this tick [N·m].
    fn squeeze(
        &mut self,
        arm: usize,
        t_s: f64,
        angle: f64,
        velocity: f64,
        phase: SpongePhase,
    ) -> f64 {
        let tremor = 1.0
            + self.params.hand.grip_tremor
                * (std::f64::consts::TAU * self.tremor_hz[arm][6] * t_s
                    + self.tremor_phase[arm][6])
                    .sin();
        if phase >= SpongePhase::Lift && self.settled_angle[arm].is_none() {
            self.settled_angle[arm] = Some(angle);
        }
        // Feeling the grip give while twisting: squeeze harder, up to the intent's ceiling.
        if phase >= SpongePhase::Twist
            && self.settled_angle[arm].is_some_and(|settled| angle < settled - GIVE_RAD)
        {
            self.boost[arm] = (self.boost[arm] + 0.5e-3).min(self.grip_max_nm / self.grip_nm[arm]);
        }
        let grip_nm = self.grip_nm[arm] * self.boost[arm] * tremor;
        self.squeeze[arm].torque_nm(t_s, angle - alpha::GRIPPER_OPEN_RAD, velocity, grip_nm)
    }
}

impl TeleopOperator for BimanualOperator {
    fn hand_torques(
        &mut self,
        t_s: f64,
        angle: &[f64],
        velocity: &[f64],
        dt_s: f64,
        out: &mut [f64],
    ) {
        let phase = self.phase();
        let (goal, duration) = self
            .waypoints
            .get(self.phase_index)
            .map_or((self.from, f64::INFINITY), |w| (w.1, w.2));
        let s = if duration.is_finite() {
            min_jerk((t_s - self.phase_start_s) / duration)
        } else {
            1.0
        };
        for (arm, goal) in goal.iter().enumerate() {
            let o = arm * ARM_JOINTS;
            for j in 0..REVOLUTE_JOINTS {
                let tremor = self.params.hand.tremor_rad
                    * (std::f64::consts::TAU * self.tremor_hz[arm][j] * t_s
                        + self.tremor_phase[arm][j])
                        .sin();
                let qd = self.from[arm][j] + s * (goal[j] - self.from[arm][j]) + tremor;
                out[o + j] =
                    self.stiffness[j] * (qd - angle[o + j]) - self.damping[j] * velocity[o + j];
            }
            let (ga, gv) = (angle[o + 6], velocity[o + 6]);
            out[o + 6] = if phase >= SpongePhase::Close {
                self.squeeze(arm, t_s, ga, gv, phase)
            } else {
                self.squeeze[arm].release();
                self.gripper_open(ga, gv)
            };
        }
        let elapsed = t_s - self.phase_start_s;
        let done = match phase {
            SpongePhase::Close => {
                for arm in 0..2 {
                    let o = arm * ARM_JOINTS;
                    let stalled = velocity[o + 6].abs() < 0.05
                        && angle[o + 6] > alpha::GRIPPER_OPEN_RAD + 1.5;
                    self.stall_s[arm] = if stalled {
                        self.stall_s[arm] + dt_s
                    } else {
                        0.0
                    };
                }
                elapsed >= duration && self.stall_s.iter().all(|s| *s > 0.25) || elapsed > 4.0
            }
            SpongePhase::Done => false,
            _ => elapsed >= duration,
        };
        if done {
            self.from = goal;
            self.phase_index += 1;
            self.phase_start_s = t_s;
        }
    }

    fn phase_name(&self) -> &'static str {
        self.phase().name()
    }

    fn free_motion(&self) -> bool {
        matches!(self.phase(), SpongePhase::Reach | SpongePhase::PreGrasp)
    }

    fn finished(&self) -> bool {
        self.phase() == SpongePhase::Done
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sponge_instructions_map_to_intent_and_errors_name_the_valid_forms() {
        assert_eq!(
            BimanualOperator::intent_from_instruction("softly twist the sponge"),
            Ok(GripIntent::Soft)
        );
        assert_eq!(
            BimanualOperator::intent_from_instruction("Strongly twist the sponge"),
            Ok(GripIntent::Strong)
        );
        let e = BimanualOperator::intent_from_instruction("twist the sponge").expect_err("no grip");
        assert!(
            e.contains("softly twist the sponge") && e.contains("strongly twist the sponge"),
            "{e}"
        );
    }

    #[test]
    fn plans_vary_per_seed_within_the_intent_range() {
        let inertia = alpha::NOMINAL_INERTIA_KG_M2;
        let p = BimanualParams::default();
        let plan = |intent, seed| {
            BimanualOperator::new(
                intent,
                &SpongeLayout::from_seed(seed),
                seed,
                p,
                &inertia,
                1.0,
            )
            .expect("plan")
        };
        let (a, b, s) = (
            plan(GripIntent::Soft, 1),
            plan(GripIntent::Soft, 2),
            plan(GripIntent::Strong, 1),
        );
        assert_ne!(a.grip_targets_nm(), b.grip_targets_nm());
        for g in a.grip_targets_nm() {
            assert!((p.hand.soft_grip_nm.0..=p.hand.soft_grip_nm.1).contains(&g));
        }
        for g in s.grip_targets_nm() {
            assert!((p.hand.strong_grip_nm.0..=p.hand.strong_grip_nm.1).contains(&g));
        }
        assert_eq!(a.phase(), SpongePhase::Settle);
        assert!(
            BimanualOperator::new(
                GripIntent::Soft,
                &SpongeLayout::from_seed(1),
                1,
                p,
                &[0.01; 3],
                1.0
            )
            .is_err()
        );
    }

    /// Both arms' grip-centre targets of a phase, in their base frames.
    fn waypoint_m(op: &BimanualOperator, phase: SpongePhase) -> [Vector3<f64>; 2] {
        let w = op.waypoints.iter().find(|w| w.0 == phase).expect("phase");
        w.1.map(|q| alpha::grip_centre_m(&q))
    }

    /// The strong operator of seed 4 taking over at 8 s, the leaders on `leader`.
    fn try_take_over(
        gripped: bool,
        sponge_m: Vector3<f64>,
        leader: &[f64],
        follower: &[f64],
    ) -> Result<BimanualOperator, String> {
        BimanualOperator::take_over(
            GripIntent::Strong,
            sponge_m,
            gripped,
            4,
            BimanualParams::default(),
            &alpha::NOMINAL_INERTIA_KG_M2,
            1.0,
            8.0,
            leader,
            follower,
        )
    }

    fn take_over(gripped: bool, sponge_m: Vector3<f64>, follower: &[f64]) -> BimanualOperator {
        try_take_over(gripped, sponge_m, follower, follower).expect("plan")
    }

    /// The strong operator's own script of seed 4 for `layout`.
    fn own_plan(layout: &SpongeLayout) -> BimanualOperator {
        BimanualOperator::new(
            GripIntent::Strong,
            layout,
            4,
            BimanualParams::default(),
            &alpha::NOMINAL_INERTIA_KG_M2,
            1.0,
        )
        .expect("plan")
    }

    /// Both arms' angles with each grip centre at `grip[arm]` (world), grippers at `gripper`.
    fn pose(grip: [Vector3<f64>; 2], gripper: f64) -> Vec<f64> {
        let mut q = vec![0.0; 2 * ARM_JOINTS];
        for arm in 0..2 {
            let p = to_base_frame(arm, &grip[arm]);
            let (a, _) = alpha::inverse_kinematics_within_limits(&p, 0.0, 0.0).expect("reachable");
            q[arm * ARM_JOINTS..arm * ARM_JOINTS + REVOLUTE_JOINTS].copy_from_slice(&a);
            q[arm * ARM_JOINTS + 6] = gripper;
        }
        q
    }

    #[test]
    fn a_takeover_with_the_sponge_gripped_closes_where_it_is_then_lifts_and_twists_it() {
        let layout = SpongeLayout::from_seed(4);
        let own = own_plan(&layout);
        // A policy's grasp of a sponge it lifted 4 cm: the left hand 1 cm nearer the middle
        // and 5 mm low, the right one on the operator's own grip point.
        let lifted = Vector3::new(0.0, 0.0, 0.04);
        let sponge_m =
            Vector3::new(layout.centre_m[0], layout.centre_m[1], SPONGE_REST_Z_M) + lifted;
        let own_grip = [0, 1].map(|arm| layout.grip_point_m(arm) + lifted);
        let grip = [own_grip[0] + Vector3::new(0.01, 0.0, -0.005), own_grip[1]];
        let follower = pose(grip, 3.3);
        let op = take_over(true, sponge_m, &follower);
        assert_eq!(op.phase(), SpongePhase::Close);
        assert_eq!(op.phase_start_s, 8.0);
        let held = |arm: usize| -> [f64; REVOLUTE_JOINTS] {
            std::array::from_fn(|j| follower[arm * ARM_JOINTS + j])
        };
        assert_eq!(
            op.from,
            [held(0), held(1)],
            "the script starts where the leaders are"
        );
        assert_eq!(
            op.waypoints[op.phase_index].1,
            [held(0), held(1)],
            "the close holds the sponge where it is, not back on the table"
        );
        // Each hand's targets from the lift on are shifted by where the sponge sits in its
        // grip, so the sponge goes where the operator's own grasp would take it.
        for phase in [SpongePhase::Lift, SpongePhase::Twist, SpongePhase::Hold] {
            let (mine, theirs) = (waypoint_m(&op, phase), waypoint_m(&own, phase));
            for arm in 0..2 {
                let offset = to_base_frame(arm, &own_grip[arm]) - to_base_frame(arm, &grip[arm]);
                let e = (mine[arm] + offset - theirs[arm]).norm();
                assert!(
                    e < 1e-3,
                    "{phase:?} arm {arm}: {e} m off the operator's own target"
                );
            }
        }
        // Both hands squeeze at once (no ramp from zero while the sponge hangs in the grips).
        let mut op = op;
        let (velocity, mut tau) = (vec![0.0; 2 * ARM_JOINTS], vec![0.0; 2 * ARM_JOINTS]);
        op.hand_torques(8.0, &follower, &velocity, 0.001, &mut tau);
        for (arm, grip_nm) in op.grip_targets_nm().into_iter().enumerate() {
            let t = tau[arm * ARM_JOINTS + 6];
            assert!(
                (t - grip_nm).abs() < 0.05 * grip_nm,
                "arm {arm}: {t} N·m against {grip_nm}"
            );
        }
    }

    #[test]
    fn a_takeover_with_the_sponge_not_gripped_reaches_for_it_where_it_lies() {
        let layout = SpongeLayout::from_seed(4);
        let sponge_m = Vector3::new(
            layout.centre_m[0] + 0.02,
            layout.centre_m[1] - 0.01,
            SPONGE_REST_Z_M,
        );
        let moved = SpongeLayout {
            centre_m: [sponge_m.x, sponge_m.y],
        };
        let grip = [0, 1].map(|arm| layout.grip_point_m(arm) + Vector3::new(0.0, 0.0, 0.05));
        let follower = pose(grip, 2.0);
        let op = take_over(false, sponge_m, &follower);
        assert_eq!(op.phase(), SpongePhase::Reach, "5 cm above the grip points");
        let theirs = own_plan(&moved);
        for phase in [SpongePhase::Approach, SpongePhase::Lift] {
            let (mine, theirs) = (waypoint_m(&op, phase), waypoint_m(&theirs, phase));
            for arm in 0..2 {
                let e = (mine[arm] - theirs[arm]).norm();
                assert!(
                    e < 1e-9,
                    "{phase:?} arm {arm}: {e} m off the re-centred plan"
                );
            }
        }
        // Hands already around the ends: the operator goes on from there.
        let at = [0, 1].map(|arm| moved.grip_point_m(arm));
        assert_eq!(
            take_over(false, sponge_m, &pose(at, 2.0)).phase(),
            SpongePhase::Close,
            "at the grip points with the fingers open"
        );
        assert_eq!(
            take_over(false, sponge_m, &pose(at, 3.0)).phase(),
            SpongePhase::Approach,
            "at the grip points, the fingers too far closed: open on the approach"
        );
        // 6 cm behind each end (the arms face each other along x, the left one from −x).
        let behind = [at[0] - 0.06 * Vector3::x(), at[1] + 0.06 * Vector3::x()];
        for arm in 0..2 {
            let d = to_base_frame(arm, &behind[arm]) - to_base_frame(arm, &at[arm]);
            assert!((d.x + 0.06).abs() < 1e-9, "arm {arm}: {d:?} is not behind");
        }
        assert_eq!(
            take_over(false, sponge_m, &pose(behind, 2.0)).phase(),
            SpongePhase::Approach,
            "in the corridor behind the ends"
        );
        let beside = [behind[0] + 0.05 * Vector3::y(), behind[1]];
        assert_eq!(
            take_over(false, sponge_m, &pose(beside, 2.0)).phase(),
            SpongePhase::Reach,
            "one hand off the corridor"
        );
        let e = try_take_over(false, sponge_m, &follower[..7], &follower)
            .expect_err("one arm's angles");
        assert!(e.contains("14"), "{e}");
        let far = Vector3::new(0.0, 0.6, SPONGE_REST_Z_M);
        let e = try_take_over(false, far, &follower, &follower).expect_err("out of reach");
        assert!(e.contains("out of reach"), "{e}");
    }
}
