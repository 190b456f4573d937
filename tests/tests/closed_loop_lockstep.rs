//! Black-box test of `bilat-edge run --lockstep` (trials in sim time): with the perfect
//! policy of `closed_loop_replay.rs` (a stand-in brain answering every observation with a
//! recorded demonstration's leader), every observation is answered and executed, no tick is
//! counted late, the cup is stacked, and two trials on the same seed record the same follower
//! trajectory to the last bit — a real-time trial depends on when each chunk happened to
//! arrive, a lockstep one only on the seed and the policy.
#![allow(missing_docs)]

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use bilat_schemas::msg::JointState;

mod common;
use common::replay::{ReplayBrain, only_mcap, topic};
use common::{bin, collect, text, tmp};

/// One lockstep trial served by `brain`: its `--json` outcome, the observations answered, and
/// the follower stream it recorded.
fn lockstep_trial(
    brain: &ReplayBrain,
    leader: &[JointState],
    (robot, instruction, seed): (&str, &str, &str),
    out: &Path,
) -> (serde_json::Value, u32, Vec<JointState>) {
    let duration = (leader.len() as f64 / 1000.0 + 1.0).to_string();
    let child = Command::new(bin("bilat-edge"))
        .args(["run", "--lockstep", "--json"])
        .args(["--instruction", instruction, "--robot-id", robot])
        .args(["--seed", seed, "--trials", "1"])
        .args(["--max-duration-s", &duration, "--wait-brain-s", "20"])
        .args(["--connect", &brain.endpoint, "--out"])
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn bilat-edge run --lockstep");
    let answered = brain.serve(leader, instruction, Duration::from_mins(2));
    let output = child.wait_with_output().expect("edge exits");
    let log = text(&output);
    assert!(output.status.success(), "{log}");
    assert!(
        log.contains("1/1 trials stacked the cup"),
        "the replayed demonstration did not stack the cup in lockstep:\n{log}"
    );
    assert!(log.contains("lockstep (sim time)"), "{log}");
    let trial: serde_json::Value = String::from_utf8_lossy(&output.stdout)
        .lines()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or_else(|| panic!("no JSON trial line:\n{log}"));
    let follower = topic(&only_mcap(out), "/follower/joint_state");
    (trial, answered, follower)
}

#[test]
fn lockstep_trials_answer_every_observation_and_replay_exactly() {
    let robot = "lockstep-1";
    let (instruction, seed) = ("strongly grasp the cup", "7");
    let demo_dir = tmp("lockstep-demo");
    collect(
        "cup-stacking",
        instruction,
        1,
        seed.parse().expect("seed"),
        &demo_dir,
    );
    let leader: Vec<JointState> = topic(&only_mcap(&demo_dir), "/leader/joint_state");
    assert!(leader.len() > 5000);

    let brain = ReplayBrain::start(26_000, robot);
    let runs: Vec<_> = ["lockstep-run-a", "lockstep-run-b"]
        .iter()
        .map(|name| lockstep_trial(&brain, &leader, (robot, instruction, seed), &tmp(name)))
        .collect();

    for (trial, answered, follower) in &runs {
        println!("trial: {trial}");
        assert_eq!(trial["lockstep"], serde_json::json!(true));
        assert_eq!(trial["late_ticks"], serde_json::json!(0));
        assert_eq!(trial["dropped"], serde_json::json!(0));
        // One observation per 10 ms of the trial, each answered, and each answer taken or
        // rejected (the demonstration's leader opens the gripper faster than the edge's
        // velocity limit at the release: those chunks are rejected, in real time too).
        let duration = trial["duration_s"].as_f64().expect("duration_s");
        let expected = (duration * 100.0).ceil() as u32;
        assert!(
            answered.abs_diff(expected) <= 1,
            "{answered} observations answered in {duration} s (expected {expected})"
        );
        let (accepted, rejected) = (
            trial["chunks_accepted"].as_u64().expect("chunks_accepted"),
            trial["chunks_rejected"].as_u64().expect("chunks_rejected"),
        );
        assert_eq!(accepted + rejected, u64::from(*answered), "{trial}");
        assert!(rejected < u64::from(*answered) / 20, "{trial}");
        assert!(!follower.is_empty());
    }
    let (a, b) = (&runs[0].2, &runs[1].2);
    assert_eq!(a.len(), b.len(), "the two trials ran different lengths");
    for (x, y) in a.iter().zip(b) {
        assert_eq!(x.header.stamp, y.header.stamp);
        assert_eq!(
            (&x.position, &x.velocity, &x.effort),
            (&y.position, &y.velocity, &y.effort),
            "the lockstep trials diverged at {:.3} s",
            x.header.stamp.as_secs_f64()
        );
    }
}
