//! OpenManipulator-X geometry, mass model and kinematics.
//!
//! Joint origins follow the ROBOTIS URDF (`open_manipulator_x.urdf.xacro`): with all angles zero
//! the upper arm points up and slightly forward, the forearm and the gripper point forward
//! (+x). Joint1 turns about +z; joints 2–4 pitch about +y (positive = forward/down). Masses are
//! the published per-link masses; inertias are rod approximations about each link's centre of
//! mass. The same numbers build the simulated arm (`world`) and the controller's identified
//! gravity model (`gravity_torque_nm`), as they would after a real identification.
//!
//! Joint5 is the gripper motor. Its shaft angle θ5 moves both fingers symmetrically through a
//! linear transmission: the finger gap is `GRIPPER_GAP_OPEN_M − GRIPPER_GAP_PER_RAD_M·(θ5 −
//! GRIPPER_OPEN_RAD)`, so a motor torque τ5 pushes each finger with `τ5 / GRIPPER_GAP_PER_RAD_M`.

use nalgebra::{Rotation3, Vector3};

use crate::kinematics::PlanarArm;
use bilat_schemas::robot::RobotSpec;

/// Joint1 origin in the robot base frame [m] (base on the table top).
pub const J1_M: [f64; 3] = [0.0, 0.0, 0.017];
/// Joint2 origin at zero angles [m].
pub const J2_M: [f64; 3] = [0.012, 0.0, 0.0765];
/// Joint2 → joint3 offset [m] (URDF: 0.024 forward, 0.128 up).
pub const UPPER_ARM_M: [f64; 2] = [0.024, 0.128];
/// Joint3 → joint4 length [m] (forward at zero).
pub const FOREARM_M: f64 = 0.124;
/// Joint4 → grip centre between the fingertips [m].
pub const HAND_M: f64 = 0.126;

/// Link masses [kg]: turntable, upper arm, forearm, wrist + gripper body, one finger.
pub const LINK_MASS_KG: [f64; 5] = [0.098, 0.139, 0.133, 0.143, 0.010];
/// Reflected rotor inertia of each arm motor (XM430-W350, 353.5:1) [kg·m²].
pub const ARM_ARMATURE_KG_M2: f64 = 0.01;
/// Effective inertia of the gripper motor at its shaft, fingers included [kg·m²].
pub const GRIPPER_INERTIA_KG_M2: f64 = 5.0e-4;
/// Viscous friction of every joint, modelled in the plant and in the RFOB [N·m·s/rad].
pub const VISCOUS_FRICTION_NM_S: f64 = 0.005;

/// Joint5 angle at which the fingers are fully open [rad].
pub const GRIPPER_OPEN_RAD: f64 = 1.0;
/// Finger gap at `GRIPPER_OPEN_RAD` [m] (published stroke: 20–75 mm).
pub const GRIPPER_GAP_OPEN_M: f64 = 0.075;
/// Gap closed per radian of Joint5 [m/rad].
pub const GRIPPER_GAP_PER_RAD_M: f64 = 0.0134;

/// Finger gap [m] for a Joint5 angle [rad].
pub fn gripper_gap_m(angle_rad: f64) -> f64 {
    GRIPPER_GAP_OPEN_M - GRIPPER_GAP_PER_RAD_M * (angle_rad - GRIPPER_OPEN_RAD)
}

/// Joint5 angle [rad] for a finger gap [m].
pub fn gripper_angle_rad(gap_m: f64) -> f64 {
    GRIPPER_OPEN_RAD + (GRIPPER_GAP_OPEN_M - gap_m) / GRIPPER_GAP_PER_RAD_M
}

/// Travel of one finger from fully open [m] for a Joint5 angle.
pub fn finger_travel_m(angle_rad: f64) -> f64 {
    0.5 * (GRIPPER_GAP_OPEN_M - gripper_gap_m(angle_rad))
}

/// Nominal inertia of each joint seen by the controller [kg·m²] (armature + the arm at a
/// typical working pose; the DOB absorbs the configuration-dependent remainder).
pub const NOMINAL_INERTIA_KG_M2: [f64; 5] = [0.022, 0.022, 0.014, 0.011, GRIPPER_INERTIA_KG_M2];

/// Positions of the joint origins and link centres of mass in the base frame for given
/// angles of joints 1–4: `(joints[0..4], coms[0..4])`.
pub fn forward_kinematics(q: &[f64; 4]) -> ([Vector3<f64>; 5], [Vector3<f64>; 4]) {
    let yaw = Rotation3::from_axis_angle(&Vector3::z_axis(), q[0]);
    // Pitch angles accumulate along the chain (all about the turned +y axis).
    let p2 = q[1];
    let p3 = q[1] + q[2];
    let p4 = q[1] + q[2] + q[3];
    let pitch = |a: f64, v: Vector3<f64>| Rotation3::from_axis_angle(&Vector3::y_axis(), a) * v;
    let j1 = Vector3::from(J1_M);
    let j2 = yaw * Vector3::from(J2_M);
    let j3 = j2 + yaw * pitch(p2, Vector3::new(UPPER_ARM_M[0], 0.0, UPPER_ARM_M[1]));
    let j4 = j3 + yaw * pitch(p3, Vector3::new(FOREARM_M, 0.0, 0.0));
    let ee = j4 + yaw * pitch(p4, Vector3::new(HAND_M, 0.0, 0.0));
    let coms = [
        j1 + Vector3::new(0.0, 0.0, 0.03),
        0.5 * (j2 + j3),
        0.5 * (j3 + j4),
        j4 + yaw * pitch(p4, Vector3::new(0.06, 0.0, 0.0)),
    ];
    ([j1, j2, j3, j4, ee], coms)
}

/// Grip centre position [m] in the base frame.
pub fn grip_centre_m(q: &[f64; 4]) -> Vector3<f64> {
    forward_kinematics(q).0[4]
}

/// Identified gravity torque on joints 1–4 [N·m] (what the motors must supply to hold the arm
/// still), fingers included in the wrist body. Joint5 (horizontal finger travel) has none.
pub fn gravity_torque_nm(q: &[f64; 4], gravity_m_s2: f64) -> [f64; 4] {
    let (joints, coms) = forward_kinematics(q);
    let yaw = Rotation3::from_axis_angle(&Vector3::z_axis(), q[0]);
    let pitch_axis = yaw * Vector3::y();
    let masses = [
        LINK_MASS_KG[0],
        LINK_MASS_KG[1],
        LINK_MASS_KG[2],
        LINK_MASS_KG[3] + 2.0 * LINK_MASS_KG[4],
    ];
    let weight = |m: f64| Vector3::new(0.0, 0.0, -m * gravity_m_s2);
    let mut tau = [0.0; 4];
    for j in 1..4 {
        let mut t = 0.0;
        for link in j..4 {
            // Torque of the weight about the joint axis; the motor holds it with the opposite.
            t -= (coms[link] - joints[j])
                .cross(&weight(masses[link]))
                .dot(&pitch_axis);
        }
        tau[j] = t;
    }
    tau
}

/// The arm as a planar chain (joint origins of the ROBOTIS URDF).
pub const PLANAR: PlanarArm = PlanarArm {
    shoulder_m: J2_M,
    upper_arm_m: UPPER_ARM_M,
    forearm_m: FOREARM_M,
    hand_m: HAND_M,
};

/// Inverse kinematics for a grip centre position [m] (base frame) with the gripper pitched down
/// by `pitch_down_rad` (0 = horizontal). Elbow-up solution; `None` when out of reach.
pub fn inverse_kinematics(target_m: &Vector3<f64>, pitch_down_rad: f64) -> Option<[f64; 4]> {
    PLANAR.inverse(target_m, pitch_down_rad)
}

/// [`PlanarArm::inverse_within_limits`] with the limits of [`RobotSpec::open_manipulator_x`]
/// narrowed by `margin_rad`: the grip centre reached with the hand as level as the joint
/// limits allow. Returns the angles and the pitch down.
pub fn inverse_kinematics_within_limits(
    target_m: &Vector3<f64>,
    margin_rad: f64,
) -> Option<([f64; 4], f64)> {
    let spec = RobotSpec::open_manipulator_x();
    let j = &spec.arms[0].joints;
    let limits =
        std::array::from_fn(|k| (j[k].lower_rad + margin_rad, j[k].upper_rad - margin_rad));
    PLANAR.inverse_within_limits(target_m, &limits)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ik_inverts_fk() {
        for &(x, y, z, p) in &[
            (0.25, 0.1, 0.04, 0.0),
            (0.2, -0.12, 0.13, 0.2),
            (0.28, 0.0, 0.1, 0.0),
        ] {
            let t = Vector3::new(x, y, z);
            let q = inverse_kinematics(&t, p).expect("reachable");
            let e = grip_centre_m(&q);
            assert!((e - t).norm() < 1e-9, "{t:?} -> {q:?} -> {e:?}");
        }
        assert!(inverse_kinematics(&Vector3::new(1.0, 0.0, 0.0), 0.0).is_none());
    }

    #[test]
    fn ik_within_limits_tilts_the_hand_only_where_a_level_one_hits_a_stop() {
        let spec = RobotSpec::open_manipulator_x();
        // Reachable level: pitch 0, the plain solution.
        let far = Vector3::new(0.237, 0.0, 0.045);
        let (q, pitch) = inverse_kinematics_within_limits(&far, 0.1).expect("reachable");
        assert_eq!(pitch, 0.0);
        assert_eq!(Some(q), inverse_kinematics(&far, 0.0));
        // Low and close: level needs joint4 below its limit (−1.79 rad); tilted it does not.
        let near = Vector3::new(0.15, 0.05, 0.045);
        let level = inverse_kinematics(&near, 0.0).expect("reachable level");
        assert!(level[3] < spec.arms[0].joints[3].lower_rad, "{level:?}");
        let (q, pitch) = inverse_kinematics_within_limits(&near, 0.1).expect("reachable tilted");
        assert!(pitch > 0.3 && pitch < 1.2, "pitch {pitch}");
        for (a, j) in q.iter().zip(&spec.arms[0].joints) {
            assert!(*a >= j.lower_rad + 0.1 && *a <= j.upper_rad - 0.1, "{q:?}");
        }
        assert!((grip_centre_m(&q) - near).norm() < 1e-9);
        // The smallest such pitch: one step less violates a limit.
        let less = inverse_kinematics(&near, pitch - crate::kinematics::PITCH_STEP_RAD)
            .expect("reachable");
        assert!(
            less.iter()
                .zip(&spec.arms[0].joints)
                .any(|(a, j)| *a < j.lower_rad + 0.1 || *a > j.upper_rad - 0.1)
        );
        assert!(inverse_kinematics_within_limits(&Vector3::new(1.0, 0.0, 0.0), 0.1).is_none());
    }

    #[test]
    fn zero_pose_matches_urdf_offsets() {
        let (j, _) = forward_kinematics(&[0.0; 4]);
        assert!(
            (j[4] - Vector3::new(0.012 + 0.024 + 0.124 + 0.126, 0.0, 0.0765 + 0.128)).norm()
                < 1e-12
        );
    }

    #[test]
    fn gravity_torque_matches_hand_computation_for_horizontal_forearm() {
        // Zero pose: upper arm nearly vertical, forearm + hand horizontal forward.
        let tau = gravity_torque_nm(&[0.0; 4], 9.81);
        let m_wrist = LINK_MASS_KG[3] + 2.0 * LINK_MASS_KG[4];
        // Joint4 holds the wrist body whose COM is 0.06 m forward: m g 0.06, and a forward
        // weight about +y pitches the arm down (positive), so the motor torque is negative.
        assert!((tau[3] + m_wrist * 9.81 * 0.06).abs() < 1e-9, "{tau:?}");
        assert!(tau[1] < 0.0 && tau[2] < 0.0);
        assert_eq!(tau[0], 0.0);
    }

    #[test]
    fn gripper_mapping_round_trips() {
        assert!((gripper_gap_m(GRIPPER_OPEN_RAD) - 0.075).abs() < 1e-12);
        assert!((gripper_angle_rad(gripper_gap_m(2.6)) - 2.6).abs() < 1e-12);
        assert!((gripper_gap_m(5.1) - 0.02).abs() < 1e-3);
    }
}
