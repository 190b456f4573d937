//! The sponge-twisting cell: two torque-driven ALPHA-α follower arms facing each other across a
//! table with a deformable sponge between them, and two identical leader arms that touch
//! nothing.
//!
//! * Arms are multibodies built from [`crate::alpha`]'s geometry, driven only by joint torques
//!   (the same pieces as the cup cell: [`crate::physics`]). The left arm's base is at
//!   `x = −ARM_BASE_X_M` facing +x, the right arm's at `+ARM_BASE_X_M` facing −x.
//! * The gripper motor (joint7) drives two prismatic fingers through a DOF coupling, as on the
//!   OpenManipulator-X; its angle is `alpha::gripper_angle_rad(gap)`.
//! * The sponge is a block lying along x. Each half (left, right) is a core body with two pads
//!   (the +y and the −y half of the block's section), each on a prismatic spring-damper across
//!   the grip axis (y)
//!   (`SPONGE_PAD_STIFFNESS_N_M`): a grip compresses the half by `2F/k`, so soft and strong grips
//!   end at clearly different joint7 angles and torques. The two cores are joined at the
//!   middle by a compliant joint: twist about the sponge axis with `SPONGE_TWIST_STIFFNESS_NM_RAD`,
//!   bending and stretching on stiffer springs, shear locked. A held end turns with the hand
//!   only as far as the squeeze (friction, and the normal force moving to the block's edges)
//!   can carry the twist spring's torque: a grip too weak for it slips, the end turning less
//!   than the hand.
//! * Fixed 1 ms step; the world is built only from the seed, so a seed replays exactly.

use bilat_schemas::robot::RobotSpec;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

use crate::alpha::{self, ARM_JOINTS, REVOLUTE_JOINTS};
use crate::camera::{Camera, Mount, Scene};
use crate::cell::Cell;
use crate::physics::{self, GRAVITY_M_S2, attach_drawn, new_world, rod_inertia, to_na, v3};
use crate::world::{Drawable, Rgb, Role};

/// Distance of each arm's base from the cell centre along x [m].
pub const ARM_BASE_X_M: f64 = 0.38;
/// Sponge length along x [m].
pub const SPONGE_LENGTH_M: f64 = 0.20;
/// Sponge width across the grip axis, uncompressed [m]: 59 mm, so the fingers meet it at
/// joint7 ≈ 3.05 rad.
pub const SPONGE_WIDTH_M: f64 = 0.059;
/// Sponge height [m].
pub const SPONGE_HEIGHT_M: f64 = 0.045;
/// Height of the sponge axis when it rests on the table [m].
pub const SPONGE_REST_Z_M: f64 = SPONGE_HEIGHT_M / 2.0;
/// Stiffness of each pad across the grip [N/m]. With the gripper transmission a half
/// compresses at `g²·k/2` ≈ 0.60 N·m/rad of joint7 (measured ≈ 0.66 with the contacts): ~0.075 N·m (soft)
/// and ~0.20 N·m (strong) differ by ~0.2 rad.
pub const SPONGE_PAD_STIFFNESS_N_M: f64 = 3000.0;
/// Damping of each pad [N·s/m].
pub const SPONGE_PAD_DAMPING_N_S_M: f64 = 50.0;
/// Twist stiffness between the two halves about the sponge axis [N·m/rad].
pub const SPONGE_TWIST_STIFFNESS_NM_RAD: f64 = 0.015;
/// Twist damping [N·m·s/rad].
pub const SPONGE_TWIST_DAMPING_NM_S: f64 = 0.001;
/// Bending stiffness between the halves [N·m/rad].
pub const SPONGE_BEND_STIFFNESS_NM_RAD: f64 = 1.0;
/// Bending damping [N·m·s/rad].
pub const SPONGE_BEND_DAMPING_NM_S: f64 = 0.01;
/// Stretch stiffness between the halves along the axis [N/m].
pub const SPONGE_STRETCH_STIFFNESS_N_M: f64 = 600.0;
/// Stretch damping [N·s/m].
pub const SPONGE_STRETCH_DAMPING_N_S_M: f64 = 3.0;
/// Mass of one pad [kg] and of one core [kg] (a kitchen sponge is ~20 g).
pub const SPONGE_PAD_MASS_KG: f64 = 0.004;
/// Mass of one core [kg].
pub const SPONGE_CORE_MASS_KG: f64 = 0.003;
/// Where the operator grips each half: this far in from the sponge's end [m].
pub const GRIP_INSET_M: f64 = 0.04;
/// PGS iterations per substep of the sponge cell's solver (see [`SpongeTwistingCell::new`]).
pub const SPONGE_PGS_ITERATIONS: usize = 8;
/// Friction coefficient of finger pads and sponge (foam on a gripper pad).
///
/// Was 1.5 until session 21. With it, a hand yawed a few hundredths of a radian against the
/// sponge's axis (each arm's base yaw reaches a sponge a centimetre off the bases' line, so
/// the two hands meet it in a slight chevron) wedged its half between the fingers' corners and
/// the half kept creeping further round in the grip under a steady squeeze (0.06–0.09 rad):
/// a solver effect of sticking corner contacts, the finger couple pushing it back at ~0.5 N·m
/// while it turned. The fingers then stood ~5 mm wider than the squeezed sponge, the strong
/// grip's angle 0.25 rad short (teleoperated strong demonstrations 35 % in the angle band over
/// seeds 0–11). At 0.7–0.9 the half slides into line with the fingers: strong 99 %, soft
/// 100 % in band over seeds 0–23, every demonstration twisted, and the scripted twist's ends
/// turn with the hands (0.82 of their turn at 1.5). 8 PGS iterations are still needed (at 4
/// the strong angle is 14 % in band).
pub const SPONGE_FRICTION: f32 = 0.8;

/// Where the sponge lies in one episode (from the seed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpongeLayout {
    /// Centre of the sponge on the table [m] (x, y).
    pub centre_m: [f64; 2],
}

impl SpongeLayout {
    /// Nominal layout ± a centimetre from the seed.
    pub fn from_seed(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5B0_46E5);
        Self {
            centre_m: [
                rng.random_range(-0.01..0.01),
                rng.random_range(-0.012..0.012),
            ],
        }
    }

    /// World grip point of arm `arm` (0 = left, 1 = right) on the resting sponge [m].
    pub fn grip_point_m(&self, arm: usize) -> Vector3<f64> {
        let s = if arm == 0 { -1.0 } else { 1.0 };
        Vector3::new(
            self.centre_m[0] + s * (SPONGE_LENGTH_M / 2.0 - GRIP_INSET_M),
            self.centre_m[1],
            SPONGE_REST_Z_M,
        )
    }
}

/// World position of arm `arm`'s base and its yaw (0 = left facing +x, 1 = right facing −x).
pub fn arm_base(arm: usize) -> (Vector3<f64>, f64) {
    if arm == 0 {
        (Vector3::new(-ARM_BASE_X_M, 0.0, 0.0), 0.0)
    } else {
        (Vector3::new(ARM_BASE_X_M, 0.0, 0.0), std::f64::consts::PI)
    }
}

/// A world point in arm `arm`'s base frame.
pub fn to_base_frame(arm: usize, p: &Vector3<f64>) -> Vector3<f64> {
    let (b, yaw) = arm_base(arm);
    let d = p - b;
    let (s, c) = (-yaw).sin_cos();
    Vector3::new(c * d.x - s * d.y, s * d.x + c * d.y, d.z)
}

/// One simulated ALPHA-α arm.
#[derive(Debug, Clone)]
struct AlphaArm {
    /// Base (fixed), links 1–6, then 1 or 2 finger links (the first `len` entries; fixed
    /// size so that stepping never allocates).
    bodies: [RigidBodyHandle; 9],
    /// Bodies in use.
    len: usize,
    /// Finger colliders (follower only).
    fingers: Option<[ColliderHandle; 2]>,
    /// Last torques applied [N·m].
    torque_nm: [f64; ARM_JOINTS],
}

impl AlphaArm {
    fn finger_bodies(&self) -> &[RigidBodyHandle] {
        &self.bodies[1 + REVOLUTE_JOINTS..self.len]
    }

    fn all_bodies(&self) -> &[RigidBodyHandle] {
        &self.bodies[..self.len]
    }
}

/// The sponge-twisting cell.
pub struct SpongeTwistingCell {
    world: PhysicsWorld,
    leaders: [AlphaArm; 2],
    followers: [AlphaArm; 2],
    /// Cores of the left and right half.
    cores: [RigidBodyHandle; 2],
    /// Pad colliders per half (+y, −y).
    pads: [[ColliderHandle; 2]; 2],
    table: ColliderHandle,
    layout: SpongeLayout,
    drawables: Vec<Drawable>,
    spec: RobotSpec,
    /// Actuator limits of every joint in spec order [N·m].
    torque_limits_nm: [f64; 2 * ARM_JOINTS],
    steps: u64,
}

impl SpongeTwistingCell {
    /// Builds the cell for a seed: the sponge's position varies by about a centimetre.
    pub fn new(seed: u64) -> Self {
        let layout = SpongeLayout::from_seed(seed);
        let mut world = new_world();
        // A light sponge squeezed between heavy fingers, the two fingers of each hand coupled
        // by a multibody constraint: more PGS iterations per substep. Measured (a scripted
        // grasp at a constant 0.18 N·m, seeds 0–9): with 4 the strong grip's angle ranged
        // 3.21–3.78 rad — in half the seeds one hand's coupling gave way, the sponge pitched
        // 0.6 rad and that gripper closed on nothing — with 8 it is 3.43–3.45 in nine of ten
        // (3.32 in one); with 1 a soft grip let the block tip in the grip during the lift.
        world.integration_parameters.num_internal_pgs_iterations = SPONGE_PGS_ITERATIONS;
        let mut drawables = Vec::new();
        let table_body = world
            .bodies
            .insert(RigidBodyBuilder::fixed().translation(v3(0.0, 0.0, -0.01)));
        let table = world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(0.6, 0.35, 0.01).friction(0.6),
            table_body,
            &mut world.bodies,
        );
        drawables.push(Drawable {
            collider: table,
            rgb: [150, 120, 90],
        });
        let followers = [0, 1].map(|a| build_arm(&mut world, a, true, &mut drawables));
        let leaders = [0, 1].map(|a| build_arm(&mut world, a, false, &mut drawables));

        // The sponge: two halves (core + two pads on springs), joined at the middle.
        let half_len = SPONGE_LENGTH_M / 4.0;
        let mut cores = [RigidBodyHandle::invalid(); 2];
        let mut pads = [[ColliderHandle::invalid(); 2]; 2];
        let sponge_groups = InteractionGroups::all()
            .with_memberships(Group::GROUP_4)
            .with_filter(!Group::GROUP_4);
        for (h, side) in [-1.0, 1.0].into_iter().enumerate() {
            let centre = v3(
                layout.centre_m[0] + side * half_len,
                layout.centre_m[1],
                SPONGE_REST_Z_M + 1e-4,
            );
            let core = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .translation(centre)
                    .can_sleep(false)
                    .additional_mass_properties(MassProperties::new(
                        Vector::ZERO,
                        SPONGE_CORE_MASS_KG as f32,
                        v3(1e-6, 2e-6, 2e-6),
                    )),
            );
            cores[h] = core;
            for (k, s) in [1.0, -1.0].into_iter().enumerate() {
                let pad = world.bodies.insert(
                    RigidBodyBuilder::dynamic()
                        .translation(centre)
                        .can_sleep(false)
                        .additional_mass_properties(MassProperties::new(
                            v3(0.0, s * SPONGE_WIDTH_M / 4.0, 0.0),
                            SPONGE_PAD_MASS_KG as f32,
                            v3(1e-6, 3e-6, 3e-6),
                        )),
                );
                let hull = ColliderBuilder::cuboid(
                    half_len as f32,
                    (SPONGE_WIDTH_M / 4.0) as f32,
                    (SPONGE_HEIGHT_M / 2.0) as f32,
                )
                .translation(v3(0.0, s * SPONGE_WIDTH_M / 4.0, 0.0))
                .density(0.0)
                .friction(SPONGE_FRICTION)
                .collision_groups(sponge_groups);
                let c = world
                    .colliders
                    .insert_with_parent(hull, pad, &mut world.bodies);
                drawables.push(Drawable {
                    collider: c,
                    rgb: [240, 200, 60],
                });
                pads[h][k] = c;
                let joint = PrismaticJointBuilder::new(Vector::Y)
                    .local_anchor1(Vector::ZERO)
                    .local_anchor2(Vector::ZERO)
                    .limits([-0.012, 0.012])
                    .motor_model(MotorModel::ForceBased)
                    .motor_position(
                        0.0,
                        SPONGE_PAD_STIFFNESS_N_M as f32,
                        SPONGE_PAD_DAMPING_N_S_M as f32,
                    )
                    .contacts_enabled(false);
                world.impulse_joints.insert(core, pad, joint, true);
            }
        }
        // The middle: shear locked; stretch, twist and bending on springs.
        let mut middle = GenericJointBuilder::new(JointAxesMask::LIN_Y | JointAxesMask::LIN_Z)
            .local_anchor1(v3(half_len, 0.0, 0.0))
            .local_anchor2(v3(-half_len, 0.0, 0.0))
            .contacts_enabled(false);
        for (axis, k, d) in [
            (
                JointAxis::LinX,
                SPONGE_STRETCH_STIFFNESS_N_M,
                SPONGE_STRETCH_DAMPING_N_S_M,
            ),
            (
                JointAxis::AngX,
                SPONGE_TWIST_STIFFNESS_NM_RAD,
                SPONGE_TWIST_DAMPING_NM_S,
            ),
            (
                JointAxis::AngY,
                SPONGE_BEND_STIFFNESS_NM_RAD,
                SPONGE_BEND_DAMPING_NM_S,
            ),
            (
                JointAxis::AngZ,
                SPONGE_BEND_STIFFNESS_NM_RAD,
                SPONGE_BEND_DAMPING_NM_S,
            ),
        ] {
            middle = middle
                .motor_model(axis, MotorModel::ForceBased)
                .motor_position(axis, 0.0, k as f32, d as f32);
        }
        world
            .impulse_joints
            .insert(cores[0], cores[1], middle, true);

        let mut cell = Self {
            world,
            leaders,
            followers,
            cores,
            pads,
            table,
            layout,
            drawables,
            spec: RobotSpec::alpha_alpha(),
            torque_limits_nm: std::array::from_fn(|i| {
                RobotSpec::alpha_alpha()
                    .joints()
                    .nth(i)
                    .map_or(0.0, |j| j.max_torque_nm)
            }),
            steps: 0,
        };
        cell.finish_multibodies();
        cell
    }

    fn finish_multibodies(&mut self) {
        let g = alpha::GRIPPER_GAP_PER_RAD_M;
        let finger_mass_eff = 2.0 * alpha::GRIPPER_INERTIA_KG_M2 / (g * g);
        for arm in self.leaders.iter().chain(&self.followers) {
            let fingers = arm.finger_bodies().len();
            let per_link = 2.0 / fingers as f64;
            let armature: Vec<f64> = (0..arm.len)
                .map(|k| match k {
                    0 => 0.0,
                    1..=REVOLUTE_JOINTS => alpha::ARMATURE_KG_M2[k - 1],
                    _ => per_link * (finger_mass_eff - alpha::FINGER_MASS_KG),
                })
                .collect();
            let f = arm.finger_bodies();
            let pair = (f.len() == 2).then(|| (f[0], f[1]));
            physics::finish_arm_multibody(&mut self.world, arm.all_bodies(), &armature, pair);
        }
    }

    /// Sponge position of this episode.
    pub fn layout(&self) -> SpongeLayout {
        self.layout
    }

    /// Simulated time [s].
    pub fn time_s(&self) -> f64 {
        self.steps as f64 * physics::STEP_S
    }

    fn arms(&self, role: Role) -> &[AlphaArm; 2] {
        match role {
            Role::Leader => &self.leaders,
            Role::Follower => &self.followers,
        }
    }

    /// Joint angles [rad] and velocities [rad/s] of one arm (7 values each).
    pub fn read_arm(&self, role: Role, arm: usize, angle: &mut [f64], velocity: &mut [f64]) {
        let a = &self.arms(role)[arm];
        for j in 0..REVOLUTE_JOINTS {
            (angle[j], velocity[j]) = physics::link_coord(&self.world, a.bodies[j + 1]);
        }
        (angle[6], velocity[6]) = physics::gripper_reading(
            &self.world,
            a.finger_bodies(),
            alpha::GRIPPER_OPEN_RAD,
            alpha::GRIPPER_GAP_PER_RAD_M,
        );
    }

    fn apply_arm_forces(&mut self, role: Role, arm: usize) {
        let (mut q, mut v) = ([0.0; ARM_JOINTS], [0.0; ARM_JOINTS]);
        self.read_arm(role, arm, &mut q, &mut v);
        let a = self.arms(role)[arm].clone();
        physics::reset_forces(&mut self.world, a.all_bodies());
        let tau: [f64; ARM_JOINTS] =
            std::array::from_fn(|j| a.torque_nm[j] - alpha::VISCOUS_FRICTION_NM_S * v[j]);
        for (j, ax) in alpha::JOINT_AXES.iter().enumerate() {
            physics::apply_joint_torque(
                &mut self.world,
                a.bodies[j],
                a.bodies[j + 1],
                v3(ax[0], ax[1], ax[2]),
                tau[j],
            );
        }
        physics::apply_finger_forces(
            &mut self.world,
            a.bodies[REVOLUTE_JOINTS],
            a.finger_bodies(),
            Vector::new(0.0, -1.0, 0.0),
            tau[6],
            alpha::GRIPPER_GAP_PER_RAD_M,
        );
    }

    /// Centre of the sponge [m] (mean of the cores).
    pub fn sponge_centre_m(&self) -> Vector3<f64> {
        0.5 * (self.core_position_m(0) + self.core_position_m(1))
    }

    /// Position of one half's core [m].
    pub fn core_position_m(&self, half: usize) -> Vector3<f64> {
        self.world
            .bodies
            .get(self.cores[half])
            .map_or(Vector3::zeros(), |b| to_na(b.translation()))
    }

    /// Twist of the right half relative to the left about the sponge's axis [rad] (swing-twist
    /// decomposition of the relative rotation; positive = right-handed about the left core's +x).
    pub fn sponge_twist_rad(&self) -> f64 {
        let (Some(l), Some(r)) = (
            self.world.bodies.get(self.cores[0]),
            self.world.bodies.get(self.cores[1]),
        ) else {
            return 0.0;
        };
        let rel = l.rotation().inverse() * *r.rotation();
        let a = 2.0 * f64::from(rel.x).atan2(f64::from(rel.w));
        (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
    }

    /// Roll of a half's core about the world x axis [rad] (how far that end has been turned).
    pub fn core_roll_rad(&self, half: usize) -> f64 {
        self.world.bodies.get(self.cores[half]).map_or(0.0, |b| {
            let q = b.rotation();
            2.0 * f64::from(q.x).atan2(f64::from(q.w))
        })
    }

    /// Compression of one half across the grip (rest width − current width) [m].
    pub fn compression_m(&self, half: usize) -> f64 {
        let p = |c: ColliderHandle| {
            self.world
                .colliders
                .get(c)
                .and_then(Collider::parent)
                .and_then(|b| self.world.bodies.get(b))
                .map_or(Vector3::zeros(), |b| to_na(b.translation()))
        };
        let (a, b) = (p(self.pads[half][0]), p(self.pads[half][1]));
        // The +y pad sits at +y of the −y pad at rest; compression brings them through each
        // other, so measure along the core's y axis.
        let axis = self
            .world
            .bodies
            .get(self.cores[half])
            .map_or(Vector3::y(), |c| to_na(c.rotation() * Vector::Y));
        -(a - b).dot(&axis)
    }

    /// For each follower arm, whether each of its two fingers touches the sponge.
    pub fn fingers_on_sponge(&self) -> [[bool; 2]; 2] {
        std::array::from_fn(|a| {
            let Some(f) = self.followers[a].fingers else {
                return [false; 2];
            };
            std::array::from_fn(|k| {
                self.pads
                    .iter()
                    .flatten()
                    .any(|p| physics::touching(&self.world, f[k], *p))
            })
        })
    }

    /// Normal force of each finger of each follower arm on the sponge [N].
    pub fn finger_forces_n(&self) -> [[f64; 2]; 2] {
        std::array::from_fn(|a| {
            let Some(f) = self.followers[a].fingers else {
                return [0.0; 2];
            };
            std::array::from_fn(|k| {
                self.pads
                    .iter()
                    .flatten()
                    .map(|p| physics::contact_force_n(&self.world, f[k], *p))
                    .sum()
            })
        })
    }

    /// Whether any part of the sponge touches the table.
    pub fn sponge_on_table(&self) -> bool {
        self.pads
            .iter()
            .flatten()
            .any(|p| physics::touching(&self.world, self.table, *p))
    }
}

impl Scene for SpongeTwistingCell {
    fn drawables(&self) -> &[Drawable] {
        &self.drawables
    }
    fn colliders(&self) -> &ColliderSet {
        &self.world.colliders
    }
    fn wrist_pose(&self, arm: usize) -> Pose {
        self.followers
            .get(arm)
            .and_then(|a| self.world.bodies.get(a.bodies[REVOLUTE_JOINTS]))
            .map_or(Pose::IDENTITY, |b| *b.position())
    }
}

impl Cell for SpongeTwistingCell {
    fn spec(&self) -> &RobotSpec {
        &self.spec
    }
    fn time_s(&self) -> f64 {
        SpongeTwistingCell::time_s(self)
    }
    fn read_joints(&self, role: Role, angle: &mut [f64], velocity: &mut [f64]) {
        for a in 0..2 {
            let r = a * ARM_JOINTS..(a + 1) * ARM_JOINTS;
            self.read_arm(role, a, &mut angle[r.clone()], &mut velocity[r]);
        }
    }
    fn set_joint_torques(&mut self, role: Role, torque_nm: &[f64]) {
        let limits = self.torque_limits_nm;
        let arms = match role {
            Role::Leader => &mut self.leaders,
            Role::Follower => &mut self.followers,
        };
        for (a, arm) in arms.iter_mut().enumerate() {
            for j in 0..ARM_JOINTS {
                let i = a * ARM_JOINTS + j;
                arm.torque_nm[j] = torque_nm[i].clamp(-limits[i], limits[i]);
            }
        }
    }
    fn step_world(&mut self) {
        for role in [Role::Leader, Role::Follower] {
            for a in 0..2 {
                self.apply_arm_forces(role, a);
            }
        }
        self.world.step();
        self.steps += 1;
    }
    fn gravity_model_nm(&self, angle: &[f64], out: &mut [f64]) {
        for a in 0..2 {
            let r = a * ARM_JOINTS..(a + 1) * ARM_JOINTS;
            alpha::gravity_torque_nm(&angle[r.clone()], GRAVITY_M_S2, &mut out[r.clone()]);
            out[r.end - 1] = 0.0;
        }
    }
    fn nominal_inertia_kg_m2(&self) -> Vec<f64> {
        [alpha::NOMINAL_INERTIA_KG_M2; 2].concat()
    }
    fn viscous_friction_nm_s(&self) -> f64 {
        alpha::VISCOUS_FRICTION_NM_S
    }
    fn gripper_contact(&self) -> bool {
        self.fingers_on_sponge().iter().flatten().any(|b| *b)
    }
}

/// The sponge cell's four cameras: overhead, side, left gripper, right gripper.
pub fn sponge_cell_cameras() -> Vec<Camera> {
    let wrist = |name: &str, arm: usize| Camera {
        name: name.into(),
        mount: Mount::Wrist {
            arm,
            // Above the hand, looking forward and down at the grip.
            eye: [0.0, 0.0, 0.06],
            target: [0.12, 0.0, 0.0],
        },
        fov_rad: 1.4,
    };
    vec![
        Camera {
            name: "overhead".into(),
            mount: Mount::World {
                eye: [0.0, 0.0, 0.8],
                target: [0.0, 0.0, 0.0],
            },
            fov_rad: 1.1,
        },
        Camera {
            name: "side".into(),
            mount: Mount::World {
                eye: [0.05, -0.75, 0.32],
                target: [0.0, 0.0, 0.05],
            },
            fov_rad: 1.0,
        },
        wrist("left_gripper", 0),
        wrist("right_gripper", 1),
    ]
}

/// Builds one ALPHA-α multibody at the zero pose on its base; the follower gets colliders.
/// Leaders stand 1 m behind the table (they touch nothing, nothing draws them).
fn build_arm(
    world: &mut PhysicsWorld,
    arm: usize,
    follower: bool,
    drawables: &mut Vec<Drawable>,
) -> AlphaArm {
    let (base, yaw) = arm_base(arm);
    let base = if follower {
        base
    } else {
        base + Vector3::new(0.0, 1.0, 0.0)
    };
    let base_pose = Pose::from_parts(
        v3(base.x, base.y, base.z),
        Rotation::from_rotation_z(yaw as f32),
    );
    // Joint origins in the base frame at zero angles.
    let mut origins = vec![Vector::ZERO];
    for o in alpha::JOINT_OFFSETS_M {
        let last = *origins.last().unwrap_or(&Vector::ZERO);
        origins.push(last + v3(o[0], o[1], o[2]));
    }
    let grip = origins[REVOLUTE_JOINTS] + v3(alpha::HAND_M, 0.0, 0.0);
    let pad_half = 0.006;
    let finger_y = (alpha::GRIPPER_GAP_OPEN_M / 2.0 + pad_half) as f32;
    let finger_links = if follower { 2 } else { 1 };
    for k in 0..finger_links {
        let s = if k == 0 { 1.0 } else { -1.0 };
        origins.push(grip + Vector::new(0.0, s * finger_y, 0.0));
    }
    let m = alpha::LINK_MASS_KG;
    let com = |k: usize| {
        let c = alpha::LINK_COM_M[k];
        v3(c[0], c[1], c[2])
    };
    let mprops: Vec<Option<MassProperties>> = (0..origins.len())
        .map(|k| match k {
            0 => None,
            1 => Some(MassProperties::new(
                com(0),
                m[0] as f32,
                v3(5e-4, 5e-4, 5e-4),
            )),
            2 => Some(MassProperties::new(
                com(1),
                m[1] as f32,
                rod_inertia(m[1], alpha::UPPER_ARM_M, 2),
            )),
            3..=6 => Some(MassProperties::new(
                com(k - 1),
                m[k - 1] as f32,
                rod_inertia(m[k - 1], 0.1, 0),
            )),
            _ => Some(MassProperties::new(
                Vector::ZERO,
                (alpha::FINGER_MASS_KG * 2.0 / finger_links as f64) as f32,
                v3(1e-6, 1e-6, 1e-6),
            )),
        })
        .collect();
    let mut bodies = Vec::with_capacity(origins.len());
    for (k, o) in origins.iter().enumerate() {
        let builder = if k == 0 {
            RigidBodyBuilder::fixed()
        } else {
            RigidBodyBuilder::dynamic()
        };
        let mut builder = builder
            .pose(Pose::from_parts(
                base_pose.transform_point(*o),
                base_pose.rotation,
            ))
            .can_sleep(false);
        if let Some(mp) = mprops[k] {
            builder = builder.additional_mass_properties(mp);
        }
        bodies.push(world.bodies.insert(builder));
    }
    let spec = RobotSpec::alpha_alpha();
    for j in 0..REVOLUTE_JOINTS {
        let js = &spec.arms[arm].joints[j];
        let ax = alpha::JOINT_AXES[j];
        let joint = RevoluteJointBuilder::new(v3(ax[0], ax[1], ax[2]))
            .local_anchor1(origins[j + 1] - origins[j])
            .local_anchor2(Vector::ZERO)
            .limits([js.lower_rad as f32, js.upper_rad as f32])
            .contacts_enabled(false);
        world
            .multibody_joints
            .insert(bodies[j], bodies[j + 1], joint, true);
    }
    let hand = REVOLUTE_JOINTS;
    let max_travel = (0.5
        * (alpha::GRIPPER_GAP_OPEN_M - alpha::gripper_gap_m(alpha::GRIPPER_CLOSED_RAD)))
        as f32;
    for k in 0..finger_links {
        let inward = if k == 0 {
            Vector::new(0.0, -1.0, 0.0)
        } else {
            Vector::new(0.0, 1.0, 0.0)
        };
        let b = hand + 1 + k;
        let joint = PrismaticJointBuilder::new(inward)
            .local_anchor1(origins[b] - origins[hand])
            .local_anchor2(Vector::ZERO)
            .limits([0.0, max_travel])
            .contacts_enabled(false);
        world
            .multibody_joints
            .insert(bodies[hand], bodies[b], joint, true);
    }
    let mut fingers = None;
    if follower {
        let grey: Rgb = [60, 60, 70];
        let colour: Rgb = if arm == 0 {
            [40, 90, 200]
        } else {
            [200, 70, 60]
        };
        let mut add =
            |world: &mut PhysicsWorld,
             body: RigidBodyHandle,
             builder: ColliderBuilder,
             rgb: Rgb| attach_drawn(world, drawables, body, builder, rgb);
        add(
            world,
            bodies[0],
            ColliderBuilder::cuboid(0.04, 0.04, 0.012).translation(v3(0.0, 0.0, 0.012)),
            grey,
        );
        add(
            world,
            bodies[1],
            ColliderBuilder::cuboid(0.025, 0.025, 0.04).translation(v3(0.0, 0.0, 0.045)),
            grey,
        );
        add(
            world,
            bodies[2],
            ColliderBuilder::cuboid(0.016, 0.016, (alpha::UPPER_ARM_M / 2.0) as f32)
                .translation(v3(0.0, 0.0, alpha::UPPER_ARM_M / 2.0)),
            colour,
        );
        for (b, len) in [(3, alpha::FOREARM_A_M), (4, alpha::FOREARM_B_M)] {
            add(
                world,
                bodies[b],
                ColliderBuilder::cuboid((len / 2.0) as f32, 0.015, 0.015).translation(v3(
                    len / 2.0,
                    0.0,
                    0.0,
                )),
                colour,
            );
        }
        add(
            world,
            bodies[5],
            ColliderBuilder::cuboid(0.02, 0.02, 0.02).translation(v3(0.02, 0.0, 0.0)),
            grey,
        );
        // Palm: its front face 60 mm behind the grip centre, 20 mm clear of the sponge's end.
        add(
            world,
            bodies[hand],
            ColliderBuilder::cuboid(0.015, 0.062, 0.012).translation(v3(0.015, 0.0, 0.0)),
            grey,
        );
        // Finger pads 40 mm tall: they cover most of the sponge's round section.
        let pad = ColliderBuilder::cuboid(0.03, pad_half as f32, 0.02).friction(SPONGE_FRICTION);
        let l = add(world, bodies[hand + 1], pad.clone(), [30, 30, 30]);
        let r = add(world, bodies[hand + 2], pad, [30, 30, 30]);
        fingers = Some([l, r]);
    }
    let len = bodies.len();
    let mut fixed = [RigidBodyHandle::invalid(); 9];
    fixed[..len].copy_from_slice(&bodies);
    AlphaArm {
        bodies: fixed,
        len,
        fingers,
        torque_nm: [0.0; ARM_JOINTS],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What a scripted grasp-lift-twist with joint-space PD did.
    #[derive(Debug)]
    struct Trial {
        /// Mean gripper angle of both arms while held, lifted, before twisting [rad].
        grip_angle_rad: f64,
        /// Mean compression of both halves at the same time [m].
        compression_m: f64,
        /// Relative roll of the two hands at the end [rad].
        hand_twist_rad: f64,
        /// Twist of the sponge at the end [rad].
        sponge_twist_rad: f64,
        /// Sponge centre height at the end [m].
        height_m: f64,
    }

    /// Joint-space PD + the identified gravity model drive both followers through grasp, lift
    /// and a twist of ±`twist_rad` per hand, squeezing with a constant `grip_nm`.
    fn grasp_lift_twist(seed: u64, grip_nm: f64, twist_rad: f64) -> Trial {
        let mut cell = SpongeTwistingCell::new(seed);
        let layout = cell.layout();
        let goals = |arm: usize| {
            let grip = to_base_frame(arm, &layout.grip_point_m(arm));
            let back = grip - Vector3::new(0.07, 0.0, 0.0);
            let ik = |p: Vector3<f64>, roll: f64| {
                alpha::inverse_kinematics(&p, 0.0, roll).expect("reachable")
            };
            [
                ik(back + Vector3::new(0.0, 0.0, 0.08), 0.0),
                ik(back, 0.0),
                ik(grip, 0.0),
                ik(grip, 0.0),
                ik(grip + Vector3::new(0.0, 0.0, 0.10), 0.0),
                ik(grip + Vector3::new(0.0, 0.0, 0.10), twist_rad),
            ]
        };
        let plan = [goals(0), goals(1)];
        let times = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let kp = [200.0, 200.0, 150.0, 80.0, 80.0, 80.0];
        let kd = [8.0, 8.0, 6.0, 2.0, 2.0, 2.0];
        let (mut q, mut v, mut g) = ([0.0; 14], [0.0; 14], [0.0; 14]);
        let mut tau = [0.0; 14];
        let (mut angle_sum, mut comp_sum, mut n) = (0.0, 0.0, 0.0);
        let mut hand_roll = [0.0; 2];
        for step in 0..8000 {
            let t = f64::from(step) / 1000.0;
            cell.read_joints(Role::Follower, &mut q, &mut v);
            cell.gravity_model_nm(&q, &mut g);
            for arm in 0..2 {
                let o = 7 * arm;
                // Piecewise min-jerk between the waypoints, starting at zero.
                let mut qd = [0.0; 6];
                let mut from = [0.0; 6];
                let mut t0 = 0.0;
                for (w, &t1) in plan[arm].iter().zip(&times) {
                    let s = physics::min_jerk((t - t0) / (t1 - t0));
                    for j in 0..6 {
                        qd[j] = from[j] + s * (w[j] - from[j]);
                    }
                    if t < t1 {
                        break;
                    }
                    from = *w;
                    t0 = t1;
                }
                for j in 0..6 {
                    tau[o + j] = g[o + j] + kp[j] * (qd[j] - q[o + j]) - kd[j] * v[o + j];
                }
                tau[o + 6] = if t < times[2] {
                    (0.05 * (1.3 - q[o + 6]) - 0.005 * v[o + 6]).clamp(-0.2, 0.2)
                } else if q[o + 6] < 2.8 {
                    // Close at a steady speed until the fingers meet the sponge.
                    (0.05 * (2.0 - v[o + 6])).min(grip_nm.max(0.03))
                } else {
                    grip_nm
                };
                hand_roll[arm] = q[o + 5];
            }
            cell.set_joint_torques(Role::Follower, &tau);
            cell.step_world();
            if (5.0..6.0).contains(&t) {
                angle_sum += q[6] + q[13];
                comp_sum += cell.compression_m(0) + cell.compression_m(1);
                n += 2.0;
            }
        }
        Trial {
            grip_angle_rad: angle_sum / n,
            compression_m: comp_sum / n,
            hand_twist_rad: hand_roll[0] + hand_roll[1],
            sponge_twist_rad: cell.sponge_twist_rad(),
            height_m: cell.sponge_centre_m().z,
        }
    }

    /// A strong grip squeezes the sponge more and closes the gripper further than a soft one;
    /// both hold it through the twist (its ends turn with the hands).
    #[test]
    fn strong_grip_compresses_more_and_both_hold_the_twist() {
        let soft = grasp_lift_twist(1, 0.075, 0.45);
        let strong = grasp_lift_twist(1, 0.2, 0.45);
        eprintln!("soft {soft:?}\nstrong {strong:?}");
        assert!(
            strong.compression_m > 2.0 * soft.compression_m && soft.compression_m > 0.001,
            "{soft:?} {strong:?}"
        );
        assert!(
            strong.grip_angle_rad - soft.grip_angle_rad > 0.12,
            "{soft:?} {strong:?}"
        );
        for t in [&soft, &strong] {
            assert!(t.height_m > 0.08, "the sponge stays lifted: {t:?}");
            // Measured 1.00 for both grips with SPONGE_FRICTION 0.8 (0.82 at 1.5, when the
            // halves crept round in the fingers; the weak grip of
            // `too_weak_grip_slips_under_twist` stays under 0.7).
            assert!(
                t.sponge_twist_rad.abs() > 0.95 * t.hand_twist_rad.abs(),
                "the ends turn with the hands: {t:?}"
            );
        }
    }

    /// A grip far below "soft" cannot carry the twist: the ends turn less than the hands.
    #[test]
    fn too_weak_grip_slips_under_twist() {
        let weak = grasp_lift_twist(1, 0.001, 0.6);
        eprintln!("weak {weak:?}");
        assert!(weak.hand_twist_rad.abs() > 1.15, "{weak:?}");
        assert!(
            weak.sponge_twist_rad.abs() < 0.7 * weak.hand_twist_rad.abs(),
            "{weak:?}"
        );
    }

    #[test]
    fn base_frame_round_trips_and_arms_face_each_other() {
        let p = Vector3::new(0.05, -0.02, 0.03);
        let l = to_base_frame(0, &p);
        let r = to_base_frame(1, &p);
        assert!((l - Vector3::new(0.05 + ARM_BASE_X_M, -0.02, 0.03)).norm() < 1e-12);
        assert!((r - Vector3::new(ARM_BASE_X_M - 0.05, 0.02, 0.03)).norm() < 1e-12);
        let layout = SpongeLayout::from_seed(3);
        let g = [0, 1].map(|a| to_base_frame(a, &layout.grip_point_m(a)));
        assert!(g.iter().all(|p| p.x > 0.25 && p.x < 0.36), "{g:?}");
    }
}
