//! The stage-I objective: Diffusion Forcing over a tube of frames, trained in parallel.
//!
//! Each frame gets an independent time `t_f` from the sampler; with probability `clean_prob`
//! a frame is kept clean (`t_f = 1`). Optionally the first `clean_history` frames of every tube
//! are always clean, as the history is at inference (an `[ours]` option; 0 is pure Diffusion
//! Forcing). The loss is the per-frame velocity MSE averaged over the
//! frames that were noised. Times, the clean mask and the noise derive from `(seed, step)`, so
//! a resumed run draws exactly what the uninterrupted run drew.

use burn::tensor::{Tensor, TensorData};
use oflow_nn::TimeSampler;
use oflow_nn::flow::{interpolate, velocity_target};
use oflow_nn::noise::{Stream, gaussian_tensor, rng_for};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::{Foresight, ForesightError};

/// Diffusion-Forcing settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffusionForcing {
    /// Time sampler (default logit-normal(0, 1), as FAR).
    #[serde(default)]
    pub time_sampler: TimeSampler,
    /// Probability that a frame is kept clean as context (default 0.1).
    #[serde(default = "default_clean_prob")]
    pub clean_prob: f32,
    /// Leading frames of every tube that are always clean context and never a target
    /// (default 0: every frame draws its own time, as Diffusion Forcing and FAR do). Setting it
    /// to the rollout's history length trains every tube in the regime the rollout runs in,
    /// which small models on short budgets learn much faster.
    #[serde(default)]
    pub clean_history: usize,
}

fn default_clean_prob() -> f32 {
    0.1
}

impl Default for DiffusionForcing {
    fn default() -> Self {
        Self {
            time_sampler: TimeSampler::default(),
            clean_prob: default_clean_prob(),
            clean_history: 0,
        }
    }
}

/// What one loss evaluation drew, for logging.
#[derive(Debug, Clone, PartialEq)]
pub struct LossDraw {
    /// Times per frame, `B·F`, frame-major per sequence (1 = clean).
    pub times: Vec<f32>,
    /// Frames that count in the loss.
    pub noised_frames: usize,
}

impl DiffusionForcing {
    /// The loss of `model` on `tube` for training step `step`.
    ///
    /// # Shapes
    /// `tube`: `[B, F, L, C]` normalized clean latents → scalar loss `[1]`.
    pub fn loss(
        &self,
        model: &Foresight,
        tube: Tensor<4>,
        seed: u64,
        step: u64,
    ) -> Result<(Tensor<1>, LossDraw), ForesightError> {
        let [b, f, l, c] = tube.dims();
        if self.clean_history >= f {
            return Err(ForesightError::Shape(format!(
                "clean_history = {} leaves no target frame in a tube of {f} frames",
                self.clean_history
            )));
        }
        let device = tube.device();
        let mut times = self
            .time_sampler
            .sample(&mut rng_for(seed, step, Stream::Time), b * f);
        let mut clean_rng = rng_for(seed, step, Stream::Context);
        let mut weights = vec![0f32; b * f];
        for (i, (t, w)) in times.iter_mut().zip(&mut weights).enumerate() {
            // Draw for every frame so the streams do not depend on `clean_history`.
            let kept_clean = clean_rng.random::<f32>() < self.clean_prob;
            if kept_clean || i % f < self.clean_history {
                *t = 1.0;
            } else {
                *w = 1.0;
            }
        }
        let noised_frames = weights.iter().filter(|w| **w > 0.0).count();
        let noise = gaussian_tensor(
            &mut rng_for(seed, step, Stream::Noise),
            [b, f, l, c],
            &device,
        );
        let t = Tensor::<4>::from_data(TensorData::new(times.clone(), [b, f, 1, 1]), &device);
        let noisy = interpolate(tube.clone(), noise.clone(), t);
        let target = velocity_target(tube, noise);
        let prediction = model.forward(noisy, &times)?;
        let per_frame = (prediction - target)
            .square()
            .mean_dims(&[2, 3])
            .reshape([b, f]);
        let w = Tensor::<2>::from_data(TensorData::new(weights, [b, f]), &device);
        // A step where every frame stayed clean contributes zero (and no gradient).
        let loss = (per_frame * w).sum() / noised_frames.max(1) as f32;
        Ok((
            loss,
            LossDraw {
                times,
                noised_frames,
            },
        ))
    }
}
