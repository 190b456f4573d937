//! The cup-stacking cell: a rapier3d world with a torque-driven OpenManipulator-X follower on a
//! table with three deformable paper cups, and an identical leader arm that touches nothing.
//!
//! * Arms are multibodies (reduced coordinates), driven only by joint torques applied as equal
//!   and opposite pairs on child and parent links. Rapier's default per-DOF damping is zeroed;
//!   the plant's friction is the explicit viscous term `omx::VISCOUS_FRICTION_NM_S`.
//! * The gripper motor (Joint5) drives two prismatic fingers through a DOF coupling
//!   (`s_right = s_left`): the motor angle is `omx::gripper_angle_rad(gap)`.
//! * A paper cup is two half-cup shells joined by a prismatic spring-damper across the grip axis
//!   (`CUP_WALL_STIFFNESS_N_M`), so a grip compresses it by `F/k`: a soft and a strong grip end
//!   at clearly different Joint5 angles and torques.
//! * Fixed 1 ms step; the world is built only from the seed, so a seed replays exactly.

use bilat_schemas::robot::RobotSpec;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

use crate::omx;
pub use crate::physics::STEP_S;
use crate::physics::{self, attach_drawn, new_world, rod_inertia, to_na, v3};
/// Number of joints per arm (4 revolute + gripper motor).
pub const ARM_DOF: usize = 5;
/// Cup height [m].
pub const CUP_HEIGHT_M: f64 = 0.08;
/// Cup width across the grip axis, uncompressed [m].
pub const CUP_WIDTH_M: f64 = 0.055;
/// Mass of one half cup [kg] (a paper cup is ~10 g).
pub const CUP_HALF_MASS_KG: f64 = 0.005;
/// Wall stiffness across the grip axis [N/m]: with the gripper transmission this is
/// ≈ 0.83 N·m/rad at Joint5, so soft (~0.025 N·m) and strong (~0.17 N·m) grips differ by ~0.18 rad.
pub const CUP_WALL_STIFFNESS_N_M: f64 = 4600.0;
/// Wall damping [N·s/m].
pub const CUP_WALL_DAMPING_N_S_M: f64 = 15.0;
/// Base cup radius and height [m] (upside-down cups the stacked cup is placed on).
pub const BASE_CUP_RADIUS_M: f64 = 0.025;
/// Base cup height [m].
pub const BASE_CUP_HEIGHT_M: f64 = 0.08;
/// Distance of each base cup centre from the place centre, along the grip axis [m].
pub const BASE_CUP_OFFSET_M: f64 = 0.03;

/// Which arm of a bilateral pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The arm the operator (or the policy) drives.
    Leader,
    /// The arm that touches the scene.
    Follower,
}

/// RGB colour of a rendered collider.
pub type Rgb = [u8; 3];

/// A collider the cameras draw, with its colour.
#[derive(Debug, Clone, Copy)]
pub struct Drawable {
    /// The collider.
    pub collider: ColliderHandle,
    /// Its colour.
    pub rgb: Rgb,
}

/// One simulated arm: link bodies, joint kinds, the finger colliders.
#[derive(Debug, Clone)]
pub struct Arm {
    /// Base (fixed), turntable, upper arm, forearm, wrist, left finger, right finger.
    pub bodies: [RigidBodyHandle; 7],
    /// Finger colliders (follower only).
    pub fingers: Option<[ColliderHandle; 2]>,
    /// Finger links: 2 on the follower (they touch the cup); the leader, which touches
    /// nothing, has one link carrying both fingers' mass — the same Joint5 dynamics with one
    /// DOF and no coupling constraint fewer (cheaper to simulate).
    pub finger_links: usize,
    /// Last torques applied [N·m], joints 1–5.
    torque_nm: [f64; ARM_DOF],
}

/// Where the cups are in one episode (from the seed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CupLayout {
    /// Centre of the cup to pick, on the table [m].
    pub pick_m: [f64; 2],
    /// Centre between the two base cups [m].
    pub place_m: [f64; 2],
}

impl CupLayout {
    /// Nominal layout ± a few centimetres from the seed.
    pub fn from_seed(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xC0FF_EE00);
        let polar = |r: f64, yaw: f64| [r * yaw.cos(), r * yaw.sin()];
        let mut pick = polar(0.235, 0.5);
        let mut place = polar(0.235, -0.5);
        pick[0] += rng.random_range(-0.015..0.015);
        pick[1] += rng.random_range(-0.015..0.015);
        place[0] += rng.random_range(-0.01..0.01);
        place[1] += rng.random_range(-0.01..0.01);
        Self {
            pick_m: pick,
            place_m: place,
        }
    }
}

/// The cup-stacking cell.
pub struct CupStackingCell {
    world: PhysicsWorld,
    leader: Arm,
    follower: Arm,
    /// Cup halves (bodies) and their colliders.
    cup: [RigidBodyHandle; 2],
    cup_colliders: [ColliderHandle; 2],
    base_cups: [ColliderHandle; 2],
    layout: CupLayout,
    drawables: Vec<Drawable>,
    spec: RobotSpec,
    steps: u64,
}

/// Points of a vertical prism over a regular polygon (`half = true`: the half with y ≥ 0).
/// Vertices sit half a step off the axes, so the prism shows a flat face towards +y at
/// distance `apothem_m`.
fn prism_points(apothem_m: f64, height: f64, segments: usize, half: bool) -> Vec<Vector> {
    let step = 2.0 * std::f64::consts::PI / segments as f64;
    let radius = apothem_m / (step / 2.0).cos();
    let mut angles: Vec<f64> = (0..segments).map(|k| (k as f64 + 0.5) * step).collect();
    if half {
        angles.retain(|a| *a < std::f64::consts::PI);
        angles.push(0.0);
        angles.push(std::f64::consts::PI);
    }
    let mut pts = Vec::with_capacity(2 * angles.len());
    for a in angles {
        let (mut x, y) = (radius * a.cos(), (radius * a.sin()).max(0.0));
        if half && (a == 0.0 || a == std::f64::consts::PI) {
            x = a.cos() * apothem_m;
        }
        pts.push(v3(x, y, -height / 2.0));
        pts.push(v3(x, y, height / 2.0));
    }
    pts
}

impl CupStackingCell {
    /// Builds the cell for a seed: cup positions vary by a few centimetres.
    pub fn new(seed: u64) -> Self {
        let layout = CupLayout::from_seed(seed);
        let mut world = new_world();

        let mut drawables = Vec::new();
        // Table: top surface at z = 0.
        let table = world
            .bodies
            .insert(RigidBodyBuilder::fixed().translation(v3(0.2, 0.0, -0.01)));
        let h = world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(0.35, 0.4, 0.01).friction(0.6),
            table,
            &mut world.bodies,
        );
        drawables.push(Drawable {
            collider: h,
            rgb: [150, 120, 90],
        });

        let follower = build_arm(&mut world, true, &mut drawables);
        let leader = build_arm(&mut world, false, &mut drawables);

        // Cup to pick: two halves, grip axis = the tangent at its bearing from the robot base.
        let yaw = layout.pick_m[1].atan2(layout.pick_m[0]);
        // Cup-local +y (the compliant axis) = the tangent (−sin yaw, cos yaw), across the grip.
        let rot = Rotation::from_rotation_z(yaw as f32);
        // Tangent direction (left of the approach), in world: the cup-local +y after `rot`.
        let mut cup = [RigidBodyHandle::invalid(); 2];
        let mut cup_colliders = [ColliderHandle::invalid(); 2];
        let centre = v3(
            layout.pick_m[0],
            layout.pick_m[1],
            CUP_HEIGHT_M / 2.0 + 1e-4,
        );
        for (i, sign) in [1.0_f32, -1.0].into_iter().enumerate() {
            // Both halves share the cup's orientation; half 0 is the +y shell, half 1 the −y
            // shell (cup-local y is the grip axis).
            let body = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .pose(Pose::from_parts(centre, rot))
                    .can_sleep(false)
                    .additional_mass_properties(MassProperties::new(
                        Vector::new(0.0, sign * 0.01, 0.0),
                        CUP_HALF_MASS_KG as f32,
                        v3(3e-6, 3e-6, 2e-6),
                    )),
            );
            let q = (CUP_WIDTH_M / 4.0) as f32;
            let collider = ColliderBuilder::cuboid(q * 1.9, q, (CUP_HEIGHT_M / 2.0) as f32)
                .translation(Vector::new(0.0, sign * q, 0.0))
                // The halves slide through each other's faces: only the wall spring joins them.
                .collision_groups(if i == 0 {
                    InteractionGroups::all()
                        .with_memberships(Group::GROUP_2)
                        .with_filter(!Group::GROUP_3)
                } else {
                    InteractionGroups::all()
                        .with_memberships(Group::GROUP_3)
                        .with_filter(!Group::GROUP_2)
                })
                .density(0.0)
                .friction(0.9);
            let c = world
                .colliders
                .insert_with_parent(collider, body, &mut world.bodies);
            drawables.push(Drawable {
                collider: c,
                rgb: [235, 235, 240],
            });
            cup[i] = body;
            cup_colliders[i] = c;
        }
        // The compliant wall: a prismatic spring along the grip axis between the halves.
        let joint = PrismaticJointBuilder::new(Vector::Y)
            .local_anchor1(Vector::ZERO)
            .local_anchor2(Vector::ZERO)
            .limits([-0.012, 0.012])
            .motor_model(MotorModel::ForceBased)
            .motor_position(
                0.0,
                CUP_WALL_STIFFNESS_N_M as f32,
                CUP_WALL_DAMPING_N_S_M as f32,
            )
            .contacts_enabled(false);
        world.impulse_joints.insert(cup[0], cup[1], joint, true);

        // Base cups: fixed upside-down cups either side of the place centre, along the tangent.
        let pyaw = layout.place_m[1].atan2(layout.place_m[0]);
        let tangent = [-pyaw.sin(), pyaw.cos()];
        let mut base_cups = [ColliderHandle::invalid(); 2];
        for (i, s) in [1.0, -1.0].into_iter().enumerate() {
            let pos = v3(
                layout.place_m[0] + s * BASE_CUP_OFFSET_M * tangent[0],
                layout.place_m[1] + s * BASE_CUP_OFFSET_M * tangent[1],
                BASE_CUP_HEIGHT_M / 2.0,
            );
            let body = world
                .bodies
                .insert(RigidBodyBuilder::fixed().translation(pos));
            let pts = prism_points(BASE_CUP_RADIUS_M, BASE_CUP_HEIGHT_M, 12, false);
            let c = world.colliders.insert_with_parent(
                ColliderBuilder::convex_hull(&pts)
                    .expect("base cup hull")
                    .friction(0.8),
                body,
                &mut world.bodies,
            );
            drawables.push(Drawable {
                collider: c,
                rgb: [200, 60, 50],
            });
            base_cups[i] = c;
        }

        let mut cell = Self {
            world,
            leader,
            follower,
            cup,
            cup_colliders,
            base_cups,
            layout,
            drawables,
            spec: RobotSpec::open_manipulator_x(),
            steps: 0,
        };
        cell.finish_multibodies();
        cell
    }

    /// Resolves the fixed roots, zeroes rapier's default damping, sets armature and couples
    /// the fingers. Must run before the first step (DOF indices shift when roots collapse).
    fn finish_multibodies(&mut self) {
        let finger_mass_eff = 2.0 * omx::GRIPPER_INERTIA_KG_M2
            / (omx::GRIPPER_GAP_PER_RAD_M * omx::GRIPPER_GAP_PER_RAD_M);
        for arm in [&self.leader, &self.follower] {
            let n = 5 + arm.finger_links;
            let per_link = 2.0 / arm.finger_links as f64;
            let armature: Vec<f64> = (0..n)
                .map(|k| match k {
                    0 => 0.0,
                    1..=4 => omx::ARM_ARMATURE_KG_M2,
                    _ => per_link * (finger_mass_eff - omx::LINK_MASS_KG[4]),
                })
                .collect();
            let pair = (arm.finger_links == 2).then_some((arm.bodies[5], arm.bodies[6]));
            physics::finish_arm_multibody(&mut self.world, &arm.bodies[..n], &armature, pair);
        }
    }

    /// The robot spec of this cell.
    pub fn spec(&self) -> &RobotSpec {
        &self.spec
    }

    /// Cup positions of this episode.
    pub fn layout(&self) -> CupLayout {
        self.layout
    }

    /// Simulated time [s].
    pub fn time_s(&self) -> f64 {
        self.steps as f64 * STEP_S
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    fn arm(&self, role: Role) -> &Arm {
        match role {
            Role::Leader => &self.leader,
            Role::Follower => &self.follower,
        }
    }

    /// Reads the joint coordinate and velocity of one link of an arm.
    fn link_coord(&self, body: RigidBodyHandle) -> (f64, f64) {
        physics::link_coord(&self.world, body)
    }

    /// Joint angles [rad] and velocities [rad/s] of an arm, joints 1–5 (Joint5 = gripper motor).
    pub fn read(&self, role: Role, angle: &mut [f64; ARM_DOF], velocity: &mut [f64; ARM_DOF]) {
        let arm = self.arm(role);
        for j in 0..4 {
            let (q, v) = self.link_coord(arm.bodies[j + 1]);
            angle[j] = q;
            velocity[j] = v;
        }
        // s = travel of each finger inward; gap = open gap − (s_left + s_right).
        (angle[4], velocity[4]) = physics::gripper_reading(
            &self.world,
            &arm.bodies[5..5 + arm.finger_links],
            omx::GRIPPER_OPEN_RAD,
            omx::GRIPPER_GAP_PER_RAD_M,
        );
    }

    /// Sets the joint torques [N·m] an arm's motors apply during the next step, clamped to the
    /// actuator limit of the spec.
    pub fn set_torques(&mut self, role: Role, torque_nm: &[f64; ARM_DOF]) {
        let limits: [f64; ARM_DOF] =
            std::array::from_fn(|j| self.spec.arms[0].joints[j].max_torque_nm);
        let arm = match role {
            Role::Leader => &mut self.leader,
            Role::Follower => &mut self.follower,
        };
        for j in 0..ARM_DOF {
            arm.torque_nm[j] = torque_nm[j].clamp(-limits[j], limits[j]);
        }
    }

    /// The torques that were applied in the last step [N·m].
    pub fn applied_torques(&self, role: Role) -> [f64; ARM_DOF] {
        self.arm(role).torque_nm
    }

    fn apply_arm_forces(&mut self, role: Role) {
        let mut angle = [0.0; ARM_DOF];
        let mut vel = [0.0; ARM_DOF];
        self.read(role, &mut angle, &mut vel);
        let arm = self.arm(role).clone();
        physics::reset_forces(&mut self.world, &arm.bodies[..5 + arm.finger_links]);
        // Plant friction (viscous) adds to the motor torque.
        let tau: [f64; ARM_DOF] =
            std::array::from_fn(|j| arm.torque_nm[j] - omx::VISCOUS_FRICTION_NM_S * vel[j]);
        // Revolute joints: the axis in world is the parent's rotation times the local axis.
        let axes_local = [Vector::Z, Vector::Y, Vector::Y, Vector::Y];
        for j in 0..4 {
            physics::apply_joint_torque(
                &mut self.world,
                arm.bodies[j],
                arm.bodies[j + 1],
                axes_local[j],
                tau[j],
            );
        }
        // Gripper: each finger pushed inward with τ5 / (gap per rad) (twice that on a single
        // link that carries both fingers).
        physics::apply_finger_forces(
            &mut self.world,
            arm.bodies[4],
            &arm.bodies[5..5 + arm.finger_links],
            Vector::new(0.0, -1.0, 0.0),
            tau[4],
            omx::GRIPPER_GAP_PER_RAD_M,
        );
    }

    /// Advances the world by one 1 ms step with the torques last set.
    pub fn step(&mut self) {
        self.apply_arm_forces(Role::Leader);
        self.apply_arm_forces(Role::Follower);
        self.world.step();
        self.steps += 1;
    }

    /// Colliders the cameras draw.
    pub fn drawables(&self) -> &[Drawable] {
        &self.drawables
    }

    /// The collider set (for rendering).
    pub fn colliders(&self) -> &ColliderSet {
        &self.world.colliders
    }

    /// World pose of the follower's wrist (gripper body), for the gripper camera.
    pub fn follower_wrist_pose(&self) -> Pose {
        self.world
            .bodies
            .get(self.follower.bodies[4])
            .map_or(Pose::IDENTITY, |b| *b.position())
    }

    /// Centre of the cup to stack [m] (mean of its halves).
    pub fn cup_centre_m(&self) -> Vector3<f64> {
        let p = |h: RigidBodyHandle| {
            self.world
                .bodies
                .get(h)
                .map_or(Vector3::zeros(), |b| to_na(b.translation()))
        };
        0.5 * (p(self.cup[0]) + p(self.cup[1]))
    }

    /// Speed of the cup's centre [m/s].
    pub fn cup_speed_m_s(&self) -> f64 {
        let v = |h: RigidBodyHandle| {
            self.world
                .bodies
                .get(h)
                .map_or(Vector3::zeros(), |b| to_na(b.linvel()))
        };
        (0.5 * (v(self.cup[0]) + v(self.cup[1]))).norm()
    }

    /// Separation of the cup halves relative to rest (negative = compressed) [m].
    pub fn cup_compression_m(&self) -> f64 {
        let p = |h: RigidBodyHandle| {
            self.world
                .bodies
                .get(h)
                .map_or(Vector3::zeros(), |b| to_na(b.translation()))
        };
        (p(self.cup[0]) - p(self.cup[1])).norm()
    }

    fn touching(&self, a: ColliderHandle, b: ColliderHandle) -> bool {
        physics::touching(&self.world, a, b)
    }

    /// Whether each follower finger touches the cup (left, right).
    pub fn fingers_on_cup(&self) -> [bool; 2] {
        let Some(f) = self.follower.fingers else {
            return [false; 2];
        };
        std::array::from_fn(|k| self.cup_colliders.iter().any(|c| self.touching(f[k], *c)))
    }

    /// Normal force of each follower finger on the cup [N] (from the last step's impulses).
    pub fn finger_forces_n(&self) -> [f64; 2] {
        let Some(f) = self.follower.fingers else {
            return [0.0; 2];
        };
        std::array::from_fn(|k| {
            self.cup_colliders
                .iter()
                .filter_map(|c| self.world.narrow_phase.contact_pair(f[k], *c))
                .map(|p| f64::from(p.total_impulse_magnitude()) / STEP_S)
                .sum()
        })
    }

    /// Whether the follower grips the cup: both fingers on it, each pressing with more than
    /// [`crate::stages::GRIP_FORCE_N`].
    pub fn cup_gripped(&self) -> bool {
        let forces = self.finger_forces_n();
        let fingers = self.fingers_on_cup();
        fingers[0]
            && fingers[1]
            && forces[0] > crate::stages::GRIP_FORCE_N
            && forces[1] > crate::stages::GRIP_FORCE_N
    }

    /// Whether the cup touches each base cup.
    pub fn cup_on_base_cups(&self) -> [bool; 2] {
        std::array::from_fn(|k| {
            self.cup_colliders
                .iter()
                .any(|c| self.touching(self.base_cups[k], *c))
        })
    }

    /// Whether the cup touches the table.
    pub fn cup_on_table(&self) -> bool {
        self.cup_centre_m().z < CUP_HEIGHT_M / 2.0 + 0.003
    }
}

/// Builds one OpenManipulator-X multibody at the zero pose; the follower gets colliders.
fn build_arm(world: &mut PhysicsWorld, follower: bool, drawables: &mut Vec<Drawable>) -> Arm {
    use omx::{FOREARM_M, HAND_M, J1_M, J2_M, LINK_MASS_KG, UPPER_ARM_M};
    let j1 = v3(J1_M[0], J1_M[1], J1_M[2]);
    let j2 = v3(J2_M[0], J2_M[1], J2_M[2]);
    let j3 = j2 + v3(UPPER_ARM_M[0], 0.0, UPPER_ARM_M[1]);
    let j4 = j3 + v3(FOREARM_M, 0.0, 0.0);
    let ee = j4 + v3(HAND_M, 0.0, 0.0);
    let pad_half = 0.004;
    let finger_y = (omx::GRIPPER_GAP_OPEN_M / 2.0 + pad_half) as f32;
    let origins = [
        Vector::ZERO,
        j1,
        j2,
        j3,
        j4,
        ee + Vector::new(0.0, finger_y, 0.0),
        ee + Vector::new(0.0, -finger_y, 0.0),
    ];
    let upper_len = UPPER_ARM_M[0].hypot(UPPER_ARM_M[1]);
    let wrist_mass = LINK_MASS_KG[3];
    let finger_links: usize = if follower { 2 } else { 1 };
    let finger_mass = LINK_MASS_KG[4] * 2.0 / finger_links as f64;
    let mprops = [
        None,
        Some(MassProperties::new(
            v3(0.0, 0.0, 0.03),
            LINK_MASS_KG[0] as f32,
            v3(1e-4, 1e-4, 1e-4),
        )),
        Some(MassProperties::new(
            (j3 - j2) * 0.5,
            LINK_MASS_KG[1] as f32,
            rod_inertia(LINK_MASS_KG[1], upper_len, 2),
        )),
        Some(MassProperties::new(
            v3(FOREARM_M / 2.0, 0.0, 0.0),
            LINK_MASS_KG[2] as f32,
            rod_inertia(LINK_MASS_KG[2], FOREARM_M, 0),
        )),
        Some(MassProperties::new(
            v3(0.06, 0.0, 0.0),
            wrist_mass as f32,
            rod_inertia(wrist_mass, 0.1, 0),
        )),
        Some(MassProperties::new(
            Vector::ZERO,
            finger_mass as f32,
            v3(1e-6, 1e-6, 1e-6),
        )),
        Some(MassProperties::new(
            Vector::ZERO,
            finger_mass as f32,
            v3(1e-6, 1e-6, 1e-6),
        )),
    ];
    let mut bodies = [RigidBodyHandle::invalid(); 7];
    for k in 0..5 + finger_links {
        let builder = if k == 0 {
            RigidBodyBuilder::fixed()
        } else {
            RigidBodyBuilder::dynamic()
        };
        let mut builder = builder.translation(origins[k]).can_sleep(false);
        if let Some(m) = mprops[k] {
            builder = builder.additional_mass_properties(m);
        }
        bodies[k] = world.bodies.insert(builder);
    }
    let spec = RobotSpec::open_manipulator_x();
    let lim = |j: usize| {
        [
            spec.arms[0].joints[j].lower_rad as f32,
            spec.arms[0].joints[j].upper_rad as f32,
        ]
    };
    let axes = [Vector::Z, Vector::Y, Vector::Y, Vector::Y];
    for j in 0..4 {
        let joint = RevoluteJointBuilder::new(axes[j])
            .local_anchor1(origins[j + 1] - origins[j])
            .local_anchor2(Vector::ZERO)
            .limits(lim(j))
            .contacts_enabled(false);
        world
            .multibody_joints
            .insert(bodies[j], bodies[j + 1], joint, true);
    }
    let max_travel = (omx::finger_travel_m(5.1)) as f32;
    for (k, inward) in [
        (5, Vector::new(0.0, -1.0, 0.0)),
        (6, Vector::new(0.0, 1.0, 0.0)),
    ]
    .into_iter()
    .take(finger_links)
    {
        let joint = PrismaticJointBuilder::new(inward)
            .local_anchor1(origins[k] - j4)
            .local_anchor2(Vector::ZERO)
            .limits([0.0, max_travel])
            .contacts_enabled(false);
        world
            .multibody_joints
            .insert(bodies[4], bodies[k], joint, true);
    }
    let mut fingers = None;
    if follower {
        let grey = [60, 60, 70];
        let blue = [40, 90, 200];
        let mut add =
            |world: &mut PhysicsWorld,
             body: RigidBodyHandle,
             builder: ColliderBuilder,
             rgb: Rgb| attach_drawn(world, drawables, body, builder, rgb);
        add(
            world,
            bodies[0],
            ColliderBuilder::cuboid(0.03, 0.03, 0.008).translation(v3(0.0, 0.0, 0.008)),
            grey,
        );
        add(
            world,
            bodies[1],
            ColliderBuilder::cuboid(0.02, 0.02, 0.025).translation(v3(0.0, 0.0, 0.03)),
            grey,
        );
        let tilt = (UPPER_ARM_M[0].atan2(UPPER_ARM_M[1])) as f32;
        add(
            world,
            bodies[2],
            ColliderBuilder::cuboid(0.013, 0.013, (upper_len / 2.0) as f32)
                .translation((j3 - j2) * 0.5)
                .rotation(Vector::new(0.0, tilt, 0.0)),
            blue,
        );
        add(
            world,
            bodies[3],
            ColliderBuilder::cuboid((FOREARM_M / 2.0) as f32, 0.013, 0.013).translation(v3(
                FOREARM_M / 2.0,
                0.0,
                0.0,
            )),
            blue,
        );
        add(
            world,
            bodies[4],
            ColliderBuilder::cuboid(0.04, 0.045, 0.012).translation(v3(0.045, 0.0, 0.0)),
            grey,
        );
        let pad = ColliderBuilder::cuboid(0.02, pad_half as f32, 0.012).friction(1.0);
        let l = add(world, bodies[5], pad.clone(), [30, 30, 30]);
        let r = add(world, bodies[6], pad, [30, 30, 30]);
        fingers = Some([l, r]);
    }
    Arm {
        bodies,
        fingers,
        finger_links,
        torque_nm: [0.0; ARM_DOF],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Joint-space PD with the identified gravity model holds a pose; a constant gripper torque
    /// squeezes the cup to the angle the wall stiffness predicts.
    #[test]
    fn pd_holds_pose_and_grip_compresses_cup() {
        let mut cell = CupStackingCell::new(3);
        let layout = cell.layout();
        let cup = Vector3::new(layout.pick_m[0], layout.pick_m[1], 0.045);
        let radial = Vector3::new(cup.x, cup.y, 0.0).normalize();
        let ik = |p: Vector3<f64>| {
            omx::inverse_kinematics_within_limits(&p, 0.1)
                .expect("reachable")
                .0
        };
        let high = ik(cup - 0.07 * radial + Vector3::new(0.0, 0.0, 0.08));
        let pre = ik(cup - 0.07 * radial);
        let q_goal = ik(cup);
        let (mut q, mut v) = ([0.0; ARM_DOF], [0.0; ARM_DOF]);
        let mut grip_tau = -0.2;
        for step in 0..6000 {
            cell.read(Role::Follower, &mut q, &mut v);
            let smooth = |x: f64| {
                let s = x.clamp(0.0, 1.0);
                s * s * (3.0 - 2.0 * s)
            };
            let t = step as f64 / 1000.0;
            let (a, b, c) = (smooth(t), smooth(t - 1.0), smooth(t - 2.0));
            let qa = [q[0], q[1], q[2], q[3]];
            let g = omx::gravity_torque_nm(&qa, 9.81);
            let mut tau = [0.0; ARM_DOF];
            for j in 0..4 {
                let qd = a * high[j] + b * (pre[j] - high[j]) + c * (q_goal[j] - pre[j]);
                tau[j] = g[j] + 60.0 * (qd - q[j]) - 3.0 * v[j];
            }
            if step > 3000 {
                grip_tau = 0.17;
            }
            tau[4] = grip_tau;
            cell.set_torques(Role::Follower, &tau);
            cell.step();
            if step % 500 == 0 {
                eprintln!(
                    "t={:.2} F={:?} grip={:.3} fingers={:?} comp={:.4} cup={:?} ee={:?}",
                    cell.time_s(),
                    cell.finger_forces_n(),
                    q[4],
                    cell.fingers_on_cup(),
                    cell.cup_compression_m(),
                    cell.cup_centre_m().as_slice(),
                    omx::grip_centre_m(&[q[0], q[1], q[2], q[3]]).as_slice()
                );
            }
        }
        cell.read(Role::Follower, &mut q, &mut v);
        for j in 0..4 {
            assert!(
                (q[j] - q_goal[j]).abs() < 0.05,
                "joint {j}: {} vs {}",
                q[j],
                q_goal[j]
            );
        }
        assert_eq!(cell.fingers_on_cup(), [true, true]);
        let predicted = omx::gripper_angle_rad(CUP_WIDTH_M)
            + 0.17 / (CUP_WALL_STIFFNESS_N_M * omx::GRIPPER_GAP_PER_RAD_M.powi(2));
        eprintln!("grip angle {} predicted {predicted}", q[4]);
        assert!((q[4] - predicted).abs() < 0.03);
    }
}

#[cfg(test)]
mod cup_tests {
    use super::*;

    /// Squeezing the halves with ±F compresses the wall by F/k.
    #[test]
    fn cup_wall_compresses_by_force_over_stiffness() {
        let mut cell = CupStackingCell::new(5);
        let f = 5.0_f32;
        for _ in 0..1500 {
            let axis = cell.world.bodies[cell.cup[0]].rotation() * Vector::Y;
            let c0 = cell.world.bodies[cell.cup[0]].center_of_mass();
            let c1 = cell.world.bodies[cell.cup[1]].center_of_mass();
            cell.world.bodies[cell.cup[0]].reset_forces(true);
            cell.world.bodies[cell.cup[1]].reset_forces(true);
            cell.world.bodies[cell.cup[0]].add_force_at_point(-axis * f, c0, true);
            cell.world.bodies[cell.cup[1]].add_force_at_point(axis * f, c1, true);
            cell.step();
        }
        let expected = f64::from(f) / CUP_WALL_STIFFNESS_N_M;
        let comp = cell.cup_compression_m();
        assert!(
            (comp - expected).abs() < 0.2 * expected,
            "compression {comp} vs {expected}"
        );
    }
}

impl crate::cell::Cell for CupStackingCell {
    fn spec(&self) -> &RobotSpec {
        &self.spec
    }
    fn time_s(&self) -> f64 {
        CupStackingCell::time_s(self)
    }
    fn read_joints(&self, role: Role, angle: &mut [f64], velocity: &mut [f64]) {
        let (mut q, mut v) = ([0.0; ARM_DOF], [0.0; ARM_DOF]);
        self.read(role, &mut q, &mut v);
        angle[..ARM_DOF].copy_from_slice(&q);
        velocity[..ARM_DOF].copy_from_slice(&v);
    }
    fn set_joint_torques(&mut self, role: Role, torque_nm: &[f64]) {
        let t: [f64; ARM_DOF] = std::array::from_fn(|j| torque_nm[j]);
        self.set_torques(role, &t);
    }
    fn step_world(&mut self) {
        self.step();
    }
    fn gravity_model_nm(&self, angle: &[f64], out: &mut [f64]) {
        let g = omx::gravity_torque_nm(&[angle[0], angle[1], angle[2], angle[3]], 9.81);
        out[..4].copy_from_slice(&g);
        out[4] = 0.0;
    }
    fn nominal_inertia_kg_m2(&self) -> Vec<f64> {
        omx::NOMINAL_INERTIA_KG_M2.to_vec()
    }
    fn viscous_friction_nm_s(&self) -> f64 {
        omx::VISCOUS_FRICTION_NM_S
    }
    fn gripper_contact(&self) -> bool {
        self.fingers_on_cup().iter().any(|b| *b)
    }
}
