//! Object tokens from the frozen foresight model and the factorizer.

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use oflow_action_expert::ObjectTokens;
use oflow_factorization::{Factorizer, FactorizerConfig};
use oflow_foresight::{Foresight, RolloutConfig, checkpoint};
use rand_chacha::ChaCha8Rng;

use crate::PolicyError;

/// A frozen foresight model with its latent statistics, and the factorizer.
#[derive(Debug, Clone)]
pub struct ForesightObjects {
    model: Foresight,
    rollout: RolloutConfig,
    mean: Vec<f32>,
    std: Vec<f32>,
    factorizer: Factorizer,
}

impl ForesightObjects {
    /// Join a model, its rollout settings, the per-channel statistics it was trained with, and
    /// a factorizer.
    pub fn new(
        model: Foresight,
        rollout: RolloutConfig,
        mean: Vec<f32>,
        std: Vec<f32>,
        factorizer: FactorizerConfig,
    ) -> Result<Self, PolicyError> {
        let c = model.config().latent_dim;
        if mean.len() != c || std.len() != c || std.iter().any(|s| !s.is_finite() || *s <= 0.0) {
            return Err(PolicyError::Shape(format!(
                "normalization of {} means and {} stds for {c} latent channels (stds must be finite and > 0)",
                mean.len(),
                std.len()
            )));
        }
        Ok(Self {
            model,
            rollout,
            mean,
            std,
            factorizer: factorizer.init()?,
        })
    }

    /// Load a stage-I checkpoint (its model, rollout settings and `oflow.normalization`).
    pub fn load(
        path: &Path,
        factorizer: FactorizerConfig,
        device: &Device,
    ) -> Result<Self, PolicyError> {
        let (model, metadata) = checkpoint::load(path, device)?;
        let bad = |message: String| PolicyError::Checkpoint {
            path: path.to_path_buf(),
            message,
        };
        let config: serde_json::Value = serde_json::from_str(&metadata[checkpoint::KEY_CONFIG])
            .map_err(|e| bad(format!("oflow.config: {e}")))?;
        let rollout: RolloutConfig = serde_json::from_value(config["rollout"].clone())
            .map_err(|e| bad(format!("oflow.config has no usable 'rollout': {e}")))?;
        let norm: serde_json::Value = serde_json::from_str(
            metadata
                .get("oflow.normalization")
                .ok_or_else(|| bad("no oflow.normalization (not a stage-I checkpoint?)".into()))?,
        )
        .map_err(|e| bad(format!("oflow.normalization: {e}")))?;
        let stats = |key: &str| -> Result<Vec<f32>, PolicyError> {
            serde_json::from_value(norm[key].clone())
                .map_err(|e| bad(format!("oflow.normalization.{key}: {e}")))
        };
        Self::new(model, rollout, stats("mean")?, stats("std")?, factorizer)
    }

    /// The rollout settings (M frames, T steps).
    pub fn rollout(&self) -> &RolloutConfig {
        &self.rollout
    }

    /// Prototypes per frame (`ΣK`).
    pub fn tokens_per_frame(&self) -> usize {
        self.factorizer.config().tokens_per_frame()
    }

    /// Object tokens of the M predicted frames after `current`.
    ///
    /// # Shapes
    /// `current`: raw latents `[B, L, C]` → tokens `[B, M·ΣK, C]` (frame-major, levels in
    /// config order within a frame).
    pub fn predicted(
        &self,
        current: Tensor<3>,
        rng: &mut ChaCha8Rng,
    ) -> Result<ObjectTokens, PolicyError> {
        let frames = self.rollout_raw(current, rng)?;
        self.prototypes(frames)
    }

    /// The M predicted frames in the raw latent space.
    ///
    /// # Shapes
    /// `current`: raw latents `[B, L, C]` → `[B, M, L, C]`.
    pub fn rollout_raw(
        &self,
        current: Tensor<3>,
        rng: &mut ChaCha8Rng,
    ) -> Result<Tensor<4>, PolicyError> {
        let [_, _, c] = current.dims();
        if c != self.mean.len() {
            return Err(PolicyError::Shape(format!(
                "current latents of width {c}, the foresight model expects {}",
                self.mean.len()
            )));
        }
        let (mean, std) = self.stats(&current.device());
        let history = ((current - mean.clone()) / std.clone()).unsqueeze_dim::<4>(1);
        let predicted = self.model.rollout(history, &self.rollout, rng)?;
        Ok(predicted * std.unsqueeze_dim::<4>(0) + mean.unsqueeze_dim::<4>(0))
    }

    /// Hierarchical prototypes of every frame.
    ///
    /// # Shapes
    /// `frames`: raw latents `[B, M, L, C]` → tokens `[B, M·ΣK, C]`.
    pub fn prototypes(&self, frames: Tensor<4>) -> Result<ObjectTokens, PolicyError> {
        let [b, m, l, c] = frames.dims();
        self.factorize(frames.reshape([b * m, l, c]), b, m)
    }

    /// The `no-foresight` ablation: prototypes of the current frame itself (frame index 0).
    ///
    /// # Shapes
    /// `current`: raw latents `[B, L, C]` → tokens `[B, ΣK, C]`.
    pub fn current(&self, current: Tensor<3>) -> Result<ObjectTokens, PolicyError> {
        let b = current.dims()[0];
        self.factorize(current, b, 1)
    }

    fn factorize(
        &self,
        frames: Tensor<3>,
        b: usize,
        m: usize,
    ) -> Result<ObjectTokens, PolicyError> {
        let c = frames.dims()[2];
        let out = self.factorizer.forward(frames)?;
        let k = out.token_levels.len();
        Ok(ObjectTokens {
            tokens: out.prototypes.reshape([b, m * k, c]),
            frames: (0..m).flat_map(|f| std::iter::repeat_n(f, k)).collect(),
            levels: (0..m)
                .flat_map(|_| out.token_levels.iter().copied())
                .collect(),
        })
    }

    /// The frozen foresight model.
    pub fn model(&self) -> &Foresight {
        &self.model
    }

    /// Per-channel mean and std the model was trained with.
    pub fn statistics(&self) -> (&[f32], &[f32]) {
        (&self.mean, &self.std)
    }

    /// Mean and std as `[1, 1, C]`.
    fn stats(&self, device: &Device) -> (Tensor<3>, Tensor<3>) {
        let c = self.mean.len();
        let t = |v: &[f32]| Tensor::<3>::from_data(TensorData::new(v.to_vec(), [1, 1, c]), device);
        (t(&self.mean), t(&self.std))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;
    use oflow_foresight::ForesightConfig;
    use rand_chacha::rand_core::SeedableRng;

    fn tiny() -> ForesightConfig {
        ForesightConfig {
            latent_dim: 4,
            grid: [2, 3],
            hidden: 32,
            layers: 1,
            heads: 2,
            mlp_ratio: 2.0,
            rope_axes: [4, 6, 6],
            rope_theta: 100.0,
            freq_dim: 32,
            eps: 1e-6,
        }
    }

    #[test]
    fn coarsest_prototype_is_the_raw_mean_of_each_predicted_frame() {
        let device = Device::flex();
        let model = tiny().init_seeded(3, &device).unwrap();
        let rollout = RolloutConfig {
            frames: 2,
            steps: 2,
            kv_cache: true,
        };
        let (mean, std) = (vec![1.0, -2.0, 0.5, 3.0], vec![2.0, 0.5, 1.0, 4.0]);
        let objects = ForesightObjects::new(
            model.clone(),
            rollout,
            mean.clone(),
            std.clone(),
            FactorizerConfig {
                levels: vec![1, 2],
                ..Default::default()
            },
        )
        .unwrap();
        let current = Tensor::<3>::random([2, 6, 4], Distribution::Normal(0.0, 3.0), &device);
        let tokens = objects
            .predicted(current.clone(), &mut ChaCha8Rng::seed_from_u64(9))
            .unwrap();
        assert_eq!(tokens.tokens.dims(), [2, 6, 4]);
        // The same rollout by hand, de-normalized, averaged over patches.
        let (m, s) = objects.stats(&device);
        let history = ((current.clone() - m.clone()) / s.clone()).unsqueeze_dim::<4>(1);
        let predicted = model
            .rollout(history, &rollout, &mut ChaCha8Rng::seed_from_u64(9))
            .unwrap();
        let raw = predicted.reshape([4, 6, 4]) * s + m;
        let means: Vec<f32> = raw.mean_dim(1).into_data().try_to_vec().unwrap();
        let got: Vec<f32> = tokens.tokens.into_data().try_to_vec().unwrap();
        for (frame, want) in means.chunks(4).enumerate() {
            let (b, f) = (frame / 2, frame % 2);
            let at = (b * 6 + f * 3) * 4;
            for (g, w) in got[at..at + 4].iter().zip(want) {
                assert!((g - w).abs() < 1e-4, "{g} vs {w}");
            }
        }
        let now = objects.current(current).unwrap();
        assert_eq!(now.tokens.dims(), [2, 3, 4]);
        assert_eq!((now.frames, now.levels), (vec![0, 0, 0], vec![0, 1, 1]));
    }

    #[test]
    fn statistics_must_fit_the_model() {
        let device = Device::flex();
        let model = tiny().init(&device).unwrap();
        let err = ForesightObjects::new(
            model,
            RolloutConfig::default(),
            vec![0.0; 3],
            vec![1.0; 4],
            FactorizerConfig::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("3 means") && err.contains("4 latent channels"),
            "{err}"
        );
    }
}
