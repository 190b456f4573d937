//! Custom candle operations with hand-written backward passes, where the composition of
//! candle primitives costs several copies (and their backward passes several more) of what
//! one loop does.
//!
//! - [`im2col`]: the columns of a convolution, `(C, N, H, W)` → `(C·k·k, N·H_o·W_o)`, zero
//!   padding included; its backward is the matching col2im (a scatter-add). Composed from
//!   primitives it was a padded copy, a copy per stride phase and a stack of k·k slices, with
//!   a zero-filled gradient buffer for each of them in the backward pass.
//! - [`add_rows`] / [`mul_rows`]: `x + v`, `x · v` with `v` repeated over `x`'s leading
//!   dimensions (biases, layer-norm affines), one pass forward; the backward's sum over rows is
//!   a matrix product (`1ᵀ · G`), because candle's backward of a broadcast over leading
//!   dimensions takes its general strided sum, which profiling showed as the largest single
//!   cost of a training step.
//!
//! All are f32 on the CPU (the policy's only dtype and device); they refuse anything else with
//! an error. Each is checked against the primitive composition it replaces, values and
//! gradients, in the tests below.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Shape, Tensor};

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> candle_core::Result<&'a [f32]> {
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
            for (j, v) in src.iter().enumerate() {
                out[i0 + j * st] += v;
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

/// `x · v` with `v` repeated over `x`'s leading dimensions (any other broadcast falls back to
/// `broadcast_mul`).
pub fn mul_rows(x: &Tensor, v: &Tensor) -> candle_core::Result<Tensor> {
    row_op(x, v, RowOp::Mul)
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::*;

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .and_then(|d| d.abs())
            .and_then(|d| d.max_all())
            .and_then(|d| d.to_scalar::<f32>())
            .expect("difference")
    }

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
            let weight = Tensor::randn(0f32, 1.0, ours.dims(), &dev)?;
            let g_ours = (&ours * &weight)?.sum_all()?.backward()?;
            let g_theirs = (&theirs * &weight)?.sum_all()?.backward()?;
            let (a, b) = (
                g_ours.get(x.as_tensor()).expect("gradient"),
                g_theirs.get(x.as_tensor()).expect("gradient"),
            );
            assert!(max_diff(a, b) < 1e-5, "gradients k {k} s {s} p {p}");
        }
        Ok(())
    }

    /// Row addition and multiplication against broadcasting, values and both gradients.
    #[test]
    fn row_ops_match_broadcasting() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3, 4), &dev)?)?;
        let v = Var::from_tensor(&Tensor::randn(0f32, 1.0, 4, &dev)?)?;
        let w = Tensor::randn(0f32, 1.0, (2, 3, 4), &dev)?;
        for (ours, theirs) in [
            (
                add_rows(x.as_tensor(), v.as_tensor())?,
                x.as_tensor().broadcast_add(v.as_tensor())?,
            ),
            (
                mul_rows(x.as_tensor(), v.as_tensor())?,
                x.as_tensor().broadcast_mul(v.as_tensor())?,
            ),
        ] {
            assert!(max_diff(&ours, &theirs) < 1e-6);
            let ga = (&ours * &w)?.sum_all()?.backward()?;
            let gb = (&theirs * &w)?.sum_all()?.backward()?;
            for t in [x.as_tensor(), v.as_tensor()] {
                let (a, b) = (ga.get(t).expect("gradient"), gb.get(t).expect("gradient"));
                assert_eq!(a.dims(), b.dims());
                assert!(max_diff(a, b) < 1e-5);
            }
        }
        Ok(())
    }
}
