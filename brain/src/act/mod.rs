//! ACT (Action Chunking with Transformers) policy in candle, as DESIGN §7.
//!
//! - A CVAE ("style") encoder over `[CLS, follower state, action chunk]` gives `(mu, logvar)`
//!   of a latent z; it runs in training only (z = 0 at inference).
//! - A transformer encoder over `[latent token, follower-state token, language token (when
//!   `language_dim > 0`), image feature tokens]`: 1-D tokens get learned position embeddings,
//!   image tokens a fixed 2-D sine embedding (plus a learned per-camera embedding).
//! - A transformer decoder with `chunk` learned queries and a linear action head.
//! - Loss: L1 on the normalised action chunk, padded positions excluded, plus β·KL.
//!
//! Everything trained uses differentiable operations only (candle primitives and custom ops
//! with their own backward passes: im2col, Winograd's transforms, norms, softmax, max-pool): some fused candle ops silently detach the graph, and a unit test checks that
//! every trainable parameter receives a non-zero gradient.
//!
//! Usage:
//! ```ignore
//! let varmap = candle_nn::VarMap::new();
//! let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
//! let act = Act::new(&cfg, vb)?;
//! let mut opt = candle_nn::AdamW::new(
//!     trainable_vars(&varmap).into_iter().map(|(_, v)| v).collect(),
//!     ParamsAdamW { lr: cfg.lr, weight_decay: cfg.weight_decay, ..Default::default() },
//! )?;
//! let loss = act.loss(&batch, true)?;
//! opt.backward_step(&loss.total)?;
//! let chunk = act.predict(&state, &images, language.as_ref())?; // (B, K, A)
//! ```

mod backbone;
mod config;
mod layers;
mod matmul;
mod model;
mod ops;
mod parallel;
pub mod rng;
mod transformer;
mod winograd;

#[cfg(test)]
mod tests;

pub use backbone::is_frozen;
pub use config::{ActConfig, Backbone};
pub use model::{
    Act, ActLoss, Batch, kl_divergence, load_torchvision_resnet18, masked_l1, parameter_count,
    trainable_vars,
};
pub use parallel::{PartsLoss, default_workers, split};
