//! Child processes of `bilat-brain evaluate` and `bilat-brain demo`: the sibling binaries
//! (`bilat-edge`, `bilat-dash`, this `bilat-brain`), a guard that kills its process when it is
//! dropped (an error, a panic, Ctrl-C), logs, and waiting with a deadline and a stop flag.
//!
//! The brain never links the edge or the dashboards: it runs their binaries, found next to its
//! own executable (`cargo build --release` puts them all in `target/release`).

use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::SyncSender;
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::BrainError;

/// How often waits look at the child and the stop flag.
const POLL: Duration = Duration::from_millis(100);

/// This executable (`bilat-brain`). When the file was replaced while we run (a `cargo build`
/// during a long demo), Linux reports `<path> (deleted)`: the path itself, now holding the new
/// build, is what to run.
pub fn this_exe() -> Result<PathBuf, BrainError> {
    let exe = std::env::current_exe()
        .map_err(|e| BrainError::Process(format!("cannot find this executable's path: {e}")))?;
    Ok(undeleted(exe))
}

/// `<path> (deleted)` → `<path>` when `<path>` exists.
fn undeleted(exe: PathBuf) -> PathBuf {
    if let Some(s) = exe.to_str()
        && let Some(original) = s.strip_suffix(" (deleted)")
        && Path::new(original).is_file()
    {
        return PathBuf::from(original);
    }
    exe
}

/// Where a sibling binary `name` of this executable would be.
pub fn sibling_path(name: &str) -> Result<PathBuf, BrainError> {
    let exe = this_exe()?;
    let dir = exe
        .parent()
        .ok_or_else(|| BrainError::Process(format!("{} has no parent folder", exe.display())))?;
    Ok(dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX)))
}

/// A sibling binary that must exist, e.g. `bilat-edge`.
pub fn sibling(name: &str) -> Result<PathBuf, BrainError> {
    let p = sibling_path(name)?;
    if p.is_file() {
        Ok(p)
    } else {
        Err(BrainError::Process(format!(
            "{name} not found at {}: build it with `cargo build --release` (all Bi-LAT binaries \
             must sit in the same folder)",
            p.display()
        )))
    }
}

/// A sibling binary that may be missing (then `None`).
pub fn optional_sibling(name: &str) -> Option<PathBuf> {
    sibling_path(name).ok().filter(|p| p.is_file())
}

/// A loopback TCP endpoint on a port that was free a moment ago (the OS picked it), for a
/// Zenoh session of our own that does not meet other processes on the well-known port.
pub fn free_loopback_endpoint() -> Result<String, BrainError> {
    let l = std::net::TcpListener::bind("127.0.0.1:0")
        .map_err(|e| BrainError::Process(format!("cannot find a free loopback port: {e}")))?;
    let port = l
        .local_addr()
        .map_err(|e| BrainError::Process(format!("cannot find a free loopback port: {e}")))?
        .port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

/// Creates `dir` (and parents).
pub fn create_dir(dir: &Path) -> Result<(), BrainError> {
    std::fs::create_dir_all(dir).map_err(|error| BrainError::Io {
        path: dir.to_owned(),
        error,
    })
}

/// A running child process, killed (and reaped) when dropped unless it has exited.
///
/// With a log, its stdout and stderr are copied line by line into the log file by two reader
/// threads; stdout lines are also sent, tagged, to an optional channel (a full channel makes the
/// reader wait; a dropped receiver is ignored).
#[derive(Debug)]
pub struct Proc {
    name: String,
    child: Child,
    log: Option<PathBuf>,
    readers: Vec<JoinHandle<()>>,
    exited: Option<ExitStatus>,
}

impl Proc {
    /// Spawns `cmd` with stdout and stderr into `log` (created or truncated), stdout lines also
    /// to `lines` as `(tag, line)`.
    pub fn spawn_logged(
        name: &str,
        cmd: &mut Command,
        log: &Path,
        lines: Option<(usize, SyncSender<(usize, String)>)>,
    ) -> Result<Self, BrainError> {
        let file = File::create(log).map_err(|error| BrainError::Io {
            path: log.to_owned(),
            error,
        })?;
        let file = Arc::new(Mutex::new(file));
        let mut child = cmd
            .env("NO_COLOR", "1") // plain text in the log files
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| spawn_error(name, cmd, &e))?;
        let mut readers = Vec::new();
        if let Some(out) = child.stdout.take() {
            let file = file.clone();
            readers.push(reader_thread(name, "out", out, file, lines)?);
        }
        if let Some(err) = child.stderr.take() {
            readers.push(reader_thread(name, "err", err, file, None)?);
        }
        Ok(Self {
            name: name.to_owned(),
            child,
            log: Some(log.to_owned()),
            readers,
            exited: None,
        })
    }

    /// Spawns `cmd` on this terminal (stdin closed, stdout and stderr shared), so its own
    /// progress bars show.
    pub fn spawn_inherited(name: &str, cmd: &mut Command) -> Result<Self, BrainError> {
        let child = cmd
            .stdin(Stdio::null())
            .spawn()
            .map_err(|e| spawn_error(name, cmd, &e))?;
        Ok(Self {
            name: name.to_owned(),
            child,
            log: None,
            readers: Vec::new(),
            exited: None,
        })
    }

    /// Its name in messages.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Its log file, if it has one.
    pub fn log(&self) -> Option<&Path> {
        self.log.as_deref()
    }

    /// `Some(status)` once it has exited (reader threads joined, so its log is complete).
    pub fn try_status(&mut self) -> Result<Option<ExitStatus>, BrainError> {
        if self.exited.is_none() {
            match self.child.try_wait() {
                Ok(Some(s)) => {
                    for r in self.readers.drain(..) {
                        let _ = r.join();
                    }
                    self.exited = Some(s);
                }
                Ok(None) => {}
                Err(e) => {
                    return Err(BrainError::Process(format!(
                        "cannot query {}: {e}",
                        self.name
                    )));
                }
            }
        }
        Ok(self.exited)
    }

    /// Ok when it exited successfully, else an error with its status and the end of its log.
    pub fn check(&self, status: ExitStatus) -> Result<(), BrainError> {
        if status.success() {
            Ok(())
        } else {
            Err(BrainError::Process(format!(
                "{} failed ({status}){}",
                self.name,
                self.log_tail(20)
            )))
        }
    }

    /// The last `n` lines of its log, as "; last lines of LOG:\n…" (empty without a log).
    pub fn log_tail(&self, n: usize) -> String {
        let Some(log) = &self.log else {
            return String::new();
        };
        let text = std::fs::read_to_string(log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        let tail = lines[lines.len().saturating_sub(n)..].join("\n");
        format!("; last lines of {}:\n{tail}", log.display())
    }

    /// Waits until it exits (then [`Proc::check`]), `stop` is set ([`BrainError::Interrupted`],
    /// the process is killed) or `timeout` passes (killed, an error).
    pub fn wait(&mut self, stop: &AtomicBool, timeout: Duration) -> Result<(), BrainError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.try_status()? {
                return self.check(s);
            }
            if stop.load(Ordering::Relaxed) {
                self.kill();
                return Err(BrainError::Interrupted);
            }
            if Instant::now() >= deadline {
                self.kill();
                return Err(BrainError::Process(format!(
                    "{} did not finish within {:.0} s and was stopped{}",
                    self.name,
                    timeout.as_secs_f64(),
                    self.log_tail(20)
                )));
            }
            std::thread::sleep(POLL);
        }
    }

    /// Kills it (if still running) and reaps it.
    pub fn kill(&mut self) {
        if self.exited.is_some() {
            return;
        }
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        if let Ok(s) = self.child.wait() {
            self.exited = Some(s);
        }
        for r in self.readers.drain(..) {
            let _ = r.join();
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

fn spawn_error(name: &str, cmd: &Command, e: &std::io::Error) -> BrainError {
    BrainError::Process(format!(
        "cannot start {name} ({}): {e}",
        cmd.get_program().to_string_lossy()
    ))
}

fn reader_thread(
    name: &str,
    stream: &str,
    pipe: impl std::io::Read + Send + 'static,
    log: Arc<Mutex<File>>,
    lines: Option<(usize, SyncSender<(usize, String)>)>,
) -> Result<JoinHandle<()>, BrainError> {
    std::thread::Builder::new()
        .name(format!("log-{stream}-{name}"))
        .spawn(move || {
            for line in BufReader::new(pipe).lines() {
                let Ok(line) = line else { break };
                {
                    let mut f = log.lock().unwrap_or_else(PoisonError::into_inner);
                    let _ = writeln!(f, "{line}");
                }
                if let Some((tag, tx)) = &lines {
                    let _ = tx.send((*tag, line));
                }
            }
        })
        .map_err(|e| BrainError::Process(format!("cannot start a log thread: {e}")))
}

/// A command line as text (for logs and reuse checks).
pub fn command_text(cmd: &Command) -> String {
    std::iter::once(cmd.get_program())
        .chain(cmd.get_args())
        .map(|a| {
            let s = a.to_string_lossy();
            if s.contains(' ') {
                format!("{s:?}")
            } else {
                s.into_owned()
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replaced_executable_is_found_at_its_path() {
        let dir = std::env::temp_dir().join(format!("bilat-procs3-{}", std::process::id()));
        create_dir(&dir).expect("dir");
        let exe = dir.join("bilat-brain");
        std::fs::write(&exe, b"new build").expect("write");
        let deleted = PathBuf::from(format!("{} (deleted)", exe.display()));
        assert_eq!(undeleted(deleted), exe);
        let gone = dir.join("gone (deleted)");
        assert_eq!(undeleted(gone.clone()), gone);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_dropped_guard_kills_its_process() {
        let dir = std::env::temp_dir().join(format!("bilat-procs-{}", std::process::id()));
        create_dir(&dir).expect("dir");
        let log = dir.join("sleep.log");
        let p = Proc::spawn_logged("sleep", Command::new("sleep").arg("30"), &log, None)
            .expect("spawn sleep");
        let pid = p.child.id();
        drop(p);
        // Reaped: /proc/<pid> is gone (or belongs to no zombie of ours).
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
        assert!(stat.is_empty() || !stat.contains("(sleep)"), "{stat}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn failures_quote_the_log_and_stop_interrupts() {
        let dir = std::env::temp_dir().join(format!("bilat-procs2-{}", std::process::id()));
        create_dir(&dir).expect("dir");
        let (tx, rx) = std::sync::mpsc::sync_channel(16);
        let mut p = Proc::spawn_logged(
            "failing",
            Command::new("sh").args(["-c", "echo hello; echo oops >&2; exit 3"]),
            &dir.join("f.log"),
            Some((7, tx)),
        )
        .expect("spawn sh");
        let stop = AtomicBool::new(false);
        let e = p
            .wait(&stop, Duration::from_secs(20))
            .expect_err("exit 3")
            .to_string();
        assert!(e.contains("failing failed") && e.contains("oops"), "{e}");
        assert_eq!(rx.recv().expect("line"), (7, "hello".to_owned()));

        let mut p = Proc::spawn_logged(
            "sleeper",
            Command::new("sleep").arg("30"),
            &dir.join("s.log"),
            None,
        )
        .expect("spawn sleep");
        stop.store(true, Ordering::Relaxed);
        assert!(matches!(
            p.wait(&stop, Duration::from_secs(20)),
            Err(BrainError::Interrupted)
        ));
        let e = Proc::spawn_inherited("nothing", &mut Command::new("/nonexistent/bin"))
            .expect_err("no such program")
            .to_string();
        assert!(e.contains("cannot start nothing"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
