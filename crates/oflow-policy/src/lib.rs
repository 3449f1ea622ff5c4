//! The OFlow policy: a self-contained `policy.safetensors` ([`checkpoint`]) and [`Policy`],
//! which turns camera images, robot states and instructions into un-normalized 16-step action
//! chunks with everything inside: the image encoder, the frozen foresight rollout
//! ([`ForesightObjects`]: standardize, roll out M frames, de-normalize back to the raw latent
//! space the paper clusters, factorize into hierarchical prototypes), ψ (the embedded VL
//! stand-in, or GR00T N1.5's Eagle backbone from folders the file names and pins by SHA-256),
//! the action expert and the min-max normalization ([`Normalization`]). [`Conditioner`] is the
//! frozen part shared with the stage-II trainer, so training and inference compute the same
//! features; [`Variant`] selects the paper's ablations (`no-foresight`, `no-oa`, `plain`).
//!
//! What it does not do: train (see `oflow-trainer`), step a simulator, or serve over a
//! network.
//!
//! # Example
//!
//! ```
//! use burn::tensor::{Device, Distribution, Tensor};
//! use oflow_factorization::FactorizerConfig;
//! use oflow_foresight::{ForesightConfig, RolloutConfig};
//! use oflow_policy::ForesightObjects;
//! use rand_chacha::{ChaCha8Rng, rand_core::SeedableRng};
//!
//! let device = Device::flex();
//! let config = ForesightConfig {
//!     latent_dim: 8, grid: [4, 4], hidden: 32, layers: 1, heads: 2, mlp_ratio: 2.0,
//!     rope_axes: [4, 6, 6], rope_theta: 100.0, freq_dim: 32, eps: 1e-6,
//! };
//! let objects = ForesightObjects::new(
//!     config.init(&device).unwrap(),
//!     RolloutConfig { frames: 2, steps: 2, kv_cache: true },
//!     vec![0.0; 8],
//!     vec![1.0; 8],
//!     FactorizerConfig { levels: vec![1, 2], ..Default::default() },
//! ).unwrap();
//! let current = Tensor::<3>::random([3, 16, 8], Distribution::Normal(0.0, 1.0), &device);
//! let tokens = objects.predicted(current, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
//! // 2 predicted frames × (1 + 2) prototypes.
//! assert_eq!(tokens.tokens.dims(), [3, 6, 8]);
//! assert_eq!(tokens.frames, vec![0, 0, 0, 1, 1, 1]);
//! assert_eq!(tokens.levels, vec![0, 1, 1, 0, 1, 1]);
//! ```

pub mod checkpoint;
mod conditioner;
pub mod ensemble;
mod objects;
mod policy;
mod spec;

pub use conditioner::{Conditioner, FrozenTimings, current_frame, pooled_patches};
pub use objects::{ForesightObjects, append_places, patch_place};
pub use policy::{Inference, Latency, LoadOptions, Policy, PolicyInput};
pub use spec::{ForesightSpec, MinMax, Normalization, ObservationSource, PolicySpec, Variant};

/// What can go wrong.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// Inputs or statistics of the wrong shape.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// The foresight model or its checkpoint.
    #[error(transparent)]
    Foresight(#[from] oflow_foresight::ForesightError),
    /// The factorizer.
    #[error(transparent)]
    Factorization(#[from] oflow_factorization::FactorizationError),
    /// Settings that do not fit together.
    #[error("invalid policy: {0}")]
    Config(String),
    /// An observation with a missing or malformed entry.
    #[error("observation key '{key}': {message}")]
    Input {
        /// The key (`image`, `state`, `instruction`).
        key: String,
        /// What was expected.
        message: String,
    },
    /// The policy produced a non-finite action.
    #[error("non-finite action: {0}")]
    NonFinite(String),
    /// The action expert.
    #[error(transparent)]
    ActionExpert(#[from] oflow_action_expert::ActionExpertError),
    /// The VL stand-in or GR00T's backbone.
    #[error(transparent)]
    Vl(#[from] oflow_vl::VlError),
    /// The encoder.
    #[error(transparent)]
    Encoder(#[from] oflow_encoder::EncoderError),
    /// A checkpoint lacks what the policy needs.
    #[error("{path}: {message}")]
    Checkpoint {
        /// The file.
        path: std::path::PathBuf,
        /// What is missing or wrong.
        message: String,
    },
}
