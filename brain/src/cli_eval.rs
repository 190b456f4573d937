//! (binary) Arguments and entry points of `bilat-brain evaluate` and `bilat-brain demo`; the
//! work is in the library (`bilat_brain::closed_loop`, `bilat_brain::demo`).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context as _;
use bilat_brain::closed_loop::{self, EvalConfig};
use bilat_brain::demo::{self, DemoConfig};
use bilat_brain::text::EncoderKind;

/// `bilat-brain evaluate`.
#[derive(clap::Args, Debug)]
#[expect(
    clippy::struct_excessive_bools,
    reason = "independent command-line switches, as clap parses them"
)]
pub struct EvaluateArgs {
    /// Task run by `bilat-edge run` (default: the task the training data was recorded for).
    #[arg(long, value_enum)]
    task: Option<demo::DemoTask>,
    /// Checkpoint folders, comma-separated (each labelled by its encoder).
    #[arg(
        long,
        value_delimiter = ',',
        required_unless_present = "encoders",
        conflicts_with = "encoders"
    )]
    models: Vec<PathBuf>,
    /// Encoders, comma-separated: evaluates `<models-root>/<encoder>` for each.
    #[arg(long, value_enum, value_delimiter = ',', requires = "models_root")]
    encoders: Vec<EncoderKind>,
    /// Folder holding one checkpoint folder per encoder (with --encoders).
    #[arg(long)]
    models_root: Option<PathBuf>,
    /// The demonstrations (folder of .mcap): the training distributions to compare with.
    #[arg(long)]
    train_data: PathBuf,
    /// Instructions, comma-separated (default: every instruction of the training data).
    #[arg(long, value_delimiter = ',')]
    instructions: Vec<String>,
    /// Trials per instruction and model.
    #[arg(long, default_value_t = 5)]
    trials: usize,
    /// First trial seed: instruction i runs seeds seed + i·trials …; must not be a
    /// demonstration's seed.
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Output folder: report.json, <encoder>/runs/*.mcap, <encoder>/figures/*.png, logs.
    #[arg(long, default_value = "eval-out")]
    out: PathBuf,
    /// Longest trial [s].
    #[arg(long, default_value_t = 20.0)]
    max_duration_s: f64,
    /// Run one instruction's trials at a time (default: all instructions at once, batched).
    #[arg(long)]
    sequential: bool,
    /// Run the trials in sim time (`bilat-edge run --lockstep`): every observation waits for
    /// its answer, so a busy machine does not change the outcome; for comparing settings and
    /// checkpoints, not a real-time result.
    #[arg(long)]
    lockstep: bool,
    /// With --lockstep: every chunk applies this long (sim time) after its observation, a
    /// fixed stand-in for a real round trip [ms].
    #[arg(long, default_value_t = 0.0, requires = "lockstep")]
    lockstep_latency_ms: f64,
    /// Extra argument for every `bilat-edge run` (repeatable), e.g.
    /// --edge-arg=--ensemble-m --edge-arg=-0.1, or --edge-arg=--blend --edge-arg=newest.
    #[arg(long, allow_hyphen_values = true)]
    edge_arg: Vec<String>,
    /// Run nothing: score the trials already in <out>/<encoder>/runs.
    #[arg(long)]
    rescore: bool,
    /// Print the report as JSON on stdout instead of the table.
    #[arg(long)]
    json: bool,
}

/// `bilat-brain demo`.
#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// The experiment: cup stacking (Table I, "softly/strongly grasp the cup") or sponge
    /// twisting on the bimanual ALPHA-α (Table II, "softly/strongly twist the sponge").
    #[arg(long, value_enum, default_value_t = demo::DemoTask::CupStacking)]
    task: demo::DemoTask,
    /// Output folder (reused on a second run: complete steps are skipped; default demo-out, or
    /// demo-out-sponge for sponge twisting).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Demonstrations per instruction (default 3 for the cup, 10 for the sponge).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=1000))]
    demos: Option<u64>,
    /// Seed of the first demonstration; both instructions use the same seeds (paired layouts).
    #[arg(long, default_value_t = 0)]
    demo_seed: u64,
    /// Training steps per model (default 3000 for the cup, 8000 for the sponge).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    train_steps: Option<u64>,
    /// Training seeds per model, averaged when served (`bilat-brain train --members`): each
    /// one costs a training. In lockstep trials on the cup demo's data, single trainings
    /// picked 0–4 cups of 10 (mean 1.3), ensembles of two 2–5, one of four 6; on the sponge,
    /// every ensemble of four 8000-step trainings tried twisted in every trial (four of them:
    /// grade ○ once, △ three times), pairs of those trainings graded △ and one alone missed
    /// grabs (ARCHITECTURE.md, "Policy status"). Default 2 for the cup, 4 for the sponge.
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=64))]
    members: Option<u16>,
    /// Argument for every `bilat-brain train` (repeatable), e.g. --train-arg=--beta
    /// --train-arg=1. Replaces the task's own: none for the cup; for the sponge
    /// `--trim-start 0.05 --trim-pauses 0.05 --gripper-torque-noise 0.05`.
    #[arg(long, allow_hyphen_values = true)]
    train_arg: Vec<String>,
    /// Encoders to train, comma-separated (default: none, hashed and every encoder whose
    /// weights are here).
    #[arg(long, value_enum, value_delimiter = ',')]
    encoders: Vec<EncoderKind>,
    /// Trials per instruction and model.
    #[arg(long, default_value_t = 5)]
    trials: usize,
    /// First trial seed.
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Longest trial [s].
    #[arg(long, default_value_t = 20.0)]
    max_duration_s: f64,
    /// Run one instruction's trials at a time.
    #[arg(long)]
    sequential: bool,
    #[command(flatten)]
    clock: TrialClock,
    /// Redo every step (collect, train) even when the output folder has them.
    #[arg(long)]
    fresh: bool,
}

/// Sim-time or real-time trials: one of the two flags, or the task's default.
#[derive(clap::Args, Debug)]
struct TrialClock {
    /// Run the evaluation trials in sim time (`bilat-edge run --lockstep`; see `evaluate
    /// --help`): the default for the sponge, whose four-member model does not keep up with
    /// both arms' edges in real time on 2 cores.
    #[arg(long, conflicts_with = "real_time")]
    lockstep: bool,
    /// Run the evaluation trials in real time (the default for the cup).
    #[arg(long)]
    real_time: bool,
}

impl TrialClock {
    /// Whether the trials run in sim time, given the task's default.
    fn lockstep(&self, default: bool) -> bool {
        (default || self.lockstep) && !self.real_time
    }
}

/// Ctrl-C (and SIGTERM) sets the flag; the library kills its children and returns.
fn stop_flag() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || {
        eprintln!("\nstopping: killing child processes …");
        s.store(true, Ordering::Relaxed);
    })
    .context("cannot install the Ctrl-C handler")?;
    Ok(stop)
}

/// `bilat-brain evaluate`.
pub fn evaluate(a: EvaluateArgs) -> anyhow::Result<()> {
    let models = match &a.models_root {
        Some(root) if !a.encoders.is_empty() => closed_loop::models_under(root, &a.encoders),
        _ => a.models,
    };
    let mut cfg = EvalConfig::new(models, a.train_data, a.out);
    cfg.task = a.task.map(|t| t.name().to_owned()).unwrap_or_default();
    cfg.instructions = a
        .instructions
        .into_iter()
        .map(|s| s.trim().to_owned())
        .collect();
    cfg.trials = a.trials;
    cfg.seed = a.seed;
    cfg.max_duration_s = a.max_duration_s;
    cfg.sequential = a.sequential;
    cfg.lockstep = a.lockstep.then_some(a.lockstep_latency_ms);
    cfg.edge_args = a.edge_arg;
    cfg.rescore = a.rescore;
    let stop = stop_flag()?;
    let report = closed_loop::run(&cfg, &stop)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{report}");
        println!(
            "report: {} ({:.0} s)",
            cfg.out.join("report.json").display(),
            report.wall_s
        );
    }
    Ok(())
}

/// `bilat-brain demo`.
pub fn demo(a: DemoArgs) -> anyhow::Result<()> {
    let mut cfg = DemoConfig::for_task(a.task);
    if let Some(out) = a.out {
        cfg.out = out;
    }
    if let Some(n) = a.demos {
        cfg.demos = usize::try_from(n)?;
    }
    cfg.demo_seed = a.demo_seed;
    if let Some(n) = a.train_steps {
        cfg.train_steps = n;
    }
    if let Some(n) = a.members {
        cfg.members = n;
    }
    if !a.train_arg.is_empty() {
        cfg.train_args = a.train_arg;
    }
    cfg.encoders = a.encoders;
    cfg.trials = a.trials;
    cfg.seed = a.seed;
    cfg.max_duration_s = a.max_duration_s;
    cfg.sequential = a.sequential;
    cfg.lockstep = a.clock.lockstep(cfg.lockstep);
    cfg.fresh = a.fresh;
    let stop = stop_flag()?;
    let o = demo::run(&cfg, &stop)?;
    println!();
    print!("{}", o.report);
    println!();
    println!("demonstrations: {}", cfg.out.join("demos").display());
    println!("models:         {}", cfg.out.join("models").display());
    println!(
        "evaluation:     {} (trial MCAPs under {}/<encoder>/runs)",
        cfg.out.join("eval").join("report.json").display(),
        cfg.out.join("eval").display()
    );
    match &o.rrd {
        Some(r) => println!(
            "rerun:          {}  (open with `rerun {}`)",
            r.display(),
            r.display()
        ),
        None => println!("rerun:          – (see the notes)"),
    }
    for n in &o.notes {
        println!("note: {n}");
    }
    println!("total {:.0} s", o.wall_s);
    Ok(())
}
