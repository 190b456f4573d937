//! Data parallelism over the batch: a batch is split into up to `workers` parts of nearly
//! equal size, each part runs its forward (and backward) pass on its own thread, and the
//! results are joined — the chunks concatenated, the gradients added.
//!
//! Why not candle's own threads: at this model's sizes most operations are small (a few
//! thousand to a few hundred thousand elements), and splitting each of them over threads costs
//! more than it gains (measured, `cpu` config, 2 cores: inference at batch 1 6.0 ms with one
//! thread, 8.5 ms with two). Whole samples are independent, so splitting the batch keeps
//! every thread busy with work of its own for the whole pass. Run with candle at one thread
//! (`RAYON_NUM_THREADS=1`), or the two kinds of parallelism compete for the same cores.
//!
//! The losses of the parts are scaled by the whole batch's normalisers (see
//! [`LossScale`](super::model::LossScale)), so their sum, and the sum of their gradients, is
//! exactly the loss and gradient of the whole batch: only the random draws (dropout, the
//! latent's noise) differ from a single pass, as they do between any two passes.

use candle_core::Tensor;
use candle_core::Var;
use candle_core::backprop::GradStore;
use rayon::prelude::*;

use super::matmul::with_product_threads;
use super::model::{Act, Batch, LossScale, unpadded_elements};
use crate::BrainError;

/// The batch ranges `(start, len)` of `b` samples split into at most `workers` parts, the
/// first `b % parts` one sample larger. No part is empty.
pub fn split(b: usize, workers: usize) -> Vec<(usize, usize)> {
    let parts = workers.clamp(1, b.max(1));
    let (base, extra) = (b / parts, b % parts);
    let mut start = 0;
    (0..parts)
        .map(|i| {
            let len = base + usize::from(i < extra);
            let r = (start, len);
            start += len;
            r
        })
        .filter(|&(_, len)| len > 0)
        .collect()
}

/// Samples `start..start + len` of a batch.
fn part(batch: &Batch, start: usize, len: usize) -> candle_core::Result<Batch> {
    Ok(Batch {
        state: batch.state.narrow(0, start, len)?,
        images: batch.images.narrow(0, start, len)?,
        language: match &batch.language {
            Some(l) => Some(l.narrow(0, start, len)?),
            None => None,
        },
        actions: batch.actions.narrow(0, start, len)?,
        action_pad: batch.action_pad.narrow(0, start, len)?,
    })
}

/// The worker threads of [`run_parts`]: started once (as many as the first call's parts or
/// this process's cores, whichever is more) and kept for the process's life; a later call
/// with more parts than threads queues the rest. Measured against a thread spawned per part
/// and pass (session 14, `cpu` config, batch 8 in two halves, same process, interleaved):
/// 5–15 % less time per pass.
fn pool(workers: usize) -> Result<&'static rayon::ThreadPool, BrainError> {
    static POOL: std::sync::OnceLock<Result<rayon::ThreadPool, String>> =
        std::sync::OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(workers.max(default_workers()))
            .thread_name(|i| format!("act-worker-{i}"))
            .build()
            .map_err(|e| e.to_string())
    })
    .as_ref()
    .map_err(|e| BrainError::Config(format!("cannot start the data-parallel workers: {e}")))
}

/// Runs `f` on every range concurrently on the worker threads (one range per task) and
/// returns the results in range order; the first error wins, and a part that panics is an
/// error, not a crash of the caller.
fn run_parts<T: Send>(
    ranges: &[(usize, usize)],
    f: impl Fn(usize, usize) -> Result<T, BrainError> + Sync,
) -> Result<Vec<T>, BrainError> {
    if let [(start, len)] = ranges {
        return Ok(vec![f(*start, *len)?]);
    }
    pool(ranges.len())?.install(|| {
        ranges
            .par_iter()
            .with_max_len(1)
            .map(|&(start, len)| {
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(start, len)))
                    .unwrap_or_else(|_| {
                        Err(BrainError::Config(
                            "a data-parallel worker thread panicked".into(),
                        ))
                    })
            })
            .collect()
    })
}

/// Training loss figures of a whole batch computed in parts.
#[derive(Debug, Clone, Copy)]
pub struct PartsLoss {
    /// Masked L1 of the whole batch.
    pub l1: f32,
    /// KL term of the whole batch.
    pub kl: f32,
}

/// The smallest camera image (pixels) for which a batch smaller than the worker count (one
/// robot) runs its pass with every matrix product split over the workers
/// ([`with_product_threads`]). Measured at batch 1 on 2 workers, interleaved in one process:
/// the `paper` config's 240×320 images (session 18, ten passes each) 370 ms median with the
/// products split, against 395–438 ms with the camera images split over the workers and the
/// transformer on one thread (the scheme before, session 14) and 535 ms on one thread; the
/// `cpu` config's 64×64 images were slower split either way (products: 6.6–7.6 against
/// 5.4–5.6 ms; images: 5–7 %, session 14), its products too small to share.
pub const SPLIT_MIN_PIXELS: usize = 128 * 128;

impl Act {
    /// [`Act::predict`] with the work split over up to `workers` threads; the same result
    /// (inference has no randomness). A batch of at least `workers` samples is split by
    /// sample; a smaller one (a single robot) with images of at least [`SPLIT_MIN_PIXELS`]
    /// runs as one pass whose matrix products are each split over the workers, so that
    /// batch 1 uses more than one core too.
    pub fn predict_parallel(
        &self,
        state: &Tensor,
        images: &Tensor,
        language: Option<&Tensor>,
        workers: usize,
    ) -> Result<Tensor, BrainError> {
        let b = state.dim(0)?;
        let ranges = split(b, workers);
        if ranges.len() <= 1 || b < workers {
            let c = self.config();
            if workers <= 1 || c.image_height * c.image_width < SPLIT_MIN_PIXELS {
                return self.predict(state, images, language);
            }
            return pool(workers)?.install(|| {
                with_product_threads(workers, || self.predict(state, images, language))
            });
        }
        let chunks = run_parts(&ranges, |start, len| {
            let lang = match language {
                Some(l) => Some(l.narrow(0, start, len)?),
                None => None,
            };
            self.predict(
                &state.narrow(0, start, len)?,
                &images.narrow(0, start, len)?,
                lang.as_ref(),
            )
        })?;
        Ok(Tensor::cat(&chunks, 0)?)
    }

    /// The training (`train`) or validation loss of `batch` and the gradients of `vars`,
    /// with the batch split over up to `workers` threads (each part's forward and backward
    /// pass on its own thread). The gradients are those of the whole batch's loss. `stream`
    /// seeds the step's training noise (dropout, the CVAE's sampling): each part draws from
    /// `stream` mixed with its first sample's index, whatever thread runs it.
    pub fn loss_and_grads(
        &self,
        batch: &Batch,
        train: bool,
        vars: &[Var],
        workers: usize,
        stream: u64,
    ) -> Result<(PartsLoss, GradStore), BrainError> {
        let b = batch.state.dim(0)?;
        let scale = LossScale {
            l1_elements: unpadded_elements(&batch.action_pad, batch.actions.dim(2)?)?,
            samples: b as f64,
        };
        let ranges = split(b, workers);
        let parts = run_parts(&ranges, |start, len| {
            super::rng::seed_thread(super::rng::mix(stream, start as u64));
            let p = part(batch, start, len)?;
            let loss = self.loss_scaled(&p, train, None, Some(scale))?;
            let grads = loss.total.backward()?;
            Ok((loss.l1, loss.kl, grads))
        })?;
        let mut figures = PartsLoss { l1: 0.0, kl: 0.0 };
        let mut total: Option<GradStore> = None;
        for (l1, kl, grads) in parts {
            figures.l1 += l1;
            figures.kl += kl;
            match &mut total {
                None => total = Some(grads),
                Some(t) => {
                    for v in vars {
                        let Some(g) = grads.get(v.as_tensor()) else {
                            continue;
                        };
                        let sum = match t.get(v.as_tensor()) {
                            Some(prev) => (prev + g)?,
                            None => g.clone(),
                        };
                        t.insert(v.as_tensor(), sum);
                    }
                }
            }
        }
        let grads = total.ok_or_else(|| BrainError::Config("an empty batch".into()))?;
        Ok((figures, grads))
    }
}

/// The number of data-parallel workers to use when the user gave none: the cores this
/// process may run on.
pub fn default_workers() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}
