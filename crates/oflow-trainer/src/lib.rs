//! oflow's training loops. Stage 0 ([`stage0`]) trains a DINOv2-architecture encoder by
//! masked-image modelling on decoded frames and exports it as a Hugging Face folder, for when no
//! pretrained DINOv2 weights exist. Stage I ([`stage1`]) trains the foresight model on a latent cache:
//! AdamW (weight decay 0 by default), linear warmup then cosine or constant LR, global
//! gradient-norm clipping, gradient accumulation, an optional EMA of the weights ([`ema`]),
//! atomic checkpoints every N steps, exact resume (model, EMA, optimizer state and every random
//! draw), `metrics.jsonl`, and a stop with a clear message on a non-finite loss. Stage II
//! ([`stage2`]) trains the action expert of a policy on (frame, action chunk) pairs with the
//! foresight model and ψ frozen (the VL stand-in, or GR00T N1.5's backbone with its features
//! computed once per frame by [`backbone`]; GR00T's AdamW recipe, Beta(1.5, 1) times,
//! optional prototype precomputation, `--init` from a pretrained policy or a GR00T N1.5
//! checkpoint folder's action head) and writes a self-contained `policy.safetensors`; it
//! resumes like stage I.
//!
//! What it does not do: parse argv, collect or encode data, or draw progress bars; callers
//! (the `oflow` CLI, xtask) do that and pass an observer for progress.
//!
//! # Example
//!
//! ```
//! use oflow_trainer::schedule::{Decay, LrSchedule};
//!
//! let schedule = LrSchedule { lr: 1e-4, warmup_steps: 100, decay: Decay::Cosine, min_lr_ratio: 0.0, total_steps: 1000 };
//! assert_eq!(schedule.at(99), 1e-4);
//! assert!(schedule.at(999) < 1e-6);
//! ```

pub mod backbone;
pub mod ema;
pub mod rollouts;
pub mod schedule;
pub mod stage0;
pub mod stage1;
pub mod stage2;
pub mod tubes;

use std::path::PathBuf;

pub use stage1::{
    ForesightTrainConfig, RunOptions, StepReport, TrainSettings, TrainSummary, train_foresight,
};
pub use tubes::TubeSampler;

/// Training errors.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Settings that cannot work.
    #[error("{0}")]
    Config(String),
    /// The data cannot supply what the config asks for.
    #[error("{0}")]
    Data(String),
    /// A run folder cannot be resumed.
    #[error("cannot resume: {0}")]
    Resume(String),
    /// The loss stopped being a finite number.
    #[error("step {step}: the loss is {loss}; training stopped before updating the weights{}", match checkpoint { Some((p, s)) => format!(", the last good checkpoint is {} (step {s})", p.display()), None => ", and no checkpoint had been written yet".to_string() })]
    NonFinite {
        /// The step whose loss was not finite.
        step: u64,
        /// The value.
        loss: f64,
        /// The last checkpoint on disk and its step, if any.
        checkpoint: Option<(PathBuf, u64)>,
    },
    /// A file could not be read or written.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The model refused its input or a checkpoint.
    #[error(transparent)]
    Model(#[from] oflow_foresight::ForesightError),
    /// The latent cache failed.
    #[error(transparent)]
    Latents(#[from] oflow_latents::LatentError),
    /// The policy refused its parts or a checkpoint.
    #[error(transparent)]
    Policy(#[from] oflow_policy::PolicyError),
    /// The action expert refused its input.
    #[error(transparent)]
    ActionExpert(#[from] oflow_action_expert::ActionExpertError),
    /// The VL stand-in refused its input.
    #[error(transparent)]
    Vl(#[from] oflow_vl::VlError),
    /// An artifact could not be written.
    #[error(transparent)]
    Artifact(#[from] oflow_core::artifact::ArtifactError),
}
