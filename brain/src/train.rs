//! Training: AdamW on the masked L1 + β·KL loss, validation on held-out episodes with the
//! inference path (z = 0), periodic checkpoints, resume, clean stop.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::BrainError;
use crate::act::rng::standard_normal;
use crate::act::{Act, ActConfig, Batch};
use crate::checkpoint::{self, CheckpointMeta, FORMAT_VERSION};
use crate::dataset::{Dataset, Sample};
use crate::text::EmbeddingCache;

/// Training loop settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Optimiser steps. Default 600.
    pub steps: u64,
    /// Validate every this many steps. Default 100.
    pub eval_every: u64,
    /// Write a checkpoint every this many steps. Default 200.
    pub checkpoint_every: u64,
    /// Validation samples per evaluation (a fixed, evenly spaced subset). Default 128.
    pub eval_samples: usize,
    /// Seed of the initial weights ([`crate::act::rng::seeded_var_builder`]), the batches and
    /// the training noise (dropout, the CVAE's sampling). Default 0.
    pub seed: u64,
    /// Resume from the checkpoint in the output folder, if there is one. Default false.
    pub resume: bool,
    /// torchvision/timm ResNet-18 safetensors file to initialise the `ResNet18` backbone of a
    /// fresh model from. Default none (trained from scratch).
    pub backbone_weights: Option<std::path::PathBuf>,
    /// Share of each batch drawn from the grip transitions
    /// ([`Dataset::grip_transitions`]: the chunk changes the gripper torque by more than
    /// 0.01 N·m) instead of uniformly; 0 = uniform. Default 0.5: these few per cent of the
    /// data are the only samples where the instruction decides the target (afterwards the
    /// follower's torque shows the grip). Measured (2 + 2 paired demonstrations, 3000 steps,
    /// relative actions): at 0 the predicted onset grip was the same for both instructions
    /// (0.0126 / 0.0126 N·m), at 0.5 it separated (0.0134 / 0.0349), with end-of-chunk angle
    /// errors 0.009–0.033 rad instead of 0.013–0.040.
    pub transition_fraction: f64,
    /// Draw the grip transitions of takeover episodes ([`bilat_schemas::msg::MODE_TAKEOVER`])
    /// too. Default false: they are sampled uniformly with the rest. A takeover starts where
    /// the operator closes on what the policy left, so transitions are a larger share of it
    /// than of a whole demonstration; oversampled with the rest, 19 takeovers gave 22 k of
    /// a training's 57 k samples beside 20 demonstrations (session 29), and the policy closed
    /// the gripper in the air.
    pub oversample_takeovers: bool,
    /// Share of each batch drawn from the motion onsets ([`Dataset::motion_onsets`]: the
    /// follower arm at rest, the chunk moving it by more than [`ONSET_MOVE_RAD`]), on top of
    /// the grip transitions; 0 = none. The end of a pause is otherwise a few samples among
    /// many identical-looking "stay" ones (measured on a training demonstration: observations
    /// 0.1–0.5 s before the lift predicted no lift at all, the first one after the arm began
    /// to move predicted it fully), so in closed loop the arm holds the gripped cup forever.
    pub onset_fraction: f64,
    /// Standard deviation (normalised units) of Gaussian noise added to the follower
    /// *velocities* of each training observation; the targets stay those of the true state.
    /// With relative actions a policy can otherwise learn "keep the current speed" (the
    /// copycat shortcut), which in closed loop never starts a motion from rest and runs away
    /// once moving. 0 = none.
    pub velocity_noise: f32,
    /// The same for the follower *torques*: the force a policy reads back from its own
    /// follower can otherwise carry itself (predict the torque it observes, plus a little),
    /// so the grip force drifts; with noise the force level has to come from the
    /// instruction and the phase of the task. 0 = none.
    pub torque_noise: f32,
    /// Standard deviation [rad] of Gaussian noise added to the follower *angles* of each
    /// training observation, the relative targets re-measured from the noisy angles
    /// ([`crate::dataset::Sample::shift_state`]): the policy learns the way back to the
    /// demonstrated leader from near the demonstrations, so a small bias in its relative
    /// targets no longer integrates into a drift in closed loop. 0 = none. Measured on the cup
    /// (session 9; with absolute velocities and grippers and velocity noise 0.5): 0.03 made
    /// joints 2–3 follow the demonstrations' reach; nothing was picked with or without it.
    pub angle_noise_rad: f32,
    /// Noise on the *grippers'* observed angles only [rad, σ], their relative targets
    /// re-measured as with [`TrainConfig::angle_noise_rad`]; the arm joints untouched. 0 = none.
    pub gripper_angle_noise_rad: f32,
    /// Noise on the *grippers'* observed torques only [N·m, σ], the targets unchanged. During
    /// a hold the demonstrations' next grip torque equals the observed one, so a policy can
    /// learn "keep the force you feel" (any gain below 1 in closed loop then lets the grip
    /// decay); with a reading this noisy the best prediction shrinks towards the instruction's
    /// own force level, which is then where the closed loop settles. 0 = none.
    pub gripper_torque_noise_nm: f32,
    /// Random-shift image augmentation: each training image is translated by up to this many
    /// pixels in x and y (uniform, per camera and sample), the uncovered border filled by
    /// repeating the edge ([`Sample::shift_images`]), so the policy cannot key on exact pixel
    /// positions of three cup layouts. Validation and serving see the images as recorded.
    /// 0 = none.
    pub image_shift_px: u32,
    /// How the learning rate changes over the `steps` of a training run.
    pub lr_schedule: LrSchedule,
    /// Data-parallel workers: each batch is split into this many parts, each forward and
    /// backward pass on its own thread, the gradients added (see `act::parallel`). Default
    /// 1; the CLI's default is the core count.
    pub workers: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 600,
            eval_every: 100,
            checkpoint_every: 200,
            eval_samples: 128,
            seed: 0,
            resume: false,
            backbone_weights: None,
            transition_fraction: 0.5,
            oversample_takeovers: false,
            onset_fraction: 0.0,
            velocity_noise: 0.0,
            torque_noise: 0.0,
            angle_noise_rad: 0.0,
            gripper_angle_noise_rad: 0.0,
            gripper_torque_noise_nm: 0.0,
            image_shift_px: 0,
            lr_schedule: LrSchedule::default(),
            workers: 1,
        }
    }
}

/// The learning rate over a run, as a multiple of the config's `lr`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    /// The config's rate at every step (the default until session 10).
    Constant,
    /// A linear warm-up over the first 2 % of the steps (at most 200), then a cosine decay to
    /// zero at the last step: the late small steps average out the noise of batch-8
    /// gradients. Measured on the cup (session 10, relative actions, 3000 steps): at a
    /// constant rate the prediction at rest was biased by +0.015 rad on joint2, which
    /// integrates in closed loop (the arm drifted 0.15 rad before the reach, the open gripper
    /// shut); with the decay it was 0.002 rad.
    #[default]
    Cosine,
}

impl LrSchedule {
    /// The factor at 0-based `step` of a run of `steps`.
    pub fn factor(self, step: u64, steps: u64) -> f64 {
        match self {
            Self::Constant => 1.0,
            Self::Cosine => {
                let steps = steps.max(1) as f64;
                let warmup = (0.02 * steps).clamp(1.0, 200.0);
                let s = step as f64;
                if s < warmup {
                    (s + 1.0) / warmup
                } else {
                    let p = ((s - warmup) / (steps - warmup).max(1.0)).clamp(0.0, 1.0);
                    0.5 * (1.0 + (std::f64::consts::PI * p).cos())
                }
            }
        }
    }
}

/// Adds N(0, σ²) to the values of a normalised state (Box–Muller).
fn perturb(values: &mut [f32], sigma: f32, rng: &mut impl rand::Rng) {
    if sigma <= 0.0 {
        return;
    }
    for v in values {
        *v += sigma * standard_normal(rng) as f32;
    }
}

/// The training-time observation noise of `cfg` on one sample of a robot with `dof` joints
/// (`grippers` their indices): velocity and torque noise on every joint (normalised units,
/// targets unchanged), angle noise on every joint and gripper angle noise on the grippers
/// (relative targets re-measured, [`Sample::shift_state`]), gripper torque noise [N·m] on the
/// grippers' torques.
fn add_training_noise(
    s: &mut Sample,
    cfg: &TrainConfig,
    norm: &crate::dataset::Normalization,
    dof: usize,
    grippers: &[usize],
    rng: &mut ChaCha8Rng,
) {
    for (first, sigma) in [(dof, cfg.velocity_noise), (2 * dof, cfg.torque_noise)] {
        if sigma > 0.0 {
            let mut noise = vec![0.0; dof];
            perturb(&mut noise, sigma, rng);
            s.add_observed_noise(first, &noise);
        }
    }
    if cfg.angle_noise_rad > 0.0 {
        for i in 0..dof {
            let e = cfg.angle_noise_rad * standard_normal(rng) as f32;
            s.shift_state(norm, i, e);
        }
    }
    for &g in grippers {
        if cfg.gripper_angle_noise_rad > 0.0 {
            let e = cfg.gripper_angle_noise_rad * standard_normal(rng) as f32;
            s.shift_state(norm, g, e);
        }
        if cfg.gripper_torque_noise_nm > 0.0 {
            let i = 2 * dof + g;
            let e = cfg.gripper_torque_noise_nm * standard_normal(rng) as f32;
            s.add_observed_noise(i, &[e / norm.state_std[i]]);
        }
    }
}

/// Shifts every camera image of `s` by a uniform random (dx, dy) in ±`max_px` pixels
/// ([`TrainConfig::image_shift_px`]); images are `h × w`.
fn add_image_shift(s: &mut Sample, h: usize, w: usize, max_px: u32, rng: &mut ChaCha8Rng) {
    use rand::Rng;
    if max_px == 0 || s.images.is_empty() {
        return;
    }
    let m = max_px as i32;
    let cameras = s.images.len() / (3 * h * w);
    let shifts: Vec<(i32, i32)> = (0..cameras)
        .map(|_| (rng.random_range(-m..=m), rng.random_range(-m..=m)))
        .collect();
    s.shift_images(h, w, &shifts);
}

/// What one step or evaluation reports to the caller (progress bars, logs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// A training step.
    Step {
        /// Step number (1-based).
        step: u64,
        /// Masked L1 of the batch.
        l1: f32,
        /// KL of the batch.
        kl: f32,
        /// Training samples per second (this run).
        samples_per_s: f64,
    },
    /// A validation pass.
    Eval {
        /// Step number.
        step: u64,
        /// Validation L1 with z = 0.
        val_l1: f32,
    },
    /// The oversampled sets, once before the first step.
    Oversampled {
        /// Training samples that are grip transitions.
        transitions: usize,
        /// Training samples that are motion onsets.
        onsets: usize,
        /// Samples per batch from each: (transitions, onsets).
        per_batch: (usize, usize),
    },
    /// A checkpoint was written.
    Saved {
        /// Step number.
        step: u64,
    },
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainReport {
    /// Steps done in total (including resumed ones).
    pub steps: u64,
    /// Validation L1 before the first step of this run.
    pub first_val_l1: Option<f32>,
    /// Validation L1 at the end.
    pub last_val_l1: Option<f32>,
    /// Stopped early by the stop flag.
    pub interrupted: bool,
}

/// Writes a CSV trace of a policy along every episode of a split (first DABI phase, every
/// `every`-th frame): time, the recorded leader angles at that step and at the end of the
/// chunk, the predicted ones (z = 0), and the recorded and predicted gripper torque at the end
/// of the chunk. Returns the number of rows.
pub fn trace(
    model: &Act,
    ds: &Dataset,
    cache: &mut EmbeddingCache,
    val: bool,
    every: usize,
    path: &Path,
    device: &Device,
) -> Result<usize, BrainError> {
    use std::io::Write as _;
    let io = |error: std::io::Error| BrainError::Io {
        path: path.to_path_buf(),
        error,
    };
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    let d = ds.state_dim();
    let dof = ds.spec.dof();
    let chunk = ds.config.chunk;
    let names: Vec<String> = (0..dof).map(|j| format!("j{}", j + 1)).collect();
    let mut header = vec!["file".to_string(), "instruction".into(), "t_s".into()];
    for what in ["true0", "pred0", "trueK", "predK"] {
        header.extend(names.iter().map(|n| format!("{what}_{n}")));
    }
    header.extend(["true_tauK_grip".into(), "pred_tauK_grip".into()]);
    writeln!(out, "{}", header.join(",")).map_err(io)?;
    let grippers = ds.spec.gripper_indices();
    let g = grippers.first().copied().unwrap_or(dof - 1);
    let mut rows = 0;
    let seqs: Vec<_> = ds
        .split(val)
        .iter()
        .filter(|s| s.phase == 0)
        .cloned()
        .collect();
    for seq in &seqs {
        let e = &ds.episodes[seq.episode];
        let file = e
            .path
            .file_name()
            .map_or_else(String::new, |f| f.to_string_lossy().into_owned());
        let ts: Vec<usize> = (0..seq.len()).step_by(every.max(1)).collect();
        for part in ts.chunks(16) {
            let samples: Vec<Sample> = part.iter().map(|&t| ds.sample_at(seq, t)).collect();
            let batch = make_batch(ds, &samples, cache, device)?;
            let pred = model
                .predict(&batch.state, &batch.images, batch.language.as_ref())?
                .flatten_all()?
                .to_vec1::<f32>()?;
            for (k, (&t, s)) in part.iter().zip(&samples).enumerate() {
                let row = |src: &[f32], i: usize| {
                    let mut v = src[i * d..(i + 1) * d].to_vec();
                    ds.norm.denormalize_action(&mut v, &s.state_raw);
                    v
                };
                let p = &pred[k * chunk * d..(k + 1) * chunk * d];
                let (t0, p0) = (row(&s.actions, 0), row(p, 0));
                let (tk, pk) = (row(&s.actions, chunk - 1), row(p, chunk - 1));
                let mut cells = vec![
                    file.clone(),
                    format!("{:?}", ds.instructions[seq.instruction]),
                    format!("{:.3}", seq.tick(e, t) as f64 * e.tick_period_s),
                ];
                for v in [&t0, &p0, &tk, &pk] {
                    cells.extend(v[..dof].iter().map(|x| format!("{x:.4}")));
                }
                cells.push(format!("{:.4}", -tk[2 * dof + g]));
                cells.push(format!("{:.4}", -pk[2 * dof + g]));
                writeln!(out, "{}", cells.join(",")).map_err(io)?;
                rows += 1;
            }
        }
    }
    out.flush().map_err(io)?;
    Ok(rows)
}

/// Gripper-torque change within a chunk that marks a grip transition [N·m].
pub const TRANSITION_THRESHOLD_NM: f32 = 0.01;

/// Arm-joint speed under which the follower counts as at rest for a motion onset [rad/s].
pub const ONSET_REST_RAD_S: f32 = 0.05;
/// Leader arm-joint travel within a chunk that makes a sample at rest a motion onset [rad].
pub const ONSET_MOVE_RAD: f32 = 0.02;

/// Builds a batch of samples as tensors.
pub fn make_batch(
    ds: &Dataset,
    samples: &[Sample],
    cache: &mut EmbeddingCache,
    device: &Device,
) -> Result<Batch, BrainError> {
    let b = samples.len();
    let d = ds.state_dim();
    let chunk = ds.config.chunk;
    let (h, w) = ds.image_size();
    let cams = ds.cameras();
    let cat = |f: &dyn Fn(&Sample) -> &[f32]| {
        samples
            .iter()
            .flat_map(|s| f(s).iter().copied())
            .collect::<Vec<f32>>()
    };
    let state = Tensor::from_vec(cat(&|s| &s.state), (b, ds.input_dim()), device)?;
    let images = Tensor::from_vec(cat(&|s| &s.images), (b, cams, 3, h, w), device)?;
    let actions = Tensor::from_vec(cat(&|s| &s.actions), (b, chunk, d), device)?;
    let action_pad = Tensor::from_vec(cat(&|s| &s.action_pad), (b, chunk), device)?;
    let language = if cache.dim() == 0 {
        None
    } else {
        let mut v = Vec::with_capacity(b * cache.dim());
        for s in samples {
            v.extend_from_slice(cache.get(&ds.instructions[s.instruction])?);
        }
        Some(Tensor::from_vec(v, (b, cache.dim()), device)?)
    };
    Ok(Batch {
        state,
        images,
        language,
        actions,
        action_pad,
    })
}

/// Mean masked L1 over validation samples with the inference path (z = 0).
pub fn validate(
    model: &Act,
    ds: &Dataset,
    cache: &mut EmbeddingCache,
    n: usize,
    workers: usize,
    device: &Device,
) -> Result<Option<f32>, BrainError> {
    let total = ds.len(true);
    if total == 0 {
        return Ok(None);
    }
    let n = n.min(total).max(1);
    let indices: Vec<usize> = (0..n).map(|k| k * total / n).collect();
    let (mut sum, mut count) = (0.0_f64, 0.0_f64);
    for chunk in indices.chunks(16) {
        let samples: Vec<Sample> = chunk.iter().map(|&i| ds.sample(true, i)).collect();
        let batch = make_batch(ds, &samples, cache, device)?;
        let pred = model.predict_parallel(
            &batch.state,
            &batch.images,
            batch.language.as_ref(),
            workers,
        )?;
        let keep = (1.0 - &batch.action_pad)?.unsqueeze(2)?;
        let err = (pred - &batch.actions)?.abs()?.broadcast_mul(&keep)?;
        sum += f64::from(err.sum_all()?.to_scalar::<f32>()?);
        count += f64::from(keep.sum_all()?.to_scalar::<f32>()?) * ds.state_dim() as f64;
    }
    Ok(Some((sum / count.max(1.0)) as f32))
}

/// The mean raw embedding of the instructions in the training split, each counted once
/// (empty without language). Clears any center the cache had.
fn language_mean(ds: &Dataset, cache: &mut EmbeddingCache) -> Result<Vec<f32>, BrainError> {
    if cache.dim() == 0 {
        return Ok(Vec::new());
    }
    cache.set_center(Vec::new())?;
    let mut used: Vec<usize> = ds.split(false).iter().map(|s| s.instruction).collect();
    used.sort_unstable();
    used.dedup();
    let mut mean = vec![0.0_f32; cache.dim()];
    for &i in &used {
        for (m, v) in mean.iter_mut().zip(cache.get(&ds.instructions[i])?) {
            *m += v / used.len() as f32;
        }
    }
    Ok(mean)
}

/// Trains (or resumes) a policy into `out`.
pub fn train(
    ds: &Dataset,
    act: &ActConfig,
    cache: &mut EmbeddingCache,
    cfg: &TrainConfig,
    out: &Path,
    stop: &Arc<AtomicBool>,
    on_event: &mut dyn FnMut(Event),
) -> Result<TrainReport, BrainError> {
    if !(0.0..=1.0).contains(&cfg.transition_fraction)
        || !(0.0..=1.0).contains(&cfg.onset_fraction)
        || cfg.transition_fraction + cfg.onset_fraction > 1.0
    {
        return Err(BrainError::Config(format!(
            "transition fraction {} and onset fraction {} must be between 0 and 1, and together at most 1",
            cfg.transition_fraction, cfg.onset_fraction
        )));
    }
    for (name, v) in [
        ("velocity noise", cfg.velocity_noise),
        ("torque noise", cfg.torque_noise),
        ("angle noise", cfg.angle_noise_rad),
        ("gripper angle noise", cfg.gripper_angle_noise_rad),
        ("gripper torque noise", cfg.gripper_torque_noise_nm),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(BrainError::Config(format!(
                "{name} {v} must be a standard deviation ≥ 0 (0 = none)"
            )));
        }
    }
    let (image_h, image_w) = ds.image_size();
    if cfg.image_shift_px as usize * 4 >= image_h.min(image_w) && ds.cameras() > 0 {
        return Err(BrainError::Config(format!(
            "image shift {} px is too large for {image_h}×{image_w} images (keep it under a quarter of the smaller side)",
            cfg.image_shift_px
        )));
    }
    let device = Device::Cpu;
    let mut act = act.clone();
    act.cameras = ds.cameras();
    act.state_dim = ds.input_dim();
    act.action_dim = ds.state_dim();
    act.language_dim = cache.dim();
    act.chunk = ds.config.chunk;
    (act.image_height, act.image_width) = ds.image_size();
    act.validate()?;
    let mut norm = ds.norm.clone();
    norm.language_mean = language_mean(ds, cache)?;
    cache.set_center(norm.language_mean.clone())?;
    let mut meta = CheckpointMeta {
        format_version: FORMAT_VERSION,
        act: act.clone(),
        norm,
        encoder: cache.identity().clone(),
        spec: ds.spec.clone(),
        cameras: ds.episodes[0].cameras.clone(),
        instructions: ds.instructions.clone(),
        dataset: ds.config.clone(),
        step: 0,
        val_l1: None,
    };
    meta.validate()?;
    let (model, varmap, start) = if cfg.resume && out.join(checkpoint::META).exists() {
        let p = checkpoint::load(out, &device)?;
        if p.meta.act != act || p.meta.spec != meta.spec {
            return Err(BrainError::Checkpoint(format!(
                "cannot resume {}: it was trained with another model config or robot; use a new --out",
                out.display()
            )));
        }
        p.meta.check_encoder(&meta.encoder)?;
        (p.model, p.varmap, p.meta.step)
    } else {
        let varmap = VarMap::new();
        let vb = crate::act::rng::seeded_var_builder(&varmap, cfg.seed, DType::F32, &device);
        let model = Act::new(&act, vb)?;
        if let Some(path) = &cfg.backbone_weights {
            if act.backbone != crate::act::Backbone::ResNet18 {
                return Err(BrainError::Config(format!(
                    "--backbone-weights {} needs the ResNet-18 backbone (--config paper); this config uses {:?}",
                    path.display(),
                    act.backbone
                )));
            }
            let n = crate::act::load_torchvision_resnet18(&varmap, path, "backbone.")?;
            tracing::info!("initialised {n} backbone tensors from {}", path.display());
        }
        (model, varmap, 0)
    };
    let vars: Vec<candle_core::Var> = crate::act::trainable_vars(&varmap)
        .into_iter()
        .map(|(_, v)| v)
        .collect();
    let mut opt = AdamW::new(
        vars.clone(),
        ParamsAdamW {
            lr: act.lr,
            weight_decay: act.weight_decay,
            ..ParamsAdamW::default()
        },
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ start);
    let first_val_l1 = validate(&model, ds, cache, cfg.eval_samples, cfg.workers, &device)?;
    let mut last_val_l1 = first_val_l1;
    let n_train = ds.len(false);
    let mut order: Vec<usize> = (0..n_train).collect();
    order.shuffle(&mut rng);
    let mut cursor = 0;
    let mut transitions = if cfg.transition_fraction > 0.0 {
        ds.grip_transitions(false, TRANSITION_THRESHOLD_NM, cfg.oversample_takeovers)
    } else {
        Vec::new()
    };
    transitions.shuffle(&mut rng);
    let n_transition = if transitions.is_empty() {
        0
    } else {
        (cfg.transition_fraction.clamp(0.0, 1.0) * act.batch as f64).round() as usize
    };
    let mut t_cursor = 0;
    let mut onsets = if cfg.onset_fraction > 0.0 {
        ds.motion_onsets(false, ONSET_REST_RAD_S, ONSET_MOVE_RAD)
    } else {
        Vec::new()
    };
    onsets.shuffle(&mut rng);
    let n_onset = if onsets.is_empty() {
        0
    } else {
        (cfg.onset_fraction * act.batch as f64).round() as usize
    };
    let n_special = (n_transition + n_onset).min(act.batch);
    let mut o_cursor = 0;
    on_event(Event::Oversampled {
        transitions: transitions.len(),
        onsets: onsets.len(),
        per_batch: (n_transition, n_special - n_transition),
    });
    let t0 = Instant::now();
    let mut step = start;
    let mut interrupted = false;
    let grippers = ds.spec.gripper_indices();
    while step < cfg.steps {
        if stop.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        let mut samples = Vec::with_capacity(act.batch);
        for _ in 0..n_transition {
            if t_cursor == transitions.len() {
                transitions.shuffle(&mut rng);
                t_cursor = 0;
            }
            samples.push(ds.sample(false, transitions[t_cursor]));
            t_cursor += 1;
        }
        for _ in n_transition..n_special {
            if o_cursor == onsets.len() {
                onsets.shuffle(&mut rng);
                o_cursor = 0;
            }
            samples.push(ds.sample(false, onsets[o_cursor]));
            o_cursor += 1;
        }
        for _ in n_special..act.batch {
            if cursor == order.len() {
                order.shuffle(&mut rng);
                cursor = 0;
            }
            samples.push(ds.sample(false, order[cursor]));
            cursor += 1;
        }
        for s in &mut samples {
            add_training_noise(s, cfg, &ds.norm, ds.spec.dof(), &grippers, &mut rng);
            add_image_shift(s, image_h, image_w, cfg.image_shift_px, &mut rng);
        }
        let batch = make_batch(ds, &samples, cache, &device)?;
        let stream = crate::act::rng::mix(cfg.seed, step);
        let (loss, grads) = model.loss_and_grads(&batch, true, &vars, cfg.workers, stream)?;
        opt.set_learning_rate(act.lr * cfg.lr_schedule.factor(step, cfg.steps));
        opt.step(&grads)?;
        step += 1;
        let done = (step - start) as f64 * act.batch as f64;
        on_event(Event::Step {
            step,
            l1: loss.l1,
            kl: loss.kl,
            samples_per_s: done / t0.elapsed().as_secs_f64().max(1e-9),
        });
        if step % cfg.eval_every == 0 || step == cfg.steps {
            last_val_l1 = validate(&model, ds, cache, cfg.eval_samples, cfg.workers, &device)?;
            if let Some(v) = last_val_l1 {
                on_event(Event::Eval { step, val_l1: v });
            }
        }
        if step % cfg.checkpoint_every == 0 || step == cfg.steps {
            meta.step = step;
            meta.val_l1 = last_val_l1;
            checkpoint::save(out, &varmap, &meta)?;
            on_event(Event::Saved { step });
        }
    }
    if interrupted {
        meta.step = step;
        meta.val_l1 = last_val_l1;
        checkpoint::save(out, &varmap, &meta)?;
        on_event(Event::Saved { step });
    }
    Ok(TrainReport {
        steps: step,
        first_val_l1,
        last_val_l1,
        interrupted,
    })
}

/// The grip torque of one action row [N·m]: minus the leader grippers' τ (the force the
/// follower is driven to under 4ch control), averaged over the grippers; `row` normalised,
/// `state_raw` the observation it answers.
fn grip_of(
    ds: &Dataset,
    norm: &crate::dataset::Normalization,
    row: &[f32],
    state_raw: &[f32],
) -> f32 {
    let dof = ds.spec.dof();
    let grippers = ds.spec.gripper_indices();
    let mut v = row.to_vec();
    norm.denormalize_action(&mut v, state_raw);
    grippers.iter().map(|&g| -v[2 * dof + g]).sum::<f32>() / grippers.len().max(1) as f32
}

/// The grip torque ([`grip_of`]) at the end of the chunk the policy predicts for each sample.
fn chunk_end_grips(
    model: &Act,
    ds: &Dataset,
    norm: &crate::dataset::Normalization,
    samples: &[Sample],
    cache: &mut EmbeddingCache,
    device: &Device,
) -> Result<Vec<f32>, BrainError> {
    let (d, chunk) = (ds.state_dim(), ds.config.chunk);
    let batch = make_batch(ds, samples, cache, device)?;
    let pred: Vec<f32> = model
        .predict(&batch.state, &batch.images, batch.language.as_ref())?
        .flatten_all()?
        .to_vec1()?;
    Ok(pred
        .chunks(chunk * d)
        .zip(samples)
        .map(|(p, s)| grip_of(ds, norm, &p[(chunk - 1) * d..], &s.state_raw))
        .collect())
}

/// Mean predicted grip torque [N·m] — minus the leader gripper's τ, which is the force the
/// follower is driven to under 4ch control — per instruction on the *same* observations: the
/// grasp-onset samples of the split (where the recorded grip torque rises by more than 0.01 N·m
/// within the chunk: the moment the instruction decides the force; later the force is already
/// in the observed follower τ) are run once with each instruction's embedding swapped in, and
/// the torque at the end of the predicted chunk is averaged. A policy that listens to language
/// predicts different grip forces there; Bi-ACT (no language) cannot.
pub fn instruction_sensitivity(
    model: &Act,
    ds: &Dataset,
    cache: &mut EmbeddingCache,
    norm: &crate::dataset::Normalization,
    val: bool,
    max_samples: usize,
    device: &Device,
) -> Result<Vec<(String, f32, usize)>, BrainError> {
    let d = ds.state_dim();
    let grip = |a: &[f32], state_raw: &[f32]| grip_of(ds, norm, a, state_raw);
    let chunk = ds.config.chunk;
    // Onsets: transitions where the grip tightens (not releases).
    let onset: Vec<usize> = ds
        .grip_transitions(val, TRANSITION_THRESHOLD_NM, true)
        .into_iter()
        .filter(|&i| {
            let s = ds.sample(val, i);
            let last = &s.actions[(chunk - 1) * d..chunk * d];
            s.action_pad[chunk - 1] == 0.0
                && grip(last, &s.state_raw) - grip(&s.actions[..d], &s.state_raw) > 0.01
        })
        .collect();
    let n = max_samples.min(onset.len());
    let picked: Vec<usize> = (0..n).map(|k| onset[k * onset.len() / n.max(1)]).collect();
    let mut out = Vec::new();
    for (k, instr) in ds.instructions.iter().enumerate() {
        let (mut sum, mut count) = (0.0_f64, 0usize);
        for idx in picked.chunks(16) {
            let mut samples: Vec<Sample> = idx.iter().map(|&i| ds.sample(val, i)).collect();
            for s in &mut samples {
                s.instruction = k;
            }
            for g in chunk_end_grips(model, ds, norm, &samples, cache, device)? {
                sum += f64::from(g);
                count += 1;
            }
        }
        out.push((instr.clone(), (sum / count.max(1) as f64) as f32, count));
    }
    Ok(out)
}

/// How much lower [N·m] the follower's grip torque reads in [`felt_grip`]'s perturbation.
pub const FELT_TORQUE_STEP_NM: f32 = 0.01;
/// How much more open [rad] the follower's grippers read in [`felt_grip`]'s perturbation.
pub const FELT_ANGLE_STEP_RAD: f32 = 0.02;
/// Smallest observed grip torque [N·m] of a settled hold ([`Dataset::grip_holds`]).
const HOLD_MIN_NM: f32 = 0.015;

/// A policy's answer to its own felt grip on the settled holds of one instruction
/// ([`felt_grip`]): the predicted grip torque at the end of the chunk as recorded, and how it
/// moves when the follower's grippers read [`FELT_TORQUE_STEP_NM`] less torque, read
/// [`FELT_ANGLE_STEP_RAD`] more open, or both.
#[derive(Debug, Clone, PartialEq)]
pub struct FeltGrip {
    /// The instruction.
    pub instruction: String,
    /// Settled-hold samples measured.
    pub samples: usize,
    /// Mean predicted grip torque as recorded [N·m].
    pub predicted_nm: f32,
    /// Its change with the grip torque read lower [N·m].
    pub torque_delta_nm: f32,
    /// Its change with the grippers read more open [N·m].
    pub angle_delta_nm: f32,
    /// Its change with both [N·m].
    pub both_delta_nm: f32,
}

impl FeltGrip {
    /// The share of a lower felt grip torque the policy passes on to its next grip torque:
    /// 1 = it copies what it feels (in closed loop any shortfall of the follower then stays),
    /// 0 = the reading does not move it.
    pub fn torque_gain(&self) -> f32 {
        -self.torque_delta_nm / FELT_TORQUE_STEP_NM
    }
}

/// The "keep the force you feel" measurement: on the settled holds of the split
/// ([`Dataset::grip_holds`]), each with its own instruction, the predicted grip torque (minus
/// the leader grippers' τ, as in [`instruction_sensitivity`]) at the end of the chunk, and how
/// much it drops when the follower's grippers read a weaker grip than recorded — lower torque,
/// more open, or both. During a demonstrated hold the next grip torque equals the felt one, so
/// a policy may learn to copy its reading; in closed loop the follower then keeps whatever
/// grip it has, and one that holds a little under its reference lets the force sink to a
/// lower level. Empty when the split has no holds (a robot without grippers, no grasp).
pub fn felt_grip(
    model: &Act,
    ds: &Dataset,
    cache: &mut EmbeddingCache,
    norm: &crate::dataset::Normalization,
    val: bool,
    max_samples: usize,
    device: &Device,
) -> Result<Vec<FeltGrip>, BrainError> {
    let dof = ds.spec.dof();
    let grippers = ds.spec.gripper_indices();
    let holds = ds.grip_holds(val, HOLD_MIN_NM, TRANSITION_THRESHOLD_NM);
    let weaker_torque = |s: &mut Sample| {
        for &g in &grippers {
            let j = 2 * dof + g;
            let step = -FELT_TORQUE_STEP_NM * s.state_raw[j].signum();
            s.add_observed_noise(j, &[step / norm.state_std[j]]);
        }
    };
    let more_open = |s: &mut Sample| {
        for &g in &grippers {
            s.shift_state(norm, g, -FELT_ANGLE_STEP_RAD);
        }
    };
    let mut out = Vec::new();
    for (k, instr) in ds.instructions.iter().enumerate() {
        let mine: Vec<usize> = holds
            .iter()
            .copied()
            .filter(|&i| ds.sample(val, i).instruction == k)
            .collect();
        let n = max_samples.min(mine.len());
        if n == 0 {
            continue;
        }
        let picked: Vec<usize> = (0..n).map(|m| mine[m * mine.len() / n]).collect();
        // Sums over the samples: as recorded, torque read lower, more open, both.
        let mut sums = [0.0_f64; 4];
        for idx in picked.chunks(16) {
            let base: Vec<Sample> = idx.iter().map(|&i| ds.sample(val, i)).collect();
            for (v, sum) in sums.iter_mut().enumerate() {
                let mut samples = base.clone();
                for s in &mut samples {
                    if v & 1 == 1 {
                        weaker_torque(s);
                    }
                    if v & 2 == 2 {
                        more_open(s);
                    }
                }
                for g in chunk_end_grips(model, ds, norm, &samples, cache, device)? {
                    *sum += f64::from(g);
                }
            }
        }
        let mean = |v: usize| (sums[v] / n as f64) as f32;
        out.push(FeltGrip {
            instruction: instr.clone(),
            samples: n,
            predicted_nm: mean(0),
            torque_delta_nm: mean(1) - mean(0),
            angle_delta_nm: mean(2) - mean(0),
            both_delta_nm: mean(3) - mean(0),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::{LrSchedule, TrainConfig, add_training_noise, perturb};
    use crate::dataset::{Normalization, Sample};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Gripper noise moves only the grippers' angle and torque readings: the angle with its
    /// relative target re-measured, the torque in N·m through the state's scale; every arm
    /// joint and every torque target stay as recorded.
    #[test]
    fn gripper_noise_touches_only_the_grippers() {
        let dof = 3; // two arm joints and a gripper (index 2)
        let d = 3 * dof;
        let norm = Normalization {
            state_mean: vec![0.0; d],
            state_std: vec![0.5; d],
            action_mean: vec![0.0; d],
            action_std: vec![2.0; d],
            // Angles and velocities relative, torques absolute (the default targets).
            action_relative: (0..d).map(|i| i < 2 * dof).collect(),
            language_mean: Vec::new(),
        };
        let sample = Sample {
            state: vec![0.0; d],
            motion: false,
            state_raw: vec![0.0; d],
            images: Vec::new(),
            instruction: 0,
            actions: vec![0.0; 2 * d],
            action_pad: vec![0.0; 2],
        };
        let cfg = TrainConfig {
            gripper_angle_noise_rad: 0.1,
            gripper_torque_noise_nm: 0.08,
            ..TrainConfig::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (mut angle_sq, mut torque_sq, n) = (0.0_f64, 0.0_f64, 4000);
        for _ in 0..n {
            let mut s = sample.clone();
            add_training_noise(&mut s, &cfg, &norm, dof, &[2], &mut rng);
            let changed: Vec<usize> = (0..d).filter(|&i| s.state[i] != 0.0).collect();
            assert_eq!(
                changed,
                vec![2, 2 * dof + 2],
                "only the gripper's angle and torque"
            );
            // The raw angle moved by e, the normalised one by e / std; the relative angle
            // target of both chunk steps by −e / action std; no other target moved.
            let e = s.state_raw[2];
            assert!((s.state[2] - e / 0.5).abs() < 1e-6);
            for a in s.actions.chunks(d) {
                assert!((a[2] + e / 2.0).abs() < 1e-6);
                assert!(a.iter().enumerate().all(|(i, &v)| i == 2 || v == 0.0));
            }
            angle_sq += f64::from(e * e);
            // Torque noise in N·m = normalised noise × std.
            let t = s.state[2 * dof + 2] * 0.5;
            torque_sq += f64::from(t * t);
        }
        let (sa, st) = ((angle_sq / n as f64).sqrt(), (torque_sq / n as f64).sqrt());
        assert!((sa - 0.1).abs() < 0.01, "angle σ {sa}");
        assert!((st - 0.08).abs() < 0.008, "torque σ {st}");
        // Without gripper noise nothing moves.
        let mut s = sample.clone();
        add_training_noise(&mut s, &TrainConfig::default(), &norm, dof, &[2], &mut rng);
        assert_eq!(s.state, sample.state);
        assert_eq!(s.actions, sample.actions);
    }

    #[test]
    fn perturbation_noise_has_the_asked_spread_and_zero_means_none() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut x = vec![1.0_f32; 20_000];
        perturb(&mut x, 0.0, &mut rng);
        assert!(x.iter().all(|&v| v == 1.0));
        perturb(&mut x, 0.5, &mut rng);
        let n = x.len() as f32;
        let mean = x.iter().sum::<f32>() / n;
        let sd = (x.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n).sqrt();
        assert!((mean - 1.0).abs() < 0.02, "mean {mean}");
        assert!((sd - 0.5).abs() < 0.02, "sd {sd}");
    }

    #[test]
    fn cosine_schedule_warms_up_peaks_and_decays_to_zero() {
        let steps = 1000;
        let f = |s| LrSchedule::Cosine.factor(s, steps);
        // Warm-up: 2 % of the steps (20), rising linearly to 1.
        assert!((f(0) - 0.05).abs() < 1e-12, "{}", f(0));
        assert!((f(9) - 0.5).abs() < 1e-12, "{}", f(9));
        assert!((f(20) - 1.0).abs() < 1e-12, "{}", f(20));
        // Half-way through the decay: one half; the last step: almost zero.
        assert!((f(510) - 0.5).abs() < 1e-12, "{}", f(510));
        assert!(f(999) < 1e-4, "{}", f(999));
        let mut last = f(20);
        for s in 21..steps {
            assert!(f(s) <= last, "not decaying at {s}");
            last = f(s);
        }
        // Long runs warm up over at most 200 steps; constant is constant.
        assert!((LrSchedule::Cosine.factor(199, 100_000) - 1.0).abs() < 1e-12);
        assert_eq!(LrSchedule::Constant.factor(0, 10), 1.0);
        assert_eq!(LrSchedule::Constant.factor(9, 10), 1.0);
    }
}
