//! The cache folder: its manifest, and reading latents back with identity checks.
//!
//! ```text
//! CACHE/manifest.json                      CacheManifest (identities, grid, stats, episodes)
//! CACHE/episodes/episode_000000.safetensors  tensor `latents` [T, N, C] (f16 or f32)
//! ```

use std::path::{Path, PathBuf};

use oflow_data::DatasetIdentity;
use oflow_encoder::EncoderIdentity;
use serde::{Deserialize, Serialize};

use crate::LatentError;
use crate::shard::{LatentDtype, ShardReader};

/// Manifest file name inside a cache folder.
pub const MANIFEST_FILE: &str = "manifest.json";
/// Tensor name inside every shard.
pub const LATENTS_TENSOR: &str = "latents";
/// `kind` written in every manifest.
pub const CACHE_KIND: &str = "oflow.latent-cache";
/// Manifest layout version this crate reads and writes.
pub const FORMAT_VERSION: u32 = 1;

/// One cached episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CachedEpisode {
    /// Episode index in the dataset.
    pub index: usize,
    /// Frame count.
    pub length: usize,
    /// Shard path relative to the cache folder.
    pub file: String,
}

/// Everything a cache records about how it was made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheManifest {
    /// Always [`CACHE_KIND`].
    pub kind: String,
    /// Always [`FORMAT_VERSION`] for caches this version reads.
    pub format_version: u32,
    /// The encoder that produced the latents.
    pub encoder: EncoderIdentity,
    /// `encoder.digest()`, the value compared on read.
    pub encoder_digest: String,
    /// The dataset the frames came from.
    pub dataset: DatasetIdentity,
    /// Image feature key that was encoded (one camera per cache).
    pub camera: String,
    /// Patch grid `[rows, cols]`; tokens are row-major over it.
    pub grid: [usize; 2],
    /// Feature width C.
    pub dim: usize,
    /// Storage precision.
    pub dtype: LatentDtype,
    /// Total frames.
    pub frames: usize,
    /// Per-channel mean over every cached token (f64-accumulated).
    pub channel_mean: Vec<f32>,
    /// Per-channel standard deviation over every cached token (population).
    pub channel_std: Vec<f32>,
    /// The episodes, in dataset order.
    pub episodes: Vec<CachedEpisode>,
}

impl CacheManifest {
    /// Tokens per frame (`grid[0] * grid[1]`).
    pub fn tokens_per_frame(&self) -> usize {
        self.grid[0] * self.grid[1]
    }
}

/// An opened cache. Latents are read on demand; only the manifest is held in memory.
#[derive(Debug, Clone)]
pub struct LatentCache {
    root: PathBuf,
    manifest: CacheManifest,
}

fn describe_encoder(identity: &EncoderIdentity, digest: &str) -> String {
    format!(
        "{} '{}' (identity {})",
        identity.kind,
        identity.label,
        &digest[..digest.len().min(12)]
    )
}

impl LatentCache {
    /// Open a cache folder and check its manifest.
    pub fn open(root: &Path) -> Result<Self, LatentError> {
        let path = root.join(MANIFEST_FILE);
        let manifest_err = |message: String| LatentError::Manifest {
            path: path.clone(),
            message,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                manifest_err(format!(
                    "not found: is {} a latent cache? (create one with `oflow encode-dataset`)",
                    root.display()
                ))
            } else {
                manifest_err(e.to_string())
            }
        })?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| manifest_err(format!("invalid JSON: {e}")))?;
        let kind = value.get("kind").and_then(|k| k.as_str()).unwrap_or("");
        if kind != CACHE_KIND {
            return Err(manifest_err(format!(
                "kind is '{kind}', expected '{CACHE_KIND}'"
            )));
        }
        let version = value.get("format_version").and_then(|v| v.as_u64());
        if version != Some(FORMAT_VERSION as u64) {
            return Err(manifest_err(format!(
                "format_version {version:?}: this build reads version {FORMAT_VERSION}; re-create the cache"
            )));
        }
        let manifest: CacheManifest =
            oflow_core::config::from_json_value(value).map_err(manifest_err)?;
        if manifest.channel_mean.len() != manifest.dim || manifest.channel_std.len() != manifest.dim
        {
            return Err(manifest_err(format!(
                "channel statistics have {}/{} entries, expected dim = {}",
                manifest.channel_mean.len(),
                manifest.channel_std.len(),
                manifest.dim
            )));
        }
        let digest = manifest.encoder.digest();
        if digest != manifest.encoder_digest {
            return Err(manifest_err(format!(
                "encoder_digest {} does not match the recorded encoder ({digest}): edited by hand?",
                manifest.encoder_digest
            )));
        }
        Ok(Self {
            root: root.to_path_buf(),
            manifest,
        })
    }

    /// The cache folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The manifest.
    pub fn manifest(&self) -> &CacheManifest {
        &self.manifest
    }

    /// Refuse the cache unless `expected` is the encoder that made it.
    pub fn check_encoder(&self, expected: &EncoderIdentity) -> Result<(), LatentError> {
        let digest = expected.digest();
        if digest == self.manifest.encoder_digest {
            return Ok(());
        }
        Err(LatentError::EncoderMismatch {
            cache: self.root.clone(),
            cached: describe_encoder(&self.manifest.encoder, &self.manifest.encoder_digest),
            expected: describe_encoder(expected, &digest),
        })
    }

    /// Refuse the cache unless it was made from `expected`'s contents.
    pub fn check_dataset(&self, expected: &DatasetIdentity) -> Result<(), LatentError> {
        if self.manifest.dataset.same_contents(expected) {
            return Ok(());
        }
        Err(LatentError::DatasetMismatch {
            cache: self.root.clone(),
            cached: self.manifest.dataset.to_string(),
            expected: expected.to_string(),
        })
    }

    /// Open the latents of the episode with dataset index `index`.
    pub fn episode(&self, index: usize) -> Result<EpisodeLatents, LatentError> {
        let entry = self
            .manifest
            .episodes
            .iter()
            .find(|e| e.index == index)
            .ok_or_else(|| LatentError::Manifest {
                path: self.root.join(MANIFEST_FILE),
                message: format!(
                    "no episode {index} (the cache holds {} episodes)",
                    self.manifest.episodes.len()
                ),
            })?;
        let path = self.root.join(&entry.file);
        let reader = ShardReader::open(&path, LATENTS_TENSOR)?;
        let expected = [
            entry.length,
            self.manifest.tokens_per_frame(),
            self.manifest.dim,
        ];
        if reader.shape() != expected || reader.dtype() != self.manifest.dtype {
            return Err(LatentError::Shard {
                path,
                message: format!(
                    "tensor '{LATENTS_TENSOR}' is {:?} {:?}, the manifest expects {:?} {:?}",
                    reader.dtype(),
                    reader.shape(),
                    self.manifest.dtype,
                    expected
                ),
            });
        }
        Ok(EpisodeLatents {
            index,
            reader,
            length: entry.length,
        })
    }
}

/// Latents of one episode, read a frame at a time.
#[derive(Debug)]
pub struct EpisodeLatents {
    index: usize,
    length: usize,
    reader: ShardReader,
}

impl EpisodeLatents {
    /// Dataset index of the episode.
    pub fn index(&self) -> usize {
        self.index
    }

    /// Frame count.
    pub fn len(&self) -> usize {
        self.length
    }

    /// Whether the episode has no frames.
    pub fn is_empty(&self) -> bool {
        self.length == 0
    }

    /// Values per frame (`N * C`).
    pub fn frame_len(&self) -> usize {
        self.reader.row_len()
    }

    /// One frame's tokens, `[N, C]` row-major, as f32.
    pub fn frame(&mut self, frame: usize) -> Result<Vec<f32>, LatentError> {
        let mut out = Vec::with_capacity(self.frame_len());
        self.reader.read_rows(frame, 1, &mut out)?;
        Ok(out)
    }

    /// Several frames concatenated, `[frames.len(), N, C]` row-major.
    pub fn frames(&mut self, frames: &[usize]) -> Result<Vec<f32>, LatentError> {
        let mut out = Vec::with_capacity(frames.len() * self.frame_len());
        for &f in frames {
            self.reader.read_rows(f, 1, &mut out)?;
        }
        Ok(out)
    }
}
