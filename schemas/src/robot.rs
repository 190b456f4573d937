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

    /// ALPHA-α, the bimanual platform of Bi-ACT (arXiv 2411.09942): two arms, `left` and
    /// `right`, each with 6 revolute joints and a gripper motor, and four cameras (`overhead`,
    /// `side`, `left_gripper`, `right_gripper`). Joint names are `<arm>_joint1..7`.
    ///
    /// What is published is the structure (6 DOF + gripper per arm, motors usable in torque
    /// mode, 1000 Hz joints); **the limits and actuators here are guessed** and documented as
    /// such: joints 1–3 (yaw, shoulder pitch, elbow pitch) are taken as DYNAMIXEL XM540-class
    /// motors (10 N·m, 3.0 rad/s), joints 4–6 (forearm roll, wrist pitch, wrist roll) and the
    /// gripper motor (joint7) as XM430-class (4.1 N·m, 4.8 rad/s). Joint7 is the gripper
    /// motor's shaft angle: 1.0 rad fully open (100 mm between the fingers), larger = more
    /// closed (the simulation's transmission is 20 mm of gap per rad), 4.5 rad the closed stop.
    pub fn alpha_alpha() -> Self {
        use std::f64::consts::PI;
        let arm = |side: &str| {
            let j = |k: usize, kind, lower_rad, upper_rad, v: f64, t: f64| JointSpec {
                name: format!("{side}_joint{k}"),
                kind,
                lower_rad,
                upper_rad,
                max_velocity_rad_s: v,
                max_torque_nm: t,
            };
            ArmSpec {
                name: side.to_owned(),
                joints: vec![
                    j(1, JointKind::Revolute, -0.9 * PI, 0.9 * PI, 3.0, 10.0),
                    j(2, JointKind::Revolute, -0.6 * PI, 0.6 * PI, 3.0, 10.0),
                    j(3, JointKind::Revolute, -0.75 * PI, 0.75 * PI, 3.0, 10.0),
                    j(4, JointKind::Revolute, -PI, PI, 4.8, 4.1),
                    j(5, JointKind::Revolute, -0.6 * PI, 0.6 * PI, 4.8, 4.1),
                    j(6, JointKind::Revolute, -PI, PI, 4.8, 4.1),
                    j(7, JointKind::Gripper, 1.0, 4.5, 4.8, 4.1),
                ],
            }
        };
        Self {
            model: "alpha-alpha".to_owned(),
            arms: vec![arm("left"), arm("right")],
            cameras: ["overhead", "side", "left_gripper", "right_gripper"]
                .map(str::to_owned)
                .to_vec(),
        }
    }

    /// Index of the first joint of each arm in stream order.
    pub fn arm_offsets(&self) -> Vec<usize> {
        self.arms
            .iter()
            .scan(0, |acc, a| {
                let start = *acc;
                *acc += a.joints.len();
                Some(start)
            })
            .collect()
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

    /// Indices of every joint that is not a gripper (the arm joints), in spec order.
    pub fn arm_indices(&self) -> Vec<usize> {
        self.joints()
            .enumerate()
            .filter(|(_, j)| j.kind != JointKind::Gripper)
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
    fn alpha_alpha_has_two_seven_joint_arms_and_four_cameras() {
        let s = RobotSpec::alpha_alpha();
        assert_eq!(s.model, "alpha-alpha");
        assert_eq!(s.arms.len(), 2);
        assert_eq!(s.arms[0].name, "left");
        assert_eq!(s.arms[1].name, "right");
        assert!(s.arms.iter().all(|a| a.joints.len() == 7));
        assert_eq!(s.dof(), 14);
        assert_eq!(s.state_dim(), 42);
        // 84 values per tick over leader + follower.
        assert_eq!(2 * s.state_dim(), 84);
        assert_eq!(s.gripper_indices(), vec![6, 13]);
        assert_eq!(s.arm_offsets(), vec![0, 7]);
        let names = s.joint_names();
        assert_eq!(names[0], "left_joint1");
        assert_eq!(names[13], "right_joint7");
        let unique: std::collections::BTreeSet<_> = names.iter().collect();
        assert_eq!(unique.len(), 14, "joint names must be unique: {names:?}");
        assert_eq!(
            s.cameras,
            ["overhead", "side", "left_gripper", "right_gripper"]
        );
        for j in s.joints() {
            assert!(j.lower_rad < j.upper_rad, "{}", j.name);
            assert!(j.max_torque_nm > 0.0 && j.max_velocity_rad_s > 0.0);
        }
        let back: RobotSpec =
            serde_json::from_str(&serde_json::to_string(&s).expect("serialise")).expect("parse");
        assert_eq!(back, s);
    }

    #[test]
    fn spec_round_trips_through_json() {
        let s = RobotSpec::open_manipulator_x();
        let text = serde_json::to_string(&s).expect("serialise");
        let back: RobotSpec = serde_json::from_str(&text).expect("parse");
        assert_eq!(s, back);
    }
}
