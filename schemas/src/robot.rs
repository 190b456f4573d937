//! Robot specs: which arms a robot has, their joints with limits and units, and its cameras.
//!
//! A spec is data, not code: the brain reads it from a recording (it travels as JSON in the
//! episode metadata) and sizes its tensors from it, so a new robot needs no code change there.
//! Joint names are unique across the whole robot; joint streams (`sensor_msgs/JointState`) list
//! the joints of all arms of one role (leader or follower) in spec order.

use serde::{Deserialize, Serialize};

/// What a joint does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JointKind {
    /// A revolute arm joint: angle in rad, torque in N·m.
    Revolute,
    /// A gripper motor: its shaft angle in rad (larger = more closed), torque in N·m.
    Gripper,
}

/// One joint of an arm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointSpec {
    /// Unique name across the robot, e.g. `joint1` or `left_joint5`.
    pub name: String,
    /// Revolute arm joint or gripper motor.
    pub kind: JointKind,
    /// Lower angle limit [rad].
    pub lower_rad: f64,
    /// Upper angle limit [rad].
    pub upper_rad: f64,
    /// Largest allowed speed [rad/s].
    pub max_velocity_rad_s: f64,
    /// Largest torque the actuator can apply [N·m].
    pub max_torque_nm: f64,
}

/// One arm: a chain of joints from base to gripper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmSpec {
    /// Arm name, e.g. `arm`, `left`, `right`.
    pub name: String,
    /// Joints from base to gripper.
    pub joints: Vec<JointSpec>,
}

/// A whole robot: arms (the follower side; the leader mirrors it) and cameras.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotSpec {
    /// Robot model, e.g. `open-manipulator-x`.
    pub model: String,
    /// Arms in a fixed order.
    pub arms: Vec<ArmSpec>,
    /// Camera names in a fixed order, e.g. `overhead`, `side`, `gripper`.
    pub cameras: Vec<String>,
}

impl RobotSpec {
    /// ROBOTIS OpenManipulator-X: 4 revolute joints + gripper motor (Joint5), DYNAMIXEL
    /// XM430-W350-T actuators (stall torque 4.1 N·m at 12 V, no-load speed 46 rpm ≈ 4.8 rad/s).
    /// Arm limits are those of the ROBOTIS xacro. Joint5 is the gripper motor's shaft angle; the
    /// simulation maps it to finger travel (75 mm open at 1.0 rad, 20 mm at 5.1 rad, the
    /// published 20–75 mm stroke).
    pub fn open_manipulator_x() -> Self {
        use std::f64::consts::PI;
        let j = |name: &str, kind, lower_rad, upper_rad| JointSpec {
            name: name.to_owned(),
            kind,
            lower_rad,
            upper_rad,
            max_velocity_rad_s: 4.8,
            max_torque_nm: 4.1,
        };
        Self {
            model: "open-manipulator-x".to_owned(),
            arms: vec![ArmSpec {
                name: "arm".to_owned(),
                joints: vec![
                    j("joint1", JointKind::Revolute, -0.9 * PI, 0.9 * PI),
                    j("joint2", JointKind::Revolute, -0.57 * PI, 0.5 * PI),
                    j("joint3", JointKind::Revolute, -0.3 * PI, 0.44 * PI),
                    j("joint4", JointKind::Revolute, -0.57 * PI, 0.65 * PI),
                    j("joint5", JointKind::Gripper, 1.0, 5.1),
                ],
            }],
            cameras: vec![
                "overhead".to_owned(),
                "side".to_owned(),
                "gripper".to_owned(),
            ],
        }
    }

    /// All joints of all arms, in stream order.
    pub fn joints(&self) -> impl Iterator<Item = &JointSpec> {
        self.arms.iter().flat_map(|a| a.joints.iter())
    }

    /// Number of joints over all arms (per role).
    pub fn dof(&self) -> usize {
        self.arms.iter().map(|a| a.joints.len()).sum()
    }

    /// Joint names in stream order.
    pub fn joint_names(&self) -> Vec<String> {
        self.joints().map(|j| j.name.clone()).collect()
    }

    /// Stream indices of the gripper joints.
    pub fn gripper_indices(&self) -> Vec<usize> {
        self.joints()
            .enumerate()
            .filter(|(_, j)| j.kind == JointKind::Gripper)
            .map(|(i, _)| i)
            .collect()
    }

    /// Values per role per tick: (θ, θ̇, τ) for every joint.
    pub fn state_dim(&self) -> usize {
        3 * self.dof()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn omx_has_five_joints_and_one_gripper() {
        let s = RobotSpec::open_manipulator_x();
        assert_eq!(s.dof(), 5);
        assert_eq!(s.state_dim(), 15);
        assert_eq!(s.gripper_indices(), vec![4]);
        assert_eq!(s.joint_names()[4], "joint5");
        for j in s.joints() {
            assert!(j.lower_rad < j.upper_rad, "{}", j.name);
        }
    }

    #[test]
    fn spec_round_trips_through_json() {
        let s = RobotSpec::open_manipulator_x();
        let text = serde_json::to_string(&s).expect("serialise");
        let back: RobotSpec = serde_json::from_str(&text).expect("parse");
        assert_eq!(s, back);
    }
}
