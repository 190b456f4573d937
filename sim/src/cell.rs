//! What the edge needs from a simulated cell, its operator and its stage detector, whatever the
//! robot: joint streams in spec order (all arms of a role, `spec.dof()` values), the identified
//! model the controller's observers use, and the task's stages. The cup-stacking and the
//! sponge-twisting cells implement these, so collection (`bilat-edge collect`) and autonomous
//! trials (`bilat-edge run`) each have one code path for both.

use bilat_schemas::robot::RobotSpec;

use crate::camera::Scene;
use crate::world::Role;

/// A simulated robot cell: leader and follower arms driven by joint torques.
pub trait Cell: Scene {
    /// The robot spec (joint order of every stream).
    fn spec(&self) -> &RobotSpec;
    /// Simulated time [s].
    fn time_s(&self) -> f64;
    /// Joint angles [rad] and velocities [rad/s] of one role, every joint in spec order
    /// (`spec().dof()` entries).
    fn read_joints(&self, role: Role, angle: &mut [f64], velocity: &mut [f64]);
    /// Motor torques [N·m] of one role for the next step, spec order, clamped to the spec's
    /// actuator limits.
    fn set_joint_torques(&mut self, role: Role, torque_nm: &[f64]);
    /// Advances the world by one step.
    fn step_world(&mut self);
    /// The identified gravity model: holding torque of every joint [N·m] at `angle`.
    fn gravity_model_nm(&self, angle: &[f64], out: &mut [f64]);
    /// Nominal inertia of every joint as the controller should assume [kg·m²].
    fn nominal_inertia_kg_m2(&self) -> Vec<f64>;
    /// Viscous friction of the joints as identified [N·m·s/rad].
    fn viscous_friction_nm_s(&self) -> f64;
    /// Whether any follower finger touches the manipulated object now.
    fn gripper_contact(&self) -> bool;
}

/// A simulated operator driving all leader arms of a cell.
pub trait TeleopOperator {
    /// Hand torques on the leader joints [N·m] (spec order) from what the operator sees and
    /// feels: the leader angles and velocities.
    fn hand_torques(
        &mut self,
        t_s: f64,
        angle: &[f64],
        velocity: &[f64],
        dt_s: f64,
        out: &mut [f64],
    );
    /// Name of the current script phase (progress display).
    fn phase_name(&self) -> &'static str;
    /// The script is finished.
    fn finished(&self) -> bool;
    /// The hands move in free space, away from the object (where collection may push the
    /// follower off the path, `sim::disturbance`, without knocking the object over).
    fn free_motion(&self) -> bool;
}

/// Task-stage detection from a cell's physics state.
pub trait StageTracker<C: ?Sized> {
    /// Updates from the current state (after each step).
    fn update(&mut self, cell: &C);
    /// Stage names in order.
    fn names(&self) -> &'static [&'static str];
    /// Sim time each stage was reached [s].
    fn reached_s(&self) -> Vec<Option<f64>>;
    /// Grasp window (start, end of the first loss of grip after it started) [s].
    fn grasp_window_s(&self) -> (Option<f64>, Option<f64>);
    /// Every stage reached (checked every tick of a trial: implementations override it
    /// without allocating).
    fn all_reached(&self) -> bool {
        self.reached_s().iter().all(Option::is_some)
    }
}
