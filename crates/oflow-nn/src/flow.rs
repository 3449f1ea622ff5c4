//! The project's one flow-matching convention, shared by the foresight model and the action
//! expert.
//!
//! Time `t ∈ [0, 1]`: `t = 0` is pure noise, `t = 1` is data. `x_t = (1 − t)·ε + t·x`, the
//! target velocity is `v = x − ε`, and sampling integrates `dx/dt = v` from noise with Euler
//! steps at `t_k = k / N`. Networks see the time as `1000·t` ([`TIME_SCALE`]); a clean context
//! frame is simply `t = 1`. FAR and diffusers run the other way (σ = 1 − t, target ε − x):
//! convert at the boundary, never mix.

use burn::tensor::Tensor;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::noise::gaussian;

/// Factor applied to `t` before the timestep embedding.
pub const TIME_SCALE: f32 = 1000.0;

/// `x_t = (1 − t)·noise + t·data`; `t` broadcasts against the data (e.g. `[B, F, 1, 1]`).
pub fn interpolate<const D: usize>(data: Tensor<D>, noise: Tensor<D>, t: Tensor<D>) -> Tensor<D> {
    noise.clone() + (data - noise) * t
}

/// The velocity the network regresses: `data − noise`.
pub fn velocity_target<const D: usize>(data: Tensor<D>, noise: Tensor<D>) -> Tensor<D> {
    data - noise
}

/// How training times are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum TimeSampler {
    /// `t ~ U(0, 1)`.
    Uniform,
    /// `t = sigmoid(n)`, `n ~ N(mean, std²)` (SD3 / FAR; default mean 0, std 1).
    LogitNormal {
        /// Mean of the underlying normal.
        mean: f32,
        /// Standard deviation of the underlying normal.
        std: f32,
    },
    /// GR00T's: `u ~ Beta(alpha, beta)`, `t = (cutoff − u) / cutoff` clamped to `[0, 1]`
    /// (defaults alpha 1.5, beta 1.0, cutoff 0.999), which favors the noisy end.
    Beta {
        /// First shape parameter.
        alpha: f32,
        /// Second shape parameter.
        beta: f32,
        /// Largest `u` mapped to `t = 0`.
        cutoff: f32,
    },
}

impl Default for TimeSampler {
    fn default() -> Self {
        Self::LogitNormal {
            mean: 0.0,
            std: 1.0,
        }
    }
}

impl TimeSampler {
    /// GR00T N1.5's sampler.
    pub fn gr00t() -> Self {
        Self::Beta {
            alpha: 1.5,
            beta: 1.0,
            cutoff: 0.999,
        }
    }

    /// Draw `n` times in `[0, 1]`.
    pub fn sample(&self, rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
        match *self {
            Self::Uniform => (0..n).map(|_| rng.random::<f32>()).collect(),
            Self::LogitNormal { mean, std } => gaussian(rng, n)
                .into_iter()
                .map(|z| 1.0 / (1.0 + (-(mean + std * z)).exp()))
                .collect(),
            Self::Beta {
                alpha,
                beta,
                cutoff,
            } => (0..n)
                .map(|_| {
                    let a = gamma(rng, alpha as f64);
                    let b = gamma(rng, beta as f64);
                    let u = (a / (a + b)) as f32;
                    ((cutoff - u) / cutoff).clamp(0.0, 1.0)
                })
                .collect(),
        }
    }
}

/// Gamma(shape, 1) by Marsaglia–Tsang (with the `shape < 1` boost).
fn gamma(rng: &mut ChaCha8Rng, shape: f64) -> f64 {
    if shape < 1.0 {
        let u: f64 = 1.0 - rng.random::<f64>();
        return gamma(rng, shape + 1.0) * u.powf(1.0 / shape);
    }
    let d = shape - 1.0 / 3.0;
    let c = 1.0 / (9.0 * d).sqrt();
    loop {
        let x = gaussian(rng, 1)[0] as f64;
        let v = (1.0 + c * x).powi(3);
        if v <= 0.0 {
            continue;
        }
        let u: f64 = 1.0 - rng.random::<f64>();
        if u.ln() < 0.5 * x * x + d - d * v + d * v.ln() {
            return d * v;
        }
    }
}

/// Euler grid `t_k = k / steps`, `k = 0..steps` (the times the velocity is evaluated at).
pub fn euler_times(steps: usize) -> Vec<f32> {
    (0..steps).map(|k| k as f32 / steps as f32).collect()
}

/// Integrate from `noise` at `t = 0` to `t = 1` with `steps` Euler steps,
/// `x ← x + (1/steps)·v(x, t_k)`. `velocity` may fail (e.g. a model error).
pub fn euler_sample<const D: usize, E>(
    noise: Tensor<D>,
    steps: usize,
    mut velocity: impl FnMut(Tensor<D>, f32) -> Result<Tensor<D>, E>,
) -> Result<Tensor<D>, E> {
    let mut x = noise;
    let dt = 1.0 / steps as f32;
    for t in euler_times(steps) {
        let v = velocity(x.clone(), t)?;
        x = x + v * dt;
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::{Stream, rng_for};
    use burn::tensor::Device;

    #[test]
    fn path_endpoints_and_target() {
        let device = Device::flex();
        let x = Tensor::<1>::from_floats([2.0, -1.0], &device);
        let e = Tensor::<1>::from_floats([0.5, 0.5], &device);
        let at = |t: f32| {
            interpolate(x.clone(), e.clone(), Tensor::from_floats([t, t], &device))
                .into_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        assert_eq!(at(0.0), vec![0.5, 0.5], "t = 0 is noise");
        assert_eq!(at(1.0), vec![2.0, -1.0], "t = 1 is data");
        let v = velocity_target(x, e)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(v, vec![1.5, -1.5]);
    }

    /// With the exact velocity of a straight path, Euler lands on the data from any noise.
    #[test]
    fn euler_follows_straight_paths_exactly() {
        let device = Device::flex();
        let data = Tensor::<1>::from_floats([3.0, -2.0, 0.25], &device);
        let noise = Tensor::<1>::from_floats([0.1, 0.7, -1.0], &device);
        let mut calls = Vec::new();
        let out = euler_sample::<1, ()>(noise.clone(), 4, |x, t| {
            calls.push(t);
            // On the path x_t = (1 − t)ε + t·x, the velocity is (x − x_t)/(1 − t) = x − ε.
            Ok((data.clone() - x) / (1.0 - t))
        })
        .unwrap();
        assert_eq!(calls, vec![0.0, 0.25, 0.5, 0.75]);
        let err = (out - data).abs().max().into_scalar::<f32>();
        assert!(err < 1e-5, "{err}");
    }

    #[test]
    fn samplers_have_the_documented_distributions() {
        let n = 20_000;
        let mean = |v: &[f32]| v.iter().map(|x| *x as f64).sum::<f64>() / v.len() as f64;
        let mut rng = rng_for(0, 0, Stream::Time);
        let u = TimeSampler::Uniform.sample(&mut rng, n);
        assert!((mean(&u) - 0.5).abs() < 0.01);
        let l = TimeSampler::default().sample(&mut rng, n);
        assert!((mean(&l) - 0.5).abs() < 0.01 && l.iter().all(|t| (0.0..=1.0).contains(t)));
        // Logit-normal concentrates mass in the middle: fewer samples near the ends than U(0,1).
        let tails = l.iter().filter(|t| **t < 0.05 || **t > 0.95).count() as f64 / n as f64;
        assert!(tails < 0.05, "{tails}");
        // Beta(1.5, 1) has mean 0.6, so t = (0.999 − u)/0.999 has mean ≈ 0.3995.
        let b = TimeSampler::gr00t().sample(&mut rng, n);
        assert!((mean(&b) - 0.3995).abs() < 0.01, "{}", mean(&b));
        assert!(b.iter().all(|t| (0.0..=1.0).contains(t)));
        // Reproducible from (seed, step).
        let again = TimeSampler::gr00t().sample(&mut rng_for(0, 9, Stream::Time), 5);
        assert_eq!(
            again,
            TimeSampler::gr00t().sample(&mut rng_for(0, 9, Stream::Time), 5)
        );
    }
}
