//! Helpers of the `bilat-brain evaluate` black-box tests (cup and sponge): running the
//! binaries, and the checks of a report's structure and ranges.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

use super::text;

/// Runs `exe` with `args` to completion.
pub fn run(exe: &Path, args: &[&str]) -> Output {
    Command::new(exe).args(args).output().expect("spawn")
}

/// `bilat-brain evaluate --task <task> --models <model> --train-data <demos> --out <out>`
/// followed by `extra`.
pub fn evaluate(
    brain: &Path,
    task: &str,
    model: &Path,
    demos: &Path,
    out: &Path,
    extra: &[&str],
) -> Output {
    let mut args = vec![
        "evaluate",
        "--task",
        task,
        "--models",
        s(model),
        "--train-data",
        s(demos),
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    run(brain, &args)
}

/// One short trial per instruction in closed loop (`evaluate --trials 1 --json`), asserted to
/// succeed and to write the report it prints; the report and the log.
pub fn evaluate_one_trial_each(
    brain: &Path,
    task: &str,
    model: &Path,
    demos: &Path,
    out: &Path,
    seed: u64,
    max_duration_s: f64,
) -> (Value, String) {
    let (seed, max_s) = (seed.to_string(), max_duration_s.to_string());
    let o = evaluate(
        brain,
        task,
        model,
        demos,
        out,
        &[
            "--trials",
            "1",
            "--seed",
            &seed,
            "--max-duration-s",
            &max_s,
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
    assert_eq!(report["task"], task);
    assert_eq!(report["trials"], 1);
    (report, log)
}

/// A path as an argument.
pub fn s(p: &Path) -> &str {
    p.to_str().expect("utf8 path")
}

/// The `*.mcap` files of `dir` (none when it does not exist).
pub fn mcaps(dir: &Path) -> Vec<PathBuf> {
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
pub fn null_or_in(v: &Value, lo: f64, hi: f64, what: &str) {
    if v.is_null() {
        return;
    }
    let x = v
        .as_f64()
        .unwrap_or_else(|| panic!("{what}: {v} is not a number"));
    assert!((lo..=hi).contains(&x), "{what} = {x} outside [{lo}, {hi}]");
}

/// `bilat-brain train --encoder hashed` for a few steps: a checkpoint to evaluate.
pub fn train_briefly(brain: &Path, demos: &Path, model: &Path) {
    let o = run(
        brain,
        &[
            "train",
            "--data",
            s(demos),
            "--encoder",
            "hashed",
            "--out",
            s(model),
            "--steps",
            "3",
            "--eval-every",
            "3",
            "--checkpoint-every",
            "3",
        ],
    );
    assert!(o.status.success(), "{}", text(&o));
}

/// Structure and ranges of one model's entry of the report (label `hashed`): one row per
/// instruction in `instructions` order, each with `trials` trials and the task's `stages`.
pub fn check_model(m: &Value, trials: u64, instructions: &[&str], stages: &[&str]) {
    assert_eq!(m["label"], "hashed", "{m}");
    let grade = m["grade"].as_str().expect("grade");
    assert!(["○", "△", "×"].contains(&grade), "grade {grade}");
    assert!(m["ordered"].is_boolean());
    let rows = m["rows"].as_array().expect("rows");
    let names: Vec<&str> = rows
        .iter()
        .map(|r| r["instruction"].as_str().expect("instruction"))
        .collect();
    assert_eq!(names, instructions);
    for r in rows {
        assert_eq!(r["trials"], trials);
        let got: Vec<&str> = r["stages"]
            .as_array()
            .expect("stages")
            .iter()
            .map(|st| {
                assert_eq!(st["n"], trials, "{st}");
                assert!(st["k"].as_u64().expect("k") <= trials, "{st}");
                st["stage"].as_str().expect("stage")
            })
            .collect();
        assert_eq!(got, stages);
        assert_eq!(r["success"]["n"], trials);
        // Every trial's arm path is compared with the demonstrations'.
        let dev = r["path_deviation_trials"]
            .as_array()
            .expect("path deviations");
        assert_eq!(dev.len() as u64, trials, "{r}");
        for d in dev {
            null_or_in(d, 0.0, 10.0, "path deviation");
        }
        null_or_in(&r["path_deviation"], 0.0, 10.0, "path deviation");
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

/// Rescoring the demonstrations as if they were runs (copied into `<out>/hashed/runs`) is the
/// known answer: W1 = 0, in band ~90 % (the 5th–95th band of its own samples), ordered → ○.
/// Returns the rescored report.
pub fn rescore_demos(
    brain: &Path,
    model: &Path,
    demos: &Path,
    out: &Path,
    task: &str,
    instructions: &[&str],
    stages: &[&str],
) -> Value {
    let runs = out.join("hashed").join("runs");
    std::fs::create_dir_all(&runs).expect("mkdir");
    for f in mcaps(demos) {
        std::fs::copy(&f, runs.join(f.file_name().expect("name"))).expect("copy");
    }
    let o = evaluate(brain, task, model, demos, out, &["--rescore", "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let r: Value = serde_json::from_slice(&o.stdout).expect("json");
    let m = &r["models"][0];
    check_model(m, 1, instructions, stages);
    assert_eq!(m["grade"], "○", "{m}");
    assert_eq!(m["ordered"], true);
    for row in m["rows"].as_array().expect("rows") {
        // A demonstration never leaves the demonstrated poses.
        assert_eq!(row["path_deviation"], 0.0, "{row}");
        for q in ["angle", "torque"] {
            assert_eq!(row["w1"][q], 0.0, "{row}");
            assert_eq!(row["w1_normalised"][q], 0.0, "{row}");
            let band = row["in_band"][q].as_f64().expect("in band");
            // The 5th–95th band holds ~90 % of its own samples (more with ties).
            assert!((0.85..=1.0).contains(&band), "{q} in band {band}");
        }
    }
    r
}

/// No `serve` or edge child left behind by an evaluation into `out` of `model`.
pub fn assert_no_children(out: &Path, model: &Path) {
    let ps = Command::new("ps")
        .args(["-eo", "args"])
        .output()
        .expect("ps");
    let ps = String::from_utf8_lossy(&ps.stdout);
    assert!(
        !ps.lines().any(|l| l.contains(s(&out.join("hashed")))
            || (l.contains(" serve ") && l.contains(s(model)))),
        "a child outlived evaluate:\n{ps}"
    );
}
