//! `bilat-edge bench [--task …]`: controller tick for all joints of the task's robot,
//! simulation step with and without the task's cameras, collection real-time factor and
//! recorded bytes per second. Prints figures; asserts nothing.

use std::hint::black_box;
use std::time::Instant;

use bilat_schemas::keys::RobotId;
use bilat_sim::camera::Renderer;
use bilat_sim::cell::Cell;
use bilat_sim::sponge::SpongeTwistingCell;
use bilat_sim::world::{CupStackingCell, Role};

use crate::collect::{CollectConfig, Task, run_episode};
use crate::controller::{BilateralConfig, BilateralController};

/// Runs the benchmarks of one task's cell and prints a table.
pub fn run(task: Task, camera_width: usize, camera_height: usize) -> anyhow::Result<()> {
    println!("bilat-edge bench --task {} (one thread)", task.name());
    match task {
        Task::CupStacking => bench_cell(task, CupStackingCell::new(1), camera_width, camera_height),
        Task::SpongeTwisting => bench_cell(
            task,
            SpongeTwistingCell::new(1),
            camera_width,
            camera_height,
        ),
    }
}

fn bench_cell<C: Cell>(
    task: Task,
    mut cell: C,
    camera_width: usize,
    camera_height: usize,
) -> anyhow::Result<()> {
    let spec = cell.spec().clone();
    let dof = spec.dof();
    // Controller tick: 4ch + DOB + RFOB for leader and follower, every joint.
    let cfg = BilateralConfig::default();
    let mut c = BilateralController::new(
        &cfg,
        &cell.nominal_inertia_kg_m2(),
        cell.viscous_friction_nm_s(),
    )?;
    let n = 200_000;
    let (mut ql, qf, g) = (vec![0.1; dof], vec![0.12; dof], vec![0.0; dof]);
    let t0 = Instant::now();
    for i in 0..n {
        ql[0] = (f64::from(i) * 1e-3).sin();
        black_box(c.tick(black_box(&ql), black_box(&qf), &g, &g));
    }
    let tick_ns = t0.elapsed().as_nanos() as f64 / f64::from(n);
    println!(
        "  controller tick ({} joints, leader + follower):  {tick_ns:8.0} ns",
        2 * dof
    );
    let mut gout = vec![0.0; dof];
    let t0 = Instant::now();
    for i in 0..n {
        ql[0] = (f64::from(i) * 1e-3).sin();
        cell.gravity_model_nm(black_box(&ql), &mut gout);
        black_box(&gout);
    }
    println!(
        "  gravity model ({} arm(s)):                      {:8.0} ns",
        spec.arms.len(),
        t0.elapsed().as_nanos() as f64 / f64::from(n)
    );

    // Simulation step without cameras: both roles hold their pose with the gravity model.
    let steps = 5000;
    let (mut q, mut v, mut tau) = (vec![0.0; dof], vec![0.0; dof], vec![0.0; dof]);
    let t0 = Instant::now();
    for _ in 0..steps {
        for role in [Role::Leader, Role::Follower] {
            cell.read_joints(role, &mut q, &mut v);
            cell.gravity_model_nm(&q, &mut tau);
            cell.set_joint_torques(role, &tau);
        }
        cell.step_world();
    }
    let step_us = t0.elapsed().as_secs_f64() * 1e6 / f64::from(steps);
    println!(
        "  sim step (1 ms, {} arms + scene), no cameras:   {step_us:8.1} µs",
        2 * spec.arms.len()
    );
    let cams = task.cameras();
    let mut r = Renderer::new(&cell, camera_width, camera_height);
    let mut img = vec![0u8; 3 * camera_width * camera_height];
    let frames = 400;
    let t0 = Instant::now();
    for k in 0..frames {
        r.render(&cell, &cams[k % cams.len()], &mut img);
    }
    let frame_us = t0.elapsed().as_secs_f64() * 1e6 / frames as f64;
    println!(
        "  camera frame {camera_width}x{camera_height}:                             {frame_us:8.1} µs"
    );
    let with_cams = step_us + frame_us * cams.len() as f64 / 10.0;
    println!(
        "  sim step with {} cameras at 100 Hz (amortised):  {with_cams:8.1} µs  ({:.0}× real time)",
        cams.len(),
        1000.0 / with_cams
    );

    // Whole collection: one episode with recording (no Zenoh), wall vs sim time.
    let dir = std::env::temp_dir().join(format!("bilat-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let instruction = match task {
        Task::CupStacking => "softly grasp the cup",
        Task::SpongeTwisting => "softly twist the sponge",
    };
    let mut cc = CollectConfig::new(task, instruction, dir.clone(), RobotId::new("bench")?);
    cc.camera_width = camera_width;
    cc.camera_height = camera_height;
    cc.force = true;
    let intent = cc.validate()?;
    let o = run_episode(&cc, intent, 0, None, &|_, _, _| {})?;
    println!(
        "  collection (control + sim + cameras + MCAP): {:.1} s sim in {:.2} s wall = {:.1}× real time",
        o.duration_s,
        o.wall_s,
        o.duration_s / o.wall_s
    );
    println!(
        "  recorded: {} messages, {:.2} MB, {:.0} kB per simulated second",
        o.recording.messages,
        o.recording.bytes as f64 / 1e6,
        o.recording.bytes as f64 / 1e3 / o.duration_s
    );
    let f = o.fidelity;
    println!(
        "  bilateral fidelity (soft episode): free-motion RMS |θl−θf| {:.4} rad, max {:.4} rad; grasp: mean |τl+τf| {:.4} N·m vs follower grip {:.4} N·m",
        f.free_motion_rms_rad, f.max_position_error_rad, f.grasp_force_error_nm, f.grasp_torque_nm
    );
    std::fs::remove_dir_all(&dir).ok();
    Ok(())
}
