//! The hierarchical prototype set: one K-means per granularity level, centroids concatenated
//! coarse to fine (`S = C₁ ∪ C₂ ∪ C₄ ∪ C₈`, 15 tokens per frame by default).
//!
//! Levels are clustered independently (not by splitting the coarser level), each from its own
//! seeded stream, so adding or removing a level leaves the others unchanged.

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use crate::{Clustering, FactorizationError, KMeans, KMeansConfig};

/// The factorization of a frame into prototypes at several granularities.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FactorizerConfig {
    /// Cluster counts per level, in output order (default `[1, 2, 4, 8]`, the paper's).
    #[serde(default = "default_levels")]
    pub levels: Vec<usize>,
    /// Lloyd iterations at most per level (default 8).
    #[serde(default = "default_iters")]
    pub iters: usize,
    /// Optional early stop (see [`KMeansConfig::tolerance`]); default none.
    #[serde(default)]
    pub tolerance: Option<f64>,
    /// Seed of the k-means++ draws (default 0).
    #[serde(default)]
    pub seed: u64,
    /// Candidates per k-means++ center (default `2 + ⌊ln K⌋`).
    #[serde(default)]
    pub local_trials: Option<usize>,
}

fn default_levels() -> Vec<usize> {
    vec![1, 2, 4, 8]
}

fn default_iters() -> usize {
    8
}

impl Default for FactorizerConfig {
    fn default() -> Self {
        Self {
            levels: default_levels(),
            iters: default_iters(),
            tolerance: None,
            seed: 0,
            local_trials: None,
        }
    }
}

impl FactorizerConfig {
    /// Prototype tokens per frame, `ΣK`.
    pub fn tokens_per_frame(&self) -> usize {
        self.levels.iter().sum()
    }

    /// Check the settings and build one [`KMeans`] per level.
    pub fn init(&self) -> Result<Factorizer, FactorizationError> {
        if self.levels.is_empty() {
            return Err(FactorizationError::Config(
                "levels is empty: name at least one cluster count, e.g. [1, 2, 4, 8]".into(),
            ));
        }
        let levels = self
            .levels
            .iter()
            .map(|&k| {
                KMeansConfig {
                    k,
                    iters: self.iters,
                    tolerance: self.tolerance,
                    seed: self.seed,
                    local_trials: self.local_trials,
                }
                .init()
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Factorizer {
            config: self.clone(),
            levels,
        })
    }
}

/// One [`KMeans`] per level.
#[derive(Debug, Clone)]
pub struct Factorizer {
    config: FactorizerConfig,
    levels: Vec<KMeans>,
}

/// The prototypes of a batch of frames.
#[derive(Debug, Clone)]
pub struct Factorization {
    /// Every level's clustering, in config order.
    pub levels: Vec<Clustering>,
    /// `[B, ΣK, d]`: the centroids of all levels, level by level.
    pub prototypes: Tensor<3>,
    /// For each of the `ΣK` prototype tokens, the index of its level in `levels`.
    pub token_levels: Vec<usize>,
}

impl Factorizer {
    /// The settings.
    pub fn config(&self) -> &FactorizerConfig {
        &self.config
    }

    /// Factorize every frame.
    ///
    /// # Shapes
    /// `features`: `[B, L, d]` with `L >= max K` → prototypes `[B, ΣK, d]`.
    pub fn forward(&self, features: Tensor<3>) -> Result<Factorization, FactorizationError> {
        let levels = self
            .levels
            .iter()
            .map(|kmeans| kmeans.forward(features.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        let prototypes = Tensor::cat(levels.iter().map(|c| c.centroids.clone()).collect(), 1);
        let token_levels = levels
            .iter()
            .enumerate()
            .flat_map(|(i, c)| std::iter::repeat_n(i, c.k))
            .collect();
        Ok(Factorization {
            levels,
            prototypes,
            token_levels,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    #[test]
    fn prototypes_concatenate_levels_in_order() {
        let device = Device::flex();
        let data: Vec<f32> = (0..2 * 16 * 3).map(|i| ((i * 37) % 11) as f32).collect();
        let features = Tensor::<3>::from_data(TensorData::new(data, [2, 16, 3]), &device);
        let config = FactorizerConfig::default();
        let out = config.init().unwrap().forward(features).unwrap();
        assert_eq!(config.tokens_per_frame(), 15);
        assert_eq!(out.prototypes.dims(), [2, 15, 3]);
        assert_eq!(
            out.token_levels,
            vec![0, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 3, 3, 3, 3]
        );
        let level2 = out.prototypes.clone().slice([0..2, 3..7, 0..3]);
        let direct = out.levels[2].centroids.clone();
        assert_eq!(level2.into_data(), direct.into_data());
    }

    #[test]
    fn empty_levels_and_oversized_k_are_refused() {
        let empty = FactorizerConfig {
            levels: vec![],
            ..Default::default()
        };
        assert!(empty.init().unwrap_err().to_string().contains("levels"));
        let device = Device::flex();
        let features = Tensor::<3>::zeros([1, 4, 2], &device);
        let err = FactorizerConfig::default()
            .init()
            .unwrap()
            .forward(features)
            .unwrap_err();
        assert!(err.to_string().contains("K = 8"), "{err}");
    }
}
