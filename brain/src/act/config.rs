//! ACT hyper-parameters: the two named configurations and their validation.

use crate::BrainError;

/// The image backbone of the policy.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub enum Backbone {
    /// torchvision's ResNet-18 up to `layer4` (512 channels, stride 32). Batch norm is frozen
    /// in eval semantics: the running statistics are constants, the affine parameters train.
    /// Tensor names follow torchvision (`conv1`, `bn1`, `layer1.0.conv1`, ...,
    /// `layer4.1.bn2`, `layerN.0.downsample.0/1`) under `backbone.`, so a torchvision
    /// safetensors file can initialise it (see [`super::load_torchvision_resnet18`]).
    ResNet18,
    /// A small ResNet-style CNN for CPU training from scratch: a 3×3 stride-2 stem with
    /// `channels[0]` channels, then one basic residual block per entry of `channels`, each with
    /// stride 2. Group normalisation (built from primitives, so it backpropagates) instead of
    /// batch norm. Total stride `2^(1 + channels.len())`.
    Narrow {
        /// Output channels of each stage; the last one is the feature width.
        channels: Vec<usize>,
    },
}

impl Backbone {
    /// Total spatial reduction factor (input size / feature-map size).
    pub fn stride(&self) -> usize {
        match self {
            Self::ResNet18 => 32,
            Self::Narrow { channels } => 1 << (1 + channels.len()),
        }
    }

    /// Channels of the final feature map.
    pub fn feature_channels(&self) -> usize {
        match self {
            Self::ResNet18 => 512,
            Self::Narrow { channels } => channels.last().copied().unwrap_or(0),
        }
    }
}

/// ACT hyper-parameters. The last four fields are filled from the data, not by the user; they
/// are still serialised so that a checkpoint describes itself.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActConfig {
    /// Transformer width (d_model).
    pub hidden: usize,
    /// Attention heads; must divide `hidden`.
    pub heads: usize,
    /// Layers of the transformer encoder.
    pub encoder_layers: usize,
    /// Layers of the transformer decoder (all of them are used).
    pub decoder_layers: usize,
    /// Layers of the CVAE (style) encoder, used in training only.
    pub cvae_layers: usize,
    /// Width of the feed-forward blocks.
    pub feedforward: usize,
    /// Actions predicted per chunk (K).
    pub chunk: usize,
    /// Size of the CVAE latent z.
    pub latent: usize,
    /// Weight of the KL term in the loss (β).
    pub beta: f64,
    /// AdamW learning rate.
    pub lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Dropout probability in the transformer (training only).
    pub dropout: f64,
    /// Training batch size.
    pub batch: usize,
    /// Image backbone.
    pub backbone: Backbone,
    /// Camera image height in pixels.
    pub image_height: usize,
    /// Camera image width in pixels.
    pub image_width: usize,
    /// Number of cameras (from the data, or the cameras chosen with `train --cameras`).
    /// 0 is a state-only policy: no image backbone, no image tokens.
    pub cameras: usize,
    /// Size of the follower state vector S (from the data).
    pub state_dim: usize,
    /// Size of one action A (from the data).
    pub action_dim: usize,
    /// Size of the language embedding L; 0 = no language token (Bi-ACT).
    pub language_dim: usize,
    /// Also add the projected language token to every decoder query (the decoder's input),
    /// not only to the encoder's tokens, so that each action of the chunk sees the
    /// instruction directly (on in `cpu`, off in `paper`, which keeps the paper's wiring).
    /// `false` in checkpoints written before the field existed.
    #[serde(default)]
    pub language_in_queries: bool,
}

impl Default for ActConfig {
    fn default() -> Self {
        Self::cpu()
    }
}

impl ActConfig {
    /// The paper's configuration: hidden 512, 8 heads, 4 encoder / 7 decoder layers, 4 CVAE
    /// layers, feed-forward 3200, chunk 100, latent 32, β 10, AdamW lr 1e-5, weight decay
    /// 1e-4, dropout 0.1, batch 8, ResNet-18 at 240×320.
    pub fn paper() -> Self {
        Self {
            hidden: 512,
            heads: 8,
            encoder_layers: 4,
            decoder_layers: 7,
            cvae_layers: 4,
            feedforward: 3200,
            chunk: 100,
            latent: 32,
            beta: 10.0,
            lr: 1e-5,
            weight_decay: 1e-4,
            dropout: 0.1,
            batch: 8,
            backbone: Backbone::ResNet18,
            image_height: 240,
            image_width: 320,
            cameras: 0,
            state_dim: 0,
            action_dim: 0,
            language_dim: 0,
            language_in_queries: false,
        }
    }

    /// The CPU demo configuration (the default): the paper's architecture, narrowed so that the
    /// demo trains in minutes on 2 cores. Width 128 with 2 heads (64 per head), 2 encoder,
    /// 2 decoder and 2 CVAE layers, feed-forward 256, chunk 50 (0.5 s at 100 Hz: measured
    /// against 20, the policy starts moving from rest in closed loop instead of stalling, and
    /// separates the instructions' onset grip more, 0.017 / 0.096 N·m), latent 16,
    /// β 1000, lr 3e-4 (higher than the paper's because the model is small and trained from
    /// scratch; measured on 3 + 3 paired demonstrations after 1000 steps, in an experiment with
    /// a zero decoder input: validation L1 0.19 and chunks that begin to follow the motion,
    /// against 0.32 and flat chunks at 1e-4), weight decay 1e-4, dropout 0.1, batch 8.
    ///
    /// β is 100× the paper's because at β 10 the CVAE latent — which sees the recorded chunk,
    /// grip force included — carries the instruction's force level in training, so the decoder
    /// has no reason to read the language token, and at inference (z = 0) both instructions get
    /// the same grip. Measured (2 + 2 paired demonstrations, grip-transition share 0.5, 3000
    /// steps, held-out onsets): predicted grip 0.0134 / 0.0349 N·m soft / strong at β 10 in one
    /// run and 0.0216 / 0.0216 in another; 0.0144 / 0.0643 at β 1000, with lower validation
    /// L1. The backbone is `Narrow [16, 32, 64]`
    /// on 64×64 images: stride 16, so each camera gives 4×4 = 16 image tokens; the language
    /// token is one of only a few dozen tokens and so keeps a large share of the attention.
    ///
    /// `language_in_queries` is on: the language token is also added to every decoder query.
    /// With it only in the encoder, whether a 3000-step training reads the instruction at all
    /// was a matter of the seed: on the demo's 3 + 3 demonstrations (`hashed`, validation
    /// pair's grasp onsets, seeds 0, 1, 2, 3) the predicted grip was 0.054 / 0.054,
    /// 0.020 / 0.078, 0.051 / 0.051 and 0.044 / 0.044 N·m soft / strong; with it
    /// 0.032 / 0.066, 0.022 / 0.068, 0.023 / 0.071 and 0.030 / 0.059.
    pub fn cpu() -> Self {
        Self {
            hidden: 128,
            heads: 2,
            encoder_layers: 2,
            decoder_layers: 2,
            cvae_layers: 2,
            feedforward: 256,
            chunk: 50,
            latent: 16,
            beta: 1000.0,
            lr: 3e-4,
            weight_decay: 1e-4,
            dropout: 0.1,
            batch: 8,
            backbone: Backbone::Narrow {
                channels: vec![16, 32, 64],
            },
            image_height: 64,
            image_width: 64,
            cameras: 0,
            state_dim: 0,
            action_dim: 0,
            language_dim: 0,
            language_in_queries: true,
        }
    }

    /// A named configuration: `paper` or `cpu`.
    pub fn named(name: &str) -> Result<Self, BrainError> {
        match name {
            "paper" => Ok(Self::paper()),
            "cpu" => Ok(Self::cpu()),
            other => Err(BrainError::Config(format!(
                "unknown ACT configuration `{other}`: use `cpu` or `paper`"
            ))),
        }
    }

    /// Feature-map size `(h, w)` of one camera image: every stride-2 stage (3×3 or 7×7 conv
    /// with padding, or 3×3 max-pool with padding 1) maps a side `n` to `ceil(n / 2)`, as in
    /// torchvision.
    pub fn feature_map(&self) -> (usize, usize) {
        let halvings = self.backbone.stride().trailing_zeros();
        let reduce = |mut n: usize| {
            for _ in 0..halvings {
                n = n.div_ceil(2);
            }
            n
        };
        (reduce(self.image_height), reduce(self.image_width))
    }

    /// Number of image tokens per camera.
    pub fn image_tokens_per_camera(&self) -> usize {
        let (h, w) = self.feature_map();
        h * w
    }

    /// Length of the transformer encoder's input: latent, state, language (if any) and the
    /// image tokens of all cameras.
    pub fn encoder_tokens(&self) -> usize {
        self.one_d_tokens() + self.cameras * self.image_tokens_per_camera()
    }

    /// Number of 1-D (non-image) encoder tokens: latent, state and language (if any).
    pub fn one_d_tokens(&self) -> usize {
        2 + usize::from(self.language_dim > 0)
    }

    /// Checks that the configuration is consistent; the message names the offending field.
    pub fn validate(&self) -> Result<(), BrainError> {
        let bad = |msg: String| Err(BrainError::Config(msg));
        for (name, v) in [
            ("hidden", self.hidden),
            ("heads", self.heads),
            ("encoder_layers", self.encoder_layers),
            ("decoder_layers", self.decoder_layers),
            ("cvae_layers", self.cvae_layers),
            ("feedforward", self.feedforward),
            ("chunk", self.chunk),
            ("latent", self.latent),
            ("batch", self.batch),
            ("image_height", self.image_height),
            ("image_width", self.image_width),
            ("state_dim", self.state_dim),
            ("action_dim", self.action_dim),
        ] {
            if v == 0 {
                return bad(format!(
                    "`{name}` must be at least 1 (state_dim and action_dim come from the data)"
                ));
            }
        }
        if !self.hidden.is_multiple_of(self.heads) {
            return bad(format!(
                "`hidden` ({}) must be divisible by `heads` ({})",
                self.hidden, self.heads
            ));
        }
        if !self.hidden.is_multiple_of(2) {
            return bad(format!(
                "`hidden` ({}) must be even for the 2-D sine position embedding",
                self.hidden
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("`dropout` ({}) must be in [0, 1)", self.dropout));
        }
        if !(self.beta.is_finite() && self.beta >= 0.0) {
            return bad(format!("`beta` ({}) must be finite and ≥ 0", self.beta));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad(format!("`lr` ({}) must be finite and > 0", self.lr));
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad(format!(
                "`weight_decay` ({}) must be finite and ≥ 0",
                self.weight_decay
            ));
        }
        if let Backbone::Narrow { channels } = &self.backbone {
            if channels.is_empty() {
                return bad("`backbone.Narrow.channels` must have at least one stage".into());
            }
            if channels.len() > 8 {
                return bad(format!(
                    "`backbone.Narrow.channels` has {} stages; at most 8 are supported",
                    channels.len()
                ));
            }
            if let Some(i) = channels.iter().position(|&c| c == 0) {
                return bad(format!(
                    "`backbone.Narrow.channels[{i}]` must be at least 1"
                ));
            }
        }
        let s = self.backbone.stride();
        for (name, v) in [
            ("image_height", self.image_height),
            ("image_width", self.image_width),
        ] {
            if v < s {
                return bad(format!(
                    "`{name}` ({v}) is smaller than the backbone's total stride ({s})"
                ));
            }
        }
        Ok(())
    }
}
