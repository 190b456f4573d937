//! Shared helpers of the black-box tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A release binary of the workspace, built if missing or stale (integration tests of another
/// package do not build it).
pub fn bin(package: &str, name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test exe");
    let dir = exe.parent().and_then(Path::parent).expect("target/release");
    let status = Command::new(env!("CARGO"))
        .args(["build", "--release", "-q", "-p", package, "--bin", name])
        .status()
        .expect("cargo build");
    assert!(status.success(), "building {name}");
    dir.join(name)
}

/// A fresh temporary folder.
pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bilat-bb-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).expect("tmp dir");
    d
}

/// stdout and stderr together.
pub fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}
