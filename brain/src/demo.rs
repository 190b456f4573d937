//! `bilat-brain demo`: the whole pipeline in one command — collect soft and strong
//! demonstrations (`bilat-edge collect`), train Bi-ACT (`--encoder none`) and Bi-LAT (the
//! embedded `hashed` encoder, plus every encoder whose weights are present here) with
//! `bilat-brain train`, evaluate them in closed loop ([`crate::closed_loop`]), print the paper's
//! table (Table I for cup stacking, Table II for sponge twisting: `--task`) and save a Rerun
//! recording of one trial (`bilat-dash replay --save`).
//!
//! ```text
//! <out>/demos/*.mcap              the demonstrations (trained on)
//! <out>/demos-val/*.mcap          one more pair, on the next seed (validation only)
//! <out>/models/<encoder>/         checkpoints (+ demo-train.txt: the command that made it)
//! <out>/eval/                     report.json, <encoder>/runs/*.mcap, figures, logs
//! <out>/replay.rrd                one trial in Rerun (`rerun <out>/replay.rrd`)
//! <out>/logs/                     replay log
//! ```
//!
//! Run again with the same `--out`, it reuses what is complete: demonstrations whose seeds are
//! all there, and checkpoints made by the same training command; `--fresh` redoes everything.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use crate::BrainError;
use crate::closed_loop::{self, EvalConfig, Report};
use crate::evaluate;
use crate::procs::{self, Proc, create_dir};
use crate::text::{self, EncoderKind};

/// The soft instruction of cup stacking.
pub const SOFT: &str = "softly grasp the cup";
/// The strong instruction of cup stacking.
pub const STRONG: &str = "strongly grasp the cup";
/// The soft instruction of sponge twisting.
pub const SOFT_TWIST: &str = "softly twist the sponge";
/// The strong instruction of sponge twisting.
pub const STRONG_TWIST: &str = "strongly twist the sponge";

/// The experiments of the paper the demo runs (`bilat-edge collect/run --task`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum DemoTask {
    /// Unimanual cup stacking on OpenManipulator-X (Table I).
    #[default]
    CupStacking,
    /// Bimanual sponge twisting on ALPHA-α (Table II).
    SpongeTwisting,
}

impl DemoTask {
    /// Name as `bilat-edge --task` takes it.
    pub fn name(self) -> &'static str {
        match self {
            DemoTask::CupStacking => "cup-stacking",
            DemoTask::SpongeTwisting => "sponge-twisting",
        }
    }

    /// The task named `name` (`bilat-edge --task`), if it is one of these.
    pub fn from_name(name: &str) -> Option<Self> {
        <Self as clap::ValueEnum>::value_variants()
            .iter()
            .copied()
            .find(|t| t.name() == name)
    }

    /// The paper's table of its results.
    pub fn table(self) -> &'static str {
        match self {
            DemoTask::CupStacking => "Table I",
            DemoTask::SpongeTwisting => "Table II",
        }
    }

    /// How the demo makes this task's models and runs its trials unless told otherwise: the
    /// recipe measured to work best within what the task allows (see [`Recipe`]).
    pub fn recipe(self) -> Recipe {
        match self {
            // Within the demo's 30 minutes on 2 cores: 3 + 3 demonstrations, two 3000-step
            // trainings per model, real-time trials (ARCHITECTURE.md, "Policy status").
            DemoTask::CupStacking => Recipe {
                demos: 3,
                train_steps: 3000,
                members: 2,
                train_args: &[],
                lockstep: false,
            },
            // The recipe that twists the sponge in every trial (sessions 32–33: every stage
            // 10/10 for two trainings of it, graded ○ and △ — the grip in the paper's bands or
            // just under them): 10 + 10 demonstrations, four 8000-step trainings (two graded
            // △), the operator's waits and pauses cut to 50 ms, noise on the felt grip.
            // Sim-time trials: on 2 cores the 4-member pass answers both edges too seldom in
            // real time (△ there). About 70 minutes of training on 2 cores.
            DemoTask::SpongeTwisting => Recipe {
                demos: 10,
                train_steps: 8000,
                members: 4,
                train_args: &[
                    "--trim-start",
                    "0.05",
                    "--trim-pauses",
                    "0.05",
                    "--gripper-torque-noise",
                    "0.05",
                ],
                lockstep: true,
            },
        }
    }

    /// The demo's default output folder.
    pub fn default_out(self) -> &'static str {
        match self {
            DemoTask::CupStacking => "demo-out",
            DemoTask::SpongeTwisting => "demo-out-sponge",
        }
    }

    /// The soft and the strong instruction.
    pub fn instructions(self) -> [&'static str; 2] {
        match self {
            DemoTask::CupStacking => [SOFT, STRONG],
            DemoTask::SpongeTwisting => [SOFT_TWIST, STRONG_TWIST],
        }
    }
}

/// A task's default demo settings (`demo --help` lists the overrides).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Recipe {
    /// Demonstrations per instruction (`--demos`).
    pub demos: usize,
    /// Training steps per model (`--train-steps`).
    pub train_steps: u64,
    /// Training seeds averaged per model (`train --members`; `--members`).
    pub members: u16,
    /// Further `bilat-brain train` arguments (replaced by any `--train-arg`).
    pub train_args: &'static [&'static str],
    /// Trials in sim time (`--lockstep` / `--real-time`).
    pub lockstep: bool,
}

/// Settings of the demo.
#[derive(Debug, Clone)]
pub struct DemoConfig {
    /// The experiment. Default cup stacking.
    pub task: DemoTask,
    /// Output folder. Default `demo-out`.
    pub out: PathBuf,
    /// Demonstrations per instruction. Default: the task's [`Recipe`].
    pub demos: usize,
    /// Seed of the first soft demonstration; the strong ones follow. Default 0.
    pub demo_seed: u64,
    /// Training steps per model. Default: the recipe's.
    pub train_steps: u64,
    /// Ensemble members per model (`train --members`). Default: the recipe's.
    pub members: u16,
    /// Further arguments for every `bilat-brain train` (e.g. `--beta 1`). Default: the
    /// recipe's.
    pub train_args: Vec<String>,
    /// Encoders to train; empty = `none`, `hashed` and every encoder whose files are here.
    pub encoders: Vec<EncoderKind>,
    /// Trials per instruction and model. Default 5.
    pub trials: usize,
    /// First trial seed. Default 1000.
    pub seed: u64,
    /// Longest trial [s]. Default 20.
    pub max_duration_s: f64,
    /// One edge at a time in the evaluation.
    pub sequential: bool,
    /// Evaluation trials in sim time (`bilat-edge run --lockstep`). Default: the recipe's.
    pub lockstep: bool,
    /// Redo everything instead of reusing complete steps.
    pub fresh: bool,
}

impl DemoConfig {
    /// The demo of `task` by its [`Recipe`], into the task's default folder.
    pub fn for_task(task: DemoTask) -> Self {
        let r = task.recipe();
        Self {
            task,
            out: PathBuf::from(task.default_out()),
            demos: r.demos,
            demo_seed: 0,
            train_steps: r.train_steps,
            members: r.members,
            train_args: r.train_args.iter().map(|a| (*a).to_owned()).collect(),
            encoders: Vec::new(),
            trials: 5,
            seed: 1000,
            max_duration_s: 20.0,
            sequential: false,
            lockstep: r.lockstep,
            fresh: false,
        }
    }
}

impl Default for DemoConfig {
    fn default() -> Self {
        Self::for_task(DemoTask::default())
    }
}

/// What the demo produced.
#[derive(Debug, Clone)]
pub struct DemoOutcome {
    /// The evaluation.
    pub report: Report,
    /// The Rerun recording of one trial, if `bilat-dash` could write it.
    pub rrd: Option<PathBuf>,
    /// Skipped encoders, missing tools, reused steps.
    pub notes: Vec<String>,
    /// Wall time [s].
    pub wall_s: f64,
}

/// Stage announcements with the elapsed time, on stderr.
struct Clock {
    start: Instant,
    stages: usize,
}

impl Clock {
    fn stage(&self, k: usize, what: &str) {
        eprintln!(
            "\n[{}] ({k}/{}) {what}",
            elapsed(self.start.elapsed()),
            self.stages
        );
    }

    fn note(&self, what: &str) {
        eprintln!("[{}]       {what}", elapsed(self.start.elapsed()));
    }

    /// A note that also goes into the outcome's notes.
    fn keep(&self, notes: &mut Vec<String>, what: String) {
        self.note(&what);
        notes.push(what);
    }
}

fn elapsed(d: Duration) -> String {
    let s = d.as_secs();
    format!("{:02}:{:02}:{:02}", s / 3600, (s / 60) % 60, s % 60)
}

/// The encoders the demo trains by default: `none`, `hashed`, then every kind whose files are
/// present; and a note naming the absent ones.
pub fn default_encoders() -> (Vec<EncoderKind>, Option<String>) {
    let mut kinds = vec![EncoderKind::None, EncoderKind::Hashed];
    let mut absent = Vec::new();
    for a in text::available() {
        if a.kind.needs_files() {
            if a.found.is_some() {
                kinds.push(a.kind);
            } else {
                absent.push(a.kind.name());
            }
        }
    }
    let note = (!absent.is_empty()).then(|| {
        format!(
            "skipping encoders without weights here: {} (`bilat-brain encoders` says where they \
             are looked for)",
            absent.join(", ")
        )
    });
    (kinds, note)
}

/// When launched by `cargo run` and a sibling binary is missing, builds the workspace's other
/// binaries with the same cargo and profile (so the README's one command works on a fresh
/// checkout). Does nothing otherwise.
fn build_siblings_if_missing(clock: &Clock, stop: &AtomicBool) -> Result<(), BrainError> {
    let missing: Vec<&str> = ["bilat-edge", "bilat-dash"]
        .into_iter()
        .filter(|n| procs::optional_sibling(n).is_none())
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    let Some(cargo) = std::env::var_os("CARGO") else {
        return Ok(()); // not under cargo: the evaluation names what is missing
    };
    let exe = procs::this_exe()?;
    let profile = exe
        .parent()
        .and_then(Path::file_name)
        .map(|p| p.to_string_lossy().into_owned());
    let mut cmd = Command::new(cargo);
    // All the workspace's binaries, as `cargo build` at the root: `-p` would resolve another
    // feature set and rebuild the heavy dependencies.
    cmd.args(["build", "--workspace", "--bins"]);
    match profile.as_deref() {
        Some("release") => {
            cmd.arg("--release");
        }
        Some("debug") => {}
        _ => return Ok(()),
    }
    clock.note(&format!(
        "{} not built yet: {}",
        missing.join(" and "),
        procs::command_text(&cmd)
    ));
    let mut p = Proc::spawn_inherited("cargo build", &mut cmd)?;
    p.wait(stop, Duration::from_hours(1))
}

/// Runs the demo.
pub fn run(cfg: &DemoConfig, stop: &AtomicBool) -> Result<DemoOutcome, BrainError> {
    if cfg.demos == 0 {
        return Err(BrainError::Config("--demos must be at least 1".into()));
    }
    if cfg.train_steps == 0 {
        return Err(BrainError::Config(
            "--train-steps must be at least 1".into(),
        ));
    }
    let clock = Clock {
        start: Instant::now(),
        stages: 4,
    };
    let mut notes = Vec::new();
    build_siblings_if_missing(&clock, stop)?;
    let edge = procs::sibling("bilat-edge")?;
    let out = &cfg.out;
    let demos = out.join("demos");
    let demos_val = out.join("demos-val");
    let models_root = out.join("models");
    let logs = out.join("logs");
    for d in [&demos, &demos_val, &models_root, &logs] {
        create_dir(d)?;
    }

    // 1. Demonstrations.
    let [soft, strong] = cfg.task.instructions();
    clock.stage(
        1,
        &format!(
            "collecting {n} × {soft:?} and {n} × {strong:?} demonstrations (bilat-edge collect \
             --task {}) into {}, and one more pair to validate on into {}",
            cfg.task.name(),
            demos.display(),
            demos_val.display(),
            n = cfg.demos
        ),
    );
    // Paired demonstrations: the same seeds (cup layouts) for both instructions, so that
    // nothing but the instruction tells a soft demonstration from a strong one. With distinct
    // seeds per instruction, each layout (visible in the images) identifies the instruction
    // and the policy learns the grip from the cup's position instead of the words (measured:
    // identical predicted grip for both instructions on the same observation).
    let demo_seeds = cfg.demo_seed..cfg.demo_seed + cfg.demos as u64;
    let stale = collect_paired(
        &edge,
        &demos,
        demo_seeds.clone(),
        cfg,
        &clock,
        &mut notes,
        stop,
    )?;
    // One more pair, on the next seed, only to validate on: every training layout stays in
    // training (with 3 demonstrations, holding one out would leave the policy 2 layouts).
    let val_seeds = demo_seeds.end..demo_seeds.end + 1;
    let stale_val = collect_paired(&edge, &demos_val, val_seeds, cfg, &clock, &mut notes, stop)?;
    let stale = stale + stale_val;

    // 2. Training.
    let encoders = if cfg.encoders.is_empty() {
        let (kinds, note) = default_encoders();
        if let Some(n) = note {
            clock.keep(&mut notes, n);
        }
        kinds
    } else {
        cfg.encoders.clone()
    };
    clock.stage(
        2,
        &format!(
            "training {} model(s), {} for {} steps each (bilat-brain train --members): {}",
            encoders.len(),
            if cfg.members == 1 {
                "one seed".to_owned()
            } else {
                format!("the mean of {} seeds", cfg.members)
            },
            cfg.train_steps,
            encoders
                .iter()
                .map(|k| match k {
                    EncoderKind::None => "none (Bi-ACT)".to_owned(),
                    other => format!("{other} (Bi-LAT)"),
                })
                .collect::<Vec<_>>()
                .join(", ")
        ),
    );
    let this = procs::this_exe()?;
    // The models train concurrently, one thread each: for the cpu config one thread is faster
    // than two (candle's per-op parallelism costs more than it gains at this size), so on 2
    // cores two single-threaded trainings finish in about the time of one. Their lines
    // (validation, checkpoints) are printed with the encoder's name; full logs beside the
    // checkpoints.
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    let data_id = format!(
        "{}; validation {}",
        fingerprint(&demos),
        fingerprint(&demos_val)
    );
    let mut pending = Vec::new();
    for enc in &encoders {
        let dir = models_root.join(enc.name());
        let mut cmd = Command::new(&this);
        cmd.arg("train")
            .arg("--data")
            .arg(&demos)
            .arg("--val-data")
            .arg(&demos_val)
            .args(["--encoder", enc.name()])
            .arg("--out")
            .arg(&dir)
            .args(["--steps", &cfg.train_steps.to_string()])
            .args(["--members", &cfg.members.to_string()])
            .args(&cfg.train_args);
        // The command without the executable, and the demonstrations it read: what makes the
        // checkpoint.
        let recipe = format!(
            "{}  # data: {data_id}",
            procs::command_text(&cmd)
                .split_once(' ')
                .map(|(_, rest)| rest.to_owned())
                .unwrap_or_default()
        );
        let marker = dir.join("demo-train.txt");
        // Markers written before the data list was recorded hold the command alone: accepted
        // when the command matches and no recording was removed from the demos folder above.
        let command = recipe.split("  # data: ").next().unwrap_or_default();
        let reusable = !cfg.fresh
            && std::fs::read_to_string(&marker)
                .is_ok_and(|m| m.trim() == recipe || (stale == 0 && m.trim() == command))
            && crate::checkpoint::read_meta(&dir).is_ok();
        if reusable {
            let n = format!(
                "reusing {} (trained by the same command; --fresh to redo)",
                dir.display()
            );
            clock.keep(&mut notes, n);
            continue;
        }
        std::fs::remove_file(&marker).ok();
        pending.push((enc.name().to_owned(), cmd, recipe, marker));
    }
    let threads = if pending.len() > 1 { 1 } else { cores };
    let (tx, rx) = std::sync::mpsc::sync_channel::<(usize, String)>(1024);
    let mut waiting: std::collections::VecDeque<_> = pending.into_iter().enumerate().collect();
    let mut running: Vec<(usize, String, Proc, String, PathBuf)> = Vec::new();
    let mut failure = None;
    while failure.is_none() && (!waiting.is_empty() || !running.is_empty()) {
        while running.len() < cores.max(1) {
            let Some((tag, (name, mut cmd, recipe, marker))) = waiting.pop_front() else {
                break;
            };
            create_dir(&models_root)?;
            cmd.arg("--workers").arg(threads.to_string());
            clock.note(&format!("[{name}] {}", procs::command_text(&cmd)));
            let log = models_root.join(format!("train-{name}.log"));
            let p = Proc::spawn_logged(
                &format!("bilat-brain train --encoder {name}"),
                &mut cmd,
                &log,
                Some((tag, tx.clone())),
            )?;
            running.push((tag, name, p, recipe, marker));
        }
        while let Ok((tag, line)) = rx.try_recv() {
            if let Some((_, name, ..)) = running.iter().find(|r| r.0 == tag) {
                clock.note(&format!("[{name}] {line}"));
            }
        }
        if stop.load(std::sync::atomic::Ordering::Relaxed) {
            failure = Some(BrainError::Interrupted);
            break;
        }
        let mut k = 0;
        while k < running.len() {
            if let Some(status) = running[k].2.try_status()? {
                let (_, name, p, recipe, marker) = running.remove(k);
                match p.check(status) {
                    Ok(()) => {
                        std::fs::write(&marker, format!("{recipe}\n")).map_err(|error| {
                            BrainError::Io {
                                path: marker.clone(),
                                error,
                            }
                        })?;
                        clock.note(&format!("[{name}] done"));
                    }
                    Err(e) => failure = Some(e),
                }
            } else {
                k += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    if let Some(e) = failure {
        for (_, _, mut p, ..) in running {
            p.kill();
        }
        return Err(e);
    }

    // 3. Closed-loop evaluation.
    clock.stage(
        3,
        &format!(
            "evaluating in closed loop: {} trial(s) per instruction and model (bilat-brain serve \
             + bilat-edge run, {})",
            cfg.trials,
            if cfg.lockstep {
                "sim time: --lockstep"
            } else {
                "real time"
            }
        ),
    );
    let mut eval = EvalConfig::new(
        encoders
            .iter()
            .map(|k| models_root.join(k.name()))
            .collect(),
        demos.clone(),
        out.join("eval"),
    );
    cfg.task.name().clone_into(&mut eval.task);
    eval.instructions = vec![soft.to_owned(), strong.to_owned()];
    eval.trials = cfg.trials;
    eval.seed = cfg.seed;
    eval.max_duration_s = cfg.max_duration_s;
    eval.sequential = cfg.sequential;
    eval.lockstep = cfg.lockstep.then_some(0.0);
    let report = closed_loop::run(&eval, stop)?;

    // 4. One trial in Rerun.
    clock.stage(
        4,
        "saving one trial as a Rerun recording (bilat-dash replay)",
    );
    let rrd = match procs::optional_sibling("bilat-dash") {
        None => {
            let n = "no replay.rrd: bilat-dash not found next to bilat-brain; build it with \
                     `cargo build --release`"
                .to_owned();
            clock.keep(&mut notes, n);
            None
        }
        Some(dash) => match pick_trial(&report, strong) {
            None => {
                notes.push("no replay.rrd: no trial recording to replay".into());
                None
            }
            Some(file) => {
                let rrd = out.join("replay.rrd");
                let mut cmd = Command::new(dash);
                cmd.arg("replay")
                    .arg(&file)
                    .arg("--save")
                    .arg(&rrd)
                    .arg("--train")
                    .arg(&demos);
                clock.note(&procs::command_text(&cmd));
                let done = Proc::spawn_logged(
                    "bilat-dash replay",
                    &mut cmd,
                    &logs.join("replay.log"),
                    None,
                )
                .and_then(|mut p| p.wait(stop, Duration::from_mins(10)));
                match done {
                    Ok(()) => Some(rrd),
                    Err(BrainError::Interrupted) => return Err(BrainError::Interrupted),
                    Err(e) => {
                        let n = format!("no replay.rrd: {e}");
                        clock.keep(&mut notes, n);
                        None
                    }
                }
            }
        },
    };
    let wall_s = clock.start.elapsed().as_secs_f64();
    clock.note(&format!("demo done in {}", elapsed(clock.start.elapsed())));
    Ok(DemoOutcome {
        report,
        rrd,
        notes,
        wall_s,
    })
}

/// Makes `folder` hold exactly one teleop demonstration of each instruction on every seed of
/// `seeds` (collecting what is missing, reusing the rest unless `--fresh`); removes
/// recordings of another configuration. Returns how many were removed.
fn collect_paired(
    edge: &Path,
    folder: &Path,
    seeds: std::ops::Range<u64>,
    cfg: &DemoConfig,
    clock: &Clock,
    notes: &mut Vec<String>,
    stop: &AtomicBool,
) -> Result<usize, BrainError> {
    let n = seeds.end - seeds.start;
    let found = evaluate::read_folder(folder).unwrap_or_default();
    // Recordings of another configuration (other seeds or --demos) would silently join the
    // training data: the folder is the demo's own, so they go.
    let instructions = cfg.task.instructions();
    let wanted = |r: &evaluate::EpisodeRecord| {
        instructions.contains(&r.instruction.as_str())
            && seeds.contains(&r.seed)
            && r.mode == "teleop"
    };
    let stale: Vec<PathBuf> = found
        .records
        .iter()
        .filter(|r| !wanted(r))
        .map(|r| r.path.clone())
        .chain(found.skipped.iter().map(|(p, _)| p.clone()))
        .collect();
    for p in &stale {
        std::fs::remove_file(p).map_err(|error| BrainError::Io {
            path: p.clone(),
            error,
        })?;
    }
    if !stale.is_empty() {
        let m = format!(
            "removed {} recording(s) of another demo configuration (or unreadable) from {}",
            stale.len(),
            folder.display()
        );
        clock.keep(notes, m);
    }
    let existing: Vec<evaluate::EpisodeRecord> =
        found.records.into_iter().filter(|r| wanted(r)).collect();
    for instruction in instructions {
        let have = seeds
            .clone()
            .filter(|s| {
                existing
                    .iter()
                    .any(|r| r.instruction == instruction && r.seed == *s)
            })
            .count();
        if !cfg.fresh && have as u64 == n {
            let m = format!(
                "reusing the {n} {instruction:?} demonstration(s) in {} (--fresh to redo)",
                folder.display()
            );
            clock.keep(notes, m);
            continue;
        }
        let mut cmd = Command::new(edge);
        cmd.arg("collect")
            .args(["--task", cfg.task.name()])
            .args(["--instruction", instruction])
            .args(["--episodes", &n.to_string()])
            .args(["--seed", &seeds.start.to_string()])
            .arg("--out")
            .arg(folder)
            .args(["--no-zenoh", "--force"]);
        clock.note(&procs::command_text(&cmd));
        Proc::spawn_inherited("bilat-edge collect", &mut cmd)?
            .wait(stop, Duration::from_secs(600 + 120 * n))?;
    }
    Ok(stale.len())
}

/// The `*.mcap` files of `dir` with their sizes, sorted: which demonstrations a model saw.
fn fingerprint(dir: &Path) -> String {
    let mut files: Vec<String> = evaluate::mcap_files(dir)
        .unwrap_or_default()
        .iter()
        .map(|p| {
            let size = std::fs::metadata(p).map_or(0, |m| m.len());
            let name = p
                .file_name()
                .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
            format!("{name}:{size}")
        })
        .collect();
    files.sort();
    files.join(",")
}

/// The trial to replay: of the last Bi-LAT model (the last non-`none` one), a successful
/// trial of the strong instruction if there is one, else any successful trial, else its first.
fn pick_trial(report: &Report, strong: &str) -> Option<PathBuf> {
    let model = report
        .models
        .iter()
        .rev()
        .find(|m| m.label != "none")
        .or_else(|| report.models.last())?;
    let records: Vec<evaluate::EpisodeRecord> = model
        .run_files
        .iter()
        .filter_map(|f| evaluate::read_episode(f).ok())
        .collect();
    records
        .iter()
        .find(|r| r.stages.success && r.instruction == strong)
        .or_else(|| records.iter().find(|r| r.stages.success))
        .map(|r| r.path.clone())
        .or_else(|| model.run_files.first().cloned())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::ValueEnum;

    #[test]
    fn each_task_has_its_own_soft_and_strong_instruction() {
        assert_eq!(DemoTask::default(), DemoTask::CupStacking);
        let tasks = DemoTask::value_variants();
        for t in tasks {
            // The clap value is the name `bilat-edge --task` takes.
            let v = t.to_possible_value().expect("a clap value");
            assert_eq!(v.get_name(), t.name());
            let [soft, strong] = t.instructions();
            assert!(soft.starts_with("softly "), "{soft}");
            assert!(strong.starts_with("strongly "), "{strong}");
            assert_eq!(
                soft.strip_prefix("softly "),
                strong.strip_prefix("strongly ")
            );
        }
        let all: Vec<&str> = tasks.iter().flat_map(|t| t.instructions()).collect();
        let mut unique = all.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), all.len(), "{all:?}");
        assert_eq!(DemoTask::SpongeTwisting.name(), "sponge-twisting");
        for t in tasks {
            assert_eq!(DemoTask::from_name(t.name()), Some(*t));
        }
        assert_eq!(DemoTask::from_name("juggling"), None);
        assert_eq!(DemoTask::SpongeTwisting.table(), "Table II");
        // Every recipe's train arguments are flags with their values, in pairs.
        for t in tasks {
            let r = t.recipe();
            assert!(
                r.demos >= 1 && r.train_steps >= 1 && r.members >= 1,
                "{r:?}"
            );
            assert_eq!(r.train_args.len() % 2, 0, "{r:?}");
            assert!(r.train_args.iter().step_by(2).all(|a| a.starts_with("--")));
            let c = DemoConfig::for_task(*t);
            assert_eq!(
                (c.demos, c.members, c.lockstep),
                (r.demos, r.members, r.lockstep)
            );
            assert_eq!(c.out, PathBuf::from(t.default_out()));
        }
        assert_eq!(
            DemoTask::SpongeTwisting.instructions(),
            ["softly twist the sponge", "strongly twist the sponge"]
        );
    }
}
