//! Stage I: train the foresight model on tubes from a latent cache.
//!
//! Run folder:
//!
//! ```text
//! DIR/foresight.safetensors   weights + metadata (config, step, normalization, encoder, dataset);
//!                             with `ema_decay` set, the averaged weights
//! DIR/foresight_train.safetensors  the raw training weights (only with `ema_decay`), for --resume
//! DIR/optimizer.bin           AdamW state (burn's optimizer record), for --resume
//! DIR/trainer_state.json      step and the SHA-256 of the weight and optimizer files above
//! DIR/metrics.jsonl           one line per optimizer step
//! ```
//!
//! Every random draw derives from `(seed, step)` and parameter ids from module paths, so a run
//! interrupted after a checkpoint and resumed reproduces the uninterrupted loss curve. A loss
//! that is not finite stops the run before the update; the last checkpoint on disk stays.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamWConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use oflow_core::artifact::{sha256_bytes, write_atomic};
use oflow_foresight::checkpoint::{self, KEY_CONFIG};
use oflow_foresight::{DiffusionForcing, Foresight, ForesightConfig, RolloutConfig};
use oflow_latents::LatentCache;
use oflow_nn::noise::{Stream, rng_for};
use oflow_nn::params::stable_param_ids;
use serde::{Deserialize, Serialize};

use crate::TrainError;
use crate::ema::Ema;
use crate::schedule::{Decay, LrSchedule};
use crate::tubes::TubeSampler;

/// File names inside a run folder.
pub const CHECKPOINT_FILE: &str = "foresight.safetensors";
/// Raw training weights when an EMA is kept (the checkpoint then holds the average).
pub const TRAIN_WEIGHTS_FILE: &str = "foresight_train.safetensors";
/// Optimizer state file.
pub const OPTIMIZER_FILE: &str = "optimizer.bin";
/// Resume bookkeeping.
pub const STATE_FILE: &str = "trainer_state.json";
/// Checkpoint metadata key saying which weights a file holds (`ema 0.999`, or absent/raw).
pub const KEY_WEIGHTS: &str = "oflow.weights";
/// Per-step metrics.
pub const METRICS_FILE: &str = "metrics.jsonl";

/// Optimization settings of a stage-I run (`[train]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSettings {
    /// Optimizer steps.
    pub steps: u64,
    /// Tubes per micro-batch.
    pub batch_size: usize,
    /// Frames per training tube (paper: 10).
    #[serde(default = "d_tube_frames")]
    pub tube_frames: usize,
    /// Control steps between consecutive frames (default 4: M = 4 frames cover 16 actions).
    #[serde(default = "d_stride")]
    pub stride: usize,
    /// Peak learning rate (paper: 1e-4).
    #[serde(default = "d_lr")]
    pub lr: f64,
    /// AdamW weight decay (paper: 0).
    #[serde(default)]
    pub weight_decay: f32,
    /// AdamW betas.
    #[serde(default = "d_betas")]
    pub betas: [f32; 2],
    /// AdamW epsilon.
    #[serde(default = "d_eps")]
    pub eps: f32,
    /// Linear warmup steps.
    #[serde(default)]
    pub warmup_steps: u64,
    /// Decay after warmup: "cosine" or "constant".
    #[serde(default)]
    pub decay: Decay,
    /// Final LR as a fraction of the peak (cosine).
    #[serde(default)]
    pub min_lr_ratio: f64,
    /// Global gradient-norm clip (paper: 1.0); absent disables clipping.
    #[serde(default = "d_clip")]
    pub grad_clip: Option<f64>,
    /// Micro-batches per optimizer step.
    #[serde(default = "d_one")]
    pub accumulation: usize,
    /// Seed of initialization and of every random draw.
    #[serde(default)]
    pub seed: u64,
    /// Write a checkpoint every N steps (and at the end).
    #[serde(default = "d_checkpoint_every")]
    pub checkpoint_every: u64,
    /// Keep an exponential moving average of the weights with this decay (e.g. 0.999; absent:
    /// none). The checkpoint then holds the average, which evaluation and the policy load,
    /// and the raw weights go to `foresight_train.safetensors` for resuming.
    #[serde(default)]
    pub ema_decay: Option<f64>,
}

fn d_tube_frames() -> usize {
    10
}
fn d_stride() -> usize {
    4
}
fn d_lr() -> f64 {
    1e-4
}
fn d_betas() -> [f32; 2] {
    [0.9, 0.999]
}
fn d_eps() -> f32 {
    1e-8
}
fn d_clip() -> Option<f64> {
    Some(1.0)
}
fn d_one() -> usize {
    1
}
fn d_checkpoint_every() -> u64 {
    1000
}

/// The stage-I part of a config: model, objective, rollout and optimization.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ForesightTrainConfig {
    /// Architecture.
    pub model: ForesightConfig,
    /// Diffusion-Forcing settings.
    #[serde(default)]
    pub objective: DiffusionForcing,
    /// Rollout used at evaluation and by the policy.
    #[serde(default)]
    pub rollout: RolloutConfig,
    /// Optimization.
    pub train: TrainSettings,
}

/// How to run.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Continue from the run folder's checkpoint and optimizer state.
    pub resume: bool,
    /// Stop after this many completed steps (simulates an interruption; tests use it).
    pub stop_after: Option<u64>,
}

/// One optimizer step, as logged to `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepReport {
    /// Steps completed (1-based).
    pub step: u64,
    /// Mean training loss over the step's micro-batches (before the update).
    pub loss: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Noised (loss-bearing) frames in the step.
    pub noised_frames: usize,
    /// Training tubes per second over the step.
    pub tubes_per_s: f64,
}

/// What a finished (or stopped) run reports.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// Steps completed in total.
    pub steps: u64,
    /// Last step's loss.
    pub final_loss: f64,
    /// The checkpoint.
    pub checkpoint: PathBuf,
}

#[derive(Debug, Serialize, Deserialize)]
pub(crate) struct TrainerState {
    pub(crate) step: u64,
    pub(crate) checkpoint_sha256: String,
    pub(crate) optimizer_sha256: String,
    /// Present when an EMA is kept: the hash of the raw weights file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) train_weights_sha256: Option<String>,
}

struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    parts: Vec<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            self.parts.push(g.square().sum());
        }
    }
}

struct Scale<'a> {
    grads: &'a mut GradientsParams,
    factor: f32,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let id: ParamId = param.id;
        if let Some(g) = self.grads.remove::<D>(id) {
            self.grads.register(id, g * self.factor);
        }
    }
}

/// Average accumulated gradients and clip their global norm; returns the norm before clipping.
pub(crate) fn average_and_clip<M: Module>(
    model: &M,
    grads: &mut GradientsParams,
    micro_batches: usize,
    clip: Option<f64>,
) -> f64 {
    let mut norm = SquaredNorm {
        grads,
        parts: Vec::new(),
    };
    model.visit(&mut norm);
    let total = if norm.parts.is_empty() {
        0.0
    } else {
        Tensor::cat(norm.parts, 0).sum().into_scalar::<f32>() as f64
    };
    let grad_norm = total.sqrt() / micro_batches as f64;
    let mut factor = 1.0 / micro_batches as f64;
    if let Some(max) = clip
        && grad_norm > max
    {
        factor *= max / (grad_norm + 1e-6);
    }
    if factor != 1.0 {
        model.visit(&mut Scale {
            grads,
            factor: factor as f32,
        });
    }
    grad_norm
}

fn optimizer(settings: &TrainSettings) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_beta_1(settings.betas[0])
        .with_beta_2(settings.betas[1])
        .with_epsilon(settings.eps)
        .with_weight_decay(settings.weight_decay)
        .init()
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |e| TrainError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Commit a checkpoint: the weights in `checkpoint`, the optimizer state and (stage I with an
/// EMA) the raw weights. Each is first written as `NAME.pending`; the state file, written
/// next, is the commit point; then the pending files are renamed into place. A crash before
/// the state file leaves the previous checkpoint whole (its pending files are dropped on
/// resume); a crash after it leaves pending files that match the new state, and resume
/// finishes the renames ([`read_checkpoint`]). So a kill at any point resumes.
pub(crate) fn commit_checkpoint(
    dir: &Path,
    step: u64,
    checkpoint: (&str, &[u8]),
    optim: &ModuleOptimizer,
    train_weights: Option<&[u8]>,
) -> Result<(), TrainError> {
    let state = optimizer_bytes(optim)?;
    let files: Vec<(&str, &[u8])> = [
        Some(checkpoint),
        Some((OPTIMIZER_FILE, &state[..])),
        train_weights.map(|w| (TRAIN_WEIGHTS_FILE, w)),
    ]
    .into_iter()
    .flatten()
    .collect();
    for (name, bytes) in &files {
        write_atomic(&pending(dir, name), bytes)?;
    }
    let record = TrainerState {
        step,
        checkpoint_sha256: sha256_bytes(checkpoint.1),
        optimizer_sha256: sha256_bytes(&state),
        train_weights_sha256: train_weights.map(sha256_bytes),
    };
    write_atomic(
        &dir.join(STATE_FILE),
        serde_json::to_string_pretty(&record)
            .expect("state serializes")
            .as_bytes(),
    )?;
    for (name, _) in &files {
        let from = pending(dir, name);
        std::fs::rename(&from, dir.join(name)).map_err(io(&from))?;
    }
    Ok(())
}

fn pending(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.pending"))
}

/// Finish or drop an interrupted commit: a pending file whose hash is the one `state`
/// records for it replaces its final file; any other pending file is a save that never
/// reached its commit point and is removed.
fn settle_pending(
    dir: &Path,
    state: &TrainerState,
    checkpoint_file: &str,
) -> Result<(), TrainError> {
    let files = [
        (checkpoint_file, Some(&state.checkpoint_sha256)),
        (OPTIMIZER_FILE, Some(&state.optimizer_sha256)),
        (TRAIN_WEIGHTS_FILE, state.train_weights_sha256.as_ref()),
    ];
    for (name, expected) in files {
        let from = pending(dir, name);
        let Ok(bytes) = std::fs::read(&from) else {
            continue;
        };
        if expected == Some(&sha256_bytes(&bytes)) {
            std::fs::rename(&from, dir.join(name)).map_err(io(&from))?;
        } else {
            std::fs::remove_file(&from).map_err(io(&from))?;
        }
    }
    Ok(())
}

/// The optimizer state as burnpack bytes, its tensors laid out in name order. burn collects
/// them from a hash map, in an order that changes from run to run, so the same training
/// would write different bytes (and `optimizer_sha256` is provenance). Re-laying them keeps
/// every tensor, scalar and metadata entry, and burn reads the result as it reads its own.
pub(crate) fn optimizer_bytes(optim: &ModuleOptimizer) -> Result<Vec<u8>, TrainError> {
    let fail = |e: String| TrainError::Config(format!("serializing optimizer state: {e}"));
    let bytes = optim.into_bytes().map_err(|e| fail(format!("{e:?}")))?;
    let reader = burn_pack::Reader::from_bytes(bytes).map_err(|e| fail(format!("{e:?}")))?;
    let scalars = reader.scalars().clone();
    let metadata = reader.metadata().clone();
    // `into_tensors` yields the tensors in name order (the header's sorted map).
    let tensors = reader.into_tensors().map_err(|e| fail(format!("{e:?}")))?;
    let mut writer = burn_pack::Writer::new(tensors);
    for (key, value) in &scalars {
        writer = writer.with_scalar(key, *value);
    }
    for (key, value) in &metadata {
        writer = writer.with_metadata(key, value);
    }
    let bytes = writer.into_bytes().map_err(|e| fail(format!("{e:?}")))?;
    Ok(bytes.to_vec())
}

/// Read the state file of a run folder and the checkpoint and optimizer files it vouches for,
/// refusing files whose hashes do not match it.
pub(crate) fn read_checkpoint(
    dir: &Path,
    checkpoint_file: &str,
) -> Result<(TrainerState, Vec<u8>, Vec<u8>), TrainError> {
    let state_path = dir.join(STATE_FILE);
    let text = std::fs::read_to_string(&state_path).map_err(|e| TrainError::Io {
        path: state_path.clone(),
        message: format!("{e}: nothing to resume (start without --resume)"),
    })?;
    let state: TrainerState =
        oflow_core::config::parse_json(&text).map_err(|message| TrainError::Io {
            path: state_path.clone(),
            message,
        })?;
    // A kill mid-write leaves temporary files and staging folders; resuming owns the folder.
    oflow_core::artifact::sweep_abandoned(dir)?;
    settle_pending(dir, &state, checkpoint_file)?;
    let ckpt = dir.join(checkpoint_file);
    let opt = dir.join(OPTIMIZER_FILE);
    let weights = std::fs::read(&ckpt).map_err(io(&ckpt))?;
    let optim_bytes = std::fs::read(&opt).map_err(io(&opt))?;
    if sha256_bytes(&weights) != state.checkpoint_sha256
        || sha256_bytes(&optim_bytes) != state.optimizer_sha256
    {
        return Err(TrainError::Resume(format!(
            "{} and {} do not belong to step {} recorded in {} (interrupted while saving?)",
            ckpt.display(),
            opt.display(),
            state.step,
            state_path.display()
        )));
    }
    Ok((state, weights, optim_bytes))
}

struct Run<'a> {
    dir: &'a Path,
    config: &'a ForesightTrainConfig,
    metadata: BTreeMap<String, String>,
}

impl Run<'_> {
    fn save(
        &self,
        model: &Foresight,
        ema: Option<&Ema<Foresight>>,
        optim: &ModuleOptimizer,
        step: u64,
    ) -> Result<(), TrainError> {
        let mut metadata = self.metadata.clone();
        metadata.insert("oflow.step".into(), step.to_string());
        let (weights, train_weights) = match ema {
            Some(ema) => {
                metadata.insert(KEY_WEIGHTS.into(), format!("ema {}", ema.decay()));
                let averaged = checkpoint::to_bytes(ema.shadow(), &metadata)?;
                metadata.insert(KEY_WEIGHTS.into(), "raw".into());
                (averaged, Some(checkpoint::to_bytes(model, &metadata)?))
            }
            None => (checkpoint::to_bytes(model, &metadata)?, None),
        };
        commit_checkpoint(
            self.dir,
            step,
            (CHECKPOINT_FILE, &weights),
            optim,
            train_weights.as_deref(),
        )
    }

    /// Load the checkpoint, EMA and optimizer state for resuming.
    fn restore(&self, device: &Device) -> Result<Restored, TrainError> {
        let (state, _, optim_bytes) = read_checkpoint(self.dir, CHECKPOINT_FILE)?;
        let state_path = self.dir.join(STATE_FILE);
        let ckpt = self.dir.join(CHECKPOINT_FILE);
        let opt = self.dir.join(OPTIMIZER_FILE);
        let (saved_model, metadata) = checkpoint::load(&ckpt, device)?;
        let saved: serde_json::Value = serde_json::from_str(&metadata[KEY_CONFIG])
            .map_err(|e| TrainError::Resume(format!("{}: {KEY_CONFIG}: {e}", ckpt.display())))?;
        let now: serde_json::Value =
            serde_json::from_str(&self.metadata[KEY_CONFIG]).expect("config serializes");
        for key in ["model", "objective", "train"] {
            if saved.get(key) != now.get(key) {
                return Err(TrainError::Resume(format!(
                    "{}: the [{key}] section differs from the config given; resume with the run's own config ({})",
                    ckpt.display(),
                    self.dir.join("config.toml").display()
                )));
            }
        }
        for key in ["oflow.encoder_digest", "oflow.dataset_sha256"] {
            if metadata.get(key) != self.metadata.get(key) {
                return Err(TrainError::Resume(format!(
                    "{}: {key} is {:?} but the latent cache gives {:?}",
                    ckpt.display(),
                    metadata.get(key),
                    self.metadata.get(key)
                )));
            }
        }
        let optim = optimizer(&self.config.train)
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(optim_bytes))
            .map_err(|e| TrainError::Resume(format!("{}: {e:?}", opt.display())))?;
        let (model, ema) = match self.config.train.ema_decay {
            None => (saved_model, None),
            Some(decay) => {
                let raw_path = self.dir.join(TRAIN_WEIGHTS_FILE);
                let raw = std::fs::read(&raw_path).map_err(io(&raw_path))?;
                if state.train_weights_sha256.as_deref() != Some(sha256_bytes(&raw).as_str()) {
                    return Err(TrainError::Resume(format!(
                        "{} does not belong to step {} recorded in {}",
                        raw_path.display(),
                        state.step,
                        state_path.display()
                    )));
                }
                let (raw_model, _) = checkpoint::load(&raw_path, device)?;
                (
                    raw_model,
                    Some(Ema::from_shadow(stable_param_ids(saved_model), decay)),
                )
            }
        };
        Ok(Restored {
            model: stable_param_ids(model),
            ema,
            optim,
            step: state.step,
        })
    }
}

/// What a resumed run continues from.
struct Restored {
    model: Foresight,
    ema: Option<Ema<Foresight>>,
    optim: ModuleOptimizer,
    step: u64,
}

/// Append one step's report to `metrics.jsonl`.
pub(crate) fn append_metrics(
    metrics: &mut std::fs::File,
    path: &Path,
    report: &impl Serialize,
) -> Result<(), TrainError> {
    writeln!(
        metrics,
        "{}",
        serde_json::to_string(report).expect("report serializes")
    )
    .map_err(io(path))
}

/// After `completed` steps of `total`: whether to write a checkpoint (every
/// `checkpoint_every`, at the end, and where the run is told to stop) and whether to stop.
pub(crate) fn after_step(
    completed: u64,
    checkpoint_every: u64,
    total: u64,
    stop_after: Option<u64>,
) -> (bool, bool) {
    let stop = stop_after.is_some_and(|s| completed >= s);
    let save = completed.is_multiple_of(checkpoint_every) || completed == total || stop;
    (save, stop)
}

/// Keep only metrics lines up to `step` (a resumed run rewrites what came after).
pub(crate) fn truncate_metrics(path: &Path, step: u64) -> Result<(), TrainError> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|line| {
            serde_json::from_str::<serde_json::Value>(line)
                .is_ok_and(|r| r["step"].as_u64().is_some_and(|s| s <= step))
        })
        .map(|l| format!("{l}\n"))
        .collect();
    write_atomic(path, kept.as_bytes())?;
    Ok(())
}

/// Train (or resume) a foresight model on `cache`, writing into `dir`.
///
/// `resolved_config` is the whole resolved config as JSON (data and encoder sections
/// included); it is stored as `oflow.config` with this stage's sections filled in.
pub fn train_foresight(
    config: &ForesightTrainConfig,
    resolved_config: serde_json::Value,
    cache: &LatentCache,
    dir: &Path,
    device: &Device,
    options: &RunOptions,
    mut observer: impl FnMut(&StepReport),
) -> Result<TrainSummary, TrainError> {
    let t = &config.train;
    if t.steps == 0 || t.batch_size == 0 || t.accumulation == 0 || t.checkpoint_every == 0 {
        return Err(TrainError::Config(
            "train.steps, batch_size, accumulation and checkpoint_every must be positive".into(),
        ));
    }
    if let Some(decay) = t.ema_decay
        && !(0.0..1.0).contains(&decay)
    {
        return Err(TrainError::Config(format!(
            "train.ema_decay = {decay}: expected a value in [0, 1), e.g. 0.999"
        )));
    }
    if config.objective.clean_history >= t.tube_frames {
        return Err(TrainError::Config(format!(
            "objective.clean_history = {} must be below train.tube_frames = {}: a tube needs at least one target frame",
            config.objective.clean_history, t.tube_frames
        )));
    }
    let m = cache.manifest();
    if m.dim != config.model.latent_dim || m.grid != config.model.grid {
        return Err(TrainError::Config(format!(
            "the cache {} holds {}x{} tokens of width {}, but [model] expects grid {:?} and latent_dim {}",
            cache.root().display(),
            m.grid[0],
            m.grid[1],
            m.dim,
            config.model.grid,
            config.model.latent_dim
        )));
    }
    let sampler = TubeSampler::new(cache.clone(), t.tube_frames, t.stride, None)?;
    let (mean, std) = sampler.normalization();
    std::fs::create_dir_all(dir).map_err(io(dir))?;

    let mut full = match resolved_config {
        serde_json::Value::Object(map) => map,
        _ => serde_json::Map::new(),
    };
    let typed = serde_json::to_value(config).expect("config serializes");
    for (k, v) in typed.as_object().expect("config is an object") {
        full.insert(k.clone(), v.clone());
    }
    let metadata = BTreeMap::from([
        (
            KEY_CONFIG.to_string(),
            serde_json::Value::Object(full).to_string(),
        ),
        (
            "oflow.normalization".to_string(),
            serde_json::json!({ "kind": "per-channel standardization", "mean": mean, "std": std })
                .to_string(),
        ),
        (
            "oflow.encoder".to_string(),
            serde_json::to_string(&m.encoder).expect("identity serializes"),
        ),
        ("oflow.encoder_digest".to_string(), m.encoder_digest.clone()),
        (
            "oflow.dataset".to_string(),
            serde_json::to_string(&m.dataset).expect("identity serializes"),
        ),
        ("oflow.dataset_sha256".to_string(), m.dataset.sha256.clone()),
    ]);
    let run = Run {
        dir,
        config,
        metadata,
    };
    let train_device = device.clone().autodiff();
    let metrics_path = dir.join(METRICS_FILE);
    let (mut model, mut ema, mut optim, start) = if options.resume {
        let Restored {
            model,
            ema,
            optim,
            step,
        } = run.restore(&train_device)?;
        truncate_metrics(&metrics_path, step)?;
        (model, ema, optim, step)
    } else {
        if dir.join(STATE_FILE).exists() {
            return Err(TrainError::Config(format!(
                "{} already holds a run: pass --resume to continue it, or choose another run folder",
                dir.display()
            )));
        }
        let model = stable_param_ids(config.model.init_seeded(t.seed, &train_device)?);
        let _ = std::fs::remove_file(&metrics_path);
        let ema = t.ema_decay.map(|decay| Ema::new(&model, decay));
        (model, ema, optimizer(t), 0)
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
    let mut last_loss = f64::NAN;
    let mut completed = start;
    // The step of the checkpoint on disk (a resumed run starts from one).
    let mut saved = options.resume.then_some(start);
    for step in start..t.steps {
        let started = Instant::now();
        let lr = schedule.at(step);
        let mut accumulator = GradientsAccumulator::<Foresight>::new();
        let mut loss_sum = 0.0;
        let mut noised = 0;
        for micro in 0..t.accumulation {
            let draw = step * t.accumulation as u64 + micro as u64;
            let tube = sampler.batch(
                &mut rng_for(t.seed, draw, Stream::Batch),
                t.batch_size,
                &train_device,
            )?;
            let (loss, info) = config.objective.loss(&model, tube, t.seed, draw)?;
            let value = loss.clone().into_scalar::<f32>() as f64;
            if !value.is_finite() {
                return Err(TrainError::NonFinite {
                    step: step + 1,
                    loss: value,
                    checkpoint: saved.map(|step| (dir.join(CHECKPOINT_FILE), step)),
                });
            }
            loss_sum += value;
            noised += info.noised_frames;
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            accumulator.accumulate(&model, grads);
        }
        let mut grads = accumulator.grads();
        let grad_norm = average_and_clip(&model, &mut grads, t.accumulation, t.grad_clip);
        model = optim.step(lr, model, grads);
        if let Some(ema) = &mut ema {
            ema.update(&model);
        }
        completed = step + 1;
        last_loss = loss_sum / t.accumulation as f64;
        let report = StepReport {
            step: completed,
            loss: last_loss,
            lr,
            grad_norm,
            noised_frames: noised,
            tubes_per_s: (t.batch_size * t.accumulation) as f64
                / started.elapsed().as_secs_f64().max(1e-9),
        };
        append_metrics(&mut metrics, &metrics_path, &report)?;
        observer(&report);
        let (save, stop) = after_step(completed, t.checkpoint_every, t.steps, options.stop_after);
        if save {
            run.save(&model, ema.as_ref(), &optim, completed)?;
            saved = Some(completed);
        }
        if stop {
            break;
        }
    }
    metrics.flush().map_err(io(&metrics_path))?;
    Ok(TrainSummary {
        steps: completed,
        final_loss: last_loss,
        checkpoint: dir.join(CHECKPOINT_FILE),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A kill after the state file but before the renames resumes from the new checkpoint; a
    /// kill before the state file drops the pending files and keeps the previous one.
    #[test]
    fn interrupted_commits_settle_to_the_state_file() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let write = |name: &str, bytes: &[u8]| std::fs::write(d.join(name), bytes).unwrap();
        write("ckpt", b"old weights");
        write(OPTIMIZER_FILE, b"old optimizer");
        write("ckpt.pending", b"new weights");
        write("optimizer.bin.pending", b"new optimizer");
        write("foresight_train.safetensors.pending", b"stale");
        let committed = TrainerState {
            step: 6,
            checkpoint_sha256: sha256_bytes(b"new weights"),
            optimizer_sha256: sha256_bytes(b"new optimizer"),
            train_weights_sha256: None,
        };
        settle_pending(d, &committed, "ckpt").unwrap();
        assert_eq!(std::fs::read(d.join("ckpt")).unwrap(), b"new weights");
        assert_eq!(
            std::fs::read(d.join(OPTIMIZER_FILE)).unwrap(),
            b"new optimizer"
        );
        let left: Vec<_> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left.len(), 2, "pending files left: {left:?}");
        // Pending files of a save that never wrote its state file are dropped.
        write("ckpt.pending", b"newer weights");
        settle_pending(d, &committed, "ckpt").unwrap();
        assert_eq!(std::fs::read(d.join("ckpt")).unwrap(), b"new weights");
        assert!(!d.join("ckpt.pending").exists());
    }
}
