//! [`Policy`]: a loaded `policy.safetensors` and its inference, images and states in,
//! un-normalized action chunks out, with every stage inside (encoder, foresight rollout,
//! factorization, VL stand-in or GR00T's backbone, action expert, normalization).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::tensor::{Device, Int, Tensor, TensorData};
use oflow_encoder::{EncoderSpec, ImageEncoder, RgbRef};
use oflow_nn::noise::{Stream, gaussian, rng_for};
use serde::Serialize;

use crate::checkpoint::{
    self, KEY_ENCODER_DIGEST, KEY_FORESIGHT_SHA256, PolicyHeader, PolicyWeights,
};
use crate::{Conditioner, ForesightObjects, Normalization, PolicyError, PolicySpec, current_frame};

/// How to load a policy.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// Use this DINOv2 folder instead of the one recorded in the checkpoint (its identity,
    /// weights hash included, must still match).
    pub encoder_weights: Option<PathBuf>,
    /// Refuse the policy unless it was trained with this stage-I checkpoint (by SHA-256).
    pub expect_foresight: Option<PathBuf>,
    /// For a policy on GR00T's backbone: read it from this GR00T checkpoint folder instead
    /// of the recorded one (every file's SHA-256 must still match).
    pub backbone_checkpoint: Option<PathBuf>,
    /// Likewise, the Eagle processor folder.
    pub backbone_eagle: Option<PathBuf>,
}

/// One observation.
#[derive(Debug, Clone, Copy)]
pub struct PolicyInput<'a> {
    /// The camera image (8-bit RGB).
    pub image: RgbRef<'a>,
    /// The robot state, `state_dim` values, un-normalized.
    pub state: &'a [f32],
    /// The language instruction.
    pub instruction: &'a str,
    /// Earlier camera images, oldest first, for a policy whose foresight is conditioned on
    /// several frames: [`Policy::history_frames`] − 1 of them, the last one
    /// [`Policy::history_stride`] control steps before `image`, each one that many before the
    /// next. Where an episode is younger than that, repeat its first image (as training
    /// does). Empty for every other policy.
    pub history: &'a [RgbRef<'a>],
}

/// Milliseconds per stage of one [`Policy::infer`] call (for the whole batch).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Latency {
    /// Image preprocessing and the encoder.
    pub encode_ms: f64,
    /// Foresight rollout of M frames.
    pub foresight_ms: f64,
    /// Hierarchical K-means (or `no-oa` pooling).
    pub factorize_ms: f64,
    /// ψ (the VL stand-in, or GR00T's backbone on the camera image), `vlln` and the VL
    /// self-attention, state encoding.
    pub vl_ms: f64,
    /// The action expert's Euler steps and de-normalization.
    pub action_ms: f64,
    /// Everything.
    pub total_ms: f64,
}

impl Latency {
    /// Stage-wise sum of two timings.
    pub fn add(&mut self, other: &Latency) {
        self.encode_ms += other.encode_ms;
        self.foresight_ms += other.foresight_ms;
        self.factorize_ms += other.factorize_ms;
        self.vl_ms += other.vl_ms;
        self.action_ms += other.action_ms;
        self.total_ms += other.total_ms;
    }
}

/// Action chunks for a batch of observations.
#[derive(Debug, Clone)]
pub struct Inference {
    /// One chunk per observation: `horizon × action_dim` values, row-major, un-normalized.
    pub actions: Vec<Vec<f32>>,
    /// Where the time went.
    pub latency: Latency,
}

/// A trained policy, ready to act.
pub struct Policy {
    path: PathBuf,
    spec: PolicySpec,
    normalization: Normalization,
    encoder: ImageEncoder,
    conditioner: Conditioner,
    head: oflow_action_expert::ActionHead,
    foresight_sha256: Option<String>,
    device: Device,
    /// Scale of the initial action noise (1: GR00T's sampler).
    noise_scale: f32,
}

impl Policy {
    /// Load `policy.safetensors`. Refuses a file of another kind or version, tensors that do
    /// not fit its spec, an encoder whose identity differs from the recorded one, and (with
    /// [`LoadOptions::expect_foresight`]) a policy trained with another foresight checkpoint.
    pub fn load(path: &Path, options: &LoadOptions, device: &Device) -> Result<Self, PolicyError> {
        let (header, weights) = checkpoint::load(path, device)?;
        let PolicyHeader {
            mut spec,
            normalization,
            metadata,
        } = header;
        let bad = |message: String| PolicyError::Checkpoint {
            path: path.to_path_buf(),
            message,
        };
        let foresight_sha256 = metadata.get(KEY_FORESIGHT_SHA256).cloned();
        if let Some(expected) = &options.expect_foresight {
            let given = oflow_core::artifact::sha256_file(expected)
                .map_err(|e| bad(format!("hashing {}: {e}", expected.display())))?;
            if foresight_sha256.as_deref() != Some(given.as_str()) {
                return Err(bad(format!(
                    "was trained with the foresight checkpoint of sha256 {}, but {} has sha256 {given}",
                    foresight_sha256
                        .as_deref()
                        .unwrap_or("(none: a plain policy)"),
                    expected.display()
                )));
            }
        }
        match &options.encoder_weights {
            Some(dir) => {
                if let EncoderSpec::Dinov2 { weights, .. } = &mut spec.encoder {
                    *weights = dir.clone();
                }
            }
            // A shipped policy names its encoder relative to itself, so that it loads from any
            // checkout (the trainer records absolute paths).
            None => spec
                .encoder
                .resolve_paths(path.parent().unwrap_or(Path::new(""))),
        }
        let encoder = ImageEncoder::from_spec(&spec.encoder, device).map_err(|e| {
            bad(format!(
                "building its encoder: {e} (pass --encoder-weights DIR if the DINOv2 folder moved)"
            ))
        })?;
        let recorded = metadata
            .get(KEY_ENCODER_DIGEST)
            .cloned()
            .unwrap_or_default();
        if encoder.identity().digest() != recorded {
            return Err(bad(format!(
                "was trained on latents of encoder {recorded}, but the encoder it builds is {} ({}): the weights file changed?",
                encoder.identity().digest(),
                encoder.identity().label
            )));
        }
        let backbone = match &mut spec.backbone {
            None => None,
            Some(b) => {
                b.resolve_paths(path.parent().unwrap_or(Path::new("")));
                if let Some(dir) = &options.backbone_checkpoint {
                    b.checkpoint = dir.clone();
                }
                if let Some(dir) = &options.backbone_eagle {
                    b.eagle = dir.clone();
                }
                Some(Arc::new(oflow_vl::GrootBackbone::load(b, device).map_err(
                    |e| {
                        bad(format!(
                            "loading its GR00T backbone: {e} (pass --backbone-checkpoint DIR / \
                         --backbone-eagle DIR if the folders moved)"
                        ))
                    },
                )?))
            }
        };
        let mut policy = Self::from_parts(spec, normalization, weights, encoder, device)?;
        if let Some(backbone) = backbone {
            policy.set_backbone(backbone)?;
        }
        policy.path = path.to_path_buf();
        policy.foresight_sha256 = foresight_sha256;
        Ok(policy)
    }

    /// A policy from parts already in memory (benchmarks, other loaders): its spec, statistics,
    /// weights and a ready encoder whose width and patch size must fit the spec.
    pub fn from_parts(
        spec: PolicySpec,
        normalization: Normalization,
        weights: PolicyWeights,
        encoder: ImageEncoder,
        device: &Device,
    ) -> Result<Self, PolicyError> {
        spec.validate()?;
        if encoder.dim() != spec.vl.encoder_dim {
            return Err(PolicyError::Config(format!(
                "the encoder gives {}-wide tokens, the policy expects {}",
                encoder.dim(),
                spec.vl.encoder_dim
            )));
        }
        if normalization.state.dim() != spec.state_dim
            || normalization.action.dim() != spec.action_dim
        {
            return Err(PolicyError::Config(format!(
                "normalization of {} state and {} action values for a policy of {} and {}",
                normalization.state.dim(),
                normalization.action.dim(),
                spec.state_dim,
                spec.action_dim
            )));
        }
        let objects = match (weights.foresight, &spec.foresight) {
            (Some(model), Some(f)) => Some(ForesightObjects::new(
                model,
                f.rollout,
                f.mean.clone(),
                f.std.clone(),
                spec.factorizer.clone(),
            )?),
            _ => None,
        };
        let conditioner = Conditioner::new(&spec, objects, device)?;
        Ok(Self {
            path: PathBuf::new(),
            spec,
            normalization,
            encoder,
            conditioner,
            head: weights.action_head,
            foresight_sha256: None,
            device: device.clone(),
            noise_scale: 1.0,
        })
    }

    /// Give a policy on GR00T's backbone ([`PolicySpec::backbone`]) the loaded backbone
    /// ([`Policy::load`] does this itself).
    pub fn set_backbone(
        &mut self,
        backbone: Arc<oflow_vl::GrootBackbone>,
    ) -> Result<(), PolicyError> {
        self.conditioner = self
            .conditioner
            .clone()
            .with_backbone(backbone, self.spec.head.backbone_embedding_dim)?;
        Ok(())
    }

    /// Start the action sampler from `scale` times the standard Gaussian (default 1, GR00T's
    /// sampler). 0 integrates from the origin: a deterministic action near the conditional mean,
    /// which removes sampling jitter where a task needs a still or exact motion, at the cost of
    /// averaging modes. A negative or non-finite scale is refused.
    pub fn set_noise_scale(&mut self, scale: f32) -> Result<(), PolicyError> {
        if !scale.is_finite() || scale < 0.0 {
            return Err(PolicyError::Config(format!(
                "noise scale {scale}: expected a finite value >= 0 (1 is the trained sampler)"
            )));
        }
        self.noise_scale = scale;
        Ok(())
    }

    /// The initial-noise scale ([`Policy::set_noise_scale`]).
    pub fn noise_scale(&self) -> f32 {
        self.noise_scale
    }

    /// The file it was loaded from (empty for [`Policy::from_parts`]).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Its spec.
    pub fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    /// Its normalization statistics.
    pub fn normalization(&self) -> &Normalization {
        &self.normalization
    }

    /// Camera frames one observation carries: the current image and
    /// [`PolicyInput::history`] (1 unless the foresight is conditioned on several frames).
    pub fn history_frames(&self) -> usize {
        self.spec.history_frames()
    }

    /// Control steps between consecutive frames of an observation's history (0 without one).
    pub fn history_stride(&self) -> usize {
        self.spec.history_stride()
    }

    /// Actions per chunk.
    pub fn horizon(&self) -> usize {
        self.spec.head.action_horizon
    }

    /// Real values per action.
    pub fn action_dim(&self) -> usize {
        self.spec.action_dim
    }

    /// Real values per state.
    pub fn state_dim(&self) -> usize {
        self.spec.state_dim
    }

    /// SHA-256 of the stage-I checkpoint it was trained with.
    pub fn foresight_sha256(&self) -> Option<&str> {
        self.foresight_sha256.as_deref()
    }

    /// The encoder.
    pub fn encoder(&self) -> &ImageEncoder {
        &self.encoder
    }

    /// What turns latents into the head's VL and object tokens (the frozen foresight and
    /// factorizer included), for callers that inspect a variant's object tokens.
    pub fn conditioner(&self) -> &Conditioner {
        &self.conditioner
    }

    /// The image size `[height, width]` the policy needs, for encoders that take pixels as
    /// they are (pixel-patch, and a DINOv2 whose preprocessing neither resizes nor crops, as
    /// a stage-0 encoder's: the training grid times the patch side); `None` for encoders that
    /// resize or crop any image themselves (DINOv2 as the hub configures it).
    pub fn image_size(&self) -> Option<[usize; 2]> {
        let as_is = match &self.encoder {
            ImageEncoder::PixelPatch(..) => true,
            ImageEncoder::Dinov2 { preprocess, .. } => {
                preprocess.shortest_edge == 0 && preprocess.crop.contains(&0)
            }
        };
        as_is.then(|| {
            let [rows, cols] = self.spec.grid;
            let p = self.encoder.patch_size();
            [rows * p, cols * p]
        })
    }

    /// Action chunks for a batch of observations. `seed` fixes the rollout and action noise,
    /// so the same inputs and seed give the same actions.
    ///
    /// # Errors
    /// A state of the wrong length, an image that does not give the training patch grid, or an
    /// action that is not finite (never returned as a number).
    pub fn infer(&self, inputs: &[PolicyInput<'_>], seed: u64) -> Result<Inference, PolicyError> {
        let started = Instant::now();
        let mut latency = Latency::default();
        let b = inputs.len();
        if b == 0 {
            return Err(PolicyError::Input {
                key: "observations".into(),
                message: "an empty batch".into(),
            });
        }
        for (i, input) in inputs.iter().enumerate() {
            if input.state.len() != self.spec.state_dim {
                return Err(PolicyError::Input {
                    key: "state".into(),
                    message: format!(
                        "observation {i} has {} values, the policy expects {}",
                        input.state.len(),
                        self.spec.state_dim
                    ),
                });
            }
            let past = self.spec.history_frames() - 1;
            if input.history.len() != past {
                return Err(PolicyError::Input {
                    key: "history".into(),
                    message: format!(
                        "observation {i} has {} earlier images, the policy reads {past} ({})",
                        input.history.len(),
                        if past == 0 {
                            "its foresight is conditioned on the current frame alone".to_string()
                        } else {
                            format!(
                                "{} control steps apart, oldest first; repeat an episode's first image where it is younger",
                                self.spec.history_stride()
                            )
                        }
                    ),
                });
            }
            if let Some(v) = input.state.iter().find(|v| !v.is_finite()) {
                return Err(PolicyError::Input {
                    key: "state".into(),
                    message: format!("observation {i} holds the non-finite value {v}"),
                });
            }
        }
        let start = Instant::now();
        // Every observation's frames, oldest first, in one batch: [B·H] images.
        let frames = self.spec.history_frames();
        let images: Vec<RgbRef<'_>> = inputs
            .iter()
            .flat_map(|i| i.history.iter().copied().chain([i.image]))
            .collect();
        let all = self
            .encoder
            .encode(&images, &self.device)
            .map_err(|e| PolicyError::Input {
                key: "image".into(),
                message: e.to_string(),
            })?;
        let [_, l, c] = all.dims();
        let all = all.reshape([b, frames, l, c]);
        let latents = current_frame(all.clone());
        let [rows, cols] = self.spec.grid;
        if l != rows * cols {
            return Err(PolicyError::Input {
                key: "image".into(),
                message: format!(
                    "{}x{} pixels give {l} patches, the policy was trained on a {rows}x{cols} grid (image side {} px)",
                    inputs[0].image.width,
                    inputs[0].image.height,
                    rows * self.encoder.patch_size()
                ),
            });
        }
        let _ = latents.clone().slice([0..1, 0..1, 0..1]).into_data();
        latency.encode_ms = start.elapsed().as_secs_f64() * 1e3;

        let (objects, frozen) = self
            .conditioner
            .objects(all, &mut rng_for(seed, 0, Stream::Sampling))?;
        latency.foresight_ms = frozen.foresight_ms;
        latency.factorize_ms = frozen.factorize_ms;

        let start = Instant::now();
        let instructions: Vec<&str> = inputs.iter().map(|i| i.instruction).collect();
        let vl = if self.conditioner.uses_backbone() {
            let images: Vec<oflow_vl::RgbImage<'_>> = inputs
                .iter()
                .map(|i| oflow_vl::RgbImage {
                    rgb: i.image.data,
                    height: i.image.height as usize,
                    width: i.image.width as usize,
                })
                .collect();
            self.conditioner
                .vl_from_images(&images, &instructions, &self.device)?
        } else {
            self.conditioner.vl(latents, &instructions)?
        };
        let state = self.state_tensor(inputs.iter().map(|i| i.state));
        let ids = Tensor::<1, Int>::from_data(
            TensorData::new(vec![self.spec.embodiment as i64; b], [b]),
            &self.device,
        );
        let cond = self
            .head
            .condition(vl.tokens, Some(vl.mask), state, ids, objects)?;
        let _ = cond.vl.clone().slice([0..1, 0..1, 0..1]).into_data();
        latency.vl_ms = start.elapsed().as_secs_f64() * 1e3;

        let start = Instant::now();
        let (h, a) = (self.spec.head.action_horizon, self.spec.head.action_dim);
        let noise = Tensor::<3>::from_data(
            TensorData::new(
                gaussian(&mut rng_for(seed, 1, Stream::Sampling), b * h * a)
                    .into_iter()
                    .map(|v| v * self.noise_scale)
                    .collect::<Vec<f32>>(),
                [b, h, a],
            ),
            &self.device,
        );
        let sampled: Vec<f32> = self
            .head
            .sample(noise, &cond)?
            .into_data()
            .try_to_vec()
            .map_err(|e| PolicyError::Config(format!("reading actions: {e:?}")))?;
        let d = self.spec.action_dim;
        let mut actions = Vec::with_capacity(b);
        for (i, chunk) in sampled.chunks_exact(h * a).enumerate() {
            let mut out = Vec::with_capacity(h * d);
            for step in chunk.chunks_exact(a) {
                for (j, v) in step[..d].iter().enumerate() {
                    let action = self.normalization.action.denormalize(j, *v);
                    if !v.is_finite() || !action.is_finite() {
                        return Err(PolicyError::NonFinite(format!(
                            "the action expert produced {v} (un-normalized {action}) for observation {i}, action dimension {j}; no actions were returned"
                        )));
                    }
                    out.push(action);
                }
            }
            actions.push(out);
        }
        latency.action_ms = start.elapsed().as_secs_f64() * 1e3;
        latency.total_ms = started.elapsed().as_secs_f64() * 1e3;
        Ok(Inference { actions, latency })
    }

    /// Normalized, padded states `[B, 1, max_state_dim]`.
    fn state_tensor<'a>(&self, states: impl Iterator<Item = &'a [f32]>) -> Tensor<3> {
        let s = self.spec.head.max_state_dim;
        let mut data = Vec::new();
        let mut b = 0;
        for state in states {
            b += 1;
            self.spec
                .push_model_state(&self.normalization.state, state, &mut data);
        }
        Tensor::from_data(TensorData::new(data, [b, 1, s]), &self.device)
    }
}
