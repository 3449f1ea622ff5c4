//! Activations written for speed on the CPU backend, equal in exact arithmetic to the ones
//! the reference models use.
//!
//! [`gelu_tanh`] is PyTorch's `gelu(approximate="tanh")` (diffusers' `gelu-approximate`,
//! timm's `GELUTanh`), computed as `x · σ(2z)` instead of `½ x (1 + tanh z)`. The two are the
//! same function (`½ (1 + tanh z) = σ(2z)`), but burn's `gelu_approximate` runs a scalar
//! `powf` and `tanhf` per element, forward and again in the backward pass, which took a third
//! of a stage-II training step; `σ` needs one `expf` and its backward reuses its output.
//!
//! What it does not do: change any model's function. Values differ from burn's by float
//! rounding (under 1e-6 relative); gradients by under 4e-6 of a derivative that peaks at 1.13
//! (the tests bound both against an f64 evaluation).

use burn::tensor::Tensor;
use burn::tensor::activation::sigmoid;

/// √(2/π), the tanh approximation's scale.
const SQRT_2_OVER_PI: f64 = 0.797_884_560_802_865_4;
/// The cubic term's coefficient of the tanh approximation.
const CUBIC: f64 = 0.044_715;

/// GELU with the tanh approximation: `½ x (1 + tanh(√(2/π) (x + 0.044715 x³)))`, evaluated
/// as `x · σ(2 √(2/π) x (1 + 0.044715 x²))`.
///
/// # Shapes
/// - `x`: any shape; the result has the same.
pub fn gelu_tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let scale = 2.0 * SQRT_2_OVER_PI;
    // 2z = x · (2c + 2c·0.044715 · x²): one square, one fused scale-and-shift, one product.
    let square = x.clone() * x.clone();
    let twice_z = x.clone() * (square * (scale * CUBIC) + scale);
    x * sigmoid(twice_z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::activation::gelu_approximate;
    use burn::tensor::{Device, Distribution, TensorData};

    fn reference(x: f64) -> f64 {
        0.5 * x * (1.0 + (SQRT_2_OVER_PI * (x + CUBIC * x * x * x)).tanh())
    }

    #[test]
    fn gelu_tanh_matches_the_tanh_formula_in_f64() {
        let device = Device::flex();
        let xs: Vec<f32> = (-4000..=4000).map(|i| i as f32 * 0.005).collect();
        let n = xs.len();
        let got = gelu_tanh(Tensor::<1>::from_data(
            TensorData::new(xs.clone(), [n]),
            &device,
        ))
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
        for (x, g) in xs.iter().zip(&got) {
            let want = reference(*x as f64);
            let err = (*g as f64 - want).abs();
            // A few f32 ULPs of the larger of the value and one (the function is near zero
            // for negative x, where an absolute bound is the meaningful one).
            assert!(
                err <= 4e-7 * want.abs().max(1.0),
                "x = {x}: got {g}, want {want}"
            );
        }
        // Far tails: the identity and zero, no NaN from the exponential.
        let tails = gelu_tanh(Tensor::<1>::from_floats(
            [-1.0e4, -90.0, 90.0, 1.0e4],
            &device,
        ))
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
        assert_eq!(tails[0], 0.0);
        assert_eq!(tails[1], 0.0);
        assert_eq!(tails[2], 90.0);
        assert_eq!(tails[3], 1.0e4);
    }

    #[test]
    fn gelu_tanh_and_its_gradient_match_the_f64_formula_as_closely_as_burns() {
        let device = Device::flex().autodiff();
        let x =
            Tensor::<2>::random([64, 96], Distribution::Normal(0.0, 2.0), &device).require_grad();
        let xs = x.to_data().try_to_vec::<f32>().unwrap();
        let value_and_grad = |y: Tensor<2>| {
            let grads = y.clone().sum().backward();
            let g = x
                .grad(&grads)
                .unwrap()
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            (y.into_data().try_to_vec::<f32>().unwrap(), g)
        };
        let worst = |(v, g): (Vec<f32>, Vec<f32>)| {
            let (mut dv, mut dg) = (0f64, 0f64);
            for ((x, v), g) in xs.iter().zip(&v).zip(&g) {
                let x = *x as f64;
                let z = SQRT_2_OVER_PI * (x + CUBIC * x * x * x);
                let t = z.tanh();
                let dz = SQRT_2_OVER_PI * (1.0 + 3.0 * CUBIC * x * x);
                let want_g = 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * dz;
                dv = dv.max((*v as f64 - reference(x)).abs() / reference(x).abs().max(1.0));
                dg = dg.max((*g as f64 - want_g).abs());
            }
            (dv, dg)
        };
        let (ours_v, ours_g) = worst(value_and_grad(gelu_tanh(x.clone())));
        let (burn_v, burn_g) = worst(value_and_grad(gelu_approximate(x.clone())));
        // Both are f32 evaluations of one function. The value is as close as burn's. The
        // gradient's `σ(1 − σ)` cancels where σ nears 1 (x ≳ 3), which costs a few 1e-6 of
        // a derivative that peaks at 1.13: far below what f32 training resolves.
        assert!(
            ours_v < 1e-6 && ours_v <= 2.0 * burn_v.max(1e-7),
            "value: ours {ours_v}, burn's {burn_v}"
        );
        assert!(
            ours_g < 4e-6 && burn_g < 4e-6,
            "gradient: ours {ours_g}, burn's {burn_g}"
        );
    }
}
