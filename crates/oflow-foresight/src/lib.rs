//! OFlow's foresight model (stage I): a frame-autoregressive flow-matching DiT over DINOv2
//! patch latents, after FAR. It factorizes a video as `Π p(zⁱ | z<ⁱ)`: attention is causal
//! across frames and dense within a frame, each frame carries its own flow time, and a frame at
//! `t = 1` is clean context.
//!
//! - [`ForesightConfig`] / [`Foresight`]: the model (adaLN-Zero blocks, 3D RoPE, qk RMSNorm).
//! - [`DiffusionForcing`]: the training objective with independent per-frame noise levels.
//! - [`RolloutConfig`] / [`Foresight::rollout`]: M frames × T Euler steps from H clean frames,
//!   with a KV cache for the history.
//!
//! - [`checkpoint`]: safetensors save/load with kind, version, config and tensor checks.
//!
//! What it does not do: read datasets or caches, normalize latents (callers pass standardized
//! latents and keep the statistics), run a training loop, or write checkpoints.
//!
//! # Example
//!
//! ```
//! use burn::tensor::{Device, Distribution, Tensor};
//! use oflow_foresight::{DiffusionForcing, ForesightConfig, RolloutConfig};
//! use oflow_nn::noise::{Stream, rng_for};
//!
//! let config = ForesightConfig {
//!     latent_dim: 8, grid: [2, 2], hidden: 32, layers: 2, heads: 2, mlp_ratio: 4.0,
//!     rope_axes: [4, 6, 6], rope_theta: 10000.0, freq_dim: 32, eps: 1e-6,
//! };
//! let device = Device::flex();
//! let model = config.init(&device).unwrap();
//! let tube = Tensor::<4>::random([2, 5, 4, 8], Distribution::Normal(0.0, 1.0), &device);
//! let (loss, _) = DiffusionForcing::default().loss(&model, tube.clone(), 0, 0).unwrap();
//! assert!(loss.into_scalar::<f32>() > 0.0);
//! let history = tube.slice([0..2, 0..1, 0..4, 0..8]);
//! let future = model
//!     .rollout(history, &RolloutConfig::default(), &mut rng_for(0, 0, Stream::Sampling))
//!     .unwrap();
//! assert_eq!(future.dims(), [2, 4, 4, 8]);
//! ```

pub mod checkpoint;
mod model;
mod objective;
mod rollout;

pub use model::{
    DitBlock, FinalLayer, Foresight, ForesightConfig, KvCache, Mlp, block_causal_mask,
};
pub use objective::{DiffusionForcing, LossDraw};
pub use rollout::RolloutConfig;

/// Foresight errors.
#[derive(Debug, thiserror::Error)]
pub enum ForesightError {
    /// The architecture settings do not fit together.
    #[error("foresight config: {0}")]
    Config(String),
    /// An input tensor has the wrong shape.
    #[error("foresight input: {0}")]
    Shape(String),
    /// A checkpoint file is unreadable or does not match its config.
    #[error("{path}: {message}")]
    Checkpoint {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        message: String,
    },
}
