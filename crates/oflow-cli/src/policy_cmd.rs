//! `oflow train-policy` (stage II: open the data and the frozen foresight checkpoint, train
//! the action expert, write `policy.safetensors`) and `oflow eval` (closed-loop success in
//! the simulator, many episodes stepped in lockstep with batched policy calls).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use oflow_data::LeRobotDataset;
use oflow_encoder::{ImageEncoder, RgbRef};
use oflow_latents::{EncodeOptions, LatentCache, LatentDtype, encode_dataset};
use oflow_policy::ensemble::TemporalEnsemble;
use oflow_policy::{Latency, LoadOptions, ObservationSource, Policy, PolicyInput};
use oflow_sim::{ENV_STATE_DIM, Env, EnvConfig, Perturbation, PerturbationKind, STATE_DIM};
use oflow_trainer::stage2::{
    Frozen, PolicyData, PolicyRunOptions, PolicyTemplate, PolicyTrainConfig, PolicyTrainSettings,
    load_foresight, train_policy,
};
use serde::{Deserialize, Serialize};
use serde_json::json;

/// `[data]` of a stage-II config; absent: the dataset and latent cache of the foresight run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct PolicyDataSection {
    /// A LeRobot dataset (relative paths: to the config file).
    pub dataset: Option<PathBuf>,
    /// Its latent cache (default `RUN/latents`, built with the foresight run's encoder).
    pub cache: Option<PathBuf>,
    /// Camera to encode when the dataset has several.
    pub camera: Option<String>,
}

/// `[foresight]`: the frozen stage-I checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ForesightSection {
    /// `foresight.safetensors` (relative: to the config file; `--foresight` overrides it).
    pub checkpoint: Option<PathBuf>,
}

/// A whole stage-II config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyRunConfig {
    /// Data (optional).
    #[serde(default)]
    pub data: PolicyDataSection,
    /// The foresight checkpoint.
    #[serde(default)]
    pub foresight: ForesightSection,
    /// The policy to build.
    pub policy: PolicyTemplate,
    /// Optimization.
    pub train: PolicyTrainSettings,
}

impl PolicyRunConfig {
    fn load(path: &Path) -> Result<Self> {
        let mut config: Self = oflow_core::config::load_toml(path)?;
        let base = path.parent().unwrap_or(Path::new(""));
        for p in [
            &mut config.data.dataset,
            &mut config.data.cache,
            &mut config.foresight.checkpoint,
        ]
        .into_iter()
        .flatten()
        {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        }
        if config.data.cache.is_some() && config.data.dataset.is_none() {
            bail!(
                "{}: [data] names a cache but no dataset; give both, or neither to use the foresight run's",
                path.display()
            );
        }
        Ok(config)
    }
}

/// What stage II reads: the config, the frozen stages and the data (shared by
/// `train-policy` and `precompute-rollouts`).
#[derive(Args)]
pub struct PolicyInputArgs {
    /// Stage-II config (configs/smoke-policy.toml, configs/demo-policy.toml).
    #[arg(long)]
    config: PathBuf,
    /// The frozen foresight checkpoint (overrides `[foresight] checkpoint`).
    #[arg(long)]
    foresight: Option<PathBuf>,
    /// For a `plain` policy without --foresight: the encoder of the latents (a TOML file with
    /// an `[encoder]` table, e.g. configs/encoders/pixel-patch.toml).
    #[arg(long)]
    encoder: Option<PathBuf>,
    /// Train on this LeRobot dataset (overrides `[data] dataset`).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Its latent cache (overrides `[data] cache`; built if missing).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Override `[policy] variant` (oflow, no-foresight, no-oa, plain).
    #[arg(long)]
    variant: Option<String>,
    /// Override `[policy] observation`: `camera`, or `environment-state` (the privileged
    /// diagnostic: a `plain` head on `observation.environment_state`, images masked; its
    /// success bounds what the head and recipe can do and is never a camera result).
    #[arg(long)]
    observation: Option<String>,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

#[derive(Args)]
pub struct TrainPolicyArgs {
    #[command(flatten)]
    inputs: PolicyInputArgs,
    /// Run folder (default: `runs/<config name>`).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Start the action expert from this policy file (the paper fine-tunes a pretrained head).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Override `[train] steps`.
    #[arg(long)]
    steps: Option<u64>,
    /// Override `[train] lr` (fine-tuning from --init usually wants GR00T's 1e-4).
    #[arg(long)]
    lr: Option<f64>,
    /// Override `[train] branch_lr`: the object branch's peak rate (it starts at zero, and a
    /// fine-tune from a `plain` base that lacks it may want it faster than --lr).
    #[arg(long)]
    branch_lr: Option<f64>,
    /// Override `[train] precompute`.
    #[arg(long)]
    precompute: Option<bool>,
    /// Read the foresight's predicted frames from this file (written by `oflow
    /// precompute-rollouts` for the same config, foresight and data) instead of rolling out:
    /// `oflow` and `no-oa` roll out the same frames with the same noise, so one file serves
    /// both. The policy is the one the run would train without it.
    #[arg(long)]
    rollouts: Option<PathBuf>,
    /// Continue the run in --run-dir from its last checkpoint.
    #[arg(long)]
    resume: bool,
}

#[derive(Args)]
pub struct PrecomputeRolloutsArgs {
    #[command(flatten)]
    inputs: PolicyInputArgs,
    /// The rollouts file to write (replaced only once the new one is complete).
    #[arg(long)]
    out: PathBuf,
    /// Threads to roll out on (default: every core).
    #[arg(long)]
    threads: Option<usize>,
}

/// The dataset and cache of stage II: the config's, or those of the foresight run.
fn data_paths(
    config: &PolicyRunConfig,
    foresight: Option<&Path>,
    run_dir: Option<&Path>,
) -> Result<(PathBuf, PathBuf)> {
    if let Some(dataset) = &config.data.dataset {
        let cache = match (&config.data.cache, run_dir) {
            (Some(cache), _) => cache.clone(),
            (None, Some(run_dir)) => run_dir.join("latents"),
            (None, None) => bail!(
                "{}: name its latent cache with --cache DIR (`oflow encode-dataset` builds one)",
                dataset.display()
            ),
        };
        return Ok((dataset.clone(), cache));
    }
    let Some(foresight) = foresight else {
        bail!("without a foresight checkpoint, name the data: --dataset DIR (and --cache DIR)");
    };
    let metadata = oflow_foresight::checkpoint::read_metadata(foresight)?;
    let stage1: serde_json::Value = serde_json::from_str(
        metadata
            .get(oflow_foresight::checkpoint::KEY_CONFIG)
            .map(String::as_str)
            .unwrap_or("{}"),
    )
    .with_context(|| format!("{}: oflow.config", foresight.display()))?;
    let dir = foresight.parent().unwrap_or(Path::new("."));
    let path = |key: &str, default: &str| {
        stage1["data"][key]
            .as_str()
            .map(PathBuf::from)
            .unwrap_or_else(|| dir.join(default))
    };
    Ok((path("dataset", "data"), path("cache", "latents")))
}

/// The config with the command line's overrides, read before anything else is opened.
fn load_config(inputs: &PolicyInputArgs) -> Result<PolicyRunConfig> {
    let mut config = PolicyRunConfig::load(&inputs.config)?;
    if let Some(o) = &inputs.observation {
        config.policy.observation = o.parse().with_context(|| format!("--observation {o}"))?;
    }
    if let Some(v) = &inputs.variant {
        config.policy.variant = v.parse()?;
    }
    if let Some(f) = &inputs.foresight {
        config.foresight.checkpoint = Some(f.clone());
    }
    if let Some(d) = &inputs.dataset {
        config.data.dataset = Some(d.clone());
        config.data.cache = inputs.cache.clone();
    } else if inputs.cache.is_some() {
        bail!("--cache needs --dataset (the dataset the cache was made from)");
    }
    Ok(config)
}

/// Stage II's data (its latents built if missing, when there is a run folder to hold them)
/// and frozen stages.
struct Stage2Inputs {
    dataset_dir: PathBuf,
    data: PolicyData,
    frozen: Frozen,
    device: burn::tensor::Device,
}

/// The encoder a `plain` policy names with `--encoder` instead of a foresight checkpoint;
/// refuses every other variant without one.
fn plain_encoder(
    config: &PolicyRunConfig,
    inputs: &PolicyInputArgs,
) -> Result<Option<oflow_encoder::EncoderSpec>> {
    match (
        &config.foresight.checkpoint,
        config.policy.variant,
        &inputs.encoder,
    ) {
        (Some(_), _, _) => Ok(None),
        (None, oflow_policy::Variant::Plain, Some(file)) => {
            Ok(Some(oflow_encoder::EncoderSpec::from_file(file)?))
        }
        _ => bail!(
            "{}: no foresight checkpoint: pass --foresight RUN/foresight.safetensors or set [foresight] checkpoint (a plain policy may instead name --encoder FILE and --dataset DIR)",
            inputs.config.display()
        ),
    }
}

/// The data and frozen stages of a stage-II config; `backbone`: load GR00T's backbone of a
/// `[policy] backbone` and compute its features of every frame (training needs them, the
/// foresight rollouts do not).
fn open_inputs(
    config: &PolicyRunConfig,
    inputs: &PolicyInputArgs,
    plain_encoder: Option<oflow_encoder::EncoderSpec>,
    run_dir: Option<&Path>,
    backbone: bool,
) -> Result<Stage2Inputs> {
    let device = oflow_core::device::parse_device(&inputs.device)?;
    let foresight_path = config.foresight.checkpoint.clone();
    if let Some(path) = &foresight_path {
        // Refuse a wrong file before its folder is searched for data.
        let metadata = oflow_foresight::checkpoint::read_metadata(path)?;
        let kind = metadata
            .get(oflow_foresight::checkpoint::KEY_KIND)
            .map_or("", String::as_str);
        if kind != oflow_foresight::checkpoint::KIND {
            bail!(
                "{}: oflow.kind is '{kind}', expected 'foresight': --foresight takes a stage-I checkpoint (RUN/foresight.safetensors)",
                path.display()
            );
        }
    }
    let (dataset_dir, cache_dir) = data_paths(config, foresight_path.as_deref(), run_dir)?;
    let dataset = LeRobotDataset::open(&dataset_dir)?;
    let cache = if cache_dir.exists() {
        LatentCache::open(&cache_dir)?
    } else if run_dir.is_none() {
        bail!(
            "the latent cache {} does not exist: build it with `oflow encode-dataset` (or train once, which builds it)",
            cache_dir.display()
        );
    } else {
        // A dataset of its own: encode it with the foresight run's encoder.
        let spec = match (&plain_encoder, &foresight_path) {
            (Some(spec), _) => spec.clone(),
            (None, Some(path)) => {
                let metadata = oflow_foresight::checkpoint::read_metadata(path)?;
                let stage1: serde_json::Value = serde_json::from_str(
                    metadata
                        .get(oflow_foresight::checkpoint::KEY_CONFIG)
                        .map(String::as_str)
                        .unwrap_or("{}"),
                )?;
                oflow_core::config::from_json_value(stage1["encoder"].clone())
                    .map_err(|e| anyhow::anyhow!("{}: oflow.config.encoder: {e}", path.display()))?
            }
            (None, None) => unreachable!("checked by plain_encoder"),
        };
        let encoder = ImageEncoder::from_spec(&spec, &device)?;
        let options = EncodeOptions {
            camera: config.data.camera.clone(),
            dtype: LatentDtype::F16,
            ..Default::default()
        };
        let bar = crate::progress(dataset.num_frames() as u64, "encode");
        encode_dataset(&dataset, &encoder, &device, &cache_dir, &options, |p| {
            bar.set_position(p.frames_done as u64)
        })?;
        bar.finish_and_clear();
        LatentCache::open(&cache_dir)?
    };
    let mut data = PolicyData::new(
        &dataset,
        cache,
        config.policy.head.action_horizon,
        config.policy.observation,
    )?;
    let mut frozen = match (&foresight_path, plain_encoder) {
        (Some(path), _) => load_foresight(
            path,
            config.policy.factorizer.clone(),
            data.cache(),
            &device,
        )?,
        (None, Some(spec)) => Frozen::encoder_only(spec, data.cache(), &device)?,
        (None, None) => unreachable!("checked by plain_encoder"),
    };
    if let Some(folders) = config.policy.backbone.as_ref().filter(|_| backbone) {
        let started = std::time::Instant::now();
        let backbone = oflow_trainer::backbone::load_backbone(folders, &device)?;
        eprintln!(
            "GR00T backbone from {} and {} ({}-wide features), loaded in {:.1} s",
            backbone.spec().checkpoint.display(),
            backbone.spec().eagle.display(),
            backbone.width(),
            started.elapsed().as_secs_f64()
        );
        let bar = crate::progress(data.len() as u64, "backbone");
        data.compute_backbone_features(&dataset, &backbone, &device, |done, _| {
            bar.set_position(done as u64)
        })?;
        bar.finish_and_clear();
        if let Some(features) = data.backbone_features() {
            let [frames, tokens, width] = features.shape();
            eprintln!(
                "backbone features ({frames} frames × {tokens} tokens × {width}) {} {}",
                if features.reused() {
                    "read from"
                } else {
                    "written to"
                },
                features.path().display()
            );
        }
        frozen.backbone = Some(backbone);
    }
    Ok(Stage2Inputs {
        dataset_dir,
        data,
        frozen,
        device,
    })
}

pub fn train(args: TrainPolicyArgs) -> Result<()> {
    let mut config = load_config(&args.inputs)?;
    if let Some(steps) = args.steps {
        config.train.steps = steps;
    }
    if let Some(lr) = args.lr {
        config.train.lr = lr;
    }
    if let Some(lr) = args.branch_lr {
        config.train.branch_lr = Some(lr);
    }
    if let Some(p) = args.precompute {
        config.train.precompute = p;
    }
    let encoder = plain_encoder(&config, &args.inputs)?;
    let run_dir = crate::foresight_cmd::prepare_run_dir(
        &args.inputs.config,
        args.run_dir.as_deref(),
        args.resume,
    )?;
    let Stage2Inputs {
        dataset_dir,
        data,
        frozen,
        device,
    } = open_inputs(&config, &args.inputs, encoder, Some(&run_dir), true)?;
    let stage = PolicyTrainConfig {
        policy: config.policy.clone(),
        train: config.train.clone(),
    };
    eprintln!(
        "stage II: variant {}, {} training frames from {}, foresight {}",
        config.policy.variant.name(),
        data.len(),
        dataset_dir.display(),
        frozen
            .foresight
            .as_ref()
            .map_or("none".to_string(), |f| format!(
                "{} (sha256 {})",
                f.path.display(),
                &f.sha256[..12]
            ))
    );
    let resolved = toml::to_string_pretty(&config).context("serializing the resolved config")?;
    if !args.resume {
        oflow_core::artifact::write_atomic(&run_dir.join("config.toml"), resolved.as_bytes())?;
    }
    let bar = crate::progress(config.train.steps, "train");
    let summary = train_policy(
        &stage,
        serde_json::to_value(&config)?,
        &data,
        &frozen,
        &run_dir,
        &device,
        &PolicyRunOptions {
            resume: args.resume,
            init: args.init.clone(),
            stop_after: None,
            rollouts: args.rollouts.clone(),
        },
        |r| {
            bar.set_position(r.step);
            bar.set_message(format!("loss {:.4} lr {:.2e}", r.loss, r.lr));
        },
    )?;
    bar.finish_and_clear();
    let timing_path = run_dir.join("timing.json");
    let timing = if summary.steps_run == 0 {
        // A finished run resumed: its checkpoint and timing stay as they were. A start killed
        // after its last checkpoint may not have written them; the plot is redrawn below
        // from metrics.jsonl (the same bytes), and the lost timing is said to be lost.
        eprintln!(
            "{} already holds all {} steps; nothing trained, {} unchanged",
            run_dir.display(),
            summary.steps,
            summary.checkpoint.display()
        );
        (!timing_path.exists()).then(|| {
            json!({
                "variant": config.policy.variant.name(),
                "precompute": config.train.precompute,
                "steps": 0,
                "final_loss": summary.final_loss,
                "note": "the start that trained this run was killed after its last checkpoint, \
                         before it wrote its timing",
            })
        })
    } else {
        let per_step = summary.train_s / summary.steps_run.max(1) as f64;
        eprintln!(
            "trained {} steps ({:.1} s, {:.1} ms/step; precompute {:.1} s), final loss {:.4}; wrote {}",
            summary.steps,
            summary.train_s,
            per_step * 1e3,
            summary.precompute_s,
            summary.final_loss,
            summary.checkpoint.display()
        );
        Some(json!({
            "variant": config.policy.variant.name(),
            "precompute": config.train.precompute,
            "precompute_s": summary.precompute_s,
            "train_s": summary.train_s,
            "steps": summary.steps_run,
            "ms_per_step": per_step * 1e3,
            "final_loss": summary.final_loss,
        }))
    };
    if let Some(timing) = timing {
        oflow_core::artifact::write_atomic(
            &timing_path,
            serde_json::to_string_pretty(&timing)?.as_bytes(),
        )?;
    }
    crate::plot::loss_curve_titled(
        &run_dir.join("metrics.jsonl"),
        &run_dir.join("loss.png"),
        &format!(
            "stage II: action-expert loss ({})",
            config.policy.variant.name()
        ),
        "velocity MSE",
    )?;
    Ok(())
}

/// `oflow precompute-rollouts`: the foresight's predicted frames for every training frame,
/// once, for `train-policy --rollouts` (the `oflow` and `no-oa` fine-tunes of one config read
/// the same file).
pub fn precompute_rollouts(args: PrecomputeRolloutsArgs) -> Result<()> {
    let config = load_config(&args.inputs)?;
    let encoder = plain_encoder(&config, &args.inputs)?;
    let threads = match args.threads {
        Some(0) => bail!("--threads 0: expected at least 1"),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let Stage2Inputs {
        dataset_dir,
        data,
        frozen,
        device,
    } = open_inputs(&config, &args.inputs, encoder, None, false)?;
    let stage = PolicyTrainConfig {
        policy: config.policy.clone(),
        train: config.train.clone(),
    };
    eprintln!(
        "rolling the foresight out from {} frames of {} on {threads} threads",
        data.len(),
        dataset_dir.display()
    );
    let started = std::time::Instant::now();
    let bar = crate::progress(data.len() as u64, "rollouts");
    let summary = oflow_trainer::rollouts::write_rollouts(
        &stage,
        &data,
        &frozen,
        &args.out,
        &device,
        threads,
        |done| bar.set_position(done as u64),
    )?;
    bar.finish_and_clear();
    eprintln!(
        "wrote {} ({} frames x {} predicted, {} threads, {:.1} s)",
        summary.path.display(),
        summary.frames,
        summary.predicted,
        summary.threads,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

#[derive(Args)]
pub struct EvalArgs {
    /// A policy (RUN/policy.safetensors).
    #[arg(long)]
    policy: PathBuf,
    /// Task name, a comma-separated list, or `all`.
    #[arg(long)]
    task: String,
    /// Episodes per task.
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// First episode seed (episode k uses seed + k; demonstrations use seeds from 0).
    #[arg(long, default_value_t = 10_000)]
    seed: u64,
    /// Perturbation axis: camera, robot, language, light, background, noise, layout.
    #[arg(long)]
    perturbation: Option<String>,
    /// Perturbation strength (0 none, 1 the documented full range).
    #[arg(long, default_value_t = 1.0)]
    strength: f32,
    /// Actions executed per predicted chunk before the policy is asked again.
    #[arg(long, default_value_t = 8)]
    exec_horizon: usize,
    /// Scale of the sampler's initial noise (1: GR00T's; 0: deterministic, near the mean).
    #[arg(long, default_value_t = 1.0)]
    noise_scale: f32,
    /// Temporal ensembling (ACT's): execute at each step the mean of every predicted chunk
    /// that covers it, the chunk of age rank i (0 the oldest) weighted exp(−COEFF·i). The
    /// policy is still asked every --exec-horizon steps. Off by default.
    #[arg(long, value_name = "COEFF")]
    ensemble: Option<f32>,
    /// Rendered image side (the training data's; default 112, the simulator's).
    #[arg(long, default_value_t = oflow_sim::DEFAULT_IMAGE_SIZE)]
    image_size: u32,
    /// Write GIFs of the first N episodes of each task into --gif-dir.
    #[arg(long, default_value_t = 0)]
    gifs: usize,
    /// Folder for the GIFs.
    #[arg(long)]
    gif_dir: Option<PathBuf>,
    #[command(flatten)]
    folders: crate::policy_cmd::WeightFolders,
    /// Print JSON only.
    #[arg(long)]
    json: bool,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

/// Folders a policy names that may have moved since training (their identity must still
/// match what the policy recorded).
#[derive(Args, Clone, Debug, Default)]
pub struct WeightFolders {
    /// Redirect the DINOv2 weights folder recorded in the policy.
    #[arg(long)]
    pub encoder_weights: Option<PathBuf>,
    /// Redirect the GR00T N1.5 checkpoint folder of a policy on GR00T's backbone.
    #[arg(long, value_name = "DIR")]
    pub backbone_checkpoint: Option<PathBuf>,
    /// Redirect the Eagle processor folder of a policy on GR00T's backbone.
    #[arg(long, value_name = "DIR")]
    pub backbone_eagle: Option<PathBuf>,
}

/// A policy file for inference (eval, open-loop, serve) on a `--device`, with the folders it
/// names optionally redirected.
pub(crate) fn load_policy(path: &Path, folders: &WeightFolders, device: &str) -> Result<Policy> {
    let device = oflow_core::device::parse_device(device)?;
    let options = LoadOptions {
        encoder_weights: folders.encoder_weights.clone(),
        expect_foresight: None,
        backbone_checkpoint: folders.backbone_checkpoint.clone(),
        backbone_eagle: folders.backbone_eagle.clone(),
    };
    Ok(Policy::load(path, &options, &device)?)
}

/// Mean per-call latency over a run.
#[derive(Default)]
struct LatencyMean {
    sum: Latency,
    calls: usize,
    observations: usize,
}

impl LatencyMean {
    fn report(&self) -> serde_json::Value {
        let n = self.calls.max(1) as f64;
        let s = &self.sum;
        json!({
            "calls": self.calls,
            "mean_batch": self.observations as f64 / n,
            "per_call_ms": {
                "encode": s.encode_ms / n, "foresight": s.foresight_ms / n,
                "factorize": s.factorize_ms / n, "vl": s.vl_ms / n,
                "action": s.action_ms / n, "total": s.total_ms / n,
            },
        })
    }
}

pub fn eval(args: EvalArgs) -> Result<()> {
    if args.exec_horizon == 0 {
        bail!("--exec-horizon must be at least 1");
    }
    if args.gifs > 0 && args.gif_dir.is_none() {
        bail!("--gifs {} needs --gif-dir DIR", args.gifs);
    }
    let mut policy = load_policy(&args.policy, &args.folders, &args.device)?;
    policy.set_noise_scale(args.noise_scale)?;
    check_sim_policy(&policy, &args.policy, "--exec-horizon", args.exec_horizon)?;
    if let Some(m) = args.ensemble
        && !m.is_finite()
    {
        bail!("--ensemble {m}: expected a finite weight coefficient (ACT uses 0.01)");
    }
    let tasks = crate::sim_cmd::parse_tasks(&args.task)?;
    let perturbation = args
        .perturbation
        .as_deref()
        .map(|p| -> Result<Perturbation> {
            Ok(Perturbation::new(
                p.parse::<PerturbationKind>()?,
                args.strength,
            ))
        })
        .transpose()?;
    let mut per_task = serde_json::Map::new();
    let (mut total, mut total_ok) = (0usize, 0usize);
    let mut latency = LatencyMean::default();
    let bar = crate::progress((tasks.len() * args.episodes) as u64, "eval");
    for task in &tasks {
        let configs: Vec<EnvConfig> = (0..args.episodes)
            .map(|k| {
                let c =
                    EnvConfig::new(*task, args.seed + k as u64).with_image_size(args.image_size);
                match perturbation {
                    Some(p) => c.with_perturbation(p),
                    None => c,
                }
            })
            .collect();
        let mut envs = configs
            .iter()
            .map(|c| Env::new(c.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        let mut frames: Vec<Vec<oflow_sim::Image>> = vec![Vec::new(); args.gifs.min(envs.len())];
        for (k, f) in frames.iter_mut().enumerate() {
            f.push(envs[k].render());
        }
        let mut recent = RecentFrames::for_policy(&policy, &envs);
        let mut ensembles: Vec<TemporalEnsemble> = match args.ensemble {
            Some(m) => (0..envs.len())
                .map(|_| TemporalEnsemble::new(m, 3))
                .collect(),
            None => Vec::new(),
        };
        let mut call = 0u64;
        loop {
            let active: Vec<usize> = (0..envs.len()).filter(|&i| !envs[i].done()).collect();
            if active.is_empty() {
                break;
            }
            let out = infer_active(&policy, &envs, &active, &recent, args.seed, *task, call)?;
            call += 1;
            latency.sum.add(&out.latency);
            latency.calls += 1;
            latency.observations += active.len();
            for (chunk, &i) in out.actions.iter().zip(&active) {
                if let Some(e) = ensembles.get_mut(i) {
                    e.push(envs[i].step_count() as u64, chunk);
                }
                for action in chunk.chunks_exact(3).take(args.exec_horizon) {
                    if envs[i].done() {
                        break;
                    }
                    // The chunk just pushed covers this step, so an ensemble has an action.
                    let step = envs[i].step_count() as u64;
                    let ensembled = ensembles.get_mut(i).and_then(|e| e.action(step));
                    let action = ensembled.as_deref().unwrap_or(action);
                    envs[i].step([action[0], action[1], action[2]])?;
                    // One render per step, shared by the history ring and the GIF.
                    let (ring, gif) = (recent.get_mut(i), frames.get_mut(i));
                    if ring.is_some() || gif.is_some() {
                        let image = envs[i].render();
                        match (ring, gif) {
                            (Some(r), Some(f)) => {
                                f.push(image.clone());
                                r.push(image);
                            }
                            (Some(r), None) => r.push(image),
                            (None, Some(f)) => f.push(image),
                            (None, None) => {}
                        }
                    }
                }
                if envs[i].done() {
                    bar.inc(1);
                }
            }
        }
        let ok = envs.iter().filter(|e| e.success()).count();
        let steps: u64 = envs.iter().map(|e| e.step_count() as u64).sum();
        if let Some(dir) = &args.gif_dir {
            std::fs::create_dir_all(dir)?;
            for (k, f) in frames.iter().enumerate() {
                let tag = if envs[k].success() { "ok" } else { "fail" };
                crate::sim_cmd::write_gif(
                    &dir.join(format!("{}_{k:02}_{tag}.gif", task.name())),
                    f,
                )?;
            }
        }
        let n = args.episodes;
        let (lo, hi) = oflow_core::eval::wilson_interval(ok, n);
        let rate = ok as f64 / n.max(1) as f64;
        bar.suspend(|| {
            if !args.json {
                eprintln!(
                    "{:<14} success {:5.1} % [{:.1}, {:.1}] over {n} episodes, mean {:.1} steps",
                    task.name(),
                    100.0 * rate,
                    100.0 * lo,
                    100.0 * hi,
                    steps as f64 / n.max(1) as f64
                );
            }
        });
        // Per-episode outcomes in seed order, so that variants run on the same seeds can be
        // compared episode by episode (paired statistics).
        let outcomes: Vec<bool> = envs.iter().map(|e| e.success()).collect();
        let seeds: Vec<u64> = configs.iter().map(|c| c.seed).collect();
        // How each episode failed, per episode and counted over the failures: whether the
        // object was ever held, lost, or brought near its goal.
        let milestones: Vec<oflow_sim::Milestones> = envs.iter().map(|e| e.milestones()).collect();
        let failed = || {
            milestones
                .iter()
                .zip(&outcomes)
                .filter(|(_, ok)| !**ok)
                .map(|(m, _)| m)
        };
        let failures = json!({
            "episodes": n - ok,
            "target_held": failed().filter(|m| m.target_held).count(),
            "target_lost": failed().filter(|m| m.target_lost).count(),
        });
        per_task.insert(
            task.name().into(),
            json!({"success": rate, "ci95": [lo, hi], "episodes": n, "successes": ok,
                   "mean_steps": steps as f64 / n.max(1) as f64,
                   "seeds": seeds, "outcomes": outcomes,
                   "failures": failures,
                   "target_held": milestones.iter().map(|m| m.target_held).collect::<Vec<_>>(),
                   "target_lost": milestones.iter().map(|m| m.target_lost).collect::<Vec<_>>(),
                   "longest_still_hold": milestones.iter().map(|m| m.longest_still_hold).collect::<Vec<_>>(),
                   "grasp_attempts": milestones.iter().map(|m| m.grasp_attempts).collect::<Vec<_>>(),
                   "closest_grasp": milestones.iter().map(|m| m.closest_grasp).collect::<Vec<_>>(),
                   "closest_to_goal": milestones.iter().map(|m| m.closest_to_goal).collect::<Vec<_>>(),
                   "start_to_goal": milestones.iter().map(|m| m.start_to_goal).collect::<Vec<_>>()}),
        );
        total += n;
        total_ok += ok;
    }
    bar.finish_and_clear();
    let (lo, hi) = oflow_core::eval::wilson_interval(total_ok, total);
    let report = json!({
        "policy": args.policy.display().to_string(),
        "variant": policy.spec().variant.name(),
        "observation": policy.spec().observation.name(),
        "perturbation": perturbation.map(|p| p.kind.name()),
        "strength": perturbation.map(|p| p.strength),
        "exec_horizon": args.exec_horizon,
        "noise_scale": args.noise_scale,
        "ensemble": args.ensemble,
        "seed": args.seed,
        "tasks": per_task,
        "success": total_ok as f64 / total.max(1) as f64,
        "ci95": [lo, hi],
        "episodes": total,
        "latency": latency.report(),
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        eprintln!(
            "all tasks     success {:5.1} % [{:.1}, {:.1}] over {total} episodes; {:.0} ms per batched call",
            100.0 * total_ok as f64 / total.max(1) as f64,
            100.0 * lo,
            100.0 * hi,
            latency.sum.total_ms / latency.calls.max(1) as f64
        );
    }
    Ok(())
}

/// Refuse a policy the simulator cannot drive: other state or action sizes than the
/// simulator's (the privileged diagnostic reads the environment state), or a chunk shorter
/// than the `exec_horizon` that the option `flag` asks for.
pub(crate) fn check_sim_policy(
    policy: &Policy,
    path: &Path,
    flag: &str,
    exec_horizon: usize,
) -> Result<()> {
    let privileged = policy.spec().observation == ObservationSource::EnvironmentState;
    let sim_state_dim = if privileged { ENV_STATE_DIM } else { STATE_DIM };
    if policy.state_dim() != sim_state_dim || policy.action_dim() != 3 {
        bail!(
            "{}: the policy takes {} {} values and gives {} action values, the simulator has {sim_state_dim} and 3",
            path.display(),
            policy.state_dim(),
            policy.spec().observation.state_key(),
            policy.action_dim()
        );
    }
    if exec_horizon > policy.horizon() {
        bail!(
            "{flag} {exec_horizon} exceeds the policy's chunk of {} actions ({})",
            policy.horizon(),
            path.display()
        );
    }
    Ok(())
}

/// One batched policy call for the episodes `active` of `envs` (call number `call` of a
/// task's lockstep run, whose noise it derives from `seed`): each episode's observation, its
/// environment state for the privileged diagnostic (which reads it instead of the robot
/// state), and its earlier frames from `recent` for a policy with history.
pub(crate) fn infer_active(
    policy: &Policy,
    envs: &[Env],
    active: &[usize],
    recent: &[RecentFrames],
    seed: u64,
    task: oflow_sim::Task,
    call: u64,
) -> Result<oflow_policy::Inference> {
    let privileged = policy.spec().observation == ObservationSource::EnvironmentState;
    let (past, stride) = (policy.history_frames() - 1, policy.history_stride());
    let observations: Vec<_> = active.iter().map(|&i| envs[i].observation()).collect();
    let env_states: Vec<_> = active
        .iter()
        .map(|&i| privileged.then(|| envs[i].environment_state()))
        .collect();
    let histories: Vec<Vec<RgbRef<'_>>> = active
        .iter()
        .map(|&i| recent.get(i).map_or(Vec::new(), |r| r.before(past, stride)))
        .collect();
    let inputs: Vec<PolicyInput<'_>> = observations
        .iter()
        .zip(&env_states)
        .zip(&histories)
        .map(|((o, e), history)| PolicyInput {
            image: RgbRef {
                width: o.image.width,
                height: o.image.height,
                data: &o.image.rgb,
            },
            state: e.as_ref().map_or(&o.state[..], |e| &e[..]),
            instruction: &o.instruction,
            history,
        })
        .collect();
    Ok(policy.infer(&inputs, seed ^ (call << 20) ^ task_salt(task.name()))?)
}

/// Different tasks draw different policy noise for the same call index.
fn task_salt(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

/// The camera images of an episode's last `window + 1` steps (the current one last), from
/// which a policy's history is taken.
pub(crate) struct RecentFrames {
    images: std::collections::VecDeque<oflow_sim::Image>,
    /// Step of `images[0]`.
    first_step: usize,
    window: usize,
}

impl RecentFrames {
    /// One ring per episode of `envs` for a policy whose foresight reads earlier frames
    /// (none for a policy without history), each starting at the episode's first image.
    pub(crate) fn for_policy(policy: &Policy, envs: &[Env]) -> Vec<Self> {
        let past = policy.history_frames() - 1;
        if past == 0 {
            return Vec::new();
        }
        let window = past * policy.history_stride();
        envs.iter().map(|e| Self::new(e.render(), window)).collect()
    }

    fn new(first: oflow_sim::Image, window: usize) -> Self {
        Self {
            images: [first].into(),
            first_step: 0,
            window,
        }
    }

    pub(crate) fn push(&mut self, image: oflow_sim::Image) {
        self.images.push_back(image);
        if self.images.len() > self.window + 1 {
            self.images.pop_front();
            self.first_step += 1;
        }
    }

    /// The `past` images `stride`, 2·`stride`, … steps before the current one, oldest first;
    /// steps before the episode's start give its first image, as in training.
    fn before(&self, past: usize, stride: usize) -> Vec<RgbRef<'_>> {
        let now = self.first_step + self.images.len() - 1;
        (1..=past)
            .rev()
            .map(|k| {
                let step = now.saturating_sub(k * stride).max(self.first_step);
                let image = &self.images[step - self.first_step];
                RgbRef {
                    width: image.width,
                    height: image.height,
                    data: &image.rgb,
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::RecentFrames;

    fn image(tag: u8) -> oflow_sim::Image {
        oflow_sim::Image {
            width: 1,
            height: 1,
            rgb: vec![tag; 3],
        }
    }

    #[test]
    fn history_frames_are_stride_apart_and_clamped_to_the_first() {
        let tags = |r: &RecentFrames, past, stride| -> Vec<u8> {
            r.before(past, stride).iter().map(|i| i.data[0]).collect()
        };
        // Two earlier frames at stride 3: steps t−6 and t−3.
        let mut r = RecentFrames::new(image(0), 6);
        assert_eq!(
            tags(&r, 2, 3),
            [0, 0],
            "at the start every frame is the first"
        );
        for step in 1..=4u8 {
            r.push(image(step));
        }
        assert_eq!(tags(&r, 2, 3), [0, 1], "step 4: steps −2 (clamped) and 1");
        for step in 5..=20u8 {
            r.push(image(step));
        }
        assert_eq!(tags(&r, 2, 3), [14, 17]);
        assert_eq!(r.images.len(), 7, "only the window is kept");
    }
}
