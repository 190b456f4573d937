//! Kinematics shared by the arms: the planar yaw + three-pitch chain both the
//! OpenManipulator-X and an ALPHA-α arm (with its roll joints at zero) reduce to, and gravity
//! torques of a serial chain of revolute joints.

use nalgebra::{Rotation3, Unit, Vector3};

/// A yaw joint at the base followed by three pitch joints (shoulder, elbow, wrist) in one
/// vertical plane: the arm geometry at zero angles.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanarArm {
    /// Shoulder (first pitch joint) position in the base frame at zero yaw [m].
    pub shoulder_m: [f64; 3],
    /// Shoulder → elbow offset at zero angles (forward, up) [m].
    pub upper_arm_m: [f64; 2],
    /// Elbow → wrist length, forward at zero [m].
    pub forearm_m: f64,
    /// Wrist → grip centre length, forward at zero [m].
    pub hand_m: f64,
}

/// Pitch steps searched by [`PlanarArm::inverse_within_limits`] [rad].
pub const PITCH_STEP_RAD: f64 = 0.01;

impl PlanarArm {
    /// Inverse kinematics for a grip centre position [m] (base frame) with the hand pitched
    /// down by `pitch_down_rad` (0 = horizontal): `[yaw, shoulder, elbow, wrist]`, elbow up.
    /// `None` when out of reach.
    pub fn inverse(&self, target_m: &Vector3<f64>, pitch_down_rad: f64) -> Option<[f64; 4]> {
        let yaw = target_m.y.atan2(target_m.x);
        let r = target_m.x.hypot(target_m.y);
        // Wrist position in the arm plane, relative to the shoulder.
        let r4 = r - self.hand_m * pitch_down_rad.cos() - self.shoulder_m[0];
        let z4 = target_m.z + self.hand_m * pitch_down_rad.sin() - self.shoulder_m[2];
        let l1 = self.upper_arm_m[0].hypot(self.upper_arm_m[1]);
        let l2 = self.forearm_m;
        let d2 = r4 * r4 + z4 * z4;
        let c = (d2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2);
        if !(-1.0..=1.0).contains(&c) {
            return None;
        }
        let delta = -c.acos();
        let elev2 = z4.atan2(r4) - (l2 * delta.sin()).atan2(l1 + l2 * delta.cos());
        let elev2_zero = self.upper_arm_m[1].atan2(self.upper_arm_m[0]);
        let q2 = elev2_zero - elev2;
        let q3 = -(elev2 + delta) - q2;
        let q4 = pitch_down_rad - q2 - q3;
        Some([yaw, q2, q3, q4])
    }

    /// Inverse kinematics with the hand as level as `limits` allow: the smallest pitch down
    /// (0 to π/2, in [`PITCH_STEP_RAD`] steps) whose solution keeps `[yaw, shoulder, elbow,
    /// wrist]` within `limits` (`(lower, upper)` per joint [rad]). Returns the angles and the
    /// pitch; `None` when no pitch does (out of reach, or reachable only past a limit).
    ///
    /// A level hand low and close to the base needs the elbow and the wrist folded past their
    /// stops; a teleoperator there tilts the hand instead of pushing the arm into them.
    pub fn inverse_within_limits(
        &self,
        target_m: &Vector3<f64>,
        limits: &[(f64, f64); 4],
    ) -> Option<([f64; 4], f64)> {
        let steps = (std::f64::consts::FRAC_PI_2 / PITCH_STEP_RAD).floor() as usize;
        (0..=steps).find_map(|i| {
            let pitch = i as f64 * PITCH_STEP_RAD;
            let q = self.inverse(target_m, pitch)?;
            q.iter()
                .zip(limits)
                .all(|(a, (lo, hi))| (lo..=hi).contains(&a))
                .then_some((q, pitch))
        })
    }

    /// Grip centre [m] in the base frame for `[yaw, shoulder, elbow, wrist]`.
    pub fn grip_centre(&self, q: &[f64; 4]) -> Vector3<f64> {
        let yaw = Rotation3::from_axis_angle(&Vector3::z_axis(), q[0]);
        let pitch = |a: f64, v: Vector3<f64>| Rotation3::from_axis_angle(&Vector3::y_axis(), a) * v;
        let j2 = yaw * Vector3::from(self.shoulder_m);
        let j3 = j2
            + yaw
                * pitch(
                    q[1],
                    Vector3::new(self.upper_arm_m[0], 0.0, self.upper_arm_m[1]),
                );
        let j4 = j3 + yaw * pitch(q[1] + q[2], Vector3::new(self.forearm_m, 0.0, 0.0));
        j4 + yaw * pitch(q[1] + q[2] + q[3], Vector3::new(self.hand_m, 0.0, 0.0))
    }
}

/// One link of a serial chain of revolute joints, described at zero angles in the base frame
/// orientation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChainLink {
    /// Joint axis (unit) in the parent frame.
    pub axis: [f64; 3],
    /// Joint origin relative to the previous joint's origin, in the parent frame [m].
    pub offset_m: [f64; 3],
    /// Mass of the link that this joint moves [kg].
    pub mass_kg: f64,
    /// Its centre of mass relative to the joint origin, in the link frame [m].
    pub com_m: [f64; 3],
}

/// Per-joint points or directions of a chain, base frame.
pub type ChainVectors = Vec<Vector3<f64>>;

/// Joint origins [m], world-frame axes and link centres of mass [m] of a chain (base frame).
pub fn chain_forward(links: &[ChainLink], q: &[f64]) -> (ChainVectors, ChainVectors, ChainVectors) {
    let mut rot = Rotation3::identity();
    let mut origin = Vector3::zeros();
    let (mut origins, mut axes, mut coms) = (Vec::new(), Vec::new(), Vec::new());
    for (l, &qi) in links.iter().zip(q) {
        origin += rot * Vector3::from(l.offset_m);
        let axis = Unit::new_normalize(Vector3::from(l.axis));
        let world_axis = rot * axis.into_inner();
        rot *= Rotation3::from_axis_angle(&axis, qi);
        origins.push(origin);
        axes.push(world_axis);
        coms.push(origin + rot * Vector3::from(l.com_m));
    }
    (origins, axes, coms)
}

/// Most links [`chain_gravity_torque`] handles (it works on the stack).
pub const MAX_CHAIN_LINKS: usize = 8;

/// Gravity torque of a chain [N·m]: what each motor must supply to hold the chain still
/// (gravity along −z), written into `out` (one entry per link, at most [`MAX_CHAIN_LINKS`]).
/// Allocation-free: it runs in the control loop every tick.
pub fn chain_gravity_torque(links: &[ChainLink], q: &[f64], gravity_m_s2: f64, out: &mut [f64]) {
    let n = links.len().min(q.len()).min(MAX_CHAIN_LINKS);
    let mut origins = [Vector3::zeros(); MAX_CHAIN_LINKS];
    let mut axes = [Vector3::zeros(); MAX_CHAIN_LINKS];
    let mut coms = [Vector3::zeros(); MAX_CHAIN_LINKS];
    let mut rot = Rotation3::identity();
    let mut origin = Vector3::zeros();
    for k in 0..n {
        let l = &links[k];
        origin += rot * Vector3::from(l.offset_m);
        let axis = Unit::new_normalize(Vector3::from(l.axis));
        axes[k] = rot * axis.into_inner();
        rot *= Rotation3::from_axis_angle(&axis, q[k]);
        origins[k] = origin;
        coms[k] = origin + rot * Vector3::from(l.com_m);
    }
    for j in 0..n.min(out.len()) {
        let mut t = 0.0;
        for k in j..n {
            let weight = Vector3::new(0.0, 0.0, -links[k].mass_kg * gravity_m_s2);
            t -= (coms[k] - origins[j]).cross(&weight).dot(&axes[j]);
        }
        out[j] = t;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chain_gravity_of_one_horizontal_link_is_m_g_l() {
        let links = [ChainLink {
            axis: [0.0, 1.0, 0.0],
            offset_m: [0.0, 0.0, 0.1],
            mass_kg: 2.0,
            com_m: [0.3, 0.0, 0.0],
        }];
        let mut out = [0.0];
        chain_gravity_torque(&links, &[0.0], 9.81, &mut out);
        // A forward weight pitches the link down (positive about +y): the motor holds −m g l.
        assert!((out[0] + 2.0 * 9.81 * 0.3).abs() < 1e-12, "{out:?}");
        // Pointing straight down (pitch +π/2): no torque.
        chain_gravity_torque(&links, &[std::f64::consts::FRAC_PI_2], 9.81, &mut out);
        assert!(out[0].abs() < 1e-12);
    }

    #[test]
    fn stack_gravity_matches_the_forward_chain() {
        let links: Vec<ChainLink> = (0..6)
            .map(|k| ChainLink {
                axis: if k % 3 == 0 {
                    [1.0, 0.0, 0.0]
                } else {
                    [0.0, 1.0, 0.0]
                },
                offset_m: [0.05, 0.01 * k as f64, 0.1],
                mass_kg: 0.2 + 0.05 * k as f64,
                com_m: [0.03, 0.01, 0.02],
            })
            .collect();
        let q = [0.3, -0.2, 0.5, 0.1, -0.4, 0.7];
        let mut out = [0.0; 6];
        chain_gravity_torque(&links, &q, 9.81, &mut out);
        let (origins, axes, coms) = chain_forward(&links, &q);
        for j in 0..6 {
            let mut t = 0.0;
            for k in j..6 {
                let w = Vector3::new(0.0, 0.0, -links[k].mass_kg * 9.81);
                t -= (coms[k] - origins[j]).cross(&w).dot(&axes[j]);
            }
            assert!((out[j] - t).abs() < 1e-12, "{j}: {} vs {t}", out[j]);
        }
    }

    #[test]
    fn planar_ik_inverts_grip_centre() {
        let arm = PlanarArm {
            shoulder_m: [0.0, 0.0, 0.15],
            upper_arm_m: [0.0, 0.2],
            forearm_m: 0.2,
            hand_m: 0.14,
        };
        for &(x, y, z, p) in &[(0.3, 0.0, 0.02, 0.0), (0.25, 0.05, 0.12, 0.3)] {
            let t = Vector3::new(x, y, z);
            let q = arm.inverse(&t, p).expect("reachable");
            assert!((arm.grip_centre(&q) - t).norm() < 1e-9);
        }
    }
}
