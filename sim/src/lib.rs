//! Bi-LAT simulation: rapier3d worlds of the robot cells, their cameras, the simulated operator
//! and task-stage detection.
//!
//! ```no_run
//! use bilat_sim::world::{CupStackingCell, Role, ARM_DOF};
//! let mut cell = CupStackingCell::new(7);
//! let (mut angle, mut velocity) = ([0.0; ARM_DOF], [0.0; ARM_DOF]);
//! cell.set_torques(Role::Follower, &[0.0; ARM_DOF]);
//! cell.step();
//! cell.read(Role::Follower, &mut angle, &mut velocity);
//! ```
#![warn(missing_docs)]

pub mod alpha;
pub mod bimanual;
pub mod camera;
pub mod cell;
pub mod disturbance;
pub mod kinematics;
pub mod omx;
pub mod operator;
pub mod physics;
pub mod sponge;
pub mod stages;
pub mod world;
