//! Encoding a dataset into a cache: one episode at a time, one batch of frames at a time.
//!
//! Memory holds one episode's compressed images and one batch of latents; shards are streamed
//! to disk. The cache is built in a staging folder and renamed into place only when complete,
//! so an interrupted or failed run leaves any earlier cache untouched.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;

use burn::tensor::{Device, Tensor};
use oflow_core::artifact::{StagedDir, write_atomic};
use oflow_data::{DatasetIdentity, Episode, LeRobotDataset, RgbImage};
use oflow_encoder::{ImageEncoder, RgbRef};

use crate::LatentError;
use crate::cache::{
    CACHE_KIND, CacheManifest, CachedEpisode, FORMAT_VERSION, LATENTS_TENSOR, MANIFEST_FILE,
};
use crate::shard::{LatentDtype, ShardWriter};

/// How to encode.
#[derive(Debug, Clone)]
pub struct EncodeOptions {
    /// Image feature key; `None` picks the dataset's only camera.
    pub camera: Option<String>,
    /// Storage precision.
    pub dtype: LatentDtype,
    /// Frames per encoder call.
    pub batch: usize,
    /// Replace an existing cache (only once the new one is complete).
    pub overwrite: bool,
}

impl Default for EncodeOptions {
    fn default() -> Self {
        Self {
            camera: None,
            dtype: LatentDtype::F16,
            batch: 16,
            overwrite: false,
        }
    }
}

/// Where an encoding run is, for progress bars.
#[derive(Debug, Clone, Copy)]
pub struct EncodeProgress {
    /// Episodes finished.
    pub episodes_done: usize,
    /// Episodes in the dataset.
    pub episodes: usize,
    /// Frames encoded.
    pub frames_done: usize,
    /// Frames in the dataset.
    pub frames: usize,
}

/// Pick the camera to encode: the one asked for, or the only one there is.
pub fn select_camera(
    dataset: &LeRobotDataset,
    requested: Option<&str>,
) -> Result<String, LatentError> {
    let keys = dataset.image_keys();
    match requested {
        Some(key) if keys.iter().any(|k| k == key) => Ok(key.to_string()),
        Some(key) => Err(LatentError::Input(format!(
            "{}: no image feature '{key}' (has: {})",
            dataset.root().display(),
            keys.join(", ")
        ))),
        None => match keys.as_slice() {
            [only] => Ok(only.clone()),
            [] => Err(LatentError::Input(format!(
                "{}: the dataset has no image features to encode",
                dataset.root().display()
            ))),
            _ => Err(LatentError::Input(format!(
                "{}: several cameras ({}): choose one with --camera",
                dataset.root().display(),
                keys.join(", ")
            ))),
        },
    }
}

struct ChannelMoments {
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
    count: u64,
}

impl ChannelMoments {
    fn new(dim: usize) -> Self {
        Self {
            sum: vec![0.0; dim],
            sum_sq: vec![0.0; dim],
            count: 0,
        }
    }

    fn add(&mut self, tokens: &[f32]) {
        let dim = self.sum.len();
        for token in tokens.chunks_exact(dim) {
            for (c, &v) in token.iter().enumerate() {
                let v = v as f64;
                self.sum[c] += v;
                self.sum_sq[c] += v * v;
            }
        }
        self.count += (tokens.len() / dim) as u64;
    }

    fn finish(&self) -> (Vec<f32>, Vec<f32>) {
        let n = self.count.max(1) as f64;
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std = self
            .sum_sq
            .iter()
            .zip(&mean)
            .map(|(sq, m)| (sq / n - m * m).max(0.0).sqrt() as f32)
            .collect();
        (mean.into_iter().map(|m| m as f32).collect(), std)
    }
}

/// Decode frames `frames` of camera `camera` and preprocess them for `encoder`:
/// `[frames.len(), 3, H, W]`. Errors name the episode, the frames and the camera.
pub fn frame_pixels(
    episode: &Episode,
    camera: &str,
    frames: Range<usize>,
    encoder: &ImageEncoder,
    device: &Device,
) -> Result<Tensor<4>, LatentError> {
    let images: Vec<RgbImage> = frames
        .clone()
        .map(|f| episode.image(camera, f))
        .collect::<Result<_, _>>()?;
    let refs: Vec<RgbRef<'_>> = images
        .iter()
        .map(|im| RgbRef {
            width: im.width,
            height: im.height,
            data: &im.rgb,
        })
        .collect();
    encoder.pixels(&refs, device).map_err(|e| {
        LatentError::Input(format!(
            "episode {}, frames {}..{} of '{camera}': {e}",
            episode.index, frames.start, frames.end
        ))
    })
}

/// Encode camera frames of every episode of `dataset` into a new cache folder `out`.
pub fn encode_dataset(
    dataset: &LeRobotDataset,
    encoder: &ImageEncoder,
    device: &Device,
    out: &Path,
    options: &EncodeOptions,
    mut on_progress: impl FnMut(EncodeProgress),
) -> Result<CacheManifest, LatentError> {
    if options.batch == 0 {
        return Err(LatentError::Input("batch must be at least 1".into()));
    }
    let camera = select_camera(dataset, options.camera.as_deref())?;
    if let (Ok(a), Ok(b)) = (out.canonicalize(), dataset.root().canonicalize())
        && (a == b || b.starts_with(&a))
    {
        return Err(LatentError::Input(format!(
            "{}: the cache would replace the dataset itself; choose another --out",
            out.display()
        )));
    }
    let staged = StagedDir::new(out, options.overwrite)?;
    let dataset_identity = DatasetIdentity::of(dataset)?;
    let identity = encoder.identity().clone();
    let digest = identity.digest();
    let shard_dir = staged.path().join("episodes");
    std::fs::create_dir_all(&shard_dir).map_err(|source| LatentError::Io {
        path: shard_dir.clone(),
        source,
    })?;

    let dim = encoder.dim();
    let mut grid: Option<[usize; 2]> = None;
    let mut moments = ChannelMoments::new(dim);
    let mut episodes = Vec::new();
    let mut progress = EncodeProgress {
        episodes_done: 0,
        episodes: dataset.num_episodes(),
        frames_done: 0,
        frames: dataset.num_frames(),
    };
    for position in 0..dataset.num_episodes() {
        let episode = dataset.read_episode(position)?;
        let file = format!("episodes/episode_{:06}.safetensors", episode.index);
        let path = staged.path().join(&file);
        let mut writer: Option<ShardWriter> = None;
        for start in (0..episode.length).step_by(options.batch) {
            let end = (start + options.batch).min(episode.length);
            let pixels = frame_pixels(&episode, &camera, start..end, encoder, device)?;
            let at_frames = |e: oflow_encoder::EncoderError| {
                LatentError::Input(format!(
                    "episode {}, frames {start}..{end} of '{camera}': {e}",
                    episode.index
                ))
            };
            let [_, _, h, w] = pixels.dims();
            let patch = encoder.patch_size();
            let this_grid = [h / patch, w / patch];
            match grid {
                None => grid = Some(this_grid),
                Some(g) if g != this_grid => {
                    return Err(LatentError::Input(format!(
                        "episode {}, frame {start}: '{camera}' gives a {}x{} patch grid, earlier frames gave {}x{}; every frame must have the same size",
                        episode.index, this_grid[0], this_grid[1], g[0], g[1]
                    )));
                }
                _ => {}
            }
            let tokens = encoder.patch_tokens(pixels).map_err(at_frames)?;
            let values: Vec<f32> = tokens
                .into_data()
                .try_to_vec()
                .map_err(|e| LatentError::Input(format!("reading latents: {e:?}")))?;
            moments.add(&values);
            let writer = match &mut writer {
                Some(w) => w,
                None => writer.insert(ShardWriter::create(
                    &path,
                    LATENTS_TENSOR,
                    &[episode.length, this_grid[0] * this_grid[1], dim],
                    options.dtype,
                    &BTreeMap::from([
                        ("oflow.kind".to_string(), "latents".to_string()),
                        ("oflow.episode".to_string(), episode.index.to_string()),
                        ("oflow.encoder_digest".to_string(), digest.clone()),
                        ("oflow.camera".to_string(), camera.clone()),
                    ]),
                )?),
            };
            writer.push(&values)?;
            progress.frames_done += end - start;
            on_progress(progress);
        }
        match writer {
            Some(w) => w.finish()?,
            None => {
                return Err(LatentError::Input(format!(
                    "episode {} has no frames",
                    episode.index
                )));
            }
        }
        episodes.push(CachedEpisode {
            index: episode.index,
            length: episode.length,
            file,
        });
        progress.episodes_done += 1;
        on_progress(progress);
    }
    let (channel_mean, channel_std) = moments.finish();
    let manifest = CacheManifest {
        kind: CACHE_KIND.into(),
        format_version: FORMAT_VERSION,
        encoder: identity,
        encoder_digest: digest,
        dataset: dataset_identity,
        camera,
        grid: grid.unwrap_or([0, 0]),
        dim,
        dtype: options.dtype,
        frames: progress.frames_done,
        channel_mean,
        channel_std,
        episodes,
    };
    let text = serde_json::to_string_pretty(&manifest).expect("manifest serializes");
    write_atomic(&staged.path().join(MANIFEST_FILE), text.as_bytes())?;
    staged.commit()?;
    Ok(manifest)
}
