//! Black-box tests of `bilat-dash replay` and `bilat-dash summary`: MCAP recordings of real
//! `bilat-edge collect` runs → `.rrd`, read back in Rust and with the Python rerun-sdk; bad
//! input gives clear errors.
#![allow(missing_docs)]

use bilat_dashboards::rrd::summarize;

mod common;
mod dash;
use common::{text, tmp};
use dash::{collect, mcaps, python_summary, rows, run_dash, topic_counts};

const JOINTS: [&str; 5] = ["joint1", "joint2", "joint3", "joint4", "joint5"];

#[test]
fn replay_writes_every_stream_with_timelines_and_a_blueprint() {
    let dir = tmp("dash-replay");
    collect(&dir, "softly grasp the cup", 2, 1);
    let files = mcaps(&dir);
    assert_eq!(files.len(), 2);
    let rrd = dir.join("replay.rrd");
    let mut args = vec!["replay".to_owned()];
    args.extend(files.iter().map(|f| f.to_str().expect("utf8").to_owned()));
    args.extend(["--save".to_owned(), rrd.to_str().expect("utf8").to_owned()]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = run_dash(&args);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("0 decode errors"), "{}", text(&o));

    let mut expected = std::collections::BTreeMap::<String, u64>::new();
    for f in &files {
        for (topic, n) in topic_counts(f) {
            *expected.entry(topic).or_insert(0) += n;
        }
    }
    let s = summarize(&rrd).expect("readable .rrd");
    assert_eq!(s.recordings, 1);
    assert!(s.blueprints >= 1 && s.blueprint_activations >= 1, "{s:?}");
    assert!(s.applications.contains("bilat"));
    for t in ["sim_time", "episode"] {
        assert!(s.timelines.contains(t), "timeline {t}: {:?}", s.timelines);
    }
    let r = "robots/cell-1";
    for (role, topic) in [
        ("leader", "/leader/joint_state"),
        ("follower", "/follower/joint_state"),
    ] {
        let n = expected[topic];
        assert!(n > 10_000, "{topic}: {n}");
        for j in JOINTS {
            for q in ["angle", "velocity", "torque"] {
                let e = format!("{r}/joints/{j}/{q}/{role}");
                assert_eq!(rows(&s, &e), n, "{e}");
                let es = &s.entities[&e];
                assert!(es.timelines.contains("sim_time") && es.timelines.contains("episode"));
                assert_eq!(es.static_rows, 1, "{e}: series style");
            }
        }
    }
    for cam in ["overhead", "side", "gripper"] {
        let e = format!("{r}/camera/{cam}");
        assert_eq!(rows(&s, &e), expected[&format!("/camera/{cam}")], "{e}");
        assert!(
            s.entities[&e]
                .archetypes
                .iter()
                .any(|a| a.contains("Image"))
        );
    }
    assert_eq!(
        rows(&s, &format!("{r}/instruction")),
        expected["/instruction"]
    );
    // Two episode starts + per episode: stages, grasp start/end, end.
    assert!(
        rows(&s, &format!("{r}/events")) >= 2 * 4,
        "{:?}",
        s.entities.get(&format!("{r}/events"))
    );
    for q in ["angle", "torque"] {
        assert_eq!(
            rows(&s, &format!("histograms/softly_grasp_the_cup/{q}/runs")),
            2
        );
    }

    // The Python rerun-sdk reads the same.
    if let Some(py) = python_summary(&rrd) {
        dash::assert_python_agrees(&s, &py);
    }

    // `bilat-dash summary --json` says the same.
    let o = run_dash(&["summary", "--json", rrd.to_str().expect("utf8")]);
    assert!(o.status.success(), "{}", text(&o));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(
        j["entities"]["robots/cell-1/joints/joint5/torque/follower"]["rows"].as_u64(),
        Some(expected["/follower/joint_state"])
    );

    // Min/max decimation keeps the extremes and shrinks the series.
    let dec = dir.join("decimated.rrd");
    let o = run_dash(&[
        "replay",
        args[1],
        "--decimate",
        "10",
        "--save",
        dec.to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let d = summarize(&dec).expect("readable");
    let one = topic_counts(&files[0])["/follower/joint_state"];
    let n = rows(&d, "robots/cell-1/joints/joint5/angle/follower");
    assert!(n < one / 4 && n >= one / 10, "decimated {n} of {one}");
}

#[test]
fn bad_input_gives_clear_errors() {
    let dir = tmp("dash-bad");
    let not_mcap = dir.join("not.mcap");
    std::fs::write(&not_mcap, b"this is not an MCAP file").expect("write");
    let rrd = dir.join("x.rrd");
    let rrd_s = rrd.to_str().expect("utf8");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["replay", "/nonexistent/episode.mcap", "--save", rrd_s],
            "/nonexistent/episode.mcap",
        ),
        (
            vec!["replay", not_mcap.to_str().expect("utf8"), "--save", rrd_s],
            "not.mcap",
        ),
        (
            vec![
                "replay",
                not_mcap.to_str().expect("utf8"),
                "--robots",
                "cell-[",
                "--save",
                rrd_s,
            ],
            "--robots",
        ),
        (
            vec![
                "live",
                "--robots",
                "cell-{1",
                "--save",
                rrd_s,
                "--duration",
                "1",
            ],
            "--robots",
        ),
        (
            vec![
                "live",
                "--duration",
                "1",
                "--save",
                "/nonexistent/dir/x.rrd",
            ],
            "/nonexistent/dir/x.rrd",
        ),
        (
            vec!["summary", not_mcap.to_str().expect("utf8")],
            "not a readable Rerun .rrd",
        ),
        (vec!["summary", "/nonexistent/x.rrd"], "/nonexistent/x.rrd"),
        (
            vec![
                "histograms",
                "--train",
                "/nonexistent/dir",
                "--out",
                dir.to_str().expect("utf8"),
            ],
            "/nonexistent/dir",
        ),
        (
            vec![
                "histograms",
                "--train",
                dir.to_str().expect("utf8"),
                "--out",
                dir.to_str().expect("utf8"),
            ],
            "not.mcap",
        ),
    ];
    for (args, needle) in cases {
        let o = run_dash(&args);
        let t = text(&o);
        assert!(!o.status.success(), "{args:?} succeeded: {t}");
        assert!(t.contains("error:") && t.contains(needle), "{args:?}: {t}");
        assert!(!t.contains("panicked"), "{args:?}: {t}");
    }
    // No viewer on PATH: spawning one fails clearly.
    let o = std::process::Command::new(dash::dash())
        .args(["replay", "/nonexistent.mcap"])
        .output()
        .expect("run");
    assert!(!o.status.success());
    let o = std::process::Command::new(dash::dash())
        .args(["live", "--duration", "1"])
        .env("PATH", "/nonexistent")
        .output()
        .expect("run");
    let t = text(&o);
    assert!(
        !o.status.success() && t.contains("no `rerun` executable on PATH") && t.contains("--save"),
        "{t}"
    );
    // --help explains.
    let o = run_dash(&["--help"]);
    let t = text(&o);
    assert!(
        o.status.success()
            && t.contains("live")
            && t.contains("replay")
            && t.contains("histograms"),
        "{t}"
    );
    let o = run_dash(&["live", "--help"]);
    let t = text(&o);
    assert!(
        t.contains("--robots")
            && t.contains("--save")
            && t.contains("--serve")
            && t.contains("--connect"),
        "{t}"
    );
}
