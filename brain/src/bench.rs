//! `bilat-brain bench`: inference latency per chunk (batch 1 and 8) and training samples/s of
//! the ACT policy for the `cpu` and `paper` configurations at the demo's shapes (3 cameras,
//! OpenManipulator-X state, 256-dim language), peak memory, and — when a PyTorch environment is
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
) -> Result<Figures, BrainError> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let model = Act::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    let mut f = Figures::default();
    for (b, out) in [(1, &mut f.infer_b1_ms), (8, &mut f.infer_b8_ms)] {
        let x = batch(cfg, b, &dev)?;
        let run = || -> Result<f64, BrainError> {
            let t = Instant::now();
            let y = model.predict(&x.state, &x.images, x.language.as_ref())?;
            let _ = y.sum_all()?.to_scalar::<f32>()?;
            Ok(t.elapsed().as_secs_f64() * 1e3)
        };
        for _ in 0..2 {
            run()?;
        }
        let times: Result<Vec<f64>, BrainError> = (0..infer_runs).map(|_| run()).collect();
        *out = median(times?);
    }
    let mut opt = AdamW::new(
        trainable_vars(&varmap)
            .into_iter()
            .map(|(_, v)| v)
            .collect(),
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
        let loss = model.loss(&x, true)?;
        opt.backward_step(&loss.total)?;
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

/// Runs the PyTorch reference on the same config; `None` (with a note) when it cannot run.
pub fn measure_torch(python: &Path, cfg: &ActConfig) -> Result<Figures, String> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/act_torch.py");
    let cfg_path = std::env::temp_dir().join(format!("bilat-bench-{}.json", std::process::id()));
    std::fs::write(
        &cfg_path,
        serde_json::to_string(cfg).map_err(|e| e.to_string())?,
    )
    .map_err(|e| e.to_string())?;
    let out = std::process::Command::new(python)
        .arg(&script)
        .arg(&cfg_path)
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    std::fs::remove_file(&cfg_path).ok();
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

/// `bilat-brain bench`.
pub fn run(paper: bool, torch: Option<PathBuf>) -> Result<(), BrainError> {
    let torch = torch.or_else(default_torch_python);
    println!(
        "bilat-brain bench (CPU, candle, {} threads)",
        candle_core::utils::get_num_threads()
    );
    let mut configs = vec![("cpu", demo_shapes(ActConfig::cpu()), 20, 6)];
    if paper {
        configs.push(("paper", demo_shapes(ActConfig::paper()), 5, 3));
    }
    for (name, cfg, infer_runs, train_steps) in configs {
        cfg.validate()?;
        let ours = measure(&cfg, infer_runs, train_steps)?;
        println!(
            "  {name:<5} {}x{}x{} cameras: inference {:8.1} ms/chunk at batch 1, {:8.1} ms at batch 8; training {:7.1} ms/step = {:6.1} samples/s (batch {})",
            cfg.cameras,
            cfg.image_height,
            cfg.image_width,
            ours.infer_b1_ms,
            ours.infer_b8_ms,
            ours.train_step_ms,
            ours.train_samples_s,
            cfg.batch
        );
        if let Some(mib) = peak_rss_mib() {
            println!("        peak resident memory so far: {mib:.0} MiB");
        }
        match &torch {
            Some(py) => match measure_torch(py, &cfg) {
                Ok(t) => println!(
                    "        PyTorch reference: {:8.1} / {:8.1} ms, {:6.1} samples/s — ours vs PyTorch: inference ×{:.2} (b1), ×{:.2} (b8), training ×{:.2} (>1 = we are faster)",
                    t.infer_b1_ms,
                    t.infer_b8_ms,
                    t.train_samples_s,
                    t.infer_b1_ms / ours.infer_b1_ms,
                    t.infer_b8_ms / ours.infer_b8_ms,
                    ours.train_samples_s / t.train_samples_s
                ),
                Err(e) => println!("        PyTorch reference not run: {e}"),
            },
            None => println!(
                "        PyTorch reference not run: no environment (brain/bench/setup_torch.sh makes one; or pass --torch PYTHON)"
            ),
        }
    }
    Ok(())
}
