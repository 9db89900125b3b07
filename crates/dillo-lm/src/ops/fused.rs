//! Fused training ops for f32 CPU tensors that carry gradients: each is one graph node whose forward
//! and backward are single sweeps over the rows.
//!
//! The same functions built from candle's ops leave 5-10 nodes each in the graph (RMS norm: square,
//! mean, add, sqrt, reciprocal, two products; softmax: max, subtract, exp, sum, divide), and candle's
//! backward pass allocates a zeroed gradient for every node before adding into it. In a training step
//! those sweeps cost as much as a large share of the matmuls. The public functions in [`super`] route
//! here only for inputs in autograd ([`applies`]), so inference keeps its numerics; the tests check
//! values and gradients against the composed ops.

use std::cell::Cell;

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Storage, Tensor};
use rayon::prelude::*;

use super::contiguous_f32 as contiguous;
use crate::error::Result;

/// Whether the fused ops serve `x`: an f32 CPU tensor in autograd.
pub(crate) fn applies(x: &Tensor) -> bool {
    x.track_op() && x.dtype() == DType::F32 && x.device().is_cpu()
}

/// Elements above which a sweep is split across the rayon threads.
const PARALLEL_ELEMENTS: usize = 1 << 16;

/// Runs `f(row, out_row)` over the rows of length `n` of `out`, in parallel when the sweep is large.
fn for_rows(out: &mut [f32], n: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    if out.len() > PARALLEL_ELEMENTS && candle_core::utils::get_num_threads() > 1 {
        let rows_per_task = (PARALLEL_ELEMENTS / 4 / n.max(1)).max(1);
        out.par_chunks_mut(rows_per_task * n)
            .enumerate()
            .for_each(|(c, chunk)| {
                for (i, row) in chunk.chunks_mut(n).enumerate() {
                    f(c * rows_per_task + i, row);
                }
            });
    } else {
        for (i, row) in out.chunks_mut(n).enumerate() {
            f(i, row);
        }
    }
}

/// Calls `f` with the values of an f32 CPU tensor (made contiguous first).
pub(super) fn with_values<R>(
    t: &Tensor,
    op: &str,
    f: impl FnOnce(&[f32]) -> R,
) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    let Storage::Cpu(s) = &*s else {
        candle_core::bail!("{op}: CPU tensors only");
    };
    Ok(f(contiguous(s, l, op)?))
}

/// The values of an f32 CPU tensor as a vector.
fn to_vec(t: &Tensor, op: &str) -> Result<Vec<f32>> {
    Ok(with_values(t, op, |v| v.to_vec())?)
}

/// A new tensor of `shape` from values computed on the CPU.
fn tensor(values: Vec<f32>, shape: &Shape) -> candle_core::Result<Tensor> {
    Tensor::from_vec(values, shape, &candle_core::Device::Cpu)
}

/// `1 / sqrt(mean(x^2) + eps)` of one row, summed in f64.
fn inverse_rms(row: &[f32], eps: f64) -> f32 {
    let sq: f64 = row.iter().map(|&v| (v as f64) * (v as f64)).sum();
    (1.0 / (sq / row.len() as f64 + eps).sqrt()) as f32
}

/// Fused [`super::rms_norm`]: `x / rms(x) * scale` over the last dimension, `scale` (n) frozen.
pub(crate) fn rms_norm(x: &Tensor, scale: &Tensor, eps: f64) -> Result<Tensor> {
    let scale = to_vec(scale, "rms_norm")?;
    Ok(x.contiguous()?.apply_op1(RmsNorm { scale, eps })?)
}

struct RmsNorm {
    scale: Vec<f32>,
    eps: f64,
}

impl CustomOp1 for RmsNorm {
    fn name(&self) -> &'static str {
        "fused-rms-norm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l, "rms_norm")?;
        let n = self.scale.len();
        if l.dims().last() != Some(&n) {
            candle_core::bail!("rms_norm: last dimension {:?}, scale {n}", l.dims());
        }
        let mut out = vec![0f32; x.len()];
        for_rows(&mut out, n, |r, y| {
            let xr = &x[r * n..(r + 1) * n];
            let inv = inverse_rms(xr, self.eps);
            for ((y, &v), &s) in y.iter_mut().zip(xr).zip(&self.scale) {
                *y = v * inv * s;
            }
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        // y_i = x_i r s_i with r = (mean(x^2) + eps)^-1/2:
        // dx_j = r s_j g_j - r^3 x_j / n * sum_i g_i s_i x_i
        let n = self.scale.len();
        let dx = with_values(arg, "rms_norm", |x| {
            with_values(grad, "rms_norm", |g| {
                let mut dx = vec![0f32; x.len()];
                for_rows(&mut dx, n, |r, d| {
                    let (xr, gr) = (&x[r * n..(r + 1) * n], &g[r * n..(r + 1) * n]);
                    let inv = inverse_rms(xr, self.eps);
                    let dot: f64 = xr
                        .iter()
                        .zip(gr)
                        .zip(&self.scale)
                        .map(|((&x, &g), &s)| (x * g * s) as f64)
                        .sum();
                    let c = (inv as f64).powi(3) * dot / n as f64;
                    let c = c as f32;
                    for (((d, &x), &g), &s) in d.iter_mut().zip(xr).zip(gr).zip(&self.scale) {
                        *d = inv * s * g - c * x;
                    }
                });
                dx
            })
        })??;
        Ok(Some(tensor(dx, arg.shape())?))
    }
}

/// Fused [`super::softmax`] over the last dimension.
pub(crate) fn softmax(x: &Tensor) -> Result<Tensor> {
    Ok(x.contiguous()?.apply_op1(Softmax)?)
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "fused-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l, "softmax")?;
        let n = *l.dims().last().unwrap_or(&1);
        let mut out = x.to_vec();
        for_rows(&mut out, n, |_, row| {
            let (_, sum) = crate::kernels::exp_shifted_in_place(row);
            let inv = 1.0 / sum;
            row.iter_mut().for_each(|v| *v *= inv);
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        // dx = y (g - sum(g y))
        let n = *arg.dims().last().unwrap_or(&1);
        let dx = with_values(res, "softmax", |y| {
            with_values(grad, "softmax", |g| {
                let mut dx = vec![0f32; y.len()];
                for_rows(&mut dx, n, |r, d| {
                    let (yr, gr) = (&y[r * n..(r + 1) * n], &g[r * n..(r + 1) * n]);
                    let dot: f32 = yr.iter().zip(gr).map(|(&y, &g)| y * g).sum();
                    for ((d, &y), &g) in d.iter_mut().zip(yr).zip(gr) {
                        *d = y * (g - dot);
                    }
                });
                dx
            })
        })??;
        Ok(Some(tensor(dx, arg.shape())?))
    }
}

/// Fused [`super::rope`]: `x` (..., t, d), `cos` / `sin` (t, d / 2), rotate-half layout.
pub(crate) fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let op = Rope {
        cos: to_vec(cos, "rope")?,
        sin: to_vec(sin, "rope")?,
        half: cos.dim(1)?,
        positions: cos.dim(0)?,
    };
    Ok(x.contiguous()?.apply_op1(op)?)
}

struct Rope {
    cos: Vec<f32>,
    sin: Vec<f32>,
    half: usize,
    positions: usize,
}

impl Rope {
    /// Rotates every row of `x` by its position's angles (`sign` -1: the inverse rotation, which is
    /// the transpose and so the backward pass).
    fn rotate(&self, x: &[f32], sign: f32) -> Vec<f32> {
        let (h, d) = (self.half, 2 * self.half);
        let mut out = vec![0f32; x.len()];
        for_rows(&mut out, d, |r, y| {
            let p = r % self.positions;
            let (c, s) = (&self.cos[p * h..(p + 1) * h], &self.sin[p * h..(p + 1) * h]);
            let xr = &x[r * d..(r + 1) * d];
            let (x1, x2) = xr.split_at(h);
            let (y1, y2) = y.split_at_mut(h);
            for i in 0..h {
                let s = sign * s[i];
                y1[i] = x1[i] * c[i] - x2[i] * s;
                y2[i] = x2[i] * c[i] + x1[i] * s;
            }
        });
        out
    }

    fn check(&self, dims: &[usize]) -> candle_core::Result<()> {
        let n = dims.len();
        if n < 2 || dims[n - 1] != 2 * self.half || dims[n - 2] != self.positions {
            candle_core::bail!(
                "rope: input {dims:?} against tables ({}, {})",
                self.positions,
                self.half
            );
        }
        Ok(())
    }
}

impl CustomOp1 for Rope {
    fn name(&self) -> &'static str {
        "fused-rope"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        self.check(l.dims())?;
        let x = contiguous(s, l, "rope")?;
        Ok((CpuStorage::F32(self.rotate(x, 1.0)), l.shape().clone()))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let dx = with_values(grad, "rope", |g| self.rotate(g, -1.0))?;
        Ok(Some(tensor(dx, arg.shape())?))
    }
}

/// A row-major-or-transposed view of a matrix for [`gemm`]: values, row stride, column stride.
#[derive(Clone, Copy)]
pub(super) struct View<'a> {
    values: &'a [f32],
    row_stride: usize,
    col_stride: usize,
}

impl<'a> View<'a> {
    /// A contiguous row-major (rows, cols) matrix.
    pub(super) fn rows(values: &'a [f32], cols: usize) -> Self {
        View {
            values,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The transpose of a contiguous row-major (rows, cols) matrix, as a (cols, rows) matrix.
    pub(super) fn transposed(values: &'a [f32], cols: usize) -> Self {
        View {
            values,
            row_stride: 1,
            col_stride: cols,
        }
    }

    /// Whether an (r, c) matrix at these strides lies within the values.
    fn covers(&self, r: usize, c: usize) -> bool {
        r == 0
            || c == 0
            || (r - 1) * self.row_stride + (c - 1) * self.col_stride < self.values.len()
    }
}

/// `dst (m, n) = keep * dst + beta * lhs (m, k) rhs (k, n)` (`keep` 1 when `accumulate`, else the
/// old values are ignored), `dst` contiguous row-major; through the gemm crate candle uses, on
/// candle's thread count.
pub(super) fn gemm(
    dst: &mut [f32],
    (m, n, k): (usize, usize, usize),
    lhs: View,
    rhs: View,
    accumulate: bool,
    beta: f32,
) {
    assert!(
        dst.len() >= m * n && lhs.covers(m, k) && rhs.covers(k, n),
        "fused gemm: operand sizes"
    );
    let threads = candle_core::utils::get_num_threads();
    let parallelism = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: every operand covers its (rows, cols) at its strides (checked above), and `dst` is
    // a distinct &mut slice, so it aliases neither input.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.values.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.values.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            if accumulate { 1.0 } else { 0.0 },
            beta,
            false,
            false,
            false,
            parallelism,
        )
    }
}

/// `beta * lhs (m, k) rhs (k, n)` into a new row-major (m, n) buffer (see [`gemm`]).
fn product(dims: (usize, usize, usize), lhs: View, rhs: View, beta: f32) -> Vec<f32> {
    let mut dst = vec![0f32; dims.0 * dims.1];
    gemm(&mut dst, dims, lhs, rhs, false, beta);
    dst
}

thread_local! {
    /// This thread's stream of dropout masks: each call takes the next key, so masks are
    /// reproducible for a given [`seed_dropout`] and call order (per thread, so that concurrent
    /// trainings do not draw from one another's stream).
    static DROPOUT_KEY: Cell<u64> = const { Cell::new(0x5eed_d1110) };
}

/// Restarts this thread's dropout stream from `seed`. The trainers call it before every step
/// with the run's seed and the step, so that a resumed run draws the masks of an uninterrupted one.
pub fn seed_dropout(seed: u64) {
    DROPOUT_KEY.with(|k| k.set(splitmix64(seed)));
}

/// The next key of this thread's dropout stream.
fn next_dropout_key() -> u64 {
    DROPOUT_KEY.with(|k| {
        let key = k.get();
        k.set(key.wrapping_add(1));
        key
    })
}

/// SplitMix64's output function: a well-mixed 64-bit value of `z`.
fn splitmix64(z: u64) -> u64 {
    let mut z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Fused dropout: each element kept with probability `1 - p` and scaled by `1 / (1 - p)`, the mask
/// from a counter-based generator (two 32-bit draws per SplitMix64 value) and kept for the backward
/// pass. `p` in [0, 1).
pub(crate) fn dropout(x: &Tensor, p: f32) -> Result<Tensor> {
    check_dropout(p)?;
    dropout_keyed(x, p, next_dropout_key())
}

/// Refuses a dropout probability outside [0, 1).
fn check_dropout(p: f32) -> Result<()> {
    if !(0.0..1.0).contains(&p) {
        return Err(crate::error::LmError::Invalid(format!(
            "dropout probability {p} outside [0, 1)"
        )));
    }
    Ok(())
}

/// `values` times the dropout factors `mask`, elementwise.
fn times(values: &[f32], mask: &[f32]) -> Vec<f32> {
    values.iter().zip(mask).map(|(&v, &m)| v * m).collect()
}

/// [`dropout`] with the mask of stream key `key`.
fn dropout_keyed(x: &Tensor, p: f32, key: u64) -> Result<Tensor> {
    let mask = dropout_mask(x.elem_count(), p, key);
    Ok(x.contiguous()?.apply_op1(Dropout { mask })?)
}

/// `n` dropout factors for key `key`: `1 / (1 - p)` (kept) or 0 (dropped).
fn dropout_mask(n: usize, p: f32, key: u64) -> Vec<f32> {
    // keep when the 32-bit draw is at least p 2^32
    let threshold = (p as f64 * 4_294_967_296.0) as u64;
    let scale = 1.0 / (1.0 - p);
    let base = splitmix64(key);
    let mut mask = vec![0f32; n];
    for_rows(&mut mask, 2, |r, pair| {
        let v = splitmix64(base ^ (r as u64).wrapping_mul(0xd6e8_feb8_6659_fd93));
        for (m, draw) in pair.iter_mut().zip([v & 0xffff_ffff, v >> 32]) {
            *m = if draw >= threshold { scale } else { 0.0 };
        }
    });
    mask
}

/// Fused LoRA projection `x W^T + scale (dropout(x) A^T) B^T` for a frozen `w` (out, in), `a`
/// (r, in), `b` (out, r): one graph node in place of six (dropout, two adapter products, scaling,
/// the sum and the base product), whose backward returns the input's and both adapters'
/// gradients (each only where that tensor is in autograd). `x` (..., in); `packed` as in
/// [`super::frozen_linear_packed`]; `dropout` in [0, 1).
pub(crate) fn lora_linear(
    x: &Tensor,
    w: &Tensor,
    packed: Option<&std::sync::Arc<crate::kernels::Int8Weight>>,
    a: &Tensor,
    b: &Tensor,
    scale: f64,
    dropout: f32,
) -> Result<Tensor> {
    lora_linear_keyed(x, w, packed, a, b, scale, dropout, next_dropout_key())
}

#[allow(clippy::too_many_arguments)]
fn lora_linear_keyed(
    x: &Tensor,
    w: &Tensor,
    packed: Option<&std::sync::Arc<crate::kernels::Int8Weight>>,
    a: &Tensor,
    b: &Tensor,
    scale: f64,
    dropout: f32,
    key: u64,
) -> Result<Tensor> {
    check_dropout(dropout)?;
    let dims = x.dims().to_vec();
    let k = *dims.last().expect("rank >= 1");
    let m: usize = dims[..dims.len() - 1].iter().product();
    let (r, out) = (a.dim(0)?, w.dim(0)?);
    if w.dims() != [out, k] || a.dims() != [r, k] || b.dims() != [out, r] {
        return Err(crate::error::LmError::Invalid(format!(
            "LoRA projection: input {dims:?}, weight {:?}, A {:?}, B {:?}",
            w.dims(),
            a.dims(),
            b.dims()
        )));
    }
    let op = LoraLinear {
        w: w.contiguous()?,
        packed: packed.cloned(),
        scale: scale as f32,
        mask: (dropout > 0.0).then(|| dropout_mask(m * k, dropout, key)),
        adapter_hidden: std::sync::Mutex::new(None),
    };
    let y = x
        .reshape((m, k))?
        .contiguous()?
        .apply_op3(&a.contiguous()?, &b.contiguous()?, op)?;
    let mut shape = dims;
    *shape.last_mut().unwrap() = out;
    Ok(y.reshape(shape)?)
}

struct LoraLinear {
    w: Tensor,
    packed: Option<std::sync::Arc<crate::kernels::Int8Weight>>,
    scale: f32,
    /// Dropout factors of the adapter's input (none without dropout).
    mask: Option<Vec<f32>>,
    /// `dropout(x) A^T` (m, r), kept by the forward pass for B's gradient.
    adapter_hidden: std::sync::Mutex<Option<Vec<f32>>>,
}

impl LoraLinear {
    /// The adapter's input: `x` times the dropout factors.
    fn adapter_input<'a>(&self, x: &'a [f32]) -> std::borrow::Cow<'a, [f32]> {
        match &self.mask {
            Some(mask) => times(x, mask).into(),
            None => x.into(),
        }
    }
}

impl candle_core::CustomOp3 for LoraLinear {
    fn name(&self) -> &'static str {
        "fused-lora-linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        as_: &CpuStorage,
        al: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(xs, xl, "lora")?;
        let (av, bv) = (contiguous(as_, al, "lora")?, contiguous(bs, bl, "lora")?);
        let (m, k) = (xl.dims()[0], xl.dims()[1]);
        let (r, out) = (al.dims()[0], bl.dims()[0]);
        // the base product, through the few-row kernels where they apply (as frozen_linear does)
        let few_rows = m
            <= crate::kernels::row_limit(self.packed.as_ref().is_some_and(|p| p.k == k))
            && crate::kernels::enabled();
        let base = if few_rows {
            super::small_rows_cpu(xs, xl, m, k, &self.w, self.packed.as_ref(), false)?
        } else {
            None
        };
        let mut y = match base {
            Some(y) => y,
            None => with_values(&self.w, "lora", |w| {
                product((m, out, k), View::rows(x, k), View::transposed(w, k), 1.0)
            })?,
        };
        let xd = self.adapter_input(x);
        let h = product((m, r, k), View::rows(&xd, k), View::transposed(av, k), 1.0);
        gemm(
            &mut y,
            (m, out, r),
            View::rows(&h, r),
            View::transposed(bv, r),
            true,
            self.scale,
        );
        *self.adapter_hidden.lock().expect("lora lock") = Some(h);
        Ok((CpuStorage::F32(y), (m, out).into()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (m, k) = x.dims2()?;
        let (r, out) = (a.dim(0)?, b.dim(0)?);
        let Some(h) = self.adapter_hidden.lock().expect("lora lock").take() else {
            candle_core::bail!("lora: the backward pass ran twice or without its forward pass");
        };
        let s = self.scale;
        with_values(grad, "lora", |g| {
            with_values(b, "lora", |bv| -> candle_core::Result<_> {
                // g B (m, r): the gradient at the adapter's hidden layer, unscaled
                let gb = product((m, r, out), View::rows(g, out), View::rows(bv, r), 1.0);
                let dx = if x.track_op() {
                    let mut dx = with_values(&self.w, "lora", |w| {
                        product((m, k, out), View::rows(g, out), View::rows(w, k), 1.0)
                    })?;
                    with_values(a, "lora", |av| match &self.mask {
                        None => gemm(
                            &mut dx,
                            (m, k, r),
                            View::rows(&gb, r),
                            View::rows(av, k),
                            true,
                            s,
                        ),
                        Some(mask) => {
                            let t = product((m, k, r), View::rows(&gb, r), View::rows(av, k), s);
                            for ((d, t), mk) in dx.iter_mut().zip(&t).zip(mask) {
                                *d += t * mk;
                            }
                        }
                    })?;
                    Some(tensor(dx, x.shape())?)
                } else {
                    None
                };
                let da = if a.track_op() {
                    let xd = with_values(x, "lora", |xv| self.adapter_input(xv).into_owned())?;
                    let da = product((r, k, m), View::transposed(&gb, r), View::rows(&xd, k), s);
                    Some(tensor(da, a.shape())?)
                } else {
                    None
                };
                let db = if b.track_op() {
                    let db = product((out, r, m), View::transposed(g, out), View::rows(&h, r), s);
                    Some(tensor(db, b.shape())?)
                } else {
                    None
                };
                Ok((dx, da, db))
            })?
        })?
    }
}

struct Dropout {
    /// `1 / (1 - p)` where kept, 0 where dropped.
    mask: Vec<f32>,
}

impl CustomOp1 for Dropout {
    fn name(&self) -> &'static str {
        "fused-dropout"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l, "dropout")?;
        Ok((CpuStorage::F32(times(x, &self.mask)), l.shape().clone()))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let dx = with_values(grad, "dropout", |g| times(g, &self.mask))?;
        Ok(Some(tensor(dx, arg.shape())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var, D};

    fn rand_f32(shape: &[usize], seed: u64) -> Tensor {
        use rand::{Rng, SeedableRng};
        let mut r = rand::rngs::StdRng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| r.gen_range(-2.0..2.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// Value and gradient (of a random weighted sum) of `f` at `x`.
    fn value_and_grad(x: &Tensor, f: &dyn Fn(&Tensor) -> Result<Tensor>) -> (Tensor, Tensor) {
        let v = Var::from_tensor(x).unwrap();
        let y = f(v.as_tensor()).unwrap();
        let w = rand_f32(y.dims(), 99);
        let g = (&y * w).unwrap().sum_all().unwrap().backward().unwrap();
        (y.detach(), g.get(v.as_tensor()).unwrap().clone())
    }

    fn max_rel_diff(a: &Tensor, b: &Tensor) -> f32 {
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
        a.iter()
            .zip(&b)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()))
            / scale
    }

    /// The fused op (`fused`) and the composed one (`composed`) agree in value and gradient.
    fn agree(
        x: &Tensor,
        fused: &dyn Fn(&Tensor) -> Result<Tensor>,
        composed: &dyn Fn(&Tensor) -> Result<Tensor>,
    ) {
        let (yf, gf) = value_and_grad(x, fused);
        let (yc, gc) = value_and_grad(x, composed);
        assert!(max_rel_diff(&yf, &yc) < 1e-5, "values differ");
        assert!(max_rel_diff(&gf, &gc) < 1e-5, "gradients differ");
    }

    fn composed_rms_norm(x: &Tensor, s: &Tensor, eps: f64) -> Result<Tensor> {
        let inv = (x.sqr()?.mean_keepdim(D::Minus1)? + eps)?.sqrt()?.recip()?;
        Ok(x.broadcast_mul(&inv)?.broadcast_mul(s)?)
    }

    #[test]
    fn fused_rms_norm_equals_the_composed_norm() {
        // sizes above and below the parallel split
        for (rows, n) in [(3, 5), (300, 640)] {
            let x = rand_f32(&[rows, n], 1);
            let s = rand_f32(&[n], 2);
            agree(&x, &|x| rms_norm(x, &s, 1e-6), &|x| {
                composed_rms_norm(x, &s, 1e-6)
            });
        }
    }

    #[test]
    fn fused_softmax_equals_candles_softmax() {
        let x = rand_f32(&[2, 3, 70], 3);
        // a masked column, as attention masks write it
        let mask = Tensor::from_vec(
            (0..70)
                .map(|c| if c == 5 { f32::NEG_INFINITY } else { 0.0 })
                .collect(),
            70,
            &Device::Cpu,
        )
        .unwrap();
        let x = x.broadcast_add(&mask).unwrap();
        agree(&x, &softmax, &|x| {
            Ok(candle_nn::ops::softmax(x, D::Minus1)?)
        });
        let (y, _) = value_and_grad(&x, &softmax);
        let y = y.to_vec3::<f32>().unwrap();
        assert!(y[1][2][5] < 1e-30, "a masked column gets no weight");
    }

    #[test]
    fn fused_rope_equals_the_composed_rotation() {
        let x = rand_f32(&[2, 3, 5, 8], 4);
        let (c, s) =
            super::super::rope_tables(8, 10_000.0, 1.0, 3, 5, DType::F32, &Device::Cpu).unwrap();
        agree(&x, &|x| rope(x, &c, &s), &|x| {
            super::super::rope_composed(x, &c, &s)
        });
        // tables that do not fit the input are refused
        assert!(rope(&Var::from_tensor(&rand_f32(&[2, 4, 8], 5)).unwrap(), &c, &s).is_err());
    }

    /// The composed LoRA projection, with the dropout factors `mask` (m, k) when given.
    fn composed_lora(
        x: &Tensor,
        w: &Tensor,
        a: &Tensor,
        b: &Tensor,
        s: f64,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let xd = match mask {
            Some(m) => (x * m)?,
            None => x.clone(),
        };
        let y = x.matmul(&w.t()?)?;
        Ok((y + (xd.matmul(&a.t()?)?.matmul(&b.t()?)? * s)?)?)
    }

    #[test]
    fn fused_lora_linear_equals_the_composed_projection_in_value_and_every_gradient() {
        // few rows (the few-row kernel's base product) and many (gemm's)
        for m in [5, 37] {
            lora_agrees_with_the_composed_projection(m);
        }
        let (m, k, r, out) = (9, 24, 4, 40);
        let w = rand_f32(&[out, k], 12);
        let a = Var::from_tensor(&rand_f32(&[r, k], 13)).unwrap();
        let b = Var::from_tensor(&rand_f32(&[out, r], 14)).unwrap();
        // an input outside autograd gets no gradient computed; the adapters still do
        let plain = rand_f32(&[m, k], 16);
        let y = lora_linear(&plain, &w, None, a.as_tensor(), b.as_tensor(), 2.0, 0.0).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        assert!(
            g.get(&plain).is_none()
                && g.get(a.as_tensor()).is_some()
                && g.get(b.as_tensor()).is_some()
        );
        // mismatched shapes are refused
        assert!(lora_linear(&plain, &w, None, b.as_tensor(), a.as_tensor(), 2.0, 0.0).is_err());
    }

    fn lora_agrees_with_the_composed_projection(m: usize) {
        let (k, r, out) = (24, 4, 40);
        let x = Var::from_tensor(&rand_f32(&[m, k], 11)).unwrap();
        let w = rand_f32(&[out, k], 12);
        let a = Var::from_tensor(&rand_f32(&[r, k], 13)).unwrap();
        let b = Var::from_tensor(&rand_f32(&[out, r], 14)).unwrap();
        let weights = rand_f32(&[m, out], 15);
        for p in [0.0f32, 0.3] {
            let key = 5;
            let mask = (p > 0.0).then(|| {
                Tensor::from_vec(dropout_mask(m * k, p, key), (m, k), &Device::Cpu).unwrap()
            });
            let fused = lora_linear_keyed(
                x.as_tensor(),
                &w,
                None,
                a.as_tensor(),
                b.as_tensor(),
                2.0,
                p,
                key,
            )
            .unwrap();
            let composed = composed_lora(
                x.as_tensor(),
                &w,
                a.as_tensor(),
                b.as_tensor(),
                2.0,
                mask.as_ref(),
            )
            .unwrap();
            assert!(max_rel_diff(&fused, &composed) < 1e-5, "values, p {p}");
            let gf = (&fused * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let gc = (&composed * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for (name, v) in [("x", &x), ("A", &a), ("B", &b)] {
                let d = max_rel_diff(
                    gf.get(v.as_tensor()).unwrap(),
                    gc.get(v.as_tensor()).unwrap(),
                );
                assert!(d < 1e-5, "gradient of {name}, p {p}: {d}");
            }
        }
    }

    #[test]
    fn fused_dropout_keeps_its_mask_for_the_gradient_and_drops_at_the_rate() {
        let x =
            Var::from_tensor(&Tensor::ones((400, 250), DType::F32, &Device::Cpu).unwrap()).unwrap();
        let y = dropout(x.as_tensor(), 0.25).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let g = g
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // the gradient of sum(x * mask) is the mask itself
        assert_eq!(y, g);
        let kept = y.iter().filter(|&&v| v > 0.0).count() as f64 / y.len() as f64;
        assert!((kept - 0.75).abs() < 0.01, "kept share {kept}");
        assert!(y.iter().all(|&v| v == 0.0 || (v - 1.0 / 0.75).abs() < 1e-6));
        // another key draws another mask; the same key, the same one
        let mask = |key| {
            dropout_keyed(x.as_tensor(), 0.5, key)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_ne!(mask(7), mask(8));
        assert_eq!(mask(7), mask(7));
        // a restarted stream draws the same masks again, call by call
        let draw = || {
            dropout(x.as_tensor(), 0.5)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        seed_dropout(3);
        let (a, b) = (draw(), draw());
        seed_dropout(3);
        assert_eq!((draw(), draw()), (a.clone(), b.clone()));
        assert_ne!(a, b);
        assert!(dropout(x.as_tensor(), 1.0).is_err());
    }
}
