//! Scratch folders of the tests, removed when dropped (also when a test fails). Shared by the
//! black-box tests here and `edge/tests` (included there by `#[path]`).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// Set to keep the tests' scratch folders (e.g. to look at a failed test's MCAPs).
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
