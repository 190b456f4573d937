//! The ACT model: CVAE encoder (training only), transformer encoder over latent, state,
//! language and image tokens, and a decoder with learned action queries.

use std::path::Path;

use candle_core::{D, DType, Module, Tensor};
use candle_nn::{Conv2d, VarBuilder, VarMap};

use super::backbone::{ImageBackbone, is_frozen};
use super::config::ActConfig;
use super::layers::{self, Linear, key_padding_mask, sine_1d, sine_2d};
use super::transformer::{Decoder, Encoder, LayerDims};
use crate::BrainError;

/// One training batch. Everything is f32 except `action_pad`, which may be u8 or f32.
#[derive(Debug, Clone)]
pub struct Batch {
    /// `(B, S)`: normalised follower θ, θ̇, τ.
    pub state: Tensor,
    /// `(B, C, 3, H, W)`: camera images, f32 in `[0, 1]`.
    pub images: Tensor,
    /// `(B, L)`: instruction embeddings; `None` when `language_dim == 0`.
    pub language: Option<Tensor>,
    /// `(B, K, A)`: normalised leader θ, θ̇, τ for the next `K` ticks.
    pub actions: Tensor,
    /// `(B, K)`: 1 = padded (past the episode's end): excluded from the L1 term and hidden
    /// from the CVAE encoder.
    pub action_pad: Tensor,
}

/// The loss of one batch.
#[derive(Debug, Clone)]
pub struct ActLoss {
    /// Scalar: `l1 + beta * kl`, to call `backward` on.
    pub total: Tensor,
    /// The masked L1 term (mean absolute error over the unpadded action elements).
    pub l1: f32,
    /// The KL term (summed over the latent, averaged over the batch).
    pub kl: f32,
}

/// KL divergence of `N(mu, exp(logvar))` from `N(0, 1)`, both `(B, Z)`: summed over the
/// latent dimension, averaged over the batch, as lerobot:
/// `mean_b Σ_z −½ (1 + logvar − mu² − exp(logvar))`. Returns a scalar.
pub fn kl_divergence(mu: &Tensor, logvar: &Tensor) -> candle_core::Result<Tensor> {
    let b = mu.dim(0)?.max(1);
    kl_sum(mu, logvar)? / b as f64
}

/// The KL term summed over the batch as well (see [`kl_divergence`]).
fn kl_sum(mu: &Tensor, logvar: &Tensor) -> candle_core::Result<Tensor> {
    let one_plus = (logvar + 1.0)?;
    let inner = ((one_plus - mu.sqr()?)? - logvar.exp()?)?;
    (inner * -0.5)?.sum_all()
}

/// L1 between `pred` and `target` `(B, K, A)` over the positions where `pad` `(B, K)` is 0:
/// the sum of `|pred − target|` over unpadded elements divided by their number (so a padded
/// position changes nothing). lerobot divides by all elements instead, padded included; the
/// two differ only by a constant factor per batch. Returns a scalar (0 when all are padded).
pub fn masked_l1(pred: &Tensor, target: &Tensor, pad: &Tensor) -> candle_core::Result<Tensor> {
    let count = unpadded_elements(pad, pred.dim(D::Minus1)?)?;
    masked_l1_sum(pred, target, pad)? / count.max(1.0)
}

/// The sum of `|pred − target|` over the unpadded elements (see [`masked_l1`]).
fn masked_l1_sum(pred: &Tensor, target: &Tensor, pad: &Tensor) -> candle_core::Result<Tensor> {
    let (b, k, _) = pred.dims3()?;
    let valid = (1.0 - pad.to_dtype(DType::F32)?)?.reshape((b, k, 1))?;
    (pred - target)?.abs()?.broadcast_mul(&valid)?.sum_all()
}

/// Number of unpadded action elements of a batch: unpadded positions of `pad` `(B, K)` times
/// the action width `a`.
pub(super) fn unpadded_elements(pad: &Tensor, a: usize) -> candle_core::Result<f64> {
    let valid = (1.0 - pad.to_dtype(DType::F32)?)?.sum_all()?;
    Ok(f64::from(valid.to_scalar::<f32>()?) * a as f64)
}

/// What one part of a batch is divided by so that the losses of the parts add up to the loss
/// of the whole batch: the whole batch's unpadded action elements (L1) and samples (KL).
#[derive(Debug, Clone, Copy)]
pub(super) struct LossScale {
    /// Unpadded action elements of the whole batch.
    pub l1_elements: f64,
    /// Samples in the whole batch.
    pub samples: f64,
}

/// Scales each row of `(B, L)` to unit root-mean-square (`x · √L / ‖x‖`, all-zero rows stay
/// zero). Text encoders differ wildly in output scale (a unit-norm sentence embedding has
/// components of ~1/√L, SigLIP's pooled output tens); without this the language token enters
/// the encoder an order of magnitude weaker than the normalised state token and training
/// learns to ignore it.
pub fn rms_normalised(x: &Tensor) -> candle_core::Result<Tensor> {
    let l = x.dim(D::Minus1)? as f64;
    let norm = x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.maximum(1e-6)?;
    x.broadcast_div(&norm)? * l.sqrt()
}

/// The ACT policy. Tensor names (under the `VarBuilder` given to [`Act::new`]) follow lerobot
/// where there is an equivalent; the backbone is under `backbone.` with torchvision names.
#[derive(Debug, Clone)]
pub struct Act {
    cfg: ActConfig,
    /// `None` for a state-only policy (`cameras = 0`).
    vision: Option<Vision>,
    state_proj: Linear,
    language_proj: Option<Linear>,
    latent_proj: Linear,
    pos_1d: Tensor,
    img_pos: Tensor,
    encoder: Encoder,
    decoder: Decoder,
    queries: Tensor,
    action_head: Linear,
    cvae_cls: Tensor,
    cvae_state_proj: Linear,
    cvae_action_proj: Linear,
    cvae_pos: Tensor,
    cvae_encoder: Encoder,
    cvae_out: Linear,
}

/// The image path: backbone, projection to the hidden size, per-camera embedding.
#[derive(Debug, Clone)]
struct Vision {
    backbone: ImageBackbone,
    img_proj: Conv2d,
    camera_embed: Tensor,
}

fn shape_err(what: &str, want: &str, got: &Tensor) -> BrainError {
    BrainError::Config(format!(
        "ACT input `{what}` must be {want}, got {:?}",
        got.dims()
    ))
}

impl Act {
    /// Builds the model (validating the config first). With a fresh `VarMap` this
    /// initialises every parameter; with a loaded one it reads them.
    #[allow(clippy::needless_pass_by_value)] // candle's convention for `VarBuilder`
    pub fn new(cfg: &ActConfig, vb: VarBuilder) -> Result<Self, BrainError> {
        cfg.validate()?;
        let d = cfg.hidden;
        let dev = vb.device().clone();
        let dims = LayerDims {
            hidden: d,
            heads: cfg.heads,
            feedforward: cfg.feedforward,
            dropout: cfg.dropout as f32,
        };
        // Learned embeddings start as PyTorch's `nn.Embedding` (ACT's choice): N(0, 1), the
        // same scale as the layer-normed tokens they are added to. Measured: with N(0, 0.02)
        // the action queries stayed ~2 % of the token norm after 3000 steps and every query
        // decoded the same action — flat chunks.
        let embedding = candle_nn::Init::Randn {
            mean: 0.0,
            stdev: 1.0,
        };
        let (fh, fw) = cfg.feature_map();
        let language_proj = if cfg.language_dim > 0 {
            Some(layers::linear(
                cfg.language_dim,
                d,
                vb.pp("encoder_language_input_proj"),
            )?)
        } else {
            None
        };
        let vision = if cfg.cameras > 0 {
            Some(Vision {
                backbone: ImageBackbone::new(&cfg.backbone, vb.pp("backbone"))?,
                img_proj: candle_nn::conv2d(
                    cfg.backbone.feature_channels(),
                    d,
                    1,
                    candle_nn::Conv2dConfig::default(),
                    vb.pp("encoder_img_feat_input_proj"),
                )?,
                camera_embed: vb.get_with_hints(
                    (cfg.cameras, 1, d),
                    "encoder_camera_embed",
                    embedding,
                )?,
            })
        } else {
            None
        };
        Ok(Self {
            vision,
            state_proj: layers::linear(cfg.state_dim, d, vb.pp("encoder_robot_state_input_proj"))?,
            language_proj,
            latent_proj: layers::linear(cfg.latent, d, vb.pp("encoder_latent_input_proj"))?,
            pos_1d: vb.get_with_hints(
                (cfg.one_d_tokens(), d),
                "encoder_1d_feature_pos_embed",
                embedding,
            )?,
            img_pos: sine_2d(fh, fw, d, &dev)?,
            encoder: Encoder::new(cfg.encoder_layers, dims, vb.pp("encoder"))?,
            decoder: Decoder::new(cfg.decoder_layers, dims, vb.pp("decoder"))?,
            queries: vb.get_with_hints((cfg.chunk, d), "decoder_pos_embed", embedding)?,
            action_head: layers::linear(d, cfg.action_dim, vb.pp("action_head"))?,
            cvae_cls: vb.get_with_hints((1, 1, d), "vae_encoder_cls_embed", embedding)?,
            cvae_state_proj: layers::linear(
                cfg.state_dim,
                d,
                vb.pp("vae_encoder_robot_state_input_proj"),
            )?,
            cvae_action_proj: layers::linear(
                cfg.action_dim,
                d,
                vb.pp("vae_encoder_action_input_proj"),
            )?,
            cvae_pos: sine_1d(cfg.chunk + 2, d, &dev)?.unsqueeze(0)?,
            cvae_encoder: Encoder::new(cfg.cvae_layers, dims, vb.pp("vae_encoder"))?,
            cvae_out: layers::linear(d, 2 * cfg.latent, vb.pp("vae_encoder_latent_output_proj"))?,
            cfg: cfg.clone(),
        })
    }

    /// The configuration the model was built with.
    pub fn config(&self) -> &ActConfig {
        &self.cfg
    }

    fn check_obs(
        &self,
        state: &Tensor,
        images: &Tensor,
        language: Option<&Tensor>,
    ) -> Result<usize, BrainError> {
        let c = &self.cfg;
        let b = match state.dims() {
            &[b, s] if s == c.state_dim && b > 0 => b,
            _ => return Err(shape_err("state", &format!("(B, {})", c.state_dim), state)),
        };
        if images.dims() != [b, c.cameras, 3, c.image_height, c.image_width] {
            let want = format!(
                "({b}, {}, 3, {}, {})",
                c.cameras, c.image_height, c.image_width
            );
            return Err(shape_err("images", &want, images));
        }
        match (language, c.language_dim) {
            (None, 0) => {}
            (Some(l), n) if n > 0 => {
                if l.dims() != [b, n] {
                    return Err(shape_err("language", &format!("({b}, {n})"), l));
                }
            }
            (None, n) => {
                return Err(BrainError::Config(format!(
                    "the model expects a language embedding of size {n} but none was given"
                )));
            }
            (Some(_), _) => {
                return Err(BrainError::Config(
                    "a language embedding was given to a model without language (language_dim = 0)"
                        .into(),
                ));
            }
        }
        Ok(b)
    }

    /// CVAE encoder: `[CLS, state, actions]` with fixed sine positions and the padded actions
    /// masked out → `(mu, logvar)`, each `(B, Z)`.
    fn cvae(
        &self,
        state: &Tensor,
        actions: &Tensor,
        pad: &Tensor,
        train: bool,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let (b, d) = (state.dim(0)?, self.cfg.hidden);
        let cls = self.cvae_cls.broadcast_as((b, 1, d))?.contiguous()?;
        let st = self.cvae_state_proj.forward(state)?.unsqueeze(1)?;
        let act = self.cvae_action_proj.forward(actions)?;
        // (B, K + 2, D)
        let x = Tensor::cat(&[&cls, &st, &act], 1)?;
        let pad = pad.to_dtype(DType::F32)?;
        let pad = Tensor::cat(
            &[&Tensor::zeros((b, 2), DType::F32, pad.device())?, &pad],
            1,
        )?;
        let mask = key_padding_mask(&pad)?;
        let y = self
            .cvae_encoder
            .forward(&x, Some(&self.cvae_pos), Some(&mask), train)?;
        // (B, 2Z)
        let out = self.cvae_out.forward(&y.narrow(1, 0, 1)?.squeeze(1)?)?;
        let z = self.cfg.latent;
        Ok((out.narrow(1, 0, z)?, out.narrow(1, z, z)?))
    }

    /// Encoder + decoder from a latent `z` `(B, Z)` → actions `(B, K, A)`.
    fn decode(
        &self,
        z: &Tensor,
        state: &Tensor,
        images: &Tensor,
        language: Option<&Tensor>,
        train: bool,
    ) -> candle_core::Result<Tensor> {
        let c = &self.cfg;
        let d = c.hidden;
        let (b, cams, _, h, w) = images.dims5()?;
        let mut tokens = vec![
            self.latent_proj.forward(z)?.unsqueeze(1)?,
            self.state_proj.forward(state)?.unsqueeze(1)?,
        ];
        let language_token = match (&self.language_proj, language) {
            (Some(p), Some(l)) => Some(p.forward(&rms_normalised(l)?)?.unsqueeze(1)?),
            _ => None,
        };
        tokens.extend(language_token.clone());
        let mut positions = vec![self.pos_1d.clone()];
        if let Some(v) = &self.vision {
            // (B·C, D, h, w): the backbone and projection of the flattened camera images.
            let flat = images.reshape((b * cams, 3, h, w))?;
            let feat = v.img_proj.forward(&v.backbone.forward(&flat)?)?;
            let (_, _, fh, fw) = feat.dims4()?;
            // (B, C·h·w, D)
            tokens.push(
                feat.reshape((b, cams, d, fh * fw))?
                    .transpose(2, 3)?
                    .reshape((b, cams * fh * fw, d))?,
            );
            // (C, h·w, D) -> (C·h·w, D): the same 2-D sine table per camera, plus a learned
            // per-camera embedding so cameras are told apart.
            positions.push(
                self.img_pos
                    .unsqueeze(0)?
                    .broadcast_add(&v.camera_embed)?
                    .reshape((cams * fh * fw, d))?,
            );
        }
        // (B, S_enc, D)
        let x = Tensor::cat(&tokens, 1)?;
        // (1, S_enc, D)
        let pos = Tensor::cat(&positions, 0)?.unsqueeze(0)?;
        let memory = self.encoder.forward(&x, Some(&pos), None, train)?;
        // The decoder's input is the learned queries themselves (DETR/ACT feed zeros; with
        // zeros the first layer's value projection gets no gradient at all).
        let query_pos = self.queries.unsqueeze(0)?;
        let tgt = match &language_token {
            Some(l) if c.language_in_queries => query_pos.broadcast_add(l)?,
            _ => query_pos.broadcast_as((b, c.chunk, d))?.contiguous()?,
        };
        let y = self
            .decoder
            .forward(&tgt, &memory, &pos, &query_pos, train)?;
        self.action_head.forward(&y)
    }

    /// Training (or validation) loss: the CVAE encoder gives `(mu, logvar)`; with `train` the
    /// latent is sampled (`z = mu + exp(logvar/2)·ε`, ε from candle's generator) and dropout
    /// is on; without it `z = mu` and no dropout, so validation is deterministic.
    /// `total = masked L1 + beta · KL`.
    pub fn loss(&self, batch: &Batch, train: bool) -> Result<ActLoss, BrainError> {
        self.loss_with_noise(batch, train, None)
    }

    /// As [`Act::loss`], with the reparameterisation noise ε `(B, Z)` given by the caller
    /// (`None`: sampled when `train`, zero otherwise), for deterministic tests.
    pub fn loss_with_noise(
        &self,
        batch: &Batch,
        train: bool,
        noise: Option<&Tensor>,
    ) -> Result<ActLoss, BrainError> {
        self.loss_scaled(batch, train, noise, None)
    }

    /// The loss of `batch` as a part of a larger batch whose normalisers are `scale`
    /// (`None`: `batch` is the whole): the parts' losses (and gradients) add up to those of
    /// the whole batch.
    pub(super) fn loss_scaled(
        &self,
        batch: &Batch,
        train: bool,
        noise: Option<&Tensor>,
        scale: Option<LossScale>,
    ) -> Result<ActLoss, BrainError> {
        let c = &self.cfg;
        let b = self.check_obs(&batch.state, &batch.images, batch.language.as_ref())?;
        if batch.actions.dims() != [b, c.chunk, c.action_dim] {
            let want = format!("({b}, {}, {})", c.chunk, c.action_dim);
            return Err(shape_err("actions", &want, &batch.actions));
        }
        if batch.action_pad.dims() != [b, c.chunk] {
            return Err(shape_err(
                "action_pad",
                &format!("({b}, {})", c.chunk),
                &batch.action_pad,
            ));
        }
        let (mu, logvar) = self.cvae(&batch.state, &batch.actions, &batch.action_pad, train)?;
        let z = match noise {
            Some(eps) => {
                if eps.dims() != [b, c.latent] {
                    return Err(shape_err("noise", &format!("({b}, {})", c.latent), eps));
                }
                (&mu + (&logvar * 0.5)?.exp()?.mul(eps)?)?
            }
            None if train => {
                let eps = super::rng::randn(mu.shape(), mu.device())?;
                (&mu + (&logvar * 0.5)?.exp()?.mul(&eps)?)?
            }
            None => mu.clone(),
        };
        let pred = self.decode(
            &z,
            &batch.state,
            &batch.images,
            batch.language.as_ref(),
            train,
        )?;
        let scale = match scale {
            Some(s) => s,
            None => LossScale {
                l1_elements: unpadded_elements(&batch.action_pad, c.action_dim)?,
                samples: b as f64,
            },
        };
        let l1 = (masked_l1_sum(&pred, &batch.actions, &batch.action_pad)?
            / scale.l1_elements.max(1.0))?;
        let kl = (kl_sum(&mu, &logvar)? / scale.samples.max(1.0))?;
        let total = (&l1 + (&kl * c.beta)?)?;
        Ok(ActLoss {
            total,
            l1: l1.to_scalar::<f32>()?,
            kl: kl.to_scalar::<f32>()?,
        })
    }

    /// Inference: `z = 0`, no CVAE encoder, no dropout. state `(B, S)`, images
    /// `(B, C, 3, H, W)`, language `(B, L)` → actions `(B, K, A)` (normalised).
    pub fn predict(
        &self,
        state: &Tensor,
        images: &Tensor,
        language: Option<&Tensor>,
    ) -> Result<Tensor, BrainError> {
        let b = self.check_obs(state, images, language)?;
        let z = Tensor::zeros((b, self.cfg.latent), DType::F32, state.device())?;
        Ok(self.decode(&z, state, images, language, false)?)
    }
}

/// Trainable variables of a `VarMap`: all but the frozen batch-norm statistics. Give these,
/// not `VarMap::all_vars()`, to the optimiser (AdamW skips variables without a gradient
/// anyway, so both work, but this is explicit).
pub fn trainable_vars(varmap: &VarMap) -> Vec<(String, candle_core::Var)> {
    let data = varmap
        .data()
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let mut v: Vec<_> = data
        .iter()
        .filter(|(n, _)| !is_frozen(n))
        .map(|(n, v)| (n.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Number of scalar parameters: `(trainable, frozen)`.
pub fn parameter_count(varmap: &VarMap) -> (usize, usize) {
    let data = varmap
        .data()
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    data.iter().fold((0, 0), |(t, f), (n, v)| {
        if is_frozen(n) {
            (t, f + v.elem_count())
        } else {
            (t + v.elem_count(), f)
        }
    })
}

/// Initialises the ResNet-18 backbone of a model built on `varmap` (names under `prefix`,
/// normally `"backbone."`) from a torchvision or timm ResNet-18 safetensors file (`conv1.weight`,
/// `bn1.running_mean`, `layer1.0.conv1.weight`, ...; `fc.*` and `num_batches_tracked` are
/// ignored). Every backbone tensor must be present with the right shape. Returns how many
/// tensors were set.
pub fn load_torchvision_resnet18(
    varmap: &VarMap,
    path: &Path,
    prefix: &str,
) -> Result<usize, BrainError> {
    let data = varmap
        .data()
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let Some(dev) = data.values().next().map(|v| v.device().clone()) else {
        return Err(BrainError::Checkpoint(
            "the model has no variables yet".into(),
        ));
    };
    let file = candle_core::safetensors::load(path, &dev).map_err(|e| {
        BrainError::Checkpoint(format!(
            "{}: cannot read ResNet-18 weights: {e}",
            path.display()
        ))
    })?;
    let mut n = 0;
    for (name, var) in data.iter() {
        let Some(key) = name.strip_prefix(prefix) else {
            continue;
        };
        let Some(t) = file.get(key) else {
            return Err(BrainError::Checkpoint(format!(
                "{}: missing tensor `{key}` (is this a torchvision/timm ResNet-18?)",
                path.display()
            )));
        };
        if t.dims() != var.dims() {
            return Err(BrainError::Checkpoint(format!(
                "{}: tensor `{key}` has shape {:?}, the model expects {:?}",
                path.display(),
                t.dims(),
                var.dims()
            )));
        }
        var.set(&t.to_dtype(var.dtype())?)?;
        n += 1;
    }
    if n == 0 {
        return Err(BrainError::Checkpoint(format!(
            "no variables under `{prefix}`: build the model with a ResNet18 backbone first"
        )));
    }
    Ok(n)
}
