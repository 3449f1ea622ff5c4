//! Stage 0: a DINOv2-architecture encoder trained self-supervised on a dataset's own frames,
//! for when no pretrained DINOv2 weights exist, and frozen before stage I.
//!
//! The objective is masked-image modelling through DINOv2's own `embeddings.mask_token`
//! (SimMIM's recipe): a random subset of each frame's patches is replaced by the mask token,
//! the ViT runs on the whole sequence, and a linear head on each patch token predicts that
//! patch's normalized pixels. The loss is the mean squared error on the masked patches, plus
//! `visible_weight` times the error on the visible ones. Masked patches can only be predicted
//! from their neighbours, so the tokens must carry what is where in the scene; the visible term
//! makes every token also keep its own patch's content through the narrow width. Why this and
//! not DINO's self-distillation or a JEPA, and what was measured, is in `docs/ENCODER.md`.
//!
//! Run folder:
//!
//! ```text
//! DIR/encoder/config.json          the Hugging Face folder the rest of oflow loads
//! DIR/encoder/model.safetensors    (kind = "dinov2", weights = "DIR/encoder")
//! DIR/stage0.safetensors           encoder + pixel head, the training weights for --resume
//! DIR/optimizer.bin                AdamW state
//! DIR/trainer_state.json           step and the SHA-256 of the two files above
//! DIR/metrics.jsonl                one line per optimizer step
//! ```
//!
//! Every random draw (batch, mask) derives from `(seed, step)` and the initialization from the
//! seed, so a resumed run reproduces the uninterrupted one. What it does not do: read datasets
//! (the caller hands it decoded frames), parse argv or draw progress.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::nn::Linear;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use oflow_data::RgbImage;
use oflow_encoder::{Dinov2, Dinov2Config, PreprocessConfig, RgbRef, save_hf_dir};
use oflow_nn::init::SeededInit;
use oflow_nn::noise::{Stream, rng_for};
use oflow_nn::params::stable_param_ids;
use oflow_nn::store::{KEY_FORMAT_VERSION, KEY_KIND, check_kind_version, load_exact};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::TrainError;
use crate::schedule::{Decay, LrSchedule};
use crate::stage1::{
    METRICS_FILE, OPTIMIZER_FILE, STATE_FILE, after_step, append_metrics, average_and_clip,
    commit_checkpoint, io, read_checkpoint, truncate_metrics,
};

/// The Hugging Face folder inside a run folder.
pub const ENCODER_DIR: &str = "encoder";
/// Encoder and pixel head, for resuming.
pub const TRAIN_FILE: &str = "stage0.safetensors";
/// `oflow.kind` of [`TRAIN_FILE`].
pub const KIND: &str = "encoder-training";
/// Layout version of [`TRAIN_FILE`].
pub const FORMAT_VERSION: &str = "1";
/// Metadata key of the resolved config inside [`TRAIN_FILE`].
pub const KEY_CONFIG: &str = "oflow.config";

/// The ViT to train (`[model]`): DINOv2's architecture at a chosen size. Defaults: the
/// embedded encoder (width 64, 4 blocks, 4 heads, 4 registers, patch 14 on 112-px frames).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderArch {
    /// Token width D.
    #[serde(default = "d_hidden")]
    pub hidden_size: usize,
    /// Transformer blocks.
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    /// Attention heads.
    #[serde(default = "d_heads")]
    pub num_attention_heads: usize,
    /// MLP width over D.
    #[serde(default = "d_mlp_ratio")]
    pub mlp_ratio: f64,
    /// Training resolution (the frames' side).
    #[serde(default = "d_image_size")]
    pub image_size: usize,
    /// Patch side.
    #[serde(default = "d_patch")]
    pub patch_size: usize,
    /// Register tokens (0: plain `dinov2`, otherwise `dinov2_with_registers`).
    #[serde(default = "d_registers")]
    pub num_register_tokens: usize,
    /// Initial layer scale (DINOv2 uses 1e-5 for its 12–40-block models; a shallow model
    /// trained briefly learns faster from a larger value).
    #[serde(default = "d_layerscale")]
    pub layerscale_value: f64,
}

fn d_hidden() -> usize {
    64
}
fn d_layers() -> usize {
    4
}
fn d_heads() -> usize {
    4
}
fn d_mlp_ratio() -> f64 {
    4.0
}
fn d_image_size() -> usize {
    112
}
fn d_patch() -> usize {
    14
}
fn d_registers() -> usize {
    4
}
fn d_layerscale() -> f64 {
    0.1
}

impl Default for EncoderArch {
    fn default() -> Self {
        Self {
            hidden_size: d_hidden(),
            num_hidden_layers: d_layers(),
            num_attention_heads: d_heads(),
            mlp_ratio: d_mlp_ratio(),
            image_size: d_image_size(),
            patch_size: d_patch(),
            num_register_tokens: d_registers(),
            layerscale_value: d_layerscale(),
        }
    }
}

impl EncoderArch {
    /// The transformers config of this architecture (checked like a `config.json`).
    pub fn dinov2(&self) -> Result<Dinov2Config, TrainError> {
        let model_type = if self.num_register_tokens > 0 {
            "dinov2_with_registers"
        } else {
            "dinov2"
        };
        let json = serde_json::json!({
            "model_type": model_type,
            "hidden_size": self.hidden_size,
            "num_hidden_layers": self.num_hidden_layers,
            "num_attention_heads": self.num_attention_heads,
            "mlp_ratio": self.mlp_ratio,
            "image_size": self.image_size,
            "patch_size": self.patch_size,
            "num_register_tokens": self.num_register_tokens,
            "layerscale_value": self.layerscale_value,
        });
        Dinov2Config::from_hf_json(&json.to_string())
            .map_err(|e| TrainError::Config(format!("[model]: {e}")))
    }
}

/// Masked-image modelling (`[objective]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaskedImageModelling {
    /// Fraction of each frame's patches replaced by the mask token (rounded to whole patches).
    #[serde(default = "d_mask_ratio")]
    pub mask_ratio: f64,
    /// Weight of the reconstruction error of the visible patches (0: SimMIM, masked only).
    #[serde(default = "d_visible_weight")]
    pub visible_weight: f64,
}

fn d_mask_ratio() -> f64 {
    0.5
}
fn d_visible_weight() -> f64 {
    0.5
}

impl Default for MaskedImageModelling {
    fn default() -> Self {
        Self {
            mask_ratio: d_mask_ratio(),
            visible_weight: d_visible_weight(),
        }
    }
}

/// Optimization (`[train]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderTrainSettings {
    /// Optimizer steps.
    pub steps: u64,
    /// Frames per step.
    pub batch_size: usize,
    /// Peak learning rate.
    #[serde(default = "d_lr")]
    pub lr: f64,
    /// AdamW weight decay (DINOv2: 0.04).
    #[serde(default = "d_wd")]
    pub weight_decay: f32,
    /// AdamW betas.
    #[serde(default = "d_betas")]
    pub betas: [f32; 2],
    /// Linear warmup steps.
    #[serde(default)]
    pub warmup_steps: u64,
    /// Decay after warmup.
    #[serde(default)]
    pub decay: Decay,
    /// Final LR as a fraction of the peak (cosine).
    #[serde(default)]
    pub min_lr_ratio: f64,
    /// Global gradient-norm clip (DINOv2: 3.0); absent disables it.
    #[serde(default = "d_clip")]
    pub grad_clip: Option<f64>,
    /// Seed of initialization and of every draw.
    #[serde(default)]
    pub seed: u64,
    /// Write a checkpoint every N steps (and at the end).
    #[serde(default = "d_every")]
    pub checkpoint_every: u64,
}

fn d_lr() -> f64 {
    1e-3
}
fn d_wd() -> f32 {
    0.04
}
fn d_betas() -> [f32; 2] {
    [0.9, 0.999]
}
fn d_clip() -> Option<f64> {
    Some(3.0)
}
fn d_every() -> u64 {
    500
}

/// The stage-0 part of a config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderTrainConfig {
    /// Architecture.
    #[serde(default)]
    pub model: EncoderArch,
    /// Objective.
    #[serde(default)]
    pub objective: MaskedImageModelling,
    /// Optimization.
    pub train: EncoderTrainSettings,
}

/// The trained module: the encoder and the per-patch pixel head on its output tokens.
#[derive(Module, Debug)]
pub struct MaskedImageModel {
    /// The DINOv2 ViT (exported alone as the Hugging Face folder).
    pub encoder: Dinov2,
    /// `D → P·P·C`: a patch token's prediction of its patch's normalized pixels.
    pub head: Linear,
}

impl MaskedImageModel {
    /// Fresh weights for `config` drawn from `seed`.
    pub fn init(config: &Dinov2Config, seed: u64, device: &Device) -> Self {
        let encoder = config.init_seeded(seed, device);
        // The head draws from its own seed stream so changing the encoder leaves it unchanged.
        let mut init = SeededInit::new(seed ^ 0x5eed_0000_0000_0001);
        let out = config.patch_size * config.patch_size * config.num_channels;
        Self {
            encoder,
            head: init.xavier_linear(config.hidden_size, out, device),
        }
    }

    /// Per-patch squared error, averaged over each patch's pixels.
    ///
    /// # Shapes
    /// - `pixels`: `[B, C, H, W]`; `mask`: `[B, N]` (1 masked); `target`: `[B, N, P·P·C]`
    /// - output: `[B, N]`
    pub fn patch_errors(
        &self,
        pixels: Tensor<4>,
        mask: Tensor<2>,
        target: Tensor<3>,
    ) -> Result<Tensor<2>, TrainError> {
        let hidden = self
            .encoder
            .forward_masked(pixels, Some(mask))
            .map_err(|e| TrainError::Config(e.to_string()))?;
        let predicted = self.head.forward(self.encoder.patch_tokens(hidden));
        Ok((predicted - target)
            .square()
            .mean_dim(2)
            .squeeze_dim::<2>(2))
    }
}

/// One optimizer step, as logged to `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncoderStepReport {
    /// Steps completed (1-based).
    pub step: u64,
    /// The objective (masked error + `visible_weight` · visible error).
    pub loss: f64,
    /// Mean squared error on masked patches (normalized pixels).
    pub masked_error: f64,
    /// Mean squared error on visible patches.
    pub visible_error: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Frames per second over the step.
    pub frames_per_s: f64,
}

/// What a finished (or stopped) run reports.
#[derive(Debug, Clone)]
pub struct EncoderTrainSummary {
    /// Steps completed in total.
    pub steps: u64,
    /// Last step's loss.
    pub final_loss: f64,
    /// The Hugging Face folder.
    pub encoder_dir: PathBuf,
}

/// How to run.
#[derive(Debug, Clone, Default)]
pub struct EncoderRunOptions {
    /// Continue from the run folder's checkpoint.
    pub resume: bool,
    /// Stop after this many completed steps (tests simulate an interruption with it).
    pub stop_after: Option<u64>,
}

/// Decoded training frames (all the same size) and the preprocessing that turns them into the
/// encoder's pixel values.
pub struct Frames<'a> {
    /// The frames.
    pub images: &'a [RgbImage],
    /// Rescale and normalization (resizing is not applied: frames must already be
    /// `image_size` square, as the simulator renders them).
    pub preprocess: &'a PreprocessConfig,
}

impl Frames<'_> {
    fn check(&self, config: &Dinov2Config) -> Result<(), TrainError> {
        if self.images.is_empty() {
            return Err(TrainError::Data("no frames to train the encoder on".into()));
        }
        let side = config.image_size as u32;
        if let Some((i, im)) = self
            .images
            .iter()
            .enumerate()
            .find(|(_, im)| im.width != side || im.height != side)
        {
            return Err(TrainError::Data(format!(
                "frame {i} is {}x{} pixels but [model] image_size is {side}: record the data at {side} px or set image_size = {}",
                im.width, im.height, im.width
            )));
        }
        Ok(())
    }

    /// Pixel values `[B, C, H, W]` and per-patch targets `[B, N, P·P·C]` of `indices`.
    fn batch(
        &self,
        indices: &[usize],
        patch: usize,
        device: &Device,
    ) -> Result<(Tensor<4>, Tensor<3>), TrainError> {
        let mut pixels = Vec::new();
        let mut targets = Vec::new();
        let (mut h, mut w) = (0, 0);
        for &i in indices {
            let im = &self.images[i];
            let (width, height, values) = self
                .preprocess
                .pixel_values(RgbRef {
                    width: im.width,
                    height: im.height,
                    data: &im.rgb,
                })
                .map_err(|e| TrainError::Data(format!("frame {i}: {e}")))?;
            (h, w) = (height as usize, width as usize);
            let (gh, gw) = (h / patch, w / patch);
            // Patch-major targets: for each patch, channel, row, column.
            for py in 0..gh {
                for px in 0..gw {
                    for c in 0..3 {
                        for y in 0..patch {
                            let row = c * h * w + (py * patch + y) * w + px * patch;
                            targets.extend_from_slice(&values[row..row + patch]);
                        }
                    }
                }
            }
            pixels.extend(values);
        }
        let b = indices.len();
        let n = (h / patch) * (w / patch);
        Ok((
            Tensor::from_data(TensorData::new(pixels, [b, 3, h, w]), device),
            Tensor::from_data(TensorData::new(targets, [b, n, patch * patch * 3]), device),
        ))
    }
}

/// Exactly `round(ratio · n)` masked patches per frame, drawn without replacement.
fn draw_masks(rng: &mut impl Rng, batch: usize, n: usize, ratio: f64) -> Vec<f32> {
    let k = ((ratio * n as f64).round() as usize).min(n);
    let mut out = Vec::with_capacity(batch * n);
    for _ in 0..batch {
        let mut order: Vec<usize> = (0..n).collect();
        for i in 0..k {
            let j = rng.random_range(i..n);
            order.swap(i, j);
        }
        let mut row = vec![0.0f32; n];
        for &i in &order[..k] {
            row[i] = 1.0;
        }
        out.extend(row);
    }
    out
}

fn optimizer(t: &EncoderTrainSettings) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_beta_1(t.betas[0])
        .with_beta_2(t.betas[1])
        .with_weight_decay(t.weight_decay)
        .init()
}

fn validate(config: &EncoderTrainConfig) -> Result<Dinov2Config, TrainError> {
    let t = &config.train;
    if t.steps == 0 || t.batch_size == 0 || t.checkpoint_every == 0 {
        return Err(TrainError::Config(
            "train.steps, batch_size and checkpoint_every must be positive".into(),
        ));
    }
    let o = &config.objective;
    if !(0.0..1.0).contains(&o.mask_ratio) {
        return Err(TrainError::Config(format!(
            "objective.mask_ratio = {}: expected a fraction in [0, 1) (e.g. 0.5)",
            o.mask_ratio
        )));
    }
    if o.visible_weight.is_nan()
        || o.visible_weight < 0.0
        || (o.mask_ratio == 0.0 && o.visible_weight == 0.0)
    {
        return Err(TrainError::Config(format!(
            "objective.visible_weight = {} with mask_ratio = {}: the weight must be >= 0 and the loss must have a term (mask something or weight the visible patches)",
            o.visible_weight, o.mask_ratio
        )));
    }
    config.model.dinov2()
}

/// What the training checkpoint records besides the weights.
#[derive(Debug, Clone, Default)]
pub struct Provenance {
    /// The whole resolved config as JSON (data section included).
    pub resolved_config: serde_json::Value,
    /// Extra metadata, e.g. the dataset's identity.
    pub metadata: BTreeMap<String, String>,
}

/// Train (or resume) a stage-0 encoder on `frames`, writing into `dir`.
pub fn train_encoder(
    config: &EncoderTrainConfig,
    provenance: Provenance,
    frames: &Frames<'_>,
    dir: &Path,
    device: &Device,
    options: &EncoderRunOptions,
    mut observer: impl FnMut(&EncoderStepReport),
) -> Result<EncoderTrainSummary, TrainError> {
    let arch = validate(config)?;
    frames.check(&arch)?;
    let t = &config.train;
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut metadata = provenance.metadata;
    metadata.insert(KEY_CONFIG.into(), provenance.resolved_config.to_string());
    let stage = serde_json::to_value(config).expect("config serializes");
    metadata.insert("oflow.stage0".into(), stage.to_string());

    let train_device = device.clone().autodiff();
    let metrics_path = dir.join(METRICS_FILE);
    let (mut model, mut optim, start) = if options.resume {
        let (state, weights, optim_bytes) = read_checkpoint(dir, TRAIN_FILE)?;
        let path = dir.join(TRAIN_FILE);
        let saved = oflow_nn::store::safetensors_metadata(&weights)
            .map_err(|e| TrainError::Resume(format!("{}: {e}", path.display())))?;
        check_kind_version(
            &saved,
            KIND,
            FORMAT_VERSION,
            "a stage-0 training checkpoint",
        )
        .map_err(|e| TrainError::Resume(format!("{}: {e}", path.display())))?;
        if saved.get("oflow.stage0") != metadata.get("oflow.stage0") {
            return Err(TrainError::Resume(format!(
                "{}: the [model], [objective] or [train] section differs from the config given; resume with the run's own config ({})",
                path.display(),
                dir.join("config.toml").display()
            )));
        }
        let mut model = MaskedImageModel::init(&arch, t.seed, &train_device);
        load_exact(&mut model, weights, "a stage-0 model")
            .map_err(|e| TrainError::Resume(format!("{}: {e}", path.display())))?;
        let opt_path = dir.join(OPTIMIZER_FILE);
        let optim = optimizer(t)
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(optim_bytes))
            .map_err(|e| TrainError::Resume(format!("{}: {e:?}", opt_path.display())))?;
        truncate_metrics(&metrics_path, state.step)?;
        (stable_param_ids(model), optim, state.step)
    } else {
        if dir.join(STATE_FILE).exists() {
            return Err(TrainError::Config(format!(
                "{} already holds a run: pass --resume to continue it, or choose another run folder",
                dir.display()
            )));
        }
        let _ = std::fs::remove_file(&metrics_path);
        let model = stable_param_ids(MaskedImageModel::init(&arch, t.seed, &train_device));
        (model, optimizer(t), 0)
    };
    let schedule = LrSchedule {
        lr: t.lr,
        warmup_steps: t.warmup_steps,
        decay: t.decay,
        min_lr_ratio: t.min_lr_ratio,
        total_steps: t.steps,
    };
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(io(&metrics_path))?;
    let n = arch.trained_grid() * arch.trained_grid();
    let o = config.objective;
    let mut saved = options.resume.then_some(start);
    let mut completed = start;
    let mut last_loss = f64::NAN;
    for step in start..t.steps {
        let started = Instant::now();
        let lr = schedule.at(step);
        let mut rng = rng_for(t.seed, step, Stream::Batch);
        let indices: Vec<usize> = (0..t.batch_size)
            .map(|_| rng.random_range(0..frames.images.len()))
            .collect();
        let (pixels, target) = frames.batch(&indices, arch.patch_size, &train_device)?;
        let mask_values = draw_masks(
            &mut rng_for(t.seed, step, Stream::Mask),
            t.batch_size,
            n,
            o.mask_ratio,
        );
        let mask = Tensor::<2>::from_data(
            TensorData::new(mask_values, [t.batch_size, n]),
            &train_device,
        );
        let errors = model.patch_errors(pixels, mask.clone(), target)?;
        let visible = mask.clone().neg() + 1.0;
        // Means over the masked and the visible patches (a term with no patches is 0).
        let masked_error = (errors.clone() * mask.clone()).sum() / mask.sum().clamp_min(1.0);
        let visible_error = (errors * visible.clone()).sum() / visible.sum().clamp_min(1.0);
        let loss = masked_error.clone() + visible_error.clone() * o.visible_weight;
        let value = loss.clone().into_scalar::<f32>() as f64;
        if !value.is_finite() {
            return Err(TrainError::NonFinite {
                step: step + 1,
                loss: value,
                checkpoint: saved.map(|s| (dir.join(TRAIN_FILE), s)),
            });
        }
        let masked_value = masked_error.into_scalar::<f32>() as f64;
        let visible_value = visible_error.into_scalar::<f32>() as f64;
        let mut grads = GradientsParams::from_grads(loss.backward(), &model);
        let grad_norm = average_and_clip(&model, &mut grads, 1, t.grad_clip);
        model = optim.step(lr, model, grads);
        completed = step + 1;
        last_loss = value;
        let report = EncoderStepReport {
            step: completed,
            loss: value,
            masked_error: masked_value,
            visible_error: visible_value,
            lr,
            grad_norm,
            frames_per_s: t.batch_size as f64 / started.elapsed().as_secs_f64().max(1e-9),
        };
        append_metrics(&mut metrics, &metrics_path, &report)?;
        observer(&report);
        let (save, stop) = after_step(completed, t.checkpoint_every, t.steps, options.stop_after);
        if save {
            save_run(dir, &arch, &model, &optim, &metadata, completed)?;
            saved = Some(completed);
        }
        if stop {
            break;
        }
    }
    Ok(EncoderTrainSummary {
        steps: completed,
        final_loss: last_loss,
        encoder_dir: dir.join(ENCODER_DIR),
    })
}

fn save_run(
    dir: &Path,
    arch: &Dinov2Config,
    model: &MaskedImageModel,
    optim: &ModuleOptimizer,
    metadata: &BTreeMap<String, String>,
    step: u64,
) -> Result<(), TrainError> {
    let mut metadata = metadata.clone();
    metadata.insert("oflow.step".into(), step.to_string());
    let bytes = oflow_nn::store::to_safetensors(
        model,
        &metadata,
        &[(KEY_KIND, KIND), (KEY_FORMAT_VERSION, FORMAT_VERSION)],
    )
    .map_err(TrainError::Config)?;
    // The exported folder holds inference weights only (no autodiff graph, no head).
    let encoder = model.encoder.clone().valid();
    let out = dir.join(ENCODER_DIR);
    save_hf_dir(&out, arch, &encoder).map_err(|e| TrainError::Io {
        path: out.clone(),
        message: e.to_string(),
    })?;
    commit_checkpoint(dir, step, (TRAIN_FILE, &bytes), optim, None)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masks_have_the_asked_count_and_differ_per_frame() {
        let mut rng = rng_for(0, 0, Stream::Mask);
        let m = draw_masks(&mut rng, 3, 64, 0.5);
        for row in m.chunks_exact(64) {
            assert_eq!(row.iter().sum::<f32>(), 32.0);
        }
        assert_ne!(&m[0..64], &m[64..128]);
        assert!(draw_masks(&mut rng, 2, 10, 0.0).iter().all(|&v| v == 0.0));
    }

    #[test]
    fn bad_objectives_are_refused_by_name() {
        let mut config = EncoderTrainConfig {
            model: EncoderArch::default(),
            objective: MaskedImageModelling {
                mask_ratio: 1.0,
                visible_weight: 0.5,
            },
            train: EncoderTrainSettings {
                steps: 1,
                batch_size: 1,
                lr: 1e-3,
                weight_decay: 0.0,
                betas: [0.9, 0.999],
                warmup_steps: 0,
                decay: Decay::Constant,
                min_lr_ratio: 0.0,
                grad_clip: None,
                seed: 0,
                checkpoint_every: 1,
            },
        };
        let err = validate(&config).unwrap_err().to_string();
        assert!(err.contains("mask_ratio = 1"), "{err}");
        config.objective = MaskedImageModelling {
            mask_ratio: 0.0,
            visible_weight: 0.0,
        };
        assert!(
            validate(&config)
                .unwrap_err()
                .to_string()
                .contains("visible_weight")
        );
        config.objective = MaskedImageModelling::default();
        config.model.num_attention_heads = 3;
        let err = validate(&config).unwrap_err().to_string();
        assert!(
            err.contains("[model]") && err.contains("num_attention_heads"),
            "{err}"
        );
    }
}
