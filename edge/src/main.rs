//! `bilat-edge`: collect bilateral demonstrations, inspect recordings, benchmark the edge.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use bilat_edge::collect::{CollectConfig, Task, prepare_out, run_episode};
use bilat_edge::controller::BilateralConfig;
use bilat_edge::inspect::inspect;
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

#[derive(Subcommand, Debug)]
enum Command {
    /// Collect teleoperated demonstrations: a simulated operator drives the leader arm, the
    /// follower copies it under 4ch bilateral control; one MCAP per episode.
    Collect {
        /// Task to run.
        #[arg(long, value_enum, default_value = "cup-stacking")]
        task: Task,
        /// Instruction for the operator, e.g. "softly grasp the cup" or "strongly grasp the cup".
        #[arg(long)]
        instruction: String,
        /// Number of episodes.
        #[arg(long, default_value_t = 1)]
        episodes: usize,
        /// Seed of the first episode (episode i uses seed + i): cup positions, operator variation.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output folder (created if missing).
        #[arg(long, default_value = "data/cup")]
        out: PathBuf,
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
        /// Overwrite existing episode files.
        #[arg(long)]
        force: bool,
        /// Don't publish on Zenoh (recording only).
        #[arg(long)]
        no_zenoh: bool,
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
    /// Benchmark the controller tick, the simulation step (with and without cameras) and collection.
    Bench {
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
            task,
            instruction,
            episodes,
            seed,
            out,
            robot_id,
            camera_width,
            camera_height,
            controller_config,
            force,
            no_zenoh,
            net,
        } => {
            let robot_id = RobotId::new(&robot_id)?;
            let mut cfg = CollectConfig::new(task, &instruction, out, robot_id.clone());
            cfg.episodes = episodes;
            cfg.seed = seed;
            cfg.camera_width = camera_width;
            cfg.camera_height = camera_height;
            cfg.force = force;
            if let Some(path) = controller_config {
                let text = std::fs::read_to_string(&path)
                    .with_context(|| format!("cannot read {}", path.display()))?;
                cfg.controller = toml::from_str::<BilateralConfig>(&text).with_context(|| {
                    format!(
                        "{} is not a valid bilateral controller config",
                        path.display()
                    )
                })?;
            }
            let intent = cfg.validate()?;
            prepare_out(&cfg.out)?;
            let session = if no_zenoh {
                None
            } else {
                Some(open_session(&net)?)
            };
            let _token = match &session {
                Some(s) => Some(
                    s.liveliness()
                        .declare_token(edge_liveliness(&robot_id))
                        .wait()
                        .map_err(|e| {
                            anyhow::anyhow!("cannot declare the edge liveliness token: {e}")
                        })?,
                ),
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
                let progress = |ep: usize, t: f64, phase: bilat_sim::operator::Phase| {
                    bar.set_message(format!("episode {} t={t:5.2}s {phase:?}", ep + 1));
                    bar.tick();
                };
                let o = run_episode(&cfg, intent, i, session.clone(), &progress)?;
                bar.inc(1);
                let line = format!(
                    "{}  seed {}  {}  {}  ({:.1} s sim in {:.1} s, {:.0}× real time)",
                    o.recording.path.display(),
                    o.seed,
                    stages_text(&o.stages),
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
                "{ok}/{} episodes stacked the cup; files in {}",
                outcomes.len(),
                cfg.out.display()
            );
            Ok(())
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
            camera_width,
            camera_height,
        } => bilat_edge::bench::run(camera_width, camera_height),
    }
}

fn stages_text(stages: &[Option<f64>; 3]) -> String {
    bilat_sim::stages::STAGE_NAMES
        .iter()
        .zip(stages)
        .map(|(n, t)| match t {
            Some(t) => format!("{n} ✓ {t:.2}s"),
            None => format!("{n} ✗"),
        })
        .collect::<Vec<_>>()
        .join("  ")
}
