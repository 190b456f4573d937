//! Black-box test of `bilat-brain evaluate` on a reduced run: 1 + 1 demonstrations, a model
//! trained for a few steps, 1 trial per instruction in closed loop (`serve` + two `bilat-edge
//! run` on a private loopback endpoint). Checks the report's structure and ranges, the files
//! (run MCAPs, histogram PNGs, report.json), the scoring of known data (the demonstrations
//! rescored as if they were runs: W1 = 0, in band, ordered → ○), and the error messages.
//! Policy quality is not asserted here.
#![allow(missing_docs)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

mod common;
use common::{bin, text, tmp};

const SOFT: &str = "softly grasp the cup";
const STRONG: &str = "strongly grasp the cup";

fn run(exe: &Path, args: &[&str]) -> Output {
    Command::new(exe).args(args).output().expect("spawn")
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf8 path")
}

fn mcaps(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(Result::ok)
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
                .collect()
        })
        .unwrap_or_default()
}

/// `None` (JSON null) or a number in `[lo, hi]`.
fn null_or_in(v: &Value, lo: f64, hi: f64, what: &str) {
    if v.is_null() {
        return;
    }
    let x = v
        .as_f64()
        .unwrap_or_else(|| panic!("{what}: {v} is not a number"));
    assert!((lo..=hi).contains(&x), "{what} = {x} outside [{lo}, {hi}]");
}

/// Structure and ranges of one model's entry.
fn check_model(m: &Value, trials: u64) {
    assert_eq!(m["label"], "hashed", "{m}");
    let grade = m["grade"].as_str().expect("grade");
    assert!(["○", "△", "×"].contains(&grade), "grade {grade}");
    assert!(m["ordered"].is_boolean());
    let rows = m["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 2);
    let names: Vec<&str> = rows
        .iter()
        .map(|r| r["instruction"].as_str().expect("instruction"))
        .collect();
    assert_eq!(names, vec![SOFT, STRONG]);
    for r in rows {
        assert_eq!(r["trials"], trials);
        let stages: Vec<&str> = r["stages"]
            .as_array()
            .expect("stages")
            .iter()
            .map(|st| {
                assert_eq!(st["n"], trials, "{st}");
                assert!(st["k"].as_u64().expect("k") <= trials, "{st}");
                st["stage"].as_str().expect("stage")
            })
            .collect();
        assert_eq!(stages, vec!["pick", "move", "place"]);
        assert_eq!(r["success"]["n"], trials);
        for q in ["angle", "torque"] {
            null_or_in(&r["in_band"][q], 0.0, 1.0, "in-band");
            null_or_in(&r["w1"][q], 0.0, f64::INFINITY, "W1");
            null_or_in(&r["w1_normalised"][q], 0.0, f64::INFINITY, "normalised W1");
            // Numbers exactly when the runs have grasp samples.
            assert_eq!(
                r["in_band"][q].is_null(),
                r["samples"] == 0,
                "in-band present iff samples: {r}"
            );
        }
    }
}

#[test]
fn evaluate_runs_trials_scores_them_and_writes_the_report() {
    let brain = bin("bilat-brain", "bilat-brain");
    let _dash = bin("bilat-dashboards", "bilat-dash"); // evaluate finds it next to bilat-brain
    let dir = tmp("closed-loop-eval");
    let demos = dir.join("demos");
    let mut demo_ok = 0;
    for (instruction, seed) in [(SOFT, 1), (STRONG, 2)] {
        let o = common::collect("cup-stacking", instruction, 1, seed, &demos);
        if text(&o).contains("1/1 episodes stacked") {
            demo_ok += 1;
        }
    }
    let model = dir.join("model");
    let o = run(
        &brain,
        &[
            "train",
            "--data",
            s(&demos),
            "--encoder",
            "hashed",
            "--out",
            s(&model),
            "--steps",
            "3",
            "--eval-every",
            "3",
            "--checkpoint-every",
            "3",
        ],
    );
    assert!(o.status.success(), "{}", text(&o));

    // Closed loop: 1 trial per instruction, short trials.
    let out = dir.join("eval");
    let o = run(
        &brain,
        &[
            "evaluate",
            "--models",
            s(&model),
            "--train-data",
            s(&demos),
            "--trials",
            "1",
            "--seed",
            "500",
            "--max-duration-s",
            "4",
            "--out",
            s(&out),
            "--json",
        ],
    );
    let log = text(&o);
    assert!(o.status.success(), "{log}");
    let report: Value = serde_json::from_slice(&o.stdout).expect("--json prints the report");
    let on_disk: Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("report.json")).expect("report.json"),
    )
    .expect("report.json is JSON");
    assert_eq!(report, on_disk);
    assert_eq!(report["trials"], 1);
    assert_eq!(report["rescored"], false);
    assert_eq!(report["seeds"][SOFT], serde_json::json!([500]));
    assert_eq!(report["seeds"][STRONG], serde_json::json!([501]));
    // Training distributions: the order comes from the data (soft squeezes less).
    assert_eq!(report["training_order"], serde_json::json!([SOFT, STRONG]));
    for t in report["train"].as_array().expect("train") {
        assert_eq!(t["episodes"], 1);
        assert!(t["samples"].as_u64().expect("samples") > 100, "{t}");
        let tq = &t["spread"]["torque"];
        let (p5, med, p95) = (
            tq["p5"].as_f64().expect("p5"),
            tq["median"].as_f64().expect("median"),
            tq["p95"].as_f64().expect("p95"),
        );
        assert!(p5 <= med && med <= p95, "{t}");
    }
    for q in ["angle", "torque"] {
        let w = report["training_separation"][SOFT][q]
            .as_f64()
            .expect("training W1");
        assert!(
            w > 0.0,
            "the two instructions' training samples differ in {q}"
        );
    }
    let models = report["models"].as_array().expect("models");
    assert_eq!(models.len(), 1);
    check_model(&models[0], 1);
    let runs = mcaps(&out.join("hashed").join("runs"));
    assert_eq!(runs.len(), 2, "one run MCAP per trial: {runs:?}\n{log}");
    assert!(runs.iter().all(|p| {
        p.file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with("run-"))
    }));
    assert_eq!(models[0]["run_files"].as_array().expect("files").len(), 2);
    // The edges' own trial reports ride along (seed per trial, late-tick share in [0, 1]).
    let edge_trials = models[0]["edge_trials"].as_array().expect("edge trials");
    let mut trial_seeds: Vec<u64> = edge_trials
        .iter()
        .map(|t| t["seed"].as_u64().expect("seed"))
        .collect();
    trial_seeds.sort_unstable();
    assert_eq!(trial_seeds, vec![500, 501]);
    null_or_in(&models[0]["late_tick_share"], 0.0, 1.0, "late-tick share");
    let figures = models[0]["figures"].as_array().expect("figures");
    assert_eq!(figures.len(), 2, "{}", models[0]["notes"]);
    for f in figures {
        let p = PathBuf::from(f.as_str().expect("path"));
        let bytes = std::fs::read(&p).expect("PNG exists");
        assert!(bytes.starts_with(b"\x89PNG"), "{} is a PNG", p.display());
    }
    // Children are gone: no serve or edge left on the run's robot ids.
    let ps = Command::new("ps")
        .args(["-eo", "args"])
        .output()
        .expect("ps");
    let ps = String::from_utf8_lossy(&ps.stdout);
    assert!(
        !ps.lines().any(|l| l.contains(s(&out.join("hashed")))
            || (l.contains(" serve ") && l.contains(s(&model)))),
        "a child outlived evaluate:\n{ps}"
    );

    // Known answers: the demonstrations scored as runs match their own training distribution.
    let out2 = dir.join("rescore");
    let runs2 = out2.join("hashed").join("runs");
    std::fs::create_dir_all(&runs2).expect("mkdir");
    for f in mcaps(&demos) {
        std::fs::copy(&f, runs2.join(f.file_name().expect("name"))).expect("copy");
    }
    let o = run(
        &brain,
        &[
            "evaluate",
            "--models",
            s(&model),
            "--train-data",
            s(&demos),
            "--out",
            s(&out2),
            "--rescore",
            "--json",
        ],
    );
    assert!(o.status.success(), "{}", text(&o));
    let r: Value = serde_json::from_slice(&o.stdout).expect("json");
    let m = &r["models"][0];
    check_model(m, 1);
    assert_eq!(m["grade"], "○", "{m}");
    assert_eq!(m["ordered"], true);
    for row in m["rows"].as_array().expect("rows") {
        for q in ["angle", "torque"] {
            assert_eq!(row["w1"][q], 0.0, "{row}");
            assert_eq!(row["w1_normalised"][q], 0.0, "{row}");
            let band = row["in_band"][q].as_f64().expect("in band");
            // The 5th–95th band holds ~90 % of its own samples (more with ties).
            assert!((0.85..=1.0).contains(&band), "{q} in band {band}");
        }
    }
    if demo_ok == 2 {
        for row in m["rows"].as_array().expect("rows") {
            assert_eq!(row["success"]["k"], 1, "{row}");
        }
    }
    // The table form names the grade and the stages.
    let o = run(
        &brain,
        &[
            "evaluate",
            "--models",
            s(&model),
            "--train-data",
            s(&demos),
            "--out",
            s(&out2),
            "--rescore",
        ],
    );
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(
        t.contains("Table I") && t.contains("pick") && t.contains('○') && t.contains(SOFT),
        "{t}"
    );

    // Errors name what is wrong.
    let o = run(
        &brain,
        &[
            "evaluate",
            "--models",
            "/nonexistent/model",
            "--train-data",
            s(&demos),
            "--out",
            s(&out2),
        ],
    );
    assert!(!o.status.success());
    assert!(text(&o).contains("/nonexistent/model"), "{}", text(&o));
    let o = run(
        &brain,
        &[
            "evaluate",
            "--models",
            s(&model),
            "--train-data",
            "/nonexistent/demos",
            "--out",
            s(&out2),
        ],
    );
    assert!(!o.status.success());
    assert!(text(&o).contains("/nonexistent/demos"), "{}", text(&o));
    // Seed 1 was a demonstration's.
    let o = run(
        &brain,
        &[
            "evaluate",
            "--models",
            s(&model),
            "--train-data",
            s(&demos),
            "--seed",
            "1",
            "--out",
            s(&out2),
        ],
    );
    assert!(!o.status.success());
    assert!(text(&o).contains("--seed"), "{}", text(&o));
    let o = run(
        &brain,
        &[
            "evaluate",
            "--models",
            s(&model),
            "--train-data",
            s(&demos),
            "--instructions",
            "gently pet the cup",
            "--out",
            s(&out2),
        ],
    );
    assert!(!o.status.success());
    assert!(text(&o).contains("gently pet the cup"), "{}", text(&o));
    std::fs::remove_dir_all(&dir).ok();
}
