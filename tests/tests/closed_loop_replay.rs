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
use std::time::{Duration, Instant};

use bilat_schemas::cdr::{decode, encode};
use bilat_schemas::episode::{RawMessage, mcap_files, read_messages};
use bilat_schemas::keys::{Stream, brain_liveliness};
use bilat_schemas::msg::{ActionChunk, EpisodeMeta, Header, JointState, Observation};
use zenoh::Wait as _;

mod common;
use common::{bin, listening_session, text, tmp};

fn topic<T: bilat_schemas::cdr::RosMessage>(path: &Path, name: &str) -> Vec<T> {
    let mut out = Vec::new();
    read_messages::<bilat_schemas::SchemaError>(path, |m: RawMessage| {
        if m.topic == name {
            out.push(decode(m.data).expect("decodable"));
        }
        Ok(())
    })
    .expect("readable recording");
    out
}

fn only_mcap(dir: &Path) -> std::path::PathBuf {
    let files = mcap_files(dir).expect("out dir");
    assert_eq!(files.len(), 1, "{files:?}");
    files[0].clone()
}

/// The demonstration's leader at `t + i·period` for `i < steps` (1 kHz stream, nearest tick,
/// the last sample after the end).
fn replay_chunk(obs: &Observation, leader: &[JointState], robot: &str) -> ActionChunk {
    let steps = 20usize;
    let period = 0.01;
    let t = obs.header.stamp.as_secs_f64();
    let n = obs.follower.position.len();
    let (mut angle, mut velocity, mut torque) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..steps {
        let tick = (((t + i as f64 * period) * 1000.0).round() as usize).min(leader.len() - 1);
        let js = &leader[tick];
        angle.extend_from_slice(&js.position);
        velocity.extend_from_slice(&js.velocity);
        torque.extend_from_slice(&js.effort);
    }
    assert_eq!(angle.len(), steps * n);
    ActionChunk {
        header: Header {
            stamp: obs.header.stamp,
            frame_id: robot.into(),
        },
        observation_seq: obs.seq,
        observation_sent_wall_ns: obs.sent_wall_ns,
        model_id: "replay@00000000".into(),
        period_s: period,
        steps: steps as u32,
        joint_names: obs.follower.name.clone(),
        angle,
        velocity,
        torque,
        queue_s: 0.0,
        model_s: 0.0,
        batch_size: 1,
    }
}

#[test]
fn replaying_a_demonstration_through_the_closed_loop_stacks_the_cup() {
    let robot = "replay-1";
    let (instruction, seed) = ("strongly grasp the cup", "7");
    let demo_dir = tmp("replay-demo");
    let o = Command::new(bin("bilat-edge", "bilat-edge"))
        .args([
            "collect",
            "--instruction",
            instruction,
            "--episodes",
            "1",
            "--seed",
            seed,
            "--no-zenoh",
            "--out",
        ])
        .arg(&demo_dir)
        .output()
        .expect("bilat-edge collect");
    assert!(o.status.success(), "{}", text(&o));
    let demo = only_mcap(&demo_dir);
    let leader: Vec<JointState> = topic(&demo, "/leader/joint_state");
    assert!(leader.len() > 5000);

    let (session, endpoint) = listening_session(22_000);
    let observations = session
        .declare_subscriber(Stream::Observation.any_robot())
        .wait()
        .expect("subscriber");
    let chunks = session
        .declare_publisher(format!("bilat/{robot}/action_chunk"))
        .wait()
        .expect("publisher");
    let _token = session
        .liveliness()
        .declare_token(brain_liveliness("replay"))
        .wait()
        .expect("token");

    let out = tmp("replay-run");
    let duration = (leader.len() as f64 / 1000.0 + 1.0).to_string();
    let child = Command::new(bin("bilat-edge", "bilat-edge"))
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

    let deadline = Instant::now() + Duration::from_mins(2);
    let mut answered = 0u32;
    while Instant::now() < deadline {
        let Ok(Some(sample)) = observations.recv_timeout(Duration::from_millis(500)) else {
            if answered > 0 {
                break; // the trial is over
            }
            continue;
        };
        let obs: Observation = decode(&sample.payload().to_bytes()).expect("Observation");
        assert_eq!(obs.instruction, instruction);
        let chunk = replay_chunk(&obs, &leader, robot);
        chunks
            .put(encode(&chunk).expect("encode"))
            .wait()
            .expect("put");
        answered += 1;
    }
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
    let grip = |path: &Path| {
        let meta: Vec<EpisodeMeta> = topic(path, "/episode/meta");
        let m = meta.last().expect("final meta");
        let follower: Vec<JointState> = topic(path, "/follower/joint_state");
        let inside: Vec<f64> = follower
            .iter()
            .filter(|js| {
                let t = js.header.stamp.as_secs_f64();
                t >= m.grasp_start_s + 0.3 && t <= m.grasp_end_s
            })
            .map(|js| js.effort[4])
            .collect();
        assert!(!inside.is_empty(), "no grasp window in {}", path.display());
        inside.iter().sum::<f64>() / inside.len() as f64
    };
    let run = only_mcap(&out);
    let (g_run, g_demo) = (grip(&run), grip(&demo));
    assert!(
        (g_run - g_demo).abs() < 0.2 * g_demo,
        "grip {g_run:.4} N·m in the replay, {g_demo:.4} in the demonstration"
    );
    std::fs::remove_dir_all(&demo_dir).ok();
    std::fs::remove_dir_all(&out).ok();
}
