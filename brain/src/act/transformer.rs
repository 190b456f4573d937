//! Post-norm transformer encoder and decoder, as ACT (DETR-style: position embeddings are added
//! to queries and keys in every layer, not to values).
// candle's convention: a `VarBuilder` is passed by value (it is a cheap handle).
#![allow(clippy::needless_pass_by_value)]

use candle_core::Tensor;
use candle_nn::VarBuilder;

use super::layers::{self, Attention, FeedForward, LayerNorm, dropout};

/// Post-norm residual connection: `norm(x + dropout(y))`.
fn add_norm(
    norm: &LayerNorm,
    x: &Tensor,
    y: &Tensor,
    p: f32,
    train: bool,
) -> candle_core::Result<Tensor> {
    norm.forward(&(x + dropout(y, p, train)?)?)
}

/// Width, heads, feed-forward width and dropout of one layer.
#[derive(Debug, Clone, Copy)]
pub struct LayerDims {
    /// d_model.
    pub hidden: usize,
    /// Attention heads.
    pub heads: usize,
    /// Feed-forward width.
    pub feedforward: usize,
    /// Dropout probability (training only).
    pub dropout: f32,
}

fn add_pos(x: &Tensor, pos: Option<&Tensor>) -> candle_core::Result<Tensor> {
    match pos {
        Some(p) => layers::add_rows(x, p),
        None => Ok(x.clone()),
    }
}

/// One encoder layer: self-attention, then feed-forward, each followed by residual + norm.
#[derive(Debug, Clone)]
struct EncoderLayer {
    attn: Attention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    dropout: f32,
}

impl EncoderLayer {
    fn new(d: LayerDims, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            attn: Attention::new(d.hidden, d.heads, d.dropout, vb.pp("self_attn"))?,
            ff: FeedForward::new(d.hidden, d.feedforward, d.dropout, vb.pp("ff"))?,
            norm1: LayerNorm::new(d.hidden, vb.pp("norm1"))?,
            norm2: LayerNorm::new(d.hidden, vb.pp("norm2"))?,
            dropout: d.dropout,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        pos: Option<&Tensor>,
        mask: Option<&Tensor>,
        train: bool,
    ) -> candle_core::Result<Tensor> {
        let qk = add_pos(x, pos)?;
        let a = self.attn.forward(&qk, &qk, x, mask, train)?;
        let x = add_norm(&self.norm1, x, &a, self.dropout, train)?;
        let f = self.ff.forward(&x, train)?;
        add_norm(&self.norm2, &x, &f, self.dropout, train)
    }
}

/// A stack of post-norm encoder layers (no final norm, as ACT with `pre_norm = false`).
#[derive(Debug, Clone)]
pub struct Encoder {
    layers: Vec<EncoderLayer>,
}

impl Encoder {
    /// `n` layers named `layers.{i}`.
    pub fn new(n: usize, d: LayerDims, vb: VarBuilder) -> candle_core::Result<Self> {
        let layers = (0..n)
            .map(|i| EncoderLayer::new(d, vb.pp(format!("layers.{i}"))))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self { layers })
    }

    /// x `(B, S, D)`, pos broadcastable to `(B, S, D)`, optional additive key mask
    /// `(B, 1, 1, S)` → `(B, S, D)`.
    pub fn forward(
        &self,
        x: &Tensor,
        pos: Option<&Tensor>,
        mask: Option<&Tensor>,
        train: bool,
    ) -> candle_core::Result<Tensor> {
        let mut x = x.clone();
        for l in &self.layers {
            x = l.forward(&x, pos, mask, train)?;
        }
        Ok(x)
    }
}

/// One decoder layer: self-attention over the queries, cross-attention into the encoder
/// memory, feed-forward; each followed by residual + norm.
#[derive(Debug, Clone)]
struct DecoderLayer {
    self_attn: Attention,
    cross_attn: Attention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    dropout: f32,
}

impl DecoderLayer {
    fn new(d: LayerDims, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            self_attn: Attention::new(d.hidden, d.heads, d.dropout, vb.pp("self_attn"))?,
            cross_attn: Attention::new(d.hidden, d.heads, d.dropout, vb.pp("cross_attn"))?,
            ff: FeedForward::new(d.hidden, d.feedforward, d.dropout, vb.pp("ff"))?,
            norm1: LayerNorm::new(d.hidden, vb.pp("norm1"))?,
            norm2: LayerNorm::new(d.hidden, vb.pp("norm2"))?,
            norm3: LayerNorm::new(d.hidden, vb.pp("norm3"))?,
            dropout: d.dropout,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        memory_pos: &Tensor,
        query_pos: &Tensor,
        train: bool,
    ) -> candle_core::Result<Tensor> {
        let qk = layers::add_rows(x, query_pos)?;
        let a = self.self_attn.forward(&qk, &qk, x, None, train)?;
        let x = add_norm(&self.norm1, x, &a, self.dropout, train)?;
        let q = layers::add_rows(&x, query_pos)?;
        let k = layers::add_rows(memory, memory_pos)?;
        let a = self.cross_attn.forward(&q, &k, memory, None, train)?;
        let x = add_norm(&self.norm2, &x, &a, self.dropout, train)?;
        let f = self.ff.forward(&x, train)?;
        add_norm(&self.norm3, &x, &f, self.dropout, train)
    }
}

/// A stack of post-norm decoder layers followed by a final layer norm (as ACT). All layers are
/// used (the original ACT code used only the first one of its seven).
#[derive(Debug, Clone)]
pub struct Decoder {
    layers: Vec<DecoderLayer>,
    norm: LayerNorm,
}

impl Decoder {
    /// `n` layers named `layers.{i}` and a final `norm`.
    pub fn new(n: usize, d: LayerDims, vb: VarBuilder) -> candle_core::Result<Self> {
        let layers = (0..n)
            .map(|i| DecoderLayer::new(d, vb.pp(format!("layers.{i}"))))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self {
            layers,
            norm: LayerNorm::new(d.hidden, vb.pp("norm"))?,
        })
    }

    /// x `(B, K, D)`, memory `(B, S, D)`, memory_pos broadcastable to `(B, S, D)`, query_pos
    /// broadcastable to `(B, K, D)` → `(B, K, D)`.
    pub fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        memory_pos: &Tensor,
        query_pos: &Tensor,
        train: bool,
    ) -> candle_core::Result<Tensor> {
        let mut x = x.clone();
        for l in &self.layers {
            x = l.forward(&x, memory, memory_pos, query_pos, train)?;
        }
        self.norm.forward(&x)
    }
}
