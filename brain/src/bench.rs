//! `bilat-brain bench`: inference latency per chunk (batch 1 and 8) and training samples/s of
//! the ACT policy for the `cpu` and `paper` configurations at the demo's shapes (3 cameras,
//! OpenManipulator-X state, 256-dim language) and the `cpu` config at the bimanual ALPHA-α
//! cell's (4 cameras, 84 values), peak memory, and — when a PyTorch environment is
//! given — the same figures from the PyTorch reference of the same architecture
//! (`brain/bench/act_torch.py`), run on the same machine in the same run, with ratios.
//! Prints figures; asserts nothing.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};

use crate::BrainError;
use crate::act::{Act, ActConfig, Batch, trainable_vars};

/// Figures of one implementation and configuration.
#[derive(Debug, Clone, Copy, Default)]
pub struct Figures {
    /// Median inference latency per chunk at batch 1 [ms].
    pub infer_b1_ms: f64,
    /// Median inference latency per chunk-batch at batch 8 [ms].
    pub infer_b8_ms: f64,
    /// Median training step [ms] at the config's batch.
    pub train_step_ms: f64,
    /// Training samples per second.
    pub train_samples_s: f64,
}

/// The demo's shapes applied to a named config.
pub fn demo_shapes(mut cfg: ActConfig) -> ActConfig {
    cfg.cameras = 3;
    cfg.state_dim = 15;
    cfg.action_dim = 15;
    cfg.language_dim = 256;
    cfg
}

/// The bimanual ALPHA-α cell's shapes (4 cameras, 14 joints × (θ, θ̇, τ) per role: 84 values
/// over leader and follower) applied to a named config.
pub fn bimanual_shapes(mut cfg: ActConfig) -> ActConfig {
    let spec = bilat_schemas::robot::RobotSpec::alpha_alpha();
    cfg.cameras = spec.cameras.len();
    cfg.state_dim = spec.state_dim();
    cfg.action_dim = spec.state_dim();
    cfg.language_dim = 256;
    cfg
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn batch(cfg: &ActConfig, b: usize, dev: &Device) -> Result<Batch, BrainError> {
    Ok(Batch {
        state: Tensor::randn(0f32, 1.0, (b, cfg.state_dim), dev)?,
        images: Tensor::rand(
            0f32,
            1.0,
            (b, cfg.cameras, 3, cfg.image_height, cfg.image_width),
            dev,
        )?,
        language: Some(Tensor::randn(0f32, 1.0, (b, cfg.language_dim), dev)?),
        actions: Tensor::randn(0f32, 1.0, (b, cfg.chunk, cfg.action_dim), dev)?,
        action_pad: Tensor::zeros((b, cfg.chunk), DType::F32, dev)?,
    })
}

/// Times our implementation.
pub fn measure(
    cfg: &ActConfig,
    infer_runs: usize,
    train_steps: usize,
    workers: usize,
) -> Result<Figures, BrainError> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let model = Act::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    let mut f = Figures::default();
    for (b, out) in [(1, &mut f.infer_b1_ms), (8, &mut f.infer_b8_ms)] {
        let x = batch(cfg, b, &dev)?;
        let run = || -> Result<f64, BrainError> {
            let t = Instant::now();
            let y = model.predict_parallel(&x.state, &x.images, x.language.as_ref(), workers)?;
            let _ = y.sum_all()?.to_scalar::<f32>()?;
            Ok(t.elapsed().as_secs_f64() * 1e3)
        };
        for _ in 0..2 {
            run()?;
        }
        let times: Result<Vec<f64>, BrainError> = (0..infer_runs).map(|_| run()).collect();
        *out = median(times?);
    }
    let vars: Vec<candle_core::Var> = trainable_vars(&varmap)
        .into_iter()
        .map(|(_, v)| v)
        .collect();
    let mut opt = AdamW::new(
        vars.clone(),
        ParamsAdamW {
            lr: cfg.lr,
            weight_decay: cfg.weight_decay,
            ..ParamsAdamW::default()
        },
    )?;
    let x = batch(cfg, cfg.batch, &dev)?;
    let mut times = Vec::new();
    for k in 0..=train_steps {
        let t = Instant::now();
        let (_, grads) = model.loss_and_grads(&x, true, &vars, workers, k as u64)?;
        opt.step(&grads)?;
        if k > 0 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    f.train_step_ms = median(times);
    f.train_samples_s = cfg.batch as f64 * 1e3 / f.train_step_ms;
    Ok(f)
}

/// Peak resident memory of this process so far [MiB] (Linux `VmHWM`).
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// The PyTorch reference (`brain/bench/act_torch.py`).
const TORCH_SCRIPT: &str = include_str!("../bench/act_torch.py");

/// Runs the PyTorch reference on the same config; `None` (with a note) when it cannot run.
pub fn measure_torch(python: &Path, cfg: &ActConfig) -> Result<Figures, String> {
    // The script is compiled in, so the bench runs from any directory and any copy of the
    // binary (a path baked in at build time breaks once the tree that built it moves).
    let tmp = std::env::temp_dir();
    let script = tmp.join(format!("bilat-bench-{}.py", std::process::id()));
    let cfg_path = tmp.join(format!("bilat-bench-{}.json", std::process::id()));
    let written = std::fs::write(&script, TORCH_SCRIPT).and_then(|()| {
        std::fs::write(
            &cfg_path,
            serde_json::to_string(cfg).map_err(std::io::Error::other)?,
        )
    });
    let out = written
        .map_err(|e| {
            format!(
                "cannot write the reference's files to {}: {e}",
                tmp.display()
            )
        })
        .map(|()| {
            std::process::Command::new(python)
                .arg(&script)
                .arg(&cfg_path)
                .output()
        });
    std::fs::remove_file(&script).ok();
    std::fs::remove_file(&cfg_path).ok();
    let out = out?;
    let out = out.map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    if !out.status.success() {
        return Err(format!(
            "the PyTorch reference failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .ok_or("no JSON line from the reference")?;
    let v: serde_json::Value = serde_json::from_str(line).map_err(|e| e.to_string())?;
    let get = |k: &str| {
        v[k].as_f64()
            .ok_or_else(|| format!("the reference printed no {k}"))
    };
    Ok(Figures {
        infer_b1_ms: get("infer_b1_ms")?,
        infer_b8_ms: get("infer_b8_ms")?,
        train_step_ms: get("train_step_ms")?,
        train_samples_s: get("train_samples_s")?,
    })
}

/// The default PyTorch environment made by `brain/bench/setup_torch.sh`.
pub fn default_torch_python() -> Option<PathBuf> {
    let p = PathBuf::from("/root/.cache/bilat-torch-venv/bin/python");
    p.exists().then_some(p)
}

/// The median of each figure over rounds.
fn median_figures(rounds: &[Figures]) -> Figures {
    let m = |f: fn(&Figures) -> f64| median(rounds.iter().map(f).collect());
    Figures {
        infer_b1_ms: m(|f| f.infer_b1_ms),
        infer_b8_ms: m(|f| f.infer_b8_ms),
        train_step_ms: m(|f| f.train_step_ms),
        train_samples_s: m(|f| f.train_samples_s),
    }
}

/// `×median (min–max)` of per-round ratios.
fn ratio_summary(ratios: Vec<f64>) -> String {
    let lo = ratios.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = ratios.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if ratios.len() > 1 {
        format!("×{:.2} ({lo:.2}–{hi:.2})", median(ratios))
    } else {
        format!("×{:.2}", median(ratios))
    }
}

/// `bilat-brain bench`: `rounds` rounds per config, each ours then the reference, so that
/// both see the same moments of a shared machine; figures are medians over rounds and each
/// ratio is the median of the rounds' ratios, with its range.
pub fn run(
    paper: bool,
    torch: Option<PathBuf>,
    workers: usize,
    rounds: usize,
) -> Result<(), BrainError> {
    let rounds = rounds.max(1);
    let mut torch = torch.or_else(default_torch_python);
    println!(
        "bilat-brain bench (CPU, candle, {} threads per operation, batches split over {workers} workers; {rounds} round(s) per config, ours then the reference in each)",
        candle_core::utils::get_num_threads()
    );
    let mut configs = vec![
        ("cpu", demo_shapes(ActConfig::cpu()), 20, 6),
        ("cpu, ALPHA-α", bimanual_shapes(ActConfig::cpu()), 20, 6),
    ];
    if paper {
        configs.push(("paper", demo_shapes(ActConfig::paper()), 5, 3));
    }
    let mut torch_note = None;
    for (name, cfg, infer_runs, train_steps) in configs {
        cfg.validate()?;
        let (mut ours, mut theirs) = (Vec::new(), Vec::new());
        for _ in 0..rounds {
            ours.push(measure(&cfg, infer_runs, train_steps, workers)?);
            if let Some(py) = &torch {
                match measure_torch(py, &cfg) {
                    Ok(t) => theirs.push(t),
                    Err(e) => {
                        torch_note = Some(format!("PyTorch reference not run: {e}"));
                        torch = None;
                    }
                }
            }
        }
        let o = median_figures(&ours);
        println!(
            "  {name:<12} {} cameras {}x{}, state {}: inference {:8.1} ms/chunk at batch 1, {:8.1} ms at batch 8; training {:7.1} ms/step = {:6.1} samples/s (batch {})",
            cfg.cameras,
            cfg.image_height,
            cfg.image_width,
            cfg.state_dim,
            o.infer_b1_ms,
            o.infer_b8_ms,
            o.train_step_ms,
            o.train_samples_s,
            cfg.batch
        );
        if let Some(mib) = peak_rss_mib() {
            println!("        peak resident memory so far: {mib:.0} MiB");
        }
        if theirs.len() == ours.len() {
            let t = median_figures(&theirs);
            let ratio = |f: fn(&Figures, &Figures) -> f64| {
                ratio_summary(ours.iter().zip(&theirs).map(|(o, t)| f(o, t)).collect())
            };
            println!(
                "        PyTorch reference: {:8.1} / {:8.1} ms, {:6.1} samples/s — ours vs PyTorch: inference {} (b1), {} (b8), training {} (>1 = we are faster)",
                t.infer_b1_ms,
                t.infer_b8_ms,
                t.train_samples_s,
                ratio(|o, t| t.infer_b1_ms / o.infer_b1_ms),
                ratio(|o, t| t.infer_b8_ms / o.infer_b8_ms),
                ratio(|o, t| o.train_samples_s / t.train_samples_s),
            );
        } else {
            println!(
                "        {}",
                torch_note.as_deref().unwrap_or(
                    "PyTorch reference not run: no environment (brain/bench/setup_torch.sh makes one; or pass --torch PYTHON)"
                )
            );
        }
    }
    Ok(())
}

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
    use crate::checkpoint::{CheckpointMeta, FORMAT_VERSION, save};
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
        norm: Normalization {
            state_mean: vec![0.0; d],
            state_std: vec![1.0; d],
            action_mean: vec![0.0; d],
            action_std: vec![1.0; d],
            action_relative: Vec::new(),
            language_mean: Vec::new(),
        },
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
    meta: &crate::checkpoint::CheckpointMeta,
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

/// One round: `n` robots, each its own Zenoh session connected to `endpoint`, publishing
/// observations at 100 Hz for `seconds` after every robot got its first chunk.
fn serve_round(
    meta: &crate::checkpoint::CheckpointMeta,
    endpoint: &str,
    server: &crate::serve::Server,
    round: usize,
    n: usize,
    seconds: f64,
) -> Result<ServeRound, crate::serve::ServeError> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::sync::{Arc, Barrier, Mutex};
    use std::time::Duration;

    use bilat_schemas::cdr;
    use bilat_schemas::keys::{RobotId, Stream};
    use bilat_schemas::msg::ActionChunk;
    use bilat_schemas::net::{NetArgs, open_session};
    use zenoh::Wait as _;

    use crate::serve::ServeError;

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
    let before = server.stats();
    measuring.store(true, Ordering::SeqCst);
    start_measure.wait();
    for h in handles {
        h.join()
            .map_err(|_| setup("a simulated robot panicked".into()))?;
    }
    let after = server.stats();
    let mut rates = Vec::new();
    let (mut rt, mut queue, mut model, mut wire) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for log in &logs {
        let l = log
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        rates.push(l.samples.len() as f64 / seconds);
        for &(r, q, m) in &l.samples {
            rt.push(r * 1e3);
            queue.push(q * 1e3);
            model.push(m * 1e3);
            wire.push((r - q - m) * 1e3);
        }
    }
    let sent: usize = sent_counts.iter().map(|c| c.load(Ordering::Relaxed)).sum();
    let passes = after.passes - before.passes;
    Ok(ServeRound {
        robots: n,
        seconds,
        sent_per_robot_s: sent as f64 / n as f64 / seconds,
        chunks_per_robot_s: rates.iter().sum::<f64>() / n as f64,
        min_chunks_per_robot_s: rates.iter().copied().fold(f64::INFINITY, f64::min),
        mean_batch: if passes == 0 {
            0.0
        } else {
            (after.batched - before.batched) as f64 / passes as f64
        },
        round_trip_ms: p50_p99(rt),
        queue_ms: p50_p99(queue),
        model_ms: p50_p99(model),
        wire_ms: p50_p99(wire),
    })
}

/// `bilat-brain bench-serve`: a server on a loopback port of its own and, for each N in
/// `robots`, N simulated robots (each its own Zenoh session) publishing realistic observations
/// at 100 Hz; prints the observation → chunk round trip split into queue, model and wire time,
/// and the chunk rate each robot gets with batching. `model`: a checkpoint, or `None` for a
/// randomly initialised demo-shaped one (timings only).
pub fn run_serve(
    model: Option<PathBuf>,
    encoder_dir: Option<PathBuf>,
    robots: &[usize],
    seconds: f64,
    workers: usize,
) -> Result<Vec<ServeRound>, crate::serve::ServeError> {
    use bilat_schemas::net::{NetArgs, open_session};

    use crate::serve::{DEFAULT_PERIOD_S, Model, ServeError, ServeOptions, Server, encoder_for};

    let tmp = std::env::temp_dir().join(format!("bilat-bench-serve-{}", std::process::id()));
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
        "bilat-brain bench-serve: model {}{} ({} cameras {}×{}, encoder {}), {} threads, server on {endpoint}, {seconds} s per round",
        model.id(),
        if dir == tmp { " (random weights)" } else { "" },
        meta.act.cameras,
        meta.act.image_width,
        meta.act.image_height,
        model.encoder().name,
        candle_core::utils::get_num_threads(),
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
        let r = serve_round(&meta, &endpoint, &server, round, n.max(1), seconds)?;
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
    if dir == tmp {
        std::fs::remove_dir_all(&tmp).ok();
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::{Figures, median_figures, ratio_summary};

    #[test]
    fn rounds_are_summarised_by_medians_and_ratio_ranges() {
        let f = |b1: f64, b8: f64, step: f64| Figures {
            infer_b1_ms: b1,
            infer_b8_ms: b8,
            train_step_ms: step,
            train_samples_s: 8e3 / step,
        };
        let m = median_figures(&[f(3.0, 20.0, 100.0), f(5.0, 10.0, 80.0), f(4.0, 30.0, 200.0)]);
        assert_eq!(
            (m.infer_b1_ms, m.infer_b8_ms, m.train_step_ms),
            (4.0, 20.0, 100.0)
        );
        assert_eq!(m.train_samples_s, 80.0);
        assert_eq!(ratio_summary(vec![0.9, 0.5, 1.2]), "×0.90 (0.50–1.20)");
        assert_eq!(ratio_summary(vec![0.75]), "×0.75");
    }
}
