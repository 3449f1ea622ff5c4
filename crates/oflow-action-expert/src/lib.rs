//! The action expert of OFlow: GR00T-N1.5's flow-matching action head, plus OFlow's
//! zero-initialized object cross-attention.
//!
//! [`ActionHead`] maps noisy action chunks, a time bucket, the robot state, vision-language
//! tokens and an embodiment id to a velocity ([`ActionHead::velocity`]), and samples chunks
//! with GR00T's 4-step Euler loop ([`ActionHead::sample`]). The layers mirror the GR00T
//! checkpoint so [`load::load_gr00t`] reads published weights through a short remap table;
//! `tests/parity.rs` pins the numerics to LeRobot's PyTorch implementation
//! (`tests/fixtures/gr00t`). With an [`ObjectBranchConfig`] every cross-attention block also
//! attends to object tokens (`out = to_out(softmax(Q K_ψᵀ) V_ψ + softmax(Q K_Sᵀ) V_S)`); its
//! value projection starts at zero, so the branch changes nothing until it is trained.
//!
//! What it does not do: run a vision-language backbone, normalize actions or states, sample
//! training times, or train; the trainer and the policy crates do.
//!
//! # Example
//!
//! ```
//! use burn::tensor::{Device, Distribution, Int, Tensor};
//! use oflow_action_expert::ActionHeadConfig;
//!
//! let device = Device::flex();
//! let config = ActionHeadConfig {
//!     action_dim: 4, action_horizon: 16, max_state_dim: 6, hidden_size: 16,
//!     input_embedding_dim: 16, backbone_embedding_dim: 12, max_num_embodiments: 2,
//!     num_target_vision_tokens: 2, max_seq_len: 16, dit_layers: 2, dit_heads: 2,
//!     dit_head_dim: 8, vl_layers: 1, vl_heads: 2, vl_head_dim: 6,
//!     ..ActionHeadConfig::gr00t_n15()
//! };
//! let head = config.init(0, &device).unwrap();
//! let vl = Tensor::<3>::random([1, 5, 12], Distribution::Normal(0.0, 1.0), &device);
//! let state = Tensor::<3>::zeros([1, 1, 6], &device);
//! let ids = Tensor::<1, Int>::from_ints([1], &device);
//! let cond = head.condition(vl, None, state, ids, None).unwrap();
//! let noise = Tensor::<3>::random([1, 16, 4], Distribution::Normal(0.0, 1.0), &device);
//! let actions = head.sample(noise, &cond).unwrap();
//! assert_eq!(actions.dims(), [1, 16, 4]);
//! ```

use std::path::PathBuf;

pub mod head;
pub mod layers;
pub mod load;

pub use head::{
    ActionHead, ActionHeadConfig, Conditioning, OBJECT_BRANCH_KEY_PARTS, ObjectBranchConfig,
    ObjectTokens, is_object_branch_key,
};

/// What can go wrong.
#[derive(Debug, thiserror::Error)]
pub enum ActionExpertError {
    /// Sizes that do not fit together.
    #[error("invalid action-head config: {0}")]
    Config(String),
    /// Inputs of the wrong shape.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// A weights file that does not fit the config.
    #[error("{path}: {message}")]
    Weights {
        /// The file.
        path: PathBuf,
        /// Every mismatch, named.
        message: String,
    },
    /// A file could not be read.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}
