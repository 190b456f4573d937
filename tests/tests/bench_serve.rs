//! Black-box test of `bilat-brain bench-serve`: with its simulated robots in a child process
//! (the default) and in its own process, a short round per robot count completes and reports
//! chunks at a rate and a round trip split into queue, model and wire time.
#![allow(missing_docs)]

use std::process::Command;

mod common;
use common::{bin, text, tmp};

/// `(robots, chunks per robot per second, round-trip p99 [ms], wire p99 [ms])` of every round
/// line pair of a bench-serve output.
fn rounds(out: &str) -> Vec<(usize, f64, f64, f64)> {
    let lines: Vec<&str> = out.lines().collect();
    let number_after = |line: &str, key: &str| -> f64 {
        let rest = &line[line
            .find(key)
            .unwrap_or_else(|| panic!("{key:?} in {line:?}"))
            + key.len()..];
        rest.trim_start()
            .split(|c: char| c != '.' && !c.is_ascii_digit())
            .next()
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("a number after {key:?} in {line:?}"))
    };
    lines
        .windows(2)
        .filter(|w| w[0].trim_start().starts_with("N="))
        .map(|w| {
            let n = number_after(w[0], "N=") as usize;
            let chunks = number_after(w[0], "chunks");
            let p99 = number_after(w[1], "p99");
            let wire = &w[1][w[1].find("wire").expect("wire")..];
            let wire_p99 = number_after(wire, "/");
            (n, chunks, p99, wire_p99)
        })
        .collect()
}

/// A short bench-serve run with its temporary folder (random checkpoint, the robots' logs)
/// under a scratch folder, which it must leave empty.
fn bench_serve(extra: &[&str]) -> String {
    let scratch = tmp("bench-serve");
    let o = Command::new(bin("bilat-brain"))
        .args(["bench-serve", "--robots", "1,2", "--seconds", "1"])
        .args(extra)
        .env("TMPDIR", &scratch)
        .output()
        .expect("bilat-brain bench-serve");
    let log = text(&o);
    assert!(o.status.success(), "{log}");
    let left: Vec<_> = std::fs::read_dir(&scratch)
        .expect("scratch folder")
        .map(|e| e.expect("entry").path())
        .collect();
    assert!(left.is_empty(), "bench-serve left {left:?}\n{log}");
    log
}

#[test]
fn bench_serve_measures_robots_in_a_child_process_and_in_process() {
    for (extra, place) in [
        (&[][..], "robots in a child process"),
        (&["--in-process"][..], "robots in this process"),
    ] {
        let log = bench_serve(extra);
        assert!(log.contains(place), "{log}");
        let r = rounds(&log);
        assert_eq!(r.iter().map(|r| r.0).collect::<Vec<_>>(), [1, 2], "{log}");
        for (n, chunks, p99, wire_p99) in r {
            // Timings are not asserted; that chunks came back and were split is.
            assert!(chunks > 5.0, "N={n}: {chunks} chunks/s\n{log}");
            assert!(
                p99.is_finite() && p99 > 0.0 && wire_p99.is_finite(),
                "N={n}\n{log}"
            );
            assert!(
                wire_p99 < p99,
                "N={n}: wire {wire_p99} ≥ round trip {p99}\n{log}"
            );
        }
        assert!(log.contains("wire share p99 ≤ 1 ms (target):"), "{log}");
    }
}
