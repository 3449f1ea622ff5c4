//! Stage-I training windows from a latent cache: tubes of F frames at a fixed stride,
//! standardized per channel with the cache's statistics.

use burn::tensor::{Device, Tensor, TensorData};
use oflow_latents::{LatentCache, LatentError};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::TrainError;

/// Smallest standard deviation used for standardization (constant channels stay finite).
pub const MIN_STD: f32 = 1e-6;

/// Standardize raw latents in place (`[.., C]` row-major): `(x − mean) / max(std, MIN_STD)`.
pub fn standardize(values: &mut [f32], mean: &[f32], std: &[f32]) {
    for token in values.chunks_exact_mut(mean.len()) {
        for ((v, m), s) in token.iter_mut().zip(mean).zip(std) {
            *v = (*v - m) / s.max(MIN_STD);
        }
    }
}

/// Samples tubes `[B, F, L, C]` from a cache.
#[derive(Debug, Clone)]
pub struct TubeSampler {
    cache: LatentCache,
    /// `(episode index, first frame)` of every valid tube.
    starts: Vec<(usize, usize)>,
    frames: usize,
    stride: usize,
    mean: Vec<f32>,
    std: Vec<f32>,
}

impl TubeSampler {
    /// All tubes of `frames` frames spaced `stride` apart within the cache's episodes (or
    /// within `episodes` only, by dataset index).
    pub fn new(
        cache: LatentCache,
        frames: usize,
        stride: usize,
        episodes: Option<&[usize]>,
    ) -> Result<Self, TrainError> {
        if frames == 0 || stride == 0 {
            return Err(TrainError::Config(format!(
                "tube_frames ({frames}) and stride ({stride}) must be positive"
            )));
        }
        let span = (frames - 1) * stride + 1;
        let m = cache.manifest();
        let chosen: Vec<_> = m
            .episodes
            .iter()
            .filter(|e| episodes.is_none_or(|list| list.contains(&e.index)))
            .collect();
        let mut starts = Vec::new();
        let mut usable = 0;
        for e in &chosen {
            if e.length >= span {
                usable += 1;
                starts.extend((0..=e.length - span).map(|s| (e.index, s)));
            }
        }
        if starts.is_empty() {
            let longest = chosen.iter().map(|e| e.length).max().unwrap_or(0);
            return Err(TrainError::Data(format!(
                "{}: no episode is long enough for a tube of {frames} frames at stride {stride} ({span} frames); {usable} of {} episodes are usable, the longest has {longest} frames: lower tube_frames or stride, or record longer episodes",
                cache.root().display(),
                chosen.len()
            )));
        }
        Ok(Self {
            mean: m.channel_mean.clone(),
            std: m.channel_std.iter().map(|s| s.max(MIN_STD)).collect(),
            cache,
            starts,
            frames,
            stride,
        })
    }

    /// Number of distinct tubes.
    pub fn len(&self) -> usize {
        self.starts.len()
    }

    /// Whether there are none (never true after `new`).
    pub fn is_empty(&self) -> bool {
        self.starts.is_empty()
    }

    /// Per-channel mean and standard deviation used for standardization.
    pub fn normalization(&self) -> (Vec<f32>, Vec<f32>) {
        (self.mean.clone(), self.std.clone())
    }

    /// One standardized tube starting at `(episode, first)`: `[F, L·C]` values.
    pub fn tube(&self, episode: usize, first: usize) -> Result<Vec<f32>, LatentError> {
        let frames: Vec<usize> = (0..self.frames).map(|k| first + k * self.stride).collect();
        let mut values = self.cache.episode(episode)?.frames(&frames)?;
        standardize(&mut values, &self.mean, &self.std);
        Ok(values)
    }

    /// `batch` tubes drawn uniformly (with replacement) by `rng`: `[B, F, L, C]`.
    pub fn batch(
        &self,
        rng: &mut ChaCha8Rng,
        batch: usize,
        device: &Device,
    ) -> Result<Tensor<4>, TrainError> {
        let m = self.cache.manifest();
        let (l, c) = (m.tokens_per_frame(), m.dim);
        let mut data = Vec::with_capacity(batch * self.frames * l * c);
        for _ in 0..batch {
            let (episode, first) = self.starts[rng.random_range(0..self.starts.len())];
            data.extend(self.tube(episode, first)?);
        }
        Ok(Tensor::from_data(
            TensorData::new(data, [batch, self.frames, l, c]),
            device,
        ))
    }
}
