//! Differentiable building blocks. Every op here has a working backward pass (checked by finite differences
//! in the tests); the fused candle kernels without backward (`ops::rms_norm`, `rotary_emb::rope`,
//! `softmax_last_dim`, `QMatMul`) are deliberately not used.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Storage, Tensor, D};

use std::sync::Arc;

use crate::error::Result;
use crate::kernels::Int8Weight;

mod fused;
pub use fused::seed_dropout;
use fused::View;

/// `x W^T + scale (dropout(x) A^T) B^T`, the LoRA projection, as one fused graph node (see
/// [`fused`]) when `x` is an f32 CPU tensor; `None` otherwise (the caller composes it).
#[allow(clippy::too_many_arguments)]
pub fn lora_linear(
    x: &Tensor,
    w: &Tensor,
    packed: Option<&Arc<Int8Weight>>,
    a: &Tensor,
    b: &Tensor,
    scale: f64,
    dropout: f32,
) -> Result<Option<Tensor>> {
    let cpu_f32 = |t: &Tensor| t.dtype() == DType::F32 && t.device().is_cpu();
    if !(cpu_f32(x) && cpu_f32(w) && cpu_f32(a) && cpu_f32(b)) {
        return Ok(None);
    }
    fused::lora_linear(x, w, packed, a, b, scale, dropout).map(Some)
}

/// Dropout with probability `p` in [0, 1): the fused op of [`fused`] for inputs in autograd (f32,
/// CPU), candle's otherwise.
pub fn dropout(x: &Tensor, p: f32) -> Result<Tensor> {
    if fused::applies(x) {
        return fused::dropout(x, p);
    }
    Ok(candle_nn::ops::dropout(x, p)?)
}

/// Gemma RMS norm: `x / sqrt(mean(x^2) + eps) * scale`, where `scale = 1 + w` is precomputed by the caller.
/// Computed in the input dtype with plain (differentiable) ops. `x`: (..., n), `scale`: (n).
/// Inputs in autograd (f32, CPU) take the fused op of [`fused`] (one graph node).
pub fn rms_norm(x: &Tensor, scale: &Tensor, eps: f64) -> Result<Tensor> {
    if fused::applies(x) {
        return fused::rms_norm(x, scale, eps);
    }
    let var = x.sqr()?.mean_keepdim(D::Minus1)?;
    let inv = (var + eps)?.sqrt()?.recip()?;
    Ok(x.broadcast_mul(&inv)?.broadcast_mul(scale)?)
}

/// Tanh-approximated GELU (`gelu_pytorch_tanh`). On f32 CPU tensors it runs the vectorised
/// [`crate::kernels::gelu_tanh_in_place`] (candle's f32 GELU calls libm's `tanhf` one element at a
/// time, which cost more than a tenth of a verdict pass), with a backward pass of plain ops; other
/// dtypes and devices use candle's GELU.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if x.dtype() == DType::F32 && x.device().is_cpu() {
        return Ok(x.contiguous()?.apply_op1(FastGelu)?);
    }
    Ok(x.gelu()?)
}

/// The values of a contiguous f32 CPU input of a custom op; `op` names it in the error.
fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{op}: the input must be f32");
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("{op}: the input must be contiguous");
    };
    Ok(&v[a..b])
}

/// The custom op behind [`gelu_tanh`] on f32 CPU tensors.
struct FastGelu;

impl CustomOp1 for FastGelu {
    fn name(&self) -> &'static str {
        "gelu-tanh"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let mut out = contiguous_f32(s, l, "gelu_tanh")?.to_vec();
        crate::kernels::gelu_tanh_in_place(&mut out);
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        // one vectorised sweep: g * gelu'(x) (`kernels::gelu_tanh_grad`)
        let dx = fused::with_values(arg, "gelu_tanh", |x| {
            fused::with_values(grad, "gelu_tanh", |g| crate::kernels::gelu_tanh_grad(x, g))
        })??;
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// Rotary tables for `len` positions starting at `offset`: returns `(cos, sin)`, each (len, head_dim/2).
/// Positions are divided by `scale` (linear RoPE scaling).
pub fn rope_tables(
    head_dim: usize,
    base: f64,
    scale: f64,
    offset: usize,
    len: usize,
    dtype: DType,
    device: &candle_core::Device,
) -> Result<(Tensor, Tensor)> {
    let half = head_dim / 2;
    let inv: Vec<f64> = (0..half)
        .map(|i| 1.0 / base.powf(2.0 * i as f64 / head_dim as f64))
        .collect();
    let mut cos = Vec::with_capacity(len * half);
    let mut sin = Vec::with_capacity(len * half);
    for p in offset..offset + len {
        let p = p as f64 / scale;
        for f in &inv {
            let a = p * f;
            cos.push(a.cos());
            sin.push(a.sin());
        }
    }
    let cos = Tensor::from_vec(cos, (len, half), device)?.to_dtype(dtype)?;
    let sin = Tensor::from_vec(sin, (len, half), device)?.to_dtype(dtype)?;
    Ok((cos, sin))
}

/// Rotary embedding, rotate-half (non-interleaved) layout, differentiable. `x`: (b, h, t, d),
/// `cos`/`sin`: (t, d/2).
/// Inputs in autograd (f32, CPU) take the fused op of [`fused`].
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    if fused::applies(x) {
        return fused::rope(x, cos, sin);
    }
    rope_composed(x, cos, sin)
}

/// [`rope`] from candle's ops.
pub(crate) fn rope_composed(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let cos = Tensor::cat(&[cos, cos], D::Minus1)?;
    let sin = Tensor::cat(&[sin, sin], D::Minus1)?;
    let d = x.dim(D::Minus1)?;
    let x1 = x.narrow(D::Minus1, 0, d / 2)?;
    let x2 = x.narrow(D::Minus1, d / 2, d - d / 2)?;
    let rot = Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)?;
    Ok((x.broadcast_mul(&cos)? + rot.broadcast_mul(&sin)?)?)
}

/// Softmax along the last dimension, built from differentiable ops; inputs in autograd (f32, CPU)
/// take the fused op of [`fused`].
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    if fused::applies(x) {
        return fused::softmax(x);
    }
    Ok(candle_nn::ops::softmax(x, D::Minus1)?)
}

/// `x @ w^T` for a frozen weight `w` (out, in), x: (..., in) -> (..., out).
///
/// When `x` takes part in autograd on the CPU, this goes through a custom op whose backward returns only
/// the input gradient `g @ w`, so no (out, in) weight gradient is ever computed. Otherwise (inference,
/// other devices) it is a plain matmul.
pub fn frozen_linear(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    frozen_linear_packed(x, w, None, false)
}

/// [`frozen_linear`] with an optional exact int8 copy of `w` (see [`crate::kernels::Int8Weight`]), used
/// for inputs with few rows. With `int8_inputs`, inputs outside autograd are rounded to int8 for that
/// kernel ([`crate::kernels::matmul_t_q8`]); inputs that carry gradients never are.
pub fn frozen_linear_packed(
    x: &Tensor,
    w: &Tensor,
    packed: Option<&Arc<Int8Weight>>,
    int8_inputs: bool,
) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let inp = *dims.last().expect("rank >= 1");
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let x2 = x.reshape((rows, inp))?;
    let y = if x.track_op() && x.device().is_cpu() {
        x2.contiguous()?.apply_op1(FrozenLinear {
            w: w.clone(),
            packed: packed.cloned(),
        })?
    } else {
        match small_rows_matmul(&x2, w, packed, int8_inputs)? {
            Some(y) => y,
            None => x2.matmul(&w.t()?)?,
        }
    };
    let mut out = dims;
    *out.last_mut().unwrap() = w.dim(0)?;
    Ok(y.reshape(out)?)
}

/// `x w^T` through [`crate::kernels::matmul_t_small`] when `x` (m, k) is an f32 CPU tensor with few
/// rows and `w` a contiguous f32 CPU matrix; None otherwise (the caller uses gemm).
fn small_rows_matmul(
    x: &Tensor,
    w: &Tensor,
    packed: Option<&Arc<Int8Weight>>,
    int8_inputs: bool,
) -> Result<Option<Tensor>> {
    let (m, k) = x.dims2()?;
    if !crate::kernels::enabled()
        || !x.device().is_cpu()
        || x.dtype() != DType::F32
        || w.dtype() != DType::F32
        || m > crate::kernels::row_limit(packed.is_some_and(|p| p.k == k))
        || !w.is_contiguous()
        || w.dim(1)? != k
    {
        return Ok(None);
    }
    let x = x.contiguous()?;
    let (xs, xl) = x.storage_and_layout();
    let Storage::Cpu(xs) = &*xs else {
        return Ok(None);
    };
    let y = small_rows_cpu(xs, xl, m, k, w, packed, int8_inputs)?;
    Ok(
        y.map(|y| Tensor::from_vec(y, (m, w.dims()[0]), &candle_core::Device::Cpu))
            .transpose()?,
    )
}

/// The kernel on CPU storages (x contiguous (m, k) at its layout's offset); None for other dtypes or
/// devices.
fn small_rows_cpu(
    xs: &CpuStorage,
    xl: &Layout,
    m: usize,
    k: usize,
    w: &Tensor,
    packed: Option<&Arc<Int8Weight>>,
    int8_inputs: bool,
) -> candle_core::Result<Option<Vec<f32>>> {
    if let (CpuStorage::F32(xv), Some(p)) = (xs, packed) {
        if p.k == k {
            let xo = xl.start_offset();
            let x = &xv[xo..xo + m * k];
            return Ok(Some(if int8_inputs && p.takes_int8_inputs() {
                crate::kernels::matmul_t_q8(x, m, p)
            } else {
                crate::kernels::matmul_t_int8(x, m, p)
            }));
        }
    }
    let (ws, wl) = w.storage_and_layout();
    let n = w.dims()[0];
    Ok(match (xs, &*ws) {
        (CpuStorage::F32(xv), Storage::Cpu(CpuStorage::F32(wv))) => {
            let (xo, wo) = (xl.start_offset(), wl.start_offset());
            Some(crate::kernels::matmul_t_small(
                &xv[xo..xo + m * k],
                m,
                k,
                &wv[wo..wo + n * k],
                n,
            ))
        }
        _ => None,
    })
}

/// The custom op behind [`frozen_linear`].
struct FrozenLinear {
    w: Tensor,
    packed: Option<Arc<Int8Weight>>,
}

fn tensor_from_cpu(s: &CpuStorage, l: &Layout) -> candle_core::Result<Tensor> {
    let n = l.shape().elem_count();
    let o = l.start_offset();
    let dev = candle_core::Device::Cpu;
    match s {
        CpuStorage::F32(v) => Tensor::from_slice(&v[o..o + n], l.shape(), &dev),
        CpuStorage::F64(v) => Tensor::from_slice(&v[o..o + n], l.shape(), &dev),
        _ => candle_core::bail!("frozen_linear: only f32/f64 are supported"),
    }
}

impl CustomOp1 for FrozenLinear {
    fn name(&self) -> &'static str {
        "frozen-linear"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        if !l.is_contiguous() {
            candle_core::bail!("frozen_linear: input must be contiguous");
        }
        let dims = l.shape().dims();
        let (m, k) = (dims[0], dims[1]);
        if m <= crate::kernels::row_limit(self.packed.as_ref().is_some_and(|p| p.k == k))
            && crate::kernels::enabled()
            && self.w.is_contiguous()
            && self.w.dims().get(1) == Some(&k)
        {
            // inputs that carry gradients keep f32 (training stays exact)
            if let Some(y) = small_rows_cpu(s, l, m, k, &self.w, self.packed.as_ref(), false)? {
                return Ok((CpuStorage::F32(y), (m, self.w.dims()[0]).into()));
            }
        }
        let x = tensor_from_cpu(s, l)?;
        let y = x.matmul(&self.w.t()?)?;
        let shape = y.shape().clone();
        let (st, _) = y.storage_and_layout();
        match &*st {
            Storage::Cpu(c) => Ok((c.clone(), shape)),
            _ => candle_core::bail!("frozen_linear: cpu only"),
        }
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad.matmul(&self.w)?))
    }
}

/// Soft-capping `cap * tanh(x / cap)`.
pub fn softcap(x: &Tensor, cap: f64) -> Result<Tensor> {
    Ok(((x / cap)?.tanh()? * cap)?)
}

/// Logits the fused loss holds at once (256 MiB of f32): 256 rows of Gemma's 262k vocabulary.
/// Each chunk reads the whole output matrix twice (logits, then the gradient through it), so
/// fewer, larger chunks read it fewer times.
const FUSED_LOGITS: usize = 1 << 26;

/// [`masked_cross_entropy`] of the logits `hidden w^T` for a frozen output matrix `w` (V, H),
/// without ever holding the (n, V) logits: `hidden` (n, H) f32 on the CPU, `targets` (n), `mask`
/// (n, 0/1 or weights). The rows run in chunks; when `hidden` carries gradients, each chunk's
/// gradient `(softmax - onehot) * mask / denominator` is multiplied back through `w` at once, so
/// the backward pass only scales the stored (n, H) gradient. Equal to the unfused loss and its
/// gradient up to float rounding (tested); with a full vocabulary it replaces several (n, V)
/// temporaries (each allocated, zeroed by the kernel and swept) with one chunk buffer.
pub fn fused_linear_cross_entropy(
    hidden: &Tensor,
    w: &Tensor,
    targets: &[u32],
    mask: &[f32],
) -> Result<Tensor> {
    fused_ce_in_chunks(hidden, w, targets, mask, FUSED_LOGITS)
}

/// [`fused_linear_cross_entropy`] holding at most `max_logits` logits at once.
fn fused_ce_in_chunks(
    hidden: &Tensor,
    w: &Tensor,
    targets: &[u32],
    mask: &[f32],
    max_logits: usize,
) -> Result<Tensor> {
    let (n, h) = hidden.dims2()?;
    let (v, hw) = w.dims2()?;
    if hw != h || targets.len() != n || mask.len() != n {
        return Err(crate::error::LmError::Invalid(format!(
            "fused loss: hidden ({n}, {h}), weight ({v}, {hw}), {} targets, {} mask values",
            targets.len(),
            mask.len()
        )));
    }
    if let Some(t) = targets.iter().find(|&&t| t as usize >= v) {
        return Err(crate::error::LmError::Invalid(format!(
            "fused loss: target {t} is outside the {v}-token output"
        )));
    }
    let op = FusedLinearCe {
        rows_per_chunk: (max_logits / v.max(1)).max(1),
        w: w.detach().contiguous()?,
        targets: targets.to_vec(),
        mask: mask.to_vec(),
        want_grad: hidden.track_op(),
        grad: std::sync::Mutex::new(None),
    };
    Ok(hidden.contiguous()?.apply_op1(op)?)
}

/// The fused loss's logits buffer, reused across calls (at most [`FUSED_LOGITS`] values).
static LOGITS_BUFFER: std::sync::Mutex<Vec<f32>> = std::sync::Mutex::new(Vec::new());

/// The custom op behind [`fused_linear_cross_entropy`].
struct FusedLinearCe {
    rows_per_chunk: usize,
    w: Tensor,
    targets: Vec<u32>,
    mask: Vec<f32>,
    want_grad: bool,
    /// d loss / d hidden (n, H), filled by the forward pass when gradients are wanted.
    grad: std::sync::Mutex<Option<Tensor>>,
}

impl CustomOp1 for FusedLinearCe {
    fn name(&self) -> &'static str {
        "fused-linear-cross-entropy"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "fused loss")?;
        let n = self.targets.len();
        let h = x.len() / n.max(1);
        let denom = self.mask.iter().map(|&m| m as f64).sum::<f64>().max(1.0);
        let (ws, wl) = self.w.storage_and_layout();
        let Storage::Cpu(ws) = &*ws else {
            candle_core::bail!("fused loss: the output matrix must be on the CPU");
        };
        let w = contiguous_f32(ws, wl, "fused loss")?;
        let v = w.len() / h.max(1);
        let mut total = 0f64;
        let mut grad = if self.want_grad {
            vec![0f32; n * h]
        } else {
            Vec::new()
        };
        // One logits buffer for every chunk, kept across calls: a fresh one would be
        // page-faulted and zeroed by the kernel each time.
        let mut kept = LOGITS_BUFFER.try_lock();
        let mut own = Vec::new();
        let buffer: &mut Vec<f32> = match kept.as_deref_mut() {
            Ok(b) => b,
            Err(_) => &mut own,
        };
        let chunk = self.rows_per_chunk.min(n.max(1));
        if buffer.len() < chunk * v {
            *buffer = vec![0f32; chunk * v];
        }
        for r0 in (0..n).step_by(self.rows_per_chunk) {
            let rows = self.rows_per_chunk.min(n - r0);
            let logits = &mut buffer[..rows * v];
            // logits (rows, v) = x[r0..] (rows, h) w^T
            let xr = &x[r0 * h..(r0 + rows) * h];
            fused::gemm(
                logits,
                (rows, v, h),
                View::rows(xr, h),
                View::transposed(w, h),
                false,
                1.0,
            );
            for (i, row) in logits.chunks_exact_mut(v).enumerate() {
                let (t, m) = (self.targets[r0 + i] as usize, self.mask[r0 + i]);
                let picked = row[t];
                // row becomes exp(l - max); lse = max + ln(sum)
                let (max, sum) = crate::kernels::exp_shifted_in_place(row);
                let lse = max as f64 + (sum as f64).ln();
                total += m as f64 * (lse - picked as f64);
                if self.want_grad {
                    let scale = (m as f64 / denom / sum as f64) as f32;
                    row.iter_mut().for_each(|e| *e *= scale);
                    row[t] -= (m as f64 / denom) as f32;
                }
            }
            if self.want_grad {
                // d hidden (rows, h) = d logits (rows, v) w (v, h)
                let dst = &mut grad[r0 * h..(r0 + rows) * h];
                fused::gemm(
                    dst,
                    (rows, h, v),
                    View::rows(logits, v),
                    View::rows(w, h),
                    false,
                    1.0,
                );
            }
        }
        if self.want_grad {
            let g = Tensor::from_vec(grad, (n, h), &candle_core::Device::Cpu)?;
            *self.grad.lock().expect("fused loss gradient lock") = Some(g);
        }
        Ok((
            CpuStorage::F32(vec![(total / denom) as f32]),
            Shape::from(()),
        ))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let stored = self.grad.lock().expect("fused loss gradient lock").take();
        let Some(g) = stored else {
            candle_core::bail!(
                "fused loss: no gradient was kept (the forward ran without autograd)"
            );
        };
        Ok(Some(g.broadcast_mul(grad)?))
    }
}

/// Mean token cross-entropy with a 0/1 mask. `logits`: (n, V), `targets`: (n) u32, `mask`: (n) same dtype
/// as logits. Returns a scalar (sum of masked NLL / max(1, sum of mask)).
pub fn masked_cross_entropy(logits: &Tensor, targets: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let lsm = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let picked = lsm.gather(&targets.unsqueeze(1)?, 1)?.squeeze(1)?;
    let denom = mask
        .sum_all()?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?
        .max(1.0);
    Ok(((picked * mask)?.sum_all()?.neg()? / denom)?)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Central finite differences on a few coordinates of `x` vs autograd; asserts relative agreement.
    pub fn grad_check(x: &Tensor, f: &dyn Fn(&Tensor) -> Result<Tensor>, coords: usize) {
        let v = Var::from_tensor(x).unwrap();
        let y = f(v.as_tensor()).unwrap();
        let grads = y.backward().unwrap();
        let g = grads
            .get(v.as_tensor())
            .expect("gradient missing: an op without backward cut the graph")
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let base = x.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let n = base.len();
        let eps = 1e-5;
        let mut max_err = 0f64;
        let mut max_g = 0f64;
        for k in 0..coords.min(n) {
            let i = (k * 7919 + 13) % n;
            let eval = |d: f64| {
                let mut b = base.clone();
                b[i] += d;
                let t = Tensor::from_vec(b, x.shape(), x.device()).unwrap();
                f(&t).unwrap().to_scalar::<f64>().unwrap()
            };
            let fd = (eval(eps) - eval(-eps)) / (2.0 * eps);
            max_err = max_err.max((fd - g[i]).abs());
            max_g = max_g.max(fd.abs()).max(g[i].abs());
        }
        assert!(max_g > 1e-8, "all sampled gradients vanish");
        assert!(
            max_err <= 1e-5 * (1.0 + max_g),
            "finite-difference mismatch {max_err} (max |g| {max_g})"
        );
    }

    fn randn(shape: &[usize], seed: u64) -> Tensor {
        use rand::{Rng, SeedableRng};
        let mut r = rand::rngs::StdRng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| r.gen_range(-1.0..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn weighted_sum(y: &Tensor, seed: u64) -> Result<Tensor> {
        let w = randn(y.dims(), seed);
        Ok((y * w)?.sum_all()?)
    }

    #[test]
    fn grad_rms_norm() {
        let x = randn(&[3, 5], 1);
        let s = randn(&[5], 2);
        grad_check(&x, &|x| weighted_sum(&rms_norm(x, &s, 1e-6)?, 3), 15);
    }

    /// The largest |a - b| of two f32 tensors of one shape.
    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn fused_linear_cross_entropy_equals_the_unfused_loss_and_gradient() {
        // a masked-out row every 9; targets at both ends of the vocabulary
        let (n, h, v) = (70, 24, 301);
        let x = (randn(&[n, h], 31) * 2.0)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let w = randn(&[v, h], 32).to_dtype(DType::F32).unwrap();
        let mut targets: Vec<u32> = (0..n as u32).map(|i| (i * 37) % v as u32).collect();
        targets[0] = 0;
        targets[1] = v as u32 - 1;
        let mask: Vec<f32> = (0..n).map(|i| if i % 9 == 4 { 0.0 } else { 1.0 }).collect();
        let xv = Var::from_tensor(&x).unwrap();
        // 32 rows a chunk: two full chunks and a partial one
        let fused = fused_ce_in_chunks(xv.as_tensor(), &w, &targets, &mask, 32 * v).unwrap();
        let logits = xv.as_tensor().matmul(&w.t().unwrap()).unwrap();
        let tg = Tensor::new(targets.as_slice(), &Device::Cpu).unwrap();
        let mk = Tensor::new(mask.as_slice(), &Device::Cpu).unwrap();
        let plain = masked_cross_entropy(&logits, &tg, &mk).unwrap();
        let (a, b) = (
            fused.to_scalar::<f32>().unwrap(),
            plain.to_scalar::<f32>().unwrap(),
        );
        assert!((a - b).abs() < 1e-5 * b.abs().max(1.0), "{a} vs {b}");
        let (ga, gb) = (fused.backward().unwrap(), plain.backward().unwrap());
        let d = max_abs_diff(
            ga.get(xv.as_tensor()).unwrap(),
            gb.get(xv.as_tensor()).unwrap(),
        );
        assert!(d < 1e-6, "gradients differ by {d}");
        // without autograd it is the same loss and keeps no gradient
        let again = fused_linear_cross_entropy(&x, &w, &targets, &mask).unwrap();
        assert!((again.to_scalar::<f32>().unwrap() - a).abs() < 1e-6);
        let bad = fused_linear_cross_entropy(&x, &w, &[v as u32; 70], &mask);
        assert!(bad.unwrap_err().to_string().contains("outside"));
    }

    #[test]
    fn fast_f32_gelu_equals_candles_gelu_and_its_gradient() {
        let x64 = (randn(&[7, 301], 21) * 6.0).unwrap();
        let x = x64.to_dtype(DType::F32).unwrap();
        let fast = gelu_tanh(&x).unwrap();
        let slow = x.gelu().unwrap();
        let d = (&fast - &slow).unwrap().abs().unwrap();
        // candle's own 1 + tanh(u) loses ~6e-8 absolute where tanh(u) is near -1
        let tol = (slow.abs().unwrap() * 1e-6).unwrap() + 1e-6;
        let over = d.gt(&tol.unwrap()).unwrap().to_dtype(DType::F32).unwrap();
        assert_eq!(over.sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
        // the backward pass: the same gradient as candle's GELU, through a weighted sum
        let v = Var::from_tensor(&x).unwrap();
        let w = randn(&[7, 301], 22).to_dtype(DType::F32).unwrap();
        let g_fast = gelu_tanh(v.as_tensor())
            .unwrap()
            .mul(&w)
            .unwrap()
            .sum_all()
            .unwrap();
        let g_slow = v
            .as_tensor()
            .gelu()
            .unwrap()
            .mul(&w)
            .unwrap()
            .sum_all()
            .unwrap();
        let (a, b) = (g_fast.backward().unwrap(), g_slow.backward().unwrap());
        let diff = max_abs_diff(a.get(v.as_tensor()).unwrap(), b.get(v.as_tensor()).unwrap());
        assert!(diff < 1e-5, "gradients differ by {diff}");
    }

    #[test]
    fn grad_gelu_tanh() {
        let x = (randn(&[4, 6], 4) * 3.0).unwrap();
        grad_check(&x, &|x| weighted_sum(&gelu_tanh(x)?, 5), 24);
    }

    #[test]
    fn grad_rope_and_softmax() {
        let x = randn(&[1, 2, 3, 8], 6);
        let (c, s) = rope_tables(8, 10_000.0, 1.0, 5, 3, DType::F64, &Device::Cpu).unwrap();
        grad_check(&x, &|x| weighted_sum(&rope(x, &c, &s)?, 7), 20);
        grad_check(&x, &|x| weighted_sum(&softmax(x)?, 8), 20);
    }

    #[test]
    fn rope_matches_candle_reference() {
        let x = randn(&[1, 2, 3, 8], 9);
        let (c, s) = rope_tables(8, 10_000.0, 1.0, 0, 3, DType::F64, &Device::Cpu).unwrap();
        let a = rope(&x, &c, &s).unwrap();
        let b = candle_nn::rotary_emb::rope_slow(&x, &c, &s).unwrap();
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f64>().unwrap() < 1e-12);
    }

    #[test]
    fn grad_frozen_linear_input_only() {
        let x = randn(&[2, 3, 5], 10);
        let w = randn(&[4, 5], 11);
        grad_check(&x, &|x| weighted_sum(&frozen_linear(x, &w)?, 12), 30);
        // forward equals a plain matmul
        let a = frozen_linear(&x, &w).unwrap();
        let b = x.broadcast_matmul(&w.t().unwrap()).unwrap();
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f64>().unwrap() < 1e-12);
        // no gradient is produced for the frozen weight
        let v = Var::from_tensor(&x).unwrap();
        let g = frozen_linear(v.as_tensor(), &w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(g.get(&w).is_none());
    }

    #[test]
    fn grad_masked_cross_entropy() {
        let x = randn(&[4, 7], 13);
        let t = Tensor::new(&[1u32, 6, 0, 3], &Device::Cpu).unwrap();
        let m = Tensor::new(&[1f64, 1., 0., 1.], &Device::Cpu).unwrap();
        grad_check(&x, &|x| masked_cross_entropy(x, &t, &m), 28);
    }
}
