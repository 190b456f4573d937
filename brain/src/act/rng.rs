//! The policy's random numbers, drawn from seeded ChaCha streams so that a training run is
//! reproducible: candle's CPU generator cannot be seeded (`Device::set_seed` refuses on the
//! CPU), and its initialisation, dropout and `randn_like` all draw from it.
//!
//! - Initialisation: [`seeded_var_builder`] creates each parameter, in the order the model asks
//!   for them, from one stream seeded by the training seed, with the distribution its
//!   [`Init`] hint names (as candle's `Init::var` would).
//! - Training noise (dropout masks, the CVAE's reparameterisation noise): one stream per
//!   thread ([`seed_thread`]); each data-parallel part seeds its thread from the step's seed
//!   and its index, so the draws do not depend on thread scheduling. A thread that was never
//!   seeded draws from the operating system's entropy (the behaviour before seeding existed).

use std::cell::RefCell;
use std::sync::Mutex;

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::{Init, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

thread_local! {
    static STREAM: RefCell<Option<ChaCha8Rng>> = const { RefCell::new(None) };
}

/// A seed derived from `seed` and `index` (SplitMix64 finaliser): distinct, well-mixed
/// streams for neighbouring steps and parts.
pub fn mix(seed: u64, index: u64) -> u64 {
    let mut z = seed ^ index.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Seeds this thread's stream of training noise.
pub fn seed_thread(seed: u64) {
    STREAM.with(|s| *s.borrow_mut() = Some(ChaCha8Rng::seed_from_u64(seed)));
}

fn with_stream<T>(f: impl FnOnce(&mut ChaCha8Rng) -> T) -> T {
    STREAM.with(|s| {
        let mut s = s.borrow_mut();
        let rng = s.get_or_insert_with(|| ChaCha8Rng::from_rng(&mut rand::rng()));
        f(rng)
    })
}

/// One N(0, 1) draw (Box–Muller).
pub fn standard_normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// `shape` values N(0, 1) from this thread's stream.
pub fn randn(shape: &Shape, dev: &Device) -> candle_core::Result<Tensor> {
    let v: Vec<f32> = with_stream(|r| {
        (0..shape.elem_count())
            .map(|_| standard_normal(r) as f32)
            .collect()
    });
    Tensor::from_vec(v, shape, dev)
}

/// A dropout mask of `shape` from this thread's stream: 0 with probability `p`, else
/// 1/(1 − p).
pub fn dropout_mask(shape: &Shape, p: f32, dev: &Device) -> candle_core::Result<Tensor> {
    let keep = 1.0 / (1.0 - p);
    let v: Vec<f32> = with_stream(|r| {
        (0..shape.elem_count())
            .map(|_| if r.random::<f32>() < p { 0.0 } else { keep })
            .collect()
    });
    Tensor::from_vec(v, shape, dev)
}

/// Values of `shape` as `init` describes them, from `rng`.
fn initial(init: Init, shape: &Shape, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let n = shape.elem_count();
    let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| -> Vec<f32> {
        (0..n).map(|_| rng.random_range(lo..up) as f32).collect()
    };
    let gaussian = |rng: &mut ChaCha8Rng, mean: f64, std: f64| -> Vec<f32> {
        (0..n)
            .map(|_| (mean + std * standard_normal(rng)) as f32)
            .collect()
    };
    match init {
        Init::Const(c) => vec![c as f32; n],
        Init::Uniform { lo, up } => uniform(rng, lo, up),
        Init::Randn { mean, stdev } => gaussian(rng, mean, stdev),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(rng, -bound, bound)
                }
                NormalOrUniform::Normal => gaussian(rng, 0.0, std),
            }
        }
    }
}

/// A `VarMap` backend that creates missing parameters from a seeded stream.
struct SeededInit {
    map: VarMap,
    rng: Mutex<ChaCha8Rng>,
}

impl SimpleBackend for SeededInit {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        init: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut data =
            self.map.data().lock().map_err(|_| {
                candle_core::Error::Msg("the parameter map's lock is poisoned".into())
            })?;
        if let Some(v) = data.get(name) {
            if v.shape() != &shape {
                candle_core::bail!("shape mismatch on {name}: {shape:?} <> {:?}", v.shape());
            }
            return Ok(v.as_tensor().clone());
        }
        let values = {
            let mut rng = self.rng.lock().map_err(|_| {
                candle_core::Error::Msg("the init stream's lock is poisoned".into())
            })?;
            initial(init, &shape, &mut rng)
        };
        let var = Var::from_tensor(&Tensor::from_vec(values, &shape, dev)?.to_dtype(dtype)?)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("{name}: parameters are created with a shape and an init, not looked up")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.map.data().lock().is_ok_and(|d| d.contains_key(name))
    }
}

/// A `VarBuilder` over `map` that creates each missing parameter from a stream seeded by
/// `seed`, in the order the model asks for them: the same seed, the same initial weights.
pub fn seeded_var_builder(
    map: &VarMap,
    seed: u64,
    dtype: DType,
    dev: &Device,
) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(SeededInit {
            map: map.clone(),
            rng: Mutex::new(ChaCha8Rng::seed_from_u64(mix(seed, 0x1417))),
        }),
        dtype,
        dev.clone(),
    )
}
