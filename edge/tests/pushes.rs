//! DART-style pushes in collection (library level, no processes): a pushed cup demonstration
//! leaves the operator's path in free motion and comes back to it, still stacks the cup, and
//! grips like the unpushed one (no push near the cup).
#![allow(missing_docs)]

use std::path::Path;

use bilat_edge::collect::{CollectConfig, EpisodeOutcome, Task, run_episode};
use bilat_schemas::SchemaError;
use bilat_schemas::cdr::decode;
use bilat_schemas::episode::read_messages;
use bilat_schemas::keys::{RobotId, Stream};
use bilat_schemas::msg::JointState;

#[path = "../../tests/tests/common/scratch.rs"]
mod scratch;

fn episode(dir: &Path, push_rad_s2: f64) -> (EpisodeOutcome, Vec<Vec<f64>>) {
    let mut cfg = CollectConfig::new(
        Task::CupStacking,
        "strongly grasp the cup",
        dir.to_owned(),
        RobotId::new("push-test").expect("id"),
    );
    cfg.seed = 1;
    cfg.force = true;
    cfg.push_rad_s2 = push_rad_s2;
    let intent = cfg.validate().expect("valid");
    let o = run_episode(&cfg, intent, 0, None, &|_, _, _| {}).expect("episode runs");
    let mut follower = Vec::new();
    read_messages::<SchemaError>(&cfg.episode_path(0), |m| {
        if m.topic == Stream::FollowerJointState.topic() {
            let js: JointState = decode(m.data)?;
            follower.push(js.position);
        }
        Ok(())
    })
    .expect("readable");
    (o, follower)
}

#[test]
fn pushed_demonstrations_leave_the_path_recover_and_grip_alike() {
    let base = scratch::tmp("pushes");
    let (plain_dir, pushed_dir) = (base.join("plain"), base.join("pushed"));
    for d in [&plain_dir, &pushed_dir] {
        std::fs::create_dir_all(d).expect("tmp dir");
    }
    let (plain, plain_q) = episode(&plain_dir, 0.0);
    let (pushed, pushed_q) = episode(&pushed_dir, 50.0);
    assert!(plain.success && pushed.success, "{plain:?}\n{pushed:?}");

    // Until the approach (reach + pre-grasp, the first ~2.5 s) the paths are comparable tick
    // by tick: the pushes move the arm joints off the path by a tenth of a radian or so.
    let horizon = 2500.min(plain_q.len()).min(pushed_q.len());
    let deviation = |k: usize| {
        (0..horizon)
            .map(|i| (plain_q[i][k] - pushed_q[i][k]).abs())
            .fold(0.0, f64::max)
    };
    let arm: Vec<f64> = (0..4).map(deviation).collect();
    eprintln!("largest free-motion deviation per arm joint [rad]: {arm:?}");
    assert!(
        arm.iter().any(|d| *d > 0.05),
        "the pushes move the follower off the path: {arm:?}"
    );
    assert!(
        arm.iter().all(|d| *d < 0.5),
        "the operator keeps the arm near its path: {arm:?}"
    );
    // The gripper is never pushed (it moves only by the arm's shaking, micro-radians).
    assert!(deviation(4) < 1e-3, "gripper deviation {}", deviation(4));
    // The operator corrects: the arm is back on the path when it reaches the cup.
    let (p, q) = (&plain_q[horizon + 1000], &pushed_q[horizon + 1000]);
    for k in 0..4 {
        assert!(
            (p[k] - q[k]).abs() < 0.02,
            "joint {k} at 3.5 s: {p:?} vs {q:?}"
        );
    }
    // No push near the cup: the grip is the same.
    let (a, b) = (
        plain.fidelity.grasp_torque_nm,
        pushed.fidelity.grasp_torque_nm,
    );
    assert!((a - b).abs() < 0.1 * a, "grip torque {a} vs {b} N·m");
}

#[test]
fn an_out_of_range_push_is_refused_with_its_range() {
    let mut cfg = CollectConfig::new(
        Task::CupStacking,
        "softly grasp the cup",
        std::env::temp_dir(),
        RobotId::new("push-test").expect("id"),
    );
    for bad in [-1.0, 1e6, f64::NAN] {
        cfg.push_rad_s2 = bad;
        let e = cfg.validate().expect_err("refused").to_string();
        assert!(e.contains("--push") && e.contains("rad/s²"), "{e}");
    }
}
