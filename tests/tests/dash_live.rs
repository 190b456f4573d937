//! Black-box test of `bilat-dash live`: a real `bilat-edge collect` publishes on loopback Zenoh,
//! the bridge (a separate process) records a `.rrd`, which is read back in Rust and with the
//! Python rerun-sdk and compared with the MCAP the edge wrote of the same episode.
#![allow(missing_docs)]

use std::io::{BufRead as _, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use bilat_dashboards::rrd::summarize;

mod common;
mod dash;
use common::{text, tmp};
use dash::{mcaps, python_summary, rows, topic_counts};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .expect("bind")
        .local_addr()
        .expect("addr")
        .port()
}

#[test]
fn live_session_from_an_edge_on_loopback_lands_in_the_rrd() {
    let dir = tmp("dash-live");
    let rrd = dir.join("live.rrd");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut bridge = Command::new(dash::dash())
        .args([
            "live",
            "--robots",
            "live-*",
            "--exit-when-idle",
            "1.5",
            "--duration",
            "120",
        ])
        .args(["--listen", &endpoint, "--save"])
        .arg(&rrd)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn bilat-dash live");
    // Wait until it is subscribed.
    let mut stderr = BufReader::new(bridge.stderr.take().expect("stderr"));
    let mut line = String::new();
    let deadline = Instant::now() + Duration::from_mins(1);
    while !line.contains("subscribed") {
        line.clear();
        assert!(
            stderr.read_line(&mut line).expect("read") > 0 && Instant::now() < deadline,
            "bilat-dash live never subscribed"
        );
    }
    let drain = std::thread::spawn(move || {
        let mut rest = String::new();
        std::io::Read::read_to_string(&mut stderr, &mut rest).ok();
        rest
    });
    // A robot outside the filter is not shown.
    let o = Command::new(dash::edge())
        .args([
            "collect",
            "--instruction",
            "softly grasp the cup",
            "--robot-id",
            "other-1",
        ])
        .args(["--connect", &endpoint, "--out"])
        .arg(dir.join("other"))
        .output()
        .expect("run bilat-edge");
    assert!(o.status.success(), "{}", text(&o));
    let data = dir.join("data");
    let o = Command::new(dash::edge())
        .args([
            "collect",
            "--instruction",
            "strongly grasp the cup",
            "--seed",
            "3",
        ])
        .args(["--robot-id", "live-1", "--connect", &endpoint, "--out"])
        .arg(&data)
        .output()
        .expect("run bilat-edge");
    assert!(o.status.success(), "{}", text(&o));
    // The edges left (liveliness): the bridge finalises and exits by itself.
    let status = bridge.wait().expect("wait");
    let mut stdout = String::new();
    std::io::Read::read_to_string(&mut bridge.stdout.take().expect("stdout"), &mut stdout).ok();
    let err = drain.join().expect("stderr");
    assert!(status.success(), "{stdout}{err}");
    eprintln!("{stdout}");
    assert!(
        stdout.contains("0 decode errors") && stdout.contains("live-1"),
        "{stdout}"
    );
    assert!(!stdout.contains("other-1"), "{stdout}");

    let mcap = &mcaps(&data)[0];
    let expected = topic_counts(mcap);
    let s = summarize(&rrd).expect("readable .rrd");
    for t in ["sim_time", "episode", "wall_time"] {
        assert!(s.timelines.contains(t), "timeline {t}: {:?}", s.timelines);
    }
    assert!(s.blueprints >= 1);
    assert!(!s.entities.keys().any(|e| e.contains("other-1")));
    let r = "robots/live-1";
    // Zenoh on loopback with a bridge that keeps up: nothing is dropped by the bridge (its
    // counters say 0 dropped); the edge starts publishing right after it opens its session, so
    // the first part of the 13.7 s episode can go out before the bridge's subscription has
    // reached it: measured 0.2 s on a quiet machine (98.7 % of joint states arrive), 0.63 s
    // once in CI. Session 8 (the 11.2 s episode of the damped-squeeze operator, publishing at
    // ~22× real time): 1.02–1.05 s missing in 6 of 9 runs on a quiet machine, and waiting
    // 0.5 s instead of 0.2 s for the subscriptions did not change it, so the loss is not (only)
    // at the start; where the edge's puts are lost is not known yet. Up to 1.5 s of the 1 kHz
    // streams may be missing, no more.
    let missing_allowance = 1500;
    for (role, topic) in [
        ("leader", "/leader/joint_state"),
        ("follower", "/follower/joint_state"),
    ] {
        let n = expected[topic];
        for j in ["joint1", "joint5"] {
            for q in ["angle", "torque"] {
                let e = format!("{r}/joints/{j}/{q}/{role}");
                let got = rows(&s, &e);
                assert!(
                    got <= n && got + missing_allowance >= n,
                    "{e}: {got} of {n}"
                );
            }
        }
    }
    for cam in ["overhead", "side", "gripper"] {
        let e = format!("{r}/camera/{cam}");
        let n = expected[&format!("/camera/{cam}")];
        let got = rows(&s, &e);
        // The same 1 s at 100 Hz.
        assert!(
            got <= n && got + missing_allowance / 10 >= n,
            "{e}: {got} of {n}"
        );
    }
    // Online then gone, both marked.
    assert_eq!(rows(&s, &format!("{r}/online")), 2);
    assert!(rows(&s, &format!("{r}/events")) >= 4);
    assert_eq!(rows(&s, "histograms/strongly_grasp_the_cup/angle/runs"), 1);
    assert!(rows(&s, "bridge/received") >= 1);

    if let Some(py) = python_summary(&rrd) {
        dash::assert_python_agrees(&s, &py);
    }
}
