//! Black-box test of `bilat-edge run` against a scripted brain on loopback: the test is the
//! brain (liveliness token + chunks answering the edge's observations), and also sends garbage,
//! wrong-shaped and foreign chunks. Checks: the edge follows valid chunks, rejects and counts
//! the bad ones without crashing, never executes another robot's chunks, holds within one
//! control period of the brain disappearing with torque in limits, resumes when it returns, and
//! loses no data from the recording.
#![allow(missing_docs)]

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use bilat_schemas::cdr::{decode, encode};
use bilat_schemas::episode::{RawMessage, mcap_files, read_messages};
use bilat_schemas::keys::{Stream, brain_liveliness};
use bilat_schemas::msg::{ActionChunk, EdgeStatus, Header, JointState, Observation};
use zenoh::Wait as _;

mod common;
use common::{bin, listening_session, text, tmp};

/// A chunk that holds the observed follower pose for 20 steps.
fn hold_chunk(obs: &Observation, robot: &str) -> ActionChunk {
    let n = obs.follower.position.len();
    let steps = 20;
    ActionChunk {
        header: Header {
            stamp: obs.header.stamp,
            frame_id: robot.into(),
        },
        observation_seq: obs.seq,
        observation_sent_wall_ns: obs.sent_wall_ns,
        model_id: "scripted@00000000".into(),
        period_s: 0.01,
        steps,
        joint_names: obs.follower.name.clone(),
        angle: (0..steps as usize)
            .flat_map(|_| obs.follower.position.iter().copied())
            .collect(),
        velocity: vec![0.0; steps as usize * n],
        torque: vec![0.0; steps as usize * n],
        queue_s: 0.0,
        model_s: 0.0,
        batch_size: 1,
    }
}

fn read_all(path: &Path) -> Vec<(String, u64, Vec<u8>)> {
    let mut out = Vec::new();
    read_messages::<bilat_schemas::SchemaError>(path, |m: RawMessage| {
        out.push((m.topic.to_owned(), m.log_time_ns, m.data.to_vec()));
        Ok(())
    })
    .expect("readable recording");
    out
}

#[test]
fn run_follows_chunks_rejects_bad_ones_holds_when_the_brain_goes_and_resumes() {
    let robot = "wd-1";
    let (session, endpoint) = listening_session(21_000);
    let observations = session
        .declare_subscriber(Stream::Observation.any_robot())
        .wait()
        .expect("subscriber");
    let own = session
        .declare_publisher(format!("bilat/{robot}/action_chunk"))
        .wait()
        .expect("publisher");
    let foreign = session
        .declare_publisher("bilat/wd-2/action_chunk")
        .wait()
        .expect("publisher");
    let mut token = Some(
        session
            .liveliness()
            .declare_token(brain_liveliness("scripted"))
            .wait()
            .expect("token"),
    );

    let out = tmp("watchdog");
    let child = Command::new(bin("bilat-edge"))
        .args([
            "run",
            "--instruction",
            "softly grasp the cup",
            "--robot-id",
            robot,
            "--trials",
            "1",
            "--max-duration-s",
            "3",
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

    // Script: answer every observation; from 1.0 s to 1.5 s of edge time the brain is gone
    // (token undeclared, no answers); bad chunks are sent all along.
    let deadline = Instant::now() + Duration::from_mins(1);
    let (mut answered, mut bad_sent) = (0u32, 0u32);
    let mut saw_other_robot = false;
    let mut gone_at = None;
    while Instant::now() < deadline {
        let Ok(Some(sample)) = observations.recv_timeout(Duration::from_millis(500)) else {
            if answered > 0 {
                break; // the trial is over
            }
            continue;
        };
        if !sample.key_expr().as_str().contains(robot) {
            saw_other_robot = true;
            continue;
        }
        let obs: Observation = decode(&sample.payload().to_bytes()).expect("Observation");
        assert_eq!(obs.images.len(), 3);
        assert_eq!(obs.instruction, "softly grasp the cup");
        let t = obs.header.stamp.as_secs_f64();
        if (1.0..1.5).contains(&t) {
            if token.is_some() {
                token = None;
                gone_at = Some(t);
            }
            continue;
        }
        if t >= 1.5 && token.is_none() {
            token = Some(
                session
                    .liveliness()
                    .declare_token(brain_liveliness("scripted"))
                    .wait()
                    .expect("token"),
            );
        }
        let good = hold_chunk(&obs, robot);
        own.put(encode(&good).expect("encode")).wait().expect("put");
        answered += 1;
        if obs.seq % 10 == 3 {
            // Garbage, a wrong shape, a NaN, a chunk naming another robot on our key, and a
            // chunk on another robot's key (far from the pose: executing it would show).
            own.put(b"not a chunk".as_slice()).wait().expect("put");
            let mut short = good.clone();
            short.torque.pop();
            own.put(encode(&short).expect("encode"))
                .wait()
                .expect("put");
            let mut nan = good.clone();
            nan.angle[3] = f64::NAN;
            own.put(encode(&nan).expect("encode")).wait().expect("put");
            let mut other = good.clone();
            other.header.frame_id = "wd-2".into();
            own.put(encode(&other).expect("encode"))
                .wait()
                .expect("put");
            bad_sent += 4;
            let mut theirs = good.clone();
            theirs.header.frame_id = "wd-2".into();
            for a in &mut theirs.angle {
                *a = 0.5;
            }
            foreign
                .put(encode(&theirs).expect("encode"))
                .wait()
                .expect("put");
        }
    }
    let output = child.wait_with_output().expect("edge exits");
    let log = text(&output);
    assert!(output.status.success(), "{log}");
    assert!(!saw_other_robot);
    assert!(answered > 100, "answered {answered} observations\n{log}");
    assert!(gone_at.is_some());

    let file = mcap_files(&out)
        .expect("out dir")
        .into_iter()
        .next()
        .expect("a run-*.mcap");
    let msgs = read_all(&file);
    // No data lost: one follower joint state per millisecond, none missing.
    let follower: Vec<JointState> = msgs
        .iter()
        .filter(|m| m.0 == "/follower/joint_state")
        .map(|m| decode(&m.2).expect("JointState"))
        .collect();
    assert!(
        follower.len() >= 2990,
        "{} follower samples",
        follower.len()
    );
    for (k, js) in follower.iter().enumerate() {
        assert_eq!(
            js.header.stamp.as_nanos(),
            k as u64 * 1_000_000,
            "gap at {k}"
        );
    }
    // Every recorded chunk is ours; none of the other robot's was executed.
    let chunks: Vec<ActionChunk> = msgs
        .iter()
        .filter(|m| m.0 == "/action_chunk")
        .map(|m| decode(&m.2).expect("ActionChunk"))
        .collect();
    assert!(
        chunks.len() as u32 >= answered / 2,
        "{} chunks recorded",
        chunks.len()
    );
    assert!(chunks.iter().all(|c| c.header.frame_id == robot));
    let leader: Vec<JointState> = msgs
        .iter()
        .filter(|m| m.0 == "/leader/joint_state")
        .map(|m| decode(&m.2).expect("JointState"))
        .collect();
    assert!(
        leader
            .iter()
            .all(|js| js.position.iter().any(|&a| (a - 0.5).abs() > 1e-6)),
        "a reference equal to the foreign chunk's pose was executed"
    );
    // Status: rejections counted, hold with the brain gone, autonomous again after, torque in
    // limits throughout.
    let status: Vec<EdgeStatus> = msgs
        .iter()
        .filter(|m| m.0 == "/status")
        .map(|m| decode(&m.2).expect("EdgeStatus"))
        .collect();
    let last = status.last().expect("statuses");
    assert!(
        last.chunks_rejected >= u64::from(bad_sent) * 3 / 4,
        "rejected {} of {bad_sent}",
        last.chunks_rejected
    );
    assert!(status.iter().all(|s| s.max_torque_ratio <= 1.0 + 1e-9));
    let gone = status
        .iter()
        .position(|s| s.mode == "hold" && s.reason.contains("brain gone"))
        .unwrap_or_else(|| panic!("no brain-gone hold in {status:#?}"));
    let t_gone = status[gone].header.stamp.as_secs_f64();
    assert!((1.0..1.6).contains(&t_gone), "hold at {t_gone}");
    assert!(
        status[gone..].iter().any(|s| s.mode == "autonomous"),
        "never resumed after the brain came back"
    );
    assert!(
        status[..gone].iter().any(|s| s.mode == "autonomous"),
        "never followed chunks before"
    );
    // The hold began in the very tick the brain's absence was seen: the reference from that
    // tick on is the held pose (constant) until autonomous mode returns.
    let hold_tick = (t_gone * 1000.0).round() as usize;
    let held = &leader[hold_tick].position;
    for js in &leader[hold_tick..hold_tick + 100] {
        assert_eq!(&js.position, held);
    }
    assert!(
        status[gone].reason.contains("ms after the token was lost"),
        "{}",
        status[gone].reason
    );

    // The dashboards show the chunks and the watchdog of an autonomous run: replay it and
    // count the rows.
    let rrd = out.join("run.rrd");
    let o = Command::new(bin("bilat-dash"))
        .arg("replay")
        .arg(&file)
        .arg("--save")
        .arg(&rrd)
        .output()
        .expect("bilat-dash replay");
    assert!(o.status.success(), "{}", text(&o));
    let o = Command::new(bin("bilat-dash"))
        .args(["summary", "--json"])
        .arg(&rrd)
        .output()
        .expect("bilat-dash summary");
    assert!(o.status.success(), "{}", text(&o));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).expect("summary json");
    let rows = |e: &str| j["entities"][e]["rows"].as_u64().unwrap_or(0);
    assert_eq!(
        rows(&format!("robots/{robot}/brain/chunks")),
        chunks.len() as u64,
        "{}",
        j["entities"]
    );
    assert_eq!(
        rows(&format!("robots/{robot}/status/mode")),
        status.len() as u64
    );
}
