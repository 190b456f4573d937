//! Black-box test of `bilat-edge run --lockstep` (trials in sim time): with the perfect
//! policy of `closed_loop_replay.rs` (a stand-in brain answering every observation with a
//! recorded demonstration's leader), every observation is answered and executed, no tick is
//! counted late, the cup is stacked, and two trials on the same seed record the same follower
//! trajectory to the last bit — a real-time trial depends on when each chunk happened to
//! arrive, a lockstep one only on the seed and the policy. With `--lockstep-latency-ms` the
//! chunks apply that long after their observation: the follower starts later by as much.
#![allow(missing_docs)]

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use bilat_schemas::msg::{EdgeStatus, JointState};

mod common;
use common::replay::{ReplayBrain, demonstration, only_mcap, topic};
use common::{bin, text, tmp};

/// What one lockstep trial gave.
struct Trial {
    /// Its `--json` outcome.
    outcome: serde_json::Value,
    /// Observations the stand-in brain answered.
    answered: u32,
    /// The follower stream it recorded.
    follower: Vec<JointState>,
    /// Sim time of the first tick in autonomous mode (from `/status`) [s].
    autonomous_from_s: f64,
}

/// One lockstep trial served by `brain`, each chunk applying `latency_ms` after its
/// observation.
fn lockstep_trial(
    brain: &ReplayBrain,
    leader: &[JointState],
    (robot, instruction, seed): (&str, &str, &str),
    latency_ms: &str,
    out: &Path,
) -> Trial {
    let duration = (leader.len() as f64 / 1000.0 + 1.0).to_string();
    let child = Command::new(bin("bilat-edge"))
        .args(["run", "--lockstep", "--json"])
        .args(["--lockstep-latency-ms", latency_ms])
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
    let run = only_mcap(out);
    let status: Vec<EdgeStatus> = topic(&run, "/status");
    let autonomous_from_s = status.iter().find(|s| s.mode == "autonomous").map_or_else(
        || panic!("never autonomous:\n{log}"),
        |s| s.header.stamp.as_secs_f64(),
    );
    Trial {
        outcome: trial,
        answered,
        follower: topic(&run, "/follower/joint_state"),
        autonomous_from_s,
    }
}

#[test]
fn lockstep_trials_answer_every_observation_and_replay_exactly() {
    let robot = "lockstep-1";
    let (instruction, seed) = ("strongly grasp the cup", "7");
    let demo_dir = tmp("lockstep-demo");
    let (_, leader) = demonstration(
        "cup-stacking",
        instruction,
        seed.parse().expect("seed"),
        &demo_dir,
    );

    let brain = ReplayBrain::start(26_000, robot);
    let runs: Vec<Trial> = [
        ("lockstep-run-a", "0"),
        ("lockstep-run-b", "0"),
        ("lockstep-run-latency", "20"),
    ]
    .iter()
    .map(|(name, latency_ms)| {
        let id = (robot, instruction, seed);
        lockstep_trial(&brain, &leader, id, latency_ms, &tmp(name))
    })
    .collect();

    for Trial {
        outcome: trial,
        answered,
        follower,
        ..
    } in &runs
    {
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
    // The first chunk answers the observation at 0 s: it applies from the next tick, or
    // after the latency.
    let starts: Vec<f64> = runs.iter().map(|r| r.autonomous_from_s).collect();
    assert!((starts[0] - 0.001).abs() < 1e-6, "{starts:?}");
    assert!((starts[2] - 0.020).abs() < 1e-6, "{starts:?}");
    let (a, b) = (&runs[0].follower, &runs[1].follower);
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
