//! Black-box tests of `bilat-brain` on real `bilat-edge` recordings: train (embedded encoder and
//! Bi-ACT), validation loss falls, checkpoint + resume, offline evaluation, bad files, missing
//! encoder files.
#![allow(missing_docs)]

use std::path::Path;
use std::process::{Command, Output};

mod common;
use common::{bin, text, tmp};

fn brain(args: &[&str]) -> Output {
    Command::new(bin("bilat-brain"))
        .args(args)
        .output()
        .expect("bilat-brain")
}

/// `bilat-brain train --data <data> --encoder <encoder> --out <out> --steps <steps> <extra…>`.
fn train(data: &str, encoder: &str, out: &str, steps: &str, extra: &[&str]) -> Output {
    let mut args = vec![
        "train",
        "--data",
        data,
        "--encoder",
        encoder,
        "--out",
        out,
        "--steps",
        steps,
    ];
    args.extend_from_slice(extra);
    brain(&args)
}

fn collect(out: &Path) {
    for (instruction, seed) in [("softly grasp the cup", 1), ("strongly grasp the cup", 11)] {
        common::collect("cup-stacking", instruction, 2, seed, out);
    }
}

/// "validation L1 a → b" from the train output.
fn val_losses(out: &str) -> (f32, f32) {
    let line = out
        .lines()
        .find(|l| l.contains("validation L1") && l.contains(" → "))
        .expect("summary line");
    let tail = line.split("validation L1 ").nth(1).expect("losses");
    let mut parts = tail.split(" → ");
    let a: f32 = parts.next().expect("first").trim().parse().expect("number");
    let b: f32 = parts
        .next()
        .expect("last")
        .split(';')
        .next()
        .expect("last")
        .trim()
        .parse()
        .expect("number");
    (a, b)
}

#[test]
fn train_resume_and_evaluate_on_recorded_demonstrations() {
    let dir = tmp("brain");
    let data = dir.join("data");
    collect(&data);
    // A damaged file is reported by name and skipped.
    std::fs::write(data.join("broken.mcap"), b"garbage").expect("write");
    let model = dir.join("model");
    let d = data.to_str().expect("utf8");
    let m = model.to_str().expect("utf8");
    let o = train(
        d,
        "hashed",
        m,
        "120",
        &["--eval-every", "60", "--checkpoint-every", "60"],
    );
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("broken.mcap"), "the bad file is named: {t}");
    let (first, last) = val_losses(&t);
    eprintln!("hashed: validation L1 {first} -> {last}");
    assert!(
        last < 0.8 * first,
        "validation L1 falls clearly: {first} -> {last}"
    );
    for f in ["model.safetensors", "checkpoint.json"] {
        assert!(model.join(f).exists(), "{f}");
    }
    // Resume continues from step 120.
    let o = train(d, "hashed", m, "140", &["--eval-every", "20", "--resume"]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("after 140 steps"), "{t}");
    // Resuming with another encoder is refused.
    let o = train(d, "none", m, "150", &["--resume"]);
    assert!(!o.status.success());
    // Offline evaluation.
    let o = brain(&["eval-offline", "--model", m, "--data", d]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(
        t.contains("L1")
            && t.contains("softly grasp the cup")
            && t.contains("strongly grasp the cup"),
        "{t}"
    );
    // The felt-grip measurement finds the demonstrations' holds and reports a finite gain.
    let gains: Vec<f64> = t
        .lines()
        .filter_map(|l| l.split("torque gain ").nth(1))
        .filter_map(|r| r.split(';').next()?.trim().parse().ok())
        .collect();
    assert!(
        t.contains("felt grip on settled holds")
            && gains.len() == 2
            && gains.iter().all(|g| g.is_finite()),
        "{t}"
    );
    // Bi-ACT trains too, and a training is reproducible: the same seed gives the same
    // weights byte for byte, another seed others.
    let biact = |name: &str, seed: &str| {
        let out = dir.join(name);
        let o = train(
            d,
            "none",
            out.to_str().expect("utf8"),
            "20",
            &["--eval-every", "20", "--seed", seed],
        );
        assert!(o.status.success(), "{}", text(&o));
        std::fs::read(out.join("model.safetensors")).expect("weights")
    };
    let first = biact("biact", "3");
    assert!(first == biact("biact-again", "3"), "seed 3 twice");
    let other = biact("biact-other", "4");
    assert!(first != other, "seeds 3 and 4");
    // An ensemble of two is those two trainings, seeds 3 and 4, and offline evaluation takes
    // its folder (member by member).
    let ens = dir.join("biact-ensemble");
    let e = ens.to_str().expect("utf8");
    let o = train(
        d,
        "none",
        e,
        "20",
        &["--eval-every", "20", "--seed", "3", "--members", "2"],
    );
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("ensemble of 2 member(s)"), "{t}");
    let member = |i: usize| {
        std::fs::read(ens.join(format!("member-{i}/model.safetensors"))).expect("member weights")
    };
    assert!(
        member(0) == first && member(1) == other,
        "members are seeds 3 and 4"
    );
    let o = brain(&["eval-offline", "--model", e, "--data", d]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(
        t.contains("ensemble of 2 members") && t.contains("member-1"),
        "{t}"
    );
    let o = train(d, "none", e, "30", &["--resume"]);
    assert!(
        !o.status.success(),
        "an ensemble folder is not one checkpoint to resume"
    );
    let o = train(d, "none", e, "30", &["--resume", "--members", "2"]);
    assert!(o.status.success(), "each member resumes: {}", text(&o));
    // A policy can see some of the cameras or none; the checkpoint names them, and offline
    // evaluation picks the same ones from the recordings.
    for (name, cameras, want) in [
        ("one-camera", "gripper", r#""cameras":["gripper"]"#),
        ("state-only", "none", r#""cameras":[]"#),
    ] {
        let out = dir.join(name);
        let m = out.to_str().expect("utf8");
        let o = train(
            d,
            "hashed",
            m,
            "20",
            &["--eval-every", "20", "--cameras", cameras],
        );
        assert!(o.status.success(), "{}", text(&o));
        let meta = std::fs::read_to_string(out.join("checkpoint.json")).expect("meta");
        assert!(
            meta.replace([' ', '\n'], "").contains(want),
            "{name}: {meta}"
        );
        let o = brain(&["eval-offline", "--model", m, "--data", d]);
        assert!(o.status.success(), "{name}: {}", text(&o));
    }
    // A policy given its recent motion and the elapsed time trains, the checkpoint says so,
    // and offline evaluation measures both the same way.
    let hist = dir.join("history");
    let h = hist.to_str().expect("utf8");
    let o = train(
        d,
        "hashed",
        h,
        "20",
        &[
            "--eval-every",
            "20",
            "--history-frames",
            "5",
            "--elapsed-time",
        ],
    );
    assert!(o.status.success(), "{}", text(&o));
    let meta = std::fs::read_to_string(hist.join("checkpoint.json")).expect("meta");
    let meta = meta.replace([' ', '\n'], "");
    assert!(
        meta.contains(r#""history_frames":5"#) && meta.contains(r#""elapsed_time":true"#),
        "{meta}"
    );
    let o = brain(&["eval-offline", "--model", h, "--data", d]);
    assert!(o.status.success(), "history: {}", text(&o));
    // A camera the recordings lack is named, with the ones they have.
    let o = train(
        d,
        "hashed",
        dir.join("no-such-camera").to_str().expect("utf8"),
        "20",
        &["--cameras", "overhead,wrist"],
    );
    let t = text(&o);
    assert!(!o.status.success());
    assert!(
        t.contains("\"wrist\"") && t.contains("overhead, side, gripper"),
        "{t}"
    );
}

#[test]
fn missing_encoder_files_and_bad_arguments_are_explained() {
    let dir = tmp("brain-bad");
    let o = brain(&[
        "embed",
        "--encoder",
        "siglip",
        "--encoder-dir",
        "/nonexistent/siglip",
        "softly grasp the cup",
    ]);
    assert!(!o.status.success());
    let t = text(&o);
    assert!(
        t.contains("/nonexistent/siglip") && t.contains("hashed"),
        "{t}"
    );
    let o = brain(&[
        "train",
        "--data",
        dir.to_str().expect("utf8"),
        "--out",
        dir.join("m").to_str().expect("utf8"),
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("no .mcap"), "{}", text(&o));
    let o = brain(&[
        "eval-offline",
        "--model",
        "/nonexistent/model",
        "--data",
        dir.to_str().expect("utf8"),
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("/nonexistent/model"), "{}", text(&o));
    let o = brain(&["embed", "softly grasp the cup", "strongly grasp the cup"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("hashed"), "{}", text(&o));
}

/// Ctrl-C while the second member of an ensemble trains: the first member is the ensemble, the
/// interrupted one stays out of `ensemble.json` (a barely trained member would pull the mean
/// off) with its checkpoint, and `--resume` finishes it and brings it in.
#[test]
fn an_interrupted_member_stays_out_of_the_ensemble_until_it_is_finished() {
    use std::io::{BufRead as _, BufReader};
    use std::process::Stdio;

    let dir = tmp("brain-interrupted-member");
    let data = dir.join("data");
    for (instruction, seed) in [("softly grasp the cup", 1), ("strongly grasp the cup", 1)] {
        common::collect("cup-stacking", instruction, 1, seed, &data);
    }
    let ens = dir.join("ensemble");
    let args = |extra: &[&str]| {
        let mut a = vec![
            "train",
            "--data",
            data.to_str().expect("utf8"),
            "--encoder",
            "none",
        ];
        a.extend_from_slice(&["--out", ens.to_str().expect("utf8"), "--members", "2"]);
        a.extend_from_slice(&[
            "--steps",
            "30",
            "--eval-every",
            "30",
            "--checkpoint-every",
            "10",
        ]);
        a.extend_from_slice(extra);
        a.into_iter().map(str::to_owned).collect::<Vec<_>>()
    };
    let mut child = Command::new(bin("bilat-brain"))
        .args(args(&[]))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("bilat-brain train");
    let stdout = BufReader::new(child.stdout.take().expect("stdout"));
    let mut seen = Vec::new();
    for line in stdout.lines() {
        let line = line.expect("line");
        let second = line.starts_with("member 2/2");
        seen.push(line);
        if second {
            let pid = child.id().to_string();
            let k = Command::new("kill")
                .args(["-INT", &pid])
                .status()
                .expect("kill");
            assert!(k.success());
        }
    }
    let status = child.wait().expect("train exits");
    let log = seen.join("\n");
    assert!(status.success(), "{log}");
    assert!(
        log.contains("member-1 left out of the ensemble: stopped after"),
        "{log}"
    );
    assert!(log.contains("ensemble of 1 member(s)"), "{log}");
    let listed =
        |p: &Path| std::fs::read_to_string(p.join("ensemble.json")).expect("ensemble.json");
    let json = listed(&ens);
    assert!(
        json.contains("member-0") && !json.contains("member-1"),
        "{json}"
    );
    assert!(
        ens.join("member-1/model.safetensors").exists(),
        "its checkpoint is kept"
    );

    let o = brain(
        &args(&["--resume"])
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("ensemble of 2 member(s)"), "{t}");
    let json = listed(&ens);
    assert!(
        json.contains("member-0") && json.contains("member-1"),
        "{json}"
    );
}
