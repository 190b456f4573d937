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
    // The edge's streams drop under congestion (its loops must never wait on the network), and
    // `collect` publishes at ~20× real time: on a busy machine Zenoh dropped 1.6 s of the
    // 1 kHz streams at the publisher (CI, session 12; the bridge itself dropped nothing). A
    // user who wants every sample on the wire says so in the Zenoh config, as this test does.
    let block = dir.join("block.json5");
    std::fs::write(
        &block,
        r#"{ qos: { publication: [ { key_exprs: ["bilat/live-1/**"], config: { congestion_control: "block" } } ] } }"#,
    )
    .expect("write the Zenoh config");
    let o = Command::new(dash::edge())
        .args([
            "collect",
            "--instruction",
            "strongly grasp the cup",
            "--seed",
            "3",
        ])
        .arg("--zenoh-config")
        .arg(&block)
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
    // Zenoh on loopback with a bridge that keeps up, the edge's streams set to block: nothing
    // is dropped on the way (session 12: 11 228 of 11 228 joint states, where with the
    // default drop-under-congestion 1.0–1.6 s went missing in sessions 8–12). What may still
    // be missing is the start: the edge publishes right after it opens its session, before
    // the bridge's subscription may have reached it (measured up to 0.63 s once in CI).
    let missing_allowance = 1000;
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
