//! The frozen part of a policy: from raw encoder latents (or, with GR00T's backbone, camera
//! images) and instructions to what the action expert is conditioned on. The trainer and [`crate::Policy`] both go through
//! [`Conditioner`], so training features and inference features are computed by one code
//! path (the trainer may compute them once per frame and keep them).

use std::sync::Arc;
use std::time::Instant;

use burn::tensor::{Bool, Device, Tensor, TensorData};
use oflow_action_expert::ObjectTokens;
use oflow_vl::{GrootBackbone, RgbImage, StandIn, VlTokens};
use rand_chacha::ChaCha8Rng;

use crate::objects::{append_places, patch_place};
use crate::{ForesightObjects, ObservationSource, PolicyError, PolicySpec, Variant};

/// Time spent in the frozen stages of one call, in milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FrozenTimings {
    /// Foresight rollout.
    pub foresight_ms: f64,
    /// K-means factorization (or patch pooling for `no-oa`).
    pub factorize_ms: f64,
}

/// ψ (the VL stand-in or GR00T's backbone) plus the variant's object tokens.
#[derive(Debug, Clone)]
pub struct Conditioner {
    variant: Variant,
    grid: [usize; 2],
    patch_pool: usize,
    vl: StandIn,
    /// GR00T's backbone, for a spec with [`PolicySpec::backbone`] ([`Conditioner::with_backbone`]).
    backbone: Option<Arc<GrootBackbone>>,
    /// Whether the spec names a backbone (ψ then comes from images, never from latents).
    wants_backbone: bool,
    objects: Option<ForesightObjects>,
    /// The privileged diagnostic masks the image tokens out.
    image_tokens: bool,
    /// Frames [`Conditioner::objects`] reads ([`PolicySpec::history_frames`]).
    history: usize,
    /// Control steps between them ([`PolicySpec::history_stride`]).
    history_stride: usize,
}

impl Conditioner {
    /// Build the frozen stages of `spec`; `objects` is the foresight model with its statistics
    /// and the factorizer (required unless the variant is `plain`).
    pub fn new(
        spec: &PolicySpec,
        objects: Option<ForesightObjects>,
        device: &Device,
    ) -> Result<Self, PolicyError> {
        spec.validate()?;
        if spec.variant != Variant::Plain && objects.is_none() {
            return Err(PolicyError::Config(format!(
                "variant '{}' needs the foresight model and factorizer",
                spec.variant.name()
            )));
        }
        Ok(Self {
            variant: spec.variant,
            grid: spec.grid,
            patch_pool: spec.patch_pool,
            vl: StandIn::new(spec.vl.clone(), device),
            backbone: None,
            wants_backbone: spec.backbone.is_some(),
            objects: objects
                .map(|o| o.with_place_code(spec.object_place_dim))
                .transpose()?,
            image_tokens: spec.observation == ObservationSource::Camera,
            history: spec.history_frames(),
            history_stride: spec.history_stride(),
        })
    }

    /// Give a spec with [`PolicySpec::backbone`] its loaded backbone, whose features must be
    /// as wide as the head's `backbone_embedding_dim` (`width`).
    pub fn with_backbone(
        mut self,
        backbone: Arc<GrootBackbone>,
        width: usize,
    ) -> Result<Self, PolicyError> {
        if !self.wants_backbone {
            return Err(PolicyError::Config(
                "this policy's ψ is the stand-in: its spec names no backbone".into(),
            ));
        }
        if backbone.width() != width {
            return Err(PolicyError::Config(format!(
                "{}: the backbone's features are {} wide (backbone_cfg.project_to_dim), \
                 head.backbone_embedding_dim is {width}",
                backbone.spec().checkpoint.display(),
                backbone.width()
            )));
        }
        self.backbone = Some(backbone);
        Ok(self)
    }

    /// GR00T's backbone, when the spec names one and it was given.
    pub fn backbone(&self) -> Option<&Arc<GrootBackbone>> {
        self.backbone.as_ref()
    }

    /// Whether ψ comes from GR00T's backbone (camera images) rather than the stand-in.
    pub fn uses_backbone(&self) -> bool {
        self.wants_backbone
    }

    /// ψ from GR00T's backbone: each observation's current camera image and instruction.
    ///
    /// # Shapes
    /// `images.len() = instructions.len() = B` → tokens `[B, T, V]` with mask `[B, T]`.
    pub fn vl_from_images(
        &self,
        images: &[RgbImage<'_>],
        instructions: &[&str],
        device: &Device,
    ) -> Result<VlTokens, PolicyError> {
        let Some(backbone) = &self.backbone else {
            return Err(PolicyError::Config(if self.wants_backbone {
                "the policy's backbone was not loaded (Conditioner::with_backbone)".into()
            } else {
                "this policy's ψ is the stand-in, computed from latents (Conditioner::vl)".into()
            }));
        };
        if images.len() != instructions.len() {
            return Err(PolicyError::Shape(format!(
                "{} images for {} instructions",
                images.len(),
                instructions.len()
            )));
        }
        let observations: Vec<(&[RgbImage<'_>], &str)> = images
            .iter()
            .zip(instructions)
            .map(|(image, text)| (std::slice::from_ref(image), *text))
            .collect();
        Ok(backbone.encode(&observations, device)?)
    }

    /// The variant.
    pub fn variant(&self) -> Variant {
        self.variant
    }

    /// Frames [`Conditioner::objects`] reads: the current one and the foresight's history.
    pub fn history_frames(&self) -> usize {
        self.history
    }

    /// Control steps between the frames [`Conditioner::objects`] reads (0 for one frame).
    pub fn history_stride(&self) -> usize {
        self.history_stride
    }

    /// The foresight model with its factorizer, when the variant has one.
    pub fn foresight(&self) -> Option<&ForesightObjects> {
        self.objects.as_ref()
    }

    /// ψ of a batch: pooled current-frame tokens and hashed instruction words. For the
    /// privileged diagnostic ([`ObservationSource::EnvironmentState`]) the image tokens are
    /// zeroed and masked, so only the words (and the state input) inform the head.
    ///
    /// # Shapes
    /// `latents`: raw `[B, L, C]` → tokens `[B, T, V]` with mask `[B, T]`.
    pub fn vl(&self, latents: Tensor<3>, instructions: &[&str]) -> Result<VlTokens, PolicyError> {
        if self.wants_backbone {
            return Err(PolicyError::Config(
                "this policy's ψ comes from GR00T's backbone, which reads camera images \
                 (Conditioner::vl_from_images), not latents"
                    .into(),
            ));
        }
        let vl = self.vl.encode(latents, self.grid, instructions)?;
        if self.image_tokens {
            return Ok(vl);
        }
        let [b, t, v] = vl.tokens.dims();
        let images = self.vl.config().pool * self.vl.config().pool;
        let device = vl.tokens.device();
        let keep: Vec<bool> = (0..b * t).map(|i| i % t >= images).collect();
        let keep = Tensor::<2, Bool>::from_data(TensorData::new(keep, [b, t]), &device);
        let mask = vl.mask.bool_and(keep.clone());
        let tokens = vl.tokens * keep.float().unsqueeze_dim::<3>(2).expand([b, t, v]);
        Ok(VlTokens { tokens, mask })
    }

    /// The variant's object tokens (`None` for `plain`).
    ///
    /// `frames` are the raw latents of the frames the variant reads, oldest first and the
    /// current one last: [`PolicySpec::history_frames`] of them (the foresight rolls out from
    /// all of them; `no-foresight` reads the last).
    ///
    /// # Shapes
    /// `frames`: raw `[B, H, L, C]` → tokens `[B, N, C]`: `oflow` N = M·ΣK, `no-foresight`
    /// N = ΣK, `no-oa` N = M·L/pool².
    pub fn objects(
        &self,
        frames: Tensor<4>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Option<ObjectTokens>, FrozenTimings), PolicyError> {
        let mut timings = FrozenTimings::default();
        let Some(objects) = &self.objects else {
            return Ok((None, timings));
        };
        let h = frames.dims()[1];
        if h != self.history {
            return Err(PolicyError::Shape(format!(
                "{h} frames of latents for variant '{}', which reads {} (the foresight's history)",
                self.variant.name(),
                self.history
            )));
        }
        let tokens = match self.variant {
            Variant::Plain => return Ok((None, timings)),
            Variant::NoForesight => {
                let start = Instant::now();
                let t = objects.current(current_frame(frames))?;
                timings.factorize_ms = elapsed_ms(start, &t.tokens);
                t
            }
            Variant::Oflow | Variant::NoOa => {
                let start = Instant::now();
                let predicted = objects.rollout_history(frames, rng)?;
                timings.foresight_ms = elapsed_ms4(start, &predicted);
                let start = Instant::now();
                let t = self.objects_from_rollout(predicted)?;
                timings.factorize_ms = elapsed_ms(start, &t.tokens);
                t
            }
        };
        Ok((Some(tokens), timings))
    }

    /// The object tokens of the variants that roll the foresight out (`oflow`: prototypes,
    /// `no-oa`: pooled patches), from frames it already predicted. The two read the same
    /// rollout, so a trainer may compute it once and give it to both; [`Conditioner::objects`]
    /// is this after [`ForesightObjects::rollout_history`].
    ///
    /// # Shapes
    /// `predicted`: raw `[B, M, L, C]` → tokens `[B, N, C]` (as [`Conditioner::objects`]).
    pub fn objects_from_rollout(&self, predicted: Tensor<4>) -> Result<ObjectTokens, PolicyError> {
        let objects = match (&self.objects, self.variant.uses_foresight()) {
            (Some(objects), true) => objects,
            _ => {
                return Err(PolicyError::Config(format!(
                    "variant '{}' reads no foresight rollout (only oflow and no-oa do)",
                    self.variant.name()
                )));
            }
        };
        if self.variant == Variant::Oflow {
            objects.prototypes(predicted)
        } else {
            pooled_patches(predicted, self.grid, self.patch_pool, objects.place_dim())
        }
    }
}

/// `no-oa`'s tokens: every predicted patch, average-pooled over `pool × pool` patches, with
/// the `place_dim`-wide code of each pooled cell's centre appended when `place_dim > 0`
/// ([`append_places`]).
///
/// # Shapes
/// `frames`: `[B, M, rows·cols, C]` → `[B, M·(rows/pool)·(cols/pool), C + place_dim]`, level 0.
pub fn pooled_patches(
    frames: Tensor<4>,
    grid: [usize; 2],
    pool: usize,
    place_dim: usize,
) -> Result<ObjectTokens, PolicyError> {
    let [b, m, _, c] = frames.dims();
    let [rows, cols] = grid;
    let (r, q) = (rows / pool, cols / pool);
    let mut tokens = if pool == 1 {
        frames.reshape([b, m * rows * cols, c])
    } else {
        frames
            .reshape([b * m, r, pool, q, pool, c])
            .mean_dim(4)
            .mean_dim(2)
            .reshape([b, m * r * q, c])
    };
    let per = r * q;
    if place_dim > 0 {
        // A pooled cell's centre is a patch centre of the coarser grid.
        let cells: Vec<[f64; 2]> = (0..per).map(|i| patch_place(i, [r, q])).collect();
        let places: Vec<[f64; 2]> = (0..b * m).flat_map(|_| cells.iter().copied()).collect();
        tokens = append_places(tokens, &places, place_dim)?;
    }
    Ok(ObjectTokens {
        tokens,
        frames: (0..m).flat_map(|f| std::iter::repeat_n(f, per)).collect(),
        levels: vec![0; m * per],
    })
}

/// The current (last) frame of a window of frames, oldest first.
///
/// # Shapes
/// `frames`: `[B, H, L, C]` → `[B, L, C]`.
pub fn current_frame(frames: Tensor<4>) -> Tensor<3> {
    let [b, h, l, c] = frames.dims();
    frames
        .slice([0..b, h - 1..h, 0..l, 0..c])
        .reshape([b, l, c])
}

// Reading one value waits for the backend, so a timing covers the work, not its enqueueing.
fn elapsed_ms(start: Instant, t: &Tensor<3>) -> f64 {
    let _ = t.clone().slice([0..1, 0..1, 0..1]).into_data();
    start.elapsed().as_secs_f64() * 1e3
}

fn elapsed_ms4(start: Instant, t: &Tensor<4>) -> f64 {
    let _ = t.clone().slice([0..1, 0..1, 0..1, 0..1]).into_data();
    start.elapsed().as_secs_f64() * 1e3
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    #[test]
    fn pooled_patches_average_each_block_of_each_frame() {
        let device = Device::flex();
        // One sample, 2 frames, a 2x2 grid, width 1: values 0..8.
        let values: Vec<f32> = (0..8).map(|v| v as f32).collect();
        let frames = Tensor::<4>::from_data(TensorData::new(values, [1, 2, 4, 1]), &device);
        let pooled = pooled_patches(frames.clone(), [2, 2], 2, 0).unwrap();
        let got: Vec<f32> = pooled.tokens.into_data().try_to_vec().unwrap();
        assert_eq!(got, vec![1.5, 5.5]);
        assert_eq!((pooled.frames, pooled.levels), (vec![0, 1], vec![0, 0]));
        let all = pooled_patches(frames.clone(), [2, 2], 1, 0).unwrap();
        assert_eq!(all.tokens.dims(), [1, 8, 1]);
        assert_eq!(all.frames, vec![0, 0, 0, 0, 1, 1, 1, 1]);
        // With a place code every pooled cell carries the code of its centre, scaled by the
        // token's standard deviation over its channels: patch values (v, −v) have std |v|.
        let values: Vec<f32> = (1..=4).flat_map(|v| [v as f32, -(v as f32)]).collect();
        let frames = Tensor::<4>::from_data(TensorData::new(values, [1, 1, 4, 2]), &device);
        let placed = pooled_patches(frames, [2, 2], 1, 4).unwrap();
        assert_eq!(placed.tokens.dims(), [1, 4, 6]);
        let got: Vec<f32> = placed.tokens.into_data().try_to_vec().unwrap();
        for (i, token) in got.chunks(6).enumerate() {
            let v = (i + 1) as f64;
            let mut want = vec![v as f32, -v as f32];
            let place = [(i / 2) as f64 * 0.5 + 0.25, (i % 2) as f64 * 0.5 + 0.25];
            oflow_nn::embedding::place_code(place, 4, v, &mut want);
            for (g, w) in token.iter().zip(&want) {
                assert!((g - w).abs() < 1e-5, "token {i}: {token:?} vs {want:?}");
            }
        }
    }
}
