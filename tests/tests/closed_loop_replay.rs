//! Black-box test of the autonomous execution path with a perfect policy: the test records a
//! demonstration with `bilat-edge collect`, then acts as the brain for `bilat-edge run` on the
//! same seed, answering every observation with the demonstration's own leader trajectory from
//! the observation's time on (what an ideal ACT would predict). The follower then runs the
//! follower half of the 4ch law on those references, blended and interpolated like any chunks,
//! and must stack the cup with the demonstration's grip. This separates "the edge executes
//! chunks correctly" from "the policy predicts good chunks".
#![allow(missing_docs)]

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

mod common;
use common::replay::{ReplayBrain, demonstration, grasp_torque_nm, only_mcap};
use common::{bin, text, tmp};

#[test]
fn replaying_a_demonstration_through_the_closed_loop_stacks_the_cup() {
    let robot = "replay-1";
    let (instruction, seed) = ("strongly grasp the cup", "7");
    let demo_dir = tmp("replay-demo");
    let (demo, leader) = demonstration(
        "cup-stacking",
        instruction,
        seed.parse().expect("seed"),
        &demo_dir,
    );

    let brain = ReplayBrain::start(22_000, robot);
    let endpoint = brain.endpoint.clone();

    let out = tmp("replay-run");
    let duration = (leader.len() as f64 / 1000.0 + 1.0).to_string();
    let child = Command::new(bin("bilat-edge"))
        .args([
            "run",
            "--instruction",
            instruction,
            "--robot-id",
            robot,
            "--seed",
            seed,
            "--trials",
            "1",
            "--max-duration-s",
            &duration,
            "--wait-brain-s",
            "20",
            "--connect",
            &endpoint,
            "--out",
        ])
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn bilat-edge run");

    let answered = brain.serve(&leader, instruction, Duration::from_mins(2));
    let output = child.wait_with_output().expect("edge exits");
    let log = text(&output);
    assert!(output.status.success(), "{log}");
    assert!(answered > 500, "answered {answered}\n{log}");
    assert!(
        log.contains("1/1 trials stacked the cup"),
        "the replayed demonstration did not stack the cup:\n{log}"
    );
    // The grip of the replay matches the demonstration's: mean follower gripper torque in
    // the grasp window.
    let grip = |path: &Path| grasp_torque_nm(path, &[4]);
    let run = only_mcap(&out);
    let (g_run, g_demo) = (grip(&run), grip(&demo));
    assert!(
        (g_run - g_demo).abs() < 0.2 * g_demo,
        "grip {g_run:.4} N·m in the replay, {g_demo:.4} in the demonstration"
    );
}
