//! Vision-language tokens ψ for the action expert, from a frozen backbone.
//!
//! OFlow (like GR00T) conditions its action head on features of a frozen vision-language
//! model (Eagle 2.5 in the paper). This crate offers the two interfaces the rest of the
//! project needs:
//!
//! - [`StandIn`], the embedded default when no VL backbone is available: the current frame's
//!   image-encoder patch tokens average-pooled to a `pool × pool` grid and projected to the
//!   backbone width by a frozen seeded projection, followed by one token per instruction word
//!   from a frozen hashed embedding table. It is **not** a language model: it tells
//!   instructions apart by their words only, so results on language perturbations measure
//!   this stand-in, not Eagle.
//! - [`Precomputed`], tokens computed elsewhere (e.g. by Eagle 2.5 in Python) and stored as
//!   safetensors: `vl_tokens` `[N, T, V]` (f32) and `vl_mask` `[N, T]` (u8, 1 = real token),
//!   one row per dataset frame.
//!
//! - [`siglip`], the first part of Eagle 2.5 in-process: SigLIP's vision tower as in
//!   transformers (`SiglipVisionModel`), loaded from a `SiglipVisionModel`, Eagle or GR00T
//!   N1.5 checkpoint by its published key names, equal to transformers to 1e-5.
//! - [`qwen3`], Eagle's language model: transformers' `Qwen3Model` (GQA, q/k RMSNorm,
//!   rotary embeddings, SwiGLU), keeping GR00T's first layers, equal to transformers to 1e-5.
//! - [`eagle`], the two joined as GR00T N1.5's backbone computes `backbone_features`: the
//!   connector, image tokens spliced in at `<IMG_CONTEXT>`, and GR00T's `eagle_linear`,
//!   loaded from a GR00T checkpoint file by its key names.
//! - [`tokenizer`], Qwen2's byte-level BPE as Eagle tokenizes, equal to transformers'
//!   `Qwen2Tokenizer`.
//! - [`processor`], Eagle's processor as LeRobot's GR00T pipeline runs it: the chat prompt
//!   with its image placeholders, left-padded token ids and normalized pixel values.
//!
//! - [`groot`], the backbone as a policy reads it: camera images and instructions in, ψ out,
//!   from two folders pinned by the SHA-256 of every file the features depend on.
//!
//! All are frozen: nothing here has trainable parameters. What it does not do: cache tokens
//! per dataset (callers do).
//!
//! # Example
//!
//! ```
//! use burn::tensor::{Device, Distribution, Tensor};
//! use oflow_vl::{StandIn, StandInConfig};
//!
//! let device = Device::flex();
//! let config = StandInConfig { width: 32, encoder_dim: 8, max_words: 4, ..Default::default() };
//! let vl = StandIn::new(config, &device);
//! // Two frames of 8×8 patch tokens of width 8.
//! let patches = Tensor::<3>::random([2, 64, 8], Distribution::Normal(0.0, 1.0), &device);
//! let out = vl.encode(patches, [8, 8], &["pick the red block", "push it"]).unwrap();
//! // 4×4 pooled image tokens + up to `max_words` word tokens.
//! assert_eq!(out.tokens.dims(), [2, 16 + 4, 32]);
//! assert_eq!(out.mask.dims(), [2, 20]);
//! ```

pub mod eagle;
pub mod groot;
mod precomputed;
pub mod processor;
pub mod qwen3;
pub mod siglip;
mod stand_in;
pub mod tokenizer;
pub mod weights;

pub use eagle::{EagleBackbone, EagleConfig, load_eagle, load_groot_backbone};
pub use groot::{GrootBackbone, GrootBackboneSpec, RgbImage};
pub use precomputed::Precomputed;
pub use processor::{EagleInputs, EagleProcessor};
pub use qwen3::{Qwen3Config, Qwen3Model, load_qwen3};
pub use siglip::{SiglipVisionConfig, SiglipVisionTransformer, load_siglip_vision};
pub use stand_in::{StandIn, StandInConfig, VlTokens, words};
pub use tokenizer::Qwen2Tokenizer;

use std::path::PathBuf;

/// What can go wrong.
#[derive(Debug, thiserror::Error)]
pub enum VlError {
    /// Inputs of the wrong shape.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// A model configuration this crate cannot build (the field and why).
    #[error("config: {0}")]
    Config(String),
    /// A token file that is missing, unreadable or malformed.
    #[error("{path}: {message}")]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
}
