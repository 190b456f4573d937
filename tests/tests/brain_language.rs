//! Black-box test of the language path on a small run: a policy trained with a real pretrained
//! sentence encoder (all-MiniLM-L6-v2 through `--encoder bert`) on 2 + 2 paired demonstrations
//! predicts a clearly stronger grip for "strongly grasp the cup" than for "softly grasp the
//! cup" on the same grasp-onset observations (`bilat-brain eval-offline`, which swaps each
//! instruction's embedding into the same samples).
//!
//! 2000 training steps: before trainings were seeded (`act::rng`; candle's CPU initialisation
//! and dropout drew from an unseeded generator), at 1000 steps with the default cosine
//! learning rate 4 of 12 trainings on these demonstrations had not yet learned to read the
//! instruction (strong/soft 1.0–1.4; CI failed on one, 0.0361 / 0.0361 N·m). At 2000 steps
//! 4 of 4 had (1.96–5.4).
//!
//! Env: `BILAT_MINILM_DIR` (the model folder, see `brain/tests/fetch_minilm.sh`); without it
//! the test is skipped, unless `CI` is set, where it fails.
#![allow(missing_docs)]

use std::process::Command;

mod common;
use common::{bin, text, tmp};

/// The predicted grip [N·m] of each instruction from eval-offline's output lines
/// `  <instruction>   0.0123 N·m  (256 samples)`.
fn grip(out: &str, instruction: &str) -> f64 {
    let line = out
        .lines()
        .find(|l| l.trim_start().starts_with(instruction) && l.contains("N·m"))
        .unwrap_or_else(|| panic!("no grip line for {instruction:?} in:\n{out}"));
    line[line.find(instruction).expect("found") + instruction.len()..]
        .split_whitespace()
        .next()
        .expect("a number")
        .parse()
        .expect("a number")
}

#[test]
fn a_policy_with_a_pretrained_encoder_grips_by_the_instruction() {
    let Some(minilm) = std::env::var_os("BILAT_MINILM_DIR").filter(|d| !d.is_empty()) else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI is set but BILAT_MINILM_DIR is not: run brain/tests/fetch_minilm.sh DIR and export it"
        );
        eprintln!("skipped: set BILAT_MINILM_DIR (see brain/tests/fetch_minilm.sh)");
        return;
    };
    let (soft, strong) = ("softly grasp the cup", "strongly grasp the cup");
    let dir = tmp("language");
    let data = dir.join("data");
    // Paired: the same two cup layouts for both instructions, so only the words differ.
    for instruction in [soft, strong] {
        let o = Command::new(bin("bilat-edge"))
            .args(["collect", "--instruction", instruction])
            .args(["--episodes", "2", "--seed", "1", "--no-zenoh", "--out"])
            .arg(&data)
            .output()
            .expect("bilat-edge collect");
        assert!(o.status.success(), "{}", text(&o));
    }
    let model = dir.join("model");
    let o = Command::new(bin("bilat-brain"))
        .args(["train", "--encoder", "bert", "--encoder-dir"])
        .arg(&minilm)
        .arg("--data")
        .arg(&data)
        .arg("--out")
        .arg(&model)
        .args(["--steps", "2000", "--eval-every", "1000"])
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("bilat-brain train");
    assert!(o.status.success(), "{}", text(&o));
    let o = Command::new(bin("bilat-brain"))
        .args(["eval-offline", "--encoder-dir"])
        .arg(&minilm)
        .arg("--model")
        .arg(&model)
        .arg("--data")
        .arg(&data)
        .args(["--samples", "256"])
        .output()
        .expect("bilat-brain eval-offline");
    let out = text(&o);
    assert!(o.status.success(), "{out}");
    let (g_soft, g_strong) = (grip(&out, soft), grip(&out, strong));
    eprintln!("predicted onset grip: soft {g_soft:.4} N·m, strong {g_strong:.4} N·m");
    assert!(
        g_strong > 1.5 * g_soft && g_strong - g_soft > 0.005,
        "the instruction must set the grip: soft {g_soft:.4} N·m, strong {g_strong:.4} N·m\n{out}"
    );
}
