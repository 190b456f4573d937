//! Winograd F(2×2, 3×3) convolution (Lavin & Gray, 2016) for the backbones' 3×3, stride-1,
//! padding-1 convolutions: the output in 2×2 tiles, each from a 4×4 input tile, as
//!
//! ```text
//! Y = Aᵀ [ Σ_c (G g Gᵀ) ⊙ (Bᵀ d B) ] A
//! ```
//!
//! so the products are 16 matrix products `(C_out × C_in) · (C_in × tiles)` — 16 multiplies
//! per tile and channel pair where im2col's product has 36 (2.25× fewer), and the
//! transformed input is 4× the input where im2col's columns are 9×.
//!
//! Three linear transforms ([`Stage`]) around one batched [`matmul`]: the input's tiles
//! `(C, N, H, W)` → `(16, C, T)`, the weight `(K, C, 3, 3)` → `(16, K, C)`, and the product
//! `(16, K, T)` → the output `(K, N, H, W)`. Each transform's backward pass is its adjoint
//! (the transposed matrices, the input's tiles scattered back where they overlap), and the
//! product's backward is the usual pair of products, so training runs the same 2.25× fewer
//! multiplies; the gradients are exactly those of the convolution, up to rounding.
//!
//! Where it is used, and why there only: `backbone::winograd_pays` (wide channels over many
//! tiles; the weight transform's cost does not shrink with the map). Measured on the
//! `paper` config (two workers, one process alternating with and without it): a training
//! step 10.3 → 9.3 s, inference at batch 8 2.72 → 2.54 s, at batch 1 within the noise.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};

use super::matmul::matmul;
use super::ops::{contiguous_f32, written_whole};

/// The tiling of an `(C, N, H, W)` map (or of the output `(K, N, H, W)`, with `c` = K).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Tiles {
    c: usize,
    n: usize,
    h: usize,
    w: usize,
}

impl Tiles {
    /// Tile rows and columns: 2×2 output tiles cover `H × W` (the last row or column of
    /// tiles half outside when a side is odd).
    fn grid(&self) -> (usize, usize) {
        (self.h.div_ceil(2), self.w.div_ceil(2))
    }

    /// Tiles per channel: `T = N · ⌈H/2⌉ · ⌈W/2⌉`.
    fn count(&self) -> usize {
        let (th, tw) = self.grid();
        self.n * th * tw
    }

    fn len(&self) -> usize {
        self.c * self.n * self.h * self.w
    }
}

/// Kernels transformed together: each of the 16 rows of the transformed weight is then
/// read or written in runs of `BLOCK` contiguous values, not one value per kernel — the 16
/// rows lie a multiple of 4 KiB apart for most shapes, so one value per row per kernel
/// made every access hit the same cache set.
const BLOCK: usize = 16;

/// Up to [`BLOCK`] transformed kernels, `[j][ξ]`.
type Block = [[f32; 16]; BLOCK];

/// Writes `len` transformed kernels into the 16 rows (`stride` apart) of `dst`, from column
/// `index`.
fn scatter(dst: &mut [f32], stride: usize, index: usize, block: &Block, len: usize) {
    for xi in 0..16 {
        let row = &mut dst[xi * stride + index..][..len];
        for (o, tile) in row.iter_mut().zip(block) {
            *o = tile[xi];
        }
    }
}

/// Reads `len` transformed kernels from the 16 rows (`stride` apart) of `src`, from column
/// `index`.
fn gather(src: &[f32], stride: usize, index: usize, len: usize) -> Block {
    let mut block = [[0f32; 16]; BLOCK];
    for xi in 0..16 {
        for (tile, v) in block.iter_mut().zip(&src[xi * stride + index..][..len]) {
            tile[xi] = *v;
        }
    }
    block
}

/// A 4×4 matrix as the 16 values of one transformed kernel (row-major) and back.
fn flat(m: &[[f32; 4]; 4]) -> [f32; 16] {
    std::array::from_fn(|e| m[e / 4][e % 4])
}

fn square(v: &[f32; 16]) -> [[f32; 4]; 4] {
    std::array::from_fn(|i| std::array::from_fn(|j| v[4 * i + j]))
}

/// `Bᵀ d`, one column of an input tile.
#[inline]
fn bt(d: [f32; 4]) -> [f32; 4] {
    [d[0] - d[2], d[1] + d[2], d[2] - d[1], d[1] - d[3]]
}

/// `B v`, the adjoint of [`bt`].
#[inline]
fn b(v: [f32; 4]) -> [f32; 4] {
    [v[0], v[1] - v[2] + v[3], v[1] + v[2] - v[0], -v[3]]
}

/// `G g`, one column of a 3×3 kernel.
#[inline]
fn g(w: [f32; 3]) -> [f32; 4] {
    let half = 0.5 * (w[0] + w[2]);
    [w[0], half + 0.5 * w[1], half - 0.5 * w[1], w[2]]
}

/// `Gᵀ u`, the adjoint of [`g`].
#[inline]
fn gt(u: [f32; 4]) -> [f32; 3] {
    let sum = 0.5 * (u[1] + u[2]);
    [u[0] + sum, 0.5 * (u[1] - u[2]), sum + u[3]]
}

/// `Aᵀ m`, one column of a transformed product.
#[inline]
fn at(m: [f32; 4]) -> [f32; 2] {
    [m[0] + m[1] + m[2], m[1] - m[2] - m[3]]
}

/// `A y`, the adjoint of [`at`].
#[inline]
fn a(y: [f32; 2]) -> [f32; 4] {
    [y[0], y[0] + y[1], y[0] - y[1], -y[1]]
}

/// `M X Mᵀ` for the square `X`, where `f(v) = M v`: `f` down every column, then along every
/// row.
#[inline]
fn both<const I: usize, const O: usize>(
    x: &[[f32; I]; I],
    f: impl Fn([f32; I]) -> [f32; O],
) -> [[f32; O]; O] {
    let mut tmp = [[0f32; I]; O];
    for j in 0..I {
        let col = f(std::array::from_fn(|i| x[i][j]));
        for (row, v) in tmp.iter_mut().zip(col) {
            row[j] = v;
        }
    }
    tmp.map(&f)
}

/// One of the three transforms, or (`adjoint`) its transpose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stage {
    /// `(C, N, H, W)` → `(16, C, T)`: every 4×4 input tile (zero outside the map) as
    /// `Bᵀ d B`.
    Input(Tiles),
    /// `(K, C, 3, 3)` → `(16, K, C)`: every kernel as `G g Gᵀ`.
    Weight { k: usize, c: usize },
    /// `(16, K, T)` → `(K, N, H, W)`: every tile's `Aᵀ m A`, cropped to the map.
    Output(Tiles),
}

#[derive(Debug, Clone, Copy)]
struct Transform {
    stage: Stage,
    adjoint: bool,
}

impl Transform {
    /// `(inputs, outputs)` element counts.
    fn lens(&self) -> (usize, usize) {
        let (src, dst) = match self.stage {
            Stage::Input(t) => (t.len(), 16 * t.c * t.count()),
            Stage::Weight { k, c } => (9 * k * c, 16 * k * c),
            Stage::Output(t) => (16 * t.c * t.count(), t.len()),
        };
        if self.adjoint { (dst, src) } else { (src, dst) }
    }

    fn shape(&self) -> Shape {
        let (forward, adjoint) = match self.stage {
            Stage::Input(t) => (
                Shape::from((16, t.c, t.count())),
                Shape::from((t.c, t.n, t.h, t.w)),
            ),
            Stage::Weight { k, c } => (Shape::from((16, k, c)), Shape::from((k, c, 3, 3))),
            Stage::Output(t) => (
                Shape::from((t.c, t.n, t.h, t.w)),
                Shape::from((16, t.c, t.count())),
            ),
        };
        if self.adjoint { adjoint } else { forward }
    }

    fn run(&self, src: &[f32]) -> Vec<f32> {
        match (self.stage, self.adjoint) {
            (Stage::Input(t), false) => input(t, src),
            (Stage::Input(t), true) => input_adjoint(t, src),
            (Stage::Weight { k, c }, adjoint) => weight(k * c, src, adjoint),
            (Stage::Output(t), false) => output(t, src),
            (Stage::Output(t), true) => output_adjoint(t, src),
        }
    }
}

impl CustomOp1 for Transform {
    fn name(&self) -> &'static str {
        match (self.stage, self.adjoint) {
            (Stage::Input(_), false) => "winograd-input",
            (Stage::Input(_), true) => "winograd-input-adjoint",
            (Stage::Weight { .. }, false) => "winograd-weight",
            (Stage::Weight { .. }, true) => "winograd-weight-adjoint",
            (Stage::Output(_), false) => "winograd-output",
            (Stage::Output(_), true) => "winograd-output-adjoint",
        }
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let src = contiguous_f32(s, l, self.name())?;
        if src.len() != self.lens().0 {
            return Err(candle_core::Error::Msg(format!(
                "{}: {} elements, expected {}",
                self.name(),
                src.len(),
                self.lens().0
            )));
        }
        Ok((CpuStorage::F32(self.run(src)), self.shape()))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let adjoint = Self {
            adjoint: !self.adjoint,
            ..*self
        };
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&adjoint)?))
    }
}

/// The tiles row by row, each tile row's transform separated into a pass down the columns
/// and one along the row, each element-wise over contiguous runs (the rows split into their
/// even and odd columns where a tile's columns interleave): `f(plane, ty, index)` for the
/// plane's offset in the map, the tile row and the index `c·T + t` of its first tile in a
/// transformed `(16, C, T)` matrix.
fn for_each_tile_row(t: Tiles, mut f: impl FnMut(usize, usize, usize)) {
    let (th, tw) = t.grid();
    for plane in 0..t.c * t.n {
        for ty in 0..th {
            f(plane * t.h * t.w, ty, (plane * th + ty) * tw);
        }
    }
}

/// 4 rows of a transformed `(16, ·, T)` matrix (`stride` apart), each from column `index`,
/// `len` long: rows `first + k·step` — row `i` of the tiles' 4×4 values with `(4i, 1)`,
/// column `j` with `(j, 4)`.
fn tile_rows(
    m: &[f32],
    stride: usize,
    (first, step): (usize, usize),
    index: usize,
    len: usize,
) -> [&[f32]; 4] {
    std::array::from_fn(|k| &m[(first + k * step) * stride + index..][..len])
}

/// `(C, N, H, W)` → `(16, C, T)`: `Bᵀ d B` of every 4×4 input tile (rows `2ty − 1 ..
/// 2ty + 3`, columns `2tx − 1 .. 2tx + 3`, zero outside the map).
///
/// Each of a tile row's 4 input rows is split into its even and odd padded columns (`e[t]`
/// = column `2t − 1`, `o[t]` = column `2t`), so that tile `tx` reads `(e[tx], o[tx],
/// e[tx + 1], o[tx + 1])`: `Bᵀ` down the rows and then along them are both element-wise
/// passes over contiguous runs of `tw + 1` values.
#[allow(unsafe_code)] // the output is not zero-filled first: every element is written once
fn input(t: Tiles, x: &[f32]) -> Vec<f32> {
    let (_, tw) = t.grid();
    let run = tw + 1;
    let stride = t.c * t.count();
    // Rows 0..4 even columns, then rows 0..4 odd columns; transformed down the rows in place.
    let mut eo = vec![0f32; 8 * run];
    let fill = |v: &mut [MaybeUninit<f32>]| {
        for_each_tile_row(t, |plane, ty, index| {
            let (even, odd) = eo.split_at_mut(4 * run);
            for i in 0..4 {
                let (e, o) = (&mut even[i * run..][..run], &mut odd[i * run..][..run]);
                e.fill(0.0);
                o.fill(0.0);
                let y = (2 * ty + i).wrapping_sub(1);
                if y >= t.h {
                    continue;
                }
                let src = &x[plane + y * t.w..][..t.w];
                // Column 2t − 1 for t ≥ 1 (odd columns of the map), column 2t (even ones).
                for (e, pair) in e[1..].iter_mut().zip(src[1..].chunks(2)) {
                    *e = pair[0];
                }
                for (o, pair) in o.iter_mut().zip(src.chunks(2)) {
                    *o = pair[0];
                }
            }
            for half in [even, odd] {
                down_in_place(half, run, bt);
            }
            let (even, odd) = eo.split_at(4 * run);
            for i in 0..4 {
                let (e, o) = (&even[i * run..][..run], &odd[i * run..][..run]);
                let (e1, o1) = (&e[1..], &o[1..]);
                let row = |j: usize| (4 * i + j) * stride + index;
                zip_map(&mut v[row(0)..][..tw], e, e1, |a, b| a - b);
                zip_map(&mut v[row(1)..][..tw], o, e1, |a, b| a + b);
                zip_map(&mut v[row(2)..][..tw], e1, o, |a, b| a - b);
                zip_map(&mut v[row(3)..][..tw], o, o1, |a, b| a - b);
            }
        });
    };
    // SAFETY: the tile rows' runs `index .. index + tw` cover `0 .. stride` in each of the
    // 16 rows (index = (plane·th + ty)·tw over every plane and tile row), so every element
    // is written.
    unsafe { written_whole(16 * stride, fill) }
}

/// `dst[i] = f(a[i], b[i])` over `dst`'s length.
fn zip_map(dst: &mut [MaybeUninit<f32>], a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) {
    for ((d, &a), &b) in dst.iter_mut().zip(a).zip(b) {
        d.write(f(a, b));
    }
}

/// `f` down every column of the 4 rows of `rows` (each `width` long), in place.
fn down_in_place(rows: &mut [f32], width: usize, f: impl Fn([f32; 4]) -> [f32; 4]) {
    let (r0, rest) = rows.split_at_mut(width);
    let (r1, rest) = rest.split_at_mut(width);
    let (r2, r3) = rest.split_at_mut(width);
    for (((a, b), c), d) in r0.iter_mut().zip(r1).zip(r2).zip(&mut r3[..width]) {
        [*a, *b, *c, *d] = f([*a, *b, *c, *d]);
    }
}

/// The adjoint of [`input`]: every tile's `B v Bᵀ` added back where the tile was read.
/// Along a tile row, tile `tx` adds its 4 columns to padded columns `2tx .. 2tx + 4`, so
/// the even padded columns (`e[t]`, input column `2t − 1`) and the odd ones (`o[t]`,
/// column `2t`) are each a sum of two contiguous element-wise runs; `B` down the rows is
/// then one more element-wise pass, and the rows are added back interleaved.
fn input_adjoint(t: Tiles, dv: &[f32]) -> Vec<f32> {
    let (_, tw) = t.grid();
    let run = tw + 1;
    let stride = t.c * t.count();
    let mut dx = vec![0f32; t.len()];
    // Rows 0..4 even padded columns, then rows 0..4 odd ones.
    let mut eo = vec![0f32; 8 * run];
    for_each_tile_row(t, |plane, ty, index| {
        let (even, odd) = eo.split_at_mut(4 * run);
        for i in 0..4 {
            let [v0, v1, v2, v3] = tile_rows(dv, stride, (4 * i, 1), index, tw);
            let (e, o) = (&mut even[i * run..][..run], &mut odd[i * run..][..run]);
            // B v = (v0, v1 − v2 + v3, v1 + v2 − v0, −v3) at padded columns 2tx .. 2tx + 4.
            e[tw] = 0.0;
            o[tw] = 0.0;
            for k in 0..tw {
                e[k] = v0[k];
                o[k] = v1[k] - v2[k] + v3[k];
            }
            for k in 0..tw {
                e[k + 1] += v1[k] + v2[k] - v0[k];
                o[k + 1] -= v3[k];
            }
        }
        for half in [even, odd] {
            down_in_place(half, run, b);
        }
        let (even, odd) = eo.split_at(4 * run);
        for i in 0..4 {
            let y = (2 * ty + i).wrapping_sub(1);
            if y >= t.h {
                continue;
            }
            let out = &mut dx[plane + y * t.w..][..t.w];
            // Input column 2t − 1 from e[t] (t ≥ 1), column 2t from o[t].
            for (pair, e) in out[1..].chunks_mut(2).zip(&even[i * run + 1..]) {
                pair[0] += e;
            }
            for (pair, o) in out.chunks_mut(2).zip(&odd[i * run..]) {
                pair[0] += o;
            }
        }
    });
    dx
}

/// `kernels` 3×3 kernels `(·, 3, 3)` → `(16, ·)` as `G g Gᵀ`, or (`adjoint`) back as
/// `Gᵀ u G`.
fn weight(kernels: usize, src: &[f32], adjoint: bool) -> Vec<f32> {
    let mut out = vec![0f32; if adjoint { 9 } else { 16 } * kernels];
    let mut block = [[0f32; 16]; BLOCK];
    for first in (0..kernels).step_by(BLOCK) {
        let len = BLOCK.min(kernels - first);
        if adjoint {
            let block = gather(src, kernels, first, len);
            for (j, tile) in block.iter().take(len).enumerate() {
                let w = both(&square(tile), gt);
                out[(first + j) * 9..][..9].copy_from_slice(&w.concat());
            }
        } else {
            for (j, tile) in block.iter_mut().take(len).enumerate() {
                let w: [[f32; 3]; 3] = std::array::from_fn(|i| {
                    std::array::from_fn(|jj| src[(first + j) * 9 + 3 * i + jj])
                });
                *tile = flat(&both(&w, g));
            }
            scatter(&mut out, kernels, first, &block, len);
        }
    }
    out
}

/// `(16, K, T)` → `(K, N, H, W)`: every tile's `Aᵀ m A`, cropped to the map: `Aᵀ` down
/// each of the tile's 4 columns (element-wise over the tile row's contiguous runs), then
/// along the 2 resulting rows, written interleaved into the map's two output rows.
#[allow(unsafe_code)] // the output is not zero-filled first: every element is written once
fn output(t: Tiles, m: &[f32]) -> Vec<f32> {
    let (_, tw) = t.grid();
    let stride = t.c * t.count();
    // Output row r's 4 columns, `tw` long each: `cols[(4r + j)·tw ..]`.
    let mut cols = vec![0f32; 8 * tw];
    let fill = |y: &mut [MaybeUninit<f32>]| {
        for_each_tile_row(t, |plane, ty, index| {
            let (top, bottom) = cols.split_at_mut(4 * tw);
            for j in 0..4 {
                let [m0, m1, m2, m3] = tile_rows(m, stride, (j, 4), index, tw);
                let (c0, c1) = (&mut top[j * tw..][..tw], &mut bottom[j * tw..][..tw]);
                for (k, (c0, c1)) in c0.iter_mut().zip(c1.iter_mut()).enumerate() {
                    [*c0, *c1] = at([m0[k], m1[k], m2[k], m3[k]]);
                }
            }
            for r in 0..2 {
                let oy = 2 * ty + r;
                if oy >= t.h {
                    continue;
                }
                let [q0, q1, q2, q3] = std::array::from_fn(|j| &cols[(4 * r + j) * tw..][..tw]);
                let out = &mut y[plane + oy * t.w..][..t.w];
                let mut pairs = out.chunks_exact_mut(2);
                for (k, pair) in pairs.by_ref().enumerate() {
                    let [y0, y1] = at([q0[k], q1[k], q2[k], q3[k]]);
                    pair[0].write(y0);
                    pair[1].write(y1);
                }
                if let [last] = pairs.into_remainder() {
                    let k = tw - 1;
                    last.write(at([q0[k], q1[k], q2[k], q3[k]])[0]);
                }
            }
        });
    };
    // SAFETY: every plane's rows `0 .. h` (two per tile row, the second cropped when `h`
    // is odd) are written whole, `w` values each.
    unsafe { written_whole(t.len(), fill) }
}

/// The adjoint of [`output`]: every tile's `A g Aᵀ` (zero outside the map). Each of a
/// tile row's two output rows is split into its even and odd columns once; `A` down the
/// rows and along them are then element-wise passes over contiguous runs.
#[allow(unsafe_code)] // the output is not zero-filled first: every element is written once
fn output_adjoint(t: Tiles, dy: &[f32]) -> Vec<f32> {
    let (_, tw) = t.grid();
    let stride = t.c * t.count();
    // Rows 0..4 (after `A` down the two output rows) even columns, then odd ones.
    let mut eo = vec![0f32; 8 * tw];
    let fill = |dm: &mut [MaybeUninit<f32>]| {
        for_each_tile_row(t, |plane, ty, index| {
            let (even, odd) = eo.split_at_mut(4 * tw);
            for r in 0..2 {
                let (e, o) = (&mut even[r * tw..][..tw], &mut odd[r * tw..][..tw]);
                e.fill(0.0);
                o.fill(0.0);
                let oy = 2 * ty + r;
                if oy >= t.h {
                    continue;
                }
                let src = &dy[plane + oy * t.w..][..t.w];
                for ((e, o), pair) in e.iter_mut().zip(o.iter_mut()).zip(src.chunks(2)) {
                    *e = pair[0];
                    *o = pair.get(1).copied().unwrap_or(0.0);
                }
            }
            for half in [even, odd] {
                // A y = (y0, y0 + y1, y0 − y1, −y1) down the two rows, into rows 0..4.
                let (y0, rest) = half.split_at_mut(tw);
                let (y1, rest) = rest.split_at_mut(tw);
                let (r2, r3) = rest.split_at_mut(tw);
                for (((p, q), r), s) in y0.iter_mut().zip(y1.iter_mut()).zip(r2).zip(r3) {
                    [*p, *q, *r, *s] = a([*p, *q]);
                }
            }
            let (even, odd) = eo.split_at(4 * tw);
            for i in 0..4 {
                let (e, o) = (&even[i * tw..][..tw], &odd[i * tw..][..tw]);
                let row = |j: usize| (4 * i + j) * stride + index;
                zip_map(&mut dm[row(0)..][..tw], e, o, |e, _| e);
                zip_map(&mut dm[row(1)..][..tw], e, o, |e, o| e + o);
                zip_map(&mut dm[row(2)..][..tw], e, o, |e, o| e - o);
                zip_map(&mut dm[row(3)..][..tw], e, o, |_, o| -o);
            }
        });
    };
    // SAFETY: as in [`input`], the tile rows' runs cover every element of the 16 rows.
    unsafe { written_whole(16 * stride, fill) }
}

/// A 3×3 convolution with stride 1 and zero padding 1 (no bias) of `x` `(C, N, H, W)` with
/// `weight` `(K, C, 3, 3)`: `(K, N, H, W)`, the im2col convolution's result up to rounding,
/// with 2.25× fewer multiplies forward and backward.
pub fn conv3x3(x: &Tensor, weight: &Tensor) -> candle_core::Result<Tensor> {
    let (c, n, h, w) = x.dims4()?;
    let (k, wc, kh, kw) = weight.dims4()?;
    if wc != c || (kh, kw) != (3, 3) {
        return Err(candle_core::Error::Msg(format!(
            "winograd conv3x3: a (K, {c}, 3, 3) weight for {c} input channels, got {:?}",
            weight.dims()
        )));
    }
    let apply = |t: &Tensor, stage| {
        t.contiguous()?.apply_op1(Transform {
            stage,
            adjoint: false,
        })
    };
    let v = apply(x, Stage::Input(Tiles { c, n, h, w }))?;
    let u = apply(weight, Stage::Weight { k, c })?;
    let m = matmul(&u, &v)?;
    apply(&m, Stage::Output(Tiles { c: k, n, h, w }))
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::{Stage, Tiles, Transform, conv3x3};
    use crate::act::ops::im2col;
    use crate::act::tests::{assert_same_gradients, max_abs_diff as max_diff};

    fn im2col_conv(x: &Tensor, w: &Tensor) -> candle_core::Result<Tensor> {
        let (_, n, h, wd) = x.dims4()?;
        let (k, c, _, _) = w.dims4()?;
        w.reshape((k, c * 9))?
            .matmul(&im2col(x, 3, 1, 1)?)?
            .reshape((k, n, h, wd))
    }

    /// Against the im2col convolution, values and both gradients, on even, odd and
    /// one-pixel sides.
    #[test]
    fn conv3x3_matches_im2col_values_and_gradients() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        for (c, k, n, h, w) in [
            (3, 4, 2, 6, 8),
            (5, 2, 1, 7, 5),
            (2, 3, 3, 1, 1),
            (4, 4, 1, 2, 9),
        ] {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (c, n, h, w), &dev)?)?;
            let wt = Var::from_tensor(&Tensor::randn(0f32, 1.0, (k, c, 3, 3), &dev)?)?;
            let ours = conv3x3(x.as_tensor(), wt.as_tensor())?;
            let theirs = im2col_conv(x.as_tensor(), wt.as_tensor())?;
            let what = format!("{c}→{k}, {n}×{h}×{w}");
            assert_eq!(ours.dims(), theirs.dims(), "{what}");
            assert!(max_diff(&ours, &theirs) < 1e-4, "values {what}");
            let vars = [("input", &x), ("weight", &wt)];
            assert_same_gradients(&ours, &theirs, &vars, 1e-4, &what)?;
        }
        assert!(
            conv3x3(
                &Tensor::zeros((3, 1, 4, 4), candle_core::DType::F32, &dev)?,
                &Tensor::zeros((2, 4, 3, 3), candle_core::DType::F32, &dev)?
            )
            .is_err()
        );
        Ok(())
    }

    /// Each transform's adjoint is its transpose: `⟨T x, y⟩ = ⟨x, Tᵀ y⟩` for random `x`, `y`.
    #[test]
    fn adjoints_are_transposes() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let tiles = Tiles {
            c: 2,
            n: 2,
            h: 5,
            w: 6,
        };
        for stage in [
            Stage::Input(tiles),
            Stage::Weight { k: 3, c: 2 },
            Stage::Output(tiles),
        ] {
            let fwd = Transform {
                stage,
                adjoint: false,
            };
            let adj = Transform {
                stage,
                adjoint: true,
            };
            let (src, dst) = fwd.lens();
            let x = Tensor::randn(0f32, 1.0, src, &dev)?;
            let y = Tensor::randn(0f32, 1.0, dst, &dev)?;
            let tx = x.apply_op1_no_bwd(&fwd)?.flatten_all()?;
            let ty = y.apply_op1_no_bwd(&adj)?.flatten_all()?;
            let lhs = (tx * &y)?.sum_all()?.to_scalar::<f32>()?;
            let rhs = (ty * &x)?.sum_all()?.to_scalar::<f32>()?;
            assert!(
                (lhs - rhs).abs() < 1e-3 * lhs.abs().max(1.0),
                "{stage:?}: {lhs} vs {rhs}"
            );
        }
        Ok(())
    }
}
