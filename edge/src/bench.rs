//! `bilat-edge bench`: controller tick, simulation step with and without cameras, collection
//! real-time factor and recorded bytes per second. Prints figures; asserts nothing.

use std::hint::black_box;
use std::time::Instant;

use bilat_schemas::keys::RobotId;
use bilat_sim::camera::{Renderer, cup_cell_cameras};
use bilat_sim::omx;
use bilat_sim::world::{ARM_DOF, CupStackingCell, Role};

use crate::collect::{CollectConfig, Task, gravity, run_episode};
use crate::controller::{BilateralConfig, BilateralController};

/// Runs the benchmarks and prints a table.
pub fn run(camera_width: usize, camera_height: usize) -> anyhow::Result<()> {
    println!("bilat-edge bench (one thread)");
    // Controller tick: 4ch + DOB + RFOB for both arms, all joints.
    let cfg = BilateralConfig::default();
    let mut c = BilateralController::new(
        &cfg,
        &omx::NOMINAL_INERTIA_KG_M2,
        omx::VISCOUS_FRICTION_NM_S,
    )?;
    let n = 200_000;
    let (mut ql, qf, g) = ([0.1; ARM_DOF], [0.12; ARM_DOF], [0.0; ARM_DOF]);
    let t0 = Instant::now();
    for i in 0..n {
        ql[0] = (i as f64 * 1e-3).sin();
        black_box(c.tick(black_box(&ql), black_box(&qf), &g, &g));
    }
    let tick_ns = t0.elapsed().as_nanos() as f64 / f64::from(n);
    println!(
        "  controller tick ({} joints, leader + follower): {tick_ns:8.0} ns",
        2 * ARM_DOF
    );
    let t0 = Instant::now();
    for i in 0..n {
        ql[0] = (i as f64 * 1e-3).sin();
        black_box(gravity(black_box(&ql)));
    }
    println!(
        "  gravity model (one arm):                       {:8.0} ns",
        t0.elapsed().as_nanos() as f64 / f64::from(n)
    );

    // Simulation step without cameras.
    let mut cell = CupStackingCell::new(1);
    let steps = 5000;
    let t0 = Instant::now();
    for _ in 0..steps {
        cell.set_torques(Role::Follower, &[0.0, -0.3, -0.2, -0.05, 0.0]);
        cell.step();
    }
    let step_us = t0.elapsed().as_secs_f64() * 1e6 / f64::from(steps);
    println!("  sim step (1 ms, two arms + cups), no cameras:  {step_us:8.1} µs");
    // Cameras.
    let cams = cup_cell_cameras();
    let mut r = Renderer::new(&cell, camera_width, camera_height);
    let mut img = vec![0u8; 3 * camera_width * camera_height];
    let frames = 300;
    let t0 = Instant::now();
    for k in 0..frames {
        r.render(&cell, &cams[k % cams.len()], &mut img);
    }
    let frame_us = t0.elapsed().as_secs_f64() * 1e6 / frames as f64;
    println!(
        "  camera frame {camera_width}x{camera_height}:                          {frame_us:8.1} µs"
    );
    let with_cams = step_us + frame_us * cams.len() as f64 / 10.0;
    println!(
        "  sim step with {} cameras at 100 Hz (amortised): {with_cams:8.1} µs  ({:.0}× real time)",
        cams.len(),
        1000.0 / with_cams
    );

    // Whole collection: one episode with recording (no Zenoh), wall vs sim time.
    let dir = std::env::temp_dir().join(format!("bilat-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let mut cc = CollectConfig::new(
        Task::CupStacking,
        "softly grasp the cup",
        dir.clone(),
        RobotId::new("bench")?,
    );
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
