//! DINOv2 image encoders in burn, numerically equal to Hugging Face transformers'
//! `Dinov2WithRegistersModel` and `Dinov2Model`, loading their checkpoints from local files,
//! plus the `BitImageProcessor` preprocessing those checkpoints expect.
//!
//! Also: the training-free fallback encoder ([`PixelPatchEncoder`], for the embedded demo when
//! no DINOv2 weights exist), encoder selection from a TOML `[encoder]` table ([`EncoderSpec`])
//! and the identity recorded with latents ([`EncoderIdentity`]).
//!
//! What it does not do: download weights, cache latents, or know about datasets (the latent
//! cache is `oflow-latents`).
//!
//! # Example
//!
//! ```
//! use burn::tensor::{Device, Distribution, Tensor};
//! use oflow_encoder::Dinov2Config;
//!
//! let config = Dinov2Config::from_hf_json(
//!     r#"{"model_type": "dinov2_with_registers", "hidden_size": 32, "num_hidden_layers": 1,
//!         "num_attention_heads": 4, "mlp_ratio": 2, "image_size": 56, "patch_size": 14}"#,
//! )
//! .unwrap();
//! let device = Device::flex();
//! let model = config.init(&device);
//! // A non-square input: the 4×4 trained grid of position embeddings is resized to 3×5.
//! let pixels = Tensor::<4>::random([1, 3, 42, 70], Distribution::Normal(0.0, 1.0), &device);
//! let hidden = model.forward(pixels).unwrap();
//! assert_eq!(hidden.dims(), [1, 1 + 4 + 15, 32]);
//! assert_eq!(model.patch_tokens(hidden).dims(), [1, 15, 32]);
//! ```

mod dinov2;
mod encoder;
pub mod interpolate;
mod load;
mod pixel_patch;
pub mod preprocess;

use std::path::PathBuf;

pub use dinov2::{Dinov2, Dinov2Config};
pub use encoder::{EncoderIdentity, EncoderSpec, ImageEncoder};
pub use load::{hf_safetensors, load_hf_dir, load_weights, read_config, save_hf_dir};
pub use pixel_patch::{PixelPatchConfig, PixelPatchEncoder};
pub use preprocess::{PreprocessConfig, RgbRef};

/// Encoder errors; each names the file or value at fault.
#[derive(Debug, thiserror::Error)]
pub enum EncoderError {
    /// A config value is missing, malformed or unsupported.
    #[error("{0}")]
    Config(String),
    /// An error inside a specific file.
    #[error("{path}: {source}")]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong in it.
        source: Box<EncoderError>,
    },
    /// A file could not be read.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        message: String,
    },
    /// Checkpoint tensors do not match the architecture.
    #[error("{path}: {message}")]
    Weights {
        /// The checkpoint.
        path: PathBuf,
        /// Every offending tensor, by name.
        message: String,
    },
    /// The input image size is not a multiple of the patch size.
    #[error(
        "input of {height}x{width} pixels: both sides must be non-zero multiples of the patch size {patch}"
    )]
    InputSize {
        /// Input height.
        height: usize,
        /// Input width.
        width: usize,
        /// Patch side.
        patch: usize,
    },
}
