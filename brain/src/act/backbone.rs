//! Image backbones: torchvision ResNet-18 up to `layer4` with frozen batch norm, and a narrow
//! ResNet-style CNN with group norm for CPU training from scratch.
// candle's convention: a `VarBuilder` is passed by value (it is a cheap handle).
#![allow(clippy::needless_pass_by_value)]

use candle_core::{DType, Tensor};
use candle_nn::VarBuilder;

use super::config::Backbone;
use super::layers::GroupNorm;
use super::matmul::{matmul, product_threads, split_map};
use super::ops::{add_relu, channel_affine, im2col, max_pool_3x3_s2};
use super::winograd::conv3x3;

/// Whether a 3×3 stride-1 convolution over `(C, N, H, W)` is faster as Winograd's
/// ([`conv3x3`]) than as im2col's: its 16 products are `(K × C) · (C × T)` with `T` the
/// 2×2 tiles, and its weight transform costs `16·K·C` whatever the map's size, so it pays
/// for wide channels over many tiles. Measured (one thread, forward / forward + backward):
/// ResNet-18's layer 1 (64 channels, 60×80) 7.2 / 27.8 → 5.0 / 16.1 ms for one image and
/// 90 / 790 → 66 / 250 ms for 12, layer 4 (512, 8×10: 20 tiles) 5.8 / 23.6 → 10.6 / 41.2 ms
/// for one image but 67 / 187 → 33 / 121 ms for 12; the narrow CNN's 16–64 channels about
/// even.
fn winograd_pays(c: usize, n: usize, h: usize, w: usize) -> bool {
    c >= 64 && n * h.div_ceil(2) * w.div_ceil(2) >= 128
}

/// Batch-norm epsilon (torchvision's default).
const BN_EPS: f64 = 1e-5;

/// ImageNet channel means and standard deviations, applied to `[0, 1]` images.
const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// A 2-D convolution without bias, computed as im2col ([`im2col`]: one pass over the input,
/// padding included) times the `(C_out, C_in·k·k)` weight matrix: one GEMM forward, and a
/// backward pass of GEMMs and one col2im. Measured faster than candle's `conv2d`, whose CPU
/// backward runs a direct transposed convolution. A 3×3 stride-1 convolution over wide maps
/// is Winograd's instead ([`conv3x3`], [`winograd_pays`]): 2.25× fewer multiplies. The
/// weight is `(C_out, C_in, k, k)` under `weight`, as torchvision stores it.
#[derive(Debug, Clone)]
struct Conv {
    weight: Tensor,
    stride: usize,
    padding: usize,
}

fn conv(
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    padding: usize,
    vb: VarBuilder,
) -> candle_core::Result<Conv> {
    let weight = vb.get_with_hints(
        (cout, cin, k, k),
        "weight",
        candle_nn::init::DEFAULT_KAIMING_NORMAL,
    )?;
    Ok(Conv {
        weight,
        stride,
        padding,
    })
}

impl Conv {
    /// Channels-first-batch-second layout: `(C_in, N, H, W)` → `(C_out, N, H_o, W_o)`
    /// (contiguous), `H_o = (H + 2p − k) / s + 1`. In this layout the columns are
    /// `(C_in·k·k, N·H_o·W_o)` and the product is one plain matrix multiplication whose
    /// result needs no transpose.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (cin, n, h, w) = x.dims4()?;
        let (cout, wcin, k, _) = self.weight.dims4()?;
        if wcin != cin {
            return Err(candle_core::Error::Msg(format!(
                "convolution takes {wcin} channels, got {cin}"
            )));
        }
        if (k, self.stride, self.padding) == (3, 1, 1) && winograd_pays(cin, n, h, w) {
            return conv3x3(x, &self.weight);
        }
        let ho = (h + 2 * self.padding - k) / self.stride + 1;
        let wo = (w + 2 * self.padding - k) / self.stride + 1;
        let cols = im2col(x, k, self.stride, self.padding)?;
        let y = matmul(&self.weight.reshape((cout, cin * k * k))?, &cols)?;
        y.reshape((cout, n, ho, wo))
    }
}

/// Batch norm in eval semantics: `running_mean` and `running_var` are constants (detached,
/// so they never receive a gradient and an optimiser leaves them alone); `weight` and `bias`
/// train.
#[derive(Debug, Clone)]
struct FrozenBatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
}

impl FrozenBatchNorm {
    fn new(c: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(c, "weight", candle_nn::init::ONE)?,
            bias: vb.get_with_hints(c, "bias", candle_nn::init::ZERO)?,
            running_mean: vb
                .get_with_hints(c, "running_mean", candle_nn::init::ZERO)?
                .detach(),
            running_var: vb
                .get_with_hints(c, "running_var", candle_nn::init::ONE)?
                .detach(),
        })
    }

    /// `(C, N, H, W) -> (C, N, H, W)`, then a ReLU when `relu`: one pass
    /// ([`channel_affine`]) with the per-channel scale and shift the statistics give.
    fn forward(&self, x: &Tensor, relu: bool) -> candle_core::Result<Tensor> {
        let inv_std = (self.running_var.clone() + BN_EPS)?.sqrt()?.recip()?;
        let scale = self.weight.mul(&inv_std)?;
        let shift = self.bias.sub(&self.running_mean.mul(&scale)?)?;
        channel_affine(x, &scale, &shift, relu)
    }
}

/// Normalisation inside a block: frozen BN for ResNet-18, group norm for the narrow CNN.
#[derive(Debug, Clone)]
enum Norm {
    Frozen(FrozenBatchNorm),
    Group(GroupNorm),
}

impl Norm {
    fn new(c: usize, frozen_bn: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(if frozen_bn {
            Self::Frozen(FrozenBatchNorm::new(c, vb)?)
        } else {
            Self::Group(GroupNorm::new(c, vb)?)
        })
    }

    /// The normalised map, then a ReLU when `relu`.
    fn forward(&self, x: &Tensor, relu: bool) -> candle_core::Result<Tensor> {
        match self {
            Self::Frozen(n) => n.forward(x, relu),
            Self::Group(n) if relu => n.forward(x)?.relu(),
            Self::Group(n) => n.forward(x),
        }
    }
}

/// torchvision's `BasicBlock`: two 3×3 convolutions, with a 1×1 projection shortcut
/// (`downsample.0` conv, `downsample.1` norm) when the shape changes.
#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: Conv,
    bn1: Norm,
    conv2: Conv,
    bn2: Norm,
    downsample: Option<(Conv, Norm)>,
}

impl BasicBlock {
    fn new(
        cin: usize,
        cout: usize,
        stride: usize,
        frozen_bn: bool,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let downsample = if stride != 1 || cin != cout {
            Some((
                conv(cin, cout, 1, stride, 0, vb.pp("downsample.0"))?,
                Norm::new(cout, frozen_bn, vb.pp("downsample.1"))?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1: conv(cin, cout, 3, stride, 1, vb.pp("conv1"))?,
            bn1: Norm::new(cout, frozen_bn, vb.pp("bn1"))?,
            conv2: conv(cout, cout, 3, 1, 1, vb.pp("conv2"))?,
            bn2: Norm::new(cout, frozen_bn, vb.pp("bn2"))?,
            downsample,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let y = self.bn1.forward(&self.conv1.forward(x)?, true)?;
        let y = self.bn2.forward(&self.conv2.forward(&y)?, false)?;
        let shortcut = match &self.downsample {
            Some((c, n)) => n.forward(&c.forward(x)?, false)?,
            None => x.clone(),
        };
        add_relu(&y, &shortcut)
    }
}

/// The image backbone: `(N, 3, H, W)` in `[0, 1]` → feature map `(N, F, h, w)`.
#[derive(Debug, Clone)]
pub struct ImageBackbone {
    stem: Conv,
    stem_norm: Norm,
    max_pool: bool,
    blocks: Vec<BasicBlock>,
    mean: Tensor,
    std: Tensor,
}

impl ImageBackbone {
    /// Builds the backbone; names follow torchvision for ResNet-18 (`conv1`, `bn1`,
    /// `layer{1..4}.{0,1}.*`); for the narrow CNN `conv1`, `bn1`, `stages.{i}.*`.
    pub fn new(kind: &Backbone, vb: VarBuilder) -> candle_core::Result<Self> {
        let dev = vb.device().clone();
        let mean = Tensor::from_slice(&IMAGENET_MEAN, (1, 3, 1, 1), &dev)?;
        let std = Tensor::from_slice(&IMAGENET_STD, (1, 3, 1, 1), &dev)?;
        match kind {
            Backbone::ResNet18 => {
                let mut blocks = Vec::new();
                let mut cin = 64;
                for (i, cout) in [64, 128, 256, 512].into_iter().enumerate() {
                    let stride = if i == 0 { 1 } else { 2 };
                    let lvb = vb.pp(format!("layer{}", i + 1));
                    blocks.push(BasicBlock::new(cin, cout, stride, true, lvb.pp("0"))?);
                    blocks.push(BasicBlock::new(cout, cout, 1, true, lvb.pp("1"))?);
                    cin = cout;
                }
                Ok(Self {
                    stem: conv(3, 64, 7, 2, 3, vb.pp("conv1"))?,
                    stem_norm: Norm::new(64, true, vb.pp("bn1"))?,
                    max_pool: true,
                    blocks,
                    mean,
                    std,
                })
            }
            Backbone::Narrow { channels } => {
                let c0 = channels.first().copied().unwrap_or(1);
                let mut cin = c0;
                let mut blocks = Vec::new();
                for (i, &cout) in channels.iter().enumerate() {
                    blocks.push(BasicBlock::new(
                        cin,
                        cout,
                        2,
                        false,
                        vb.pp(format!("stages.{i}")),
                    )?);
                    cin = cout;
                }
                Ok(Self {
                    stem: conv(3, c0, 3, 2, 1, vb.pp("conv1"))?,
                    stem_norm: Norm::new(c0, false, vb.pp("bn1"))?,
                    max_pool: false,
                    blocks,
                    mean,
                    std,
                })
            }
        }
    }

    /// `(N, 3, H, W)` f32 in `[0, 1]` → `(N, F, h, w)`; ImageNet normalisation is applied first.
    /// Inside, feature maps are `(C, N, H, W)` (see [`Conv`]); the result is transposed back.
    ///
    /// With the products split over threads ([`split_map`]: a single robot's pass), each
    /// image is a task of its own — images never mix in the backbone (frozen batch norm and
    /// group norm both take per-image statistics), so the result is the same.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let n = x.dim(0)?;
        if n > 1 && product_threads() > 1 {
            let images: Vec<usize> = (0..n).collect();
            let maps = split_map(&images, product_threads(), |&i| {
                self.forward_images(&x.narrow(0, i, 1)?)
            })?;
            return Tensor::cat(&maps, 0);
        }
        self.forward_images(x)
    }

    fn forward_images(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = x.to_dtype(DType::F32)?;
        let x = x.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?;
        let x = x.transpose(0, 1)?;
        let mut x = self.stem_norm.forward(&self.stem.forward(&x)?, true)?;
        if self.max_pool {
            x = max_pool_3x3_s2(&x)?;
        }
        for b in &self.blocks {
            x = b.forward(&x)?;
        }
        x.transpose(0, 1)?.contiguous()
    }
}

/// True for tensors that are constants, not trained: batch-norm running statistics (and
/// torchvision's `num_batches_tracked`).
pub fn is_frozen(name: &str) -> bool {
    name.ends_with("running_mean")
        || name.ends_with("running_var")
        || name.ends_with("num_batches_tracked")
}

#[cfg(test)]
mod conv_tests {
    use candle_core::{Device, Tensor};
    use candle_nn::{VarBuilder, VarMap};

    use super::conv;

    /// The backbone's convolution (im2col, or Winograd's where it pays) equals candle's
    /// direct `conv2d` (same weight), for the kernel sizes, strides and paddings the
    /// backbones use, on odd and even sides.
    #[test]
    fn im2col_conv_matches_candle_conv2d() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        // The last two take Winograd's path (64 channels, 128 tiles), even and odd sides.
        for &(cin, k, s, p, h, w) in &[
            (3, 3, 1, 1, 9, 8),
            (3, 3, 2, 1, 9, 8),
            (3, 3, 2, 1, 8, 8),
            (3, 1, 2, 0, 9, 7),
            (3, 1, 1, 0, 5, 5),
            (3, 7, 2, 3, 17, 12),
            (64, 3, 1, 1, 16, 16),
            (64, 3, 1, 1, 15, 17),
        ] {
            assert_eq!(
                super::winograd_pays(cin, 2, h, w),
                cin == 64,
                "{cin} channels {h}×{w}"
            );
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, candle_core::DType::F32, &dev);
            let c = conv(cin, 4, k, s, p, vb.pp("c"))?;
            let x = Tensor::randn(0f32, 1.0, (2, cin, h, w), &dev)?;
            let ours = c.forward(&x.transpose(0, 1)?)?.transpose(0, 1)?;
            let theirs = x.conv2d(&c.weight, p, s, 1, 1)?;
            assert_eq!(ours.dims(), theirs.dims(), "k {k} s {s} p {p} {h}×{w}");
            let diff = (ours - theirs)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(diff < 1e-4, "k {k} s {s} p {p} {h}×{w}: max diff {diff}");
        }
        Ok(())
    }
}
