//! [`LinearRows`]: a `Linear` applied to the rows of a tensor of any rank, as one 2-D matmul.
//!
//! burn's `Linear::forward` keeps `[B, T, in] × [in, out]` batched whenever `T` is a multiple
//! of its row tile (32), and the batched product's backward then forms one `[in, out]` weight
//! gradient per batch element and sums them. Flattening the leading dims first makes the
//! forward one `[B·T, in] × [in, out]` product and the weight gradient one `[in, B·T] ×
//! [B·T, out]` product.
//!
//! What it does not do: change the function. Each output is the same dot product over `in`.

use burn::nn::Linear;
use burn::tensor::Tensor;

/// `Linear` over the last dim of any-rank input, as one 2-D matmul.
pub trait LinearRows {
    /// # Shapes
    /// `[…, in]` → `[…, out]`.
    fn rows<const D: usize>(&self, x: Tensor<D>) -> Tensor<D>;
}

impl LinearRows for Linear {
    fn rows<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        if D <= 2 {
            return self.forward(x);
        }
        let mut dims = x.dims();
        let d_in = dims[D - 1];
        let rows = dims[..D - 1].iter().product::<usize>();
        let y = self.forward(x.reshape([rows, d_in]));
        dims[D - 1] = y.dims()[1];
        y.reshape(dims)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::SeededInit;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn rows_of_views_match_forward() {
        let device = Device::flex();
        let linear = SeededInit::new(0).xavier_linear(8, 5, &device);
        let base = Tensor::<3>::random([3, 1, 8], Distribution::Normal(0.0, 1.0), &device);
        let expanded = base.clone().expand([3, 32, 8]);
        let swapped = Tensor::<3>::random([32, 3, 8], Distribution::Normal(0.0, 1.0), &device)
            .swap_dims(0, 1);
        let sliced = Tensor::<3>::random([3, 40, 16], Distribution::Normal(0.0, 1.0), &device)
            .slice([0..3, 4..36, 8..16]);
        for (name, x) in [
            ("expanded", expanded),
            ("swapped", swapped),
            ("sliced", sliced),
        ] {
            let diff = (linear.rows(x.clone()) - linear.forward(x)).abs().max();
            let diff = diff.into_scalar::<f32>();
            assert!(diff < 1e-6, "{name}: rows and forward differ by {diff}");
        }
    }

    #[test]
    fn rows_is_forward_and_its_gradients_agree() {
        let device = Device::flex().autodiff();
        let linear = SeededInit::new(0).xavier_linear(8, 5, &device);
        // 32 rows per batch element: the shape burn keeps batched.
        let x =
            Tensor::<3>::random([3, 32, 8], Distribution::Normal(0.0, 1.0), &device).require_grad();
        let a = linear.rows(x.clone());
        let b = linear.forward(x.clone());
        assert_eq!(a.dims(), [3, 32, 5]);
        let diff = (a.clone() - b.clone()).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-6, "outputs differ by {diff}");
        let ga = a.powf_scalar(2.0).sum().backward();
        let gb = b.powf_scalar(2.0).sum().backward();
        let w = |g| linear.weight.grad(g).unwrap();
        let gdiff = (w(&ga) - w(&gb)).abs().max().into_scalar::<f32>();
        let scale = w(&gb).abs().max().into_scalar::<f32>();
        assert!(
            gdiff <= 1e-5 * scale,
            "weight gradients differ by {gdiff} (scale {scale})"
        );
        let xdiff = (x.grad(&ga).unwrap() - x.grad(&gb).unwrap()).abs().max();
        assert!(xdiff.into_scalar::<f32>() < 1e-5);
    }
}
