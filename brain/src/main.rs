//! `bilat-brain`: train language-conditioned ACT policies from bilateral demonstrations.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context as _;
use bilat_brain::act::ActConfig;
use bilat_brain::checkpoint;
use bilat_brain::dataset::{BadFiles, Dataset, DatasetConfig, RelativeScope};
use bilat_brain::text::{self, EmbeddingCache, EncoderConfig, EncoderKind};
use bilat_brain::train::{self, Event, LrSchedule, TrainConfig};
use bilat_schemas::net::{DEFAULT_ENDPOINT, NetArgs, open_session};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

mod cli_eval;

/// Bi-LAT brain: datasets with DABI from bilat-edge recordings, a language-conditioned ACT
/// policy (candle, CPU), text encoders, training and offline evaluation.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Threads a batch is split over (data parallelism: each part's forward and backward pass
    /// on its own thread; candle itself runs one thread unless RAYON_NUM_THREADS says
    /// otherwise). Default: the cores this process may use.
    #[arg(long, global = true, value_parser = clap::value_parser!(u16).range(1..))]
    workers: Option<u16>,
}

/// What the rest clock (`train --rest-clock`) counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum RestClockKind {
    /// The time since any arm joint last moved.
    Arm,
    /// The time the arm has been still with every gripper still and squeezing something.
    Gripped,
}

/// Named model configurations.
#[derive(Debug, Clone, Copy, ValueEnum)]
enum Preset {
    /// Small: trains the demo in minutes on 2 CPU cores (the default).
    Cpu,
    /// The paper's configuration (hidden 512, 4/7 layers, ResNet-18, 240×320).
    Paper,
}

#[derive(clap::Args, Debug)]
struct EncoderArgs {
    /// Text encoder. `hashed` is embedded (no files); `none` is Bi-ACT (no language).
    #[arg(long, value_enum, default_value = "hashed")]
    encoder: EncoderKind,
    /// Hugging Face model folder (config.json, model.safetensors, tokenizer.json); default: the
    /// local Hugging Face cache.
    #[arg(long)]
    encoder_dir: Option<PathBuf>,
    /// Prompt template, `{}` = the instruction (default: the encoder's own).
    #[arg(long)]
    prompt_template: Option<String>,
}

impl EncoderArgs {
    fn config(&self) -> EncoderConfig {
        let mut c = EncoderConfig::new(self.encoder);
        c.model_dir.clone_from(&self.encoder_dir);
        if let Some(t) = &self.prompt_template {
            c.prompt_template.clone_from(t);
        }
        c
    }
}

#[derive(Subcommand, Debug)]
enum Command {
    // --- closed-loop evaluation and the demo (cli_eval.rs) ---
    /// Closed-loop evaluation (the paper's Tables I and II): for each model, `serve` + one `bilat-edge
    /// run` per instruction on a private loopback endpoint, N trials with fresh seeds; success
    /// by stage, grasp-force accuracy against the demonstrations, histogram PNGs, report.json.
    Evaluate(cli_eval::EvaluateArgs),
    /// The whole pipeline in one command: collect soft and strong demonstrations, train Bi-ACT
    /// and Bi-LAT, evaluate in closed loop, print Table I (cup stacking) or, with `--task
    /// sponge-twisting`, Table II (bimanual sponge twisting), save a Rerun recording of a trial.
    /// On 2 cores once built: about 16–20 minutes for the cup, about 75 for the sponge (its
    /// recipe trains two four-member ensembles of 8000 steps).
    Demo(cli_eval::DemoArgs),
    // --- end of closed-loop evaluation and the demo ---
    /// Train a policy from recordings (folders of .mcap or files).
    Train {
        /// Recordings: folders or .mcap files (repeatable).
        #[arg(long, required = true)]
        data: Vec<PathBuf>,
        #[command(flatten)]
        encoder: EncoderArgs,
        /// Model configuration.
        #[arg(long, value_enum, default_value = "cpu")]
        config: Preset,
        /// Output checkpoint folder.
        #[arg(long)]
        out: PathBuf,
        /// Optimiser steps.
        #[arg(long, default_value_t = 600)]
        steps: u64,
        /// Validate every N steps.
        #[arg(long, default_value_t = 100)]
        eval_every: u64,
        /// Checkpoint every N steps.
        #[arg(long, default_value_t = 200)]
        checkpoint_every: u64,
        /// Resume from the checkpoint in --out (weights and step; optimiser moments restart).
        #[arg(long)]
        resume: bool,
        /// Skip unusable recordings (reported) or reject them.
        #[arg(long, value_enum, default_value = "skip")]
        bad_files: BadFiles,
        /// Disable DABI (use one downsampled sequence per demonstration).
        #[arg(long)]
        no_dabi: bool,
        /// Seed of the initial weights, the batches and the training noise (dropout, the CVAE's
        /// sampling): the same seed, data and flags give the same weights on this machine.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Train an ensemble of K models, one per seed (--seed, --seed + 1, …), into
        /// OUT/member-0 … OUT/member-{K−1}, and write OUT/ensemble.json: serve, evaluate and
        /// the demo then average the members' predictions. Takes K times as long. The models
        /// of one setting differ from seed to seed more than settings differ (see
        /// ARCHITECTURE.md, "Policy status"); their mean strays less.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
        members: u16,
        /// Initialise the ResNet-18 backbone (paper config) from a torchvision/timm safetensors file.
        #[arg(long)]
        backbone_weights: Option<PathBuf>,
        /// Override the KL weight β of the config (larger = less information through the CVAE latent).
        #[arg(long)]
        beta: Option<f64>,
        /// Share of each batch drawn from grip transitions (where the grip force starts or
        /// ends: the moments the instruction decides); the rest is drawn uniformly. 0 = uniform.
        #[arg(long, default_value_t = 0.5)]
        transition_fraction: f64,
        /// Oversample the grip transitions of takeover episodes (`bilat-edge run
        /// --takeover-after`) too; by default only the teleoperated demonstrations' are, and
        /// the takeovers are drawn uniformly with the rest (each one starts at a grip, so
        /// oversampled they outweigh the demonstrations).
        #[arg(long)]
        oversample_takeovers: bool,
        /// Share of each batch drawn from motion onsets (the arm at rest, the demonstration
        /// about to move it: the ends of pauses, which a policy otherwise never leaves), on
        /// top of the grip transitions. 0 = none
        #[arg(long, default_value_t = 0.0)]
        onset_fraction: f64,
        /// Override the batch size of the config.
        #[arg(long)]
        batch: Option<usize>,
        /// Override the AdamW learning rate of the config.
        #[arg(long)]
        lr: Option<f64>,
        /// Override the chunk length (actions per prediction, at the camera rate) of the config.
        #[arg(long)]
        chunk: Option<usize>,
        /// Validation recordings (folders or .mcap files, repeatable). Given: every --data
        /// recording trains; otherwise a third of each instruction's recordings is held out.
        #[arg(long)]
        val_data: Vec<PathBuf>,
        /// Predict absolute leader angles and velocities instead of the motion relative to the
        /// observed follower (the default; measured to give far less flat chunks).
        #[arg(long)]
        absolute_actions: bool,
        /// Keep the relative angles but predict absolute velocities (the follower's damping is
        /// then not cancelled; see ARCHITECTURE.md, "Policy status", for what it did).
        #[arg(long)]
        absolute_velocities: bool,
        /// Keep the relative arm targets but predict absolute gripper angles (no drift of a
        /// held gripper, but the target regresses to between open and closed).
        #[arg(long)]
        absolute_grippers: bool,
        /// Noise (σ, normalised units) added to the observed follower velocities in training,
        /// so the policy cannot just continue the current speed (0 = none).
        #[arg(long, default_value_t = 0.0)]
        velocity_noise: f32,
        /// Noise (σ, normalised units) added to the observed follower torques in training, so
        /// the grip force comes from the instruction rather than from reading itself back.
        #[arg(long, default_value_t = 0.0)]
        torque_noise: f32,
        /// Noise (σ, rad) added to the observed follower angles in training, with the relative
        /// targets re-measured from the noisy angles, so the policy learns to steer back to the
        /// demonstrations instead of drifting from wherever it finds itself (0 = none).
        #[arg(long, default_value_t = 0.0)]
        angle_noise: f32,
        /// Noise (σ, rad) on the grippers' observed angles only, their relative targets
        /// re-measured (0 = none)
        #[arg(long, default_value_t = 0.0, value_name = "RAD")]
        gripper_angle_noise: f32,
        /// Noise (σ, N·m) on the grippers' observed torques only, so that a held grip's force
        /// comes from the instruction rather than from reading itself back (0 = none)
        #[arg(long, default_value_t = 0.0, value_name = "NM")]
        gripper_torque_noise: f32,
        /// Random-shift image augmentation in training: every camera image translated by up
        /// to N pixels in x and y, the border filled from the edge (0 = none)
        #[arg(long, default_value_t = 0, value_name = "N")]
        image_shift: u32,
        /// Learning-rate schedule over --steps: `cosine` warms up, then decays to zero at the
        /// last step (removes the drift that a constant rate's noisy last steps leave)
        #[arg(long, value_enum, default_value_t = LrSchedule::default())]
        lr_schedule: LrSchedule,
        /// The cameras the policy sees, by name, comma-separated (e.g. `overhead,gripper`), or
        /// `none` for a state-only policy (no image backbone; trains several times faster).
        /// Default: every recorded camera. Serving picks these from the edge's observations
        #[arg(long, value_name = "NAMES", value_parser = parse_cameras)]
        cameras: Option<CameraList>,
        /// Give the policy its recent motion too: the follower state N camera frames ago,
        /// relative to now (serving keeps each robot's recent states), so that at rest it can
        /// tell a pause that has just begun from one about to end. 0 = the state alone
        #[arg(long, default_value_t = 0, value_name = "N")]
        history_frames: usize,
        /// Give the policy the time since the episode began (the edge's trial clock when
        /// serving), so that at rest it can tell when the demonstrations moved on
        #[arg(long)]
        elapsed_time: bool,
        /// Give the policy how long its arm has been at rest (restarting at every stop;
        /// serving keeps each robot's clock), so that it can tell a pause that has just begun
        /// from one about to end — e.g. when to lift the gripped cup. `--rest-clock` alone is
        /// `arm` (every stop); `gripped` counts only while the grippers hold something still
        #[arg(long, value_enum, num_args = 0..=1, default_missing_value = "arm", value_name = "KIND")]
        rest_clock: Option<RestClockKind>,
        /// Cut every pause of the demonstrator (all leader joints still) to at most SECONDS
        /// in the training data, as if the operator had moved on sooner: a pause's samples
        /// otherwise teach "stay" on the observation that must then start the next motion
        #[arg(long, value_name = "SECONDS", value_parser = parse_trim)]
        trim_pauses: Option<f64>,
        /// Cut the arm's stillness each demonstration starts with (the operator's wait before
        /// the reach, the grippers may open meanwhile) to at most SECONDS, leaving every other
        /// pause as it is: the start pose is the same all through that wait, so its samples
        /// teach "stay" where the reach must begin. Wins over --trim-pauses for the start
        #[arg(long, value_name = "SECONDS", value_parser = parse_trim)]
        trim_start: Option<f64>,
        /// Add the instruction's token to every action query of the decoder too, not only to
        /// the encoder's tokens, so each predicted action sees the instruction directly.
        /// Default: the config's (`cpu`: true, `paper`: false, as in the paper)
        #[arg(long, value_name = "BOOL")]
        language_in_queries: Option<bool>,
    },
    /// Which text encoders are available here, and from where.
    Encoders,
    /// Embed instructions and print their cosine similarities.
    Embed {
        #[command(flatten)]
        encoder: EncoderArgs,
        /// Instructions.
        #[arg(required = true)]
        texts: Vec<String>,
    },
    /// Inference latency and training throughput of the cpu (and paper) configs, against the
    /// PyTorch reference when a PyTorch environment exists.
    Bench {
        /// Also the paper configuration (slow: minutes).
        #[arg(long)]
        paper: bool,
        /// Python with torch for the reference (default: /root/.cache/bilat-torch-venv, made by
        /// brain/bench/setup_torch.sh).
        #[arg(long)]
        torch: Option<PathBuf>,
        /// Rounds per configuration, each ours then the reference (this machine's speed drifts
        /// by tens of percent between seconds; the ratios are medians over rounds, with their
        /// range).
        #[arg(long, default_value_t = 3, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
        rounds: usize,
    },
    /// Serve a policy over Zenoh: observations in from `bilat/<robot>/observation`, one batched
    /// forward pass over the robots waiting, action chunks out on `bilat/<robot>/action_chunk`.
    Serve {
        /// Checkpoint folder, or an ensemble's (`train --members`: the members' chunks are
        /// averaged).
        #[arg(long)]
        model: PathBuf,
        /// Robots served: ids or globs (`cell-*`), comma-separated; `*` = all.
        #[arg(long, default_value = "*")]
        robots: String,
        /// Id of this brain (liveliness token bilat/@brain/<id>); default brain-<pid>.
        #[arg(long)]
        brain_id: Option<String>,
        /// Most robots in one forward pass.
        #[arg(long, default_value_t = 16)]
        max_batch: usize,
        /// Time between the actions of a chunk [s] (1 / the camera rate the policy was trained at).
        #[arg(long, default_value_t = bilat_brain::serve::DEFAULT_PERIOD_S)]
        period_s: f64,
        /// Hugging Face model folder of the checkpoint's encoder, if it is not in the cache.
        #[arg(long)]
        encoder_dir: Option<PathBuf>,
        /// Print a stats line this often [s] (0 = never).
        #[arg(long, default_value_t = 10.0)]
        stats_every: f64,
        #[command(flatten)]
        net: NetArgs,
    },
    /// Round trip and throughput of `serve` on loopback: N simulated robots (each its own Zenoh
    /// session, all in a child process, as edges are separate processes) publishing
    /// observations at 100 Hz against one server; the round trip split into queue, model and
    /// wire time, and the chunk rate every robot gets with batching.
    BenchServe {
        /// Checkpoint or ensemble folder (default: a randomly initialised cpu-config model at
        /// the demo's shapes).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Robot counts, one round each.
        #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
        robots: Vec<usize>,
        /// Measured seconds per round.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Hugging Face model folder of the checkpoint's encoder, if it is not in the cache.
        #[arg(long)]
        encoder_dir: Option<PathBuf>,
        /// Run the simulated robots as sessions of this process, beside the server, instead of
        /// in a child process (they then share this process's Zenoh runtime with the server).
        #[arg(long)]
        in_process: bool,
    },
    /// One round of `bench-serve`'s simulated robots (started by `bench-serve`).
    #[command(hide = true)]
    BenchServeRobots {
        /// The checkpoint whose shapes the observations take.
        #[arg(long)]
        model: PathBuf,
        /// The server's Zenoh endpoint.
        #[arg(long)]
        endpoint: String,
        /// The round's number (robot names are `bench-<round>-<i>`).
        #[arg(long)]
        round: usize,
        /// Robots.
        #[arg(long)]
        robots: usize,
        /// Measured seconds.
        #[arg(long)]
        seconds: f64,
    },
    /// Validation L1 (z = 0) of a checkpoint on recordings it has not seen.
    EvalOffline {
        /// Checkpoint folder, or an ensemble's (each member is scored).
        #[arg(long)]
        model: PathBuf,
        /// Recordings.
        #[arg(long, required = true)]
        data: Vec<PathBuf>,
        /// Hugging Face model folder of the checkpoint's encoder, if it is not in the cache.
        #[arg(long)]
        encoder_dir: Option<PathBuf>,
        /// Samples evaluated (evenly spaced over all recordings).
        #[arg(long, default_value_t = 512)]
        samples: usize,
        /// Also write a CSV trace: for every episode, every 10th camera frame of the first
        /// DABI phase, the recorded leader angles and the predicted ones (first and last action
        /// of the chunk) and the gripper torque — to see where along the task a policy drifts.
        #[arg(long, value_name = "FILE.csv")]
        trace: Option<PathBuf>,
    },
}

/// `train --trim-pauses`: a duration in seconds, zero or more.
fn parse_trim(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!(
            "{s:?}: give the longest pause to keep in seconds, e.g. 0.1 (0 drops every paused step)"
        )),
    }
}

/// `train --cameras`: camera names, or none.
#[derive(Debug, Clone)]
struct CameraList(Vec<String>);

fn parse_cameras(s: &str) -> Result<CameraList, String> {
    if s.trim() == "none" {
        return Ok(CameraList(Vec::new()));
    }
    let names: Vec<String> = s.split(',').map(|n| n.trim().to_owned()).collect();
    if names.iter().any(String::is_empty) {
        return Err(format!(
            "{s:?}: give camera names separated by commas (e.g. overhead,gripper), or none"
        ));
    }
    if let Some(n) = names
        .iter()
        .find(|n| names.iter().filter(|m| m == n).count() > 1)
    {
        return Err(format!("camera {n:?} is named twice"));
    }
    Ok(CameraList(names))
}

/// candle asks for the thread count on every parallel operation, and without
/// `RAYON_NUM_THREADS` that reads cgroup files each time (measured: about a third of the time
/// of an inference at batch 1). Pin it once, unless the user set it: to 1, because the
/// parallelism of this binary is over the batch (`--workers`), which at these model sizes is
/// faster than candle's per-operation threads (see `act::parallel`).
#[allow(unsafe_code)] // the one place: setting an environment variable before any thread exists
fn pin_thread_count() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: called first thing in `main`, while this process has a single thread, so no
        // other thread can read the environment concurrently.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
}

/// mimalloc instead of glibc's malloc: a training step frees and re-allocates the same tens
/// (paper config: thousands) of MiB of tensors every pass; glibc returns large blocks to the
/// kernel on free (every block above 32 MiB is its own `mmap`), so each pass paid page faults
/// and page zeroing for all of them (27 % of a paper-config step in `perf`). Measured (batch
/// 8, 2 workers): paper config 31.7 s per step with glibc tuned to keep freed memory, 22.9 s
/// with mimalloc; `cpu` config about the same (≈ 110 ms).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// mimalloc's `mi_option_purge_delay` (its index in `mi_option_t`, mimalloc.h 3.x; the Rust
/// bindings name no constant for it).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed memory mapped instead of handing it back to the kernel after mimalloc's default
/// delay (1 s in mimalloc 3; `MIMALLOC_PURGE_DELAY`, when the user sets it, wins). A training
/// step or a batched pass frees its activations and allocates the same sizes again at once;
/// purged, every pass page-faults them in again and the kernel zeroes each page
/// (`clear_page_erms`, 27 % of a `paper`-config bench run in `perf`). Measured, `bilat-brain
/// bench --paper`, batch 8: a training step 17.8 → 13.5 s, inference 4.5 → 3.6 s; the `cpu`
/// config within the noise (sessions 11 and 14). The process keeps its peak memory, which a
/// training or serving loop needs again on its next pass anyway.
#[allow(unsafe_code)] // the one call into mimalloc's C API
fn keep_freed_memory() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: `mi_option_set` stores an integer option; called first thing in `main`,
        // before any other thread exists.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    }
}

fn main() -> ExitCode {
    pin_thread_count();
    keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let workers = cli
        .workers
        .map_or_else(bilat_brain::act::default_workers, usize::from);
    match cli.command {
        // --- closed-loop evaluation and the demo (cli_eval.rs) ---
        Command::Evaluate(args) => cli_eval::evaluate(args),
        Command::Demo(args) => cli_eval::demo(args),
        // --- end of closed-loop evaluation and the demo ---
        Command::Train {
            data,
            encoder,
            config,
            out,
            steps,
            eval_every,
            checkpoint_every,
            resume,
            bad_files,
            no_dabi,
            seed,
            members,
            backbone_weights,
            beta,
            transition_fraction,
            oversample_takeovers,
            onset_fraction,
            batch,
            lr,
            chunk,
            val_data,
            absolute_actions,
            absolute_velocities,
            absolute_grippers,
            cameras,
            history_frames,
            elapsed_time,
            rest_clock,
            trim_pauses,
            trim_start,
            language_in_queries,
            velocity_noise,
            torque_noise,
            angle_noise,
            gripper_angle_noise,
            gripper_torque_noise,
            image_shift,
            lr_schedule,
        } => {
            let mut act = match config {
                Preset::Cpu => ActConfig::cpu(),
                Preset::Paper => ActConfig::paper(),
            };
            if let Some(beta) = beta {
                act.beta = beta;
            }
            if let Some(batch) = batch {
                act.batch = batch;
            }
            if let Some(lr) = lr {
                act.lr = lr;
            }
            if let Some(chunk) = chunk {
                act.chunk = chunk;
            }
            if let Some(on) = language_in_queries {
                act.language_in_queries = on;
            }
            let enc = text::load(&encoder.config())?;
            let mut cache = EmbeddingCache::new(enc);
            println!(
                "encoder: {} ({}), {} dims",
                cache.identity().name,
                cache.identity().source,
                cache.dim()
            );
            let ds_cfg = DatasetConfig {
                chunk: act.chunk,
                dabi: !no_dabi,
                bad_files,
                relative_actions: !absolute_actions,
                relative_scope: RelativeScope {
                    velocities: !absolute_velocities,
                    grippers: !absolute_grippers,
                },
                cameras: cameras.map(|c| c.0),
                history_frames,
                elapsed_time,
                rest_clock: rest_clock.is_some(),
                rest_clock_gripped: rest_clock == Some(RestClockKind::Gripped),
                trim_pauses_s: trim_pauses,
                trim_start_s: trim_start,
                ..DatasetConfig::default()
            };
            let ds = Dataset::load_split(&data, &val_data, ds_cfg)?;
            for (p, why) in &ds.skipped {
                eprintln!("skipped {}: {why}", p.display());
            }
            if ds.is_empty(true) {
                eprintln!(
                    "warning: no validation data (each instruction needs at least 2 episodes to hold one out); training without validation"
                );
            }
            println!(
                "data: {} episodes ({} instructions: {}), {} training / {} validation samples{}",
                ds.episodes.len(),
                ds.instructions.len(),
                ds.instructions
                    .iter()
                    .map(|s| format!("{s:?}"))
                    .collect::<Vec<_>>()
                    .join(", "),
                ds.len(false),
                ds.len(true),
                if ds.config.dabi { " (DABI ×10)" } else { "" }
            );
            match (ds.config.trim_pauses_s, ds.config.trim_start_s) {
                (None, None) => {}
                (pauses, start) => println!(
                    "pauses cut to {}, the start's stillness to {}: {} steps dropped",
                    pauses.map_or("– (kept)".into(), |s| format!("{s} s")),
                    start
                        .or(pauses)
                        .map_or("– (kept)".into(), |s| format!("{s} s")),
                    ds.trimmed_steps
                ),
            }
            let stop = Arc::new(AtomicBool::new(false));
            {
                let stop = stop.clone();
                ctrlc::set_handler(move || {
                    eprintln!("\nstopping after this step; writing a checkpoint …");
                    stop.store(true, Ordering::Relaxed);
                })
                .context("cannot install the Ctrl-C handler")?;
            }
            let members = usize::from(members);
            if members == 1 && out.join(checkpoint::ENSEMBLE).exists() {
                anyhow::bail!(
                    "{} holds an ensemble ({}): train it with --members N (each member resumes with --resume), or use a new --out",
                    out.display(),
                    checkpoint::ENSEMBLE
                );
            }
            if members > 1 && out.join(checkpoint::META).exists() {
                anyhow::bail!(
                    "{} holds a single checkpoint; an ensemble (--members {members}) needs a new --out",
                    out.display()
                );
            }
            let member_dirs: Vec<PathBuf> = if members == 1 {
                vec![out.clone()]
            } else {
                (0..members)
                    .map(|i| out.join(format!("member-{i}")))
                    .collect()
            };
            let mut trained = Vec::new();
            for (i, member_out) in member_dirs.iter().enumerate() {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let seed = seed + i as u64;
                if members > 1 {
                    println!(
                        "member {}/{members}: seed {seed}, {}",
                        i + 1,
                        member_out.display()
                    );
                }
                let cfg = TrainConfig {
                    steps,
                    eval_every,
                    checkpoint_every,
                    seed,
                    resume,
                    backbone_weights: backbone_weights.clone(),
                    transition_fraction,
                    oversample_takeovers,
                    onset_fraction,
                    velocity_noise,
                    torque_noise,
                    angle_noise_rad: angle_noise,
                    gripper_angle_noise_rad: gripper_angle_noise,
                    gripper_torque_noise_nm: gripper_torque_noise,
                    image_shift_px: image_shift,
                    lr_schedule,
                    workers,
                    ..TrainConfig::default()
                };
                let bar = ProgressBar::new(steps);
                bar.set_style(
                    ProgressStyle::with_template(
                        "[{elapsed_precise}] {bar:30} {pos}/{len} steps (ETA {eta}) {msg}",
                    )
                    .unwrap_or_else(|_| ProgressStyle::default_bar()),
                );
                let mut last_val = String::new();
                let report = train::train(
                    &ds,
                    &act,
                    &mut cache,
                    &cfg,
                    member_out,
                    &stop,
                    &mut |e| match e {
                        Event::Step {
                            step,
                            l1,
                            kl,
                            samples_per_s,
                        } => {
                            bar.set_position(step);
                            bar.set_message(format!(
                                "l1 {l1:.4} kl {kl:.4} {samples_per_s:.1} samples/s{last_val}"
                            ));
                        }
                        Event::Eval { step, val_l1 } => {
                            last_val = format!(" val {val_l1:.4}");
                            if bar.is_hidden() {
                                println!("step {step}: validation L1 {val_l1:.4}");
                            }
                        }
                        Event::Oversampled {
                            transitions,
                            onsets,
                            per_batch,
                        } => {
                            let line = format!(
                                "oversampled per batch of {}: {} of {transitions} grip transitions, {} of {onsets} motion onsets",
                                act.batch, per_batch.0, per_batch.1
                            );
                            if bar.is_hidden() {
                                println!("{line}");
                            } else {
                                bar.println(line);
                            }
                        }
                        Event::Saved { .. } => {}
                    },
                )?;
                bar.finish_and_clear();
                println!(
                    "{} after {} steps: validation L1 {} → {}; checkpoint in {}",
                    if report.interrupted {
                        "stopped"
                    } else {
                        "done"
                    },
                    report.steps,
                    report
                        .first_val_l1
                        .map_or("-".into(), |v| format!("{v:.4}")),
                    report.last_val_l1.map_or("-".into(), |v| format!("{v:.4}")),
                    member_out.display()
                );
                if report.interrupted && !trained.is_empty() {
                    // A barely trained member would pull the ensemble's mean off what the
                    // finished ones predict: it stays out (its checkpoint resumes).
                    println!(
                        "{} left out of the ensemble: stopped after {} of {steps} steps (train again with --resume to finish it)",
                        member_out.display(),
                        report.steps
                    );
                } else {
                    trained.push(PathBuf::from(format!("member-{i}")));
                }
            }
            if members > 1 {
                // Every member finished so far; an interrupted first member too (it saved a
                // usable checkpoint), so that a stopped run still serves.
                checkpoint::write_ensemble(&out, &trained)?;
                println!(
                    "ensemble of {} member(s) in {}{}",
                    trained.len(),
                    out.display(),
                    if trained.len() < members {
                        format!(" (stopped before the other {})", members - trained.len())
                    } else {
                        String::new()
                    }
                );
            }
            Ok(())
        }
        Command::Bench {
            paper,
            torch,
            rounds,
        } => Ok(bilat_brain::bench::run(paper, torch, workers, rounds)?),
        Command::Serve {
            model,
            robots,
            brain_id,
            max_batch,
            period_s,
            encoder_dir,
            stats_every,
            net,
        } => serve(
            &model,
            robots,
            brain_id,
            max_batch,
            period_s,
            encoder_dir,
            stats_every,
            workers,
            &net,
        ),
        Command::BenchServe {
            model,
            robots,
            seconds,
            encoder_dir,
            in_process,
        } => {
            use bilat_brain::bench_serve::{RobotsAt, run_serve};
            let at = if in_process {
                RobotsAt::InProcess
            } else {
                RobotsAt::ChildProcess
            };
            run_serve(model, encoder_dir, &robots, seconds, workers, at)?;
            Ok(())
        }
        Command::BenchServeRobots {
            model,
            endpoint,
            round,
            robots,
            seconds,
        } => {
            bilat_brain::bench_serve::run_robots(&model, &endpoint, round, robots, seconds)?;
            Ok(())
        }
        Command::Encoders => {
            for a in text::available() {
                println!(
                    "{:<11} {}  {}",
                    format!("{:?}", a.kind).to_lowercase(),
                    match (&a.found, a.kind.needs_files()) {
                        (Some(p), _) => format!("found: {}", p.display()),
                        (None, false) => "available".to_owned(),
                        (None, true) => "not found".to_owned(),
                    },
                    a.note
                );
                if a.found.is_none() && !a.looked.is_empty() {
                    for l in &a.looked {
                        println!("              looked in {}", l.display());
                    }
                }
            }
            Ok(())
        }
        Command::Embed { encoder, texts } => {
            let mut enc = text::load(&encoder.config())?;
            let refs: Vec<&str> = texts.iter().map(String::as_str).collect();
            let v = enc.embed(&refs)?;
            println!(
                "encoder {} ({}), {} dims; cosine similarity:",
                enc.identity().name,
                enc.identity().source,
                enc.dim()
            );
            for (i, a) in texts.iter().enumerate() {
                let row: Vec<String> = (0..texts.len())
                    .map(|j| format!("{:6.3}", text::cosine(&v[i], &v[j])))
                    .collect();
                println!("  {:<32} {}", a, row.join(" "));
            }
            Ok(())
        }
        Command::EvalOffline {
            model,
            data,
            encoder_dir,
            samples,
            trace,
        } => {
            let device = candle_core::Device::Cpu;
            let members = checkpoint::load_members(&model, &device)?;
            let meta = &members[0].meta;
            let mut cache = bilat_brain::serve::encoder_for(meta, encoder_dir)?;
            let ds_cfg = DatasetConfig {
                val_fraction: 0.0,
                ..meta.dataset.clone()
            };
            let mut ds = Dataset::load(&data, ds_cfg)?;
            if ds.spec != meta.spec {
                anyhow::bail!(
                    "the recordings are of robot {}, the policy drives {}",
                    ds.spec.model,
                    meta.spec.model
                );
            }
            // Evaluate everything, normalised with the checkpoint's statistics.
            ds.norm = meta.norm.clone();
            std::mem::swap(&mut ds.train, &mut ds.val);
            if members.len() > 1 {
                println!(
                    "{} is an ensemble of {} members; each is evaluated on its own (serving averages them)",
                    model.display(),
                    members.len()
                );
            }
            for policy in &members {
                let meta = &policy.meta;
                let l1 =
                    train::validate(&policy.model, &ds, &mut cache, samples, workers, &device)?;
                println!(
                    "{}: {} episodes, {} of {} samples, L1 (normalised, z = 0) {}",
                    policy.dir.display(),
                    ds.episodes.len(),
                    samples.min(ds.len(true)),
                    ds.len(true),
                    l1.map_or("-".into(), |v| format!("{v:.4}"))
                );
                let sens = train::instruction_sensitivity(
                    &policy.model,
                    &ds,
                    &mut cache,
                    &meta.norm,
                    true,
                    samples,
                    &device,
                )?;
                println!(
                    "predicted grip torque at the end of the chunk (−τ of the leader gripper, the follower's force reference) on the same grasp-onset observations, by instruction:"
                );
                for (instr, tau, n) in sens {
                    println!("  {instr:<32} {tau:7.4} N·m  ({n} samples)");
                }
                let felt = train::felt_grip(
                    &policy.model,
                    &ds,
                    &mut cache,
                    &meta.norm,
                    true,
                    samples,
                    &device,
                )?;
                if !felt.is_empty() {
                    println!(
                        "felt grip on settled holds: the predicted grip torque at the end of the chunk, and its change when the follower's grippers read {} N·m less torque / {} rad more open / both (torque gain 1 = the policy copies the grip it feels, 0 = the reading does not move it):",
                        train::FELT_TORQUE_STEP_NM,
                        train::FELT_ANGLE_STEP_RAD
                    );
                    for f in &felt {
                        println!(
                            "  {:<32} {:7.4} N·m; {:+.4} / {:+.4} / {:+.4} N·m (torque gain {:.2}; {} samples)",
                            f.instruction,
                            f.predicted_nm,
                            f.torque_delta_nm,
                            f.angle_delta_nm,
                            f.both_delta_nm,
                            f.torque_gain(),
                            f.samples
                        );
                    }
                }
                if let Some(path) = &trace {
                    let path = if members.len() > 1 {
                        let name = policy.dir.file_name().unwrap_or_default().to_string_lossy();
                        path.with_extension(format!("{name}.csv"))
                    } else {
                        path.clone()
                    };
                    let rows =
                        train::trace(&policy.model, &ds, &mut cache, true, 10, &path, &device)?;
                    println!("trace: {rows} rows in {}", path.display());
                }
            }
            Ok(())
        }
    }
}

/// `bilat-brain serve`: runs until Ctrl-C, printing stats every `stats_every` seconds.
#[allow(clippy::too_many_arguments)]
fn serve(
    model: &std::path::Path,
    robots: String,
    brain_id: Option<String>,
    max_batch: usize,
    period_s: f64,
    encoder_dir: Option<PathBuf>,
    stats_every: f64,
    workers: usize,
    net: &NetArgs,
) -> anyhow::Result<()> {
    use bilat_brain::serve::{Model, ServeOptions, Server, encoder_for};
    let members = checkpoint::load_members(model, &candle_core::Device::Cpu)?;
    let cache = encoder_for(&members[0].meta, encoder_dir)?;
    let model = Model::ensemble(model, members, cache, period_s)?.with_workers(workers);
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("cannot install the Ctrl-C handler")?;
    }
    let session = open_session(net)?;
    let opts = ServeOptions {
        robots,
        brain_id: brain_id.unwrap_or_else(|| format!("brain-{}", std::process::id())),
        max_batch,
        stats_every: None,
    };
    let line = format!(
        "serving {}{} (encoder {}, {} dims; robot {}, cameras {}) to robots {} as {}, batches of up to {max_batch}, on Zenoh {}",
        model.id(),
        if model.members() > 1 {
            format!(", the mean of {} members", model.members())
        } else {
            String::new()
        },
        model.encoder().name,
        model.encoder().dim,
        model.meta().spec.model,
        if model.meta().cameras.is_empty() {
            "none (state only)".to_owned()
        } else {
            model.meta().cameras.join(", ")
        },
        opts.robots,
        bilat_schemas::keys::brain_liveliness(&opts.brain_id),
        if net.is_default() {
            format!("{DEFAULT_ENDPOINT} (meeting point)")
        } else {
            let mut parts = Vec::new();
            if let Some(c) = &net.zenoh_config {
                parts.push(format!("config {}", c.display()));
            }
            if !net.connect.is_empty() {
                parts.push(format!("connect {}", net.connect.join(" ")));
            }
            if !net.listen.is_empty() {
                parts.push(format!("listen {}", net.listen.join(" ")));
            }
            parts.join(", ")
        }
    );
    let server = Server::start(model, &session, &opts)?;
    println!("{line}");
    let every = (stats_every > 0.0).then(|| std::time::Duration::from_secs_f64(stats_every));
    let mut next = every.map(|d| std::time::Instant::now() + d);
    let mut last = server.stats();
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(std::time::Duration::from_millis(100));
        if let (Some(t), Some(d)) = (next, every)
            && std::time::Instant::now() >= t
        {
            let s = server.stats();
            if s != last {
                println!("{s}");
                last = s;
            }
            next = Some(t + d);
        }
    }
    let s = server.stop();
    println!("stopped: {s}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::keep_freed_memory;

    /// Minor page faults of the calling thread so far (`/proc/thread-self/stat`, field 10).
    fn minor_faults() -> u64 {
        let stat = std::fs::read_to_string("/proc/thread-self/stat").expect("procfs");
        let after_name = &stat[stat.rfind(')').expect("stat line") + 2..];
        after_name
            .split_whitespace()
            .nth(7)
            .and_then(|f| f.parse().ok())
            .expect("minflt field")
    }

    /// Faults taken by touching a fresh 256 MiB block once its predecessor of the same size has
    /// been freed and left alone for longer than mimalloc's purge delay.
    fn faults_of_a_reallocation() -> u64 {
        const BYTES: usize = 256 << 20;
        let touch = || {
            let mut v = vec![0u8; BYTES];
            for i in (0..BYTES).step_by(4096) {
                v[i] = 1;
            }
            std::hint::black_box(&v);
        };
        touch();
        // Other work after the delay: mimalloc purges lazily, from later allocations.
        for _ in 0..30 {
            std::thread::sleep(std::time::Duration::from_millis(50));
            let v: Vec<Vec<u8>> = (0..1000).map(|i| vec![0; 64 + i]).collect();
            std::hint::black_box(&v);
            std::hint::black_box(vec![0u8; 4 << 20]);
        }
        let before = minor_faults();
        touch();
        minor_faults() - before
    }

    /// The option index really is mimalloc's purge delay: freed memory stays mapped.
    #[test]
    fn freed_memory_stays_mapped() {
        let purged = std::thread::spawn(faults_of_a_reallocation)
            .join()
            .expect("allocating thread");
        keep_freed_memory();
        let kept = std::thread::spawn(faults_of_a_reallocation)
            .join()
            .expect("allocating thread");
        assert!(
            kept * 4 < purged,
            "re-allocating 256 MiB faulted {purged} pages with mimalloc's default purging and {kept} with it off"
        );
    }
}
