//! Sinusoidal timestep features and the timestep embedder MLP (`Linear → SiLU → Linear`).
//!
//! DiT/FAR put cosines first with frequencies `exp(−ln(P)·i/half)`; GR00T's diffusers
//! `Timesteps(flip_sin_to_cos=True, downscale_freq_shift=1)` divides by `half − 1` instead.
//! Both are [`SinusoidalConfig`] settings. [`grid_place_code`] is the fixed 2-D code of a
//! token's place on a grid that the training-free encoder and the VL stand-in attach;
//! [`place_code`] codes any place in the image (the policy's object tokens).

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::activation::silu;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::init::SeededInit;
use crate::linear::LinearRows;

/// `[rows·cols, width]` row-major: per axis (row, then column), `amplitude·sin` and
/// `amplitude·cos` of `π·2^k·(i + 0.5)/n` for `k < width/4`, so the coarsest frequency spans
/// the grid once and its cosine is monotonic in the place. `width` should be a multiple of 4
/// (the remainder is left out). Each row is [`place_code`] of the cell's centre.
pub fn grid_place_code(rows: usize, cols: usize, width: usize, amplitude: f64) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * cols * width / 4 * 4);
    for r in 0..rows {
        for c in 0..cols {
            let place = [
                (r as f64 + 0.5) / rows as f64,
                (c as f64 + 0.5) / cols as f64,
            ];
            place_code(place, width, amplitude, &mut out);
        }
    }
    out
}

/// Append the code of one place `[y, x]` in `[0, 1]²` (row, then column, as fractions of
/// the image) to `out`: per axis `amplitude·sin` and `amplitude·cos` of `π·2^k·v` for
/// `k < width/4`; `width/4·4` values in all. The code of a place between grid cells lies
/// between theirs, so it also says where a region (a cluster's mean patch) is.
pub fn place_code(place: [f64; 2], width: usize, amplitude: f64, out: &mut Vec<f32>) {
    let f = width / 4;
    for v in place {
        for k in 0..f {
            let w = std::f64::consts::PI * (1u64 << k) as f64;
            out.push((amplitude * (w * v).sin()) as f32);
            out.push((amplitude * (w * v).cos()) as f32);
        }
    }
}

/// Sinusoidal feature settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SinusoidalConfig {
    /// Number of features (even).
    pub dim: usize,
    /// Longest period P (default 10000).
    pub max_period: f64,
    /// Cosines first (DiT, FAR, GR00T's timestep encoder) or sines first.
    pub cos_first: bool,
    /// Frequency exponent denominator is `dim/2 − freq_shift` (0 for DiT, 1 for diffusers'
    /// `downscale_freq_shift=1`).
    pub freq_shift: f64,
}

impl SinusoidalConfig {
    /// DiT / FAR features of width `dim`.
    pub fn dit(dim: usize) -> Self {
        Self {
            dim,
            max_period: 10000.0,
            cos_first: true,
            freq_shift: 0.0,
        }
    }

    /// Features of `values` (already scaled, e.g. `1000·t`): `[N, dim]`.
    pub fn features(&self, values: &[f32], device: &Device) -> Tensor<2> {
        let half = self.dim / 2;
        let mut out = Vec::with_capacity(values.len() * self.dim);
        let freqs: Vec<f64> = (0..half)
            .map(|i| (-(self.max_period.ln()) * i as f64 / (half as f64 - self.freq_shift)).exp())
            .collect();
        for &v in values {
            let args = freqs.iter().map(|f| v as f64 * f);
            let (cos, sin): (Vec<f32>, Vec<f32>) =
                args.map(|a| (a.cos() as f32, a.sin() as f32)).unzip();
            if self.cos_first {
                out.extend(cos);
                out.extend(sin);
            } else {
                out.extend(sin);
                out.extend(cos);
            }
            if self.dim % 2 == 1 {
                out.push(0.0);
            }
        }
        Tensor::from_data(TensorData::new(out, [values.len(), self.dim]), device)
    }
}

/// Timestep embedder settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TimestepEmbedderConfig {
    /// Sinusoidal features fed to the MLP.
    pub sinusoidal: SinusoidalConfig,
    /// Output width.
    pub dim: usize,
}

/// `linear_2(SiLU(linear_1(sinusoidal(t))))` (GR00T's key names).
#[derive(Module, Debug)]
pub struct TimestepEmbedder {
    /// Features → width.
    pub linear_1: Linear,
    /// Width → width.
    pub linear_2: Linear,
    #[module(skip)]
    sinusoidal: SinusoidalConfig,
}

impl TimestepEmbedderConfig {
    /// Build with DiT's init: weights `N(0, 0.02²)`, zero biases, drawn from `init`.
    pub fn init(&self, init: &mut SeededInit, device: &Device) -> TimestepEmbedder {
        TimestepEmbedder {
            linear_1: init.normal_linear(self.sinusoidal.dim, self.dim, 0.02, device),
            linear_2: init.normal_linear(self.dim, self.dim, 0.02, device),
            sinusoidal: self.sinusoidal,
        }
    }
}

impl TimestepEmbedder {
    /// Embed scaled times.
    ///
    /// # Shapes
    /// `values`: N scalars (already scaled) → `[N, dim]`.
    pub fn forward(&self, values: &[f32], device: &Device) -> Tensor<2> {
        let f = self.sinusoidal.features(values, device);
        self.linear_2.rows(silu(self.linear_1.rows(f)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dit_features_match_the_formula() {
        let device = Device::flex();
        let f = SinusoidalConfig::dit(4)
            .features(&[0.0, 500.0], &device)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        // half = 2: freqs 1 and 10000^(-1/2) = 0.01.
        assert_eq!(&f[..4], &[1.0, 1.0, 0.0, 0.0]);
        let expect = [500f64.cos(), 5f64.cos(), 500f64.sin(), 5f64.sin()];
        for (a, b) in f[4..].iter().zip(expect) {
            assert!((*a as f64 - b).abs() < 1e-6);
        }
        let sin_first = SinusoidalConfig {
            cos_first: false,
            freq_shift: 1.0,
            ..SinusoidalConfig::dit(4)
        };
        let g = sin_first
            .features(&[2.0], &device)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        // freq_shift 1: freqs exp(-ln(1e4)·i/1) = 1, 1e-4.
        assert!((g[0] - 2f32.sin()).abs() < 1e-6 && (g[1] - 2e-4f32.sin()).abs() < 1e-6);
    }

    #[test]
    fn place_code_matches_the_formula_and_the_grid_code_at_cell_centres() {
        let mut code = Vec::new();
        // Width 8: two frequencies (π, 2π) per axis; y = 0.5, x = 0.25, amplitude 2.
        place_code([0.5, 0.25], 8, 2.0, &mut code);
        let h = std::f32::consts::FRAC_1_SQRT_2 * 2.0;
        let expect = [2.0, 0.0, 0.0, -2.0, h, h, 2.0, 0.0];
        for (g, w) in code.iter().zip(expect) {
            assert!((g - w).abs() < 1e-6, "{code:?}");
        }
        assert_eq!(code.len(), 8);
        // Cell (1, 0) of a 2×4 grid has its centre at y = 0.75, x = 0.125.
        let grid = grid_place_code(2, 4, 8, 1.5);
        let mut cell = Vec::new();
        place_code([0.75, 0.125], 8, 1.5, &mut cell);
        assert_eq!(grid[4 * 8..5 * 8], cell[..]);
    }

    #[test]
    fn embedder_shapes() {
        let device = Device::flex();
        let e = TimestepEmbedderConfig {
            sinusoidal: SinusoidalConfig::dit(16),
            dim: 8,
        }
        .init(&mut SeededInit::new(0), &device);
        assert_eq!(e.forward(&[0.0, 250.0, 1000.0], &device).dims(), [3, 8]);
    }
}
