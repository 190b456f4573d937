//! `bilat-brain bench-serve`: the observation → chunk round trip of `serve` over Zenoh on
//! loopback, split into the brain's queue and model time and the rest (the wire share), and the
//! chunk rate each of N robots gets with batching.
//!
//! The simulated robots run in a child process of their own (`bilat-brain bench-serve-robots`,
//! hidden), as an edge does: edge and brain are separate processes that share nothing but
//! Zenoh. `--in-process` runs them as sessions of the benchmark's own process instead, which
//! also shares the process's Zenoh runtime with the server. Prints figures; asserts nothing.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, sync_channel};
use std::time::{Duration, Instant};

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::BrainError;
use crate::act::{Act, ActConfig};
use crate::checkpoint::CheckpointMeta;
use crate::serve::{ServeError, Server};

/// Figures of one `bench-serve` round (N simulated robots against one server).
#[derive(Debug, Clone, Default)]
pub struct ServeRound {
    /// Robots.
    pub robots: usize,
    /// Measured seconds.
    pub seconds: f64,
    /// Observations sent per robot per second.
    pub sent_per_robot_s: f64,
    /// Chunks received per robot per second: mean over robots.
    pub chunks_per_robot_s: f64,
    /// The same, the slowest robot.
    pub min_chunks_per_robot_s: f64,
    /// Mean robots per forward pass in this round.
    pub mean_batch: f64,
    /// Observation → chunk round trip at the robot [ms]: p50, p99.
    pub round_trip_ms: (f64, f64),
    /// Wait at the brain before the pass [ms]: p50, p99.
    pub queue_ms: (f64, f64),
    /// Forward pass (with embedding and (de)normalisation) [ms]: p50, p99.
    pub model_ms: (f64, f64),
    /// Round trip − queue − model [ms] (Zenoh, loopback TCP, CDR both ways, the callback's
    /// decode and checks, scheduling): p50, p99.
    pub wire_ms: (f64, f64),
}

fn p50_p99(mut v: Vec<f64>) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99))
}

/// A randomly initialised `cpu`-config checkpoint at the demo's shapes (OpenManipulator-X, its
/// three 64×64 cameras, the embedded `hashed` encoder), for timing only.
pub fn demo_checkpoint(dir: &Path) -> Result<(), BrainError> {
    use crate::checkpoint::{FORMAT_VERSION, save};
    use crate::dataset::{DatasetConfig, Normalization};
    use crate::text::{EncoderConfig, EncoderKind, load};
    let spec = bilat_schemas::robot::RobotSpec::open_manipulator_x();
    let d = spec.state_dim();
    let encoder = load(&EncoderConfig::new(EncoderKind::Hashed))?
        .identity()
        .clone();
    let act = ActConfig {
        cameras: spec.cameras.len(),
        state_dim: d,
        action_dim: d,
        language_dim: encoder.dim,
        ..ActConfig::cpu()
    };
    let meta = CheckpointMeta {
        format_version: FORMAT_VERSION,
        act,
        norm: Normalization::identity(d),
        encoder,
        cameras: spec.cameras.clone(),
        spec,
        instructions: vec![],
        dataset: DatasetConfig::default(),
        step: 0,
        val_l1: None,
    };
    let varmap = VarMap::new();
    Act::new(
        &meta.act,
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
    )?;
    save(dir, &varmap, &meta)
}

/// One simulated robot's view of a round: when each observation was sent, and per chunk
/// (round trip, queue, model) [s].
#[derive(Default)]
struct RobotLog {
    sent: Vec<Option<Instant>>,
    measure_from: u64,
    samples: Vec<(f64, f64, f64)>,
}

fn sim_observation(
    meta: &CheckpointMeta,
    robot: &bilat_schemas::keys::RobotId,
    seq: u64,
    frames: &[Vec<u8>],
) -> bilat_schemas::msg::Observation {
    use bilat_schemas::msg::{Header, Image, JointState, Observation, Time};
    let dof = meta.spec.dof();
    let t = seq as f64 * 0.01;
    let wave = |k: usize| -> Vec<f64> {
        (0..dof)
            .map(|j| 0.3 * (t * (1.0 + 0.2 * j as f64) + k as f64).sin())
            .collect()
    };
    let (h, w) = (meta.act.image_height, meta.act.image_width);
    let wall = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    Observation {
        header: Header {
            stamp: Time::from_secs_f64(t),
            frame_id: robot.to_string(),
        },
        seq,
        sent_wall_ns: wall,
        instruction: if (seq / 300).is_multiple_of(2) {
            "softly grasp the cup".into()
        } else {
            "strongly grasp the cup".into()
        },
        robot_model: meta.spec.model.clone(),
        follower: JointState {
            header: Header {
                stamp: Time::from_secs_f64(t),
                frame_id: "follower".into(),
            },
            name: meta.spec.joint_names(),
            position: wave(0),
            velocity: wave(1),
            effort: wave(2),
        },
        images: meta
            .cameras
            .iter()
            .enumerate()
            .map(|(c, name)| Image {
                header: Header {
                    stamp: Time::from_secs_f64(t),
                    frame_id: name.clone(),
                },
                height: h as u32,
                width: w as u32,
                encoding: "rgb8".into(),
                is_bigendian: 0,
                step: (3 * w) as u32,
                data: frames[(seq as usize + c) % frames.len()].clone(),
            })
            .collect(),
    }
}

/// What the simulated robots of one round saw: observations sent in the measured window (all
/// robots), and per robot, per chunk answering one of them, (round trip at the robot, queue at
/// the brain, model) [s]. The child process prints it as JSON.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct RobotsReport {
    /// Observations published in the measured window, all robots together.
    pub sent: usize,
    /// Per robot: (round trip, queue, model) [s] of each chunk received.
    pub samples: Vec<Vec<(f64, f64, f64)>>,
}

impl RobotsReport {
    /// The round's figures; `mean_batch` comes from the server's counters.
    fn summarise(&self, seconds: f64, mean_batch: f64) -> ServeRound {
        let n = self.samples.len().max(1);
        let rates: Vec<f64> = self
            .samples
            .iter()
            .map(|s| s.len() as f64 / seconds)
            .collect();
        let all = || self.samples.iter().flatten();
        let ms = |f: fn(&(f64, f64, f64)) -> f64| p50_p99(all().map(|s| f(s) * 1e3).collect());
        ServeRound {
            robots: self.samples.len(),
            seconds,
            sent_per_robot_s: self.sent as f64 / n as f64 / seconds,
            chunks_per_robot_s: rates.iter().sum::<f64>() / n as f64,
            min_chunks_per_robot_s: rates.iter().copied().fold(f64::INFINITY, f64::min),
            mean_batch,
            round_trip_ms: ms(|s| s.0),
            queue_ms: ms(|s| s.1),
            model_ms: ms(|s| s.2),
            wire_ms: ms(|s| s.0 - s.1 - s.2),
        }
    }
}

/// Drives one round's robots: `n` simulated robots, each its own Zenoh session connected to
/// `endpoint`, publishing observations at 100 Hz for `seconds` after every robot got its first
/// chunk. `at_measure` runs once, just before the measured window opens.
fn drive_robots(
    meta: &CheckpointMeta,
    endpoint: &str,
    round: usize,
    n: usize,
    seconds: f64,
    at_measure: &mut dyn FnMut(),
) -> Result<RobotsReport, ServeError> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::sync::{Arc, Barrier, Mutex};
    use std::time::Duration;

    use bilat_schemas::cdr;
    use bilat_schemas::keys::{RobotId, Stream};
    use bilat_schemas::msg::ActionChunk;
    use bilat_schemas::net::{NetArgs, open_session};
    use zenoh::Wait as _;

    let setup = |e: String| ServeError::Setup(e);
    let period = Duration::from_millis(10);
    let total_ticks = (seconds * 100.0) as u64 + 2000;
    let bytes = 3 * meta.act.image_height * meta.act.image_width;
    let frames: Arc<Vec<Vec<u8>>> = Arc::new(
        (0..8_u64)
            .map(|f| {
                let mut x = 0x9E37_79B9_7F4A_7C15_u64 ^ (f + 1);
                (0..bytes)
                    .map(|_| {
                        x ^= x << 13;
                        x ^= x >> 7;
                        x ^= x << 17;
                        (x >> 56) as u8
                    })
                    .collect()
            })
            .collect(),
    );
    let ready = Arc::new(AtomicUsize::new(0));
    let measuring = Arc::new(AtomicBool::new(false));
    let start_measure = Arc::new(Barrier::new(n + 1));
    let mut handles = Vec::new();
    let logs: Vec<Arc<Mutex<RobotLog>>> = (0..n)
        .map(|_| {
            Arc::new(Mutex::new(RobotLog {
                sent: vec![None; total_ticks as usize],
                measure_from: u64::MAX,
                samples: Vec::new(),
            }))
        })
        .collect();
    let mut sent_counts = Vec::new();
    for (i, log) in logs.iter().enumerate() {
        let robot =
            RobotId::new(&format!("bench-{round}-{i}")).map_err(|e| setup(e.to_string()))?;
        let session = open_session(&NetArgs {
            connect: vec![endpoint.to_owned()],
            listen: vec!["tcp/127.0.0.1:0".to_owned()],
            ..NetArgs::default()
        })
        .map_err(|e| setup(e.to_string()))?;
        let sink = Arc::clone(log);
        let got_first = Arc::new(AtomicBool::new(false));
        let first = Arc::clone(&got_first);
        let sub = session
            .declare_subscriber(Stream::ActionChunk.key(&robot))
            .callback(move |s| {
                let now = Instant::now();
                let Ok(c) = cdr::decode::<ActionChunk>(&s.payload().to_bytes()) else {
                    return;
                };
                first.store(true, Ordering::Relaxed);
                let mut l = sink
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
                if c.observation_seq < l.measure_from {
                    return;
                }
                if let Some(Some(sent)) = l.sent.get(c.observation_seq as usize) {
                    let rt = now.duration_since(*sent).as_secs_f64();
                    l.samples.push((rt, c.queue_s, c.model_s));
                }
            })
            .wait()
            .map_err(|e| setup(format!("subscribe: {e}")))?;
        let publisher = session
            .declare_publisher(Stream::Observation.key(&robot))
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .express(true)
            .wait()
            .map_err(|e| setup(format!("publisher: {e}")))?;
        let (meta, frames, log) = (meta.clone(), Arc::clone(&frames), Arc::clone(log));
        let (ready, measuring, barrier) = (
            Arc::clone(&ready),
            Arc::clone(&measuring),
            Arc::clone(&start_measure),
        );
        let sent = Arc::new(AtomicUsize::new(0));
        sent_counts.push(Arc::clone(&sent));
        handles.push(std::thread::spawn(move || {
            let _keep = (&session, &sub);
            let mut buf = Vec::new();
            let mut next = Instant::now();
            let mut seq = 0_u64;
            let mut counted_ready = false;
            let mut phase = 0; // 0 warm-up, 1 measuring
            let mut end = None;
            while seq < total_ticks {
                if phase == 0 {
                    if !counted_ready && got_first.load(Ordering::Relaxed) {
                        counted_ready = true;
                        ready.fetch_add(1, Ordering::SeqCst);
                    }
                    if measuring.load(Ordering::SeqCst) {
                        barrier.wait();
                        phase = 1;
                        log.lock()
                            .unwrap_or_else(std::sync::PoisonError::into_inner)
                            .measure_from = seq;
                        end = Some(Instant::now() + Duration::from_secs_f64(seconds));
                        next = Instant::now();
                    }
                }
                if end.is_some_and(|e| Instant::now() >= e) {
                    break;
                }
                let obs = sim_observation(&meta, &robot, seq, &frames);
                if cdr::encode_into(&obs, &mut buf).is_err() {
                    break;
                }
                let t = Instant::now();
                log.lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .sent[seq as usize] = Some(t);
                if publisher.put(buf.as_slice()).wait().is_ok() && phase == 1 {
                    sent.fetch_add(1, Ordering::Relaxed);
                }
                seq += 1;
                next += period;
                let now = Instant::now();
                if next > now {
                    std::thread::sleep(next - now);
                } else {
                    next = now; // fell behind: do not burst
                }
            }
            // Let the last chunks arrive.
            std::thread::sleep(Duration::from_millis(300));
        }));
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    while ready.load(Ordering::SeqCst) < n {
        if Instant::now() > deadline {
            return Err(setup(format!(
                "only {} of {n} simulated robots got a chunk within 20 s",
                ready.load(Ordering::SeqCst)
            )));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    at_measure();
    measuring.store(true, Ordering::SeqCst);
    start_measure.wait();
    for h in handles {
        h.join()
            .map_err(|_| setup("a simulated robot panicked".into()))?;
    }
    let samples = logs
        .iter()
        .map(|log| {
            std::mem::take(
                &mut log
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .samples,
            )
        })
        .collect();
    Ok(RobotsReport {
        sent: sent_counts.iter().map(|c| c.load(Ordering::Relaxed)).sum(),
        samples,
    })
}

/// Where a round's simulated robots run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RobotsAt {
    /// In a child process (`bilat-brain bench-serve-robots`), as edges are.
    ChildProcess,
    /// As sessions of this process, beside the server.
    InProcess,
}

/// Mean robots per forward pass between two of the server's counters.
fn mean_batch(before: &crate::serve::ServeStats, after: &crate::serve::ServeStats) -> f64 {
    let passes = after.passes - before.passes;
    if passes == 0 {
        0.0
    } else {
        (after.batched - before.batched) as f64 / passes as f64
    }
}

/// The line a `bench-serve-robots` child prints as its measured window opens.
const MEASURING: &str = "bench-serve-robots: measuring";
/// The prefix of the child's last line, followed by its [`RobotsReport`] as JSON.
const REPORT: &str = "bench-serve-robots: report ";

/// One round with the robots in this process.
fn round_in_process(
    meta: &CheckpointMeta,
    endpoint: &str,
    server: &Server,
    round: usize,
    n: usize,
    seconds: f64,
) -> Result<ServeRound, ServeError> {
    let mut before = None;
    let report = drive_robots(meta, endpoint, round, n, seconds, &mut || {
        before = Some(server.stats());
    })?;
    let before = before.unwrap_or_else(|| server.stats());
    Ok(report.summarise(seconds, mean_batch(&before, &server.stats())))
}

/// One round with the robots in a child process (this executable's hidden
/// `bench-serve-robots`), which reads the model's shapes from `model_dir`.
fn round_in_child(
    model_dir: &Path,
    logs: &Path,
    endpoint: &str,
    server: &Server,
    round: usize,
    n: usize,
    seconds: f64,
) -> Result<ServeRound, ServeError> {
    use crate::procs::{Proc, this_exe};

    let mut cmd = std::process::Command::new(this_exe()?);
    cmd.arg("bench-serve-robots")
        .arg("--model")
        .arg(model_dir)
        .args(["--endpoint", endpoint])
        .args(["--round", &round.to_string()])
        .args(["--robots", &n.to_string()])
        .args(["--seconds", &seconds.to_string()]);
    let (tx, rx) = sync_channel(64);
    let log = logs.join(format!("robots-round-{round}.log"));
    let mut child = Proc::spawn_logged("bench-serve-robots", &mut cmd, &log, Some((0, tx)))?;
    let fail = |child: &mut Proc, what: String| {
        child.kill();
        ServeError::Setup(format!("{what}{}", child.log_tail(10)))
    };
    // Every robot's session and first chunk (20 s), then the window and its drain.
    let Some(_) = next_line(&rx, MEASURING, Duration::from_secs(40)) else {
        return Err(fail(
            &mut child,
            "the simulated robots never started measuring".into(),
        ));
    };
    let before = server.stats();
    let wait = Duration::from_secs_f64(seconds + 30.0);
    let Some(json) = next_line(&rx, REPORT, wait) else {
        return Err(fail(
            &mut child,
            "the simulated robots sent no report".into(),
        ));
    };
    let after = server.stats();
    let report: RobotsReport = serde_json::from_str(&json).map_err(|e| {
        fail(
            &mut child,
            format!("unreadable report of the simulated robots: {e}"),
        )
    })?;
    if let Some(status) = child.try_status()? {
        child.check(status)?;
    }
    Ok(report.summarise(seconds, mean_batch(&before, &after)))
}

/// The rest of the first line from `rx` that starts with `prefix`, within `timeout`.
fn next_line(rx: &Receiver<(usize, String)>, prefix: &str, timeout: Duration) -> Option<String> {
    let deadline = Instant::now() + timeout;
    loop {
        let left = deadline.checked_duration_since(Instant::now())?;
        let (_, line) = rx.recv_timeout(left).ok()?;
        if let Some(rest) = line.strip_prefix(prefix) {
            return Some(rest.to_owned());
        }
    }
}

/// `bilat-brain bench-serve-robots` (hidden; started by `bench-serve`): one round's simulated
/// robots against the server at `endpoint`, at the shapes of the checkpoint in `model_dir`;
/// prints [`MEASURING`] as the window opens, then the [`RobotsReport`].
pub fn run_robots(
    model_dir: &Path,
    endpoint: &str,
    round: usize,
    n: usize,
    seconds: f64,
) -> Result<(), ServeError> {
    use std::io::Write as _;
    let meta = crate::checkpoint::read_meta(model_dir)?;
    let report = drive_robots(&meta, endpoint, round, n.max(1), seconds, &mut || {
        println!("{MEASURING}");
        let _ = std::io::stdout().flush();
    })?;
    let json = serde_json::to_string(&report)
        .map_err(|e| ServeError::Setup(format!("cannot write the report: {e}")))?;
    println!("{REPORT}{json}");
    Ok(())
}

/// Removes a folder when dropped (the benchmark's temporary checkpoint and logs).
struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.0).ok();
    }
}

/// `bilat-brain bench-serve`: a server on a loopback port of its own and, for each N in
/// `robots`, N simulated robots (each its own Zenoh session) publishing realistic observations
/// at 100 Hz; prints the observation → chunk round trip split into queue, model and wire time,
/// and the chunk rate each robot gets with batching. `model`: a checkpoint, or `None` for a
/// randomly initialised demo-shaped one (timings only); `at`: where the robots run.
pub fn run_serve(
    model: Option<PathBuf>,
    encoder_dir: Option<PathBuf>,
    robots: &[usize],
    seconds: f64,
    workers: usize,
    at: RobotsAt,
) -> Result<Vec<ServeRound>, ServeError> {
    use bilat_schemas::net::{NetArgs, open_session};

    use crate::serve::{DEFAULT_PERIOD_S, Model, ServeOptions, encoder_for};

    let scratch =
        TempDir(std::env::temp_dir().join(format!("bilat-bench-serve-{}", std::process::id())));
    crate::procs::create_dir(&scratch.0)?;
    let tmp = scratch.0.join("random-model");
    let dir = if let Some(d) = model {
        d
    } else {
        demo_checkpoint(&tmp)?;
        tmp.clone()
    };
    let members = crate::checkpoint::load_members(&dir, &Device::Cpu)?;
    let cache = encoder_for(&members[0].meta, encoder_dir)?;
    let meta = members[0].meta.clone();
    let model = Model::ensemble(&dir, members, cache, DEFAULT_PERIOD_S)?.with_workers(workers);
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map_err(|e| ServeError::Setup(format!("no free loopback port: {e}")))?
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let session = open_session(&NetArgs {
        listen: vec![endpoint.clone()],
        ..NetArgs::default()
    })
    .map_err(|e| ServeError::Setup(e.to_string()))?;
    println!(
        "bilat-brain bench-serve: model {}{} ({} cameras {}×{}, encoder {}), {} threads, server on {endpoint}, robots {}, {seconds} s per round",
        model.id(),
        if dir == tmp { " (random weights)" } else { "" },
        meta.act.cameras,
        meta.act.image_width,
        meta.act.image_height,
        model.encoder().name,
        candle_core::utils::get_num_threads(),
        match at {
            RobotsAt::ChildProcess => "in a child process",
            RobotsAt::InProcess => "in this process",
        },
    );
    let max = robots.iter().copied().max().unwrap_or(1);
    let server = Server::start(
        model,
        &session,
        &ServeOptions {
            brain_id: format!("bench-{}", std::process::id()),
            max_batch: max.max(1),
            stats_every: None,
            ..ServeOptions::default()
        },
    )?;
    let mut out = Vec::new();
    for (round, &n) in robots.iter().enumerate() {
        let r = match at {
            RobotsAt::ChildProcess => round_in_child(
                &dir,
                &scratch.0,
                &endpoint,
                &server,
                round,
                n.max(1),
                seconds,
            )?,
            RobotsAt::InProcess => {
                round_in_process(&meta, &endpoint, &server, round, n.max(1), seconds)?
            }
        };
        println!(
            "  N={:<2} sent {:5.1} obs/s per robot; chunks {:5.1}/s per robot (slowest {:5.1}), mean batch {:4.2}",
            r.robots,
            r.sent_per_robot_s,
            r.chunks_per_robot_s,
            r.min_chunks_per_robot_s,
            r.mean_batch
        );
        println!(
            "       round trip p50 {:6.2} p99 {:6.2} ms = queue {:6.2} / {:6.2} + model {:6.2} / {:6.2} + wire {:5.2} / {:5.2} ms (p50 / p99)",
            r.round_trip_ms.0,
            r.round_trip_ms.1,
            r.queue_ms.0,
            r.queue_ms.1,
            r.model_ms.0,
            r.model_ms.1,
            r.wire_ms.0,
            r.wire_ms.1
        );
        out.push(r);
    }
    let stats = server.stop();
    let served = out
        .iter()
        .filter(|r| r.min_chunks_per_robot_s >= 95.0)
        .map(|r| r.robots)
        .max();
    println!(
        "  robots served at the 100 Hz chunk rate (every robot ≥ 95 chunks/s): {}; wire share p99 ≤ 1 ms (target): {}",
        served.map_or("none of the N tried".to_owned(), |n| format!("up to {n}")),
        if out.iter().all(|r| r.wire_ms.1 <= 1.0) {
            "met in every round".to_owned()
        } else {
            format!(
                "missed ({})",
                out.iter()
                    .map(|r| format!("N={}: {:.2} ms", r.robots, r.wire_ms.1))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        }
    );
    println!("  server: {stats}");
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::RobotsReport;

    #[test]
    fn a_report_is_summarised_per_robot_and_split_into_queue_model_and_wire() {
        // Two robots over 2 s: the first got 4 chunks, the second 2; round trips of 10–13 ms,
        // of which 1 ms queue and 6 ms model, so 3–6 ms wire.
        let report = RobotsReport {
            sent: 8,
            samples: vec![
                vec![
                    (0.010, 0.001, 0.006),
                    (0.011, 0.001, 0.006),
                    (0.012, 0.001, 0.006),
                    (0.013, 0.001, 0.006),
                ],
                vec![(0.010, 0.001, 0.006), (0.012, 0.001, 0.006)],
            ],
        };
        let back: RobotsReport =
            serde_json::from_str(&serde_json::to_string(&report).expect("json")).expect("read");
        let r = back.summarise(2.0, 1.5);
        assert_eq!((r.robots, r.seconds, r.mean_batch), (2, 2.0, 1.5));
        assert!((r.sent_per_robot_s - 2.0).abs() < 1e-12);
        assert!((r.chunks_per_robot_s - 1.5).abs() < 1e-12);
        assert!((r.min_chunks_per_robot_s - 1.0).abs() < 1e-12);
        let close =
            |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).abs() < 1e-9 && (a.1 - b.1).abs() < 1e-9;
        // Six samples, sorted 10, 10, 11, 12, 12, 13 ms: p50 at index round(2.5) = 3, p99 at 5.
        assert!(
            close(r.round_trip_ms, (12.0, 13.0)),
            "{:?}",
            r.round_trip_ms
        );
        assert!(close(r.queue_ms, (1.0, 1.0)));
        assert!(close(r.model_ms, (6.0, 6.0)));
        assert!(close(r.wire_ms, (5.0, 6.0)), "{:?}", r.wire_ms);
    }

    #[test]
    fn an_empty_round_has_no_percentiles_and_no_chunk_rate() {
        let r = RobotsReport {
            sent: 0,
            samples: vec![Vec::new()],
        }
        .summarise(1.0, 0.0);
        assert!(r.round_trip_ms.0.is_nan() && r.wire_ms.1.is_nan());
        assert_eq!((r.chunks_per_robot_s, r.min_chunks_per_robot_s), (0.0, 0.0));
    }
}
