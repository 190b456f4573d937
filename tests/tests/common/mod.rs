//! Shared helpers of the black-box tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub mod eval;
pub mod replay;
mod scratch;

pub use scratch::tmp;

/// A release binary of the workspace, built if missing or stale (integration tests of another
/// package do not build it). Builds every binary of the workspace at once, as `cargo build
/// --release` at the root does: one feature set for all of them, so that after that build this
/// is a no-op (`-p <package>` would resolve each package's own features and rebuild zenoh,
/// rerun and candle once per package).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test exe");
    let dir = exe.parent().and_then(Path::parent).expect("target/release");
    let status = Command::new(env!("CARGO"))
        .args(["build", "--release", "-q", "--workspace", "--bins"])
        .status()
        .expect("cargo build");
    assert!(status.success(), "building {name}");
    dir.join(name)
}

/// `bilat-edge collect --task <task> --instruction <instruction> --episodes <episodes> --seed
/// <seed> --no-zenoh --out <out>`, asserted to succeed; its output.
pub fn collect(task: &str, instruction: &str, episodes: u32, seed: u64, out: &Path) -> Output {
    let o = Command::new(bin("bilat-edge"))
        .args(["collect", "--task", task, "--instruction", instruction])
        .args([
            "--episodes",
            &episodes.to_string(),
            "--seed",
            &seed.to_string(),
        ])
        .args(["--no-zenoh", "--out"])
        .arg(out)
        .output()
        .expect("bilat-edge collect");
    assert!(o.status.success(), "{}", text(&o));
    o
}

/// stdout and stderr together.
pub fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// A Zenoh peer listening on a loopback port derived from `port_base` and the process id (so
/// concurrent test binaries do not collide), multicast scouting off. Returns the session and
/// the endpoint for the binaries' `--connect`.
pub fn listening_session(port_base: u16) -> (zenoh::Session, String) {
    use zenoh::Wait as _;
    let port = port_base + (std::process::id() % 20_000) as u16;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", "\"peer\"").expect("mode");
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .expect("scouting");
    config
        .insert_json5("listen/endpoints", &format!("[\"{endpoint}\"]"))
        .expect("listen");
    (zenoh::open(config).wait().expect("zenoh session"), endpoint)
}
