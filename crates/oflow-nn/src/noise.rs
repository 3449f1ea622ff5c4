//! Deterministic randomness for training and sampling: every draw derives from
//! `(seed, step, stream)`, so a resumed run draws exactly what the uninterrupted run drew, and
//! CPU-generated noise is identical on every backend.

use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Independent random streams used within one training step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// Which training windows are sampled.
    Batch = 1,
    /// Flow-matching times.
    Time = 2,
    /// Which frames stay clean.
    Context = 3,
    /// Gaussian noise ε.
    Noise = 4,
    /// Sampling-time noise (rollouts, evaluation).
    Sampling = 5,
    /// Which patches are masked (masked-image modelling).
    Mask = 6,
}

/// The generator for `(seed, step, stream)`.
pub fn rng_for(seed: u64, step: u64, stream: Stream) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // ChaCha streams are independent sequences of one key: one stream per (step, purpose).
    rng.set_stream(step.wrapping_mul(8).wrapping_add(stream as u64));
    rng
}

/// `n` standard normal samples (Box–Muller on the generator's uniform output).
pub fn gaussian(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        // u1 in (0, 1] so the log is finite.
        let u1: f64 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random::<f64>();
        let r = (-2.0 * u1.ln()).sqrt();
        let theta = std::f64::consts::TAU * u2;
        out.push((r * theta.cos()) as f32);
        out.push((r * theta.sin()) as f32);
    }
    out.truncate(n);
    out
}

/// A standard normal tensor of `shape`, drawn on the CPU from `rng`.
pub fn gaussian_tensor<const D: usize>(
    rng: &mut ChaCha8Rng,
    shape: [usize; D],
    device: &Device,
) -> Tensor<D> {
    let n = shape.iter().product();
    Tensor::from_data(TensorData::new(gaussian(rng, n), shape), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a = gaussian(&mut rng_for(7, 3, Stream::Noise), 1000);
        let b = gaussian(&mut rng_for(7, 3, Stream::Noise), 1000);
        let c = gaussian(&mut rng_for(7, 4, Stream::Noise), 1000);
        let d = gaussian(&mut rng_for(7, 3, Stream::Time), 1000);
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
        let mean = a.iter().sum::<f32>() / 1000.0;
        let var = a.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / 1000.0;
        assert!(mean.abs() < 0.1 && (var - 1.0).abs() < 0.1, "{mean} {var}");
    }
}
