//! Stage II: train the action expert with ψ (the VL stand-in or GR00T's backbone) and the
//! foresight model frozen.
//!
//! Samples are (frame, 16-step action chunk) pairs of every frame of every episode; chunks
//! that run past the episode end repeat the last action, left out of the loss or trained
//! (`[train] past_end`, [`PastEnd`]). States and actions
//! are min-max normalized to [−1, 1] with the training data's statistics (stored in the
//! policy), padded to the head's widths, and the loss is the masked velocity MSE at
//! GR00T's Beta(1.5, 1) times. The frozen stages (rollout, factorization) go through the
//! policy's own [`Conditioner`], so training sees what inference computes; with
//! `precompute = true` they run once per training frame before the first step.
//!
//! Run folder:
//!
//! ```text
//! DIR/policy.safetensors   the policy (kind `policy`): action expert, foresight, spec,
//!                          normalization, encoder identity, foresight sha256
//! DIR/optimizer.bin        AdamW state, for --resume
//! DIR/trainer_state.json   step and the SHA-256 of the two files above
//! DIR/metrics.jsonl        one line per optimizer step
//! ```
//!
//! Every random draw derives from `(seed, step)`, so a resumed run reproduces the
//! uninterrupted loss curve (with `precompute`, the tokens are recomputed identically).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::module::ParamGroup;
use burn::optim::lr_scheduler::module_lr_scheduler::{ModuleLearningRate, ModuleLrScheduler};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Int, Tensor, TensorData};
use oflow_action_expert::{ActionHead, ActionHeadConfig, OBJECT_BRANCH_KEY_PARTS, ObjectTokens};
use oflow_core::artifact::sha256_file;
use oflow_data::{ACTION_KEY, LeRobotDataset, action_chunk};
use oflow_encoder::EncoderSpec;
use oflow_factorization::FactorizerConfig;
use oflow_foresight::{RolloutConfig, checkpoint as foresight_checkpoint};
use oflow_latents::LatentCache;
use oflow_nn::TimeSampler;
use oflow_nn::noise::{Stream, gaussian, rng_for};
use oflow_nn::params::stable_param_ids;
use oflow_policy::checkpoint::{self, PolicyWeights};
use oflow_policy::{
    Conditioner, ForesightObjects, ForesightSpec, MinMax, Normalization, ObservationSource,
    PolicySpec, Variant, current_frame,
};
use oflow_vl::{GrootBackbone, GrootBackboneSpec, StandInConfig};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

use crate::TrainError;
use crate::backbone::BackboneFeatures;
use crate::rollouts::{RolloutsFile, roll_out};
use crate::schedule::{Decay, LrSchedule};
use crate::stage1::{
    after_step, append_metrics, average_and_clip, commit_checkpoint, io, read_checkpoint,
    truncate_metrics,
};

/// The policy file inside a run folder.
pub const POLICY_FILE: &str = "policy.safetensors";
/// The optimizer state, resume bookkeeping and metrics files are named as in stage I.
pub use crate::stage1::{METRICS_FILE, OPTIMIZER_FILE, STATE_FILE};

/// Latent caches up to this size (as f32) are read into memory once.
const IN_MEMORY_BYTES: usize = 2 << 30;

/// Frames per batch of the frozen stages when precomputing.
pub(crate) const PRECOMPUTE_BATCH: usize = 64;

/// What the policy is made of (`[policy]`); the trainer fills in what the data and the
/// foresight checkpoint fix (object branch, widths, grid, encoder, dimensions).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyTemplate {
    /// Which object tokens (default `oflow`).
    #[serde(default)]
    pub variant: Variant,
    /// `no-oa`: pool predicted patches over `patch_pool²` (default 1: every patch).
    #[serde(default = "d_one")]
    pub patch_pool: usize,
    /// The action expert (GR00T-N1.5's sizes unless given; `objects` is set by the variant).
    #[serde(default)]
    pub head: ActionHeadConfig,
    /// Prototype levels (default K = 1, 2, 4, 8).
    #[serde(default)]
    pub factorizer: FactorizerConfig,
    /// The VL stand-in (`width` and `encoder_dim` are set from the head and the latents).
    #[serde(default)]
    pub vl: StandInConfig,
    /// Embodiment slot (default 0).
    #[serde(default)]
    pub embodiment: usize,
    /// The state entries the action expert sees (default: all).
    #[serde(default)]
    pub state_indices: Option<Vec<usize>>,
    /// `"camera"` (default) or `"environment-state"`: the privileged diagnostic, whose state
    /// input is the dataset's `observation.environment_state` and whose image tokens are
    /// masked (variant `plain` only).
    #[serde(default)]
    pub observation: ObservationSource,
    /// **\[ours\]** Width of the place code appended to every object token (default 0: the
    /// paper's prototypes alone; see `PolicySpec::object_place_dim`). `plain` ignores it.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub object_place_dim: usize,
    /// **\[ours\]** Frames the foresight rollout is conditioned on (default 1: the current
    /// one, the paper's setting): the current frame and `foresight_history − 1` earlier ones
    /// at stage I's stride. Read by the variants that roll out (`oflow`, `no-oa`); see
    /// `ForesightSpec::history`.
    #[serde(default = "d_one", skip_serializing_if = "is_one")]
    pub foresight_history: usize,
    /// GR00T N1.5's backbone for ψ instead of the stand-in: `{ checkpoint = "GROOT_DIR",
    /// eagle = "EAGLE_DIR" }` (the trainer hashes their files into the policy; `files` is
    /// filled in, never read from here). `head.backbone_embedding_dim` must equal its
    /// `project_to_dim`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backbone: Option<GrootBackboneSpec>,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

fn is_one(v: &usize) -> bool {
    *v == 1
}

/// Optimization settings of stage II (`[train]`); defaults are GR00T's fine-tuning recipe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyTrainSettings {
    /// Optimizer steps (paper: 60k).
    pub steps: u64,
    /// Samples per step.
    pub batch_size: usize,
    /// Peak learning rate (1e-4).
    #[serde(default = "d_lr")]
    pub lr: f64,
    /// Peak learning rate of OFlow's object branch (the `obj_*` embeddings and every block's
    /// `objects` keys and values), on `lr`'s warmup and decay; absent: `lr`. The branch
    /// starts with zero values, and a fine-tune from a base without it moves it little at
    /// the base's rate. A `plain` head has no branch and ignores it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub branch_lr: Option<f64>,
    /// AdamW weight decay (1e-5).
    #[serde(default = "d_wd")]
    pub weight_decay: f32,
    /// AdamW betas (0.95, 0.999).
    #[serde(default = "d_betas")]
    pub betas: [f32; 2],
    /// AdamW epsilon (1e-8).
    #[serde(default = "d_eps")]
    pub eps: f32,
    /// Warmup as a fraction of `steps` (0.05).
    #[serde(default = "d_warmup")]
    pub warmup_ratio: f64,
    /// Decay after warmup (cosine).
    #[serde(default)]
    pub decay: Decay,
    /// Final LR as a fraction of the peak (0).
    #[serde(default)]
    pub min_lr_ratio: f64,
    /// Global gradient-norm clip (1.0); absent disables clipping.
    #[serde(default = "d_clip")]
    pub grad_clip: Option<f64>,
    /// Seed of initialization and every random draw.
    #[serde(default)]
    pub seed: u64,
    /// Write a checkpoint every N steps (and at the end).
    #[serde(default = "d_checkpoint_every")]
    pub checkpoint_every: u64,
    /// Run the foresight rollout and factorization once per training frame before training
    /// instead of once per sample per step (default true). The rollout noise is then fixed
    /// per frame.
    #[serde(default = "d_true")]
    pub precompute: bool,
    /// How each step draws its samples (default `frame`: uniformly over every frame).
    #[serde(default, skip_serializing_if = "Sampling::is_frame")]
    pub sampling: Sampling,
    /// What the loss makes of a chunk's actions past its episode's end (default `masked`).
    #[serde(default, skip_serializing_if = "PastEnd::is_masked")]
    pub past_end: PastEnd,
}

/// The loss on the actions of a chunk that runs past its episode's end. Those positions
/// always hold the episode's last action; the choice is whether they are trained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PastEnd {
    /// Left out of the loss (LeRobot's `action_is_pad`): the head learns nothing there, so a
    /// frame near an episode's end constrains only its chunk's first actions.
    #[default]
    Masked,
    /// Trained as the episode's last action repeated (GR00T's `first_last` padding). Where an
    /// episode ends in a state the expert would keep (holding a ball still, resting at a
    /// marker), the chunk's tail is then that state's action, not whatever the head
    /// extrapolates from similar frames of other episodes.
    Last,
}

impl PastEnd {
    fn is_masked(&self) -> bool {
        *self == PastEnd::Masked
    }
}

/// The loss weights of one chunk, `padded_dim` per step: 1 on the dataset's `action_dim`
/// entries of the steps the loss trains (`in_episode`'s, and with [`PastEnd::Last`] every
/// step), 0 on the head's padding.
fn push_loss_mask(
    in_episode: &[bool],
    past_end: PastEnd,
    action_dim: usize,
    padded_dim: usize,
    mask: &mut Vec<f32>,
) {
    for &inside in in_episode {
        let trained = inside || past_end == PastEnd::Last;
        mask.extend((0..padded_dim).map(|j| f32::from(u8::from(trained && j < action_dim))));
    }
}

/// How stage II draws a batch from its frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sampling {
    /// Every frame equally likely (LeRobot's and GR00T's within one dataset): long episodes
    /// get more of the steps.
    #[default]
    Frame,
    /// An episode uniformly, then one of its frames uniformly: every episode gets the same
    /// share of the steps, so a task of short episodes (the simulator's `reach`: 9 frames
    /// against `pick-place`'s 31) is not starved when the tasks have equal episode counts.
    Episode,
}

impl Sampling {
    fn is_frame(&self) -> bool {
        *self == Sampling::Frame
    }
}

fn d_one() -> usize {
    1
}
fn d_lr() -> f64 {
    1e-4
}
fn d_wd() -> f32 {
    1e-5
}
fn d_betas() -> [f32; 2] {
    [0.95, 0.999]
}
fn d_eps() -> f32 {
    1e-8
}
fn d_warmup() -> f64 {
    0.05
}
fn d_clip() -> Option<f64> {
    Some(1.0)
}
fn d_checkpoint_every() -> u64 {
    1000
}
fn d_true() -> bool {
    true
}

/// The stage-II part of a config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyTrainConfig {
    /// What to build.
    pub policy: PolicyTemplate,
    /// How to train it.
    pub train: PolicyTrainSettings,
}

/// A stage-I checkpoint opened and checked for stage II.
pub struct FrozenForesight {
    /// The file.
    pub path: PathBuf,
    /// Its SHA-256.
    pub sha256: String,
    /// The model with its statistics and the factorizer.
    pub objects: ForesightObjects,
    /// What the policy records of it.
    pub spec: ForesightSpec,
    /// Control steps between the frames it was trained on (`[train] stride`).
    pub stride: usize,
}

/// The frozen inputs of stage II: the encoder the latents came from and, for every variant
/// but `plain`, the foresight model.
pub struct Frozen {
    /// The encoder.
    pub encoder: EncoderSpec,
    /// Its identity digest (equal to the latent cache's).
    pub encoder_digest: String,
    /// The foresight model (required unless the variant is `plain`).
    pub foresight: Option<FrozenForesight>,
    /// GR00T's backbone, for a `[policy] backbone` ([`crate::backbone::load_backbone`]).
    pub backbone: Option<Arc<GrootBackbone>>,
}

impl Frozen {
    /// Only an encoder: enough for a `plain` policy, which attends to no object tokens. The
    /// encoder must be the one that made `cache`.
    pub fn encoder_only(
        encoder: EncoderSpec,
        cache: &LatentCache,
        device: &Device,
    ) -> Result<Self, TrainError> {
        let built = oflow_encoder::ImageEncoder::from_spec(&encoder, device)
            .map_err(|e| TrainError::Config(format!("building the encoder: {e}")))?;
        cache.check_encoder(built.identity())?;
        Ok(Self {
            encoder,
            encoder_digest: built.identity().digest(),
            foresight: None,
            backbone: None,
        })
    }

    pub(crate) fn foresight_sha256(&self) -> Option<&str> {
        self.foresight.as_ref().map(|f| f.sha256.as_str())
    }
}

/// Open a foresight checkpoint and check it against the latent cache stage II trains on:
/// kind and version (by the checkpoint reader), a usable `model`, `rollout` and `encoder` in
/// its config, its normalization, and the same encoder identity and latent shape as the cache.
pub fn load_foresight(
    path: &Path,
    factorizer: FactorizerConfig,
    cache: &LatentCache,
    device: &Device,
) -> Result<Frozen, TrainError> {
    let bad = |m: String| TrainError::Config(format!("{}: {m}", path.display()));
    let metadata = foresight_checkpoint::read_metadata(path)?;
    let digest = metadata
        .get("oflow.encoder_digest")
        .cloned()
        .ok_or_else(|| bad("no oflow.encoder_digest: not a stage-I checkpoint of oflow".into()))?;
    let m = cache.manifest();
    if digest != m.encoder_digest {
        return Err(bad(format!(
            "was trained on latents of encoder {digest}, but the latent cache {} was made by encoder {} ({}): stage II must use the stage-I encoder",
            cache.root().display(),
            m.encoder_digest,
            m.encoder.label
        )));
    }
    let config: serde_json::Value = serde_json::from_str(
        metadata
            .get(foresight_checkpoint::KEY_CONFIG)
            .ok_or_else(|| bad("no oflow.config".into()))?,
    )
    .map_err(|e| bad(format!("oflow.config: {e}")))?;
    let encoder: EncoderSpec = oflow_core::config::from_json_value(config["encoder"].clone())
        .map_err(|e| bad(format!("oflow.config.encoder: {e}")))?;
    let rollout: RolloutConfig = oflow_core::config::from_json_value(config["rollout"].clone())
        .map_err(|e| bad(format!("oflow.config.rollout: {e}")))?;
    let stride = config["train"]["stride"].as_u64().filter(|s| *s > 0).ok_or_else(|| {
        bad(format!(
            "oflow.config.train.stride is {}, expected the control steps between the frames stage I was trained on (>= 1)",
            config["train"]["stride"]
        ))
    })? as usize;
    let objects = ForesightObjects::load(path, factorizer, device)?;
    let model = objects.model().config().clone();
    if model.latent_dim != m.dim || model.grid != m.grid {
        return Err(bad(format!(
            "models {}x{} latents of width {}, the cache holds {}x{} of width {}",
            model.grid[0], model.grid[1], model.latent_dim, m.grid[0], m.grid[1], m.dim
        )));
    }
    let (mean, std) = objects.statistics();
    let spec = ForesightSpec {
        model,
        rollout,
        mean: mean.to_vec(),
        std: std.to_vec(),
        history: 1,
        history_stride: 0,
    };
    Ok(Frozen {
        encoder,
        encoder_digest: digest,
        foresight: Some(FrozenForesight {
            path: path.to_path_buf(),
            sha256: sha256_file(path)?,
            objects,
            spec,
            stride,
        }),
        backbone: None,
    })
}

pub(crate) struct Sample {
    pub(crate) episode: usize,
    pub(crate) frame: usize,
    pub(crate) instruction: usize,
    state: Vec<f32>,
    actions: Vec<f32>,
    mask: Vec<bool>,
}

/// Stage II's data: every (frame, action chunk) pair of a dataset, with the latents of its
/// frames in a cache made from that dataset.
pub struct PolicyData {
    cache: LatentCache,
    /// Every frame's latents when they fit in [`IN_MEMORY_BYTES`] (else read per batch).
    resident: Option<Vec<f32>>,
    pub(crate) samples: Vec<Sample>,
    /// Each non-empty episode's samples (`samples` holds them episode by episode).
    episode_ranges: Vec<std::ops::Range<usize>>,
    pub(crate) instructions: Vec<String>,
    state_dim: usize,
    action_dim: usize,
    normalization: Normalization,
    observation: ObservationSource,
    /// ψ of every sample from GR00T's backbone ([`PolicyData::compute_backbone_features`]).
    backbone_features: Option<BackboneFeatures>,
}

impl PolicyData {
    /// ψ of every sample from GR00T's backbone, for a `[policy] backbone` run: read from the
    /// table an earlier run left beside the latent cache, or computed and written there
    /// ([`BackboneFeatures::load_or_compute`]). `dataset` must be the one the data was read
    /// from. `progress` gets (frames done, frames) while computing.
    pub fn compute_backbone_features(
        &mut self,
        dataset: &LeRobotDataset,
        backbone: &GrootBackbone,
        device: &Device,
        progress: impl FnMut(usize, usize),
    ) -> Result<(), TrainError> {
        let identity = oflow_data::DatasetIdentity::of(dataset).map_err(data_err)?;
        self.cache.check_dataset(&identity)?;
        self.backbone_features = Some(BackboneFeatures::load_or_compute(
            dataset, self, backbone, device, progress,
        )?);
        Ok(())
    }

    /// The backbone features, once computed.
    pub fn backbone_features(&self) -> Option<&BackboneFeatures> {
        self.backbone_features.as_ref()
    }

    /// Read states (from `observation`'s key), actions and instructions of every episode of
    /// `dataset`, and check that `cache` was made from it.
    pub fn new(
        dataset: &LeRobotDataset,
        cache: LatentCache,
        horizon: usize,
        observation: ObservationSource,
    ) -> Result<Self, TrainError> {
        let identity = oflow_data::DatasetIdentity::of(dataset).map_err(data_err)?;
        cache.check_dataset(&identity)?;
        let state_key = observation.state_key();
        if !dataset.features().contains_key(state_key) {
            return Err(TrainError::Data(format!(
                "{}: observation = \"{}\" reads '{state_key}', which the dataset does not record \
                 (datasets collected by `oflow sim collect` record 'observation.environment_state'; \
                 re-collect older ones)",
                dataset.root().display(),
                observation.name()
            )));
        }
        let mut samples = Vec::new();
        let mut episode_ranges = Vec::new();
        let mut instructions: Vec<String> = Vec::new();
        let (mut state_rows, mut action_rows) = (Vec::new(), Vec::new());
        let (mut state_dim, mut action_dim) = (0, 0);
        for (pos, meta) in dataset.episodes().iter().enumerate() {
            let episode = dataset.read_episode_vectors(pos).map_err(data_err)?;
            let states = episode.vector(state_key).map_err(data_err)?;
            let actions = episode.vector(ACTION_KEY).map_err(data_err)?;
            let cached = cache.episode(meta.index)?;
            if cached.len() != episode.length {
                return Err(TrainError::Data(format!(
                    "episode {} has {} frames in the dataset but {} in the latent cache {}",
                    meta.index,
                    episode.length,
                    cached.len(),
                    cache.root().display()
                )));
            }
            (state_dim, action_dim) = (states.dim, actions.dim);
            state_rows.extend_from_slice(&states.data);
            action_rows.extend_from_slice(&actions.data);
            if episode.length > 0 {
                episode_ranges.push(samples.len()..samples.len() + episode.length);
            }
            for frame in 0..episode.length {
                let task = episode.task_index.get(frame).copied().unwrap_or(0).max(0) as usize;
                let text = dataset
                    .tasks()
                    .get(task)
                    .cloned()
                    .or_else(|| meta.tasks.first().cloned())
                    .unwrap_or_default();
                let instruction = match instructions.iter().position(|t| *t == text) {
                    Some(i) => i,
                    None => {
                        instructions.push(text);
                        instructions.len() - 1
                    }
                };
                let chunk = action_chunk(actions, frame, horizon);
                samples.push(Sample {
                    episode: meta.index,
                    frame,
                    instruction,
                    state: states.row(frame).to_vec(),
                    actions: chunk.actions,
                    mask: chunk.mask,
                });
            }
        }
        if samples.is_empty() {
            return Err(TrainError::Data(format!(
                "{} holds no frames to train on",
                dataset.root().display()
            )));
        }
        let normalization = Normalization {
            kind: "min_max".into(),
            state: MinMax::from_rows(&state_rows, state_dim),
            action: MinMax::from_rows(&action_rows, action_dim),
        };
        let m = cache.manifest();
        let frame_len = m.grid[0] * m.grid[1] * m.dim;
        let resident = if samples.len() * frame_len * 4 <= IN_MEMORY_BYTES {
            let mut all = Vec::with_capacity(samples.len() * frame_len);
            for meta in dataset.episodes() {
                let mut episode = cache.episode(meta.index)?;
                let frames: Vec<usize> = (0..episode.len()).collect();
                all.extend(episode.frames(&frames)?);
            }
            Some(all)
        } else {
            None
        };
        Ok(Self {
            cache,
            resident,
            samples,
            episode_ranges,
            instructions,
            state_dim,
            action_dim,
            normalization,
            observation,
            backbone_features: None,
        })
    }

    /// Training samples (frames).
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Draw `b` sample indices by `sampling` (never empty: `new` refuses a dataset without
    /// frames).
    fn draw(&self, b: usize, sampling: Sampling, rng: &mut impl Rng) -> Vec<usize> {
        draw(&self.episode_ranges, self.samples.len(), b, sampling, rng)
    }

    /// The latent cache.
    pub fn cache(&self) -> &LatentCache {
        &self.cache
    }

    /// Min-max statistics of the dataset's states and actions.
    pub fn normalization(&self) -> &Normalization {
        &self.normalization
    }

    /// Raw latents of samples and of the `frames − 1` frames before each, `stride` apart in
    /// its episode (oldest first, clamped to the episode's first frame, as at inference).
    ///
    /// # Shapes
    /// → `[B, frames, L, C]`.
    pub(crate) fn history(
        &self,
        picks: &[usize],
        frames: usize,
        stride: usize,
        device: &Device,
    ) -> Result<Tensor<4>, TrainError> {
        // Samples lie episode by episode, frame by frame: frame f − d of sample i's episode
        // is sample i − d.
        let expanded: Vec<usize> = picks
            .iter()
            .flat_map(|&i| {
                let frame = self.samples[i].frame;
                (0..frames).rev().map(move |k| i - (k * stride).min(frame))
            })
            .collect();
        let all = self.latents(&expanded, device)?;
        let [_, l, c] = all.dims();
        Ok(all.reshape([picks.len(), frames, l, c]))
    }

    /// Raw latents of samples `[B, L, C]`.
    fn latents(&self, picks: &[usize], device: &Device) -> Result<Tensor<3>, TrainError> {
        let m = self.cache.manifest();
        let l = m.grid[0] * m.grid[1];
        let frame_len = l * m.dim;
        let mut data = Vec::with_capacity(picks.len() * frame_len);
        for &i in picks {
            match &self.resident {
                // Samples are stored in dataset order, frame by frame, like `resident`.
                Some(all) => data.extend_from_slice(&all[i * frame_len..(i + 1) * frame_len]),
                None => {
                    let s = &self.samples[i];
                    data.extend(self.cache.episode(s.episode)?.frame(s.frame)?);
                }
            }
        }
        Ok(Tensor::from_data(
            TensorData::new(data, [picks.len(), l, m.dim]),
            device,
        ))
    }
}

/// `b` indices into `total` samples laid out as the consecutive, non-empty `episodes`.
fn draw(
    episodes: &[std::ops::Range<usize>],
    total: usize,
    b: usize,
    sampling: Sampling,
    rng: &mut impl Rng,
) -> Vec<usize> {
    (0..b)
        .map(|_| match sampling {
            Sampling::Frame => rng.random_range(0..total),
            Sampling::Episode => {
                let episode = rng.random_range(0..episodes.len());
                rng.random_range(episodes[episode].clone())
            }
        })
        .collect()
}

pub(crate) fn data_err(e: oflow_data::DataError) -> TrainError {
    TrainError::Data(e.to_string())
}

/// The policy spec for a template, a frozen foresight model and the data.
pub fn resolve_spec(
    template: &PolicyTemplate,
    frozen: &Frozen,
    data: &PolicyData,
) -> Result<PolicySpec, TrainError> {
    let foresight = match (&frozen.foresight, template.variant) {
        (_, Variant::Plain) => None,
        (Some(f), v) => {
            let mut spec = f.spec.clone();
            if v.uses_foresight() && template.foresight_history != 1 {
                spec.history = template.foresight_history;
                spec.history_stride = f.stride;
            }
            Some(spec)
        }
        (None, v) => {
            return Err(TrainError::Config(format!(
                "variant '{}' attends to object tokens and needs the foresight checkpoint (--foresight)",
                v.name()
            )));
        }
    };
    let m = data.cache.manifest();
    let mut vl = template.vl.clone();
    vl.width = template.head.backbone_embedding_dim;
    vl.encoder_dim = m.dim;
    let mut spec = PolicySpec {
        variant: template.variant,
        head: template.head.clone(),
        factorizer: template.factorizer.clone(),
        patch_pool: template.patch_pool,
        vl,
        encoder: frozen.encoder.clone(),
        grid: m.grid,
        foresight,
        state_dim: data.state_dim,
        state_indices: template.state_indices.clone(),
        action_dim: data.action_dim,
        embodiment: template.embodiment,
        observation: data.observation,
        object_place_dim: template.object_place_dim,
        backbone: match (&template.backbone, &frozen.backbone) {
            (None, _) => None,
            (Some(_), Some(b)) => Some(b.spec().clone()),
            (Some(folders), None) => {
                return Err(TrainError::Config(format!(
                    "[policy] backbone names GR00T's backbone in {}, but it was not loaded \
                     (Frozen::backbone, from oflow_trainer::backbone::load_backbone)",
                    folders.checkpoint.display()
                )));
            }
        },
    };
    if template.observation != data.observation {
        return Err(TrainError::Config(format!(
            "[policy] observation = \"{}\" but the data was read for \"{}\"",
            template.observation.name(),
            data.observation.name()
        )));
    }
    spec.head.objects = spec.object_branch();
    spec.validate()?;
    Ok(spec)
}

/// How to run.
#[derive(Debug, Clone, Default)]
pub struct PolicyRunOptions {
    /// Continue from the run folder's checkpoint and optimizer state.
    pub resume: bool,
    /// Start the action expert from this policy file (a `plain` or any other policy with the
    /// same head sizes) instead of its seeded initialization.
    pub init: Option<PathBuf>,
    /// Stop after this many completed steps (simulates an interruption; tests use it).
    pub stop_after: Option<u64>,
    /// With `precompute`, read the foresight's predicted frames from this file
    /// ([`crate::rollouts::write_rollouts`]) instead of rolling out (`oflow` and `no-oa`
    /// only; a file made for another foresight, dataset, history or seed is refused).
    pub rollouts: Option<PathBuf>,
}

/// One optimizer step, as logged to `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyStepReport {
    /// Steps completed (1-based).
    pub step: u64,
    /// Training loss (before the update).
    pub loss: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Learning rate of the object branch, where `[train] branch_lr` sets one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub branch_lr: Option<f64>,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Samples per second over the step (frozen stages included when not precomputed).
    pub samples_per_s: f64,
}

/// What a finished (or stopped) run reports.
#[derive(Debug, Clone)]
pub struct PolicyTrainSummary {
    /// Steps completed in total.
    pub steps: u64,
    /// Last step's loss.
    pub final_loss: f64,
    /// The policy file.
    pub checkpoint: PathBuf,
    /// Seconds spent precomputing object tokens (0 without `precompute`).
    pub precompute_s: f64,
    /// Seconds spent in optimizer steps (this invocation).
    pub train_s: f64,
    /// Steps this invocation ran.
    pub steps_run: u64,
}

/// Object tokens of every training frame, computed once.
struct Precomputed {
    tokens: Vec<f32>,
    per_sample: usize,
    count: usize,
    frames: Vec<usize>,
    levels: Vec<usize>,
}

fn to_vec(t: Tensor<3>) -> Vec<f32> {
    t.into_data()
        .try_to_vec()
        .expect("float tensors read back as f32")
}

fn optimizer(t: &PolicyTrainSettings) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_beta_1(t.betas[0])
        .with_beta_2(t.betas[1])
        .with_epsilon(t.eps)
        .with_weight_decay(t.weight_decay)
        .init()
}

/// The object branch's rate at a step whose scheduled rate is `lr`: `[train] branch_lr` on
/// the same schedule, when set and the head has a branch.
fn branch_rate(t: &PolicyTrainSettings, head: &ActionHeadConfig, lr: f64) -> Option<f64> {
    let branch = t.branch_lr.filter(|_| head.objects.is_some())?;
    Some(lr * branch / t.lr)
}

/// One step's per-parameter rates: `lr`, and `branch_lr` on the parameters whose path marks
/// them as the object branch (burn's parameter groups, matched by path as the checkpoint
/// keys are).
fn step_rates(lr: f64, branch_lr: Option<f64>) -> ModuleLearningRate {
    let mut rates = ModuleLrScheduler::new(lr);
    if let Some(branch) = branch_lr {
        rates = rates.with_group(
            ParamGroup::from_any_predicates(OBJECT_BRANCH_KEY_PARTS.to_vec()),
            branch,
        );
    }
    rates.step()
}

struct Run<'a> {
    dir: &'a Path,
    spec: &'a PolicySpec,
    metadata: BTreeMap<String, String>,
    foresight: Option<oflow_foresight::Foresight>,
}

impl Run<'_> {
    fn save(
        &self,
        head: &ActionHead,
        optim: &ModuleOptimizer,
        step: u64,
    ) -> Result<(), TrainError> {
        let mut metadata = self.metadata.clone();
        metadata.insert(checkpoint::KEY_STEP.into(), step.to_string());
        let weights = PolicyWeights {
            action_head: head.valid(),
            foresight: self.foresight.clone(),
        };
        let bytes = checkpoint::to_bytes(&weights, self.spec, &metadata)?;
        commit_checkpoint(self.dir, step, (POLICY_FILE, &bytes), optim, None)
    }

    fn restore(
        &self,
        settings: &PolicyTrainSettings,
        device: &Device,
    ) -> Result<(ActionHead, ModuleOptimizer, u64), TrainError> {
        let (state, _, optim_bytes) = read_checkpoint(self.dir, POLICY_FILE)?;
        let ckpt = self.dir.join(POLICY_FILE);
        let opt = self.dir.join(OPTIMIZER_FILE);
        let (header, saved) = checkpoint::load(&ckpt, device)?;
        let now: serde_json::Value =
            serde_json::from_str(&self.metadata[checkpoint::KEY_CONFIG]).expect("config is JSON");
        let before: serde_json::Value =
            serde_json::from_str(&header.metadata[checkpoint::KEY_CONFIG])
                .map_err(|e| TrainError::Resume(format!("{}: {e}", ckpt.display())))?;
        for key in ["policy", "train"] {
            if before.get(key) != now.get(key) {
                return Err(TrainError::Resume(format!(
                    "{}: the [{key}] section differs from the config given; resume with the run's own config ({})",
                    ckpt.display(),
                    self.dir.join("config.toml").display()
                )));
            }
        }
        for key in [
            checkpoint::KEY_FORESIGHT_SHA256,
            checkpoint::KEY_ENCODER_DIGEST,
            "oflow.dataset_sha256",
        ] {
            if header.metadata.get(key) != self.metadata.get(key) {
                return Err(TrainError::Resume(format!(
                    "{}: {key} is {:?} but this run is given {:?}",
                    ckpt.display(),
                    header.metadata.get(key),
                    self.metadata.get(key)
                )));
            }
        }
        let optim = optimizer(settings)
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(optim_bytes))
            .map_err(|e| TrainError::Resume(format!("{}: {e:?}", opt.display())))?;
        Ok((stable_param_ids(saved.action_head), optim, state.step))
    }
}

/// Train (or resume) a policy, writing into `dir`.
///
/// `resolved_config` is the whole resolved config as JSON; it is stored as `oflow.config`
/// with `policy` replaced by the resolved [`PolicySpec`] and `train` by the settings.
#[allow(clippy::too_many_arguments)]
pub fn train_policy(
    config: &PolicyTrainConfig,
    resolved_config: serde_json::Value,
    data: &PolicyData,
    frozen: &Frozen,
    dir: &Path,
    device: &Device,
    options: &PolicyRunOptions,
    mut observer: impl FnMut(&PolicyStepReport),
) -> Result<PolicyTrainSummary, TrainError> {
    let t = &config.train;
    if t.steps == 0 || t.batch_size == 0 || t.checkpoint_every == 0 {
        return Err(TrainError::Config(
            "train.steps, batch_size and checkpoint_every must be positive".into(),
        ));
    }
    for (name, value) in [("lr", Some(t.lr)), ("branch_lr", t.branch_lr)] {
        if let Some(v) = value.filter(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(TrainError::Config(format!(
                "train.{name} = {v}: expected a positive learning rate"
            )));
        }
    }
    if !(0.0..1.0).contains(&t.warmup_ratio) {
        return Err(TrainError::Config(format!(
            "train.warmup_ratio = {}: expected a fraction in [0, 1)",
            t.warmup_ratio
        )));
    }
    let spec = resolve_spec(&config.policy, frozen, data)?;
    let backbone_features = match &spec.backbone {
        None => {
            check_instruction_words(data, &spec.vl)?;
            None
        }
        Some(b) => {
            let features = data.backbone_features.as_ref().ok_or_else(|| {
                TrainError::Config(
                    "[policy] backbone: the data holds no backbone features \
                     (PolicyData::compute_backbone_features)"
                        .into(),
                )
            })?;
            if features.digest() != b.digest() || features.shape()[0] != data.len() {
                return Err(TrainError::Config(format!(
                    "the data's backbone features ({} frames, backbone {}) are not this run's \
                     ({} frames, backbone {})",
                    features.shape()[0],
                    features.digest(),
                    data.len(),
                    b.digest()
                )));
            }
            let [_, _, width] = features.shape();
            if width != spec.head.backbone_embedding_dim {
                return Err(TrainError::Config(format!(
                    "{}: the backbone's features are {width} wide (backbone_cfg.project_to_dim), \
                     [policy.head] backbone_embedding_dim is {}",
                    b.checkpoint.display(),
                    spec.head.backbone_embedding_dim
                )));
            }
            Some(features)
        }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut full = match resolved_config {
        serde_json::Value::Object(map) => map,
        _ => serde_json::Map::new(),
    };
    full.insert(
        "policy".into(),
        serde_json::to_value(&spec).expect("spec serializes"),
    );
    full.insert(
        "train".into(),
        serde_json::to_value(t).expect("settings serialize"),
    );
    let m = data.cache.manifest();
    let mut metadata = BTreeMap::from([
        (
            checkpoint::KEY_CONFIG.to_string(),
            serde_json::Value::Object(full).to_string(),
        ),
        (
            checkpoint::KEY_NORMALIZATION.to_string(),
            serde_json::to_string(&data.normalization).expect("stats serialize"),
        ),
        (
            checkpoint::KEY_ENCODER.to_string(),
            serde_json::to_string(&m.encoder).expect("identity serializes"),
        ),
        (
            checkpoint::KEY_ENCODER_DIGEST.to_string(),
            frozen.encoder_digest.clone(),
        ),
        ("oflow.dataset_sha256".to_string(), m.dataset.sha256.clone()),
    ]);
    if let Some(sha) = frozen.foresight_sha256() {
        metadata.insert(
            checkpoint::KEY_FORESIGHT_SHA256.to_string(),
            sha.to_string(),
        );
    }
    if let Some(init) = options.init.as_deref().filter(|p| p.is_dir()) {
        // A GR00T N1.5 checkpoint folder: its action head, trained outside oflow.
        metadata.insert(checkpoint::KEY_INIT_SHA256.into(), groot_init_sha256(init)?);
        metadata.insert(checkpoint::KEY_INIT_STEPS.into(), "0".into());
    } else if let Some(init) = &options.init {
        // Provenance of a continued policy: what it started from, and that file's training.
        let header = checkpoint::read_header(init)?;
        // A file without provenance (no key) counts as 0 steps; a malformed count is refused,
        // since it would silently restart the cumulative count recorded in the new policy.
        let steps = |key: &str| -> Result<u64, TrainError> {
            match header.metadata.get(key) {
                None => Ok(0),
                Some(v) => v.trim().parse().map_err(|_| {
                    TrainError::Config(format!(
                        "--init {}: metadata {key} is {v:?}, expected a non-negative integer step count",
                        init.display()
                    ))
                }),
            }
        };
        let prior = steps(checkpoint::KEY_STEP)?
            .checked_add(steps(checkpoint::KEY_INIT_STEPS)?)
            .ok_or_else(|| {
                TrainError::Config(format!(
                    "--init {}: metadata {} + {} overflows a 64-bit step count",
                    init.display(),
                    checkpoint::KEY_STEP,
                    checkpoint::KEY_INIT_STEPS
                ))
            })?;
        metadata.insert(checkpoint::KEY_INIT_SHA256.into(), sha256_file(init)?);
        metadata.insert(checkpoint::KEY_INIT_STEPS.into(), prior.to_string());
    }
    let objects = frozen
        .foresight
        .as_ref()
        .filter(|_| spec.variant != Variant::Plain)
        .map(|f| f.objects.clone());
    let frozen_device = device.clone();
    let foresight_model = objects.as_ref().map(|o| o.model().clone());
    let conditioner = Conditioner::new(&spec, objects, &frozen_device)?;
    let (history, history_stride) = (conditioner.history_frames(), conditioner.history_stride());
    let run = Run {
        dir,
        spec: &spec,
        metadata,
        foresight: foresight_model,
    };
    let train_device = device.clone().autodiff();
    let metrics_path = dir.join(METRICS_FILE);
    let (mut head, mut optim, start) = if options.resume {
        let (head, optim, step) = run.restore(t, &train_device)?;
        truncate_metrics(&metrics_path, step)?;
        (head, optim, step)
    } else {
        if dir.join(STATE_FILE).exists() {
            return Err(TrainError::Config(format!(
                "{} already holds a run: pass --resume to continue it, or choose another run folder",
                dir.display()
            )));
        }
        let mut head = spec.head.init(t.seed, &train_device)?;
        match &options.init {
            Some(dir) if dir.is_dir() => {
                let files = oflow_vl::weights::checkpoint_files(dir)?;
                oflow_action_expert::load::fill_gr00t(&mut head, &files)?;
            }
            Some(init) => {
                let header = checkpoint::init_head_from(init, &mut head)?;
                check_init(init, &header, &spec, frozen)?;
            }
            None => {}
        }
        let _ = std::fs::remove_file(&metrics_path);
        (stable_param_ids(head), optimizer(t), 0)
    };

    let started = Instant::now();
    let rollouts = match &options.rollouts {
        Some(_) if !t.precompute => {
            return Err(TrainError::Config(
                "--rollouts needs train.precompute = true (it replaces the precomputed rollouts)"
                    .into(),
            ));
        }
        Some(path) => Some(RolloutsFile::open(path, &spec, t.seed, data, frozen)?),
        None => None,
    };
    let precomputed = if t.precompute && spec.variant != Variant::Plain {
        Some(precompute(
            &conditioner,
            data,
            t.seed,
            rollouts,
            &frozen_device,
        )?)
    } else {
        None
    };
    let precompute_s = if precomputed.is_some() {
        started.elapsed().as_secs_f64()
    } else {
        0.0
    };

    let warmup = (t.warmup_ratio * t.steps as f64).round() as u64;
    let schedule = LrSchedule {
        lr: t.lr,
        warmup_steps: warmup,
        decay: t.decay,
        min_lr_ratio: t.min_lr_ratio,
        total_steps: t.steps,
    };
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(io(&metrics_path))?;
    let times = TimeSampler::gr00t();
    let (h, a, s) = (
        spec.head.action_horizon,
        spec.head.action_dim,
        spec.head.max_state_dim,
    );
    let mut last_loss = f64::NAN;
    let mut completed = start;
    let mut saved = options.resume.then_some(start);
    let train_started = Instant::now();
    for step in start..t.steps {
        let step_started = Instant::now();
        let lr = schedule.at(step);
        let b = t.batch_size;
        let mut pick_rng = rng_for(t.seed, step, Stream::Batch);
        let picks = data.draw(b, t.sampling, &mut pick_rng);
        // One read of the frames the object tokens need (the current one alone when they
        // were precomputed); the VL tokens read the current frame of it.
        let frames = if precomputed.is_some() { 1 } else { history };
        let window = data.history(&picks, frames, history_stride, &frozen_device)?;
        let latents = current_frame(window.clone());
        let instructions: Vec<&str> = picks
            .iter()
            .map(|&i| data.instructions[data.samples[i].instruction].as_str())
            .collect();
        let vl = match backbone_features {
            Some(features) => features.batch(&picks, &frozen_device)?,
            None => conditioner.vl(latents, &instructions)?,
        };
        let objects = match &precomputed {
            Some(p) => Some(p.batch(&picks, &train_device)),
            None => conditioner
                .objects(window, &mut rng_for(t.seed, step, Stream::Sampling))?
                .0
                .map(|o| ObjectTokens {
                    tokens: move_to(o.tokens, &train_device),
                    ..o
                }),
        };
        let mut states = Vec::with_capacity(b * s);
        let mut actions = Vec::with_capacity(b * h * a);
        let mut mask = Vec::with_capacity(b * h * a);
        for &i in &picks {
            let sample = &data.samples[i];
            spec.push_model_state(&data.normalization.state, &sample.state, &mut states);
            for row in sample.actions.chunks_exact(data.action_dim) {
                data.normalization.action.push_padded(row, a, &mut actions);
            }
            push_loss_mask(&sample.mask, t.past_end, data.action_dim, a, &mut mask);
        }
        let tensor = |v: Vec<f32>, shape: [usize; 3]| {
            Tensor::<3>::from_data(TensorData::new(v, shape), &train_device)
        };
        let ids = Tensor::<1, Int>::from_data(
            TensorData::new(vec![spec.embodiment as i64; b], [b]),
            &train_device,
        );
        let cond = head.condition(
            move_to(vl.tokens, &train_device),
            Some(Tensor::from_data(vl.mask.into_data(), &train_device)),
            tensor(states, [b, 1, s]),
            ids,
            objects,
        )?;
        let noise = tensor(
            gaussian(&mut rng_for(t.seed, step, Stream::Noise), b * h * a),
            [b, h, a],
        );
        let tau = times.sample(&mut rng_for(t.seed, step, Stream::Time), b);
        let loss = head.loss(
            tensor(actions, [b, h, a]),
            tensor(mask, [b, h, a]),
            noise,
            &tau,
            &cond,
        )?;
        let value = loss.clone().into_scalar::<f32>() as f64;
        if !value.is_finite() {
            return Err(TrainError::NonFinite {
                step: step + 1,
                loss: value,
                checkpoint: saved.map(|step| (dir.join(POLICY_FILE), step)),
            });
        }
        let mut grads = GradientsParams::from_grads(loss.backward(), &head);
        let grad_norm = average_and_clip(&head, &mut grads, 1, t.grad_clip);
        let branch_lr = branch_rate(t, &spec.head, lr);
        head = optim.step(step_rates(lr, branch_lr), head, grads);
        completed = step + 1;
        last_loss = value;
        let report = PolicyStepReport {
            step: completed,
            loss: value,
            lr,
            branch_lr,
            grad_norm,
            samples_per_s: b as f64 / step_started.elapsed().as_secs_f64().max(1e-9),
        };
        append_metrics(&mut metrics, &metrics_path, &report)?;
        observer(&report);
        let (save, stop) = after_step(completed, t.checkpoint_every, t.steps, options.stop_after);
        if save {
            run.save(&head, &optim, completed)?;
            saved = Some(completed);
        }
        if stop {
            break;
        }
    }
    metrics.flush().map_err(io(&metrics_path))?;
    Ok(PolicyTrainSummary {
        steps: completed,
        final_loss: last_loss,
        checkpoint: dir.join(POLICY_FILE),
        precompute_s,
        train_s: train_started.elapsed().as_secs_f64(),
        steps_run: completed - start,
    })
}

/// What a policy started from a GR00T checkpoint folder records as its `--init` hash: the
/// SHA-256 of the shard index (which names every shard), or of the single weight file.
fn groot_init_sha256(dir: &Path) -> Result<String, TrainError> {
    let index = dir.join("model.safetensors.index.json");
    if index.is_file() {
        return Ok(sha256_file(&index)?);
    }
    let files = oflow_vl::weights::checkpoint_files(dir)?;
    Ok(sha256_file(&files[0])?)
}

/// The stand-in reads an instruction's first `max_words` words and drops the rest, so an
/// instruction of the training data longer than that would be learned without its tail (in
/// `conveyor-pick`'s 14 words, the zone's color is the 13th).
fn check_instruction_words(data: &PolicyData, vl: &StandInConfig) -> Result<(), TrainError> {
    let longest = data
        .instructions
        .iter()
        .map(|text| (oflow_vl::words(text), text))
        .max_by_key(|(words, _)| words.len());
    match longest {
        Some((words, text)) if words.len() > vl.max_words => Err(TrainError::Config(format!(
            "[policy] vl.max_words = {}, but the instruction \"{text}\" of the dataset '{}' has {} words: \
             the stand-in would never read \"{}\"; set vl.max_words to at least {}",
            vl.max_words,
            data.cache.manifest().dataset.name,
            words.len(),
            words[vl.max_words..].join(" "),
            words.len()
        ))),
        _ => Ok(()),
    }
}

/// `--init` must come from a policy for the same robot and encoder; one that attended to
/// object tokens must also have been trained with the same foresight checkpoint.
fn check_init(
    path: &Path,
    header: &checkpoint::PolicyHeader,
    spec: &PolicySpec,
    frozen: &Frozen,
) -> Result<(), TrainError> {
    let init = &header.spec;
    if init.state_dim != spec.state_dim || init.action_dim != spec.action_dim {
        return Err(TrainError::Config(format!(
            "--init {}: its policy has state_dim {} and action_dim {}, the data has {} and {}",
            path.display(),
            init.state_dim,
            init.action_dim,
            spec.state_dim,
            spec.action_dim
        )));
    }
    // The head learned what these inputs mean: a state read at other indices, or image tokens
    // from another frozen stand-in, would load without a shape error and silently mislead it.
    if init.state_indices != spec.state_indices {
        let read =
            |i: &Option<Vec<usize>>| i.as_ref().map_or("all".to_string(), |i| format!("{i:?}"));
        return Err(TrainError::Config(format!(
            "--init {}: its policy reads the state at indices {}, this run's [policy] state_indices gives {}",
            path.display(),
            read(&init.state_indices),
            read(&spec.state_indices)
        )));
    }
    // A longer word window only adds word tokens: every word the base read, it reads in the
    // same slot with the same frozen embedding, and no weight depends on the window. A word
    // slot code may be added to a base without one (every table but the code is unchanged,
    // and the run learns to read the order); once there, it must stay as it is.
    let same_vl = StandInConfig {
        max_words: spec.vl.max_words,
        word_position_dim: spec.vl.word_position_dim,
        ..init.vl.clone()
    } == spec.vl
        && spec.vl.max_words >= init.vl.max_words
        && (init.vl.word_position_dim == 0
            || init.vl.word_position_dim == spec.vl.word_position_dim);
    if init.backbone.as_ref().map(GrootBackboneSpec::digest)
        != spec.backbone.as_ref().map(GrootBackboneSpec::digest)
    {
        let name = |b: &Option<GrootBackboneSpec>| {
            b.as_ref().map_or("the VL stand-in".to_string(), |b| {
                format!(
                    "GR00T's backbone in {} ({})",
                    b.checkpoint.display(),
                    b.digest()
                )
            })
        };
        return Err(TrainError::Config(format!(
            "--init {}: its policy read ψ from {}, this run's from {} ([policy] backbone must match)",
            path.display(),
            name(&init.backbone),
            name(&spec.backbone)
        )));
    }
    if !same_vl || init.observation != spec.observation {
        return Err(TrainError::Config(format!(
            "--init {}: its policy saw {} through the VL stand-in {:?}, this run gives {} through {:?} ([policy] vl and observation must match; only vl.max_words may grow, and vl.word_position_dim be added to a policy without one)",
            path.display(),
            init.observation.name(),
            init.vl,
            spec.observation.name(),
            spec.vl
        )));
    }
    // A plain head never saw object tokens, so which foresight model was at hand is moot.
    if init.variant != Variant::Plain {
        let theirs = header.metadata.get(checkpoint::KEY_FORESIGHT_SHA256);
        if theirs.map(String::as_str) != frozen.foresight_sha256() {
            return Err(TrainError::Config(format!(
                "--init {}: it was trained with the foresight checkpoint of sha256 {}, but this run is given {}",
                path.display(),
                theirs.map_or("(none)", String::as_str),
                frozen
                    .foresight
                    .as_ref()
                    .map_or("none".to_string(), |f| format!(
                        "{} (sha256 {})",
                        f.path.display(),
                        f.sha256
                    ))
            )));
        }
    }
    if header.metadata.get(checkpoint::KEY_ENCODER_DIGEST) != Some(&frozen.encoder_digest) {
        return Err(TrainError::Config(format!(
            "--init {}: it was trained on latents of encoder {:?}, this run uses {}",
            path.display(),
            header.metadata.get(checkpoint::KEY_ENCODER_DIGEST),
            frozen.encoder_digest
        )));
    }
    Ok(())
}

fn move_to(t: Tensor<3>, device: &Device) -> Tensor<3> {
    Tensor::from_data(t.into_data(), device)
}

/// Batch `k` of the precomputation (frames `picks`): the conditioner's history window and
/// the batch's noise. The noise depends on `seed` and `k` alone, so the trainer's own
/// precomputation and the shared rollouts (`crate::rollouts`) draw the same.
///
/// # Shapes
/// → history `[B, frames, L, C]`.
pub(crate) fn precompute_batch(
    conditioner: &Conditioner,
    data: &PolicyData,
    picks: &[usize],
    seed: u64,
    k: usize,
    device: &Device,
) -> Result<(Tensor<4>, ChaCha8Rng), TrainError> {
    let history = data.history(
        picks,
        conditioner.history_frames(),
        conditioner.history_stride(),
        device,
    )?;
    Ok((history, rng_for(seed, k as u64, Stream::Sampling)))
}

fn precompute(
    conditioner: &Conditioner,
    data: &PolicyData,
    seed: u64,
    mut rollouts: Option<RolloutsFile>,
    device: &Device,
) -> Result<Precomputed, TrainError> {
    let n = data.samples.len();
    let mut tokens = Vec::new();
    let mut layout = None;
    let all: Vec<usize> = (0..n).collect();
    for (k, picks) in all.chunks(PRECOMPUTE_BATCH).enumerate() {
        let objects = if conditioner.variant().uses_foresight() {
            // The rollouts of batch k, read or rolled out (the same noise either way).
            let predicted = match &mut rollouts {
                Some(file) => file.read(picks[0], picks.len(), device)?,
                None => roll_out(conditioner, data, picks, seed, k, device)?,
            };
            conditioner.objects_from_rollout(predicted)?
        } else {
            let (history, mut noise) = precompute_batch(conditioner, data, picks, seed, k, device)?;
            let (objects, _) = conditioner.objects(history, &mut noise)?;
            objects.expect("a variant with object tokens")
        };
        let [_, per, c] = objects.tokens.dims();
        layout.get_or_insert((per * c, objects.frames.clone(), objects.levels.clone(), per));
        tokens.extend(to_vec(objects.tokens));
    }
    let (per_sample, frames, levels, count) = layout.expect("at least one sample");
    Ok(Precomputed {
        tokens,
        per_sample,
        count,
        frames,
        levels,
    })
}

impl Precomputed {
    fn batch(&self, picks: &[usize], device: &Device) -> ObjectTokens {
        let mut data = Vec::with_capacity(picks.len() * self.per_sample);
        for &i in picks {
            data.extend_from_slice(&self.tokens[i * self.per_sample..(i + 1) * self.per_sample]);
        }
        let c = self.per_sample / self.count;
        ObjectTokens {
            tokens: Tensor::from_data(TensorData::new(data, [picks.len(), self.count, c]), device),
            frames: self.frames.clone(),
            levels: self.levels.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// One AdamW step moves every element with a gradient by exactly its rate (`m̂/√v̂ = ±1`),
    /// so the step shows which rate each parameter got. At the first step only the branch's
    /// values have a gradient (its keys act through values that are still zero).
    #[test]
    fn branch_lr_reaches_the_object_branch_and_only_it() {
        let device = Device::flex().autodiff();
        let config = ActionHeadConfig {
            action_dim: 3,
            action_horizon: 4,
            max_state_dim: 5,
            hidden_size: 16,
            input_embedding_dim: 16,
            backbone_embedding_dim: 8,
            max_num_embodiments: 1,
            num_target_vision_tokens: 2,
            max_seq_len: 8,
            dit_layers: 2,
            dit_heads: 2,
            dit_head_dim: 8,
            vl_layers: 1,
            vl_heads: 2,
            vl_head_dim: 4,
            num_inference_timesteps: 2,
            num_timestep_buckets: 1000,
            objects: Some(oflow_action_expert::ObjectBranchConfig {
                latent_dim: 6,
                frames: 2,
                levels: 2,
            }),
        };
        let head = stable_param_ids(config.init(0, &device).unwrap());
        let normal = |shape: [usize; 3], seed: u64| {
            Tensor::<3>::from_data(
                TensorData::new(
                    gaussian(&mut rng_for(seed, 0, Stream::Noise), shape.iter().product()),
                    shape,
                ),
                &device,
            )
        };
        let objects = ObjectTokens {
            tokens: normal([2, 4, 6], 1),
            frames: vec![0, 0, 1, 1],
            levels: vec![0, 1, 0, 1],
        };
        let ids = Tensor::<1, Int>::from_data(TensorData::new(vec![0i64; 2], [2]), &device);
        let cond = head
            .condition(
                normal([2, 3, 8], 2),
                None,
                normal([2, 1, 5], 3),
                ids,
                Some(objects),
            )
            .unwrap();
        let mask = Tensor::<3>::ones([2, 4, 3], &device);
        let loss = head
            .loss(
                normal([2, 4, 3], 4),
                mask,
                normal([2, 4, 3], 5),
                &[0.3, 0.7],
                &cond,
            )
            .unwrap();
        let grads = GradientsParams::from_grads(loss.backward(), &head);
        let values = |h: &ActionHead| {
            let branch = h.model.transformer_blocks[0].objects.as_ref().unwrap();
            (
                branch.to_v_obj.weight.val().inner(),
                h.model.proj_out_2.weight.val().inner(),
            )
        };
        let (branch_before, rest_before) = values(&head);
        let settings: PolicyTrainSettings = serde_json::from_str(
            r#"{"steps": 1, "batch_size": 1, "lr": 1e-3, "branch_lr": 5e-2, "weight_decay": 0.0}"#,
        )
        .unwrap();
        let (base, branch) = (1e-4, branch_rate(&settings, &config, 1e-4).unwrap());
        assert!((branch - 5e-3).abs() < 1e-12, "{branch}");
        let head = optimizer(&settings).step(step_rates(base, Some(branch)), head, grads);
        let (branch_after, rest_after) = values(&head);
        let moved = |a: Tensor<2>, b: Tensor<2>| (a - b).abs().max().into_scalar::<f32>() as f64;
        let branch_moved = moved(branch_after, branch_before);
        let rest_moved = moved(rest_after, rest_before);
        assert!(
            (branch_moved - branch).abs() < 0.01 * branch,
            "{branch_moved}"
        );
        assert!((rest_moved - base).abs() < 0.01 * base, "{rest_moved}");
    }

    #[test]
    fn branch_rate_follows_the_schedule_and_needs_a_branch() {
        let settings = |extra: &str| -> PolicyTrainSettings {
            serde_json::from_str(&format!(
                r#"{{"steps": 1, "batch_size": 1, "lr": 1e-4{extra}}}"#
            ))
            .unwrap()
        };
        let with_branch = ActionHeadConfig {
            objects: Some(oflow_action_expert::ObjectBranchConfig {
                latent_dim: 6,
                frames: 1,
                levels: 1,
            }),
            ..ActionHeadConfig::default()
        };
        let plain = ActionHeadConfig::default();
        // Half-way through warmup the branch runs at half its peak, like the rest.
        let r = branch_rate(&settings(r#", "branch_lr": 1e-3"#), &with_branch, 0.5e-4).unwrap();
        assert!((r - 0.5e-3).abs() < 1e-15, "{r}");
        assert_eq!(
            branch_rate(&settings(r#", "branch_lr": 1e-3"#), &plain, 1e-4),
            None
        );
        assert_eq!(branch_rate(&settings(""), &with_branch, 1e-4), None);
    }

    #[test]
    fn episode_sampling_gives_every_episode_the_same_share() {
        // One 1-frame episode beside a 31-frame one: by frame the short one gets 1/32 of the
        // draws, by episode 1/2.
        let episodes = [0..1, 1..32];
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let share = |sampling, rng: &mut ChaCha8Rng| {
            let picks = draw(&episodes, 32, 20_000, sampling, rng);
            assert!(picks.iter().all(|&i| i < 32));
            picks.iter().filter(|&&i| i == 0).count() as f64 / picks.len() as f64
        };
        let by_frame = share(Sampling::Frame, &mut rng);
        let by_episode = share(Sampling::Episode, &mut rng);
        assert!((by_frame - 1.0 / 32.0).abs() < 0.005, "{by_frame}");
        assert!((by_episode - 0.5).abs() < 0.02, "{by_episode}");
    }

    #[test]
    fn past_end_masks_or_trains_the_chunk_tail() {
        let in_episode = [true, true, false];
        let mut masked = Vec::new();
        push_loss_mask(&in_episode, PastEnd::Masked, 2, 3, &mut masked);
        assert_eq!(masked, [1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        let mut last = Vec::new();
        push_loss_mask(&in_episode, PastEnd::Last, 2, 3, &mut last);
        assert_eq!(last, [1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0]);
        #[derive(Deserialize)]
        struct T {
            #[serde(default)]
            past_end: PastEnd,
        }
        let t: T = serde_json::from_str("{}").unwrap();
        assert_eq!(t.past_end, PastEnd::Masked);
        let t: T = serde_json::from_str(r#"{"past_end": "last"}"#).unwrap();
        assert_eq!(t.past_end, PastEnd::Last);
    }

    #[test]
    fn sampling_defaults_to_frame_and_reads_episode() {
        #[derive(Deserialize)]
        struct T {
            #[serde(default)]
            sampling: Sampling,
        }
        let t: T = serde_json::from_str("{}").unwrap();
        assert_eq!(t.sampling, Sampling::Frame);
        let t: T = serde_json::from_str(r#"{"sampling": "episode"}"#).unwrap();
        assert_eq!(t.sampling, Sampling::Episode);
        let err = serde_json::from_str::<T>(r#"{"sampling": "task"}"#)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("episode"), "{err}");
    }
}
