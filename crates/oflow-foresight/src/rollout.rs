//! Rollout: predict M future frames from H clean history frames, one frame at a time with T
//! Euler steps each, appending each generated frame to the history as clean.
//!
//! With the KV cache the history's keys and values are computed once per frame and reused for
//! every Euler step and every later frame; without it the whole sequence is re-run at each
//! step. Both draw the same noise in the same order and give the same result to float
//! tolerance (a test pins this).

use burn::tensor::Tensor;
use oflow_nn::flow::euler_sample;
use oflow_nn::noise::gaussian_tensor;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::{Foresight, ForesightError};

/// Rollout settings (paper: M = 4 frames, T = 4 steps).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutConfig {
    /// Frames to predict (M).
    pub frames: usize,
    /// Euler steps per frame (T).
    pub steps: usize,
    /// Reuse the history's keys and values (same result, less compute).
    #[serde(default = "yes")]
    pub kv_cache: bool,
}

fn yes() -> bool {
    true
}

impl Default for RolloutConfig {
    fn default() -> Self {
        Self {
            frames: 4,
            steps: 4,
            kv_cache: true,
        }
    }
}

impl Foresight {
    /// Predict future frames after `history`.
    ///
    /// # Shapes
    /// `history`: `[B, H, L, C]` (normalized latents) → `[B, M, L, C]`.
    pub fn rollout(
        &self,
        history: Tensor<4>,
        config: &RolloutConfig,
        rng: &mut ChaCha8Rng,
    ) -> Result<Tensor<4>, ForesightError> {
        let [b, h, l, c] = history.dims();
        if h == 0 || config.frames == 0 || config.steps == 0 {
            return Err(ForesightError::Shape(format!(
                "rollout needs at least one history frame, frame and step (got H = {h}, M = {}, T = {})",
                config.frames, config.steps
            )));
        }
        let device = history.device();
        let mut predicted = Vec::with_capacity(config.frames);
        if config.kv_cache {
            let mut cache = self.extend_cache(None, history)?;
            for _ in 0..config.frames {
                let noise = gaussian_tensor(rng, [b, 1, l, c], &device);
                let frame = euler_sample(noise, config.steps, |x, t| {
                    self.velocity_cached(&cache, x, t)
                })?;
                cache = self.extend_cache(Some(cache), frame.clone())?;
                predicted.push(frame);
            }
        } else {
            let mut sequence = history;
            for _ in 0..config.frames {
                let f = sequence.dims()[1];
                let noise = gaussian_tensor(rng, [b, 1, l, c], &device);
                let frame = euler_sample(noise, config.steps, |x, t| {
                    let input = Tensor::cat(vec![sequence.clone(), x], 1);
                    let times: Vec<f32> = (0..b)
                        .flat_map(|_| (0..=f).map(move |i| if i < f { 1.0 } else { t }))
                        .collect();
                    let v = self.forward(input, &times)?;
                    Ok::<_, ForesightError>(v.slice([0..b, f..f + 1, 0..l, 0..c]))
                })?;
                sequence = Tensor::cat(vec![sequence, frame.clone()], 1);
                predicted.push(frame);
            }
        }
        Ok(Tensor::cat(predicted, 1))
    }
}
