//! ALPHA-α arm geometry, mass model and kinematics (one arm, in its base frame: x forward,
//! z up).
//!
//! The published facts are the structure: 6 revolute joints + a gripper motor per arm, motors
//! in torque mode at 1000 Hz. **Lengths, masses and inertias here are guessed** (an arm of
//! roughly 0.55 m reach built from DYNAMIXEL-class motors) and are used consistently by the
//! simulated arm (`sponge`) and the controller's identified gravity model
//! ([`gravity_torque_nm`]), as they would be after a real identification.
//!
//! Joints at zero angles: joint1 yaw about +z; joint2 (shoulder) and joint3 (elbow) pitch
//! about +y (positive = forward/down) with the upper arm pointing up and the forearm forward;
//! joint4 rolls the forearm about its length (+x); joint5 pitches the wrist (+y); joint6 rolls
//! the hand about the approach axis (+x) through the grip centre, so turning joint6 twists what
//! the fingers hold. Joint7 is the gripper motor: its shaft angle moves both fingers
//! symmetrically, gap = `GRIPPER_GAP_OPEN_M − GRIPPER_GAP_PER_RAD_M·(θ7 − GRIPPER_OPEN_RAD)`.
//! With joint4 = 0 the arm is the planar chain [`PLANAR`] plus the hand roll joint6.

use nalgebra::Vector3;

use crate::kinematics::{ChainLink, PlanarArm, chain_gravity_torque};
use bilat_schemas::robot::RobotSpec;

/// Joints per arm (6 revolute + gripper motor).
pub const ARM_JOINTS: usize = 7;
/// Revolute joints per arm.
pub const REVOLUTE_JOINTS: usize = 6;

/// Height of joint1 above the table [m] (guessed).
pub const BASE_HEIGHT_M: f64 = 0.03;
/// Joint2 (shoulder) above joint1 [m] (guessed).
pub const SHOULDER_HEIGHT_M: f64 = 0.09;
/// Upper arm, joint2 → joint3, up at zero [m] (guessed).
pub const UPPER_ARM_M: f64 = 0.20;
/// Joint3 → joint4 (forearm roll), forward [m] (guessed).
pub const FOREARM_A_M: f64 = 0.10;
/// Joint4 → joint5 (wrist pitch), forward [m] (guessed).
pub const FOREARM_B_M: f64 = 0.10;
/// Joint5 → joint6 (hand roll), forward [m] (guessed).
pub const WRIST_M: f64 = 0.05;
/// Joint6 → grip centre between the fingertips, forward [m] (guessed).
pub const HAND_M: f64 = 0.09;

/// Link masses [kg] (guessed): turntable, upper arm, forearm (two parts), wrist, hand with
/// the gripper body; one finger.
pub const LINK_MASS_KG: [f64; 6] = [0.30, 0.35, 0.20, 0.20, 0.12, 0.25];
/// Mass of one finger [kg].
pub const FINGER_MASS_KG: f64 = 0.02;
/// Link centres of mass relative to their joint, in the link frame [m].
pub const LINK_COM_M: [[f64; 3]; 6] = [
    [0.0, 0.0, 0.05],
    [0.0, 0.0, 0.10],
    [0.05, 0.0, 0.0],
    [0.05, 0.0, 0.0],
    [0.025, 0.0, 0.0],
    [0.04, 0.0, 0.0],
];
/// Reflected rotor inertia of each joint's motor [kg·m²] (guessed: larger motors on 1–3).
pub const ARMATURE_KG_M2: [f64; 6] = [0.02, 0.02, 0.02, 0.01, 0.01, 0.01];
/// Effective inertia of the gripper motor at its shaft, fingers included [kg·m²].
pub const GRIPPER_INERTIA_KG_M2: f64 = 5.0e-4;
/// Viscous friction of every joint, modelled in the plant and in the RFOB [N·m·s/rad].
pub const VISCOUS_FRICTION_NM_S: f64 = 0.005;

/// Joint7 angle at which the fingers are fully open [rad].
pub const GRIPPER_OPEN_RAD: f64 = 1.0;
/// Finger gap at `GRIPPER_OPEN_RAD` [m] (guessed stroke: 100 mm open).
pub const GRIPPER_GAP_OPEN_M: f64 = 0.10;
/// Gap closed per radian of joint7 [m/rad] (guessed).
pub const GRIPPER_GAP_PER_RAD_M: f64 = 0.02;
/// Joint7 angle at the closed stop [rad] (the spec's upper limit).
pub const GRIPPER_CLOSED_RAD: f64 = 4.5;

/// Finger gap [m] for a joint7 angle [rad].
pub fn gripper_gap_m(angle_rad: f64) -> f64 {
    GRIPPER_GAP_OPEN_M - GRIPPER_GAP_PER_RAD_M * (angle_rad - GRIPPER_OPEN_RAD)
}

/// Joint7 angle [rad] for a finger gap [m].
pub fn gripper_angle_rad(gap_m: f64) -> f64 {
    GRIPPER_OPEN_RAD + (GRIPPER_GAP_OPEN_M - gap_m) / GRIPPER_GAP_PER_RAD_M
}

/// Nominal inertia of each joint seen by the controller [kg·m²] (armature + the arm at a
/// typical working pose; the DOB absorbs the configuration-dependent remainder).
pub const NOMINAL_INERTIA_KG_M2: [f64; ARM_JOINTS] = [
    0.045,
    0.06,
    0.035,
    0.011,
    0.014,
    0.011,
    GRIPPER_INERTIA_KG_M2,
];

/// The arm with joints 4 and 6 at zero, as a planar chain (grip centre at the hand's end).
pub const PLANAR: PlanarArm = PlanarArm {
    shoulder_m: [0.0, 0.0, BASE_HEIGHT_M + SHOULDER_HEIGHT_M],
    upper_arm_m: [0.0, UPPER_ARM_M],
    forearm_m: FOREARM_A_M + FOREARM_B_M,
    hand_m: WRIST_M + HAND_M,
};

/// Joint origins relative to the previous joint at zero angles [m] (joint1 from the base).
pub const JOINT_OFFSETS_M: [[f64; 3]; 6] = [
    [0.0, 0.0, BASE_HEIGHT_M],
    [0.0, 0.0, SHOULDER_HEIGHT_M],
    [0.0, 0.0, UPPER_ARM_M],
    [FOREARM_A_M, 0.0, 0.0],
    [FOREARM_B_M, 0.0, 0.0],
    [WRIST_M, 0.0, 0.0],
];
/// Joint axes in the parent frame.
pub const JOINT_AXES: [[f64; 3]; 6] = [
    [0.0, 0.0, 1.0],
    [0.0, 1.0, 0.0],
    [0.0, 1.0, 0.0],
    [1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [1.0, 0.0, 0.0],
];

/// The chain for gravity: the hand link carries both fingers (at the grip centre).
fn chain() -> [ChainLink; 6] {
    std::array::from_fn(|k| {
        let (mut mass, mut com) = (LINK_MASS_KG[k], LINK_COM_M[k]);
        if k == 5 {
            let fingers = 2.0 * FINGER_MASS_KG;
            com[0] = (mass * com[0] + fingers * HAND_M) / (mass + fingers);
            mass += fingers;
        }
        ChainLink {
            axis: JOINT_AXES[k],
            offset_m: JOINT_OFFSETS_M[k],
            mass_kg: mass,
            com_m: com,
        }
    })
}

/// Identified gravity torque on joints 1–6 [N·m] (what the motors must supply to hold the
/// arm still); the gripper motor (joint7, horizontal finger travel) has none.
pub fn gravity_torque_nm(q: &[f64], gravity_m_s2: f64, out: &mut [f64]) {
    chain_gravity_torque(&chain(), &q[..REVOLUTE_JOINTS], gravity_m_s2, out);
}

/// Joint angles 1–6 for a grip centre [m] (base frame) with the hand horizontal-pitched down
/// by `pitch_down_rad`, the forearm roll at zero and the hand rolled by `roll_rad`.
pub fn inverse_kinematics(
    target_m: &Vector3<f64>,
    pitch_down_rad: f64,
    roll_rad: f64,
) -> Option<[f64; REVOLUTE_JOINTS]> {
    let q = PLANAR.inverse(target_m, pitch_down_rad)?;
    Some([q[0], q[1], q[2], 0.0, q[3], roll_rad])
}

/// [`inverse_kinematics`] with the hand as level as the joint limits of
/// [`RobotSpec::alpha_alpha`] (narrowed by `margin_rad`) allow: the smallest pitch down that
/// keeps the yaw, shoulder, elbow and wrist pitch (joints 1, 2, 3, 5) inside them. Returns the
/// angles and the pitch; `None` when no pitch does.
pub fn inverse_kinematics_within_limits(
    target_m: &Vector3<f64>,
    roll_rad: f64,
    margin_rad: f64,
) -> Option<([f64; REVOLUTE_JOINTS], f64)> {
    let spec = RobotSpec::alpha_alpha();
    let j = &spec.arms[0].joints;
    let limits = [0, 1, 2, 4].map(|k| (j[k].lower_rad + margin_rad, j[k].upper_rad - margin_rad));
    let (q, pitch) = PLANAR.inverse_within_limits(target_m, &limits)?;
    Some(([q[0], q[1], q[2], 0.0, q[3], roll_rad], pitch))
}

/// Grip centre [m] in the base frame for joint angles 1–6.
pub fn grip_centre_m(q: &[f64]) -> Vector3<f64> {
    let mut links = chain();
    // A massless marker at the grip centre: the com of a seventh link.
    links[5].com_m = [HAND_M, 0.0, 0.0];
    let (_, _, coms) = crate::kinematics::chain_forward(&links, &q[..REVOLUTE_JOINTS]);
    coms[5]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ik_inverts_fk_with_roll() {
        for &(x, y, z, p, roll) in &[
            (0.30, 0.0, 0.022, 0.0, 0.0),
            (0.30, 0.01, 0.12, 0.0, 0.5),
            (0.26, -0.04, 0.08, 0.2, -0.4),
        ] {
            let t = Vector3::new(x, y, z);
            let q = inverse_kinematics(&t, p, roll).expect("reachable");
            let e = grip_centre_m(&q);
            assert!((e - t).norm() < 1e-9, "{t:?} -> {q:?} -> {e:?}");
        }
        assert!(inverse_kinematics(&Vector3::new(1.0, 0.0, 0.0), 0.0, 0.0).is_none());
    }

    #[test]
    fn gravity_at_zero_pose_by_hand() {
        let mut tau = [0.0; 6];
        gravity_torque_nm(&[0.0; 7], 9.81, &mut tau);
        // Joint5 holds the wrist link (com 0.025 forward) and the hand + fingers beyond joint6.
        let hand = LINK_MASS_KG[5] + 2.0 * FINGER_MASS_KG;
        let hand_x = (LINK_MASS_KG[5] * 0.04 + 2.0 * FINGER_MASS_KG * HAND_M) / hand;
        let expected5 = -9.81 * (LINK_MASS_KG[4] * 0.025 + hand * (WRIST_M + hand_x));
        assert!((tau[4] - expected5).abs() < 1e-9, "{tau:?}");
        // Yaw and the two roll joints carry no gravity with symmetric links.
        assert!(tau[0].abs() < 1e-12 && tau[3].abs() < 1e-12 && tau[5].abs() < 1e-12);
        assert!(tau[1] < 0.0 && tau[2] < 0.0);
    }

    #[test]
    fn gripper_mapping_round_trips() {
        assert!((gripper_gap_m(GRIPPER_OPEN_RAD) - GRIPPER_GAP_OPEN_M).abs() < 1e-12);
        assert!((gripper_angle_rad(gripper_gap_m(3.2)) - 3.2).abs() < 1e-12);
    }
}
