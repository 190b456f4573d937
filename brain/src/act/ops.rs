//! Custom candle operations with hand-written backward passes, where the composition of
//! candle primitives costs several copies (and their backward passes several more) of what
//! one loop does.
//!
//! - [`im2col`]: the columns of a convolution, `(C, N, H, W)` → `(C·k·k, N·H_o·W_o)`, zero
//!   padding included; its backward is the matching col2im (a scatter-add). Composed from
//!   primitives it was a padded copy, a copy per stride phase and a stack of k·k slices, with
//!   a zero-filled gradient buffer for each of them in the backward pass.
//! - [`add_rows`]: `x + v` with `v` repeated over `x`'s leading dimensions (biases, position
//!   embeddings), one pass forward; the backward's sum over rows is
//!   a matrix product (`1ᵀ · G`), because candle's backward of a broadcast over leading
//!   dimensions takes its general strided sum, which profiling showed as the largest single
//!   cost of a training step.
//! - [`group_norm`]: statistics, normalisation and the per-channel affine in one pass over
//!   the channels-first map, its backward the closed-form group-norm gradient; composed, it
//!   was two transposed copies each way and a dozen full-size temporaries.
//! - [`channel_affine`]: a frozen batch norm's per-channel scale and shift (and the ReLU
//!   after it) in one pass over the channels-first map, where the broadcasts were two passes
//!   and a ReLU a third, each with its own backward.
//! - [`add_relu`]: a residual connection and its ReLU in one pass (its backward one masked
//!   copy, shared by both inputs), where candle's ReLU backward alone is a comparison, a
//!   cast and a product over the whole map.
//! - [`max_pool_3x3_s2`]: the ResNet stem's max-pool in one pass, its backward a scatter to
//!   each window's maximum; composed, it was nine strided copies and eight `maximum`s, whose
//!   backward passes built a zero-padded full-size gradient for every slice.
//! - [`layer_norm`] and [`softmax_last_dim`]: one pass per row forward and backward, where
//!   the compositions were about ten and five whole-tensor operations (and their backward
//!   passes more). Measured (session 14, one thread, interleaved in one process): training
//!   steps 5–13 % faster; inference within the noise.
//!
//! All are f32 on the CPU (the policy's only dtype and device); they refuse anything else with
//! an error. Each is checked against the primitive composition it replaces, values and
//! gradients, in the tests below.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Shape, Tensor};

/// `len` values written by `fill`, without zero-filling them first: the split products' and
/// Winograd's outputs are up to tens of MiB and written whole, and zeroing them first cost
/// 2 % of a `paper` batch-1 pass (memset in perf). A panic in `fill` leaves nothing behind
/// to read.
///
/// # Safety
/// `fill` must write every element of the slice it is given.
#[allow(unsafe_code)]
pub(super) unsafe fn written_whole(
    len: usize,
    fill: impl FnOnce(&mut [MaybeUninit<f32>]),
) -> Vec<f32> {
    let mut out = Vec::with_capacity(len);
    fill(&mut out.spare_capacity_mut()[..len]);
    // SAFETY: the caller's promise: `fill` has written all `len` elements.
    unsafe { out.set_len(len) };
    out
}

pub(super) fn contiguous_f32<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    op: &str,
) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(data) = s else {
        return Err(candle_core::Error::Msg(format!("{op}: f32 only")));
    };
    let Some((start, end)) = l.contiguous_offsets() else {
        return Err(candle_core::Error::Msg(format!(
            "{op}: contiguous input only"
        )));
    };
    Ok(&data[start..end])
}

/// The three inputs of a [`CustomOp3`], each f32 and contiguous.
fn three_f32<'a>(
    (s1, l1): (&'a CpuStorage, &Layout),
    (s2, l2): (&'a CpuStorage, &Layout),
    (s3, l3): (&'a CpuStorage, &Layout),
    op: &str,
) -> candle_core::Result<(&'a [f32], &'a [f32], &'a [f32])> {
    Ok((
        contiguous_f32(s1, l1, op)?,
        contiguous_f32(s2, l2, op)?,
        contiguous_f32(s3, l3, op)?,
    ))
}

/// The gradients of a custom op with three inputs.
type Grads3 = (Option<Tensor>, Option<Tensor>, Option<Tensor>);

/// A norm's gradients packed in one vector `[dx (len), dweight (c), dbias (c)]`, the result
/// of [`GroupNormGrad`] and [`LayerNormGrad`]: `fill(dx, dweight, dbias)` writes them into
/// zeroed parts. [`unpack_norm_grads`] reads them back.
fn pack_norm_grads(
    len: usize,
    c: usize,
    fill: impl FnOnce(&mut [f32], &mut [f32], &mut [f32]),
) -> (CpuStorage, Shape) {
    let mut out = vec![0f32; len + 2 * c];
    let (dx, rest) = out.split_at_mut(len);
    let (dw, db) = rest.split_at_mut(c);
    fill(dx, dw, db);
    (CpuStorage::F32(out), Shape::from(len + 2 * c))
}

/// The packed gradients of [`pack_norm_grads`] → the three gradients, shaped as `x`,
/// `weight`, `weight`.
fn unpack_norm_grads(packed: &Tensor, x: &Tensor, w: &Tensor) -> candle_core::Result<Grads3> {
    let (len, c) = (x.elem_count(), w.elem_count());
    Ok((
        Some(packed.narrow(0, 0, len)?.reshape(x.shape())?),
        Some(packed.narrow(0, len, c)?.reshape(w.shape())?),
        Some(packed.narrow(0, len + c, c)?.reshape(w.shape())?),
    ))
}

/// The geometry of one convolution's columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Im2Col {
    k: usize,
    stride: usize,
    padding: usize,
    /// Input `(C, N, H, W)`.
    c: usize,
    n: usize,
    h: usize,
    w: usize,
}

impl Im2Col {
    fn out_hw(&self) -> (usize, usize) {
        let (k, s, p) = (self.k, self.stride, self.padding);
        ((self.h + 2 * p - k) / s + 1, (self.w + 2 * p - k) / s + 1)
    }

    /// Visits the result `(C·k·k, N·H_o·W_o)` one output row segment (`W_o` values, one
    /// window row) at a time, in order: `f(segment)`.
    fn for_each_segment(&self, mut f: impl FnMut(Segment)) {
        let (ho, wo) = self.out_hw();
        let (k, s, p) = (self.k, self.stride, self.padding);
        let mut out = 0;
        for c in 0..self.c {
            for dy in 0..k {
                for dx in 0..k {
                    // Output columns whose input column `ox·s + dx − p` lies inside [0, W).
                    let lo = p.saturating_sub(dx).div_ceil(s).min(wo);
                    let hi = (self.w + p).saturating_sub(dx).div_ceil(s).clamp(lo, wo);
                    for n in 0..self.n {
                        let plane = (c * self.n + n) * self.h * self.w;
                        for oy in 0..ho {
                            let iy = (oy * s + dy).wrapping_sub(p);
                            f(Segment {
                                out,
                                // Input index of output column `lo`.
                                input: (iy < self.h && lo < hi)
                                    .then(|| plane + iy * self.w + lo * s + dx - p),
                                lo,
                                hi,
                            });
                            out += wo;
                        }
                    }
                }
            }
        }
    }
}

/// One output row segment of [`Im2Col`]: `W_o` values from `out`; those at columns `lo..hi`
/// come from the input at `input + (ox − lo)·stride` (when `input` is `Some`), the rest are
/// padding.
#[derive(Debug, Clone, Copy)]
struct Segment {
    out: usize,
    input: Option<usize>,
    lo: usize,
    hi: usize,
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "im2col")?;
        let (ho, wo) = self.out_hw();
        let rows = self.c * self.k * self.k;
        let cols = self.n * ho * wo;
        // Written in order (segments come in output order), so no zero-fill first.
        let mut out = Vec::with_capacity(rows * cols);
        let st = self.stride;
        self.for_each_segment(|seg| {
            let Some(i0) = seg.input else {
                out.extend(std::iter::repeat_n(0.0, wo));
                return;
            };
            let n = seg.hi - seg.lo;
            out.extend(std::iter::repeat_n(0.0, seg.lo));
            if st == 1 {
                out.extend_from_slice(&x[i0..i0 + n]);
            } else {
                out.extend((0..n).map(|j| x[i0 + j * st]));
            }
            out.extend(std::iter::repeat_n(0.0, wo - seg.hi));
        });
        debug_assert_eq!(out.len(), rows * cols);
        Ok((CpuStorage::F32(out), Shape::from((rows, cols))))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&Col2Im(*self))?))
    }
}

/// The adjoint of [`Im2Col`]: every column element added back to the input position it was
/// read from.
struct Col2Im(Im2Col);

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "col2im"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = contiguous_f32(s, l, "col2im")?;
        let m = &self.0;
        let mut out = vec![0f32; m.c * m.n * m.h * m.w];
        let st = m.stride;
        m.for_each_segment(|seg| {
            let Some(i0) = seg.input else { return };
            let src = &g[seg.out + seg.lo..seg.out + seg.hi];
            if st == 1 {
                // Contiguous on both sides: a loop the compiler vectorises.
                for (o, v) in out[i0..i0 + src.len()].iter_mut().zip(src) {
                    *o += v;
                }
            } else {
                for (j, v) in src.iter().enumerate() {
                    out[i0 + j * st] += v;
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((m.c, m.n, m.h, m.w))))
    }
}

/// The columns of a `k`×`k` convolution with `stride` and zero `padding` over `x`
/// `(C, N, H, W)`: `(C·k·k, N·H_o·W_o)`, row `c·k·k + dy·k + dx` (the order of a
/// `(C_out, C_in, k, k)` weight), column `n·H_o·W_o + y·W_o + x`.
pub fn im2col(x: &Tensor, k: usize, stride: usize, padding: usize) -> candle_core::Result<Tensor> {
    let (c, n, h, w) = x.dims4()?;
    if x.dtype() != DType::F32
        || k == 0
        || stride == 0
        || h + 2 * padding < k
        || w + 2 * padding < k
    {
        return Err(candle_core::Error::Msg(format!(
            "im2col: f32 input with a window that fits, got {:?} {h}×{w}, k {k}, stride {stride}, padding {padding}",
            x.dtype()
        )));
    }
    let op = Im2Col {
        k,
        stride,
        padding,
        c,
        n,
        h,
        w,
    };
    x.contiguous()?.apply_op1(op)
}

/// Row-wise `x ∘ v` for `x` `(n, d)` and `v` `(d)`, both contiguous.
#[derive(Debug, Clone, Copy)]
enum RowOp {
    Add,
    Mul,
}

impl CustomOp2 for RowOp {
    fn name(&self) -> &'static str {
        match self {
            Self::Add => "add-rows",
            Self::Mul => "mul-rows",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, self.name())?;
        let v = contiguous_f32(s2, l2, self.name())?;
        let d = v.len();
        if d == 0 || !x.len().is_multiple_of(d) {
            return Err(candle_core::Error::Msg(format!(
                "{}: {} values are not rows of {d}",
                self.name(),
                x.len()
            )));
        }
        let mut out = Vec::with_capacity(x.len());
        for row in x.chunks_exact(d) {
            match self {
                Self::Add => out.extend(row.iter().zip(v).map(|(a, b)| a + b)),
                Self::Mul => out.extend(row.iter().zip(v).map(|(a, b)| a * b)),
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let d = v.elem_count();
        let n = grad.elem_count() / d.max(1);
        let column_sum = |g: &Tensor| -> candle_core::Result<Tensor> {
            let ones = Tensor::ones((1, n), DType::F32, g.device())?;
            ones.matmul(&g.reshape((n, d))?)?.reshape(v.shape())
        };
        let grad = grad.contiguous()?;
        match self {
            Self::Add => Ok((Some(grad.clone()), Some(column_sum(&grad)?))),
            Self::Mul => {
                let gx = grad.apply_op2_no_bwd(v, &Self::Mul)?;
                let gv = column_sum(&(&grad * x)?)?;
                Ok((Some(gx), Some(gv)))
            }
        }
    }
}

/// The shape of `v` without leading 1s, if it is a suffix of `x`'s shape: the number of
/// times `v` repeats over `x`'s leading dimensions.
fn leading_repeats(x: &Tensor, v: &Tensor) -> Option<usize> {
    let vd: Vec<usize> = v.dims().iter().copied().skip_while(|&d| d == 1).collect();
    let xd = x.dims();
    (vd.len() <= xd.len() && xd[xd.len() - vd.len()..] == vd[..])
        .then(|| xd[..xd.len() - vd.len()].iter().product())
}

fn row_op(x: &Tensor, v: &Tensor, op: RowOp) -> candle_core::Result<Tensor> {
    match leading_repeats(x, v) {
        Some(_) if x.dtype() == DType::F32 && v.dtype() == DType::F32 => {
            x.contiguous()?.apply_op2(&v.contiguous()?, op)
        }
        _ => match op {
            RowOp::Add => x.broadcast_add(v),
            RowOp::Mul => x.broadcast_mul(v),
        },
    }
}

/// `x + v` with `v` repeated over `x`'s leading dimensions (any other broadcast falls back to
/// `broadcast_add`).
pub fn add_rows(x: &Tensor, v: &Tensor) -> candle_core::Result<Tensor> {
    row_op(x, v, RowOp::Add)
}

/// Group norm over channels-first maps `(C, N, H, W)` with a per-channel affine: statistics
/// per (group, sample) over the group's channels and the map.
#[derive(Debug, Clone, Copy)]
struct GroupNormOp {
    groups: usize,
    eps: f64,
    c: usize,
    n: usize,
    hw: usize,
}

impl GroupNormOp {
    /// Offsets of the `hw`-long rows of group `g`, sample `s`.
    fn rows(&self, g: usize, s: usize) -> impl Iterator<Item = (usize, usize)> + use<> {
        let (cg, n, hw) = (self.c / self.groups, self.n, self.hw);
        (g * cg..(g + 1) * cg).map(move |c| (c, (c * n + s) * hw))
    }

    /// `(mean, 1/std)` of group `g`, sample `s`.
    fn stats(&self, x: &[f32], g: usize, s: usize) -> (f32, f32) {
        let (mut sum, mut sq) = (0f64, 0f64);
        for (_, o) in self.rows(g, s) {
            for &v in &x[o..o + self.hw] {
                sum += f64::from(v);
                sq += f64::from(v) * f64::from(v);
            }
        }
        let m = ((self.c / self.groups) * self.hw).max(1) as f64;
        let mean = sum / m;
        let var = (sq / m - mean * mean).max(0.0);
        (mean as f32, (1.0 / (var + self.eps).sqrt()) as f32)
    }
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "group-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, w, b) = three_f32((s1, l1), (s2, l2), (s3, l3), "group-norm")?;
        let mut out = vec![0f32; x.len()];
        for g in 0..self.groups {
            for smp in 0..self.n {
                let (mean, rstd) = self.stats(x, g, smp);
                for (c, o) in self.rows(g, smp) {
                    let a = rstd * w[c];
                    let shift = b[c] - mean * a;
                    for (y, &v) in out[o..o + self.hw].iter_mut().zip(&x[o..o + self.hw]) {
                        *y = v * a + shift;
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Grads3> {
        let packed = x.apply_op3_no_bwd(w, &grad.contiguous()?, &GroupNormGrad(*self))?;
        unpack_norm_grads(&packed, x, w)
    }
}

/// The gradients of [`GroupNormOp`] from `(x, weight, grad)`, packed as one vector
/// `[dx (C·N·H·W), dweight (C), dbias (C)]`.
struct GroupNormGrad(GroupNormOp);

impl CustomOp3 for GroupNormGrad {
    fn name(&self) -> &'static str {
        "group-norm-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = &self.0;
        let (x, w, dy) = three_f32((s1, l1), (s2, l2), (s3, l3), "group-norm-grad")?;
        let m = ((op.c / op.groups) * op.hw).max(1) as f32;
        Ok(pack_norm_grads(x.len(), op.c, |dx, dw, db| {
            for g in 0..op.groups {
                for smp in 0..op.n {
                    let (mean, rstd) = op.stats(x, g, smp);
                    // Σ dx̂ and Σ dx̂·x̂ over the group, dx̂ = dy·weight.
                    let (mut s1, mut s2) = (0f32, 0f32);
                    for (c, o) in op.rows(g, smp) {
                        let (mut sw, mut sb) = (0f32, 0f32);
                        for (&v, &d) in x[o..o + op.hw].iter().zip(&dy[o..o + op.hw]) {
                            let xh = (v - mean) * rstd;
                            sw += d * xh;
                            sb += d;
                        }
                        dw[c] += sw;
                        db[c] += sb;
                        s1 += sb * w[c];
                        s2 += sw * w[c];
                    }
                    let (k1, k2) = (s1 / m, s2 / m);
                    for (c, o) in op.rows(g, smp) {
                        let rows = dx[o..o + op.hw]
                            .iter_mut()
                            .zip(&x[o..o + op.hw])
                            .zip(&dy[o..o + op.hw]);
                        for ((d, &v), &gy) in rows {
                            let xh = (v - mean) * rstd;
                            *d = rstd * (gy * w[c] - k1 - xh * k2);
                        }
                    }
                }
            }
        }))
    }
}

/// Group norm with `groups` groups over `x` `(C, N, H, W)` (channels first), then
/// `· weight[c] + bias[c]`; `weight`, `bias` `(C)`.
pub fn group_norm(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    groups: usize,
    eps: f64,
) -> candle_core::Result<Tensor> {
    let (c, n, h, w) = x.dims4()?;
    if groups == 0 || !c.is_multiple_of(groups) || weight.dims() != [c] || bias.dims() != [c] {
        return Err(candle_core::Error::Msg(format!(
            "group norm: {c} channels in {groups} groups with weight {:?} and bias {:?}",
            weight.dims(),
            bias.dims()
        )));
    }
    let op = GroupNormOp {
        groups,
        eps,
        c,
        n,
        hw: h * w,
    };
    x.contiguous()?
        .apply_op3(&weight.contiguous()?, &bias.contiguous()?, op)
}

/// `x · scale[c] + shift[c]` over channels-first maps `(C, …)`, then a ReLU when `relu`: a
/// frozen batch norm (and the activation after it) in one pass.
#[derive(Debug, Clone, Copy)]
struct ChannelAffine {
    c: usize,
    relu: bool,
}

impl ChannelAffine {
    /// The `(C·M)` values as `C` planes of `M`, each with its channel's scale and shift.
    fn planes<'a>(
        &self,
        x: &'a [f32],
        scale: &'a [f32],
        shift: &'a [f32],
    ) -> impl Iterator<Item = (&'a [f32], f32, f32)> + 'a {
        let m = x.len() / self.c.max(1);
        x.chunks_exact(m.max(1))
            .zip(scale.iter().zip(shift))
            .map(|(p, (&a, &b))| (p, a, b))
    }
}

impl CustomOp3 for ChannelAffine {
    fn name(&self) -> &'static str {
        "channel-affine"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, scale, shift) = three_f32((s1, l1), (s2, l2), (s3, l3), self.name())?;
        let mut out = Vec::with_capacity(x.len());
        for (plane, a, b) in self.planes(x, scale, shift) {
            if self.relu {
                out.extend(plane.iter().map(|&v| (v * a + b).max(0.0)));
            } else {
                out.extend(plane.iter().map(|&v| v * a + b));
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        scale: &Tensor,
        shift: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Grads3> {
        let params = Tensor::cat(&[scale, shift], 0)?;
        let packed = x.apply_op3_no_bwd(&grad.contiguous()?, &params, &ChannelAffineGrad(*self))?;
        unpack_norm_grads(&packed, x, scale)
    }
}

/// The gradients of [`ChannelAffine`] from `(x, grad, [scale; shift])`, packed as
/// `[dx, dscale (C), dshift (C)]`; the ReLU's mask is recomputed from `x`.
struct ChannelAffineGrad(ChannelAffine);

impl CustomOp3 for ChannelAffineGrad {
    fn name(&self) -> &'static str {
        "channel-affine-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.0;
        let (x, dy, params) = three_f32((s1, l1), (s2, l2), (s3, l3), self.name())?;
        let (scale, shift) = params.split_at(op.c);
        let m = x.len() / op.c.max(1);
        Ok(pack_norm_grads(x.len(), op.c, |dx, ds, db| {
            for (c, (plane, a, b)) in op.planes(x, scale, shift).enumerate() {
                let (mut sa, mut sb) = (0f32, 0f32);
                let rows = dx[c * m..(c + 1) * m]
                    .iter_mut()
                    .zip(plane)
                    .zip(&dy[c * m..]);
                for ((d, &v), &g) in rows {
                    let g = if op.relu && v * a + b <= 0.0 { 0.0 } else { g };
                    *d = g * a;
                    sa += g * v;
                    sb += g;
                }
                ds[c] = sa;
                db[c] = sb;
            }
        }))
    }
}

/// `x · scale[c] + shift[c]` for channels-first `x` `(C, …)` and `scale`, `shift` `(C)`,
/// followed by `max(·, 0)` when `relu`; one pass forward and one backward.
pub fn channel_affine(
    x: &Tensor,
    scale: &Tensor,
    shift: &Tensor,
    relu: bool,
) -> candle_core::Result<Tensor> {
    let c = x.dim(0)?;
    if scale.dims() != [c] || shift.dims() != [c] {
        return Err(candle_core::Error::Msg(format!(
            "channel affine: {c} channels with scale {:?} and shift {:?}",
            scale.dims(),
            shift.dims()
        )));
    }
    x.contiguous()?.apply_op3(
        &scale.contiguous()?,
        &shift.contiguous()?,
        ChannelAffine { c, relu },
    )
}

/// `f` of the two contiguous inputs' elements, pairwise, shaped as the first.
fn zip_map(
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
    op: &str,
    f: impl Fn(f32, f32) -> f32,
) -> candle_core::Result<(CpuStorage, Shape)> {
    let a = contiguous_f32(s1, l1, op)?;
    let b = contiguous_f32(s2, l2, op)?;
    if a.len() != b.len() {
        return Err(candle_core::Error::Msg(format!(
            "{op}: {} and {} elements",
            a.len(),
            b.len()
        )));
    }
    let out = a.iter().zip(b).map(|(&x, &y)| f(x, y)).collect();
    Ok((CpuStorage::F32(out), l1.shape().clone()))
}

/// `max(a + b, 0)` of two tensors of one shape: a residual connection and its ReLU.
struct AddRelu;

impl CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "add-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        zip_map((s1, l1), (s2, l2), self.name(), |a, b| (a + b).max(0.0))
    }

    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let g = res.apply_op2_no_bwd(&grad.contiguous()?, &ReluGrad)?;
        Ok((Some(g.clone()), Some(g)))
    }
}

/// The gradient through a ReLU from `(result, grad)`: `grad` where the result is positive.
struct ReluGrad;

impl CustomOp2 for ReluGrad {
    fn name(&self) -> &'static str {
        "relu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        zip_map((s1, l1), (s2, l2), self.name(), |y, g| {
            if y > 0.0 { g } else { 0.0 }
        })
    }
}

/// `max(a + b, 0)` for `a`, `b` of one shape (a residual block's output), one pass forward
/// and one backward.
pub fn add_relu(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    if a.dims() != b.dims() {
        return Err(candle_core::Error::Msg(format!(
            "add-relu: shapes {:?} and {:?} differ",
            a.dims(),
            b.dims()
        )));
    }
    a.contiguous()?.apply_op2(&b.contiguous()?, AddRelu)
}

/// Max-pooling with a 3×3 window, stride 2 and padding 1 (torchvision's ResNet stem) over
/// planes `(…, H, W)` → `(…, ⌈H/2⌉, ⌈W/2⌉)`; the padding never wins (as −∞).
#[derive(Debug, Clone, Copy)]
struct MaxPool {
    h: usize,
    w: usize,
}

impl MaxPool {
    fn out_hw(&self) -> (usize, usize) {
        (self.h.div_ceil(2), self.w.div_ceil(2))
    }

    /// Calls `f(output index, input index of the window's maximum)` for every output of
    /// `x`; the first maximum in row-major window order wins a tie (as PyTorch's).
    fn for_each_argmax(&self, x: &[f32], mut f: impl FnMut(usize, usize)) {
        let (h, w) = (self.h, self.w);
        let (ho, wo) = self.out_hw();
        let mut out = 0;
        for (p, plane) in x.chunks_exact(h * w).enumerate() {
            for oy in 0..ho {
                let ys = (2 * oy).saturating_sub(1)..(2 * oy + 2).min(h);
                for ox in 0..wo {
                    let xs = (2 * ox).saturating_sub(1)..(2 * ox + 2).min(w);
                    let mut best = ys.start * w + xs.start;
                    for y in ys.clone() {
                        for i in y * w + xs.start..y * w + xs.end {
                            if plane[i] > plane[best] {
                                best = i;
                            }
                        }
                    }
                    f(out, p * h * w + best);
                    out += 1;
                }
            }
        }
    }
}

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "max-pool-3x3-s2"
    }

    /// Separable: each input row's maxima over the window's three columns, then each
    /// output row the maximum of three such rows — the same values as the full window's
    /// maximum, in two passes the compiler vectorises (the backward's scan finds the argmax
    /// itself).
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, self.name())?;
        let (h, w) = (self.h, self.w);
        let (ho, wo) = self.out_hw();
        let planes = x.len() / (h * w);
        let mut out = Vec::with_capacity(planes * ho * wo);
        let mut rows = vec![0f32; h * wo];
        for plane in x.chunks_exact(h * w) {
            for (src, dst) in plane.chunks_exact(w).zip(rows.chunks_exact_mut(wo)) {
                // Column window of output `ox`: 2·ox − 1 ..= 2·ox + 1, clipped.
                dst[0] = src[0].max(src.get(1).copied().unwrap_or(f32::NEG_INFINITY));
                for (ox, d) in dst.iter_mut().enumerate().skip(1) {
                    let c = 2 * ox;
                    let right = src.get(c + 1).copied().unwrap_or(f32::NEG_INFINITY);
                    *d = src[c - 1].max(src[c]).max(right);
                }
            }
            for oy in 0..ho {
                let (lo, hi) = ((2 * oy).saturating_sub(1), (2 * oy + 2).min(h));
                let start = out.len();
                out.extend_from_slice(&rows[lo * wo..(lo + 1) * wo]);
                for r in lo + 1..hi {
                    let row = &rows[r * wo..(r + 1) * wo];
                    for (o, &v) in out[start..].iter_mut().zip(row) {
                        *o = o.max(v);
                    }
                }
            }
        }
        let mut dims = l.dims().to_vec();
        let r = dims.len();
        dims[r - 2] = ho;
        dims[r - 1] = wo;
        Ok((CpuStorage::F32(out), Shape::from(dims)))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(
            &grad.contiguous()?,
            &MaxPoolGrad(*self),
        )?))
    }
}

/// The gradient of [`MaxPool`] from `(x, grad)`: each output's gradient added to the input
/// position of its window's maximum.
struct MaxPoolGrad(MaxPool);

impl CustomOp2 for MaxPoolGrad {
    fn name(&self) -> &'static str {
        "max-pool-3x3-s2-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, self.name())?;
        let g = contiguous_f32(s2, l2, self.name())?;
        let mut dx = vec![0f32; x.len()];
        self.0.for_each_argmax(x, |o, i| dx[i] += g[o]);
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// torchvision's `MaxPool2d(kernel 3, stride 2, padding 1)` over the last two dimensions of
/// `x` (`(…, H, W)` → `(…, ⌈H/2⌉, ⌈W/2⌉)`): one pass forward, its backward a scatter of each
/// output's gradient to its window's (first) maximum.
pub fn max_pool_3x3_s2(x: &Tensor) -> candle_core::Result<Tensor> {
    let dims = x.dims();
    if dims.len() < 2 || dims[dims.len() - 2] == 0 || dims[dims.len() - 1] == 0 {
        return Err(candle_core::Error::Msg(format!(
            "max-pool: planes (…, H, W) with H, W > 0, got {dims:?}"
        )));
    }
    let op = MaxPool {
        h: dims[dims.len() - 2],
        w: dims[dims.len() - 1],
    };
    x.contiguous()?.apply_op1(op)
}

/// Layer norm over the last dimension of `(n, d)` rows, then `· weight + bias` (`(d)` each).
#[derive(Debug, Clone, Copy)]
struct LayerNormOp {
    d: usize,
    eps: f32,
}

impl LayerNormOp {
    /// `(mean, 1/std)` of one row (two passes: the mean, then the centred squares).
    fn stats(&self, row: &[f32]) -> (f32, f32) {
        let n = row.len().max(1) as f32;
        let mean = row.iter().sum::<f32>() / n;
        let var = row.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / n;
        (mean, 1.0 / (var + self.eps).sqrt())
    }

    /// `x` is rows of `d` and each of `affine` (weight, bias) is `d` long.
    fn check(&self, x: &[f32], affine: &[&[f32]]) -> candle_core::Result<()> {
        if self.d == 0
            || !x.len().is_multiple_of(self.d)
            || affine.iter().any(|v| v.len() != self.d)
        {
            return Err(candle_core::Error::Msg(format!(
                "layer norm: {} values in rows of {} with affine parameters of {:?} values",
                x.len(),
                self.d,
                affine.iter().map(|v| v.len()).collect::<Vec<_>>()
            )));
        }
        Ok(())
    }
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, w, b) = three_f32((s1, l1), (s2, l2), (s3, l3), "layer-norm")?;
        self.check(x, &[w, b])?;
        let mut out = Vec::with_capacity(x.len());
        for row in x.chunks_exact(self.d) {
            let (mean, rstd) = self.stats(row);
            out.extend(
                row.iter()
                    .zip(w.iter().zip(b))
                    .map(|(&v, (&wi, &bi))| (v - mean) * rstd * wi + bi),
            );
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Grads3> {
        let packed =
            x.contiguous()?
                .apply_op3_no_bwd(w, &grad.contiguous()?, &LayerNormGrad(*self))?;
        unpack_norm_grads(&packed, x, w)
    }
}

/// The gradients of [`LayerNormOp`] from `(x, weight, grad)`, packed as one vector
/// `[dx (n·d), dweight (d), dbias (d)]`.
struct LayerNormGrad(LayerNormOp);

impl CustomOp3 for LayerNormGrad {
    fn name(&self) -> &'static str {
        "layer-norm-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = &self.0;
        let d = op.d;
        let (x, w, dy) = three_f32((s1, l1), (s2, l2), (s3, l3), "layer-norm-grad")?;
        op.check(x, &[w])?;
        if dy.len() != x.len() {
            return Err(candle_core::Error::Msg(format!(
                "layer-norm-grad: {} gradient values for {} inputs",
                dy.len(),
                x.len()
            )));
        }
        let mut xhat = vec![0f32; d];
        Ok(pack_norm_grads(x.len(), d, |dx, dw, db| {
            for ((row, g), dxr) in x
                .chunks_exact(d)
                .zip(dy.chunks_exact(d))
                .zip(dx.chunks_exact_mut(d))
            {
                let (mean, rstd) = op.stats(row);
                // Σ dx̂ and Σ dx̂·x̂ over the row, dx̂ = dy·weight.
                let (mut s1, mut s2) = (0f32, 0f32);
                for i in 0..d {
                    let xh = (row[i] - mean) * rstd;
                    xhat[i] = xh;
                    let gh = g[i] * w[i];
                    s1 += gh;
                    s2 += gh * xh;
                    dw[i] += g[i] * xh;
                    db[i] += g[i];
                }
                let (k1, k2) = (s1 / d as f32, s2 / d as f32);
                for i in 0..d {
                    dxr[i] = rstd * (g[i] * w[i] - k1 - xhat[i] * k2);
                }
            }
        }))
    }
}

/// Layer norm over the last dimension of `x` `(.., D)` (biased variance, `eps` inside the
/// square root, as PyTorch), then `· weight + bias`; `weight`, `bias` `(D)`. One pass
/// forward, one backward (the closed-form layer-norm gradient).
pub fn layer_norm(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f32,
) -> candle_core::Result<Tensor> {
    let d = x.dim(candle_core::D::Minus1)?;
    let op = LayerNormOp { d, eps };
    x.contiguous()?
        .apply_op3(&weight.contiguous()?, &bias.contiguous()?, op)
}

/// Softmax over the last dimension (rows of `d`), with its backward pass
/// `dx = y ⊙ (dy − Σ dy ⊙ y)` (candle's fused `softmax_last_dim` has none).
#[derive(Debug, Clone, Copy)]
struct SoftmaxOp {
    d: usize,
}

impl CustomOp1 for SoftmaxOp {
    fn name(&self) -> &'static str {
        "softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "softmax")?;
        if self.d == 0 || !x.len().is_multiple_of(self.d) {
            return Err(candle_core::Error::Msg(format!(
                "softmax: {} values are not rows of {}",
                x.len(),
                self.d
            )));
        }
        let mut out = Vec::with_capacity(x.len());
        for row in x.chunks_exact(self.d) {
            let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let start = out.len();
            out.extend(row.iter().map(|&v| (v - max).exp()));
            let sum: f32 = out[start..].iter().sum();
            let inv = 1.0 / sum;
            for v in &mut out[start..] {
                *v *= inv;
            }
        }
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(
            &grad.contiguous()?,
            &SoftmaxGrad(*self),
        )?))
    }
}

/// The gradient of [`SoftmaxOp`] from `(y, dy)`.
struct SoftmaxGrad(SoftmaxOp);

impl CustomOp2 for SoftmaxGrad {
    fn name(&self) -> &'static str {
        "softmax-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let y = contiguous_f32(s1, l1, "softmax-grad")?;
        let dy = contiguous_f32(s2, l2, "softmax-grad")?;
        let d = self.0.d;
        let mut out = Vec::with_capacity(y.len());
        for (yr, gr) in y.chunks_exact(d).zip(dy.chunks_exact(d)) {
            let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
            out.extend(yr.iter().zip(gr).map(|(&a, &b)| a * (b - dot)));
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Softmax over the last dimension, one pass forward and one backward.
pub fn softmax_last_dim(x: &Tensor) -> candle_core::Result<Tensor> {
    let d = x.dim(candle_core::D::Minus1)?;
    x.contiguous()?.apply_op1(SoftmaxOp { d })
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::*;

    use crate::act::tests::{assert_same_gradients, max_abs_diff as max_diff};

    /// im2col against the primitive composition: padding, strided windows, stacking; and
    /// its gradient against that composition's gradient, on odd and even sides.
    #[test]
    fn im2col_matches_primitives_values_and_gradients() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        for &(k, s, p, h, w) in &[
            (3, 1, 1, 5, 6),
            (3, 2, 1, 7, 6),
            (1, 2, 0, 5, 5),
            (7, 2, 3, 9, 8),
            (3, 2, 0, 8, 8),
        ] {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, 2, h, w), &dev)?)?;
            let ours = im2col(x.as_tensor(), k, s, p)?;
            let ho = (h + 2 * p - k) / s + 1;
            let wo = (w + 2 * p - k) / s + 1;
            let xp = x
                .as_tensor()
                .pad_with_zeros(2, p, p)?
                .pad_with_zeros(3, p, p)?;
            let mut windows = Vec::new();
            for dy in 0..k {
                for dx in 0..k {
                    let mut rows = Vec::new();
                    for oy in 0..ho {
                        let mut cols = Vec::new();
                        for ox in 0..wo {
                            cols.push(xp.narrow(2, oy * s + dy, 1)?.narrow(3, ox * s + dx, 1)?);
                        }
                        rows.push(Tensor::cat(&cols, 3)?);
                    }
                    windows.push(Tensor::cat(&rows, 2)?);
                }
            }
            let theirs = Tensor::stack(&windows, 1)?.reshape((3 * k * k, 2 * ho * wo))?;
            assert_eq!(ours.dims(), theirs.dims());
            assert!(max_diff(&ours, &theirs) < 1e-6, "values k {k} s {s} p {p}");
            let what = format!("k {k} s {s} p {p}");
            assert_same_gradients(&ours, &theirs, &[("input", &x)], 1e-5, &what)?;
        }
        Ok(())
    }

    /// Group norm against the composition of primitives it replaces (statistics on a
    /// `(G, N, ·)` copy, the affine per channel), values and the gradients of input, weight
    /// and bias.
    #[test]
    fn group_norm_matches_primitives_values_and_gradients() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let (c, n, h, w, g) = (8, 3, 5, 4, 4);
        let x = Var::from_tensor(&(Tensor::randn(0f32, 2.0, (c, n, h, w), &dev)? + 0.5)?)?;
        let wt = Var::from_tensor(&Tensor::randn(1f32, 0.3, c, &dev)?)?;
        let bs = Var::from_tensor(&Tensor::randn(0f32, 0.3, c, &dev)?)?;
        let ours = group_norm(x.as_tensor(), wt.as_tensor(), bs.as_tensor(), g, 1e-5)?;
        let t = x
            .as_tensor()
            .reshape((g, c / g, n, h * w))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((g, n, (c / g) * h * w))?;
        let t = t.broadcast_sub(&t.mean_keepdim(2)?)?;
        let t = t.broadcast_div(&(t.sqr()?.mean_keepdim(2)? + 1e-5)?.sqrt()?)?;
        let theirs = t
            .reshape((g, n, c / g, h * w))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((c, n, h, w))?
            .broadcast_mul(&wt.as_tensor().reshape((c, 1, 1, 1))?)?
            .broadcast_add(&bs.as_tensor().reshape((c, 1, 1, 1))?)?;
        assert!(max_diff(&ours, &theirs) < 1e-5, "values");
        let vars = [("input", &x), ("weight", &wt), ("bias", &bs)];
        assert_same_gradients(&ours, &theirs, &vars, 1e-4, "group norm")
    }

    /// The per-channel affine (with and without its ReLU) against broadcasting, values and
    /// the gradients of input, scale and shift.
    #[test]
    fn channel_affine_matches_broadcasting() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let (c, n, h, w) = (5, 2, 3, 4);
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (c, n, h, w), &dev)?)?;
        let a = Var::from_tensor(&Tensor::randn(1f32, 0.5, c, &dev)?)?;
        let b = Var::from_tensor(&Tensor::randn(0f32, 0.5, c, &dev)?)?;
        for relu in [false, true] {
            let ours = channel_affine(x.as_tensor(), a.as_tensor(), b.as_tensor(), relu)?;
            let affine = x
                .as_tensor()
                .broadcast_mul(&a.as_tensor().reshape((c, 1, 1, 1))?)?
                .broadcast_add(&b.as_tensor().reshape((c, 1, 1, 1))?)?;
            let theirs = if relu { affine.relu()? } else { affine };
            assert!(max_diff(&ours, &theirs) < 1e-6, "values, relu {relu}");
            let vars = [("input", &x), ("scale", &a), ("shift", &b)];
            assert_same_gradients(&ours, &theirs, &vars, 1e-4, &format!("relu {relu}"))?;
        }
        Ok(())
    }

    /// A tie (a zero map after a ReLU, the common case) sends each output's gradient to
    /// its window's first position in row-major order, as PyTorch's max-pool does: on a 4×4
    /// plane of zeros the 2×2 outputs' windows start at (0, 0), (0, 1), (1, 0), (1, 1).
    #[test]
    fn max_pool_ties_go_to_the_windows_first_maximum() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::zeros((1, 1, 4, 4), DType::F32, &dev)?)?;
        let up = Tensor::new(&[[[[1f32, 2.0], [3.0, 4.0]]]], &dev)?;
        let grads = (max_pool_3x3_s2(x.as_tensor())? * &up)?
            .sum_all()?
            .backward()?;
        let g = grads.get(x.as_tensor()).expect("gradient");
        let expect = [
            [1f32, 2.0, 0.0, 0.0],
            [3.0, 4.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0],
        ];
        assert_eq!(g.reshape((4, 4))?.to_vec2::<f32>()?, expect);
        Ok(())
    }

    /// The residual ReLU against `(a + b).relu()`, values and both gradients.
    #[test]
    fn add_relu_matches_primitives() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let a = Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, 2, 3, 5), &dev)?)?;
        let b = Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, 2, 3, 5), &dev)?)?;
        let up = Tensor::randn(0f32, 1.0, (4, 2, 3, 5), &dev)?;
        let ours = add_relu(a.as_tensor(), b.as_tensor())?;
        let theirs = (a.as_tensor() + b.as_tensor())?.relu()?;
        assert!(max_diff(&ours, &theirs) < 1e-7, "values");
        assert_same_gradients(&ours, &theirs, &[("a", &a), ("b", &b)], 1e-7, "add_relu")?;
        assert!(add_relu(a.as_tensor(), &up.narrow(0, 0, 2)?).is_err());
        Ok(())
    }

    /// Max-pooling against its composition from strided slices and `maximum` (the
    /// backbone's implementation before this op), values and gradients, on positive input
    /// (no ties, and zero padding then equals −∞ padding), even and odd sides.
    #[test]
    fn max_pool_matches_strided_maxima_values_and_gradients() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        for (h, w) in [(6, 8), (7, 5), (1, 3)] {
            let x = Var::from_tensor(&(Tensor::rand(0f32, 1.0, (3, 2, h, w), &dev)? + 0.1)?)?;
            let ours = max_pool_3x3_s2(x.as_tensor())?;
            let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
            let padded = x
                .as_tensor()
                .pad_with_zeros(2, 1, 2 * ho + 1 - h)?
                .pad_with_zeros(3, 1, 2 * wo + 1 - w)?;
            let mut theirs: Option<Tensor> = None;
            for dy in 0..3 {
                for dx in 0..3 {
                    let mut rows = Vec::new();
                    for oy in 0..ho {
                        let mut cols = Vec::new();
                        for ox in 0..wo {
                            cols.push(padded.narrow(2, 2 * oy + dy, 1)?.narrow(
                                3,
                                2 * ox + dx,
                                1,
                            )?);
                        }
                        rows.push(Tensor::cat(&cols, 3)?);
                    }
                    let t = Tensor::cat(&rows, 2)?;
                    theirs = Some(match theirs {
                        Some(o) => o.maximum(&t)?,
                        None => t,
                    });
                }
            }
            let theirs = theirs.expect("nine windows");
            assert_eq!(ours.dims(), theirs.dims(), "{h}×{w}");
            assert!(max_diff(&ours, &theirs) < 1e-7, "values {h}×{w}");
            let what = format!("{h}×{w}");
            assert_same_gradients(&ours, &theirs, &[("input", &x)], 1e-6, &what)?;
        }
        Ok(())
    }

    /// Row addition and multiplication against broadcasting, values and both gradients.
    #[test]
    fn row_ops_match_broadcasting() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3, 4), &dev)?)?;
        let v = Var::from_tensor(&Tensor::randn(0f32, 1.0, 4, &dev)?)?;
        for (ours, theirs) in [
            (
                add_rows(x.as_tensor(), v.as_tensor())?,
                x.as_tensor().broadcast_add(v.as_tensor())?,
            ),
            (
                row_op(x.as_tensor(), v.as_tensor(), RowOp::Mul)?,
                x.as_tensor().broadcast_mul(v.as_tensor())?,
            ),
        ] {
            assert!(max_diff(&ours, &theirs) < 1e-6);
            assert_same_gradients(&ours, &theirs, &[("x", &x), ("v", &v)], 1e-5, "row op")?;
        }
        Ok(())
    }

    /// Layer norm and softmax against the primitive compositions they replace, values and
    /// gradients (input, weight, bias).
    #[test]
    fn layer_norm_and_softmax_match_primitives() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&(Tensor::randn(0f32, 2.0, (3, 5, 7), &dev)? + 0.5)?)?;
        let wt = Var::from_tensor(&Tensor::randn(1f32, 0.3, 7, &dev)?)?;
        let bs = Var::from_tensor(&Tensor::randn(0f32, 0.3, 7, &dev)?)?;
        let ours = layer_norm(x.as_tensor(), wt.as_tensor(), bs.as_tensor(), 1e-5)?;
        let t = x.as_tensor();
        let xc = t.broadcast_sub(&t.mean_keepdim(2)?)?;
        let theirs = xc
            .broadcast_div(&(xc.sqr()?.mean_keepdim(2)? + 1e-5)?.sqrt()?)?
            .broadcast_mul(wt.as_tensor())?
            .broadcast_add(bs.as_tensor())?;
        assert!(max_diff(&ours, &theirs) < 1e-5, "layer norm values");
        let vars = [("input", &x), ("weight", &wt), ("bias", &bs)];
        assert_same_gradients(&ours, &theirs, &vars, 1e-4, "layer norm")?;
        let ours = softmax_last_dim(x.as_tensor())?;
        let theirs = candle_nn::ops::softmax(x.as_tensor(), candle_core::D::Minus1)?;
        assert!(max_diff(&ours, &theirs) < 1e-6, "softmax values");
        assert_same_gradients(&ours, &theirs, &[("input", &x)], 1e-5, "softmax")
    }
}
