//! `bilat-brain evaluate`: closed-loop evaluation of checkpoints (the paper's Table I).
//!
//! For each model: `bilat-brain serve` (this executable) on a loopback Zenoh endpoint of its own,
//! then one `bilat-edge run` per instruction against it (concurrently by default, distinct robot
//! ids: the server batches them), each running N trials with fresh seeds; the trial MCAPs are
//! scored with [`crate::evaluate`] against the training demonstrations, histogram figures are
//! drawn by `bilat-dash histograms`, and everything lands in the output folder:
//!
//! ```text
//! <out>/report.json
//! <out>/<label>/runs/run-*.mcap       one per trial
//! <out>/<label>/figures/gripper_{angle,torque}.png, histograms.json, histograms.rrd
//! <out>/<label>/trials.jsonl         each trial as `bilat-edge run --json` reported it
//! <out>/<label>/logs/{serve,edge-<i>,histograms}.log
//! ```
//!
//! Seeds: instruction `i` (in the order given) runs trials `seed + i·N … seed + i·N + N − 1`;
//! every model sees the same seeds; a seed used by a demonstration is refused.
//!
//! Children are [`Proc`] guards: an error, a panic or Ctrl-C kills them.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, sync_channel};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::BrainError;
use crate::checkpoint::{self, CheckpointMeta};
use crate::evaluate::{self, ModelScore, PerQuantity, Samples, TrainStats, read_folder};
use crate::procs::{self, Proc, create_dir, free_loopback_endpoint};
use crate::text::EncoderKind;

/// How long `serve` may take to load its model and encoder.
const SERVE_READY_S: f64 = 300.0;
/// How long each edge waits for the brain before a trial.
const EDGE_WAIT_BRAIN_S: f64 = 120.0;
/// Wall seconds a real-time trial may take per simulated second before the evaluation gives
/// it up as hung (it runs at about 1×).
const REALTIME_WALL_PER_SIM_S: f64 = 4.0;
/// The same for a lockstep trial, which runs as fast as the model answers: on a busy machine
/// (an ensemble, a training beside it) measured over 4×; bounded only against a hang.
const LOCKSTEP_WALL_PER_SIM_S: f64 = 30.0;

/// What to evaluate and how.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// Task of `bilat-edge run --task`; empty (the default) = the task the training data was
    /// recorded for.
    pub task: String,
    /// Checkpoint folders.
    pub models: Vec<PathBuf>,
    /// Demonstrations (folder of `*.mcap`): the training distributions.
    pub train_data: PathBuf,
    /// Instructions; empty = every instruction of the training data.
    pub instructions: Vec<String>,
    /// Trials per instruction and model. Default 5.
    pub trials: usize,
    /// First trial seed. Default 1000.
    pub seed: u64,
    /// Output folder.
    pub out: PathBuf,
    /// Longest trial [s]. Default 20.
    pub max_duration_s: f64,
    /// One `bilat-edge run` at a time instead of one per instruction at once.
    pub sequential: bool,
    /// Trials in sim time (`bilat-edge run --lockstep`): each edge waits for the answer to
    /// every observation, so outcomes do not depend on the machine's load; the value is the
    /// sim-time latency of every chunk (`--lockstep-latency-ms`, 0 = from the next tick) [ms].
    /// Default `None` (real time).
    pub lockstep: Option<f64>,
    /// Extra arguments for every `bilat-edge run` (e.g. `--ensemble-m -0.1`).
    pub edge_args: Vec<String>,
    /// Run nothing: score the trials already in `<out>/<label>/runs`.
    pub rescore: bool,
}

impl EvalConfig {
    /// Defaults for these models, demonstrations and output folder.
    pub fn new(models: Vec<PathBuf>, train_data: PathBuf, out: PathBuf) -> Self {
        Self {
            task: String::new(),
            models,
            train_data,
            instructions: Vec::new(),
            trials: 5,
            seed: 1000,
            out,
            max_duration_s: 20.0,
            sequential: false,
            lockstep: None,
            edge_args: Vec::new(),
            rescore: false,
        }
    }

    /// Checks the settings.
    pub fn validate(&self) -> Result<(), BrainError> {
        let bad = |m: &str| Err(BrainError::Config(m.to_owned()));
        if self.models.is_empty() {
            return bad(
                "no models to evaluate (--models DIR[,DIR…] or --encoders with --models-root)",
            );
        }
        if self.trials == 0 {
            return bad("--trials must be at least 1");
        }
        if !(self.max_duration_s.is_finite() && self.max_duration_s > 0.0) {
            return bad("--max-duration-s must be > 0");
        }
        if let Some(ms) = self.lockstep
            && !(ms.is_finite() && ms >= 0.0)
        {
            return bad("--lockstep-latency-ms must be ≥ 0");
        }
        if self.instructions.iter().any(|i| i.trim().is_empty()) {
            return bad("an instruction is empty");
        }
        Ok(())
    }
}

/// The checkpoint folder of each encoder under `root` (`root/<encoder>`), in the order given.
pub fn models_under(root: &Path, encoders: &[EncoderKind]) -> Vec<PathBuf> {
    encoders.iter().map(|k| root.join(k.name())).collect()
}

/// The short label of a checkpoint's encoder: the encoder kind (`hashed-ngram-256` → `hashed`,
/// `bert:sentence-transformers/…` → `bert`).
pub fn encoder_label(encoder_name: &str) -> String {
    let head = encoder_name
        .split([':', '-'])
        .next()
        .filter(|s| !s.is_empty())
        .unwrap_or(encoder_name);
    sanitize(head)
}

/// `[A-Za-z0-9_-]` only (robot ids and folder names).
fn sanitize(s: &str) -> String {
    let t: String = s
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '-'
            }
        })
        .collect();
    if t.is_empty() { "model".into() } else { t }
}

/// A model to evaluate.
#[derive(Debug, Clone)]
pub struct ModelInfo {
    /// Label in the table and folder name under the output folder.
    pub label: String,
    /// Checkpoint folder.
    pub dir: PathBuf,
    /// Its metadata.
    pub meta: CheckpointMeta,
    /// Models averaged (an ensemble's members; 1 for one checkpoint).
    pub members: usize,
}

/// Reads every checkpoint's metadata and labels it by its encoder (the folder name is added
/// when two share an encoder).
pub fn resolve_models(dirs: &[PathBuf]) -> Result<Vec<ModelInfo>, BrainError> {
    let mut out: Vec<ModelInfo> = Vec::new();
    for dir in dirs {
        if !dir.is_dir() {
            return Err(BrainError::Checkpoint(format!(
                "model folder {} does not exist (train one with `bilat-brain train --out {}`)",
                dir.display(),
                dir.display()
            )));
        }
        let meta = checkpoint::read_meta(dir)?;
        out.push(ModelInfo {
            label: encoder_label(&meta.encoder.name),
            dir: dir.clone(),
            meta,
            members: checkpoint::member_dirs(dir)?.len(),
        });
    }
    let labels: Vec<String> = out.iter().map(|m| m.label.clone()).collect();
    for (i, m) in out.iter_mut().enumerate() {
        if labels.iter().filter(|l| **l == labels[i]).count() > 1 {
            let folder = m
                .dir
                .file_name()
                .map_or_else(|| i.to_string(), |f| f.to_string_lossy().into_owned());
            m.label = sanitize(&format!("{}-{folder}", labels[i]));
        }
    }
    Ok(out)
}

/// Everything `bilat-brain evaluate` found (`report.json`).
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Task.
    pub task: String,
    /// Trials per instruction and model.
    pub trials: usize,
    /// The demonstrations.
    pub train_data: PathBuf,
    /// Demonstrations that could not be read (file, why).
    pub train_skipped: Vec<(PathBuf, String)>,
    /// Training distribution of each instruction evaluated.
    pub train: Vec<TrainStats>,
    /// Per instruction: W1 between its training samples and the nearest other instruction's
    /// (the normaliser of `w1_normalised`).
    pub training_separation: BTreeMap<String, PerQuantity<Option<f64>>>,
    /// Instructions from the lowest to the highest training median torque.
    pub training_order: Vec<String>,
    /// Trial seeds per instruction.
    pub seeds: BTreeMap<String, Vec<u64>>,
    /// Whether existing runs were scored without running anything.
    pub rescored: bool,
    /// One entry per model.
    pub models: Vec<ModelReport>,
    /// Wall time of the evaluation [s].
    pub wall_s: f64,
}

/// One model's results.
#[derive(Debug, Clone, Serialize)]
pub struct ModelReport {
    /// Label (the encoder).
    pub label: String,
    /// Checkpoint folder.
    pub model: PathBuf,
    /// Encoder identity name.
    pub encoder: String,
    /// Optimiser steps of the checkpoint (an ensemble's first member's).
    pub step: u64,
    /// Models averaged (`train --members`).
    pub members: usize,
    /// Instructions the model saw in training.
    pub trained_instructions: Vec<String>,
    /// Trial MCAPs scored.
    pub run_files: Vec<PathBuf>,
    /// Runs that could not be read (file, why).
    pub runs_skipped: Vec<(PathBuf, String)>,
    /// PNG figures (empty when `bilat-dash` is missing or failed; see `notes`).
    pub figures: Vec<PathBuf>,
    /// Anything worth knowing (missing figures, missing trials, unseen instructions, a
    /// machine that could not keep real time).
    pub notes: Vec<String>,
    /// Share of the trials' 1 kHz control ticks that started late (from the edges' reports).
    pub late_tick_share: Option<f64>,
    /// Each trial as `bilat-edge run --json` reported it (+ `instruction`); also in
    /// `<out>/<label>/trials.jsonl`, which `--rescore` reads back.
    pub edge_trials: Vec<serde_json::Value>,
    /// Rows and grade.
    #[serde(flatten)]
    pub score: ModelScore,
}

/// Progress on stderr: a bar when stderr is a terminal, plain lines otherwise.
struct Ui {
    bar: ProgressBar,
}

impl Ui {
    fn new(total: u64) -> Self {
        let bar = ProgressBar::new(total);
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} trials  {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.enable_steady_tick(Duration::from_millis(250));
        Self { bar }
    }

    fn line(&self, s: &str) {
        if self.bar.is_hidden() {
            eprintln!("{s}");
        } else {
            self.bar.println(s);
        }
    }

    fn msg(&self, s: String) {
        self.bar.set_message(s);
    }
}

impl Drop for Ui {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}

/// Runs the evaluation (see the module docs) and writes `<out>/report.json`. `stop` (Ctrl-C)
/// kills the children and returns [`BrainError::Interrupted`].
pub fn run(cfg: &EvalConfig, stop: &AtomicBool) -> Result<Report, BrainError> {
    let started = Instant::now();
    cfg.validate()?;
    let models = resolve_models(&cfg.models)?;
    let edge = if cfg.rescore {
        None
    } else {
        Some(procs::sibling("bilat-edge")?)
    };
    let dash = procs::optional_sibling("bilat-dash");

    // Training distributions.
    if !cfg.train_data.exists() {
        return Err(BrainError::Dataset(format!(
            "training data {} does not exist (collect demonstrations with `bilat-edge collect \
             --out {}`)",
            cfg.train_data.display(),
            cfg.train_data.display()
        )));
    }
    let evaluate::Folder {
        records: train_records,
        skipped: train_skipped,
    } = read_folder(&cfg.train_data)?;
    if train_records.is_empty() {
        return Err(BrainError::Dataset(format!(
            "{}: none of the recordings is usable ({})",
            cfg.train_data.display(),
            train_skipped
                .iter()
                .map(|(p, why)| format!("{}: {why}", p.display()))
                .collect::<Vec<_>>()
                .join("; ")
        )));
    }
    let cfg = &EvalConfig {
        task: resolve_task(&cfg.task, &cfg.train_data, &train_records)?,
        ..cfg.clone()
    };
    let by_instruction = evaluate::samples_by_instruction(&train_records);
    let reference = evaluate::reference_poses(&train_records);
    let instructions: Vec<String> = if cfg.instructions.is_empty() {
        by_instruction.keys().cloned().collect()
    } else {
        cfg.instructions.clone()
    };
    for i in &instructions {
        if !by_instruction.contains_key(i) {
            return Err(BrainError::Dataset(format!(
                "no demonstration of {i:?} in {} (it has: {})",
                cfg.train_data.display(),
                by_instruction
                    .keys()
                    .map(|k| format!("{k:?}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
    }
    let train: BTreeMap<String, Samples> = instructions
        .iter()
        .map(|i| (i.clone(), by_instruction[i].1.clone()))
        .collect();
    let train_stats: Vec<TrainStats> = instructions
        .iter()
        .map(|i| TrainStats::new(i, by_instruction[i].0, &by_instruction[i].1))
        .collect();
    for s in &train_stats {
        if s.samples == 0 {
            return Err(BrainError::Dataset(format!(
                "the demonstrations of {:?} in {} never grasped (no grasp window): no training \
                 distribution to compare with",
                s.instruction,
                cfg.train_data.display()
            )));
        }
    }

    // Seeds.
    let seeds: BTreeMap<String, Vec<u64>> = instructions
        .iter()
        .enumerate()
        .map(|(i, instr)| {
            let first = cfg.seed + (i * cfg.trials) as u64;
            (instr.clone(), (first..first + cfg.trials as u64).collect())
        })
        .collect();
    if !cfg.rescore {
        let demo_seeds: std::collections::BTreeSet<u64> =
            train_records.iter().map(|r| r.seed).collect();
        let clash: Vec<u64> = seeds
            .values()
            .flatten()
            .filter(|s| demo_seeds.contains(s))
            .copied()
            .collect();
        if !clash.is_empty() {
            return Err(BrainError::Config(format!(
                "trial seeds {clash:?} were used by demonstrations in {}: choose another --seed \
                 (trials need fresh seeds; this evaluation uses {}…{})",
                cfg.train_data.display(),
                cfg.seed,
                cfg.seed + (instructions.len() * cfg.trials) as u64 - 1
            )));
        }
    }

    create_dir(&cfg.out)?;
    let total = (models.len() * instructions.len() * cfg.trials) as u64;
    let ui = Ui::new(if cfg.rescore { 0 } else { total });
    ui.line(&format!(
        "{} {} model(s) [{}] on {} instruction(s){}; training data {} ({} demonstrations); \
         output {}",
        if cfg.rescore {
            "rescoring the runs of"
        } else {
            "evaluating"
        },
        models.len(),
        models
            .iter()
            .map(|m| m.label.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        instructions.len(),
        if cfg.rescore {
            String::new()
        } else {
            format!(", {} trial(s) each", cfg.trials)
        },
        cfg.train_data.display(),
        train_records.len(),
        cfg.out.display()
    ));
    let mut reports = Vec::new();
    let mut run_seeds: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    for model in &models {
        let dir = cfg.out.join(&model.label);
        let runs_dir = dir.join("runs");
        let logs = dir.join("logs");
        create_dir(&runs_dir)?;
        create_dir(&logs)?;
        let mut notes = Vec::new();
        let trials_file = dir.join("trials.jsonl");
        let edge_trials = if let Some(edge) = &edge {
            clear_runs(&runs_dir)?;
            std::fs::remove_file(&trials_file).ok();
            let t = run_model(
                cfg,
                model,
                &instructions,
                &seeds,
                edge,
                &runs_dir,
                &logs,
                &ui,
                stop,
            )?;
            let text = t.iter().fold(String::new(), |mut acc, v| {
                let _ = writeln!(acc, "{v}");
                acc
            });
            std::fs::write(&trials_file, text).map_err(|error| BrainError::Io {
                path: trials_file.clone(),
                error,
            })?;
            t
        } else {
            std::fs::read_to_string(&trials_file)
                .map(|t| {
                    t.lines()
                        .filter_map(|l| serde_json::from_str(l).ok())
                        .collect()
                })
                .unwrap_or_default()
        };
        let late_ticks = late_tick_share(&edge_trials);
        if let Some(ms) = cfg.lockstep {
            notes.push(format!(
                "trials ran in lockstep (sim time): each observation waited for its answer, \
                 applied {ms} ms after it; these outcomes are not real-time ones"
            ));
        }
        if !cfg.edge_args.is_empty() {
            notes.push(format!("bilat-edge run with {}", cfg.edge_args.join(" ")));
        }
        if let Some(l) = late_ticks.filter(|l| *l > LATE_TICKS_WARN) {
            let n = format!(
                "{:.0} % of the control ticks started late: this machine did not keep real time \
                 (trials run at wall-clock pace), so the results may be pessimistic; \
                 --sequential runs one edge at a time",
                100.0 * l
            );
            ui.line(&format!("warning: {}: {n}", model.label));
            notes.push(n);
        }
        let evaluate::Folder {
            records,
            skipped: runs_skipped,
        } = match read_folder(&runs_dir) {
            Ok(r) => r,
            Err(e) if cfg.rescore => {
                return Err(BrainError::Dataset(format!(
                    "--rescore: no runs of {} to score in {} ({e})",
                    model.label,
                    runs_dir.display()
                )));
            }
            Err(e) => return Err(e),
        };
        for r in &records {
            run_seeds
                .entry(r.instruction.clone())
                .or_default()
                .push(r.seed);
        }
        let rows: Vec<evaluate::InstructionRuns> = instructions
            .iter()
            .map(|i| evaluate::runs_of(&records, i, &reference))
            .collect();
        for r in &rows {
            if !cfg.rescore && r.trials.len() != cfg.trials {
                notes.push(format!(
                    "{:?}: {} of {} trial recordings readable",
                    r.instruction,
                    r.trials.len(),
                    cfg.trials
                ));
            }
            if !model.meta.instructions.contains(&r.instruction) {
                notes.push(format!(
                    "{:?} was not among the model's training instructions",
                    r.instruction
                ));
            }
        }
        let score = evaluate::score_model(&train, &rows);
        let figures = if let Some(dash) = &dash {
            ui.msg(format!("{}: drawing histograms (bilat-dash)", model.label));
            match draw_histograms(dash, &cfg.train_data, &runs_dir, &dir, &logs, stop) {
                Ok(f) => f,
                Err(BrainError::Interrupted) => return Err(BrainError::Interrupted),
                Err(e) => {
                    let n = format!("no histogram figures: {e}");
                    ui.line(&format!("warning: {}: {n}", model.label));
                    notes.push(n);
                    Vec::new()
                }
            }
        } else {
            let n = format!(
                "no histogram figures: bilat-dash not found next to bilat-brain ({}); build it \
                 with `cargo build --release`",
                procs::sibling_path("bilat-dash")
                    .map(|p| p.display().to_string())
                    .unwrap_or_default()
            );
            ui.line(&format!("warning: {n}"));
            notes.push(n);
            Vec::new()
        };
        reports.push(ModelReport {
            label: model.label.clone(),
            model: model.dir.clone(),
            encoder: model.meta.encoder.name.clone(),
            step: model.meta.step,
            members: model.members,
            trained_instructions: model.meta.instructions.clone(),
            run_files: records.iter().map(|r| r.path.clone()).collect(),
            runs_skipped,
            figures,
            notes,
            late_tick_share: late_ticks,
            edge_trials,
            score,
        });
    }
    drop(ui);
    let (trials, seeds) = if cfg.rescore {
        // What the scored runs used, not what a run would have.
        let mut found = run_seeds;
        for v in found.values_mut() {
            v.sort_unstable();
            v.dedup();
        }
        let most = reports
            .iter()
            .flat_map(|m| m.score.rows.iter().map(|r| r.trials))
            .max()
            .unwrap_or(0);
        (most, found)
    } else {
        (cfg.trials, seeds)
    };
    let report = Report {
        task: cfg.task.clone(),
        trials,
        train_data: cfg.train_data.clone(),
        train_skipped,
        train: train_stats,
        training_separation: evaluate::training_separation(&train),
        training_order: evaluate::training_order(&train),
        seeds,
        rescored: cfg.rescore,
        models: reports,
        wall_s: started.elapsed().as_secs_f64(),
    };
    let path = cfg.out.join("report.json");
    let text = serde_json::to_string_pretty(&report)
        .map_err(|e| BrainError::Config(format!("cannot serialise the report: {e}")))?;
    std::fs::write(&path, text).map_err(|error| BrainError::Io { path, error })?;
    Ok(report)
}

/// The task to run: `requested`, or when empty the one task of the training recordings; an
/// error when they were recorded for another task (a model of one robot cannot drive the
/// other) or for several.
fn resolve_task(
    requested: &str,
    train_data: &Path,
    records: &[evaluate::EpisodeRecord],
) -> Result<String, BrainError> {
    let mut tasks: Vec<&str> = records.iter().map(|r| r.task.as_str()).collect();
    tasks.sort_unstable();
    tasks.dedup();
    match (requested, tasks.as_slice()) {
        ("", [one]) => Ok((*one).to_owned()),
        ("", _) => Err(BrainError::Config(format!(
            "the training data {} holds recordings of several tasks ({}): pass --task",
            train_data.display(),
            tasks.join(", ")
        ))),
        (want, [one]) if want == *one => Ok(want.to_owned()),
        (want, _) => Err(BrainError::Config(format!(
            "--task {want}, but the training data {} was recorded for {}: pass --task {} (or \
             the demonstrations of {want})",
            train_data.display(),
            tasks.join(", "),
            tasks.first().copied().unwrap_or("?")
        ))),
    }
}

/// Removes the `*.mcap` of an earlier evaluation from a runs folder of ours.
fn clear_runs(dir: &Path) -> Result<(), BrainError> {
    let entries = std::fs::read_dir(dir).map_err(|error| BrainError::Io {
        path: dir.to_owned(),
        error,
    })?;
    for e in entries.filter_map(Result::ok) {
        let p = e.path();
        if p.extension().is_some_and(|x| x == "mcap") {
            std::fs::remove_file(&p).map_err(|error| BrainError::Io { path: p, error })?;
        }
    }
    Ok(())
}

/// Waits for `serve`'s "serving …" line.
fn wait_ready(
    serve: &mut Proc,
    lines: &Receiver<(usize, String)>,
    stop: &AtomicBool,
) -> Result<(), BrainError> {
    let deadline = Instant::now() + Duration::from_secs_f64(SERVE_READY_S);
    loop {
        match lines.recv_timeout(Duration::from_millis(100)) {
            Ok((_, l)) if l.starts_with("serving ") => return Ok(()),
            Ok(_) | Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => {}
        }
        if let Some(s) = serve.try_status()? {
            serve.check(s)?;
            return Err(BrainError::Process(format!(
                "{} exited before it was ready{}",
                serve.name(),
                serve.log_tail(20)
            )));
        }
        if stop.load(Ordering::Relaxed) {
            return Err(BrainError::Interrupted);
        }
        if Instant::now() >= deadline {
            return Err(BrainError::Process(format!(
                "{} was not ready within {SERVE_READY_S:.0} s{}",
                serve.name(),
                serve.log_tail(20)
            )));
        }
    }
}

/// serve + the edge runs of one model; returns the edges' `--json` trial lines.
#[allow(clippy::too_many_arguments)]
fn run_model(
    cfg: &EvalConfig,
    model: &ModelInfo,
    instructions: &[String],
    seeds: &BTreeMap<String, Vec<u64>>,
    edge: &Path,
    runs_dir: &Path,
    logs: &Path,
    ui: &Ui,
    stop: &AtomicBool,
) -> Result<Vec<serde_json::Value>, BrainError> {
    let pid = std::process::id();
    let label = &model.label;
    let robots: Vec<String> = (0..instructions.len())
        .map(|i| format!("ev{pid}-{label}-{i}"))
        .collect();
    let endpoint = free_loopback_endpoint()?;
    ui.msg(format!("{label}: starting bilat-brain serve on {endpoint}"));
    let (tx, rx) = sync_channel(64);
    let mut serve = Proc::spawn_logged(
        &format!("bilat-brain serve ({label})"),
        Command::new(procs::this_exe()?)
            .arg("serve")
            .arg("--model")
            .arg(&model.dir)
            .args(["--robots", &robots.join(",")])
            .args(["--brain-id", &format!("eval{pid}-{label}")])
            .args(["--listen", &endpoint])
            .args(["--stats-every", "10"]),
        &logs.join("serve.log"),
        Some((usize::MAX, tx)),
    )?;
    wait_ready(&mut serve, &rx, stop)?;
    drop(rx);
    ui.line(&format!(
        "{label}: serving {}{} on {endpoint}; running {} × {} trial(s){}",
        model.dir.display(),
        if model.members > 1 {
            format!(" (the mean of {} members)", model.members)
        } else {
            String::new()
        },
        instructions.len(),
        cfg.trials,
        if cfg.sequential {
            " one instruction at a time"
        } else {
            " (instructions in parallel)"
        }
    ));

    let (tx, rx) = sync_channel::<(usize, String)>(1024);
    let spawn_edge = |i: usize| -> Result<Proc, BrainError> {
        let instr = &instructions[i];
        let mut cmd = Command::new(edge);
        cmd.arg("run")
            .args(["--task", &cfg.task])
            .args(["--instruction", instr])
            .args(["--robot-id", &robots[i]])
            .args(["--trials", &cfg.trials.to_string()])
            .args(["--seed", &seeds[instr][0].to_string()])
            .arg("--out")
            .arg(runs_dir)
            .args(["--max-duration-s", &cfg.max_duration_s.to_string()])
            .args(["--wait-brain-s", &EDGE_WAIT_BRAIN_S.to_string()])
            .args(["--connect", &endpoint])
            .args(["--json", "--force"]);
        if let Some(ms) = cfg.lockstep {
            cmd.arg("--lockstep")
                .args(["--lockstep-latency-ms", &ms.to_string()]);
        }
        cmd.args(&cfg.edge_args);
        Proc::spawn_logged(
            &format!("bilat-edge run ({label}, {instr:?})"),
            &mut cmd,
            &logs.join(format!("edge-{i}.log")),
            Some((i, tx.clone())),
        )
    };
    let wall_per_sim_s = if cfg.lockstep.is_some() {
        LOCKSTEP_WALL_PER_SIM_S
    } else {
        REALTIME_WALL_PER_SIM_S
    };
    let per_edge_s =
        EDGE_WAIT_BRAIN_S + cfg.trials as f64 * (wall_per_sim_s * cfg.max_duration_s + 30.0) + 60.0;
    let parallel = if cfg.sequential {
        1
    } else {
        instructions.len()
    };
    let waves = instructions.len().div_ceil(parallel);
    let deadline = Instant::now() + Duration::from_secs_f64(per_edge_s * waves as f64);
    let mut pending: std::collections::VecDeque<usize> = (0..instructions.len()).collect();
    let mut running: Vec<Proc> = Vec::new();
    let mut done = 0usize;
    let mut seen = vec![0usize; instructions.len()];
    let mut trials: Vec<serde_json::Value> = Vec::new();
    let mut on_line = |i: usize, line: &str| {
        if let Some((summary, mut v)) = trial_line(line) {
            seen[i] += 1;
            ui.bar.inc(1);
            ui.line(&format!(
                "{label}  {:<28} trial {}/{}  {summary}",
                instructions[i], seen[i], cfg.trials
            ));
            if let Some(o) = v.as_object_mut() {
                o.insert("instruction".into(), instructions[i].clone().into());
            }
            trials.push(v);
        }
    };
    loop {
        while running.len() < parallel {
            let Some(i) = pending.pop_front() else { break };
            running.push(spawn_edge(i)?);
        }
        ui.msg(format!(
            "{label}: {} edge(s) running, {done}/{} finished",
            running.len(),
            instructions.len()
        ));
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok((i, line)) => {
                on_line(i, &line);
                continue;
            }
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => {}
        }
        let mut k = 0;
        while k < running.len() {
            if let Some(s) = running[k].try_status()? {
                running[k].check(s)?;
                running.swap_remove(k);
                done += 1;
            } else {
                k += 1;
            }
        }
        if running.is_empty() && pending.is_empty() {
            break;
        }
        if let Some(s) = serve.try_status()? {
            serve.check(s)?;
            return Err(BrainError::Process(format!(
                "{} stopped during the trials{}",
                serve.name(),
                serve.log_tail(20)
            )));
        }
        if stop.load(Ordering::Relaxed) {
            return Err(BrainError::Interrupted);
        }
        if Instant::now() >= deadline {
            let names: Vec<&str> = running.iter().map(Proc::name).collect();
            return Err(BrainError::Process(format!(
                "the trials of {label} did not finish in time ({}); logs in {} (is the \
                 machine busy? fewer trials at once: --sequential)",
                names.join(", "),
                logs.display()
            )));
        }
    }
    // Lines still queued (the reader threads are joined: all are in the channel).
    while let Ok((i, line)) = rx.try_recv() {
        on_line(i, &line);
    }
    serve.kill();
    Ok(trials)
}

/// A short summary of one `bilat-edge run --json` trial line, and the line parsed; `None` for
/// other lines.
fn trial_line(line: &str) -> Option<(String, serde_json::Value)> {
    let v: serde_json::Value = serde_json::from_str(line.trim()).ok()?;
    let seed = v.get("seed")?.as_u64()?;
    let stages = v.get("stages")?.as_array()?;
    // The edge names its task's stages (`stage_names`); older lines were the cup's.
    let names: Vec<&str> = match v.get("stage_names").and_then(serde_json::Value::as_array) {
        Some(n) => n.iter().filter_map(serde_json::Value::as_str).collect(),
        None => vec!["pick", "move", "place"],
    };
    let st: Vec<String> = stages
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let n = names.get(k).copied().unwrap_or("stage");
            match s.as_f64() {
                Some(t) => format!("{n} ✓ {t:.1}s"),
                None => format!("{n} ✗"),
            }
        })
        .collect();
    let hold = v.get("hold_s").and_then(serde_json::Value::as_f64);
    let summary = format!(
        "seed {seed}  {}{}",
        st.join("  "),
        hold.map(|h| format!("  (hold {h:.2} s)"))
            .unwrap_or_default()
    );
    Some((summary, v))
}

/// Share of control ticks that started late over `trials` (`bilat-edge run --json` lines:
/// `late_ticks` of `duration_s` at 1 kHz); `None` without data.
pub fn late_tick_share(trials: &[serde_json::Value]) -> Option<f64> {
    let (mut late, mut ticks) = (0.0, 0.0);
    for t in trials {
        if let (Some(l), Some(d)) = (
            t.get("late_ticks").and_then(serde_json::Value::as_f64),
            t.get("duration_s").and_then(serde_json::Value::as_f64),
        ) {
            late += l;
            ticks += d * 1000.0;
        }
    }
    (ticks > 0.0).then(|| late / ticks)
}

/// A late-tick share above which the report warns that the machine could not keep real time.
pub const LATE_TICKS_WARN: f64 = 0.05;

/// `bilat-dash histograms --train … --runs … --out <dir>/figures`; returns the PNGs.
fn draw_histograms(
    dash: &Path,
    train: &Path,
    runs: &Path,
    dir: &Path,
    logs: &Path,
    stop: &AtomicBool,
) -> Result<Vec<PathBuf>, BrainError> {
    let figures = dir.join("figures");
    let mut p = Proc::spawn_logged(
        "bilat-dash histograms",
        Command::new(dash)
            .arg("histograms")
            .arg("--train")
            .arg(train)
            .arg("--runs")
            .arg(runs)
            .arg("--out")
            .arg(&figures),
        &logs.join("histograms.log"),
        None,
    )?;
    p.wait(stop, Duration::from_mins(5))?;
    let pngs: Vec<PathBuf> = ["gripper_angle.png", "gripper_torque.png"]
        .iter()
        .map(|f| figures.join(f))
        .filter(|p| p.is_file())
        .collect();
    if pngs.is_empty() {
        return Err(BrainError::Process(format!(
            "bilat-dash histograms wrote no PNG into {}{}",
            figures.display(),
            p.log_tail(10)
        )));
    }
    Ok(pngs)
}

// ---------------------------------------------------------------------------------------------
// The printed table

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "–".to_owned(), |v| format!("{v:.digits$}"))
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let seeds: Vec<String> = self
            .seeds
            .iter()
            .map(|(i, s)| match (s.first(), s.last()) {
                (Some(a), Some(b)) if a != b => format!("{i:?} {a}–{b}"),
                (Some(a), _) => format!("{i:?} {a}"),
                _ => format!("{i:?} –"),
            })
            .collect();
        let table = crate::demo::DemoTask::from_name(&self.task)
            .map_or("Table I", crate::demo::DemoTask::table);
        writeln!(
            f,
            "{table} — {}: {} trial(s) per instruction and encoder{}",
            self.task,
            self.trials,
            if self.rescored {
                " (rescored from existing runs)".to_owned()
            } else {
                format!("; seeds {}", seeds.join(", "))
            }
        )?;
        writeln!(f, "training data {}:", self.train_data.display())?;
        for t in &self.train {
            let s = |q: Option<crate::evaluate::Spread>, unit: &str, d: usize| match q {
                Some(s) => format!(
                    "{:.d$}–{:.d$} {unit} (median {:.d$})",
                    s.p5, s.p95, s.median
                ),
                None => "–".to_owned(),
            };
            writeln!(
                f,
                "  {:<28} {} demos, band θ {}, τ {}",
                format!("{:?}", t.instruction),
                t.episodes,
                s(t.spread.angle, "rad", 3),
                s(t.spread.torque, "N·m", 3)
            )?;
        }
        let seps: Vec<String> = self
            .training_separation
            .iter()
            .map(|(i, s)| {
                format!(
                    "{i:?}: θ {} rad, τ {} N·m",
                    opt(s.angle, 3),
                    opt(s.torque, 3)
                )
            })
            .collect();
        writeln!(
            f,
            "W1 to the nearest other instruction's training samples (the normaliser W1ₜ): {}",
            seps.join("; ")
        )?;
        writeln!(f)?;
        let stage_names: Vec<String> = self
            .models
            .iter()
            .flat_map(|m| m.score.rows.iter())
            .find(|r| !r.stages.is_empty())
            .map_or_else(
                || vec!["pick".into(), "move".into(), "place".into()],
                |r| r.stages.iter().map(|s| s.stage.clone()).collect(),
            );
        let wl = self
            .models
            .iter()
            .map(|m| m.label.chars().count())
            .chain(std::iter::once(7))
            .max()
            .unwrap_or(7);
        let wi = self
            .models
            .iter()
            .flat_map(|m| m.score.rows.iter())
            .map(|r| r.instruction.chars().count())
            .chain(std::iter::once(11))
            .max()
            .unwrap_or(11);
        let ws = stage_names
            .iter()
            .map(|s| s.chars().count())
            .chain(self.models.iter().flat_map(|m| {
                m.score
                    .rows
                    .iter()
                    .flat_map(|r| r.stages.iter().map(|s| s.count.to_string().len()))
            }))
            .max()
            .unwrap_or(5)
            .max(5);
        let mut head = format!("{:<wl$}  {:<wi$}", "encoder", "instruction");
        for s in &stage_names {
            let _ = write!(head, "  {s:<ws$}");
        }
        head.push_str(
            "  path dev  in-band θ  in-band τ  W1/W1ₜ θ  W1/W1ₜ τ  median τ [N·m]  grasps  grade",
        );
        writeln!(f, "{head}")?;
        writeln!(f, "{}", "─".repeat(head.chars().count()))?;
        for m in &self.models {
            for (k, r) in m.score.rows.iter().enumerate() {
                let mut line = format!(
                    "{:<wl$}  {:<wi$}",
                    if k == 0 { m.label.as_str() } else { "" },
                    r.instruction
                );
                for (j, _) in stage_names.iter().enumerate() {
                    let c = r
                        .stages
                        .get(j)
                        .map_or_else(|| format!("0/{}", r.trials), |s| s.count.to_string());
                    let _ = write!(line, "  {c:<ws$}");
                }
                let _ = write!(
                    line,
                    "  {:<8}  {:<9}  {:<9}  {:<8}  {:<8}  {:<14}  {:<6}  {}",
                    opt(r.path_deviation, 2),
                    opt(r.in_band.angle, 2),
                    opt(r.in_band.torque, 2),
                    opt(r.w1_normalised.angle, 2),
                    opt(r.w1_normalised.torque, 2),
                    opt(r.median.torque, 3),
                    format!("{}/{}", r.trials_with_grasp, r.trials),
                    if k == 0 {
                        m.score.grade.map_or("–", crate::evaluate::Grade::symbol)
                    } else {
                        ""
                    }
                );
                writeln!(f, "{}", line.trim_end())?;
            }
        }
        writeln!(f)?;
        writeln!(
            f,
            "○ every instruction in band ≥ {:.1} (θ and τ) and the runs' median torques ordered \
             like the training medians ({}); △ ordered, in band < {:.1}; × not separated; \
             path dev: the trials' median of the mean distance [rad] of the arm's pose from the \
             nearest demonstrated one over the first {:.0} s",
            evaluate::IN_BAND_GOOD,
            self.training_order
                .iter()
                .map(|s| format!("{s:?}"))
                .collect::<Vec<_>>()
                .join(" < "),
            evaluate::IN_BAND_GOOD,
            evaluate::PATH_HORIZON_S
        )?;
        for m in &self.models {
            for n in &m.notes {
                writeln!(f, "note ({}): {n}", m.label)?;
            }
            if !m.figures.is_empty() {
                writeln!(
                    f,
                    "figures ({}): {}",
                    m.label,
                    m.figures
                        .iter()
                        .map(|p| p.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                )?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_task_comes_from_the_training_data_and_must_match_it() {
        let record = |task: &str| evaluate::EpisodeRecord {
            path: PathBuf::from(format!("{task}.mcap")),
            task: task.to_owned(),
            instruction: "softly twist the sponge".into(),
            mode: "teleop".into(),
            seed: 0,
            stages: evaluate::TrialStages {
                names: vec!["grab".into()],
                reached: vec![true],
                success: true,
            },
            grasped: true,
            grasp: Vec::new(),
            arm_path: Vec::new(),
        };
        let data = Path::new("data/sponge");
        let sponge = [record("sponge-twisting"), record("sponge-twisting")];
        assert_eq!(
            resolve_task("", data, &sponge).expect("inferred"),
            "sponge-twisting"
        );
        assert_eq!(
            resolve_task("sponge-twisting", data, &sponge).expect("matches"),
            "sponge-twisting"
        );
        let e = resolve_task("cup-stacking", data, &sponge)
            .expect_err("another robot")
            .to_string();
        assert!(
            e.contains("data/sponge") && e.contains("--task sponge-twisting"),
            "{e}"
        );
        let mixed = [record("sponge-twisting"), record("cup-stacking")];
        let e = resolve_task("", data, &mixed)
            .expect_err("mixed")
            .to_string();
        assert!(e.contains("several tasks"), "{e}");
    }

    #[test]
    fn labels_come_from_the_encoder_identity() {
        assert_eq!(encoder_label("hashed-ngram-256"), "hashed");
        assert_eq!(encoder_label("none"), "none");
        assert_eq!(
            encoder_label("bert:sentence-transformers/all-MiniLM-L6-v2"),
            "bert"
        );
        assert_eq!(
            encoder_label("siglip:google/siglip-base-patch16-224"),
            "siglip"
        );
        assert_eq!(sanitize("a b/c"), "a-b-c");
    }

    #[test]
    fn trial_lines_are_summarised() {
        let l = r#"{"seed":1003,"stages":[7.5,null,null],"success":false,"hold_s":0.25}"#;
        assert_eq!(
            trial_line(l).map(|t| t.0).as_deref(),
            Some("seed 1003  pick ✓ 7.5s  move ✗  place ✗  (hold 0.25 s)")
        );
        assert_eq!(trial_line("3/5 trials stacked the cup"), None);
        let sponge = r#"{"seed":4,"stages":[4.6,7.9,null],"stage_names":["grab","lift","twist"]}"#;
        assert_eq!(
            trial_line(sponge).map(|t| t.0).as_deref(),
            Some("seed 4  grab ✓ 4.6s  lift ✓ 7.9s  twist ✗")
        );
        let t = [
            serde_json::json!({"late_ticks": 10, "duration_s": 2.0}),
            serde_json::json!({"late_ticks": 50, "duration_s": 4.0}),
        ];
        assert!((late_tick_share(&t).expect("share") - 0.01).abs() < 1e-12);
        assert_eq!(late_tick_share(&[]), None);
    }

    #[test]
    fn a_missing_model_folder_is_a_clear_error() {
        let e = resolve_models(&[PathBuf::from("/nonexistent/model")])
            .expect_err("missing")
            .to_string();
        assert!(
            e.contains("/nonexistent/model") && e.contains("does not exist"),
            "{e}"
        );
    }
}
