//! `bilat-dash`: Rerun dashboards for Bi-LAT — live fleet views, replay, force histograms.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context as _;
use bilat_dashboards::bridge::{Bridge, BridgeOptions, Counters, RobotFilter};
use bilat_dashboards::figures;
use bilat_dashboards::live::{self, LiveConfig};
use bilat_dashboards::sink::{self, Sink};
use bilat_dashboards::{bench, replay, rrd};
use bilat_schemas::net::NetArgs;
use clap::{Args, Parser, Subcommand};

/// Bi-LAT dashboards: shows a fleet of Bi-LAT robots live in Rerun (leader vs follower angle,
/// velocity and torque of every joint, cameras, instruction, episode stages, brain chunk timing,
/// watchdog state, grasp-phase force histograms), replays MCAP recordings the same way, and
/// writes the paper's force histograms as PNG figures.
///
/// Entities: robots/<robot>/joints/<joint>/<angle|velocity|torque>/<leader|follower|predicted>,
/// robots/<robot>/camera/<name>, robots/<robot>/{instruction,events,online,brain/*,status/*},
/// histograms/<instruction>/<angle|torque>/<train|runs>, bridge/*. Timelines: sim_time (episodes
/// of a robot one after another), episode, and wall_time (live).
#[derive(Parser, Debug)]
#[command(version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Where the Rerun data goes (default: spawn a viewer).
#[derive(Args, Debug, Clone)]
struct SinkArgs {
    /// Write a .rrd file instead of showing a viewer (open it later with `rerun FILE.rrd`).
    #[arg(long, value_name = "FILE.rrd", conflicts_with_all = ["serve", "connect"])]
    save: Option<PathBuf>,
    /// Host a gRPC server for remote viewers: `rerun --connect rerun+http://HOST:PORT/proxy`.
    #[arg(long, conflicts_with = "connect")]
    serve: bool,
    /// Port of --serve.
    #[arg(long, default_value_t = 9876)]
    serve_port: u16,
    /// Stream to a running viewer or server, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long, value_name = "URL")]
    connect: Option<String>,
}

impl SinkArgs {
    fn sink(&self) -> Sink {
        if let Some(p) = &self.save {
            Sink::Save(p.clone())
        } else if self.serve {
            Sink::Serve(self.serve_port)
        } else if let Some(u) = &self.connect {
            Sink::Connect(u.clone())
        } else {
            Sink::Spawn
        }
    }
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Subscribe to bilat/** on Zenoh and show every robot live (ctrl-c stops and finalises).
    Live {
        /// Only robots whose id matches this glob, e.g. 'cell-*' or '{cell-1,cell-7}'.
        #[arg(long, value_name = "GLOB")]
        robots: Option<String>,
        #[command(flatten)]
        sink: SinkArgs,
        /// Stop after this many seconds.
        #[arg(long, value_name = "S")]
        duration: Option<f64>,
        /// Stop once every edge seen has gone (liveliness) and none came back for S seconds.
        #[arg(long, value_name = "S")]
        exit_when_idle: Option<f64>,
        /// Keep the min and max of every N samples of the 1 kHz joint series (1: keep all).
        #[arg(long, default_value_t = 1, value_name = "N")]
        decimate: usize,
        /// Training recordings (folder of *.mcap): their grasp histograms beside the live ones.
        #[arg(long, value_name = "DIR")]
        train: Option<PathBuf>,
        #[command(flatten)]
        net: NetArgs,
    },
    /// Replay MCAP recordings into the same views (one episode per file).
    Replay {
        /// The recordings.
        #[arg(required = true, value_name = "FILE.mcap")]
        files: Vec<PathBuf>,
        #[command(flatten)]
        sink: SinkArgs,
        /// Only robots whose id matches this glob.
        #[arg(long, value_name = "GLOB")]
        robots: Option<String>,
        /// Keep the min and max of every N samples of the 1 kHz joint series (1: keep all).
        #[arg(long, default_value_t = 1, value_name = "N")]
        decimate: usize,
        /// Training recordings (folder of *.mcap): their grasp histograms beside the replayed.
        #[arg(long, value_name = "DIR")]
        train: Option<PathBuf>,
    },
    /// The paper's figures: grasp-phase gripper angle and torque histograms per instruction,
    /// training beside runs, as PNG (+ histograms.json) and as a Rerun recording.
    Histograms {
        /// Training recordings (folder of *.mcap or one file).
        #[arg(long, value_name = "DIR")]
        train: PathBuf,
        /// Trial recordings (folder of *.mcap or one file).
        #[arg(long, value_name = "DIR")]
        runs: Option<PathBuf>,
        /// Output folder: gripper_angle.png, gripper_torque.png, histograms.json, histograms.rrd.
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Bins per histogram.
        #[arg(long, default_value_t = 30)]
        bins: usize,
    },
    /// Summarise a .rrd file: recordings, blueprints, timelines, entities and their row counts.
    Summary {
        /// The .rrd file.
        file: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Benchmark: messages/s the bridge sustains from Zenoh into Rerun for fleets of simulated
    /// robots publishing at the edge's rates, and its CPU share.
    Bench {
        /// Fleet sizes to run.
        #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
        robots: Vec<usize>,
        /// Seconds per fleet size.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Min/max decimation factors to compare (1 = log every sample).
        #[arg(long, value_delimiter = ',', default_value = "1,10")]
        decimate: Vec<usize>,
    },
    /// (internal) The bench's publisher process.
    #[command(hide = true)]
    BenchPublish {
        #[arg(long)]
        robots: usize,
        #[arg(long)]
        seconds: f64,
        #[arg(long)]
        listen: String,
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

fn print_counters(what: &str, c: &Counters, robots: &[String]) {
    println!(
        "{what}: {} messages from {} robot(s) [{}], {} logged ({} joint samples), {} decode errors, \
         {} unknown keys, {} filtered out, {} dropped (queue full), {} not shown",
        c.received,
        robots.len(),
        robots.join(", "),
        c.logged,
        c.samples_logged,
        c.decode_errors,
        c.unknown_keys,
        c.filtered,
        c.dropped,
        c.not_shown
    );
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Live {
            robots,
            sink,
            duration,
            exit_when_idle,
            decimate,
            train,
            net,
        } => {
            let stop = Arc::new(AtomicBool::new(false));
            {
                let stop = stop.clone();
                ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
                    .context("cannot install the ctrl-c handler")?;
            }
            let cfg = LiveConfig {
                net,
                robots,
                sink: sink.sink(),
                duration_s: duration,
                exit_when_idle_s: exit_when_idle,
                decimate,
                train,
                stop,
                ..LiveConfig::default()
            };
            let (counters, robots) = live::run(&cfg)?;
            print_counters("live", &counters, &robots);
            if let Sink::Save(p) = &cfg.sink {
                println!("saved {}", p.display());
            }
            Ok(())
        }
        Command::Replay {
            files,
            sink,
            robots,
            decimate,
            train,
        } => {
            let filter = robots.as_deref().map(RobotFilter::new).transpose()?;
            let histograms = live::training_histograms(train.as_deref())?;
            // Check every file before opening the sink.
            for f in &files {
                replay::robot_of(f)?;
            }
            let sink = sink.sink();
            let rec = sink::open(&sink, "bilat-dash replay")?;
            let opts = BridgeOptions {
                decimate: decimate.max(1),
                robots: filter,
                ..BridgeOptions::default()
            };
            let mut bridge = Bridge::new(rec, opts, histograms);
            let counters = replay::replay(&mut bridge, &files)?;
            bridge
                .recording()
                .flush_with_timeout(std::time::Duration::from_secs(30))
                .context("flushing the recording")?;
            let robots: Vec<String> = bridge.robots().map(str::to_owned).collect();
            print_counters("replay", &counters, &robots);
            if let Sink::Save(p) = &sink {
                println!("saved {}", p.display());
            }
            Ok(())
        }
        Command::Histograms {
            train,
            runs,
            out,
            bins,
        } => {
            let h = figures::histograms_from_dirs(&train, runs.as_deref(), bins)?;
            let report = figures::write_report(&h, &out)?;
            let rrd = out.join("histograms.rrd");
            let rec = sink::open(&Sink::Save(rrd.clone()), "bilat-dash histograms")?;
            let mut bridge = Bridge::new(rec, BridgeOptions::default(), h.clone());
            bridge.log_runs_histograms();
            bridge.finish(None);
            bridge
                .recording()
                .flush_with_timeout(std::time::Duration::from_secs(30))
                .context("flushing the recording")?;
            for (instruction, ih) in &h.instructions {
                println!(
                    "{instruction:?}: train {} episodes / {} samples, runs {} episodes / {} samples",
                    ih.train.episodes,
                    ih.train.angle.total(),
                    ih.runs.episodes,
                    ih.runs.angle.total()
                );
            }
            for f in &report.figures {
                println!("wrote {} ({}×{})", f.path.display(), f.width, f.height);
            }
            println!("wrote {}", out.join("histograms.json").display());
            println!("wrote {}", rrd.display());
            Ok(())
        }
        Command::Summary { file, json } => {
            let s = rrd::summarize(&file)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                println!(
                    "{}: {} recording(s) of {:?}, {} blueprint(s) ({} activations), timelines {:?}",
                    file.display(),
                    s.recordings,
                    s.applications,
                    s.blueprints,
                    s.blueprint_activations,
                    s.timelines
                );
                for (path, e) in &s.entities {
                    println!(
                        "  {path:<60} {:>8} rows {:>3} static  {:?}",
                        e.rows, e.static_rows, e.archetypes
                    );
                }
            }
            Ok(())
        }
        Command::Bench {
            robots,
            seconds,
            decimate,
        } => bench::run(&robots, seconds, &decimate),
        Command::BenchPublish {
            robots,
            seconds,
            listen,
        } => bench::publish(robots, seconds, &listen),
    }
}
