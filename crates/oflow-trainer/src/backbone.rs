//! ψ of every training frame from GR00T N1.5's backbone, computed once before stage II (the
//! backbone is frozen, so a frame's features never change) and read per batch.
//!
//! The features go through [`oflow_vl::GrootBackbone::encode`], the call a policy makes at
//! inference, one camera image and its instruction per frame. Rows are left padded to the
//! longest prompt of the dataset, with their attention mask, as a batch of prompts is.
//!
//! The table is kept beside the latent cache as `backbone-KEY.safetensors` in
//! [`oflow_vl::Precomputed`]'s layout (rows by global frame index), `KEY` naming the backbone's
//! files, the dataset and the camera, so a second run or a resume reads it instead of
//! recomputing (about 10 s a frame on one CPU core). It is held in memory while training:
//! frames × T × width f32, about 2.4 MB a frame at N1.5's sizes (some 300 tokens of 2048).
//! What it does not do: read more than the latent cache's camera.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use burn::tensor::Device;
use oflow_data::LeRobotDataset;
use oflow_vl::{GrootBackbone, GrootBackboneSpec, Precomputed, RgbImage, VlTokens};

use crate::TrainError;
use crate::stage2::{PolicyData, data_err};

/// Frames per backbone call while computing the table.
const BATCH: usize = 8;

/// Hash the two folders of `folders` (made absolute, so that the policy names them from
/// anywhere) and load the backbone from them.
pub fn load_backbone(
    folders: &GrootBackboneSpec,
    device: &Device,
) -> Result<Arc<GrootBackbone>, TrainError> {
    let absolute = |dir: &Path, field: &str| {
        std::fs::canonicalize(dir).map_err(|e| {
            TrainError::Config(format!(
                "[policy] backbone.{field} = {}: {e} (expected a folder)",
                dir.display()
            ))
        })
    };
    let spec = GrootBackboneSpec::of(
        &absolute(&folders.checkpoint, "checkpoint")?,
        &absolute(&folders.eagle, "eagle")?,
    )?;
    Ok(Arc::new(GrootBackbone::load(&spec, device)?))
}

/// The metadata key of a feature table's identity.
const KEY: &str = "oflow.backbone_features.key";

/// The backbone's features of every training sample, in [`PolicyData`]'s sample order (the
/// dataset's global frame order).
#[derive(Debug, Clone)]
pub struct BackboneFeatures {
    digest: String,
    table: Precomputed,
    reused: bool,
}

impl BackboneFeatures {
    /// Where the table of `backbone` on `data` is kept, and its identity: the backbone's
    /// [`GrootBackboneSpec::digest`], the dataset's SHA-256 and the camera.
    pub fn location(data: &PolicyData, backbone: &GrootBackbone) -> (PathBuf, String) {
        let manifest = data.cache().manifest();
        let key = oflow_core::artifact::sha256_bytes(
            format!(
                "{}\n{}\n{}",
                backbone.spec().digest(),
                manifest.dataset.sha256,
                manifest.camera
            )
            .as_bytes(),
        );
        let path = data
            .cache()
            .root()
            .join(format!("backbone-{}.safetensors", &key[..16]));
        (path, key)
    }

    /// The features of every sample of `data`: read from the table beside the latent cache
    /// when one was written for this backbone, dataset and camera, else computed (one
    /// backbone call per batch of frames) and written there. A table that is unreadable or
    /// belongs to something else is an error naming it (delete it to recompute).
    pub fn load_or_compute(
        dataset: &LeRobotDataset,
        data: &PolicyData,
        backbone: &GrootBackbone,
        device: &Device,
        progress: impl FnMut(usize, usize),
    ) -> Result<Self, TrainError> {
        let (path, key) = Self::location(data, backbone);
        if !path.exists() {
            let features = Self::compute(dataset, data, backbone, device, progress)?;
            let mut metadata = HashMap::from([(KEY.to_string(), key)]);
            metadata.insert(
                "oflow.backbone_features.backbone".into(),
                backbone.spec().digest(),
            );
            let table = Precomputed::new(
                &path,
                features.shape,
                features.tokens,
                features.mask,
                metadata,
            )?;
            table.save()?;
            return Ok(Self {
                digest: backbone.spec().digest(),
                table,
                reused: false,
            });
        }
        let stale = |why: String| {
            TrainError::Data(format!(
                "{}: {why}; it is a cache of GR00T backbone features: delete it to recompute",
                path.display()
            ))
        };
        let table = Precomputed::open(&path).map_err(|e| stale(e.to_string()))?;
        let found = table.metadata().get(KEY).cloned().unwrap_or_default();
        if found != key {
            return Err(stale(format!(
                "holds features keyed {found:?}, this backbone, dataset and camera are {key}"
            )));
        }
        let [n, _, v] = table.shape();
        if n != data.len() || v != backbone.width() {
            return Err(stale(format!(
                "holds {n} frames of {v}-wide features, expected {} of {}",
                data.len(),
                backbone.width()
            )));
        }
        Ok(Self {
            digest: backbone.spec().digest(),
            table,
            reused: true,
        })
    }

    /// Run `backbone` on every sample of `data`: the frame of the latent cache's camera in
    /// `dataset` (the one `data` was read from) with the sample's instruction. `progress`
    /// gets (frames done, frames).
    fn compute(
        dataset: &LeRobotDataset,
        data: &PolicyData,
        backbone: &GrootBackbone,
        device: &Device,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<Table, TrainError> {
        let camera = data.cache().manifest().camera.clone();
        let width = backbone.width();
        let mut lengths = Vec::with_capacity(data.instructions.len());
        for text in &data.instructions {
            lengths.push(backbone.prompt_len(text, 1)?);
        }
        let t = lengths.iter().copied().max().unwrap_or(0);
        let n = data.len();
        let mut tokens = vec![0.0f32; n * t * width];
        let mut mask = vec![false; n * t];
        let mut done = 0;
        for (position, meta) in dataset.episodes().iter().enumerate() {
            let episode = dataset.read_episode(position).map_err(data_err)?;
            let first = done;
            while done < n && data.samples[done].episode == meta.index {
                let end = (done + BATCH).min(n);
                let end = (done..end)
                    .find(|&i| data.samples[i].episode != meta.index)
                    .unwrap_or(end);
                let mut images = Vec::with_capacity(end - done);
                for sample in &data.samples[done..end] {
                    images.push(episode.image(&camera, sample.frame).map_err(data_err)?);
                }
                let views: Vec<RgbImage<'_>> = images
                    .iter()
                    .map(|image| RgbImage {
                        rgb: &image.rgb,
                        height: image.height as usize,
                        width: image.width as usize,
                    })
                    .collect();
                let observations: Vec<(&[RgbImage<'_>], &str)> = views
                    .iter()
                    .zip(&data.samples[done..end])
                    .map(|(view, sample)| {
                        (
                            std::slice::from_ref(view),
                            data.instructions[sample.instruction].as_str(),
                        )
                    })
                    .collect();
                let out = backbone.encode(&observations, device)?;
                let [b, tb, _] = out.tokens.dims();
                let rows: Vec<f32> =
                    out.tokens.into_data().try_to_vec().map_err(|e| {
                        TrainError::Config(format!("reading backbone features: {e:?}"))
                    })?;
                let real: Vec<bool> = out
                    .mask
                    .into_data()
                    .try_to_vec()
                    .map_err(|e| TrainError::Config(format!("reading backbone mask: {e:?}")))?;
                // Left padding: the batch's rows end where the table's rows end.
                let pad = t - tb;
                for k in 0..b {
                    let row = done + k;
                    let to = (row * t + pad) * width;
                    tokens[to..to + tb * width]
                        .copy_from_slice(&rows[k * tb * width..(k + 1) * tb * width]);
                    mask[row * t + pad..(row + 1) * t].copy_from_slice(&real[k * tb..(k + 1) * tb]);
                }
                done = end;
                progress(done, n);
            }
            if done == first && episode.length > 0 {
                return Err(TrainError::Data(format!(
                    "{}: episode {} is not where the training samples have it",
                    dataset.root().display(),
                    meta.index
                )));
            }
        }
        if done != n {
            return Err(TrainError::Data(format!(
                "{}: the dataset gave {done} frames for {n} training samples",
                dataset.root().display()
            )));
        }
        Ok(Table {
            shape: [n, t, width],
            tokens,
            mask,
        })
    }

    /// `[frames, T, width]`.
    pub fn shape(&self) -> [usize; 3] {
        self.table.shape()
    }

    /// The table's file.
    pub fn path(&self) -> &Path {
        self.table.path()
    }

    /// Whether the table was read from an earlier run's file rather than computed.
    pub fn reused(&self) -> bool {
        self.reused
    }

    /// [`GrootBackboneSpec::digest`] of the backbone that computed them.
    pub fn digest(&self) -> &str {
        &self.digest
    }

    /// The rows of samples `picks`.
    ///
    /// # Shapes
    /// `picks.len() = B` → tokens `[B, T, width]`, mask `[B, T]`.
    pub(crate) fn batch(&self, picks: &[usize], device: &Device) -> Result<VlTokens, TrainError> {
        Ok(self.table.batch(picks, device)?)
    }
}

/// A computed table before it is written.
struct Table {
    shape: [usize; 3],
    tokens: Vec<f32>,
    mask: Vec<bool>,
}
