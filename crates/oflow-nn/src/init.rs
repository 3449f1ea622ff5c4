//! Weight initialization helpers shared by the models.
//!
//! Zeroing a bias with `Param::map(|t| t.zeros_like())` yields a tensor outside the autodiff
//! graph: the bias silently stops training. Building the zero bias with an [`Initializer`]
//! keeps it a trainable parameter; these helpers do that.

use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::Device;

/// `Linear(d_in, d_out)` with xavier-uniform weights and a zero (trainable) bias, as DiT
/// initializes its projections.
pub fn xavier_linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    let mut linear = LinearConfig::new(d_in, d_out)
        .with_initializer(Initializer::XavierUniform { gain: 1.0 })
        .with_bias(false)
        .init(device);
    linear.bias = Some(Initializer::Zeros.init([d_out], device));
    linear
}

/// `Linear(d_in, d_out)` with every parameter zero (adaLN-Zero modulation, output heads).
pub fn zero_linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    LinearConfig::new(d_in, d_out)
        .with_initializer(Initializer::Zeros)
        .init(device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, Tensor};

    #[test]
    fn zero_biases_still_receive_gradients() {
        let device = Device::flex().autodiff();
        for linear in [xavier_linear(3, 2, &device), zero_linear(3, 2, &device)] {
            let bias = linear.bias.as_ref().unwrap();
            assert_eq!(bias.val().abs().sum().into_scalar::<f32>(), 0.0);
            let x = Tensor::<2>::random([4, 3], Distribution::Normal(0.0, 1.0), &device);
            let grads = linear.forward(x).sum().backward();
            let g = bias.grad(&grads).expect("the zero bias is trainable");
            assert_eq!(g.into_data().try_to_vec::<f32>().unwrap().len(), 2);
        }
    }
}
