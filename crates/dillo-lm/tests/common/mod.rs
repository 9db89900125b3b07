//! Helpers shared by the integration tests.
#![allow(dead_code)]

use candle_core::{DType, Device, Tensor};
use dillo_lm::{Backbone, GemmaConfig};

/// A tiny random model in `dtype` (one thread for the kernels).
pub fn tiny(dtype: DType, seed: u64) -> Backbone {
    dillo_lm::set_threads(1);
    dillo_lm::hf::random_backbone(&GemmaConfig::tiny(), seed, dtype, &Device::Cpu).unwrap()
}

/// Max |a - b|.
pub fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

/// Deterministic pseudo-random ids in [start, end).
pub fn ids(n: usize, seed: u64, start: u32, end: u32) -> Vec<u32> {
    let mut x = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            start + ((x >> 33) as u32) % (end - start)
        })
        .collect()
}

/// Central finite differences vs autograd for a variable: perturbs `k` coordinates of `var` and compares
/// with the gradient of `loss()` (a scalar f64 tensor). Panics on mismatch or a missing gradient.
pub fn check_var_grad(var: &candle_core::Var, loss: &dyn Fn() -> Tensor, k: usize) {
    let l = loss();
    let grads = l.backward().unwrap();
    let g = grads
        .get(var.as_tensor())
        .expect("gradient missing: an op without backward cut the graph")
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let base = var
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let shape = var.as_tensor().shape().clone();
    let n = base.len();
    let eps = 1e-5;
    let mut max_err = 0f64;
    let mut max_g = 0f64;
    for j in 0..k.min(n) {
        let i = (j * 7919 + 3) % n;
        let eval = |d: f64| {
            let mut b = base.clone();
            b[i] += d;
            var.set(&Tensor::from_vec(b, &shape, &Device::Cpu).unwrap())
                .unwrap();
            loss().to_scalar::<f64>().unwrap()
        };
        let fd = (eval(eps) - eval(-eps)) / (2.0 * eps);
        max_err = max_err.max((fd - g[i]).abs());
        max_g = max_g.max(fd.abs()).max(g[i].abs());
    }
    var.set(&Tensor::from_vec(base, &shape, &Device::Cpu).unwrap())
        .unwrap();
    assert!(max_g > 1e-9, "all sampled gradients vanish");
    assert!(
        max_err <= 1e-6 * (1.0 + max_g),
        "finite-difference mismatch {max_err} (max |g| {max_g})"
    );
}

/// Seeded uniform values in [-scale, scale] (candle's `Tensor::randn` is unseeded: tests that must be
/// reproducible use this).
pub fn seeded(shape: &[usize], scale: f64, seed: u64, dtype: DType) -> Tensor {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(1);
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            scale * ((x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0)
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}
