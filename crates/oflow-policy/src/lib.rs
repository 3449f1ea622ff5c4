//! The OFlow policy's joints between models. [`ForesightObjects`] turns the current frame's
//! latents into the action expert's object tokens: standardize with the foresight
//! checkpoint's statistics, roll out M frames, de-normalize back to the raw latent space (the
//! paper clusters raw DINOv2 features), and factorize every predicted frame into its
//! hierarchical prototypes; [`ForesightObjects::current`] gives the `no-foresight` ablation's
//! tokens (prototypes of the current frame).
//!
//! What it does not do (yet): load a whole `policy.safetensors`, run the encoder or the VL
//! stand-in, or normalize actions; those arrive with the policy checkpoint.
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

mod objects;

pub use objects::ForesightObjects;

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
    /// A checkpoint lacks what the policy needs.
    #[error("{path}: {message}")]
    Checkpoint {
        /// The file.
        path: std::path::PathBuf,
        /// What is missing or wrong.
        message: String,
    },
}
