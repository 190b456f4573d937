//! Unit tests of the ACT model on tiny, hand-checkable configurations.
#![allow(clippy::unwrap_used)]

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};

use super::*;

const B: usize = 2;

/// B = 2, 2 cameras at 16×16, state 6, action 6, chunk 4, hidden 16 with 2 heads, a narrow
/// backbone `[4, 8]` (stride 8: 2×2 tokens per camera).
fn tiny(language_dim: usize) -> ActConfig {
    ActConfig {
        hidden: 16,
        heads: 2,
        encoder_layers: 1,
        decoder_layers: 2,
        cvae_layers: 1,
        feedforward: 32,
        chunk: 4,
        latent: 4,
        beta: 10.0,
        lr: 1e-3,
        weight_decay: 1e-4,
        dropout: 0.1,
        batch: B,
        backbone: Backbone::Narrow {
            channels: vec![4, 8],
        },
        image_height: 16,
        image_width: 16,
        cameras: 2,
        state_dim: 6,
        action_dim: 6,
        language_dim,
        language_in_queries: false,
    }
}

/// The model of `cfg` with seeded initial weights: every test sees the same model on every run
/// (candle's own initialisation is unseeded, and made some assertions hold only usually).
fn build(cfg: &ActConfig) -> (VarMap, Act) {
    let varmap = VarMap::new();
    let vb = rng::seeded_var_builder(&varmap, 0, DType::F32, &Device::Cpu);
    let act = Act::new(cfg, vb).unwrap();
    (varmap, act)
}

/// A deterministic pseudo-random tensor: `sin(0.37·i + phase)`.
fn det(shape: &[usize], phase: f32) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37 + phase).sin()).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn batch(cfg: &ActConfig) -> Batch {
    batch_of(cfg, B)
}

fn batch_of(cfg: &ActConfig, b: usize) -> Batch {
    let images =
        ((det(&[b, cfg.cameras, 3, cfg.image_height, cfg.image_width], 0.3) + 1.0).unwrap() * 0.5)
            .unwrap();
    Batch {
        state: det(&[b, cfg.state_dim], 0.1),
        images,
        language: (cfg.language_dim > 0).then(|| det(&[b, cfg.language_dim], 0.7)),
        actions: det(&[b, cfg.chunk, cfg.action_dim], 1.1),
        action_pad: Tensor::zeros((b, cfg.chunk), DType::U8, &Device::Cpu).unwrap(),
    }
}

fn noise(cfg: &ActConfig) -> Tensor {
    det(&[B, cfg.latent], 2.0)
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// The largest absolute element difference of two tensors of one shape (the act module's
/// tests share it).
pub(super) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Backpropagates `Σ ours ∘ up` and `Σ theirs ∘ up` for one random weighting `up` and
/// asserts that each named variable gets the same gradient from both (shape, and elements
/// within `tol`): how the custom ops' tests check a hand-written backward pass against the
/// composition it replaces.
pub(super) fn assert_same_gradients(
    ours: &Tensor,
    theirs: &Tensor,
    vars: &[(&str, &candle_core::Var)],
    tol: f32,
    what: &str,
) -> candle_core::Result<()> {
    let up = Tensor::randn(0f32, 1.0, ours.dims(), ours.device())?;
    let ga = (ours * &up)?.sum_all()?.backward()?;
    let gb = (theirs * &up)?.sum_all()?.backward()?;
    for (name, v) in vars {
        let (p, q) = (
            ga.get(v.as_tensor()).expect(name),
            gb.get(v.as_tensor()).expect(name),
        );
        assert_eq!(p.dims(), q.dims(), "{what}: {name} gradient's shape");
        let d = max_abs_diff(p, q);
        assert!(d < tol, "{what}: {name} gradient differs by {d}");
    }
    Ok(())
}

#[test]
fn forward_shapes_with_and_without_language() {
    for lang in [8, 0] {
        let cfg = tiny(lang);
        assert_eq!(cfg.encoder_tokens(), 2 + usize::from(lang > 0) + 2 * 4);
        let (_, act) = build(&cfg);
        let b = batch(&cfg);
        let pred = act
            .predict(&b.state, &b.images, b.language.as_ref())
            .unwrap();
        assert_eq!(pred.dims(), &[B, 4, 6]);
        let loss = act.loss(&b, true).unwrap();
        assert_eq!(loss.total.dims(), &[] as &[usize]);
        assert!(loss.l1.is_finite() && loss.kl.is_finite() && loss.kl >= 0.0);
        let total = loss.total.to_scalar::<f32>().unwrap();
        assert!((total - (loss.l1 + 10.0 * loss.kl)).abs() < 1e-4 * total.abs().max(1.0));
    }
}

#[test]
fn kl_hand_values() {
    let dev = Device::Cpu;
    let kl = |mu: &[f32], lv: &[f32], b: usize| {
        let z = mu.len() / b;
        let mu = Tensor::from_slice(mu, (b, z), &dev).unwrap();
        let lv = Tensor::from_slice(lv, (b, z), &dev).unwrap();
        kl_divergence(&mu, &lv).unwrap().to_scalar::<f32>().unwrap()
    };
    // mu = 0, logvar = 0: exactly 0.
    assert_eq!(kl(&[0.0, 0.0], &[0.0, 0.0], 1), 0.0);
    // −½(1 + 0 − 1 − 1) = ½ for the first latent, 0 for the second: summed → 0.5.
    assert!((kl(&[1.0, 0.0], &[0.0, 0.0], 1) - 0.5).abs() < 1e-7);
    // Averaged over the batch: (0.5 + 0) / 2.
    assert!((kl(&[1.0, 0.0, 0.0, 0.0], &[0.0; 4], 2) - 0.25).abs() < 1e-7);
    // logvar = ln 2, mu = 0: −½(1 + ln 2 − 2) = ½(1 − ln 2).
    let ln2 = std::f32::consts::LN_2;
    assert!((kl(&[0.0], &[ln2], 1) - 0.5 * (1.0 - ln2)).abs() < 1e-6);
}

#[test]
fn masked_l1_hand_values() {
    let dev = Device::Cpu;
    // (B = 1, K = 2, A = 2)
    let pred = Tensor::zeros((1, 2, 2), DType::F32, &dev).unwrap();
    let target = Tensor::from_slice(&[1f32, -1.0, 3.0, 5.0], (1, 2, 2), &dev).unwrap();
    let l1 = |pad: &[u8]| {
        let pad = Tensor::from_slice(pad, (1, 2), &dev).unwrap();
        masked_l1(&pred, &target, &pad)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    assert_eq!(l1(&[0, 0]), 2.5); // (1 + 1 + 3 + 5) / 4
    assert_eq!(l1(&[0, 1]), 1.0); // (1 + 1) / 2
    assert_eq!(l1(&[1, 1]), 0.0); // nothing valid
    // f32 padding works the same.
    let padf = Tensor::from_slice(&[0f32, 1.0], (1, 2), &dev).unwrap();
    assert_eq!(
        masked_l1(&pred, &target, &padf)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap(),
        1.0
    );
}

#[test]
fn padded_action_changes_nothing() {
    let cfg = tiny(8);
    let (_, act) = build(&cfg);
    let mut b = batch(&cfg);
    // Pad the last two steps of sample 0.
    b.action_pad = Tensor::from_slice(&[0u8, 0, 1, 1, 0, 0, 0, 0], (B, 4), &Device::Cpu).unwrap();
    let eps = noise(&cfg);
    let base = act.loss_with_noise(&b, false, Some(&eps)).unwrap();

    // Change the target at a padded position: nothing changes (L1, KL, total), since the CVAE
    // encoder masks it too.
    let mut a = to_vec(&b.actions);
    for v in &mut a[3 * 6..4 * 6] {
        *v += 5.0;
    }
    let mut changed = b.clone();
    changed.actions = Tensor::from_vec(a.clone(), (B, 4, 6), &Device::Cpu).unwrap();
    let same = act.loss_with_noise(&changed, false, Some(&eps)).unwrap();
    assert_eq!(same.l1, base.l1);
    assert_eq!(same.kl, base.kl);

    // Changing an unpadded position does change the loss (by far more than the
    // prediction's own size, whatever the initial weights).
    a[6] += 50.0; // sample 0, step 1
    changed.actions = Tensor::from_vec(a, (B, 4, 6), &Device::Cpu).unwrap();
    let other = act.loss_with_noise(&changed, false, Some(&eps)).unwrap();
    assert!((other.l1 - base.l1).abs() > 1e-3);
}

#[test]
fn predict_uses_z_zero_and_no_cvae() {
    let cfg = tiny(8);
    let (varmap, act) = build(&cfg);
    let b = batch(&cfg);
    let p1 = act
        .predict(&b.state, &b.images, b.language.as_ref())
        .unwrap();
    let p2 = act
        .predict(&b.state, &b.images, b.language.as_ref())
        .unwrap();
    assert_eq!(to_vec(&p1), to_vec(&p2));

    // Overwrite every CVAE-encoder parameter: the prediction does not move.
    let mut n = 0;
    for (name, var) in varmap.data().lock().unwrap().iter() {
        if name.starts_with("vae_encoder") {
            var.set(&((var.as_tensor() * 3.0).unwrap() + 0.5).unwrap())
                .unwrap();
            n += 1;
        }
    }
    assert!(
        n > 10,
        "expected the CVAE parameters under `vae_encoder`, found {n}"
    );
    let p3 = act
        .predict(&b.state, &b.images, b.language.as_ref())
        .unwrap();
    assert_eq!(to_vec(&p1), to_vec(&p3));

    // Whereas the training loss (which uses the CVAE) sees them.
    let eps = noise(&cfg);
    assert!(act.loss_with_noise(&b, false, Some(&eps)).unwrap().kl > 0.0);

    // The prediction is not a constant: another observation changes it.
    let mut b2 = b.clone();
    b2.state = (b.state.clone() + 1.0).unwrap();
    let p4 = act
        .predict(&b2.state, &b2.images, b2.language.as_ref())
        .unwrap();
    assert!(max_abs_diff(&p1, &p4) > 1e-4);
}

#[test]
fn language_changes_the_prediction() {
    let cfg = tiny(8);
    let (_, act) = build(&cfg);
    let b = batch(&cfg);
    let soft = det(&[B, 8], 0.0);
    let strong = det(&[B, 8], 1.5);
    let p_soft = act.predict(&b.state, &b.images, Some(&soft)).unwrap();
    let p_strong = act.predict(&b.state, &b.images, Some(&strong)).unwrap();
    assert!(max_abs_diff(&p_soft, &p_strong) > 1e-4);
    // Same language, same prediction.
    let again = act.predict(&b.state, &b.images, Some(&soft)).unwrap();
    assert_eq!(to_vec(&p_soft), to_vec(&again));
}

/// `language_in_queries` adds no parameters; on the same weights it changes what the decoder
/// sees when there is language (so the prediction), and nothing when there is none.
#[test]
fn language_in_queries_feeds_the_decoder_on_the_same_weights() {
    for language_dim in [8, 0] {
        let cfg = tiny(language_dim);
        let (varmap, plain) = build(&cfg);
        let n_vars = varmap.all_vars().len();
        let mut with = cfg.clone();
        with.language_in_queries = true;
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let direct = Act::new(&with, vb).unwrap();
        assert_eq!(varmap.all_vars().len(), n_vars, "no new parameters");
        let b = batch(&cfg);
        let p_plain = plain
            .predict(&b.state, &b.images, b.language.as_ref())
            .unwrap();
        let p_direct = direct
            .predict(&b.state, &b.images, b.language.as_ref())
            .unwrap();
        let diff = max_abs_diff(&p_plain, &p_direct);
        if language_dim > 0 {
            assert!(diff > 1e-4, "the flag changed nothing ({diff})");
        } else {
            assert_eq!(diff, 0.0, "without language the flag must do nothing");
        }
    }
}

#[test]
fn wrong_inputs_are_rejected_clearly() {
    let (_, with) = build(&tiny(8));
    let (_, without) = build(&tiny(0));
    let b = batch(&tiny(8));
    let err = without
        .predict(&b.state, &b.images, b.language.as_ref())
        .unwrap_err()
        .to_string();
    assert!(err.contains("language_dim = 0"), "{err}");
    let err = with
        .predict(&b.state, &b.images, None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("language embedding of size 8"), "{err}");
    let bad_state = det(&[B, 5], 0.0);
    let err = with
        .predict(&bad_state, &b.images, b.language.as_ref())
        .unwrap_err()
        .to_string();
    assert!(err.contains("`state`") && err.contains("(B, 6)"), "{err}");
    let mut bad = b.clone();
    bad.action_pad = Tensor::zeros((B, 3), DType::U8, &Device::Cpu).unwrap();
    let err = with.loss(&bad, false).unwrap_err().to_string();
    assert!(err.contains("action_pad"), "{err}");
}

#[test]
fn validate_rejects_contradictions() {
    let ok = tiny(8);
    ok.validate().unwrap();
    let check = |f: &dyn Fn(&mut ActConfig), field: &str| {
        let mut c = tiny(8);
        f(&mut c);
        let err = c.validate().unwrap_err().to_string();
        assert!(err.contains(field), "expected `{field}` in: {err}");
    };
    check(
        &|c| c.heads = 3,
        "`hidden` (16) must be divisible by `heads` (3)",
    );
    check(&|c| c.chunk = 0, "`chunk`");
    check(&|c| c.heads = 0, "`heads`");
    check(&|c| c.action_dim = 0, "`action_dim`");
    check(&|c| c.state_dim = 0, "`state_dim`");
    check(&|c| c.dropout = 1.0, "`dropout`");
    check(&|c| c.dropout = -0.1, "`dropout`");
    check(&|c| c.beta = f64::NAN, "`beta`");
    check(&|c| c.lr = 0.0, "`lr`");
    check(&|c| c.image_height = 4, "`image_height` (4) is smaller");
    check(
        &|c| {
            c.backbone = Backbone::Narrow { channels: vec![] };
        },
        "channels",
    );
    check(
        &|c| {
            c.backbone = Backbone::Narrow {
                channels: vec![4, 0],
            };
        },
        "channels[1]",
    );
    check(
        &|c| {
            c.hidden = 18;
            c.heads = 3;
            c.backbone = Backbone::ResNet18;
        },
        "`image_height` (16) is smaller than the backbone's total stride (32)",
    );
    // Act::new validates too.
    let mut c = tiny(8);
    c.heads = 5;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    assert!(Act::new(&c, vb).is_err());
    // The named configs are valid once the data dimensions are filled in.
    for mut c in [ActConfig::paper(), ActConfig::cpu()] {
        assert!(c.validate().is_err(), "dims from the data are still 0");
        c.cameras = 1;
        c.state_dim = 21;
        c.action_dim = 21;
        c.validate().unwrap();
    }
    assert_eq!(ActConfig::paper().feature_map(), (8, 10)); // 240×320 / 32, rounded up
    assert_eq!(ActConfig::cpu().feature_map(), (4, 4));
    assert!(ActConfig::named("big").is_err());
}

#[test]
fn config_serde_round_trip() {
    let c = tiny(8);
    let json = serde_json::to_string(&c).unwrap();
    let back: ActConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back, c);
    // Missing fields take the cpu defaults; unknown fields are refused.
    let partial: ActConfig = serde_json::from_str(r#"{"hidden": 64}"#).unwrap();
    assert_eq!(partial.hidden, 64);
    // A checkpoint from before `language_in_queries` existed keeps the old wiring.
    assert!(!partial.language_in_queries);
    assert_eq!(partial.heads, ActConfig::cpu().heads);
    assert!(serde_json::from_str::<ActConfig>(r#"{"hiden": 64}"#).is_err());
    let r: ActConfig = serde_json::from_str(r#"{"backbone": "ResNet18"}"#).unwrap();
    assert_eq!(r.backbone, Backbone::ResNet18);
}

/// Runs one backward pass of the training loss and checks every trainable variable.
fn assert_all_gradients(cfg: &ActConfig) {
    let (varmap, act) = build(cfg);
    let b = batch(cfg);
    let eps = noise(cfg);
    let loss = act.loss_with_noise(&b, false, Some(&eps)).unwrap();
    let grads = loss.total.backward().unwrap();
    let mut missing = Vec::new();
    let mut checked = 0;
    for (name, var) in varmap.data().lock().unwrap().iter() {
        let g = grads.get(var.as_tensor());
        if is_frozen(name) {
            assert!(g.is_none(), "frozen `{name}` received a gradient");
            continue;
        }
        checked += 1;
        let nonzero = g.is_some_and(|g| {
            g.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 0.0
        });
        // A key bias adds q·b to every score of a query alike, and softmax ignores that: its
        // gradient is zero up to rounding (seen exactly 0.0 now and then), so it is not checked.
        if !nonzero && !name.ends_with("k_proj.bias") {
            missing.push(name.clone());
        }
    }
    assert!(checked > 20);
    missing.sort();
    assert!(missing.is_empty(), "no gradient for: {missing:?}");
}

#[test]
fn every_parameter_gets_a_gradient_narrow_with_language() {
    assert_all_gradients(&tiny(8));
}

#[test]
fn every_parameter_gets_a_gradient_with_language_in_queries() {
    let mut cfg = tiny(8);
    cfg.language_in_queries = true;
    assert_all_gradients(&cfg);
}

#[test]
fn every_parameter_gets_a_gradient_narrow_without_language() {
    assert_all_gradients(&tiny(0));
}

#[test]
fn a_state_only_policy_has_no_image_path_and_trains() {
    let mut cfg = tiny(8);
    cfg.cameras = 0;
    assert_eq!(cfg.encoder_tokens(), 3);
    let (varmap, act) = build(&cfg);
    let names: Vec<String> = varmap.data().lock().unwrap().keys().cloned().collect();
    assert!(
        !names
            .iter()
            .any(|n| n.starts_with("backbone.") || n.contains("img_feat") || n.contains("camera")),
        "{names:?}"
    );
    let b = batch(&cfg);
    assert_eq!(b.images.dims(), &[B, 0, 3, 16, 16]);
    let pred = act
        .predict(&b.state, &b.images, b.language.as_ref())
        .unwrap();
    assert_eq!(pred.dims(), &[B, 4, 6]);
    assert_all_gradients(&cfg);
}

#[test]
fn every_parameter_gets_a_gradient_resnet18() {
    let mut cfg = tiny(8);
    cfg.backbone = Backbone::ResNet18;
    cfg.image_height = 64; // 2×2 feature map
    cfg.image_width = 64;
    cfg.cameras = 1;
    assert_all_gradients(&cfg);
}

#[test]
fn resnet18_uses_torchvision_names_and_loads_a_file() {
    let mut cfg = tiny(0);
    cfg.backbone = Backbone::ResNet18;
    cfg.image_height = 32;
    cfg.image_width = 32;
    let (varmap, act) = build(&cfg);
    let names: Vec<String> = varmap.data().lock().unwrap().keys().cloned().collect();
    for n in [
        "backbone.conv1.weight",
        "backbone.bn1.running_var",
        "backbone.layer1.0.conv1.weight",
        "backbone.layer2.0.downsample.0.weight",
        "backbone.layer2.0.downsample.1.running_mean",
        "backbone.layer4.1.bn2.bias",
    ] {
        assert!(names.iter().any(|x| x == n), "missing {n}");
    }
    assert!(
        !names
            .iter()
            .any(|x| x.starts_with("backbone.layer1.0.downsample"))
    );
    let backbone: Vec<&String> = names
        .iter()
        .filter(|n| n.starts_with("backbone."))
        .collect();
    // 20 convs + 20 BNs × 4 tensors (torchvision's resnet18 minus fc and num_batches_tracked).
    assert_eq!(backbone.len(), 20 + 20 * 4);

    // Write a "torchvision" file with the bare names (plus the extras torchvision has) and
    // load it.
    let dir = std::env::temp_dir().join(format!("bilat-act-r18-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("resnet18.safetensors");
    let mut file = std::collections::HashMap::new();
    for (name, var) in varmap.data().lock().unwrap().iter() {
        if let Some(k) = name.strip_prefix("backbone.") {
            // Running variance 0.25, everything else the model's own values scaled by ½ (a
            // constant conv weight would blow up through 17 convolutions).
            let t = if k.ends_with("running_var") {
                (var.as_tensor().ones_like().unwrap() * 0.25).unwrap()
            } else {
                (var.as_tensor() * 0.5).unwrap()
            };
            file.insert(k.to_string(), t);
        }
    }
    file.insert(
        "fc.weight".into(),
        Tensor::zeros((1000, 512), DType::F32, &Device::Cpu).unwrap(),
    );
    file.insert(
        "bn1.num_batches_tracked".into(),
        Tensor::zeros(1, DType::I64, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&file, &path).unwrap();
    let b = batch(&cfg);
    let before = act.predict(&b.state, &b.images, None).unwrap();
    let n = load_torchvision_resnet18(&varmap, &path, "backbone.").unwrap();
    assert_eq!(n, 100);
    let rv = varmap.data().lock().unwrap()["backbone.bn1.running_var"]
        .as_tensor()
        .clone();
    assert_eq!(to_vec(&rv), vec![0.25; 64]);
    // The frozen statistics the model holds see the new values (shared storage).
    let after = act.predict(&b.state, &b.images, None).unwrap();
    assert!(to_vec(&after).iter().all(|v| v.is_finite()));
    assert!(max_abs_diff(&before, &after) > 1e-6);
    // A file missing a tensor is refused by name.
    file.remove("layer3.1.conv2.weight");
    candle_core::safetensors::save(&file, &path).unwrap();
    let err = load_torchvision_resnet18(&varmap, &path, "backbone.")
        .unwrap_err()
        .to_string();
    assert!(err.contains("layer3.1.conv2.weight"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn adamw_overfits_a_fixed_batch() {
    let mut cfg = tiny(8);
    cfg.dropout = 0.0;
    let (varmap, act) = build(&cfg);
    let b = batch(&cfg);
    let vars = trainable_vars(&varmap)
        .into_iter()
        .map(|(_, v)| v)
        .collect();
    let mut opt = candle_nn::AdamW::new(
        vars,
        candle_nn::ParamsAdamW {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let first = act.loss(&b, true).unwrap();
    let mut last = first.clone();
    for _ in 0..200 {
        last = act.loss(&b, true).unwrap();
        opt.backward_step(&last.total).unwrap();
    }
    let eval_first = first.l1;
    let eval_last = act.loss(&b, false).unwrap();
    eprintln!(
        "overfit: l1 {eval_first:.4} -> {:.4} (train {:.4}), kl {:.4} -> {:.4}",
        eval_last.l1, last.l1, first.kl, eval_last.kl
    );
    assert!(
        eval_last.l1 < 0.5 * eval_first,
        "{} -> {}",
        eval_first,
        eval_last.l1
    );
}

#[test]
fn max_pool_matches_candle_forward() {
    // candle's max-pool has no backward when kernel ≠ stride; ours must equal its forward
    // on zero-padded non-negative input (where zero padding is −∞ padding), for even and
    // odd sizes.
    for (h, w) in [(8, 8), (7, 5)] {
        let x = det(&[1, 2, h, w], 0.2).relu().unwrap();
        let ours = super::ops::max_pool_3x3_s2(&x).unwrap();
        let ho = h.div_ceil(2);
        let wo = w.div_ceil(2);
        let padded = x
            .pad_with_zeros(2, 1, 2 * ho + 1 - h)
            .unwrap()
            .pad_with_zeros(3, 1, 2 * wo + 1 - w)
            .unwrap();
        let reference = padded.max_pool2d_with_stride(3, 2).unwrap();
        assert_eq!(ours.dims(), &[1, 2, ho, wo]);
        assert_eq!(reference.dims(), ours.dims());
        assert_eq!(to_vec(&ours), to_vec(&reference));
    }
}

#[test]
fn norms_match_candle_reference() {
    let dev = Device::Cpu;
    let x = det(&[2, 8, 3, 3], 0.4);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let ours = layers::GroupNorm::new(8, vb.pp("gn")).unwrap();
    let w = Tensor::ones(8, DType::F32, &dev).unwrap();
    let bias = Tensor::zeros(8, DType::F32, &dev).unwrap();
    let reference = candle_nn::GroupNorm::new(w.clone(), bias.clone(), 8, 8, 1e-5).unwrap();
    let cnhw = |gn: &layers::GroupNorm, x: &Tensor| {
        gn.forward(&x.transpose(0, 1).unwrap())
            .unwrap()
            .transpose(0, 1)
            .unwrap()
    };
    assert!(max_abs_diff(&cnhw(&ours, &x), &reference.forward(&x).unwrap()) < 1e-5);
    // 16 channels in 8 groups of 2.
    let x16 = det(&[2, 16, 3, 2], 0.7);
    let ours16 = layers::GroupNorm::new(16, vb.pp("gn16")).unwrap();
    let w16 = Tensor::ones(16, DType::F32, &dev).unwrap();
    let b16 = Tensor::zeros(16, DType::F32, &dev).unwrap();
    let reference16 = candle_nn::GroupNorm::new(w16, b16, 16, 8, 1e-5).unwrap();
    assert!(max_abs_diff(&cnhw(&ours16, &x16), &reference16.forward(&x16).unwrap()) < 1e-5);

    let y = det(&[2, 3, 8], 0.9);
    let ln = layers::LayerNorm::new(8, vb.pp("ln")).unwrap();
    let reference = candle_nn::LayerNorm::new(w, bias, 1e-5);
    assert!(max_abs_diff(&ln.forward(&y).unwrap(), &reference.forward(&y).unwrap()) < 1e-5);
}

#[test]
fn sine_embeddings_hand_values() {
    let dev = Device::Cpu;
    // 1-D: position 0 → sin 0 = 0, cos 0 = 1; position 1, channel 0 → sin 1.
    let t = to_vec(&layers::sine_1d(2, 4, &dev).unwrap());
    assert_eq!(&t[..4], &[0.0, 1.0, 0.0, 1.0]);
    assert!((t[4] - 1f32.sin()).abs() < 1e-6);
    assert!((t[5] - 1f32.cos()).abs() < 1e-6);
    assert!((t[6] - 0.01f32.sin()).abs() < 1e-6); // 1 / 10000^(2/4)
    // 2-D on a 1×2 map, hidden 4: row half at y = 2π (sin ≈ 0, cos ≈ 1); column half at
    // x = π and 2π.
    let t = to_vec(&layers::sine_2d(1, 2, 4, &dev).unwrap());
    let expect = [0.0, 1.0, 0.0, -1.0, 0.0, 1.0, 0.0, 1.0];
    for (i, (a, e)) in t.iter().zip(expect).enumerate() {
        assert!((a - e).abs() < 1e-4, "channel {i}: {a} vs {e}");
    }
}

#[test]
fn parameter_counts() {
    let mut cpu = ActConfig::cpu();
    cpu.cameras = 2;
    cpu.state_dim = 21;
    cpu.action_dim = 21;
    cpu.language_dim = 384;
    let (vm, _) = build(&cpu);
    let (t, f) = parameter_count(&vm);
    eprintln!(
        "cpu config (2 cameras, 21-dim state/action, 384-dim language): {t} trainable, {f} frozen"
    );
    assert_eq!(f, 0);
    assert!((300_000..3_000_000).contains(&t), "{t}");

    let mut paper = ActConfig::paper();
    paper.cameras = 2;
    paper.state_dim = 21;
    paper.action_dim = 21;
    paper.language_dim = 384;
    let (vm, _) = build(&paper);
    let (t, f) = parameter_count(&vm);
    eprintln!("paper config (same data): {t} trainable, {f} frozen");
    assert_eq!(f, 2 * 4800); // running mean + var of ResNet-18's 4800 BN channels
}

/// Rough timing of the `cpu` configuration (not a benchmark; `bilat-brain bench` is). Run with
/// `cargo test --release -p bilat-brain act::tests::timing -- --ignored --nocapture`.
#[test]
#[ignore = "timing print, not a check"]
fn timing_cpu_config() {
    let mut cfg = ActConfig::cpu();
    cfg.cameras = 2;
    cfg.state_dim = 21;
    cfg.action_dim = 21;
    cfg.language_dim = 384;
    let (varmap, act) = build(&cfg);
    let vars = trainable_vars(&varmap)
        .into_iter()
        .map(|(_, v)| v)
        .collect();
    let mut opt = candle_nn::AdamW::new_lr(vars, cfg.lr).unwrap();
    for bsz in [1, 8] {
        let mk = |shape: &[usize], p: f32| {
            let n: usize = shape.iter().product();
            let v: Vec<f32> = (0..n)
                .map(|i| ((i as f32 * 0.37 + p).sin() + 1.0) * 0.5)
                .collect();
            Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
        };
        let b = Batch {
            state: mk(&[bsz, 21], 0.1),
            images: mk(&[bsz, 2, 3, 64, 64], 0.2),
            language: Some(mk(&[bsz, 384], 0.3)),
            actions: mk(&[bsz, cfg.chunk, 21], 0.4),
            action_pad: Tensor::zeros((bsz, cfg.chunk), DType::U8, &Device::Cpu).unwrap(),
        };
        let _ = act
            .predict(&b.state, &b.images, b.language.as_ref())
            .unwrap();
        let t = std::time::Instant::now();
        for _ in 0..5 {
            let _ = act
                .predict(&b.state, &b.images, b.language.as_ref())
                .unwrap();
        }
        let pred_ms = t.elapsed().as_secs_f64() * 1000.0 / 5.0;
        let t = std::time::Instant::now();
        for _ in 0..3 {
            let l = act.loss(&b, true).unwrap();
            opt.backward_step(&l.total).unwrap();
        }
        let step = t.elapsed().as_secs_f64() / 3.0;
        eprintln!(
            "cpu config, batch {bsz}: predict {pred_ms:.1} ms/chunk, train step {:.1} ms ({:.1} samples/s)",
            step * 1000.0,
            bsz as f64 / step
        );
    }
}

#[test]
fn split_is_even_and_covers_the_batch() {
    assert_eq!(split(8, 2), vec![(0, 4), (4, 4)]);
    assert_eq!(split(7, 3), vec![(0, 3), (3, 2), (5, 2)]);
    assert_eq!(split(2, 8), vec![(0, 1), (1, 1)]);
    assert_eq!(split(5, 0), vec![(0, 5)]);
    assert_eq!(split(0, 2), Vec::<(usize, usize)>::new());
}

/// Inference split over workers is the single pass, value for value.
#[test]
fn parallel_predict_equals_one_pass() {
    let cfg = tiny(8);
    let (_, act) = build(&cfg);
    let x = batch_of(&cfg, 5);
    let one = act
        .predict(&x.state, &x.images, x.language.as_ref())
        .unwrap();
    let three = act
        .predict_parallel(&x.state, &x.images, x.language.as_ref(), 3)
        .unwrap();
    assert_eq!(one.dims(), three.dims());
    let diff = max_abs_diff(&one, &three);
    assert!(diff < 1e-5, "max difference {diff}");
    // Fewer samples than workers, images large enough: one pass with its matrix products
    // split over the workers (batch 1 on two, batch 2 on four), still the single pass.
    let mut cfg = tiny(8);
    (cfg.image_height, cfg.image_width) = (128, 128);
    assert!(cfg.image_height * cfg.image_width >= crate::act::parallel::SPLIT_MIN_PIXELS);
    let (_, act) = build(&cfg);
    for (b, workers) in [(1, 2), (2, 4)] {
        let x = batch_of(&cfg, b);
        let one = act
            .predict(&x.state, &x.images, x.language.as_ref())
            .unwrap();
        let split = act
            .predict_parallel(&x.state, &x.images, x.language.as_ref(), workers)
            .unwrap();
        assert_eq!(one.dims(), split.dims());
        let diff = max_abs_diff(&one, &split);
        assert!(
            diff < 1e-5,
            "batch {b}, {workers} workers: max difference {diff}"
        );
    }
    // A wrong image shape is refused with the shape message, not a reshape error.
    let x = batch_of(&cfg, 1);
    let err = act
        .predict_parallel(
            &x.state,
            &x.images.narrow(1, 0, 1).unwrap(),
            x.language.as_ref(),
            2,
        )
        .unwrap_err();
    assert!(err.to_string().contains("images"), "{err}");
}

/// The validation loss (no randomness) and every gradient computed in parts equal those of
/// one pass over the whole batch, with uneven padding between the parts (so a part scaled by
/// its own count instead of the batch's would differ).
#[test]
fn parts_loss_and_gradients_equal_one_pass() {
    let cfg = tiny(8);
    let (varmap, act) = build(&cfg);
    let vars: Vec<candle_core::Var> = trainable_vars(&varmap)
        .into_iter()
        .map(|(_, v)| v)
        .collect();
    let mut x = batch_of(&cfg, 5);
    let mut pad = vec![0u8; 5 * cfg.chunk];
    pad[cfg.chunk - 1] = 1;
    pad[cfg.chunk - 2] = 1;
    x.action_pad = Tensor::from_vec(pad, (5, cfg.chunk), &Device::Cpu).unwrap();
    let whole = act.loss(&x, false).unwrap();
    let g_whole = whole.total.backward().unwrap();
    let (parts, g_parts) = act.loss_and_grads(&x, false, &vars, 2, 0).unwrap();
    assert!(
        (whole.l1 - parts.l1).abs() < 1e-5,
        "{} vs {}",
        whole.l1,
        parts.l1
    );
    assert!(
        (whole.kl - parts.kl).abs() < 1e-5,
        "{} vs {}",
        whole.kl,
        parts.kl
    );
    for v in &vars {
        let a = g_whole
            .get(v.as_tensor())
            .expect("a gradient of the whole batch");
        let b = g_parts
            .get(v.as_tensor())
            .expect("a gradient from the parts");
        // f32 sums in another order: 1e-4 absolute plus 1e-3 of the gradient's size.
        let scale = a
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let diff = max_abs_diff(a, b);
        assert!(
            diff < 1e-4 + 1e-3 * scale,
            "gradient differs by {diff} (largest element {scale})"
        );
    }
}

/// The same seeds give the same initial weights and the same training step (dropout and the
/// CVAE's sampling included); another seed gives others.
#[test]
fn seeded_initialisation_and_training_noise_are_reproducible() {
    let cfg = tiny(8);
    let seeded = |seed: u64| {
        let varmap = VarMap::new();
        let vb = rng::seeded_var_builder(&varmap, seed, DType::F32, &Device::Cpu);
        let act = Act::new(&cfg, vb).unwrap();
        let vars: Vec<(String, candle_core::Var)> = trainable_vars(&varmap);
        (act, vars)
    };
    let weights = |vars: &[(String, candle_core::Var)]| -> Vec<(String, Vec<f32>)> {
        vars.iter()
            .map(|(n, v)| {
                (
                    n.clone(),
                    v.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
                )
            })
            .collect()
    };
    let (a, va) = seeded(7);
    let (b, vb) = seeded(7);
    let (_, vc) = seeded(8);
    assert_eq!(weights(&va), weights(&vb), "seed 7 twice");
    assert_ne!(weights(&va), weights(&vc), "seeds 7 and 8");
    // The initial distributions are the hints': a linear layer's weight Kaiming-normal (std
    // √(2 / fan_in)), its bias uniform within ±1/√fan_in.
    let get = |name: &str| weights(&va).into_iter().find(|(n, _)| n == name).unwrap().1;
    let w = get("action_head.weight");
    let std = (w.iter().map(|x| x * x).sum::<f32>() / w.len() as f32).sqrt();
    let want = (2.0 / cfg.hidden as f32).sqrt();
    assert!(
        (std / want - 1.0).abs() < 0.25,
        "weight std {std}, want {want}"
    );
    let bound = 1.0 / (cfg.hidden as f32).sqrt();
    let bias = get("action_head.bias");
    assert!(
        bias.iter().all(|b| b.abs() <= bound),
        "{bias:?} within ±{bound}"
    );
    assert!(
        bias.iter().any(|b| b.abs() > 0.3 * bound),
        "{bias:?} spread"
    );

    let x = batch_of(&cfg, 5);
    let grads = |act: &Act, vars: &[(String, candle_core::Var)], workers, stream| {
        let v: Vec<candle_core::Var> = vars.iter().map(|(_, v)| v.clone()).collect();
        let (loss, g) = act.loss_and_grads(&x, true, &v, workers, stream).unwrap();
        let flat: Vec<Vec<f32>> = v
            .iter()
            .map(|v| {
                g.get(v.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap()
            })
            .collect();
        (loss.l1, flat)
    };
    let first = grads(&a, &va, 2, 11);
    assert_eq!(first, grads(&b, &vb, 2, 11), "same weights, same stream");
    assert_ne!(
        first,
        grads(&a, &va, 2, 12),
        "another stream draws other noise"
    );
}
