//! Helpers of the dashboard tests (`dash_*.rs`).
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use bilat_dashboards::rrd::RrdSummary;
use bilat_schemas::episode::read_messages;

use crate::common::{self, text};

/// `bilat-dash`, built once per test binary.
pub fn dash() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| common::bin("bilat-dash")).clone()
}

/// `bilat-edge`, built once per test binary.
pub fn edge() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| common::bin("bilat-edge")).clone()
}

pub fn run_dash(args: &[&str]) -> Output {
    Command::new(dash())
        .args(args)
        .output()
        .expect("run bilat-dash")
}

/// Collects `episodes` demonstrations of `instruction` into `out` without Zenoh.
pub fn collect(out: &Path, instruction: &str, episodes: usize, seed: u64) {
    let o = Command::new(edge())
        .args([
            "collect",
            "--instruction",
            instruction,
            "--no-zenoh",
            "--force",
        ])
        .args([
            "--episodes",
            &episodes.to_string(),
            "--seed",
            &seed.to_string(),
        ])
        .arg("--out")
        .arg(out)
        .output()
        .expect("run bilat-edge");
    assert!(o.status.success(), "{}", text(&o));
}

/// The `*.mcap` files of `dir`, sorted.
pub fn mcaps(dir: &Path) -> Vec<PathBuf> {
    let mut f: Vec<PathBuf> = std::fs::read_dir(dir)
        .expect("dir")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    f.sort();
    f
}

/// Messages per topic of an MCAP.
pub fn topic_counts(path: &Path) -> BTreeMap<String, u64> {
    let mut counts = BTreeMap::new();
    read_messages::<bilat_schemas::SchemaError>(path, |m| {
        *counts.entry(m.topic.to_owned()).or_insert(0) += 1;
        Ok(())
    })
    .expect("readable MCAP");
    counts
}

/// Rows of `entity` in a summary (0 if absent).
pub fn rows(s: &RrdSummary, entity: &str) -> u64 {
    s.entities.get(entity).map_or(0, |e| e.rows)
}

pub fn python() -> String {
    std::env::var("BILAT_PYTHON").unwrap_or_else(|_| {
        let venv = "/root/.cache/bilat-venv/bin/python";
        if Path::new(venv).exists() {
            venv.to_owned()
        } else {
            "python3".to_owned()
        }
    })
}

/// The Python rerun-sdk's reading of `rrd` (tests/python/check_rrd.py), or None when the SDK is
/// missing outside CI.
pub fn python_summary(rrd: &Path) -> Option<serde_json::Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_rrd.py");
    let o = Command::new(python())
        .arg(&script)
        .arg(rrd)
        .output()
        .expect("python");
    match o.status.code() {
        Some(0) => Some(serde_json::from_slice(&o.stdout).expect("json from check_rrd.py")),
        Some(3) if std::env::var("CI").is_err() => {
            eprintln!(
                "SKIPPED Python rerun-sdk check (.ci/run installs it): {}",
                text(&o)
            );
            None
        }
        _ => panic!("check_rrd.py failed on {}: {}", rrd.display(), text(&o)),
    }
}

/// Asserts the Python reading agrees with the Rust one on every entity's row counts and
/// timelines.
pub fn assert_python_agrees(rust: &RrdSummary, py: &serde_json::Value) {
    assert_eq!(py["version"], "0.36.3");
    assert_eq!(
        py["recordings"].as_u64(),
        Some(rust.recordings as u64),
        "{py}"
    );
    assert!(
        py["blueprints"].as_u64().unwrap_or(0) >= 1,
        "no blueprint: {py}"
    );
    let ents = py["entities"].as_object().expect("entities");
    for (path, e) in &rust.entities {
        let p = ents
            .get(path)
            .unwrap_or_else(|| panic!("python misses {path}"));
        assert_eq!(p["rows"].as_u64(), Some(e.rows), "{path} rows");
        assert_eq!(
            p["static_rows"].as_u64(),
            Some(e.static_rows),
            "{path} static rows"
        );
        let tl: Vec<String> = p["timelines"]
            .as_array()
            .expect("timelines")
            .iter()
            .map(|t| t.as_str().expect("str").to_owned())
            .collect();
        let expected: Vec<String> = e.timelines.iter().cloned().collect();
        assert_eq!(tl, expected, "{path} timelines");
    }
    assert_eq!(ents.len(), rust.entities.len(), "entity sets differ");
}
