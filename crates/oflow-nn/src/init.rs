//! Deterministic weight initialization.
//!
//! burn's initializers draw lazily from the device's global generator, so what a model starts
//! from depends on what else drew from it first (another thread, another model). [`SeededInit`]
//! gives every parameter its own ChaCha stream `(seed, index)`, drawn lazily on first use, so a
//! model built from a seed is the same on every run, thread and backend. Zero biases are built as
//! parameters in their own right (a bias zeroed with `Param::map(|t| t.zeros_like())` leaves the
//! autodiff graph and silently stops training).

use burn::module::{Param, ParamId};
use burn::nn::Linear;
use burn::tensor::{Device, Shape, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::noise::gaussian;

#[derive(Debug, Clone, Copy)]
enum Fill {
    Uniform(f32),
    Normal(f32),
    Constant(f32),
}

/// Hands out parameters whose values derive from `(seed, creation index)`.
#[derive(Debug, Clone)]
pub struct SeededInit {
    seed: u64,
    next: u64,
}

impl SeededInit {
    /// A new sequence of parameters for `seed`.
    pub fn new(seed: u64) -> Self {
        Self { seed, next: 0 }
    }

    fn param<const D: usize>(
        &mut self,
        shape: [usize; D],
        fill: Fill,
        device: &Device,
    ) -> Param<Tensor<D>> {
        let (seed, stream) = (self.seed, self.next);
        self.next += 1;
        Param::uninitialized(
            ParamId::new(),
            move |device, require_grad| {
                let n = shape.iter().product();
                let values: Vec<f32> = match fill {
                    Fill::Constant(c) => vec![c; n],
                    Fill::Uniform(a) => {
                        let mut rng = ChaCha8Rng::seed_from_u64(seed);
                        rng.set_stream(stream);
                        (0..n).map(|_| rng.random_range(-a..a)).collect()
                    }
                    Fill::Normal(std) => {
                        let mut rng = ChaCha8Rng::seed_from_u64(seed);
                        rng.set_stream(stream);
                        gaussian(&mut rng, n).into_iter().map(|v| v * std).collect()
                    }
                };
                let tensor = Tensor::from_data(TensorData::new(values, shape), device);
                if require_grad {
                    tensor.require_grad()
                } else {
                    tensor
                }
            },
            device.clone(),
            true,
            Shape::from(shape.to_vec()),
        )
    }

    fn linear(&mut self, d_in: usize, d_out: usize, weight: Fill, device: &Device) -> Linear {
        Linear {
            weight: self.param([d_in, d_out], weight, device),
            bias: Some(self.param([d_out], Fill::Constant(0.0), device)),
        }
    }

    /// `Linear(d_in, d_out)`: xavier-uniform weight, zero bias (DiT's projections).
    pub fn xavier_linear(&mut self, d_in: usize, d_out: usize, device: &Device) -> Linear {
        let bound = (6.0 / (d_in + d_out) as f64).sqrt() as f32;
        self.linear(d_in, d_out, Fill::Uniform(bound), device)
    }

    /// `Linear(d_in, d_out)`: weight `N(0, std²)`, zero bias (DiT's timestep MLP uses 0.02).
    pub fn normal_linear(
        &mut self,
        d_in: usize,
        d_out: usize,
        std: f32,
        device: &Device,
    ) -> Linear {
        self.linear(d_in, d_out, Fill::Normal(std), device)
    }

    /// `Linear(d_in, d_out)` with every parameter zero (adaLN-Zero modulation, output heads).
    pub fn zero_linear(&mut self, d_in: usize, d_out: usize, device: &Device) -> Linear {
        self.linear(d_in, d_out, Fill::Constant(0.0), device)
    }

    /// A vector parameter of ones (norm scales).
    pub fn ones(&mut self, d: usize, device: &Device) -> Param<Tensor<1>> {
        self.param([d], Fill::Constant(1.0), device)
    }

    /// A parameter of any shape drawn from `N(0, std²)` (embedding tables, per-embodiment
    /// weights).
    pub fn normal<const D: usize>(
        &mut self,
        shape: [usize; D],
        std: f32,
        device: &Device,
    ) -> Param<Tensor<D>> {
        self.param(shape, Fill::Normal(std), device)
    }

    /// A parameter of any shape drawn from `U(−bound, bound)`.
    pub fn uniform<const D: usize>(
        &mut self,
        shape: [usize; D],
        bound: f32,
        device: &Device,
    ) -> Param<Tensor<D>> {
        self.param(shape, Fill::Uniform(bound), device)
    }

    /// A parameter of any shape filled with `value` (layer scales).
    pub fn constant<const D: usize>(
        &mut self,
        shape: [usize; D],
        value: f32,
        device: &Device,
    ) -> Param<Tensor<D>> {
        self.param(shape, Fill::Constant(value), device)
    }

    /// A parameter of any shape filled with zeros.
    pub fn zeros<const D: usize>(
        &mut self,
        shape: [usize; D],
        device: &Device,
    ) -> Param<Tensor<D>> {
        self.param(shape, Fill::Constant(0.0), device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn same_seed_same_weights_whatever_else_draws() {
        let device = Device::flex();
        let build = |seed| {
            let mut init = SeededInit::new(seed);
            (
                init.xavier_linear(4, 3, &device),
                init.normal_linear(3, 2, 0.02, &device),
            )
        };
        let (a, _) = build(1);
        // Interleave unrelated draws from burn's global generator before first use.
        let _ = Tensor::<2>::random([8, 8], Distribution::Default, &device);
        let (b, _) = build(1);
        let (c, _) = build(2);
        let w = |l: &Linear| l.weight.val().into_data();
        assert_eq!(w(&a), w(&b));
        assert_ne!(w(&a), w(&c));
        let bound = (6.0f32 / 7.0).sqrt();
        assert!(a.weight.val().abs().max().into_scalar::<f32>() <= bound);
    }

    #[test]
    fn zero_biases_still_receive_gradients() {
        let device = Device::flex().autodiff();
        let mut init = SeededInit::new(0);
        for linear in [
            init.xavier_linear(3, 2, &device),
            init.zero_linear(3, 2, &device),
        ] {
            let bias = linear.bias.as_ref().unwrap();
            assert_eq!(bias.val().abs().sum().into_scalar::<f32>(), 0.0);
            let x = Tensor::<2>::random([4, 3], Distribution::Normal(0.0, 1.0), &device);
            let grads = linear.forward(x).sum().backward();
            let g = bias.grad(&grads).expect("the zero bias is trainable");
            assert_eq!(g.dims(), [2]);
        }
    }
}
