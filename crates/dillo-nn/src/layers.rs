//! Layers on a [`VarBuilder`]: candle_nn's [`Linear`] with PyTorch's initialisation, and a
//! [`LayerNorm`] that gradients flow through.
use candle_core::Tensor;
use candle_nn::{Init, Linear, Module, VarBuilder};

use crate::error::Result;

/// The LayerNorm epsilon of every dillo network (PyTorch's default).
pub const LAYER_NORM_EPS: f64 = 1e-5;

/// PyTorch's `nn.Linear` initialisation, uniform in `±scale / sqrt(fan_in)`.
pub fn torch_uniform(fan_in: usize, scale: f64) -> Init {
    let bound = scale / (fan_in as f64).sqrt();
    Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// `y = x W^T + b` with `W: (out, in)` at `vb/weight` and `b: (out)` at `vb/bias`, drawn as PyTorch
/// draws them (both uniform in `±1 / sqrt(in)`).
pub fn linear(din: usize, dout: usize, vb: VarBuilder) -> Result<Linear> {
    linear_scaled(din, dout, 1.0, vb)
}

/// [`linear`] with both initial ranges scaled by `scale` (a small `scale` makes a head start near
/// zero).
pub fn linear_scaled(din: usize, dout: usize, scale: f64, vb: VarBuilder) -> Result<Linear> {
    let init = torch_uniform(din, scale);
    linear_with(din, dout, init, init, vb)
}

/// [`linear`] with the weight's and the bias's initialisers given.
pub fn linear_with(
    din: usize,
    dout: usize,
    weight: Init,
    bias: Init,
    vb: VarBuilder,
) -> Result<Linear> {
    let w = vb.get_with_hints((dout, din), "weight", weight)?;
    let b = vb.get_with_hints(dout, "bias", bias)?;
    Ok(Linear::new(w, Some(b)))
}

/// The same layer with its weights as constants: gradients reach its input, not its weights
/// (SAC's actor loss differentiates through the critic without training it).
pub fn frozen(layer: &Linear) -> Linear {
    Linear::new(layer.weight().detach(), layer.bias().map(Tensor::detach))
}

/// LayerNorm over the last dimension with a learned gain (`weight`, ones) and shift (`bias`,
/// zeros), eps [`LAYER_NORM_EPS`].
///
/// It computes what `candle_nn::LayerNorm` computes, always by differentiable tensor ops:
/// candle_nn's forward takes a fused kernel on contiguous input, and that kernel has no backward
/// pass, so a loss trained through it gets no gradient from anything below the norm.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    inner: candle_nn::LayerNorm,
}

impl LayerNorm {
    /// From its gain and shift, each of the normalised width.
    pub fn new(weight: Tensor, bias: Tensor, eps: f64) -> Self {
        Self {
            inner: candle_nn::LayerNorm::new(weight, bias, eps),
        }
    }

    /// The gain.
    pub fn weight(&self) -> &Tensor {
        self.inner.weight()
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let bias = self.inner.bias().expect("built with a shift");
        candle_nn::ops::layer_norm_slow(x, self.inner.weight(), bias, self.inner.eps() as f32)
    }
}

/// A [`LayerNorm`] of width `d` at `vb` (`weight`, `bias`).
pub fn layer_norm(d: usize, vb: VarBuilder) -> Result<LayerNorm> {
    let weight = vb.get_with_hints(d, "weight", Init::Const(1.0))?;
    let bias = vb.get_with_hints(d, "bias", Init::Const(0.0))?;
    Ok(LayerNorm::new(weight, bias, LAYER_NORM_EPS))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Params;
    use candle_core::{Device, Var, D};

    #[test]
    fn linear_is_x_times_w_transposed_plus_b_and_frozen_passes_no_gradient_to_weights() {
        let p = Params::new(4, &Device::Cpu);
        let l = linear(3, 2, p.builder().pp("l")).unwrap();
        let x = Var::new(&[[1f32, 2.0, -1.0]], &Device::Cpu).unwrap();
        let y = l.forward(x.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        let w = l.weight().to_vec2::<f32>().unwrap();
        let b = l.bias().unwrap().to_vec1::<f32>().unwrap();
        for o in 0..2 {
            let want = w[o][0] - w[o][2] + 2.0 * w[o][1] + b[o];
            assert!((y[0][o] - want).abs() < 1e-6);
        }
        let bound = 1.0 / 3f32.sqrt();
        assert!(w.iter().flatten().chain(&b).all(|v| v.abs() <= bound));

        let weight = p.var("l.weight").unwrap();
        let loss = frozen(&l)
            .forward(x.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        assert!(grads.get(x.as_tensor()).is_some());
        assert!(grads.get(weight.as_tensor()).is_none());
        let grads = l
            .forward(x.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(grads.get(weight.as_tensor()).is_some());
    }

    #[test]
    fn layer_norm_normalises_and_passes_gradients_where_candles_kernel_does_not() {
        let p = Params::new(0, &Device::Cpu);
        let ln = layer_norm(4, p.builder().pp("ln")).unwrap();
        let x = Var::new(
            &[[1f32, 2.0, 3.0, 6.0], [0.5, 0.5, -1.0, 0.0]],
            &Device::Cpu,
        )
        .unwrap();
        let y = ln.forward(x.as_tensor()).unwrap();
        let mean = y.mean(D::Minus1).unwrap().to_vec1::<f32>().unwrap();
        let var = y
            .sqr()
            .unwrap()
            .mean(D::Minus1)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (m, v) in mean.iter().zip(&var) {
            assert!(m.abs() < 1e-6 && (v - 1.0).abs() < 1e-3, "{m} {v}");
        }
        // Same values as candle_nn's layer norm.
        let theirs = candle_nn::LayerNorm::new(
            p.var("ln.weight").unwrap().as_tensor().clone(),
            p.var("ln.bias").unwrap().as_tensor().clone(),
            LAYER_NORM_EPS,
        );
        let d = (theirs.forward(x.as_tensor()).unwrap() - &y)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-5, "{d}");
        // A loss that weights the outputs unequally has a gradient with respect to the input here,
        // and none through candle_nn's fused kernel.
        let w = Tensor::new(
            &[[1f32, -2.0, 0.5, 3.0], [2.0, 1.0, -1.0, 0.0]],
            &Device::Cpu,
        )
        .unwrap();
        let ours = (y * &w).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(ours.get(x.as_tensor()).is_some());
        let fused = (theirs.forward(x.as_tensor()).unwrap() * &w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(fused.get(x.as_tensor()).is_none());
    }
}
