//! Shared helpers of the black-box tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub mod eval;
pub mod replay;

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

/// Set to keep the black-box tests' scratch folders (e.g. to look at a failed test's MCAPs).
pub const KEEP_ENV: &str = "BILAT_KEEP_TEST_DIRS";

/// A fresh temporary folder, removed when dropped — also when the test fails, unless
/// [`KEEP_ENV`] is set (a failing test then says where its files are).
pub struct Scratch(PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<std::ffi::OsStr> for Scratch {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.0.as_os_str()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::env::var_os(KEEP_ENV).is_some() {
            eprintln!("kept {} ({KEEP_ENV} is set)", self.0.display());
        } else {
            if std::thread::panicking() {
                eprintln!(
                    "removing {} (set {KEEP_ENV}=1 to keep a failed test's files)",
                    self.0.display()
                );
            }
            std::fs::remove_dir_all(&self.0).ok();
        }
    }
}

/// A fresh temporary folder (see [`Scratch`]).
pub fn tmp(name: &str) -> Scratch {
    let d = std::env::temp_dir().join(format!("bilat-bb-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).expect("tmp dir");
    Scratch(d)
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
