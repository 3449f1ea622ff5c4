//! Ridge regression with the regularization chosen on a validation split, solved in the dual
//! (`n × n` Gram matrix) so that it costs the same for 1,536 features as for DINOv2-B's 196,608,
//! with one eigendecomposition serving every candidate λ.
//!
//! Features are standardized with the training split's mean and standard deviation (constant
//! features become 0); targets are centered with the training mean. What it does not do: pick
//! the features or the splits (the caller does), or regularize the intercept.

use faer::{Mat, Side};
use serde::Serialize;

use crate::ProbeError;

/// Rows of one split: `x` is `n × dim`, `y` is `n × targets`, both row-major.
#[derive(Debug, Clone, Copy)]
pub struct Rows<'a> {
    /// Features.
    pub x: &'a [f32],
    /// Targets.
    pub y: &'a [f32],
}

impl Rows<'_> {
    fn count(&self, dim: usize) -> usize {
        self.x.len() / dim.max(1)
    }
}

/// The result of [`fit_ridge`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RidgeFit {
    /// The λ (on standardized features) with the best validation R².
    pub lambda: f64,
    /// Validation R² at that λ.
    pub val_r2: f64,
    /// Test R² at that λ (the reported number).
    pub test_r2: f64,
    /// Every candidate: (λ, validation R²).
    pub candidates: Vec<(f64, f64)>,
}

/// A grid of λ values for `dim` standardized features: `dim × 10^k`, k = −5..=3. The scale
/// follows the Gram matrix, whose mean eigenvalue is about `dim` after standardization.
pub fn default_lambdas(dim: usize) -> Vec<f64> {
    (-5..=3).map(|k| dim as f64 * 10f64.powi(k)).collect()
}

/// R² of `pred` against `y` (`n × targets`, row-major), pooled over the targets: one minus the
/// summed squared error over the summed squared deviation of each target from its own mean.
/// `NaN` when the targets do not vary.
pub fn r_squared(y: &[f32], pred: &[f64], targets: usize) -> f64 {
    let n = y.len() / targets;
    let mut sse = 0.0;
    let mut sst = 0.0;
    for t in 0..targets {
        let mean = (0..n).map(|i| y[i * targets + t] as f64).sum::<f64>() / n as f64;
        for i in 0..n {
            let v = y[i * targets + t] as f64;
            sse += (v - pred[i * targets + t]).powi(2);
            sst += (v - mean).powi(2);
        }
    }
    if sst <= 0.0 {
        f64::NAN
    } else {
        1.0 - sse / sst
    }
}

/// Fit ridge regression on `train` for every λ in `lambdas`, keep the one with the best R² on
/// `val`, and report its R² on `test`.
///
/// # Errors
/// Shapes that do not divide into rows, a split without rows, fewer than two training rows,
/// a non-finite value, or a failed eigendecomposition.
pub fn fit_ridge(
    dim: usize,
    targets: usize,
    train: Rows<'_>,
    val: Rows<'_>,
    test: Rows<'_>,
    lambdas: &[f64],
) -> Result<RidgeFit, ProbeError> {
    for (name, rows) in [("train", train), ("validation", val), ("test", test)] {
        let n = rows.count(dim);
        if dim == 0 || targets == 0 || rows.x.len() != n * dim || rows.y.len() != n * targets {
            return Err(ProbeError::Shape(format!(
                "{name} split: {} feature values and {} target values do not make rows of {dim} features and {targets} targets",
                rows.x.len(),
                rows.y.len()
            )));
        }
        if n < if name == "train" { 2 } else { 1 } {
            return Err(ProbeError::Shape(format!(
                "{name} split has {n} rows (the train split needs 2, the others 1)"
            )));
        }
        if rows.x.iter().chain(rows.y).any(|v| !v.is_finite()) {
            return Err(ProbeError::Shape(format!(
                "{name} split holds a non-finite value"
            )));
        }
    }
    if lambdas.is_empty() || lambdas.iter().any(|l| !(l.is_finite() && *l > 0.0)) {
        return Err(ProbeError::Shape(format!(
            "λ candidates must be positive and finite, got {lambdas:?}"
        )));
    }
    let n = train.count(dim);
    let mut mean = vec![0f64; dim];
    for row in train.x.chunks_exact(dim) {
        mean.iter_mut().zip(row).for_each(|(m, v)| *m += *v as f64);
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    let mut std = vec![0f64; dim];
    for row in train.x.chunks_exact(dim) {
        std.iter_mut()
            .zip(row.iter().zip(&mean))
            .for_each(|(s, (v, m))| *s += (*v as f64 - m).powi(2));
    }
    // Constant features carry nothing: scale them to zero rather than dividing by zero.
    let inv_std: Vec<f32> = std
        .iter()
        .map(|s| {
            let s = (s / n as f64).sqrt();
            if s > 1e-8 { (1.0 / s) as f32 } else { 0.0 }
        })
        .collect();
    let standardize = |rows: Rows<'_>| {
        let m = rows.count(dim);
        Mat::<f32>::from_fn(m, dim, |i, j| {
            (rows.x[i * dim + j] - mean[j] as f32) * inv_std[j]
        })
    };
    let x_train = standardize(train);
    // Gram matrices in f32 (the features are f32 latents), eigendecomposition in f64.
    let gram = |other: &Mat<f32>| -> Mat<f64> {
        let k = other * x_train.transpose();
        Mat::<f64>::from_fn(k.nrows(), k.ncols(), |i, j| k[(i, j)] as f64)
    };
    let k_train = gram(&x_train);
    let k_val = gram(&standardize(val));
    let k_test = gram(&standardize(test));
    let eigen = k_train.self_adjoint_eigen(Side::Lower).map_err(|e| {
        ProbeError::Numeric(format!("eigendecomposition of the Gram matrix: {e:?}"))
    })?;
    let (values, vectors) = (eigen.S(), eigen.U());
    let y_mean: Vec<f64> = (0..targets)
        .map(|t| (0..n).map(|i| train.y[i * targets + t] as f64).sum::<f64>() / n as f64)
        .collect();
    let y_centered = Mat::<f64>::from_fn(n, targets, |i, t| {
        train.y[i * targets + t] as f64 - y_mean[t]
    });
    let projected = vectors.transpose() * &y_centered; // n × targets
    let val_basis = &k_val * vectors; // m × n
    let test_basis = &k_test * vectors;
    let predict = |basis: &Mat<f64>, lambda: f64| -> Vec<f64> {
        let coef = Mat::<f64>::from_fn(n, targets, |i, t| {
            projected[(i, t)] / (values[i].max(0.0) + lambda)
        });
        let out = basis * &coef;
        (0..out.nrows())
            .flat_map(|i| (0..targets).map(move |t| (i, t)))
            .map(|(i, t)| out[(i, t)] + y_mean[t])
            .collect()
    };
    let candidates: Vec<(f64, f64)> = lambdas
        .iter()
        .map(|&l| (l, r_squared(val.y, &predict(&val_basis, l), targets)))
        .collect();
    // NaN (constant validation targets) never wins; ties keep the stronger regularization.
    let (lambda, val_r2) = candidates
        .iter()
        .copied()
        .filter(|(_, r)| r.is_finite())
        .fold(None, |best: Option<(f64, f64)>, c| match best {
            Some(b) if b.1 > c.1 || (b.1 == c.1 && b.0 > c.0) => Some(b),
            _ => Some(c),
        })
        .unwrap_or((lambdas[lambdas.len() - 1], f64::NAN));
    let test_r2 = r_squared(test.y, &predict(&test_basis, lambda), targets);
    Ok(RidgeFit {
        lambda,
        val_r2,
        test_r2,
        candidates,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// x = 1, 2, 3 standardizes to −√1.5, 0, √1.5; y = 1, 2, 4 centers to −4/3, −1/3, 5/3.
    /// By hand: w = Σ x·y / (Σ x² + λ) = 3√1.5 / (3 + λ), prediction 7/3 + w·x.
    #[test]
    fn one_feature_matches_the_closed_form_by_hand() {
        let x = [1.0f32, 2.0, 3.0];
        let y = [1.0f32, 2.0, 4.0];
        let rows = Rows { x: &x, y: &y };
        // λ → 0: least squares, predictions 5/6, 7/3, 23/6, R² = 1 − (1/6)/(14/3) = 27/28.
        let fit = fit_ridge(1, 1, rows, rows, rows, &[1e-9]).unwrap();
        assert!((fit.test_r2 - 27.0 / 28.0).abs() < 1e-6, "{fit:?}");
        // λ = 3: w·x = ∓3/4, predictions 19/12, 7/3, 37/12; SSE = 49/144 + 1/9 + 121/144.
        let fit = fit_ridge(1, 1, rows, rows, rows, &[3.0]).unwrap();
        let sse = 49.0 / 144.0 + 1.0 / 9.0 + 121.0 / 144.0;
        assert!(
            (fit.test_r2 - (1.0 - sse / (14.0 / 3.0))).abs() < 1e-6,
            "{fit:?}"
        );
    }

    #[test]
    fn r_squared_by_hand() {
        // Targets 0, 2 (mean 1, SST 2); predictions 0.5, 1.5: SSE 0.5, R² 0.75.
        assert!((r_squared(&[0.0, 2.0], &[0.5, 1.5], 1) - 0.75).abs() < 1e-12);
        // Predicting the mean scores 0; a constant target is undefined.
        assert_eq!(r_squared(&[0.0, 2.0], &[1.0, 1.0], 1), 0.0);
        assert!(r_squared(&[1.0, 1.0], &[1.0, 1.0], 1).is_nan());
    }

    /// A linear target of many features is recovered on held-out rows, the selected λ is
    /// small, and a noise target is not (R² near or below 0): the probe can fail.
    #[test]
    fn held_out_rows_separate_signal_from_noise() {
        let dim = 40;
        let mut state = 12345u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 33) as f64 / (1u64 << 31) as f64 - 0.5) as f32
        };
        let w: Vec<f32> = (0..dim).map(|_| next()).collect();
        let make = |n: usize, next: &mut dyn FnMut() -> f32| {
            let x: Vec<f32> = (0..n * dim).map(|_| next()).collect();
            let y: Vec<f32> = x
                .chunks(dim)
                .flat_map(|r| {
                    let s: f32 = r.iter().zip(&w).map(|(a, b)| a * b).sum();
                    [s, next()]
                })
                .collect();
            (x, y)
        };
        let (xt, yt) = make(200, &mut next);
        let (xv, yv) = make(60, &mut next);
        let (xs, ys) = make(60, &mut next);
        let col = |y: &[f32], c: usize| y.iter().skip(c).step_by(2).copied().collect::<Vec<_>>();
        let fit = |c: usize| {
            let (a, b, d) = (col(&yt, c), col(&yv, c), col(&ys, c));
            fit_ridge(
                dim,
                1,
                Rows { x: &xt, y: &a },
                Rows { x: &xv, y: &b },
                Rows { x: &xs, y: &d },
                &default_lambdas(dim),
            )
            .unwrap()
        };
        let signal = fit(0);
        assert!(signal.test_r2 > 0.99, "{signal:?}");
        let noise = fit(1);
        assert!(noise.test_r2 < 0.2, "{noise:?}");
    }

    #[test]
    fn bad_shapes_are_named() {
        let rows = Rows {
            x: &[1.0, 2.0, 3.0],
            y: &[1.0, 2.0],
        };
        let e = fit_ridge(1, 1, rows, rows, rows, &[1.0]).unwrap_err();
        assert!(e.to_string().contains("train split"), "{e}");
    }
}
