//! Black-box test of `bilat-brain evaluate` on a reduced run: 1 + 1 demonstrations, a model
//! trained for a few steps, 1 trial per instruction in closed loop (`serve` + two `bilat-edge
//! run` on a private loopback endpoint). Checks the report's structure and ranges, the files
//! (run MCAPs, histogram PNGs, report.json), the scoring of known data (the demonstrations
//! rescored as if they were runs: W1 = 0, in band, ordered → ○), and the error messages.
//! Policy quality is not asserted here.
#![allow(missing_docs)]

use std::path::{Path, PathBuf};

mod common;
use common::eval::{
    assert_no_children, check_model, evaluate, evaluate_one_trial_each, mcaps, null_or_in,
    rescore_demos, train_briefly,
};
use common::{bin, text, tmp};

const SOFT: &str = "softly grasp the cup";
const STRONG: &str = "strongly grasp the cup";

const STAGES: [&str; 3] = ["pick", "move", "place"];

#[test]
fn evaluate_runs_trials_scores_them_and_writes_the_report() {
    let brain = bin("bilat-brain");
    let _dash = bin("bilat-dash"); // evaluate finds it next to bilat-brain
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
    train_briefly(&brain, &demos, &model);

    // Closed loop: 1 trial per instruction, short trials.
    let out = dir.join("eval");
    let (report, log) =
        evaluate_one_trial_each(&brain, "cup-stacking", &model, &demos, &out, 500, 4.0);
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
    check_model(&models[0], 1, &[SOFT, STRONG], &STAGES);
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
    assert_no_children(&out, &model);

    // Known answers: the demonstrations scored as runs match their own training distribution.
    let out2 = dir.join("rescore");
    let r = rescore_demos(
        &brain,
        &model,
        &demos,
        &out2,
        "cup-stacking",
        &[SOFT, STRONG],
        &STAGES,
    );
    let m = &r["models"][0];
    if demo_ok == 2 {
        for row in m["rows"].as_array().expect("rows") {
            assert_eq!(row["success"]["k"], 1, "{row}");
        }
    }
    // The table form names the grade and the stages.
    let o = evaluate(
        &brain,
        "cup-stacking",
        &model,
        &demos,
        &out2,
        &["--rescore"],
    );
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(
        t.contains("Table I") && t.contains("pick") && t.contains('○') && t.contains(SOFT),
        "{t}"
    );

    // Errors name what is wrong.
    let o = evaluate(
        &brain,
        "cup-stacking",
        Path::new("/nonexistent/model"),
        &demos,
        &out2,
        &[],
    );
    assert!(!o.status.success());
    assert!(text(&o).contains("/nonexistent/model"), "{}", text(&o));
    let o = evaluate(
        &brain,
        "cup-stacking",
        &model,
        Path::new("/nonexistent/demos"),
        &out2,
        &[],
    );
    assert!(!o.status.success());
    assert!(text(&o).contains("/nonexistent/demos"), "{}", text(&o));
    // Seed 1 was a demonstration's.
    let o = evaluate(
        &brain,
        "cup-stacking",
        &model,
        &demos,
        &out2,
        &["--seed", "1"],
    );
    assert!(!o.status.success());
    assert!(text(&o).contains("--seed"), "{}", text(&o));
    let o = evaluate(
        &brain,
        "cup-stacking",
        &model,
        &demos,
        &out2,
        &["--instructions", "gently pet the cup"],
    );
    assert!(!o.status.success());
    assert!(text(&o).contains("gently pet the cup"), "{}", text(&o));
}
