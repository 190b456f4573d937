//! Black-box test of `bilat-edge run --takeover-after` (DAgger-style data): the perfect
//! policy of `closed_loop_replay.rs` drives a lockstep trial, and at the set sim time the
//! simulated operator takes over from wherever the arm is — once with the cup in the grip
//! (the operator feels the grip settle, then lifts, carries and places it), once during the
//! reach (the operator re-plans the whole pick) — and finishes the task by teleoperation. Each
//! takeover is a demonstration of its own: finished, stacked, its clock starting at the
//! takeover, the leader starting on the follower's pose, the instructed grip. The same on the
//! bimanual sponge cell, taken over with the sponge in both grips, on the table and lifted.
#![allow(missing_docs)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use bilat_schemas::episode::mcap_files;
use bilat_schemas::msg::{EpisodeMeta, Image, JointState};

mod common;
use common::replay::{ReplayBrain, demonstration, grasp_torque_nm, topic};
use common::{bin, text, tmp};

/// One lockstep trial of `task` served by `brain`, taken over at `after_s`; its `--json`
/// outcome.
fn taken_over_trial(
    brain: &ReplayBrain,
    leader: &[JointState],
    (task, robot, instruction, seed): (&str, &str, &str, &str),
    after_s: f64,
    out: &Path,
    takeovers: &Path,
) -> serde_json::Value {
    let child = Command::new(bin("bilat-edge"))
        .args(["run", "--lockstep", "--json", "--task", task])
        .args(["--instruction", instruction, "--robot-id", robot])
        .args(["--seed", seed, "--trials", "1", "--wait-brain-s", "20"])
        .args(["--takeover-after", &after_s.to_string()])
        .arg("--takeover-out")
        .arg(takeovers)
        .args(["--connect", &brain.endpoint, "--out"])
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn bilat-edge run --takeover-after");
    brain.serve(leader, instruction, Duration::from_mins(6));
    let output = child.wait_with_output().expect("edge exits");
    let log = text(&output);
    assert!(output.status.success(), "{log}");
    assert!(log.contains("1/1 takeovers finished the task"), "{log}");
    String::from_utf8_lossy(&output.stdout)
        .lines()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or_else(|| panic!("no JSON trial line:\n{log}"))
}

/// Checks one takeover's demonstration; returns its file.
fn check_demonstration(trial: &serde_json::Value, phase: &str, takeovers: &Path) -> PathBuf {
    let k = &trial["takeover"];
    assert_eq!(k["phase"], serde_json::json!(phase), "{trial}");
    assert_eq!(k["success"], serde_json::json!(true), "{trial}");
    let (began, at) = (
        k["began_s"].as_f64().expect("began_s"),
        k["at_s"].as_f64().expect("at_s"),
    );
    assert!(at > began && at - began <= 1.5 + 1e-9, "{trial}");
    let path = PathBuf::from(k["path"].as_str().expect("path"));
    assert_eq!(
        mcap_files(takeovers).expect("takeover dir"),
        vec![path.clone()]
    );
    assert!(
        mcap_files(&takeovers.join("failed")).map_or(true, |f| f.is_empty()),
        "a failed takeover was set aside"
    );

    let meta: Vec<EpisodeMeta> = topic(&path, "/episode/meta");
    let m = meta.last().expect("final meta");
    assert!(m.finished && m.success, "{m:?}");
    assert_eq!(m.mode, "takeover");
    assert!(
        m.stage_time_s
            .iter()
            .all(|t| *t >= 0.0 && *t < m.duration_s),
        "{m:?}"
    );
    let follower: Vec<JointState> = topic(&path, "/follower/joint_state");
    let leader: Vec<JointState> = topic(&path, "/leader/joint_state");
    assert_eq!(follower.len(), leader.len());
    assert_eq!(
        follower[0].header.stamp.as_secs_f64(),
        0.0,
        "the clock starts at the takeover"
    );
    let ticks = (m.duration_s * 1000.0).round() as usize;
    assert!(
        follower.len().abs_diff(ticks) <= 1,
        "{} ticks in {} s",
        follower.len(),
        m.duration_s
    );
    // The leader was brought to the follower's pose before the operator's hand took it.
    for (l, f) in leader[0].position.iter().zip(&follower[0].position) {
        assert!(
            (l - f).abs() < 0.03,
            "leader {:?}, follower {:?}",
            leader[0].position,
            follower[0].position
        );
    }
    let frames: Vec<Image> = topic(&path, "/camera/overhead");
    assert_eq!(
        frames.len(),
        ticks.div_ceil(10),
        "one frame per 10 ms from the first tick"
    );
    path
}

#[test]
fn the_operator_takes_a_trial_over_and_finishes_it_as_a_demonstration() {
    let robot = "takeover-1";
    let (instruction, seed) = ("strongly grasp the cup", "7");
    let demo_dir = tmp("takeover-demo");
    let (demo, leader) = demonstration("cup-stacking", instruction, 7, &demo_dir);
    let meta: Vec<EpisodeMeta> = topic(&demo, "/episode/meta");
    let grasped_s = meta.last().expect("meta").grasp_start_s;
    assert!(grasped_s > 2.0, "grasp at {grasped_s} s");

    let brain = ReplayBrain::start(28_000, robot);
    let id = ("cup-stacking", robot, instruction, seed);

    // With the cup in the grip: the operator feels the grip settle, lifts, carries, places.
    let (out, takeovers) = (tmp("takeover-run-grip"), tmp("takeover-grip"));
    let trial = taken_over_trial(&brain, &leader, id, grasped_s + 0.3, &out, &takeovers);
    let held = check_demonstration(&trial, "close", &takeovers);
    let grip_nm = grasp_torque_nm(&held, &[4]);
    assert!(
        (0.15..0.20).contains(&grip_nm),
        "the strong operator's grip: {grip_nm} N·m"
    );
    // The trial's own recording stays in --out, with the trial's clock.
    let runs = mcap_files(&out).expect("out");
    assert_eq!(runs.len(), 1, "{runs:?}");
    assert!(
        runs[0]
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with("run-"))
    );

    // During the reach: the operator re-plans the pick.
    let (out, takeovers) = (tmp("takeover-run-reach"), tmp("takeover-reach"));
    let trial = taken_over_trial(&brain, &leader, id, 1.0, &out, &takeovers);
    check_demonstration(&trial, "reach", &takeovers);
}

#[test]
fn the_operator_takes_a_sponge_trial_over_with_both_hands_and_twists_it() {
    let robot = "takeover-sponge-1";
    let (instruction, seed) = ("softly twist the sponge", "1");
    let demo_dir = tmp("takeover-sponge-demo");
    let (demo, leader) = demonstration("sponge-twisting", instruction, 1, &demo_dir);
    let meta: Vec<EpisodeMeta> = topic(&demo, "/episode/meta");
    let m = meta.last().expect("meta");
    let (grabbed_s, lifted_s) = (m.grasp_start_s, m.stage_time_s[1]);
    assert!(grabbed_s > 2.0 && lifted_s > grabbed_s, "{m:?}");

    // With the sponge in both grips: the operator feels them settle, lifts, twists, holds.
    let brain = ReplayBrain::start(28_100, robot);
    let id = ("sponge-twisting", robot, instruction, seed);
    let (out, takeovers) = (tmp("takeover-sponge-run"), tmp("takeover-sponge"));
    let trial = taken_over_trial(&brain, &leader, id, grabbed_s + 0.3, &out, &takeovers);
    let held = check_demonstration(&trial, "close", &takeovers);
    let grip_nm = grasp_torque_nm(&held, &[6, 13]);
    assert!(
        (0.04..0.09).contains(&grip_nm),
        "the soft operator's grips: {grip_nm} N·m"
    );

    // With the sponge lifted but not twisted (where the trained policies stop): the operator
    // holds it up there while the grips settle, then twists it.
    let (out, takeovers) = (tmp("takeover-sponge-run-up"), tmp("takeover-sponge-up"));
    let trial = taken_over_trial(&brain, &leader, id, lifted_s + 0.2, &out, &takeovers);
    check_demonstration(&trial, "close", &takeovers);
}
