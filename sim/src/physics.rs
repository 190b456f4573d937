//! Pieces every cell shares: the rapier world settings, conversions, joint coordinates of
//! multibody links, exact joint torques as equal and opposite pairs, the gripper finger
//! transmission and the preparation of an arm multibody before its first step.
//!
//! Both the cup-stacking cell (`world`) and the sponge-twisting cell (`sponge`) are built from
//! these, so a fix to how torques or contacts are modelled reaches both.

use nalgebra::Vector3;
use rapier3d::prelude::*;

/// Physics step [s].
pub const STEP_S: f64 = 0.001;
/// Gravity [m/s²] (along −z).
pub const GRAVITY_M_S2: f64 = 9.81;

/// A world with the settings force work needs (NOTES: stiff contacts, no contact recycling),
/// a 1 ms step and gravity along −z.
pub fn new_world() -> PhysicsWorld {
    let mut world = PhysicsWorld::new();
    world.gravity = v3(0.0, 0.0, -GRAVITY_M_S2);
    let ip = &mut world.integration_parameters;
    ip.dt = STEP_S as f32;
    ip.contact_softness = SpringCoefficients::new(1000.0, 1.0);
    ip.static_contact_softness = SpringCoefficients::new(1000.0, 1.0);
    ip.contact_recycling = false;
    ip.num_solver_iterations = 2;
    world
}

/// A rapier vector from f64 components.
pub fn v3(x: f64, y: f64, z: f64) -> Vector {
    Vector::new(x as f32, y as f32, z as f32)
}

/// A nalgebra vector from a rapier one.
pub fn to_na(v: Vector) -> Vector3<f64> {
    Vector3::new(f64::from(v.x), f64::from(v.y), f64::from(v.z))
}

/// Principal inertia of a thin rod of `length` along `axis` (0 = x, 1 = y, 2 = z), with a
/// small radius (2 cm) so no principal value is zero.
pub fn rod_inertia(mass: f64, length: f64, axis: usize) -> Vector {
    let i = mass * length * length / 12.0;
    let small = mass * 0.02 * 0.02 / 6.0;
    let mut v = [i + small, i + small, i + small];
    v[axis] = small;
    v3(v[0], v[1], v[2])
}

/// Joint coordinate and velocity of the multibody link of `body`: the angle [rad] of a
/// revolute joint (angular X of its joint frame) or the travel [m] of a prismatic one (linear
/// X). (0, 0) for a body that is not a multibody link.
pub fn link_coord(world: &PhysicsWorld, body: RigidBodyHandle) -> (f64, f64) {
    let Some(link) = world.multibody_joints.rigid_body_link(body) else {
        return (0.0, 0.0);
    };
    let Some(mb) = world.multibody_joints.get_multibody(link.multibody) else {
        return (0.0, 0.0);
    };
    let Some(l) = mb.link(link.id) else {
        return (0.0, 0.0);
    };
    let coords = l.joint().coords();
    let locked = l.joint().data.locked_axes;
    // The free axis: angular X for revolute, linear X for prismatic (joint frame).
    let axis = if locked.contains(JointAxesMask::LIN_X) {
        3
    } else {
        0
    };
    let vel = mb.joint_velocity(l);
    (
        f64::from(coords[axis]),
        vel.iter().next().map_or(0.0, |v| f64::from(*v)),
    )
}

/// Clears the forces and torques accumulated on `bodies` (rapier keeps them between steps).
pub fn reset_forces(world: &mut PhysicsWorld, bodies: &[RigidBodyHandle]) {
    for b in bodies {
        if let Some(rb) = world.bodies.get_mut(*b) {
            rb.reset_forces(false);
            rb.reset_torques(false);
        }
    }
}

/// An exact revolute joint torque `tau` [N·m]: `τ·axis` on the child, `−τ·axis` on the parent,
/// with the axis given in the parent's frame.
pub fn apply_joint_torque(
    world: &mut PhysicsWorld,
    parent: RigidBodyHandle,
    child: RigidBodyHandle,
    axis_in_parent: Vector,
    tau: f64,
) {
    let Some(p) = world.bodies.get(parent) else {
        return;
    };
    let axis = p.rotation() * axis_in_parent;
    let t = axis * tau as f32;
    if let Some(c) = world.bodies.get_mut(child) {
        c.add_torque(t, true);
    }
    if let Some(p) = world.bodies.get_mut(parent) {
        p.add_torque(-t, true);
    }
}

/// The gripper transmission: a motor torque `tau` [N·m] pushes each finger inward with
/// `τ / gap_per_rad` (twice that on a single link that carries both fingers, as on the
/// leaders), with the reaction on the wrist. `inward_first` is the first finger's inward
/// direction in the wrist frame; the second finger moves the opposite way.
pub fn apply_finger_forces(
    world: &mut PhysicsWorld,
    wrist: RigidBodyHandle,
    fingers: &[RigidBodyHandle],
    inward_first: Vector,
    tau: f64,
    gap_per_rad_m: f64,
) {
    let force = tau / gap_per_rad_m * 2.0 / fingers.len() as f64;
    let Some(w) = world.bodies.get(wrist) else {
        return;
    };
    let inward = w.rotation() * inward_first;
    for (k, finger) in fingers.iter().enumerate() {
        let dir = if k == 0 { inward } else { -inward };
        let f = dir * force as f32;
        let Some(c) = world.bodies.get_mut(*finger) else {
            continue;
        };
        let at = c.center_of_mass();
        c.add_force(f, true);
        if let Some(w) = world.bodies.get_mut(wrist) {
            w.add_force_at_point(-f, at, true);
        }
    }
}

/// The gripper motor angle [rad] and velocity [rad/s] from the fingers' inward travels:
/// `θ = θ_open + (s_1 + s_2) / gap_per_rad` (a single finger link counts twice).
pub fn gripper_reading(
    world: &PhysicsWorld,
    fingers: &[RigidBodyHandle],
    open_rad: f64,
    gap_per_rad_m: f64,
) -> (f64, f64) {
    let (s1, v1) = fingers
        .first()
        .map_or((0.0, 0.0), |f| link_coord(world, *f));
    let (s2, v2) = if fingers.len() == 2 {
        link_coord(world, fingers[1])
    } else {
        (s1, v1)
    };
    (
        open_rad + (s1 + s2) / gap_per_rad_m,
        (v1 + v2) / gap_per_rad_m,
    )
}

/// Prepares an arm multibody before its first step (DOF indices shift when the fixed root
/// collapses): resolves the root, zeroes rapier's default damping (the plant's friction is
/// modelled explicitly), sets the armature of each body's DOF (`armature[k]` for `bodies[k]`;
/// the root's entry is ignored) and, with two finger links, couples them (`s_2 = s_1`).
pub fn finish_arm_multibody(
    world: &mut PhysicsWorld,
    bodies: &[RigidBodyHandle],
    armature: &[f64],
    finger_pair: Option<(RigidBodyHandle, RigidBodyHandle)>,
) {
    let Some(first) = bodies.get(1) else {
        return;
    };
    let Some(link) = world.multibody_joints.rigid_body_link(*first).copied() else {
        return;
    };
    let wbodies = &world.bodies;
    let Some(mb) = world.multibody_joints.get_multibody_mut(link.multibody) else {
        return;
    };
    mb.forward_kinematics(wbodies, false);
    let n = mb.ndofs();
    mb.damping_mut().fill(0.0);
    let link_id = |mb: &Multibody, b: RigidBodyHandle| {
        mb.links()
            .find(|l| l.rigid_body_handle() == b)
            .map_or(0, MultibodyLink::link_id)
    };
    let assembly: Vec<usize> = bodies
        .iter()
        .map(|b| {
            let id = link_id(mb, *b);
            mb.link(id).map_or(0, MultibodyLink::assembly_id)
        })
        .collect();
    let arm_arm = mb.armature_mut();
    for (k, a) in armature.iter().enumerate().skip(1) {
        if assembly.get(k).is_some_and(|&i| i < n) {
            arm_arm[assembly[k]] = *a as f32;
        }
    }
    if let Some((a, b)) = finger_pair {
        let (l1, l2) = (link_id(mb, a), link_id(mb, b));
        mb.add_dof_coupling(MultibodyDofCoupling {
            link1: l1,
            dof1: 0,
            axis1: 0,
            link2: l2,
            dof2: 0,
            axis2: 0,
            coeff: 1.0,
            offset: 0.0,
        });
    }
}

/// Whether two colliders touch now (an active contact in the last step).
pub fn touching(world: &PhysicsWorld, a: ColliderHandle, b: ColliderHandle) -> bool {
    world
        .narrow_phase
        .contact_pair(a, b)
        .is_some_and(ContactPair::has_any_active_contact)
}

/// Normal force between two colliders [N] from the last step's impulses.
pub fn contact_force_n(world: &PhysicsWorld, a: ColliderHandle, b: ColliderHandle) -> f64 {
    world
        .narrow_phase
        .contact_pair(a, b)
        .map_or(0.0, |p| f64::from(p.total_impulse_magnitude()) / STEP_S)
}

/// Minimum-jerk interpolation 0 → 1 over s ∈ [0, 1] (clamped).
pub fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// Attaches a massless collider (the body's mass and inertia are set on the body) to `body`
/// and lists it to be drawn by the cameras in `rgb`.
pub fn attach_drawn(
    world: &mut PhysicsWorld,
    drawables: &mut Vec<crate::world::Drawable>,
    body: RigidBodyHandle,
    builder: ColliderBuilder,
    rgb: crate::world::Rgb,
) -> ColliderHandle {
    let collider =
        world
            .colliders
            .insert_with_parent(builder.density(0.0), body, &mut world.bodies);
    drawables.push(crate::world::Drawable { collider, rgb });
    collider
}
