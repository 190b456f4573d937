//! Black-box test of autonomous execution on the bimanual sponge cell with a perfect policy
//! (the pattern of `closed_loop_replay.rs`): `bilat-edge collect --task sponge-twisting`
//! records one demonstration, this test serves its leader trajectory (all 14 ALPHA-α joints)
//! as the policy over Zenoh on loopback, and `bilat-edge run --task sponge-twisting` on the
//! same seed must grab, lift and twist the sponge, recording 84 values per tick (2 roles × 14
//! joints × θ, θ̇, τ) like a demonstration.
#![allow(missing_docs)]

use std::process::{Command, Stdio};
use std::time::Duration;

use bilat_schemas::msg::{EpisodeMeta, JointState};
use bilat_schemas::robot::RobotSpec;

mod common;
use common::replay::{ReplayBrain, demonstration, grasp_torque_nm, only_mcap, topic};
use common::{bin, text, tmp};

#[test]
fn replaying_a_sponge_demonstration_through_the_closed_loop_twists_the_sponge() {
    let robot = "sponge-replay-1";
    // Seed 0: its demonstration holds the grip to the end (twisted at 9.55 s, released at
    // 11.36 s). Seed 1's lets go 0.32 s after the twist counts (9.40 / 9.72 s), so a replay
    // whose follower lags a few milliseconds loses the grip before the twist has been held
    // for `TWIST_HOLD_S`, and the test failed about one run in two.
    let (instruction, seed) = ("strongly twist the sponge", "0");
    let spec = RobotSpec::alpha_alpha();
    let dof = spec.dof();
    assert_eq!(dof, 14);
    let demo_dir = tmp("sponge-replay-demo");
    let (demo, leader) = demonstration(
        "sponge-twisting",
        instruction,
        seed.parse().expect("seed"),
        &demo_dir,
    );
    assert_eq!(leader[0].position.len(), dof);

    let brain = ReplayBrain::start(24_000, robot);
    let out = tmp("sponge-replay-run");
    let duration = (leader.len() as f64 / 1000.0 + 1.0).to_string();
    let child = Command::new(bin("bilat-edge"))
        .args([
            "run",
            "--task",
            "sponge-twisting",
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
            "--json",
            "--connect",
            &brain.endpoint,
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
    // The outcome by stage, as `--json` reports it.
    let trial: serde_json::Value = String::from_utf8_lossy(&output.stdout)
        .lines()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or_else(|| panic!("no JSON trial line:\n{log}"));
    println!("trial: {trial}");
    assert_eq!(
        trial["stage_names"],
        serde_json::json!(["grab", "lift", "twist"])
    );
    let stages = trial["stages"].as_array().expect("stages");
    assert!(
        stages.iter().all(serde_json::Value::is_f64),
        "the replayed demonstration did not reach every stage: {stages:?}\n{log}"
    );
    assert!(
        log.contains("1/1 trials twisted the sponge"),
        "the replayed demonstration did not twist the sponge:\n{log}"
    );
    // The edge's chunk check rejects any chunk with a torque beyond the spec's actuator limit.
    // The demonstration's leader τ̂ (the operator's hand, as the RFOB sees it) can exceed it,
    // and then the perfect policy's chunks covering that moment are rejected and the follower
    // holds: allowed only when the demonstration itself explains it, and only briefly.
    let limits: Vec<f64> = spec.joints().map(|j| j.max_torque_nm).collect();
    let (mut worst, mut worst_at) = (0.0f64, (0usize, 0.0f64));
    for js in &leader {
        for (k, (tau, lim)) in js.effort.iter().zip(&limits).enumerate() {
            if tau.abs() / lim > worst {
                worst = tau.abs() / lim;
                worst_at = (k, js.header.stamp.as_secs_f64());
            }
        }
    }
    let (rejected, hold_s) = (
        trial["chunks_rejected"].as_u64().expect("chunks_rejected"),
        trial["hold_s"].as_f64().expect("hold_s"),
    );
    println!(
        "demonstration leader torque peaks at {worst:.2}× the limit ({} at {:.3} s); \
         {rejected} chunks rejected, hold {hold_s:.3} s",
        spec.joint_names()[worst_at.0],
        worst_at.1
    );
    assert!(
        rejected == 0 || worst > 1.0,
        "{rejected} chunks rejected although the demonstration stays within the torque limits\n{log}"
    );
    assert!(hold_s < 1.5, "held {hold_s:.3} s\n{log}");

    // Recorded like a demonstration: every tick carries leader (the reference) and follower,
    // θ, θ̇ and τ of all 14 joints: 84 values.
    let run = only_mcap(&out);
    let names = spec.joint_names();
    let run_leader: Vec<JointState> = topic(&run, "/leader/joint_state");
    let run_follower: Vec<JointState> = topic(&run, "/follower/joint_state");
    assert!(run_leader.len() > 3000, "{} ticks", run_leader.len());
    assert_eq!(run_leader.len(), run_follower.len());
    for (l, f) in run_leader.iter().zip(&run_follower) {
        assert_eq!(l.header.stamp, f.header.stamp);
        let values: usize = [l, f]
            .iter()
            .map(|js| {
                assert_eq!(js.name, names);
                js.position.len() + js.velocity.len() + js.effort.len()
            })
            .sum();
        assert_eq!(values, 84);
    }
    let meta: Vec<EpisodeMeta> = topic(&run, "/episode/meta");
    let m = meta.last().expect("final meta");
    assert!(m.finished && m.success, "{m:?}");
    assert_eq!(m.mode, "autonomous");
    assert_eq!(m.task, "sponge-twisting");

    // Both grippers squeeze as in the demonstration.
    let grippers = spec.gripper_indices();
    assert_eq!(grippers.len(), 2);
    let (g_run, g_demo) = (
        grasp_torque_nm(&run, &grippers),
        grasp_torque_nm(&demo, &grippers),
    );
    println!("grasp-window gripper torque: run {g_run:.4} N·m, demonstration {g_demo:.4} N·m");
    assert!(
        (g_run - g_demo).abs() < 0.2 * g_demo,
        "grip {g_run:.4} N·m in the replay, {g_demo:.4} in the demonstration"
    );
}
