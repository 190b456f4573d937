//! Black-box tests of `bilat-edge`: the real binary as a separate process.
//!
//! * six demonstrations (3 soft + 3 strong): all stack the cup, Joint5 calibration against the
//!   paper's bands, recorded rates, external readers (Python `mcap` + `mcap-ros2-support`, the
//!   Rerun CLI's MCAP loader);
//! * the live streams on Zenoh (loopback, a random port);
//! * kill -9 mid-episode leaves a readable file;
//! * bad input gives clear errors.
#![allow(missing_docs)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use bilat_edge::inspect::read_messages;
use bilat_schemas::cdr::decode;
use bilat_schemas::msg::{EpisodeMeta, JointState};

mod common;
use common::{bin, listening_session, text, tmp};

fn run(args: &[&str]) -> Output {
    Command::new(bin("bilat-edge"))
        .args(args)
        .output()
        .expect("run bilat-edge")
}

/// Grasp-phase follower Joint5 (angle, torque) samples of one episode.
fn grasp_samples(path: &Path) -> Vec<(f64, f64)> {
    let mut metas = Vec::new();
    let mut joints = Vec::new();
    read_messages::<bilat_edge::EdgeError>(path, |m| {
        match m.topic {
            "/episode/meta" => metas.push(decode::<EpisodeMeta>(m.data)?),
            "/follower/joint_state" => joints.push(decode::<JointState>(m.data)?),
            _ => {}
        }
        Ok(())
    })
    .expect("readable");
    let meta = metas.last().expect("meta");
    assert!(meta.finished);
    let idx = meta_gripper_index(meta);
    joints
        .iter()
        .filter(|j| {
            let t = j.header.stamp.as_secs_f64();
            t >= meta.grasp_start_s && t <= meta.grasp_end_s
        })
        .map(|j| (j.position[idx], j.effort[idx]))
        .collect()
}

fn meta_gripper_index(meta: &EpisodeMeta) -> usize {
    let spec: bilat_schemas::robot::RobotSpec =
        serde_json::from_str(&meta.robot_spec_json).expect("spec json");
    spec.gripper_indices()[0]
}

fn in_band(samples: &[(f64, f64)], angle: (f64, f64), torque: (f64, f64)) -> (f64, f64) {
    let n = samples.len().max(1) as f64;
    let a = samples
        .iter()
        .filter(|s| s.0 >= angle.0 && s.0 <= angle.1)
        .count() as f64
        / n;
    let t = samples
        .iter()
        .filter(|s| s.1 >= torque.0 && s.1 <= torque.1)
        .count() as f64
        / n;
    (a, t)
}

fn python() -> Option<String> {
    std::env::var("BILAT_PYTHON")
        .ok()
        .or_else(|| Some("python3".to_owned()))
}

#[test]
fn six_demonstrations_stack_the_cup_with_the_paper_grip_and_open_in_external_readers() {
    let out = tmp("six");
    let out_s = out.to_str().expect("utf8");
    for (instruction, seed) in [
        ("softly grasp the cup", "1"),
        ("strongly grasp the cup", "11"),
    ] {
        let o = run(&[
            "collect",
            "--instruction",
            instruction,
            "--episodes",
            "3",
            "--seed",
            seed,
            "--out",
            out_s,
            "--no-zenoh",
        ]);
        assert!(o.status.success(), "{}", text(&o));
        assert!(
            String::from_utf8_lossy(&o.stdout).contains("3/3 episodes stacked the cup"),
            "{}",
            text(&o)
        );
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(&out)
        .expect("out")
        .map(|e| e.expect("entry").path())
        .collect();
    files.sort();
    assert_eq!(files.len(), 6);
    let (mut soft, mut strong) = (Vec::new(), Vec::new());
    for f in &files {
        let o = run(&["inspect", "--json", f.to_str().expect("utf8")]);
        assert!(o.status.success(), "{}", text(&o));
        let report: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
        assert_eq!(report["episode"]["success"], true, "{}", f.display());
        assert_eq!(report["finalised"], true);
        for ch in report["channels"].as_array().expect("channels") {
            let topic = ch["topic"].as_str().expect("topic");
            let expected = if topic.ends_with("joint_state") {
                1000.0
            } else if topic.starts_with("/camera/") {
                100.0
            } else {
                continue;
            };
            let rate = ch["rate_hz"].as_f64().expect("rate");
            assert!((rate / expected - 1.0).abs() < 0.01, "{topic}: {rate} Hz");
        }
        let samples = grasp_samples(f);
        assert!(
            samples.len() > 1000,
            "grasp phase of {}: {} samples",
            f.display(),
            samples.len()
        );
        if f.to_string_lossy().contains("softly") {
            soft.extend(samples);
        } else {
            strong.extend(samples);
        }
    }
    let (sa, st) = in_band(&soft, (2.45, 2.60), (0.0, 0.05));
    let (ga, gt) = in_band(&strong, (2.65, 2.75), (0.15, 0.20));
    eprintln!("in band: soft angle {sa:.3} torque {st:.3}; strong angle {ga:.3} torque {gt:.3}");
    for (what, share) in [
        ("soft angle", sa),
        ("soft torque", st),
        ("strong angle", ga),
        ("strong torque", gt),
    ] {
        assert!(
            share >= 0.8,
            "{what}: {share:.3} of grasp samples in the paper's band"
        );
    }

    // External readers on one file of each grip.
    let py = python().expect("python");
    for f in [&files[0], &files[5]] {
        let json = out.join("inspect.json");
        std::fs::write(
            &json,
            run(&["inspect", "--json", f.to_str().expect("utf8")]).stdout,
        )
        .expect("write json");
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_mcap.py");
        let o = Command::new(&py)
            .arg(&script)
            .arg(f)
            .arg("--expect-json")
            .arg(&json)
            .output()
            .expect("python");
        match o.status.code() {
            Some(0) => {}
            Some(3) if std::env::var("CI").is_err() => {
                eprintln!(
                    "SKIPPED external readers (python modules missing; .ci/run installs them): {}",
                    text(&o)
                );
                break;
            }
            _ => panic!("external readers failed on {}: {}", f.display(), text(&o)),
        }
    }
}

#[test]
fn collect_publishes_the_live_streams_on_zenoh() {
    use zenoh::Wait as _;
    let (session, endpoint) = listening_session(20_000);
    let sub = session
        .declare_subscriber("bilat/zen-1/follower/joint_state")
        .wait()
        .expect("subscriber");
    let out = tmp("zenoh");
    let mut child = Command::new(bin("bilat-edge"))
        .args([
            "collect",
            "--instruction",
            "softly grasp the cup",
            "--robot-id",
            "zen-1",
            "--out",
        ])
        .arg(&out)
        .args(["--connect", &endpoint])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn");
    let deadline = Instant::now() + Duration::from_mins(1);
    let mut received = 0;
    let mut names = 0;
    while Instant::now() < deadline && received < 200 {
        if let Ok(Some(sample)) = sub.recv_timeout(Duration::from_millis(200)) {
            let js: JointState =
                decode(&sample.payload().to_bytes()).expect("JointState on the wire");
            names = js.name.len();
            received += 1;
        }
    }
    let status = child.wait().expect("wait");
    assert!(status.success());
    assert!(
        received >= 200,
        "received {received} follower joint states over Zenoh"
    );
    assert_eq!(names, 5);
}

#[test]
fn kill_9_mid_episode_leaves_a_readable_recording() {
    let out = tmp("kill");
    let mut child = Command::new(bin("bilat-edge"))
        .args([
            "collect",
            "--instruction",
            "strongly grasp the cup",
            "--no-zenoh",
            "--out",
        ])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn");
    // Kill once the recording is well under way (a whole episode is ~3.7 MB).
    let deadline = Instant::now() + Duration::from_secs(30);
    let file = loop {
        let current = std::fs::read_dir(&out)
            .ok()
            .and_then(|mut d| d.next())
            .and_then(Result::ok)
            .map(|e| e.path());
        if let Some(f) = current
            && std::fs::metadata(&f).map_or(0, |m| m.len()) > 400_000
        {
            break f;
        }
        assert!(Instant::now() < deadline, "no recording grew within 30 s");
        std::thread::sleep(Duration::from_millis(5));
    };
    child.kill().expect("kill -9"); // SIGKILL on Unix
    child.wait().expect("reap");
    let o = run(&["inspect", "--json", file.to_str().expect("utf8")]);
    assert!(o.status.success(), "{}", text(&o));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(report["finalised"], false);
    let joints = report["channels"]
        .as_array()
        .expect("channels")
        .iter()
        .find(|c| c["topic"] == "/follower/joint_state")
        .map_or(0, |c| c["messages"].as_u64().unwrap_or(0));
    assert!(
        joints > 500,
        "joint states recovered after kill -9: {joints}"
    );
}

#[test]
fn bad_input_gives_clear_errors() {
    let out = tmp("bad");
    let o = run(&[
        "collect",
        "--instruction",
        "grasp the cup",
        "--no-zenoh",
        "--out",
        out.to_str().expect("utf8"),
    ]);
    assert!(!o.status.success());
    let t = text(&o);
    assert!(
        t.contains("softly") && t.contains("strongly") && !t.contains("panicked"),
        "{t}"
    );

    let o = run(&[
        "collect",
        "--instruction",
        "softly grasp the cup",
        "--no-zenoh",
        "--out",
        "/proc/bilat-no/such",
    ]);
    assert!(!o.status.success());
    let t = text(&o);
    assert!(
        t.contains("/proc/bilat-no/such") && !t.contains("panicked"),
        "{t}"
    );

    let o = run(&["inspect", "/nonexistent/episode.mcap"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("/nonexistent/episode.mcap"));

    let o = run(&[
        "collect",
        "--instruction",
        "softly grasp the cup",
        "--robot-id",
        "bad/id",
        "--no-zenoh",
        "--out",
        out.to_str().expect("utf8"),
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("bad/id"), "{}", text(&o));
}
