//! Normalization pieces of adaLN DiT blocks: a LayerNorm without affine parameters and the
//! `x·(1 + scale) + shift` modulation.

use burn::tensor::Tensor;

/// LayerNorm over the last dimension with no learned scale or bias (population variance).
pub fn layer_norm<const D: usize>(x: Tensor<D>, eps: f64) -> Tensor<D> {
    let (var, mean) = x.clone().var_mean_bias(D - 1);
    (x - mean) / (var + eps).sqrt()
}

/// adaLN modulation `x·(1 + scale) + shift`; `shift` and `scale` broadcast against `x`.
pub fn modulate<const D: usize>(x: Tensor<D>, shift: Tensor<D>, scale: Tensor<D>) -> Tensor<D> {
    x * (scale + 1.0) + shift
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    #[test]
    fn plain_layer_norm_standardizes_rows() {
        let device = Device::flex();
        let x = Tensor::<2>::from_floats([[1.0, 2.0, 3.0, 4.0], [10.0, 10.0, 10.0, 14.0]], &device);
        let y = layer_norm(x, 1e-6);
        let (var, mean) = y.clone().var_mean_bias(1);
        assert!(mean.abs().max().into_scalar::<f32>() < 1e-6);
        assert!((var - 1.0).abs().max().into_scalar::<f32>() < 1e-4);
        let m = modulate(
            y,
            Tensor::<2>::from_floats([[1.0], [0.0]], &device),
            Tensor::<2>::from_floats([[0.0], [1.0]], &device),
        );
        let row0 = m.clone().slice([0..1, 0..4]).mean().into_scalar::<f32>();
        assert!((row0 - 1.0).abs() < 1e-5, "shift moves the mean");
    }
}
