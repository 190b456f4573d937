//! Evaluation metrics of DESIGN.md §9 (the paper's Table I): task success by stage and *force
//! accuracy* from grasp-phase gripper samples.
//!
//! Samples: every gripper joint of the follower (Joint5 on the OpenManipulator-X; both
//! `<arm>_joint7` on ALPHA-α, pooled), angle θ \[rad\] and torque τ \[N·m\], of every 1 kHz
//! `/follower/joint_state` message whose stamp lies inside the grasp window `[grasp_start_s,
//! grasp_end_s]` of the episode's final `EpisodeMeta` — the same definition as `bilat-dash
//! histograms` (`dashboards::figures`). The window is what `sim::stages` detected (grip settled
//! → first loss of grip, or the episode's end when the grip was never released); an episode
//! without a grasp contributes no samples.
//!
//! Per instruction, against that instruction's *training* samples (the demonstrations):
//!
//! - **in-band rate**: share of the run samples inside the training 5th–95th percentile band
//!   (inclusive; percentiles with linear interpolation between order statistics, NumPy's
//!   default), separately for θ and τ;
//! - **normalised W1**: exact Wasserstein-1 distance between the run samples and the
//!   instruction's own training samples, divided by the W1 distance between its training
//!   samples and the other instruction's (with more than two instructions: the nearest other
//!   one) — 0 is a perfect match, 1 is as far off as confusing the two instructions;
//! - **grade** of an encoder, over all its instructions: the instructions are ranked by their
//!   *training* median torque (never by their words); ○ when the runs' median torques follow
//!   that order strictly and every instruction is in band ≥ [`IN_BAND_GOOD`] for θ and for τ;
//!   △ when ordered but some in-band rate is lower; × when not separated (runs' medians out of
//!   order, equal, or missing because an instruction's runs never grasped).
//!
//! And per trial, how closely the arm kept to what was demonstrated — the figure to watch while
//! success is still rare, since a trial that fails at the grasp may have followed the
//! demonstrations up to it, or left them in the first second:
//!
//! - **path deviation** \[rad\]: the mean, over the first [`PATH_HORIZON_S`] of the trial at
//!   [`PATH_RATE_HZ`], of the Euclidean distance from the follower's arm pose (every joint but
//!   the grippers) to the nearest pose of any demonstration, any instruction, any time. A
//!   held-out demonstration scores about 0.03 on the cup; the row shows the trials' median.
//!
//! ```
//! use bilat_brain::evaluate::{percentile, wasserstein1};
//! assert_eq!(wasserstein1(&[0.0, 1.0], &[2.0]), Some(1.5));
//! assert!((percentile(&[1.0, 2.0, 3.0, 4.0, 5.0], 0.95) - 4.8).abs() < 1e-12);
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::BrainError;

/// In-band rate at or above which an instruction counts as matched (for ○).
pub const IN_BAND_GOOD: f64 = 0.8;
/// Lower edge of the training band (5th percentile).
pub const BAND_LO: f64 = 0.05;
/// Upper edge of the training band (95th percentile).
pub const BAND_HI: f64 = 0.95;
/// The part of a trial its path deviation covers [s] (cup: wait, reach, approach and the grasp).
pub const PATH_HORIZON_S: f64 = 6.0;
/// Rate at which arm paths are sampled and compared [Hz] (the camera rate).
pub const PATH_RATE_HZ: f64 = 100.0;

// ---------------------------------------------------------------------------------------------
// Statistics on 1-D samples

/// The finite values of `v`, sorted ascending.
fn sorted_finite(v: &[f64]) -> Vec<f64> {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    s.sort_by(f64::total_cmp);
    s
}

/// The `p`-quantile (`0 ≤ p ≤ 1`) of ascending `sorted` samples, interpolating linearly between
/// order statistics at rank `p·(n − 1)` (NumPy's default). NaN when empty.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    let n = sorted.len();
    if n == 0 {
        return f64::NAN;
    }
    let h = p.clamp(0.0, 1.0) * (n - 1) as f64;
    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// Exact Wasserstein-1 distance between the empirical distributions of `a` and `b`:
/// `∫ |F_a(x) − F_b(x)| dx` over the merged sorted samples (each sample weighs 1/n of its
/// own set). Non-finite values are ignored; `None` when either side has no samples.
pub fn wasserstein1(a: &[f64], b: &[f64]) -> Option<f64> {
    let (a, b) = (sorted_finite(a), sorted_finite(b));
    if a.is_empty() || b.is_empty() {
        return None;
    }
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let (mut i, mut j) = (0, 0);
    let mut x_prev = a[0].min(b[0]);
    let mut w = 0.0;
    while i < a.len() || j < b.len() {
        let x = match (a.get(i), b.get(j)) {
            (Some(&p), Some(&q)) => p.min(q),
            (Some(&p), None) => p,
            (None, Some(&q)) => q,
            (None, None) => break,
        };
        // On [x_prev, x) the CDFs are i/na and j/nb.
        w += (i as f64 / na - j as f64 / nb).abs() * (x - x_prev);
        while i < a.len() && a[i] <= x {
            i += 1;
        }
        while j < b.len() && b[j] <= x {
            j += 1;
        }
        x_prev = x;
    }
    Some(w)
}

/// Share of `samples` inside `[lo, hi]`; `None` when there are none.
pub fn in_band_rate(samples: &[f64], lo: f64, hi: f64) -> Option<f64> {
    if samples.is_empty() {
        return None;
    }
    let inside = samples.iter().filter(|&&v| v >= lo && v <= hi).count();
    Some(inside as f64 / samples.len() as f64)
}

/// One value per quantity: gripper angle θ and torque τ.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct PerQuantity<T> {
    /// Gripper angle θ \[rad\].
    pub angle: T,
    /// Gripper torque τ \[N·m\].
    pub torque: T,
}

impl<T> PerQuantity<T> {
    fn map<U>(&self, mut f: impl FnMut(&T) -> U) -> PerQuantity<U> {
        PerQuantity {
            angle: f(&self.angle),
            torque: f(&self.torque),
        }
    }
}

/// Grasp-phase gripper samples of one instruction (any number of episodes).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Samples {
    /// θ \[rad\] and τ \[N·m\], one entry per 1 kHz sample (same length).
    pub values: PerQuantity<Vec<f64>>,
}

impl Samples {
    /// From `(angle, torque)` pairs.
    pub fn from_pairs(pairs: &[(f64, f64)]) -> Self {
        let mut s = Self::default();
        s.extend(pairs);
        s
    }

    /// Appends `(angle, torque)` pairs.
    pub fn extend(&mut self, pairs: &[(f64, f64)]) {
        self.values.angle.extend(pairs.iter().map(|p| p.0));
        self.values.torque.extend(pairs.iter().map(|p| p.1));
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.values.angle.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.values.angle.is_empty()
    }
}

/// Summary of one quantity's distribution.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Spread {
    /// 5th percentile.
    pub p5: f64,
    /// Median.
    pub median: f64,
    /// 95th percentile.
    pub p95: f64,
}

impl Spread {
    /// Of `values` (non-finite ignored); `None` when there are none.
    pub fn of(values: &[f64]) -> Option<Self> {
        let s = sorted_finite(values);
        (!s.is_empty()).then(|| Self {
            p5: percentile(&s, BAND_LO),
            median: percentile(&s, 0.5),
            p95: percentile(&s, BAND_HI),
        })
    }
}

/// An instruction's training distribution.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainStats {
    /// The instruction.
    pub instruction: String,
    /// Demonstrations.
    pub episodes: usize,
    /// Grasp-phase samples.
    pub samples: usize,
    /// Band and median per quantity (`None` when no demonstration grasped).
    pub spread: PerQuantity<Option<Spread>>,
}

impl TrainStats {
    /// Of `samples` from `episodes` demonstrations.
    pub fn new(instruction: &str, episodes: usize, samples: &Samples) -> Self {
        Self {
            instruction: instruction.to_owned(),
            episodes,
            samples: samples.len(),
            spread: samples.values.map(|v| Spread::of(v)),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Scoring

/// `k` of `n` trials.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Count {
    /// Trials that reached it.
    pub k: usize,
    /// Trials.
    pub n: usize,
}

impl std::fmt::Display for Count {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.k, self.n)
    }
}

/// A stage and how many trials reached it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct StageCount {
    /// Stage name (pick, move, place).
    pub stage: String,
    /// Trials that reached it.
    #[serde(flatten)]
    pub count: Count,
}

/// One trial's outcome as recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialStages {
    /// Stage names, in order.
    pub names: Vec<String>,
    /// Whether each was reached.
    pub reached: Vec<bool>,
    /// All stages reached.
    pub success: bool,
}

/// The runs of one instruction under one model.
#[derive(Debug, Clone, PartialEq)]
pub struct InstructionRuns {
    /// The instruction.
    pub instruction: String,
    /// Grasp-phase samples of all its trials.
    pub samples: Samples,
    /// One entry per trial.
    pub trials: Vec<TrialStages>,
    /// Trials that had a grasp window.
    pub trials_with_grasp: usize,
    /// Each trial's [`path_deviation`] against the demonstrations (trials without a
    /// comparable path are left out).
    pub path_deviation: Vec<f64>,
}

/// The grade of an encoder (DESIGN.md §9).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Grade {
    /// ○: ordered, every instruction in band ≥ [`IN_BAND_GOOD`] (θ and τ).
    Matched,
    /// △: ordered, some in-band rate below [`IN_BAND_GOOD`].
    Ordered,
    /// ×: not separated (the runs' median torques do not follow the training order).
    NotSeparated,
}

impl Grade {
    /// ○, △ or ×.
    pub fn symbol(self) -> &'static str {
        match self {
            Grade::Matched => "○",
            Grade::Ordered => "△",
            Grade::NotSeparated => "×",
        }
    }
}

impl Serialize for Grade {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.symbol())
    }
}

/// Table I row: one instruction under one model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Row {
    /// The instruction.
    pub instruction: String,
    /// Trials run.
    pub trials: usize,
    /// Trials reaching each stage.
    pub stages: Vec<StageCount>,
    /// Trials reaching every stage.
    pub success: Count,
    /// Trials with a grasp window (contributing samples).
    pub trials_with_grasp: usize,
    /// Grasp-phase samples of the runs.
    pub samples: usize,
    /// The runs' medians (`None` without samples).
    pub median: PerQuantity<Option<f64>>,
    /// Share of run samples inside the instruction's training 5th–95th percentile band.
    pub in_band: PerQuantity<Option<f64>>,
    /// W1 between the runs and the instruction's training samples \[rad\], \[N·m\].
    pub w1: PerQuantity<Option<f64>>,
    /// `w1` divided by the W1 between this instruction's training samples and the other's
    /// (nearest other, with more than two).
    pub w1_normalised: PerQuantity<Option<f64>>,
    /// Median of the trials' [`path_deviation`] \[rad\].
    pub path_deviation: Option<f64>,
    /// Each trial's path deviation \[rad\].
    pub path_deviation_trials: Vec<f64>,
}

/// Table I rows and grade of one model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelScore {
    /// One row per instruction, in the order given.
    pub rows: Vec<Row>,
    /// Instructions from the lowest to the highest *training* median torque.
    pub training_order: Vec<String>,
    /// Whether the runs' median torques follow `training_order` strictly.
    pub ordered: bool,
    /// ○ / △ / ×; `None` with fewer than two instructions (nothing to separate).
    pub grade: Option<Grade>,
}

/// Instructions ranked by training median torque, lowest first (ties: by text). Instructions
/// without training samples go last.
pub fn training_order(train: &BTreeMap<String, Samples>) -> Vec<String> {
    let mut ranked: Vec<(f64, &String)> = train
        .iter()
        .map(|(k, s)| {
            let m = percentile(&sorted_finite(&s.values.torque), 0.5);
            (if m.is_nan() { f64::INFINITY } else { m }, k)
        })
        .collect();
    ranked.sort_by(|a, b| a.0.total_cmp(&b.0).then_with(|| a.1.cmp(b.1)));
    ranked.into_iter().map(|(_, k)| k.clone()).collect()
}

/// For each instruction of `train`, the W1 distance between its training samples and the
/// nearest other instruction's, per quantity (`None` alone or without samples).
pub fn training_separation(
    train: &BTreeMap<String, Samples>,
) -> BTreeMap<String, PerQuantity<Option<f64>>> {
    let nearest = |me: &str, pick: fn(&Samples) -> &Vec<f64>| {
        train
            .iter()
            .filter(|(k, _)| k.as_str() != me)
            .filter_map(|(_, other)| wasserstein1(pick(&train[me]), pick(other)))
            .min_by(f64::total_cmp)
    };
    train
        .keys()
        .map(|k| {
            (
                k.clone(),
                PerQuantity {
                    angle: nearest(k, |s| &s.values.angle),
                    torque: nearest(k, |s| &s.values.torque),
                },
            )
        })
        .collect()
}

/// Scores one model's runs against the training distributions. `runs` gives the rows' order;
/// an instruction missing from `train` gets no in-band or W1 figures (and cannot grade ○).
pub fn score_model(train: &BTreeMap<String, Samples>, runs: &[InstructionRuns]) -> ModelScore {
    let separation = training_separation(train);
    let empty = Samples::default();
    let rows: Vec<Row> = runs
        .iter()
        .map(|r| {
            let t = train.get(&r.instruction).unwrap_or(&empty);
            let sep = separation.get(&r.instruction).copied().unwrap_or_default();
            let runs_v = &r.samples.values;
            let band = |train_v: &[f64], run_v: &[f64]| {
                let s = sorted_finite(train_v);
                if s.is_empty() {
                    return None;
                }
                in_band_rate(run_v, percentile(&s, BAND_LO), percentile(&s, BAND_HI))
            };
            let in_band = PerQuantity {
                angle: band(&t.values.angle, &runs_v.angle),
                torque: band(&t.values.torque, &runs_v.torque),
            };
            let w1 = PerQuantity {
                angle: wasserstein1(&runs_v.angle, &t.values.angle),
                torque: wasserstein1(&runs_v.torque, &t.values.torque),
            };
            let norm = |w: Option<f64>, d: Option<f64>| match (w, d) {
                (Some(w), Some(d)) if d > 0.0 => Some(w / d),
                _ => None,
            };
            let stage_names = r
                .trials
                .first()
                .map(|t| t.names.clone())
                .unwrap_or_default();
            let stages = stage_names
                .iter()
                .enumerate()
                .map(|(i, name)| StageCount {
                    stage: name.clone(),
                    count: Count {
                        k: r.trials
                            .iter()
                            .filter(|t| t.reached.get(i).copied().unwrap_or(false))
                            .count(),
                        n: r.trials.len(),
                    },
                })
                .collect();
            Row {
                instruction: r.instruction.clone(),
                trials: r.trials.len(),
                stages,
                success: Count {
                    k: r.trials.iter().filter(|t| t.success).count(),
                    n: r.trials.len(),
                },
                trials_with_grasp: r.trials_with_grasp,
                samples: r.samples.len(),
                median: runs_v.map(|v| {
                    let s = sorted_finite(v);
                    (!s.is_empty()).then(|| percentile(&s, 0.5))
                }),
                in_band,
                w1,
                w1_normalised: PerQuantity {
                    angle: norm(w1.angle, sep.angle),
                    torque: norm(w1.torque, sep.torque),
                },
                path_deviation: {
                    let s = sorted_finite(&r.path_deviation);
                    (!s.is_empty()).then(|| percentile(&s, 0.5))
                },
                path_deviation_trials: r.path_deviation.clone(),
            }
        })
        .collect();
    let order: Vec<String> = training_order(train)
        .into_iter()
        .filter(|k| rows.iter().any(|r| &r.instruction == k))
        .collect();
    let medians: Vec<Option<f64>> = order
        .iter()
        .map(|k| {
            rows.iter()
                .find(|r| &r.instruction == k)
                .and_then(|r| r.median.torque)
        })
        .collect();
    let ordered = medians.len() >= 2
        && medians.iter().all(Option::is_some)
        && medians.windows(2).all(|w| match (w[0], w[1]) {
            (Some(a), Some(b)) => b > a,
            _ => false,
        });
    let in_band_ok = rows.iter().all(|r| {
        r.in_band.angle.is_some_and(|v| v >= IN_BAND_GOOD)
            && r.in_band.torque.is_some_and(|v| v >= IN_BAND_GOOD)
    });
    let grade = (rows.len() >= 2 && order.len() >= 2).then_some(if !ordered {
        Grade::NotSeparated
    } else if in_band_ok {
        Grade::Matched
    } else {
        Grade::Ordered
    });
    ModelScore {
        rows,
        training_order: order,
        ordered,
        grade,
    }
}

/// Path deviation of a trial: the mean over its first `horizon` poses of the Euclidean distance
/// to the nearest pose of `reference` (all the demonstrations' poses, pooled). `None` when
/// either is empty or the dimensions differ.
///
/// ```
/// use bilat_brain::evaluate::path_deviation;
/// let reference = vec![vec![0.0, 0.0], vec![1.0, 0.0]];
/// // (0.0 + 0.5 + 0.3) / 3: on the first pose, halfway between, 0.3 off the second.
/// let trial = vec![vec![0.0, 0.0], vec![0.5, 0.0], vec![1.0, 0.3], vec![9.0, 9.0]];
/// let d = path_deviation(&trial, &reference, 3).unwrap();
/// assert!((d - 0.8 / 3.0).abs() < 1e-12);
/// ```
pub fn path_deviation(trial: &[Vec<f64>], reference: &[Vec<f64>], horizon: usize) -> Option<f64> {
    let poses = &trial[..trial.len().min(horizon)];
    let dim = poses.first()?.len();
    if reference.is_empty() || poses.iter().chain(reference).any(|p| p.len() != dim) {
        return None;
    }
    let total: f64 = poses
        .iter()
        .map(|p| {
            reference
                .iter()
                .map(|q| p.iter().zip(q).map(|(a, b)| (a - b) * (a - b)).sum::<f64>())
                .fold(f64::INFINITY, f64::min)
                .sqrt()
        })
        .sum();
    Some(total / poses.len() as f64)
}

// ---------------------------------------------------------------------------------------------
// Reading recordings

/// What evaluation needs from one recording (a demonstration or a trial).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    /// The file.
    pub path: PathBuf,
    /// Its task (`cup-stacking`, `sponge-twisting`).
    pub task: String,
    /// Its instruction.
    pub instruction: String,
    /// "teleop" or "autonomous".
    pub mode: String,
    /// Its seed.
    pub seed: u64,
    /// Stage outcome.
    pub stages: TrialStages,
    /// Whether it had a grasp window.
    pub grasped: bool,
    /// `(angle, torque)` of the follower's gripper joints (all of them, pooled) inside the
    /// grasp window.
    pub grasp: Vec<(f64, f64)>,
    /// The follower's arm pose (every joint but the grippers, in spec order) at
    /// [`PATH_RATE_HZ`] from the episode's start.
    pub arm_path: Vec<Vec<f64>>,
}

/// Reads one recording: its final `EpisodeMeta` and the follower gripper samples inside its
/// grasp window. A file without a finished `EpisodeMeta` (the writer died) is an error.
pub fn read_episode(path: &Path) -> Result<EpisodeRecord, BrainError> {
    // The follower's poses at PATH_RATE_HZ, every joint, collected in the same pass.
    let period_ns = (1e9 / PATH_RATE_HZ) as u64;
    let mut next_ns: Option<u64> = None;
    let mut poses: Vec<Vec<f64>> = Vec::new();
    let (meta, grasp) = bilat_schemas::episode::read_grasp_with(path, |js| {
        let t = js.header.stamp.as_nanos();
        let due = *next_ns.get_or_insert(t);
        if t >= due {
            poses.push(js.position.clone());
            next_ns = Some(due + period_ns);
        }
    })?
    .ok_or_else(|| {
        BrainError::Dataset(format!(
            "{}: no finished episode metadata (/episode/meta): the recording was cut short",
            path.display()
        ))
    })?;
    let grasped = meta.grasp_start_s.is_finite() && meta.grasp_end_s.is_finite();
    let arm_path = arm_joints(path, &meta, poses)?;
    Ok(EpisodeRecord {
        path: path.to_owned(),
        task: meta.task,
        instruction: meta.instruction,
        mode: meta.mode,
        seed: meta.seed,
        stages: TrialStages {
            names: meta.stage_names,
            reached: meta.stage_reached,
            success: meta.success,
        },
        grasped,
        grasp,
        arm_path,
    })
}

/// The arm joints (all but the grippers of the episode's robot spec) of follower `poses`;
/// poses of another length are left out.
fn arm_joints(
    path: &Path,
    meta: &bilat_schemas::msg::EpisodeMeta,
    poses: Vec<Vec<f64>>,
) -> Result<Vec<Vec<f64>>, BrainError> {
    let spec: bilat_schemas::robot::RobotSpec = serde_json::from_str(&meta.robot_spec_json)
        .map_err(|e| {
            BrainError::Dataset(format!(
                "{}: its robot spec is not valid: {e}",
                path.display()
            ))
        })?;
    let grippers = spec.gripper_indices();
    Ok(poses
        .into_iter()
        .filter(|p| p.len() == spec.dof())
        .map(|p| {
            p.into_iter()
                .enumerate()
                .filter(|(i, _)| !grippers.contains(i))
                .map(|(_, v)| v)
                .collect()
        })
        .collect())
}

/// The `*.mcap` files of `dir` (sorted), or `dir` itself when it is a file; an error when
/// there are none.
pub fn mcap_files(dir: &Path) -> Result<Vec<PathBuf>, BrainError> {
    let files = bilat_schemas::episode::mcap_files(dir).map_err(|error| BrainError::Io {
        path: dir.to_owned(),
        error,
    })?;
    if files.is_empty() {
        return Err(BrainError::Dataset(format!(
            "{}: no .mcap recordings",
            dir.display()
        )));
    }
    Ok(files)
}

/// The recordings of a folder.
#[derive(Debug, Clone, Default)]
pub struct Folder {
    /// The readable ones, in file-name order.
    pub records: Vec<EpisodeRecord>,
    /// The others, with why.
    pub skipped: Vec<(PathBuf, String)>,
}

/// Every recording of `dir` that can be read, and the ones that cannot (with why). A missing
/// folder or one without `*.mcap` files is an error.
pub fn read_folder(dir: &Path) -> Result<Folder, BrainError> {
    let mut out = Folder::default();
    for f in mcap_files(dir)? {
        match read_episode(&f) {
            Ok(r) => out.records.push(r),
            Err(e) => out.skipped.push((f, e.to_string())),
        }
    }
    Ok(out)
}

/// Grasp samples per instruction, with the episode count.
pub fn samples_by_instruction(records: &[EpisodeRecord]) -> BTreeMap<String, (usize, Samples)> {
    let mut out: BTreeMap<String, (usize, Samples)> = BTreeMap::new();
    for r in records {
        let e = out.entry(r.instruction.clone()).or_default();
        e.0 += 1;
        e.1.extend(&r.grasp);
    }
    out
}

/// Every arm pose of `records` (the demonstrations), pooled: the reference of
/// [`path_deviation`].
pub fn reference_poses(records: &[EpisodeRecord]) -> Vec<Vec<f64>> {
    records
        .iter()
        .flat_map(|r| r.arm_path.iter().cloned())
        .collect()
}

/// The runs of `instruction` among `records`, for [`score_model`], with their path deviation
/// from `reference` ([`reference_poses`] of the demonstrations).
pub fn runs_of(
    records: &[EpisodeRecord],
    instruction: &str,
    reference: &[Vec<f64>],
) -> InstructionRuns {
    let mine: Vec<&EpisodeRecord> = records
        .iter()
        .filter(|r| r.instruction == instruction)
        .collect();
    let mut samples = Samples::default();
    for r in &mine {
        samples.extend(&r.grasp);
    }
    InstructionRuns {
        instruction: instruction.to_owned(),
        samples,
        trials: mine.iter().map(|r| r.stages.clone()).collect(),
        trials_with_grasp: mine.iter().filter(|r| r.grasped).count(),
        path_deviation: mine
            .iter()
            .filter_map(|r| {
                path_deviation(
                    &r.arm_path,
                    reference,
                    (PATH_HORIZON_S * PATH_RATE_HZ).round() as usize,
                )
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn w1_matches_hand_calculations() {
        // F_a − F_b: ½ on [0,1), 1 on [1,2) → 0.5 + 1.
        assert_eq!(wasserstein1(&[0.0, 1.0], &[2.0]), Some(1.5));
        // Unequal sizes: |F_a − F_b| = ⅓, ⅙, ⅙, ⅓ on four intervals of width ½ → ½.
        let w = wasserstein1(&[0.0, 1.0, 2.0], &[0.5, 1.5]).expect("w1");
        assert!(close(w, 0.5), "{w}");
        // Symmetric, order of input irrelevant, zero against itself.
        assert_eq!(
            wasserstein1(&[2.0], &[1.0, 0.0]),
            wasserstein1(&[0.0, 1.0], &[2.0])
        );
        assert_eq!(wasserstein1(&[3.0, 1.0, 2.0], &[1.0, 2.0, 3.0]), Some(0.0));
        // A shift by c costs c.
        let a = [0.1, 0.4, 0.4, 0.9];
        let b: Vec<f64> = a.iter().map(|x| x + 0.25).collect();
        assert!(close(wasserstein1(&a, &b).expect("w1"), 0.25));
        // Equal sizes: mean |a_(i) − b_(i)| of the sorted samples: (1 + 1 + 4)/3.
        let w = wasserstein1(&[0.0, 2.0, 4.0], &[1.0, 3.0, 8.0]).expect("w1");
        assert!(close(w, 2.0), "{w}");
        // Duplicates: half the mass at 0, half at 1 vs all at 1 → ½.
        assert!(close(
            wasserstein1(&[0.0, 0.0, 1.0, 1.0], &[1.0]).expect("w1"),
            0.5
        ));
        assert_eq!(wasserstein1(&[], &[1.0]), None);
        assert_eq!(wasserstein1(&[f64::NAN], &[1.0]), None);
    }

    /// W1 the other way: `∫₀¹ |Q_a(u) − Q_b(u)| du` with the step quantile functions, summed
    /// over the intervals between the breakpoints `i/n_a` and `j/n_b`.
    fn w1_by_quantiles(a: &[f64], b: &[f64]) -> f64 {
        let (a, b) = (sorted_finite(a), sorted_finite(b));
        let mut u: Vec<f64> = (0..=a.len())
            .map(|i| i as f64 / a.len() as f64)
            .chain((0..=b.len()).map(|j| j as f64 / b.len() as f64))
            .collect();
        u.sort_by(f64::total_cmp);
        u.dedup();
        u.windows(2)
            .map(|w| {
                let m = 0.5 * (w[0] + w[1]);
                let qa = a[((m * a.len() as f64) as usize).min(a.len() - 1)];
                let qb = b[((m * b.len() as f64) as usize).min(b.len() - 1)];
                (qa - qb).abs() * (w[1] - w[0])
            })
            .sum()
    }

    proptest! {
        #[test]
        fn w1_agrees_with_the_quantile_form(
            a in proptest::collection::vec(-5.0..5.0f64, 1..40),
            b in proptest::collection::vec(-5.0..5.0f64, 1..40),
        ) {
            let w = wasserstein1(&a, &b).expect("w1");
            prop_assert!((w - w1_by_quantiles(&a, &b)).abs() < 1e-9, "{} vs {}", w, w1_by_quantiles(&a, &b));
            prop_assert!((w - wasserstein1(&b, &a).expect("w1")).abs() < 1e-12);
            prop_assert!(w >= 0.0);
        }
    }

    #[test]
    fn percentiles_interpolate_like_numpy() {
        let s = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert!(close(percentile(&s, 0.05), 1.2));
        assert!(close(percentile(&s, 0.5), 3.0));
        assert!(close(percentile(&s, 0.95), 4.8));
        assert!(close(percentile(&[7.0], 0.95), 7.0));
        assert!(percentile(&[], 0.5).is_nan());
        assert!(close(percentile(&[1.0, 2.0], 0.5), 1.5));
    }

    #[test]
    fn in_band_counts_the_closed_band() {
        assert_eq!(in_band_rate(&[1.0, 2.0, 3.0, 4.0], 2.0, 3.0), Some(0.5));
        assert_eq!(in_band_rate(&[], 0.0, 1.0), None);
    }

    fn trial(reached: [bool; 3]) -> TrialStages {
        TrialStages {
            names: vec!["pick".into(), "move".into(), "place".into()],
            reached: reached.to_vec(),
            success: reached.iter().all(|&r| r),
        }
    }

    /// Training: soft θ 2.50..2.59, τ 0.020..0.029; strong θ 2.70..2.79, τ 0.170..0.179
    /// (10 evenly spaced samples each: band = values 1 … 9 ± interpolation).
    fn training() -> BTreeMap<String, Samples> {
        let ramp = |a0: f64, t0: f64| {
            Samples::from_pairs(
                &(0..10)
                    .map(|i| (a0 + 0.01 * i as f64, t0 + 0.001 * i as f64))
                    .collect::<Vec<_>>(),
            )
        };
        // Named so that the words sort opposite to the force: order must come from the data.
        let mut m = BTreeMap::new();
        m.insert("a strong grip".to_owned(), ramp(2.70, 0.170));
        m.insert("b soft grip".to_owned(), ramp(2.50, 0.020));
        m
    }

    fn runs(instruction: &str, pairs: &[(f64, f64)], trials: Vec<TrialStages>) -> InstructionRuns {
        InstructionRuns {
            path_deviation: Vec::new(),
            instruction: instruction.into(),
            samples: Samples::from_pairs(pairs),
            trials_with_grasp: if pairs.is_empty() { 0 } else { trials.len() },
            trials,
        }
    }

    #[test]
    fn training_order_and_separation_come_from_the_data() {
        let t = training();
        assert_eq!(training_order(&t), vec!["b soft grip", "a strong grip"]);
        let sep = training_separation(&t);
        assert!(close(sep["b soft grip"].angle.expect("w1"), 0.2));
        assert!(close(sep["a strong grip"].torque.expect("w1"), 0.15));
    }

    #[test]
    fn replaying_the_training_data_grades_matched() {
        let t = training();
        let pairs = |k: &str| -> Vec<(f64, f64)> {
            t[k].values
                .angle
                .iter()
                .zip(&t[k].values.torque)
                .map(|(a, b)| (*a, *b))
                .collect()
        };
        let s = score_model(
            &t,
            &[
                runs(
                    "b soft grip",
                    &pairs("b soft grip"),
                    vec![trial([true, true, true]), trial([true, false, false])],
                ),
                runs(
                    "a strong grip",
                    &pairs("a strong grip"),
                    vec![trial([true, true, false]), trial([false, false, false])],
                ),
            ],
        );
        assert!(s.ordered);
        assert_eq!(s.grade, Some(Grade::Matched));
        let soft = &s.rows[0];
        // Band [p5, p95] = [2.5045, 2.5855]: samples 1 … 8 inside (0 and 9 outside) → 0.8.
        assert!(close(soft.in_band.angle.expect("band"), 0.8));
        assert!(close(soft.in_band.torque.expect("band"), 0.8));
        assert_eq!(soft.w1.angle, Some(0.0));
        assert_eq!(soft.w1_normalised.torque, Some(0.0));
        assert_eq!(soft.success, Count { k: 1, n: 2 });
        let strong = &s.rows[1];
        let counts: Vec<String> = strong.stages.iter().map(|c| c.count.to_string()).collect();
        assert_eq!(counts, vec!["1/2", "1/2", "0/2"]);
        assert_eq!(strong.stages[0].stage, "pick");
    }

    #[test]
    fn grades_follow_band_and_order() {
        let t = training();
        let trials = || vec![trial([true, true, true])];
        // Ordered but the soft runs squeeze at the top of their band and beyond: △.
        let s = score_model(
            &t,
            &[
                runs("b soft grip", &[(2.58, 0.028), (2.62, 0.05)], trials()),
                runs("a strong grip", &[(2.75, 0.175), (2.76, 0.176)], trials()),
            ],
        );
        assert_eq!(s.rows[0].in_band.angle, Some(0.5));
        assert_eq!(s.rows[1].in_band.torque, Some(1.0));
        assert_eq!(s.grade, Some(Grade::Ordered));
        // W1 of the strong runs: torques {0.175, 0.176} vs 0.170 … 0.179, hand-checked below;
        // normalised by the 0.15 N·m between the two training sets.
        let w = s.rows[1].w1.torque.expect("w1");
        // |F_run − F_train| per 0.001 step from 0.170: .1 .2 .3 .4 .5 (to 0.175), .1 (to
        // 0.176), then .3 .2 .1 → 2.2 × 0.001.
        assert!(close(w, 0.0022), "{w}");
        assert!(close(
            s.rows[1].w1_normalised.torque.expect("norm"),
            0.0022 / 0.15
        ));
        // Both squeeze the same: ×, even though each is in band for something.
        let s = score_model(
            &t,
            &[
                runs("b soft grip", &[(2.75, 0.175)], trials()),
                runs("a strong grip", &[(2.75, 0.175)], trials()),
            ],
        );
        assert!(!s.ordered);
        assert_eq!(s.grade, Some(Grade::NotSeparated));
        // Reversed: ×.
        let s = score_model(
            &t,
            &[
                runs("b soft grip", &[(2.75, 0.175)], trials()),
                runs("a strong grip", &[(2.55, 0.025)], trials()),
            ],
        );
        assert_eq!(s.grade, Some(Grade::NotSeparated));
        // One instruction never grasped: no samples, no figures, ×.
        let s = score_model(
            &t,
            &[
                runs("b soft grip", &[], vec![trial([false, false, false])]),
                runs("a strong grip", &[(2.75, 0.175)], trials()),
            ],
        );
        assert_eq!(s.rows[0].in_band.angle, None);
        assert_eq!(s.rows[0].w1.torque, None);
        assert_eq!(s.rows[0].stages[0].count, Count { k: 0, n: 1 });
        assert_eq!(s.grade, Some(Grade::NotSeparated));
        // A single instruction cannot be graded.
        let s = score_model(&t, &[runs("b soft grip", &[(2.55, 0.025)], trials())]);
        assert_eq!(s.grade, None);
    }

    #[test]
    fn grade_serialises_as_its_symbol() {
        assert_eq!(
            serde_json::to_string(&Grade::Matched).expect("json"),
            "\"○\""
        );
        let c = StageCount {
            stage: "pick".into(),
            count: Count { k: 2, n: 5 },
        };
        assert_eq!(
            serde_json::to_value(&c).expect("json"),
            serde_json::json!({"stage": "pick", "k": 2, "n": 5})
        );
    }
}
