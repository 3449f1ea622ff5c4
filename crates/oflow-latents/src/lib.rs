//! The latent cache: encoder patch latents of every frame of a LeRobot dataset, computed once
//! so that stage I and stage II train on latents and never decode or encode images.
//!
//! A cache is a folder with `manifest.json` and one safetensors shard per episode holding
//! `latents` `[T, N, C]` in f16 or f32. The manifest records the encoder identity (kind,
//! config, weights SHA-256, preprocessing), the dataset identity (a content hash), the camera,
//! the patch grid and per-channel mean/std over all tokens. [`LatentCache::check_encoder`] and
//! [`LatentCache::check_dataset`] refuse a cache made by another encoder or from other data,
//! naming both sides. Writing streams one batch at a time and reading seeks to the frames
//! asked for, so datasets larger than memory are fine.
//!
//! What it does not do: normalize latents for a model (consumers use the recorded stats),
//! sample training windows, or choose an encoder (that is the config's `[encoder]` table).
//!
//! # Example
//!
//! ```
//! use burn::tensor::Device;
//! use oflow_data::{CameraSpec, DatasetSpec, DatasetWriter, FrameRecord, LeRobotDataset};
//! use oflow_encoder::{EncoderSpec, ImageEncoder, PixelPatchConfig};
//! use oflow_latents::{EncodeOptions, LatentCache, encode_dataset};
//!
//! let dir = tempfile::tempdir().unwrap();
//! let spec = DatasetSpec {
//!     fps: 10,
//!     robot_type: "example".into(),
//!     cameras: vec![CameraSpec { name: "top".into(), height: 28, width: 28 }],
//!     state_names: vec!["x".into()],
//!     action_names: vec!["dx".into()],
//!     environment_state_names: vec![],
//! };
//! let mut writer = DatasetWriter::create(&dir.path().join("data"), spec, false).unwrap();
//! let frames: Vec<FrameRecord> = (0..5)
//!     .map(|f| FrameRecord { images: vec![vec![40 * f as u8; 28 * 28 * 3]], state: vec![0.0], action: vec![0.0], environment_state: vec![] })
//!     .collect();
//! writer.add_episode("reach", &frames).unwrap();
//! writer.finish().unwrap();
//!
//! let device = Device::flex();
//! let dataset = LeRobotDataset::open(&dir.path().join("data")).unwrap();
//! let encoder = ImageEncoder::from_spec(
//!     &EncoderSpec::PixelPatch(PixelPatchConfig { patch: 14, dim: 8, seed: 0, position_dim: 0, position_scale: 1.0, cells: 0 }),
//!     &device,
//! )
//! .unwrap();
//! let out = dir.path().join("cache");
//! encode_dataset(&dataset, &encoder, &device, &out, &EncodeOptions::default(), |_| {}).unwrap();
//!
//! let cache = LatentCache::open(&out).unwrap();
//! cache.check_encoder(encoder.identity()).unwrap();
//! assert_eq!(cache.manifest().grid, [2, 2]);
//! let mut episode = cache.episode(0).unwrap();
//! assert_eq!(episode.frame(4).unwrap().len(), 4 * 8);
//! ```

mod build;
mod cache;
mod shard;

use std::path::PathBuf;

pub use build::{EncodeOptions, EncodeProgress, encode_dataset, frame_pixels, select_camera};
pub use cache::{
    CACHE_KIND, CacheManifest, CachedEpisode, EpisodeLatents, FORMAT_VERSION, LATENTS_TENSOR,
    LatentCache, MANIFEST_FILE,
};
pub use shard::{LatentDtype, ShardReader, ShardWriter};

/// Latent cache errors; each names the cache, file or value at fault.
#[derive(Debug, thiserror::Error)]
pub enum LatentError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The manifest is missing, malformed or of another version.
    #[error("{path}: {message}")]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A shard is truncated, malformed or disagrees with the manifest.
    #[error("{path}: {message}")]
    Shard {
        /// The shard file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The cache was made by another encoder.
    #[error(
        "latent cache {cache} was encoded by {cached}, but the config's encoder is {expected}: re-run `oflow encode-dataset` with this encoder, or point the config at the matching cache"
    )]
    EncoderMismatch {
        /// The cache folder.
        cache: PathBuf,
        /// The encoder recorded in the cache.
        cached: String,
        /// The encoder asked for.
        expected: String,
    },
    /// The cache was made from another dataset (or the dataset changed since).
    #[error(
        "latent cache {cache} was made from {cached}, but the dataset given is {expected}: re-run `oflow encode-dataset` on this dataset"
    )]
    DatasetMismatch {
        /// The cache folder.
        cache: PathBuf,
        /// The dataset recorded in the cache.
        cached: String,
        /// The dataset given.
        expected: String,
    },
    /// Bad request or input data.
    #[error("{0}")]
    Input(String),
    /// Reading the dataset failed.
    #[error(transparent)]
    Data(#[from] oflow_data::DataError),
    /// Building the encoder failed.
    #[error(transparent)]
    Encoder(#[from] oflow_encoder::EncoderError),
    /// Writing the cache failed.
    #[error(transparent)]
    Artifact(#[from] oflow_core::artifact::ArtifactError),
}
