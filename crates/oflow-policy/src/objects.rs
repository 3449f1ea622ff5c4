//! Object tokens from the frozen foresight model and the factorizer, optionally with the
//! place code of each token's region appended (**\[ours\]**, `object_place_dim`). It does not
//! train anything or know about datasets.

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use oflow_action_expert::ObjectTokens;
use oflow_factorization::{Factorizer, FactorizerConfig};
use oflow_foresight::{Foresight, RolloutConfig, checkpoint};
use oflow_nn::embedding::place_code;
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
    /// Width of the place code appended to each prototype (0: none).
    place_dim: usize,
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
            place_dim: 0,
        })
    }

    /// Append to every prototype a `width`-wide code of its cluster's place: the mean row and
    /// column of its patches ([`append_places`]). 0 turns it off.
    pub fn with_place_code(mut self, width: usize) -> Result<Self, PolicyError> {
        if !width.is_multiple_of(4) {
            return Err(PolicyError::Config(format!(
                "object_place_dim = {width} must be a multiple of 4"
            )));
        }
        self.place_dim = width;
        Ok(self)
    }

    /// Width of the appended place code (0: none).
    pub fn place_dim(&self) -> usize {
        self.place_dim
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
        let rollout: RolloutConfig = oflow_core::config::from_json_value(config["rollout"].clone())
            .map_err(|e| bad(format!("oflow.config.rollout: {e}")))?;
        let norm: serde_json::Value = serde_json::from_str(
            metadata
                .get("oflow.normalization")
                .ok_or_else(|| bad("no oflow.normalization (not a stage-I checkpoint?)".into()))?,
        )
        .map_err(|e| bad(format!("oflow.normalization: {e}")))?;
        let stats = |key: &str| -> Result<Vec<f32>, PolicyError> {
            oflow_core::config::from_json_value(norm[key].clone())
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
        self.rollout_history(current.unsqueeze_dim::<4>(1), rng)
    }

    /// The M predicted frames after a history of raw frames (oldest first, the current one
    /// last), in the raw latent space.
    ///
    /// # Shapes
    /// `history`: raw latents `[B, H, L, C]` → `[B, M, L, C]`.
    pub fn rollout_history(
        &self,
        history: Tensor<4>,
        rng: &mut ChaCha8Rng,
    ) -> Result<Tensor<4>, PolicyError> {
        let c = history.dims()[3];
        if c != self.mean.len() {
            return Err(PolicyError::Shape(format!(
                "history latents of width {c}, the foresight model expects {}",
                self.mean.len()
            )));
        }
        let (mean, std) = self.stats(&history.device());
        let (mean, std) = (mean.unsqueeze_dim::<4>(0), std.unsqueeze_dim::<4>(0));
        let history = (history - mean.clone()) / std.clone();
        let predicted = self.model.rollout(history, &self.rollout, rng)?;
        Ok(predicted * std + mean)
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
        let l = frames.dims()[1];
        let out = self.factorizer.forward(frames)?;
        let k = out.token_levels.len();
        let mut prototypes = out.prototypes;
        if self.place_dim > 0 {
            let grid = self.model.config().grid;
            // Places in token order: frame by frame, level by level, cluster by cluster.
            let mut places = vec![[0.5, 0.5]; b * m * k];
            let mut offset = 0;
            for level in &out.levels {
                let assignments: Vec<i64> = level
                    .assignments
                    .clone()
                    .into_data()
                    .convert::<i64>()
                    .try_to_vec::<i64>()
                    .map_err(|e| PolicyError::Shape(format!("cluster assignments: {e:?}")))?;
                for (frame, labels) in assignments.chunks_exact(l).enumerate() {
                    let mut sums = vec![[0.0f64; 2]; level.k];
                    for (patch, &label) in labels.iter().enumerate() {
                        let [row, col] = patch_place(patch, grid);
                        let s = &mut sums[label as usize];
                        s[0] += row;
                        s[1] += col;
                    }
                    // An empty cluster keeps the image centre.
                    for (cluster, ([rows, cols], &n)) in
                        sums.into_iter().zip(&level.sizes[frame]).enumerate()
                    {
                        if n > 0 {
                            places[frame * k + offset + cluster] =
                                [rows / n as f64, cols / n as f64];
                        }
                    }
                }
                offset += level.k;
            }
            prototypes = append_places(prototypes, &places, self.place_dim)?;
        }
        let width = prototypes.dims()[2];
        Ok(ObjectTokens {
            tokens: prototypes.reshape([b, m * k, width]),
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

/// The centre of patch `index` of a row-major `grid` as fractions of the image, `[y, x]`.
pub fn patch_place(index: usize, grid: [usize; 2]) -> [f64; 2] {
    let [rows, cols] = grid;
    [
        ((index / cols) as f64 + 0.5) / rows as f64,
        ((index % cols) as f64 + 0.5) / cols as f64,
    ]
}

/// **\[ours\]** Append to every token the `width`-wide [`place_code`] of its place, scaled by
/// the token's own standard deviation over its channels, so that after the branch's
/// LayerNorm the place weighs about as much per channel as the features do, whatever the
/// encoder's scale.
///
/// # Shapes
/// `tokens`: `[B, N, C]`, `places`: `B·N` places `[y, x]` in `[0, 1]²` → `[B, N, C + width]`.
pub fn append_places(
    tokens: Tensor<3>,
    places: &[[f64; 2]],
    width: usize,
) -> Result<Tensor<3>, PolicyError> {
    let [b, n, c] = tokens.dims();
    if places.len() != b * n || !width.is_multiple_of(4) {
        return Err(PolicyError::Shape(format!(
            "{} places and a code of width {width} for object tokens [{b}, {n}, {c}]: expected one place per token and a width that is a multiple of 4",
            places.len()
        )));
    }
    let device = tokens.device();
    let values: Vec<f32> = tokens
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .map_err(|e| PolicyError::Shape(format!("object tokens: {e:?}")))?;
    let mut out = Vec::with_capacity(b * n * (c + width));
    for (token, place) in values.chunks_exact(c).zip(places) {
        let mean = token.iter().map(|v| *v as f64).sum::<f64>() / c as f64;
        let var = token
            .iter()
            .map(|v| (*v as f64 - mean).powi(2))
            .sum::<f64>()
            / c as f64;
        out.extend_from_slice(token);
        place_code(*place, width, var.sqrt(), &mut out);
    }
    Ok(Tensor::from_data(
        TensorData::new(out, [b, n, c + width]),
        &device,
    ))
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

    /// `model` behind a 2-frame, 2-step rollout and a standardization far from the identity,
    /// so that a missed (de)standardization shows.
    fn standardized(
        model: Foresight,
        factorizer: FactorizerConfig,
    ) -> (ForesightObjects, RolloutConfig) {
        let rollout = RolloutConfig {
            frames: 2,
            steps: 2,
            kv_cache: true,
        };
        let (mean, std) = (vec![1.0, -2.0, 0.5, 3.0], vec![2.0, 0.5, 1.0, 4.0]);
        let objects = ForesightObjects::new(model, rollout, mean, std, factorizer).unwrap();
        (objects, rollout)
    }

    #[test]
    fn coarsest_prototype_is_the_raw_mean_of_each_predicted_frame() {
        let device = Device::flex();
        let model = tiny().init_seeded(3, &device).unwrap();
        let (objects, rollout) = standardized(
            model.clone(),
            FactorizerConfig {
                levels: vec![1, 2],
                ..Default::default()
            },
        );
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

    /// A history of several frames is standardized frame by frame and reaches the model
    /// whole: the same as rolling the model out by hand, and unlike the current frame alone.
    #[test]
    fn a_history_of_frames_is_standardized_and_rolled_out_whole() {
        use burn::nn::LinearConfig;
        let device = Device::flex();
        // The zero-initialized layers replaced by random ones, so the prediction depends on
        // what the model is given.
        let mut model = tiny().init_seeded(3, &device).unwrap();
        let d = tiny().hidden;
        for block in &mut model.blocks {
            block.ada_ln_modulation = LinearConfig::new(d, 6 * d).init(&device);
        }
        model.final_layer.ada_ln_modulation = LinearConfig::new(d, 2 * d).init(&device);
        model.final_layer.linear = LinearConfig::new(d, tiny().latent_dim).init(&device);
        let (objects, rollout) = standardized(model.clone(), FactorizerConfig::default());
        let history = Tensor::<4>::random([2, 3, 6, 4], Distribution::Normal(0.0, 3.0), &device);
        let got = objects
            .rollout_history(history.clone(), &mut ChaCha8Rng::seed_from_u64(9))
            .unwrap();
        assert_eq!(got.dims(), [2, 2, 6, 4]);
        let (m, s) = objects.stats(&device);
        let (m, s) = (m.unsqueeze_dim::<4>(0), s.unsqueeze_dim::<4>(0));
        let by_hand = model
            .rollout(
                (history.clone() - m.clone()) / s.clone(),
                &rollout,
                &mut ChaCha8Rng::seed_from_u64(9),
            )
            .unwrap()
            * s
            + m;
        let diff: f32 = (got.clone() - by_hand).abs().max().into_scalar();
        assert!(diff < 1e-5, "{diff}");
        let current = history.slice([0..2, 2..3, 0..6, 0..4]).reshape([2, 6, 4]);
        let alone = objects
            .rollout_raw(current, &mut ChaCha8Rng::seed_from_u64(9))
            .unwrap();
        let diff: f32 = (got - alone).abs().max().into_scalar();
        assert!(
            diff > 1e-3,
            "the earlier frames must change the prediction ({diff})"
        );
        let wrong = Tensor::<4>::zeros([1, 2, 6, 3], &device);
        let e = objects
            .rollout_history(wrong, &mut ChaCha8Rng::seed_from_u64(0))
            .unwrap_err()
            .to_string();
        assert!(e.contains("width 3") && e.contains("expects 4"), "{e}");
    }

    #[test]
    fn each_prototype_carries_the_code_of_its_clusters_mean_patch() {
        let device = Device::flex();
        let model = tiny().init_seeded(3, &device).unwrap();
        let objects = ForesightObjects::new(
            model,
            RolloutConfig::default(),
            vec![0.0; 4],
            vec![1.0; 4],
            FactorizerConfig {
                levels: vec![1, 2],
                ..Default::default()
            },
        )
        .unwrap()
        .with_place_code(4)
        .unwrap();
        // 2×3 grid: the left column (patches 0 and 3) shows one thing, the rest another.
        let (a, b) = ([10.0f32, 0.0, 2.0, 4.0], [1.0f32, 3.0, 0.0, 0.0]);
        let frame: Vec<f32> = (0..6)
            .flat_map(|p| if p % 3 == 0 { a } else { b })
            .collect();
        let current = Tensor::<3>::from_data(TensorData::new(frame, [1, 6, 4]), &device);
        let tokens = objects.current(current).unwrap();
        assert_eq!(tokens.tokens.dims(), [1, 3, 8]);
        let got: Vec<f32> = tokens.tokens.into_data().try_to_vec().unwrap();
        let mean_all: Vec<f32> = (0..4).map(|i| (2.0 * a[i] + 4.0 * b[i]) / 6.0).collect();
        // K = 1: the whole frame, centred; K = 2, largest first: the four right patches
        // (mean column (0.5 + 0.833…)/2), then the left column.
        let expected = [
            (mean_all, [0.5, 0.5]),
            (b.to_vec(), [0.5, 2.0 / 3.0]),
            (a.to_vec(), [0.5, 1.0 / 6.0]),
        ];
        for (token, (prototype, place)) in got.chunks(8).zip(expected) {
            let mean = prototype.iter().sum::<f32>() as f64 / 4.0;
            let std = (prototype
                .iter()
                .map(|v| (*v as f64 - mean).powi(2))
                .sum::<f64>()
                / 4.0)
                .sqrt();
            let mut want = prototype.clone();
            place_code(place, 4, std, &mut want);
            for (g, w) in token.iter().zip(&want) {
                assert!((g - w).abs() < 1e-4, "{token:?} vs {want:?}");
            }
        }
        assert!(objects.clone().with_place_code(6).is_err());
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
