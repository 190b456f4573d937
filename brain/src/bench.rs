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
