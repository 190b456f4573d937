//! `bilat-edge`: collect bilateral demonstrations, inspect recordings, benchmark the edge.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use bilat_edge::autonomous::Blend;
use bilat_edge::collect::{CollectConfig, Task, prepare_out, run_episode};
use bilat_edge::controller::BilateralConfig;
use bilat_edge::inspect::inspect;
use bilat_edge::run::{BrainWatch, Lockstep, RunConfig, run_trial};
use bilat_edge::takeover::TakeoverConfig;
use bilat_schemas::keys::{RobotId, edge_liveliness};
use bilat_schemas::net::{NetArgs, open_session};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use zenoh::Wait as _;

/// Bi-LAT edge: 4-channel bilateral control of simulated robots, demonstration collection to
/// MCAP (published live on Zenoh), and tools for the recordings.
#[derive(Parser, Debug)]
#[command(version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Settings of the simulated cell shared by `collect` and `run`.
#[derive(clap::Args, Debug)]
struct CellArgs {
    /// Task to run.
    #[arg(long, value_enum, default_value = "cup-stacking")]
    task: Task,
    /// The instruction, e.g. "softly grasp the cup" / "strongly grasp the cup" (cup-stacking),
    /// "softly twist the sponge" / "strongly twist the sponge" (sponge-twisting).
    #[arg(long)]
    instruction: String,
    /// Robot id used in Zenoh key expressions (bilat/<robot-id>/...).
    #[arg(long, default_value = "cell-1")]
    robot_id: String,
    /// Camera frame width [px].
    #[arg(long, default_value_t = 64)]
    camera_width: usize,
    /// Camera frame height [px].
    #[arg(long, default_value_t = 64)]
    camera_height: usize,
    /// Bilateral controller config (TOML; see edge/bilateral.toml for every field and its unit).
    #[arg(long)]
    controller_config: Option<PathBuf>,
    /// Overwrite existing files.
    #[arg(long)]
    force: bool,
}

impl CellArgs {
    fn config(&self, out: PathBuf, seed: u64, episodes: usize) -> anyhow::Result<CollectConfig> {
        let robot_id = RobotId::new(&self.robot_id)?;
        let mut cfg = CollectConfig::new(self.task, &self.instruction, out, robot_id);
        cfg.episodes = episodes;
        cfg.seed = seed;
        cfg.camera_width = self.camera_width;
        cfg.camera_height = self.camera_height;
        cfg.force = self.force;
        if let Some(path) = &self.controller_config {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            cfg.controller = toml::from_str::<BilateralConfig>(&text).with_context(|| {
                format!(
                    "{} is not a valid bilateral controller config",
                    path.display()
                )
            })?;
        }
        Ok(cfg)
    }
}

/// Chunk blending on the command line.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum BlendArg {
    /// Temporal ensembling over every chunk covering now.
    Ensemble,
    /// Only the newest chunk covering now.
    Newest,
}

fn edge_token(
    session: &zenoh::Session,
    robot_id: &RobotId,
) -> anyhow::Result<zenoh::liveliness::LivelinessToken> {
    session
        .liveliness()
        .declare_token(edge_liveliness(robot_id))
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot declare the edge liveliness token: {e}"))
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Collect teleoperated demonstrations: a simulated operator drives the leader arm, the
    /// follower copies it under 4ch bilateral control; one MCAP per episode.
    Collect {
        #[command(flatten)]
        cell: CellArgs,
        /// Number of episodes.
        #[arg(long, default_value_t = 1)]
        episodes: usize,
        /// Seed of the first episode (episode i uses seed + i): cup positions, operator variation.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output folder (created if missing).
        #[arg(long, default_value = "data/cup")]
        out: PathBuf,
        /// Don't publish on Zenoh (recording only).
        #[arg(long)]
        no_zenoh: bool,
        /// Push the follower off the operator's path at random in free motion (DART-style
        /// recovery data for the policy): peak push acceleration [rad/s²] of one arm joint at a
        /// time, 0.15–0.35 s, about 0.7 s apart; never near the object. 50 moves a joint by
        /// 0.1–0.2 rad. 0 = no pushes.
        #[arg(long, default_value_t = 0.0)]
        push: f64,
        #[command(flatten)]
        net: NetArgs,
    },
    /// Run autonomous trials: the follower executes the action chunks a `bilat-brain serve`
    /// sends (over Zenoh) under the 4ch law, in real time (or in sim time with --lockstep);
    /// holds safely when no valid chunk covers the present (a chunk that is undecodable, for
    /// another robot, non-finite or beyond the joint limits at its first action is rejected;
    /// one beyond them later on is cut short there); one MCAP per trial (named run-*.mcap)
    /// with the chunks and the controller state. The instruction is forwarded to the brain,
    /// never interpreted here.
    Run {
        #[command(flatten)]
        cell: CellArgs,
        /// Number of trials.
        #[arg(long, default_value_t = 1)]
        trials: usize,
        /// Seed of the first trial (trial i uses seed + i); choose seeds the demonstrations did
        /// not use.
        #[arg(long, default_value_t = 1000)]
        seed: u64,
        /// Output folder (created if missing).
        #[arg(long, default_value = "runs/cup")]
        out: PathBuf,
        /// How overlapping chunks are blended: temporal ensembling or newest-chunk-wins.
        #[arg(long, value_enum, default_value = "ensemble")]
        blend: BlendArg,
        /// Temporal-ensembling decay m: weight exp(−m·i), i = 0 the oldest chunk (ACT's 0.01
        /// weighs all about alike; a negative m favours the newest chunks).
        #[arg(long, default_value_t = 0.01, allow_negative_numbers = true)]
        ensemble_m: f64,
        /// Ask the brain for a chunk every N camera frames (1 = every frame, the temporal
        /// ensembling of ACT; near the chunk length with `--blend newest` = executing most of
        /// each chunk before re-planning, lerobot's `n_action_steps`). Keep N frames shorter
        /// than a chunk, or the arm holds between chunks.
        #[arg(long, default_value_t = 1)]
        query_every: u64,
        /// Most chunks kept for blending: the newest N chunks covering now are blended, older
        /// ones are dropped (ACT's temporal ensembling blends every chunk covering now: N ≥
        /// the chunk length / --query-every).
        #[arg(long, default_value_t = 32, value_name = "N")]
        blend_chunks: usize,
        /// Blend only the chunks answering the observations of the last MS milliseconds (and
        /// always the newest): the same span of predictions whatever rate the chunks arrive
        /// at, where `--blend-chunks` spans more time when the brain answers fewer frames
        /// (several robots on one brain, a slow machine). Default: off.
        #[arg(long, value_name = "MS")]
        blend_window_ms: Option<f64>,
        /// Run in sim time instead of real time (simulation only): no pacing to the wall
        /// clock, and at every observation the loop waits for the brain's answer, which
        /// applies from the next tick. Outcomes then do not depend on how busy the machine is
        /// (late ticks, queueing), so settings and checkpoints compare fairly; a real arm
        /// cannot wait, so this is a policy-development mode, not a deployment one.
        #[arg(long)]
        lockstep: bool,
        /// With --lockstep: each chunk applies this long (sim time) after the observation it
        /// answers, a fixed stand-in for a real round trip (0 = from the next tick) [ms].
        #[arg(long, default_value_t = 0.0, requires = "lockstep")]
        lockstep_latency_ms: f64,
        /// How long to wait for a brain before each trial [s].
        #[arg(long, default_value_t = 60.0)]
        wait_brain_s: f64,
        /// Longest trial [s].
        #[arg(long, default_value_t = 20.0)]
        max_duration_s: f64,
        /// DAgger-style data: at this sim time [s] the simulated operator takes each trial over
        /// from wherever the policy left it — the follower holds while the leader is brought to
        /// its pose, then the operator re-plans the rest of the task from that state (from the
        /// close with the cup, or the sponge in both hands, in the grip: held where it is, the
        /// grip felt to settle, then the lift; else from the reach — on the sponge from the
        /// close or the approach when both hands are already at or behind its ends) and
        /// finishes it by teleoperation. That part is recorded as a demonstration
        /// (takeover-*.mcap in --takeover-out) for `bilat-brain train --data`; one that does
        /// not finish the task goes to failed/ inside it. The operator reads the instruction,
        /// as in `collect`.
        #[arg(long, value_name = "SECONDS")]
        takeover_after: Option<f64>,
        /// Folder of the takeover demonstrations [default: <--out>/takeover].
        #[arg(long, value_name = "DIR", requires = "takeover_after")]
        takeover_out: Option<PathBuf>,
        /// Print each trial's outcome as one JSON line too.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        net: NetArgs,
    },
    /// Summarise a recording: channels, counts, rates, outcome by stage, grasp-phase gripper stats.
    Inspect {
        /// The MCAP file.
        file: PathBuf,
        /// Print JSON instead of the human summary.
        #[arg(long)]
        json: bool,
    },
    /// Benchmark the controller tick, the simulation step (with and without cameras) and collection
    /// of one task's cell.
    Bench {
        /// Which cell to benchmark.
        #[arg(long, value_enum, default_value = "cup-stacking")]
        task: Task,
        /// Camera frame width [px].
        #[arg(long, default_value_t = 64)]
        camera_width: usize,
        /// Camera frame height [px].
        #[arg(long, default_value_t = 64)]
        camera_height: usize,
    },
}

fn main() -> ExitCode {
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
    match cli.command {
        Command::Collect {
            cell,
            episodes,
            seed,
            out,
            no_zenoh,
            push,
            net,
        } => {
            let mut cfg = cell.config(out, seed, episodes)?;
            cfg.push_rad_s2 = push;
            let robot_id = cfg.robot_id.clone();
            let intent = cfg.validate()?;
            prepare_out(&cfg.out)?;
            let session = if no_zenoh {
                None
            } else {
                let s = open_session(&net)?;
                if !net.connect.is_empty() {
                    await_peer(&s);
                }
                Some(s)
            };
            let _token = match &session {
                Some(s) => Some(edge_token(s, &robot_id)?),
                None => None,
            };
            let bar = ProgressBar::new(episodes as u64);
            bar.set_style(
                ProgressStyle::with_template(
                    "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} episodes  {msg}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            let mut outcomes = Vec::new();
            for i in 0..episodes {
                let progress = |ep: usize, t: f64, phase: &str| {
                    bar.set_message(format!("episode {} t={t:5.2}s {phase}", ep + 1));
                    bar.tick();
                };
                let o = run_episode(&cfg, intent, i, session.clone(), &progress)?;
                bar.inc(1);
                let line = format!(
                    "{}  seed {}  {}  {}  ({:.1} s sim in {:.1} s, {:.0}× real time)",
                    o.recording.path.display(),
                    o.seed,
                    stages_text(o.stage_names, &o.stages),
                    if o.success { "SUCCESS" } else { "FAILED" },
                    o.duration_s,
                    o.wall_s,
                    o.duration_s / o.wall_s.max(1e-9)
                );
                if bar.is_hidden() {
                    println!("{line}");
                } else {
                    bar.println(line);
                }
                outcomes.push(o);
            }
            bar.finish_and_clear();
            let ok = outcomes.iter().filter(|o| o.success).count();
            println!(
                "{ok}/{} episodes {}; files in {}",
                outcomes.len(),
                cfg.task.success_text(),
                cfg.out.display()
            );
            if session.is_some() {
                // The last episode's outcome was put just now: give it time to reach the
                // subscribers before the liveliness token goes (a dashboard that sees the edge
                // gone first finalises without it; seen once in CI at 20× real time).
                std::thread::sleep(std::time::Duration::from_millis(300));
            }
            Ok(())
        }
        Command::Run {
            cell,
            trials,
            seed,
            out,
            blend,
            ensemble_m,
            query_every,
            blend_chunks,
            blend_window_ms,
            lockstep,
            lockstep_latency_ms,
            wait_brain_s,
            max_duration_s,
            takeover_after,
            takeover_out,
            json,
            net,
        } => {
            let mut cell = cell.config(out, seed, trials)?;
            cell.max_duration_s = max_duration_s;
            let mut cfg = RunConfig::new(cell);
            cfg.blend = match blend {
                BlendArg::Ensemble => Blend::Ensemble { m: ensemble_m },
                BlendArg::Newest => Blend::NewestWins,
            };
            cfg.wait_brain_s = wait_brain_s;
            cfg.query_every = query_every;
            cfg.chunk_capacity = blend_chunks;
            cfg.blend_window_s = blend_window_ms.map(|ms| ms / 1000.0);
            cfg.lockstep = lockstep.then_some(Lockstep {
                latency_s: lockstep_latency_ms / 1000.0,
            });
            cfg.takeover = takeover_after.map(|after_s| TakeoverConfig {
                after_s,
                out: takeover_out.unwrap_or_else(|| cfg.cell.out.join("takeover")),
            });
            cfg.validate()?;
            prepare_out(&cfg.cell.out)?;
            if let Some(k) = &cfg.takeover {
                prepare_out(&k.out)?;
            }
            run_trials(&cfg, &net, json)
        }
        Command::Inspect { file, json } => {
            let report = inspect(&file)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("{report}");
            }
            Ok(())
        }
        Command::Bench {
            task,
            camera_width,
            camera_height,
        } => bilat_edge::bench::run(task, camera_width, camera_height),
    }
}

fn run_trials(cfg: &RunConfig, net: &NetArgs, json: bool) -> anyhow::Result<()> {
    let session = open_session(net)?;
    let _token = edge_token(&session, &cfg.cell.robot_id)?;
    let brains = BrainWatch::start(&session)?;
    let bar = ProgressBar::new(cfg.cell.episodes as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} trials  {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut ok = 0;
    let mut outcomes = Vec::new();
    for i in 0..cfg.cell.episodes {
        if brains.count() == 0 {
            bar.set_message(format!(
                "waiting up to {:.0} s for a brain (bilat-brain serve) on bilat/@brain/*",
                cfg.wait_brain_s
            ));
            bar.tick();
            if !brains.wait(std::time::Duration::from_secs_f64(cfg.wait_brain_s)) {
                bar.finish_and_clear();
                anyhow::bail!(
                    "no brain appeared within {:.0} s: start `bilat-brain serve --model <dir>` \
                     (same --connect/--listen endpoints), or raise --wait-brain-s",
                    cfg.wait_brain_s
                );
            }
        }
        let progress = |k: usize, t: f64, mode: &str| {
            bar.set_message(format!("trial {} t={t:5.2}s {mode}", k + 1));
            bar.tick();
        };
        let o = run_trial(cfg, i, &session, &brains, &progress)?;
        bar.inc(1);
        ok += usize::from(o.success && o.takeover.is_none());
        let ms = |v: Option<(f64, f64)>| match v {
            Some((a, b)) => format!("{:.1}/{:.1} ms", a * 1e3, b * 1e3),
            None => "–".to_owned(),
        };
        let line = format!(
            "{}  seed {}  {}  {}  chunks {} ok ({} cut short) / {} rejected, hold {:.2} s, round trip p50/p99 {} (wire {}), {}",
            o.path.display(),
            o.seed,
            stages_text(o.stage_names, &o.stages),
            match (&o.takeover, o.success) {
                (Some(_), _) => "TAKEN OVER",
                (None, true) => "SUCCESS",
                (None, false) => "FAILED",
            },
            o.chunks_accepted,
            o.chunks_cut,
            o.chunks_rejected,
            o.hold_s,
            ms(o.round_trip_s),
            ms(o.wire_s),
            if o.lockstep {
                "lockstep (sim time)".to_owned()
            } else {
                format!("late ticks {}", o.late_ticks)
            }
        );
        let line = match &o.takeover {
            Some(k) => format!(
                "{line}\n  taken over at {:.2} s (held from {:.2} s), from the {}: {}  {}  {}",
                k.at_s,
                k.began_s,
                k.phase,
                stages_text(o.stage_names, &k.stages),
                if k.success {
                    "demonstration"
                } else {
                    "FAILED (set aside)"
                },
                k.path.display()
            ),
            None => match &o.takeover_refused {
                Some(why) => {
                    format!("{line}\n  not taken over: the operator could not re-plan {why}")
                }
                None => line,
            },
        };
        if bar.is_hidden() {
            println!("{line}");
        } else {
            bar.println(line);
        }
        if json {
            println!("{}", serde_json::to_string(&o)?);
        }
        outcomes.push(o);
    }
    bar.finish_and_clear();
    println!(
        "{ok}/{} trials {}; files in {}",
        cfg.cell.episodes,
        cfg.cell.task.success_text(),
        cfg.cell.out.display()
    );
    if let Some(k) = &cfg.takeover {
        let taken: Vec<_> = outcomes
            .iter()
            .filter_map(|o| o.takeover.as_ref())
            .collect();
        println!(
            "{}/{} takeovers finished the task (demonstrations in {}); {} trials ended before {:.2} s, {} could not be taken over",
            taken.iter().filter(|t| t.success).count(),
            taken.len(),
            k.out.display(),
            outcomes
                .iter()
                .filter(|o| o.takeover.is_none() && o.takeover_refused.is_none())
                .count(),
            k.after_s,
            outcomes
                .iter()
                .filter(|o| o.takeover_refused.is_some())
                .count()
        );
    }
    Ok(())
}

fn stages_text(names: &[&str], stages: &[Option<f64>]) -> String {
    names
        .iter()
        .zip(stages)
        .map(|(n, t)| match t {
            Some(t) => format!("{n} ✓ {t:.2}s"),
            None => format!("{n} ✗"),
        })
        .collect::<Vec<_>>()
        .join("  ")
}

/// With `--connect`, waits (up to 2 s) until the session has a peer and then 0.2 s more for
/// its subscriptions to arrive, so that the start of the first episode (its metadata, the
/// instruction, the first joint states) is not published before the subscribers are there:
/// collection runs many times faster than real time, so a few tens of milliseconds of link
/// set-up were a second of the episode. Without a peer by then it goes on (and says so).
fn await_peer(session: &zenoh::Session) {
    use zenoh::Wait as _;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(2);
    while session.info().peers_zid().wait().next().is_none() {
        if std::time::Instant::now() >= deadline {
            tracing::warn!("zenoh: no peer connected after 2 s; publishing anyway");
            return;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    std::thread::sleep(std::time::Duration::from_millis(200));
}
