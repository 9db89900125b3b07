//! Differentiable building blocks. Every op here has a working backward pass (checked by finite differences
//! in the tests); the fused candle kernels without backward (`ops::rms_norm`, `rotary_emb::rope`,
//! `softmax_last_dim`, `QMatMul`) are deliberately not used.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Storage, Tensor, D};

use std::sync::Arc;

use crate::error::Result;
use crate::kernels::Int8Weight;

/// Gemma RMS norm: `x / sqrt(mean(x^2) + eps) * scale`, where `scale = 1 + w` is precomputed by the caller.
/// Computed in the input dtype with plain (differentiable) ops. `x`: (..., n), `scale`: (n).
pub fn rms_norm(x: &Tensor, scale: &Tensor, eps: f64) -> Result<Tensor> {
    let var = x.sqr()?.mean_keepdim(D::Minus1)?;
    let inv = (var + eps)?.sqrt()?.recip()?;
    Ok(x.broadcast_mul(&inv)?.broadcast_mul(scale)?)
}

/// Tanh-approximated GELU (`gelu_pytorch_tanh`).
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    Ok(x.gelu()?)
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
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let cos = Tensor::cat(&[cos, cos], D::Minus1)?;
    let sin = Tensor::cat(&[sin, sin], D::Minus1)?;
    let d = x.dim(D::Minus1)?;
    let x1 = x.narrow(D::Minus1, 0, d / 2)?;
    let x2 = x.narrow(D::Minus1, d / 2, d - d / 2)?;
    let rot = Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)?;
    Ok((x.broadcast_mul(&cos)? + rot.broadcast_mul(&sin)?)?)
}

/// Softmax along the last dimension, built from differentiable ops.
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    Ok(candle_nn::ops::softmax(x, D::Minus1)?)
}

/// `x @ w^T` for a frozen weight `w` (out, in), x: (..., in) -> (..., out).
///
/// When `x` takes part in autograd on the CPU, this goes through a custom op whose backward returns only
/// the input gradient `g @ w`, so no (out, in) weight gradient is ever computed. Otherwise (inference,
/// other devices) it is a plain matmul.
pub fn frozen_linear(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    frozen_linear_packed(x, w, None)
}

/// [`frozen_linear`] with an optional exact int8 copy of `w` (see [`crate::kernels::Int8Weight`]), used
/// for inputs with few rows.
pub fn frozen_linear_packed(
    x: &Tensor,
    w: &Tensor,
    packed: Option<&Arc<Int8Weight>>,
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
        match small_rows_matmul(&x2, w, packed)? {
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
) -> Result<Option<Tensor>> {
    let (m, k) = x.dims2()?;
    if !crate::kernels::enabled()
        || !x.device().is_cpu()
        || x.dtype() != DType::F32
        || w.dtype() != DType::F32
        || m > crate::kernels::SMALL_ROWS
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
    let y = small_rows_cpu(xs, xl, m, k, w, packed)?;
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
) -> candle_core::Result<Option<Vec<f32>>> {
    if let (CpuStorage::F32(xv), Some(p)) = (xs, packed) {
        if p.k == k {
            let xo = xl.start_offset();
            return Ok(Some(crate::kernels::matmul_t_int8(
                &xv[xo..xo + m * k],
                m,
                p,
            )));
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
        if m <= crate::kernels::SMALL_ROWS
            && crate::kernels::enabled()
            && self.w.is_contiguous()
            && self.w.dims().get(1) == Some(&k)
        {
            if let Some(y) = small_rows_cpu(s, l, m, k, &self.w, self.packed.as_ref())? {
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
