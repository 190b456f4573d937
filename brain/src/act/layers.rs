//! Building blocks that backpropagate: layer norm, group norm, attention, feed-forward and the
//! fixed sine position embeddings.
//!
//! Only differentiable operations are used in anything trained: candle primitives and the
//! custom ops of `act::ops`, which have their own backward passes (layer norm, softmax and
//! group norm among them) — not candle's fused `softmax_last_dim` or `LayerNorm::forward`,
//! which silently detach the graph (see `shared/NOTES.md`).
// candle's convention: a `VarBuilder` is passed by value (it is a cheap handle).
#![allow(clippy::needless_pass_by_value)]

use super::matmul::{matmul, split_map};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

/// Layer-norm epsilon (PyTorch's default).
const LN_EPS: f32 = 1e-5;

pub use super::ops::add_rows;

/// A fully connected layer `y = x Wᵀ + b` on `(.., in)` inputs, PyTorch names (`weight`
/// `(out, in)`, `bias` `(out)`) and candle's/PyTorch's initialisation; the bias is added with
/// [`add_rows`].
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
}

/// A [`Linear`] layer from `in_dim` to `out_dim` features.
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> candle_core::Result<Linear> {
    let weight = vb.get_with_hints(
        (out_dim, in_dim),
        "weight",
        candle_nn::init::DEFAULT_KAIMING_NORMAL,
    )?;
    let bound = 1.0 / (in_dim as f64).sqrt();
    let bias = vb.get_with_hints(
        out_dim,
        "bias",
        candle_nn::Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?;
    Ok(Linear { weight, bias })
}

impl Linear {
    /// `(.., in) -> (.., out)`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dims = x.dims();
        let in_dim = dims[dims.len() - 1];
        let n = x.elem_count() / in_dim.max(1);
        let y = matmul(&x.reshape((n, in_dim))?, &self.weight.t()?)?;
        let y = add_rows(&y, &self.bias)?;
        let mut out = dims.to_vec();
        if let Some(last) = out.last_mut() {
            *last = self.weight.dim(0)?;
        }
        y.reshape(out)
    }
}

/// Layer norm over the last dimension, built from primitives so it backpropagates.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    /// `weight` (ones) and `bias` (zeros) of size `dim`, PyTorch names.
    pub fn new(dim: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", candle_nn::init::ONE)?,
            bias: vb.get_with_hints(dim, "bias", candle_nn::init::ZERO)?,
        })
    }

    /// `(.., D) -> (.., D)`: one custom op ([`super::ops::layer_norm`]) forward and backward.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        super::ops::layer_norm(x, &self.weight, &self.bias, LN_EPS)
    }
}

/// Group norm over channels-first maps `(C, N, H, W)`, built from primitives so it backpropagates.
#[derive(Debug, Clone)]
pub struct GroupNorm {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
}

impl GroupNorm {
    /// The largest group count ≤ 8 that divides `channels`.
    pub fn new(channels: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let groups = (1..=8.min(channels))
            .rev()
            .find(|&g| channels.is_multiple_of(g))
            .unwrap_or(1);
        Ok(Self {
            weight: vb.get_with_hints(channels, "weight", candle_nn::init::ONE)?,
            bias: vb.get_with_hints(channels, "bias", candle_nn::init::ZERO)?,
            groups,
        })
    }

    /// Group norm on channels-first maps `(C, N, H, W) -> (C, N, H, W)`, one custom op
    /// ([`super::ops::group_norm`]) forward and backward.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        super::ops::group_norm(x, &self.weight, &self.bias, self.groups, f64::from(LN_EPS))
    }
}

/// Dropout that is active only when `train` is true and `p > 0`.
pub fn dropout(x: &Tensor, p: f32, train: bool) -> candle_core::Result<Tensor> {
    if train && p > 0.0 {
        x * super::rng::dropout_mask(x.shape(), p, x.device())?
    } else {
        Ok(x.clone())
    }
}

/// Multi-head attention with separate q/k/v/out projections.
#[derive(Debug, Clone)]
pub struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    heads: usize,
    dropout: f32,
}

impl Attention {
    /// `hidden` wide, `heads` heads (`hidden % heads == 0`, checked by the config).
    pub fn new(
        hidden: usize,
        heads: usize,
        dropout: f32,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            q: linear(hidden, hidden, vb.pp("q_proj"))?,
            k: linear(hidden, hidden, vb.pp("k_proj"))?,
            v: linear(hidden, hidden, vb.pp("v_proj"))?,
            out: linear(hidden, hidden, vb.pp("out_proj"))?,
            heads,
            dropout,
        })
    }

    /// q `(B, Sq, D)`, k and v `(B, Sk, D)`, optional additive key mask `(B, 1, 1, Sk)` (as
    /// [`key_padding_mask`] makes: 0 = attend, a large negative number = ignore) →
    /// `(B, Sq, D)`.
    pub fn forward(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        mask: Option<&Tensor>,
        train: bool,
    ) -> candle_core::Result<Tensor> {
        let (b, _, d) = q.dims3()?;
        let sk = k.dim(1)?;
        let dh = d / self.heads;
        let scale = 1.0 / (dh as f64).sqrt();
        // (B, S, D); head h is the column block h·Dh..(h+1)·Dh, used in place (a strided
        // view that the matrix products read directly) instead of a (B, H, S, Dh) copy.
        let q = self.q.forward(q)?;
        let k = self.k.forward(k)?;
        let v = self.v.forward(v)?;
        // The mask as (B, 1, Sk), shared by the heads.
        let mask = match mask {
            Some(m) => Some(m.reshape((m.dim(0)?, 1, sk))?),
            None => None,
        };
        // The heads are independent: side by side when the products are split over threads
        // (a single robot's pass, `split_map`), each too small to split itself.
        let head_ids: Vec<usize> = (0..self.heads).collect();
        let mut heads = split_map(&head_ids, 1, |&h| {
            let qh = q.narrow(2, h * dh, dh)?;
            let kh = k.narrow(2, h * dh, dh)?;
            let vh = v.narrow(2, h * dh, dh)?;
            // (B, Sq, Sk)
            let mut scores = (matmul(&qh, &kh.t()?)? * scale)?;
            if let Some(m) = &mask {
                scores = scores.broadcast_add(m)?;
            }
            let attn = super::ops::softmax_last_dim(&scores)?;
            let attn = dropout(&attn, self.dropout, train)?;
            matmul(&attn, &vh)
        })?;
        // (B, Sq, D)
        let y = if heads.len() == 1 {
            heads.remove(0)
        } else {
            Tensor::cat(&heads, 2)?
        };
        debug_assert_eq!(y.dim(0)?, b);
        self.out.forward(&y)
    }
}

/// Two-layer ReLU feed-forward block (ACT's default activation).
#[derive(Debug, Clone)]
pub struct FeedForward {
    fc1: Linear,
    fc2: Linear,
    dropout: f32,
}

impl FeedForward {
    /// `hidden -> feedforward -> hidden`.
    pub fn new(
        hidden: usize,
        feedforward: usize,
        dropout: f32,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            fc1: linear(hidden, feedforward, vb.pp("linear1"))?,
            fc2: linear(feedforward, hidden, vb.pp("linear2"))?,
            dropout,
        })
    }

    /// `(B, S, D) -> (B, S, D)`.
    pub fn forward(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let h = self.fc1.forward(x)?.relu()?;
        let h = dropout(&h, self.dropout, train)?;
        self.fc2.forward(&h)
    }
}

/// Fixed 1-D sinusoidal table `(n, dim)`: even channels `sin(p / 10000^(2⌊i/2⌋/dim))`, odd
/// channels the cosine (as ACT's CVAE encoder).
pub fn sine_1d(n: usize, dim: usize, dev: &Device) -> candle_core::Result<Tensor> {
    let mut data = Vec::with_capacity(n * dim);
    for p in 0..n {
        for i in 0..dim {
            let angle = p as f64 / 10000f64.powf((2 * (i / 2)) as f64 / dim as f64);
            data.push(if i.is_multiple_of(2) {
                angle.sin()
            } else {
                angle.cos()
            } as f32);
        }
    }
    Tensor::from_vec(data, (n, dim), dev)
}

/// Fixed 2-D sine position embedding `(h·w, hidden)` for a feature map, in row-major token
/// order, as DETR/ACT: the first `hidden/2` channels encode the row, the rest the column;
/// coordinates are normalised to `(0, 2π]`, frequencies `10000^(2⌊i/2⌋/(hidden/2))`,
/// interleaved sine (even) and cosine (odd).
pub fn sine_2d(h: usize, w: usize, hidden: usize, dev: &Device) -> candle_core::Result<Tensor> {
    let half = hidden / 2;
    let two_pi = std::f64::consts::TAU;
    let eps = 1e-6;
    let enc = |pos: f64, i: usize| {
        let a = pos / 10000f64.powf((2 * (i / 2)) as f64 / half as f64);
        if i.is_multiple_of(2) {
            a.sin()
        } else {
            a.cos()
        }
    };
    let mut data = Vec::with_capacity(h * w * hidden);
    for y in 0..h {
        let py = (y + 1) as f64 / (h as f64 + eps) * two_pi;
        for x in 0..w {
            let px = (x + 1) as f64 / (w as f64 + eps) * two_pi;
            for i in 0..half {
                data.push(enc(py, i) as f32);
            }
            for i in 0..(hidden - half) {
                data.push(enc(px, i) as f32);
            }
        }
    }
    Tensor::from_vec(data, (h * w, hidden), dev)
}

/// Additive key mask `(B, 1, 1, S)` from a padding indicator `(B, S)` (1 = padded):
/// 0 where attended, -1e9 where padded (its softmax weight is exactly 0 in f32).
pub fn key_padding_mask(pad: &Tensor) -> candle_core::Result<Tensor> {
    let (b, s) = pad.dims2()?;
    (pad.to_dtype(DType::F32)? * -1e9)?.reshape((b, 1, 1, s))
}
