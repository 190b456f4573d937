//! Matrix products that may use threads of their own: [`matmul`] is candle's `matmul` unless
//! the calling thread runs inside [`with_product_threads`], where each product is split over
//! that many threads of the current rayon pool (the `gemm` crate's own parallel loop, the
//! one candle uses when `RAYON_NUM_THREADS` > 1).
//!
//! Why per thread and not candle's setting: candle reads its thread count from one
//! process-wide environment variable, and this crate keeps it at 1 because data parallelism
//! over the batch (`act::parallel`) beats splitting each small operation (measured there).
//! That leaves a single robot's pass — batch 1 — on one core. With the `paper` config's
//! 240×320 images its matrix products are large enough to split (a ResNet-18 convolution's
//! product is up to 64 × 147 × 230 400 multiply-adds, the transformer's feed-forward
//! 243 × 512 × 3200), so [`Act::predict_parallel`](super::Act::predict_parallel) runs such a
//! pass with its products on every worker.
//!
//! The backward pass is the usual pair of products (`dA = G·Bᵀ`, `dB = Aᵀ·G`), split the
//! same way when the thread asks for it, so a graph built inside [`with_product_threads`]
//! trains like any other.

use std::cell::Cell;

use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};

use super::ops::written_whole;

thread_local! {
    static PRODUCT_THREADS: Cell<usize> = const { Cell::new(1) };
}

/// Runs `f` with every [`matmul`] on this thread split over `threads` threads of the
/// current rayon pool (call it inside the pool's `install`, or the products run on rayon's
/// global pool). The previous setting comes back when `f` returns or unwinds.
pub fn with_product_threads<T>(threads: usize, f: impl FnOnce() -> T) -> T {
    struct Restore(usize);
    impl Drop for Restore {
        fn drop(&mut self) {
            PRODUCT_THREADS.set(self.0);
        }
    }
    let _restore = Restore(PRODUCT_THREADS.replace(threads.max(1)));
    f()
}

/// How many threads each [`matmul`] on this thread is split over (1 outside
/// [`with_product_threads`]).
pub fn product_threads() -> usize {
    PRODUCT_THREADS.get()
}

/// `f` of every item, in item order. Inside [`with_product_threads`] with more than one
/// thread the items are tasks of the current rayon pool, each run with its products split
/// over `inner` threads (`inner` ≤ the outer count; 1 for items too small to split): a
/// single robot's pass thereby runs its independent pieces — the camera images through the
/// backbone, the attention heads — side by side instead of one after the other, so that
/// the work between the products (im2col, norms, softmax, copies) is shared by the cores
/// too. Outside, a plain loop on this thread. A task draws any training noise from the
/// stream of the thread that runs it, so graphs that train (with dropout) are not built
/// in here; training splits its batch instead (`Act::loss_and_grads`).
pub fn split_map<I: Sync, T: Send>(
    items: &[I],
    inner: usize,
    f: impl Fn(&I) -> candle_core::Result<T> + Sync,
) -> candle_core::Result<Vec<T>> {
    use rayon::prelude::*;
    let threads = PRODUCT_THREADS.get();
    if threads <= 1 || items.len() <= 1 {
        return items.iter().map(f).collect();
    }
    let inner = inner.clamp(1, threads);
    items
        .par_iter()
        .with_max_len(1)
        .map(|item| with_product_threads(inner, || f(item)))
        .collect()
}

/// `a · b` for `(M, K) · (K, N)` or batched `(B, M, K) · (B, K, N)`; candle's own product
/// unless this thread is inside [`with_product_threads`] with more than one thread.
pub fn matmul(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    match PRODUCT_THREADS.get() {
        1 => a.matmul(b),
        threads => a.apply_op2(b, Product { threads }),
    }
}

/// The split product (f32, CPU).
struct Product {
    threads: usize,
}

/// `(batch, rows, cols, batch stride, row stride, column stride)` of a rank-2 or rank-3
/// operand.
type Operand = (usize, usize, usize, usize, isize, isize);

fn operand(l: &Layout, what: &str) -> candle_core::Result<Operand> {
    let (dims, st) = (l.dims(), l.stride());
    match (dims, st) {
        ([m, k], [rs, cs]) => Ok((1, *m, *k, 0, *rs as isize, *cs as isize)),
        ([b, m, k], [bs, rs, cs]) => Ok((*b, *m, *k, *bs, *rs as isize, *cs as isize)),
        _ => Err(candle_core::Error::Msg(format!(
            "matmul: the {what} operand must have 2 or 3 dimensions, got {dims:?}"
        ))),
    }
}

/// `(B, M, N)` for batched operands, `(M, N)` for plain ones.
fn out_shape(l1: &Layout, ba: usize, m: usize, n: usize) -> Shape {
    if l1.dims().len() == 3 {
        Shape::from((ba, m, n))
    } else {
        Shape::from((m, n))
    }
}

impl CustomOp2 for Product {
    fn name(&self) -> &'static str {
        "matmul-threads"
    }

    #[allow(unsafe_code)] // gemm reads and writes through raw pointers; bounds checked first
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(a), CpuStorage::F32(b)) = (s1, s2) else {
            return Err(candle_core::Error::Msg("matmul: f32 only".into()));
        };
        let (ba, m, k, a_bs, a_rs, a_cs) = operand(l1, "left")?;
        let (bb, k2, n, b_bs, b_rs, b_cs) = operand(l2, "right")?;
        if ba != bb || k != k2 || l1.dims().len() != l2.dims().len() {
            return Err(candle_core::Error::Msg(format!(
                "matmul: shapes {:?} and {:?} do not multiply",
                l1.dims(),
                l2.dims()
            )));
        }
        // Every element the layouts address must lie inside the storage (gemm reads raw
        // pointers).
        let last = |start: usize, bs: usize, rows: usize, rs: isize, cols: usize, cs: isize| {
            start
                + (ba.max(1) - 1) * bs
                + rows.saturating_sub(1) * rs.unsigned_abs()
                + cols.saturating_sub(1) * cs.unsigned_abs()
        };
        let empty = m == 0 || n == 0 || k == 0 || ba == 0;
        if !empty
            && (last(l1.start_offset(), a_bs, m, a_rs, k, a_cs) >= a.len()
                || last(l2.start_offset(), b_bs, k, b_rs, n, b_cs) >= b.len())
        {
            return Err(candle_core::Error::Msg(
                "matmul: a layout reaches past its storage".into(),
            ));
        }
        if empty {
            // gemm writes nothing when there is nothing to add up (k = 0): zeros, as a sum of
            // no terms.
            return Ok((
                CpuStorage::F32(vec![0f32; ba * m * n]),
                out_shape(l1, ba, m, n),
            ));
        }
        // Batch `i`'s product into `o` (its `m·n` outputs), split over `par`.
        let product = |i: usize, o: &mut [std::mem::MaybeUninit<f32>], par: gemm::Parallelism| {
            // SAFETY: the bounds check above covers every element of both operands that
            // gemm reads; `o` is batch `i`'s `m·n` outputs, written row-major (row stride n,
            // column stride 1) and never read (`read_dst` false), and nothing else aliases it.
            unsafe {
                gemm::gemm(
                    m,
                    n,
                    k,
                    o.as_mut_ptr().cast::<f32>(),
                    1,
                    n as isize,
                    false,
                    a.as_ptr().add(l1.start_offset() + i * a_bs),
                    a_cs,
                    a_rs,
                    b.as_ptr().add(l2.start_offset() + i * b_bs),
                    b_cs,
                    b_rs,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    par,
                );
            }
        };
        let fill = |spare: &mut [std::mem::MaybeUninit<f32>]| {
            if ba >= self.threads {
                // As many independent products as threads (Winograd's 16): whole products
                // side by side, each on one thread, instead of each split with a barrier
                // per block.
                use rayon::prelude::*;
                spare
                    .par_chunks_mut(m * n)
                    .enumerate()
                    .for_each(|(i, o)| product(i, o, gemm::Parallelism::None));
            } else {
                for (i, o) in spare.chunks_mut(m * n).enumerate() {
                    product(i, o, gemm::Parallelism::Rayon(self.threads));
                }
            }
        };
        // SAFETY: gemm writes all `ba·m·n` elements (k > 0, every batch entry; `read_dst`
        // false, so it never reads them).
        let out = unsafe { written_whole(ba * m * n, fill) };
        Ok((CpuStorage::F32(out), out_shape(l1, ba, m, n)))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let threads = self.threads;
        with_product_threads(threads, || {
            Ok((Some(matmul(grad, &b.t()?)?), Some(matmul(&a.t()?, grad)?)))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::act::tests::max_abs_diff as max_diff;
    use candle_core::{Device, Var};

    type Prep = fn(&Tensor, &Tensor) -> candle_core::Result<(Tensor, Tensor)>;
    type Dims = (usize, usize, usize);

    /// The split product equals candle's, values and gradients, for plain, transposed,
    /// narrowed and batched operands (the shapes the model multiplies), on a two-thread pool.
    #[test]
    fn split_products_match_candles() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        // A plain product big enough for gemm to split; a transposed right operand (a linear
        // layer's weight); narrowed, batched heads with a transposed key (attention).
        let cases: [(Dims, Dims, Prep); 3] = [
            ((1, 128, 256), (1, 256, 192), |a, b| {
                Ok((a.squeeze(0)?, b.squeeze(0)?))
            }),
            ((1, 33, 64), (1, 48, 64), |a, b| {
                Ok((a.squeeze(0)?, b.squeeze(0)?.t()?))
            }),
            ((2, 17, 24), (2, 19, 24), |a, b| {
                Ok((a.narrow(2, 8, 8)?, b.narrow(2, 8, 8)?.t()?))
            }),
        ];
        for (i, (sa, sb, prep)) in cases.into_iter().enumerate() {
            let a = Var::randn(0f32, 1.0, sa, &dev)?;
            let b = Var::randn(0f32, 1.0, sb, &dev)?;
            let run = |split: bool| -> candle_core::Result<_> {
                let (x, y) = prep(a.as_tensor(), b.as_tensor())?;
                let p = if split {
                    matmul(&x, &y)?
                } else {
                    x.matmul(&y)?
                };
                // A fixed weighting, so every output element's gradient differs.
                let w = Tensor::arange(0f32, p.elem_count() as f32, &dev)?
                    .reshape(p.shape())?
                    .sin()?;
                let grads = (&p * w)?.sum_all()?.backward()?;
                Ok((p, grads))
            };
            let ours = pool.install(|| with_product_threads(2, || run(true)))?;
            let theirs = run(false)?;
            assert!(max_diff(&ours.0, &theirs.0) < 1e-3, "case {i}: values");
            for v in [&a, &b] {
                let g1 = ours.1.get(v).expect("a gradient of the split product");
                let g2 = theirs.1.get(v).expect("a gradient of candle's product");
                assert!(max_diff(g1, g2) < 1e-3, "case {i}: gradients");
            }
        }
        Ok(())
    }
}
