//! `oflow train-foresight` (stage I end to end: collect or open the dataset, build or check the
//! latent cache, train) and `oflow foresight eval` (rollout error against copy-last and linear
//! extrapolation on held-out episodes).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use burn::tensor::{Device, Tensor, TensorData};
use clap::{Args, Subcommand};
use oflow_data::{DatasetIdentity, Episode, LeRobotDataset};
use oflow_encoder::{EncoderSpec, ImageEncoder};
use oflow_foresight::{DiffusionForcing, ForesightConfig, RolloutConfig, checkpoint};
use oflow_latents::{
    EncodeOptions, LatentCache, LatentDtype, encode_dataset, frame_pixels, select_camera,
};
use oflow_nn::noise::{Stream, rng_for};
use oflow_trainer::stage1::{ForesightTrainConfig, RunOptions, TrainSettings};
use oflow_trainer::tubes::standardize;
use serde::{Deserialize, Serialize};

/// Simulator episodes to record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimSource {
    /// Task names (see `oflow sim tasks`).
    pub tasks: Vec<String>,
    /// Successful episodes per task.
    pub episodes: usize,
    /// First seed.
    #[serde(default)]
    pub seed: u64,
    /// Image side in pixels.
    #[serde(default = "default_size")]
    pub image_size: u32,
    /// Recovery noise in the executed actions (`oflow sim collect --inject-*`; default none).
    #[serde(default)]
    pub injection: InjectionSection,
}

/// `[data.sim] injection = { motion_std, grip_slip, tasks }`: see `oflow_sim::Injection`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct InjectionSection {
    /// Gaussian noise on every executed motion.
    #[serde(default)]
    pub motion_std: f32,
    /// Per-step probability of a premature close near the target.
    #[serde(default)]
    pub grip_slip: f32,
    /// The tasks whose demonstrations get the noise (default: every task of `tasks`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tasks: Option<Vec<String>>,
}

impl From<&InjectionSection> for oflow_sim::Injection {
    fn from(s: &InjectionSection) -> Self {
        Self {
            motion_std: s.motion_std,
            grip_slip: s.grip_slip,
        }
    }
}

fn default_size() -> u32 {
    112
}

/// `[data]`: where frames come from and where their latents go.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    /// An existing LeRobot dataset (relative paths: to the config file).
    pub dataset: Option<PathBuf>,
    /// Or simulator episodes, collected into `RUN/data` on first use.
    pub sim: Option<SimSource>,
    /// Latent cache folder (default `RUN/latents`).
    pub cache: Option<PathBuf>,
    /// Camera to encode when the dataset has several.
    pub camera: Option<String>,
    /// Cache precision.
    #[serde(default)]
    pub latent_dtype: LatentDtype,
}

/// A whole stage-I config file. The stage sections repeat `ForesightTrainConfig`'s fields
/// instead of `#[serde(flatten)]`ing it, because serde cannot deny unknown fields through a
/// flatten and a misspelled key must be an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ForesightRunConfig {
    /// Data source.
    pub data: DataSection,
    /// Encoder (`[encoder]` table).
    pub encoder: EncoderSpec,
    /// Architecture.
    pub model: ForesightConfig,
    /// Diffusion Forcing.
    #[serde(default)]
    pub objective: DiffusionForcing,
    /// Rollout.
    #[serde(default)]
    pub rollout: RolloutConfig,
    /// Optimization.
    pub train: TrainSettings,
}

impl ForesightRunConfig {
    /// Read a config file; relative paths become relative to its folder.
    pub fn load(path: &Path) -> Result<Self> {
        let mut config: Self = oflow_core::config::load_toml(path)?;
        let base = path.parent().unwrap_or(Path::new(""));
        config.encoder.resolve_paths(base);
        for p in [&mut config.data.dataset, &mut config.data.cache]
            .into_iter()
            .flatten()
        {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        }
        match (&config.data.dataset, &config.data.sim) {
            (Some(_), None) | (None, Some(_)) => Ok(config),
            _ => bail!(
                "{}: [data] needs exactly one of `dataset = \"DIR\"` or `sim = {{ tasks = [...], episodes = N }}`",
                path.display()
            ),
        }
    }

    fn stage(&self) -> ForesightTrainConfig {
        ForesightTrainConfig {
            model: self.model.clone(),
            objective: self.objective,
            rollout: self.rollout,
            train: self.train.clone(),
        }
    }
}

#[derive(Args)]
pub struct TrainArgs {
    /// Stage-I config (configs/smoke.toml, configs/sim.toml, configs/paper.toml).
    #[arg(long)]
    config: PathBuf,
    /// Run folder (default: `runs/<config name>`).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Continue the run in --run-dir from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Train on this LeRobot dataset instead of the config's `[data]` source.
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

#[derive(Subcommand)]
pub enum ForesightCommand {
    /// Rollout error per horizon on a dataset, next to copy-last-frame and linear extrapolation.
    Eval(EvalArgs),
    /// The paper's figure: ground-truth frames, PCA of true latents, PCA of predicted latents.
    Viz(VizArgs),
}

#[derive(Args)]
pub struct VizArgs {
    /// A foresight checkpoint.
    #[arg(long)]
    checkpoint: PathBuf,
    /// LeRobot dataset to draw the episode from.
    #[arg(long)]
    dataset: PathBuf,
    /// Episode position in the dataset.
    #[arg(long, default_value_t = 0)]
    episode: usize,
    /// Start (history) frame.
    #[arg(long, default_value_t = 0)]
    start: usize,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
    /// Redirect the DINOv2 weights folder recorded in the checkpoint.
    #[arg(long)]
    encoder_weights: Option<PathBuf>,
    /// Rollout seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

#[derive(Args)]
pub struct EvalArgs {
    /// A foresight checkpoint (RUN/foresight.safetensors).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Held-out LeRobot dataset.
    #[arg(long)]
    dataset: PathBuf,
    /// Use at most this many episodes.
    #[arg(long)]
    episodes: Option<usize>,
    /// Redirect the DINOv2 weights folder recorded in the checkpoint.
    #[arg(long)]
    encoder_weights: Option<PathBuf>,
    /// Rollout seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Euler steps per predicted frame (T); default: the checkpoint's rollout config. The
    /// paper ablates T in {1, 4, 8, 16}; T = 1 returns the model's estimate of the mean frame.
    #[arg(long)]
    steps: Option<usize>,
    /// Frames the rollout is conditioned on: the start frame and `history − 1` earlier ones
    /// at the checkpoint's stride (a policy's `foresight_history`). Starts leave room for
    /// them, so runs with history 1 and 2 score the same starts.
    #[arg(long, default_value_t = 1)]
    history: usize,
    /// Print JSON only.
    #[arg(long)]
    json: bool,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

/// Refuse to reuse `RUN/data` when it was collected with other `[data.sim]` settings.
fn check_sim_provenance(dir: &Path, sim: &SimSource) -> Result<()> {
    let path = dir.join("meta/oflow_sim.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: not a simulator dataset made by oflow", path.display()))?;
    let meta: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: invalid JSON", path.display()))?;
    let episodes = meta["episodes"].as_array().cloned().unwrap_or_default();
    let mut tasks: Vec<String> = episodes
        .iter()
        .filter_map(|e| e["task"].as_str().map(str::to_string))
        .collect();
    tasks.dedup();
    // Datasets from before injection existed were collected without it.
    let recorded = &meta["injection"];
    // Before the injection named its tasks it applied to every task collected.
    let injected_tasks = recorded["tasks"].as_array().map_or_else(
        || tasks.clone(),
        |names| {
            names
                .iter()
                .filter_map(|t| t.as_str().map(str::to_string))
                .collect()
        },
    );
    let injection = InjectionSection {
        motion_std: recorded["motion_std"].as_f64().unwrap_or(0.0) as f32,
        grip_slip: recorded["grip_slip"].as_f64().unwrap_or(0.0) as f32,
        tasks: Some(injected_tasks),
    };
    let wanted_injection = InjectionSection {
        tasks: Some(
            sim.injection
                .tasks
                .clone()
                .unwrap_or_else(|| sim.tasks.clone()),
        ),
        ..sim.injection.clone()
    };
    let found = (
        meta["image_size"].as_u64(),
        episodes.len(),
        tasks.clone(),
        injection,
    );
    let wanted = (
        Some(sim.image_size as u64),
        sim.tasks.len() * sim.episodes,
        sim.tasks.clone(),
        wanted_injection,
    );
    if found != wanted {
        bail!(
            "{} was collected with tasks {tasks:?}, {} episodes, image size {}, injection {:?}, but [data.sim] asks for tasks {:?}, {} episodes, image size {}, injection {:?}: delete it or choose another --run-dir",
            dir.display(),
            found.1,
            found.0.map_or("unknown".to_string(), |s| s.to_string()),
            found.3,
            sim.tasks,
            wanted.1,
            sim.image_size,
            wanted.3
        );
    }
    Ok(())
}

/// The simulator dataset `dir` for `[data.sim]`: reused when it was collected with the same
/// settings, collected otherwise.
pub(crate) fn collect_or_reuse(dir: &Path, sim: &SimSource) -> Result<PathBuf> {
    if dir.exists() {
        check_sim_provenance(dir, sim)?;
        eprintln!("reusing the simulator dataset {}", dir.display());
    } else {
        let parse = |names: &[String]| {
            names
                .iter()
                .map(|t| t.parse())
                .collect::<Result<Vec<oflow_sim::Task>, _>>()
        };
        let tasks = parse(&sim.tasks)?;
        let inject_tasks = sim.injection.tasks.as_deref().map(parse).transpose()?;
        let c = crate::sim_cmd::collect_dataset(
            &tasks,
            sim.episodes,
            sim.seed,
            sim.image_size,
            (&sim.injection).into(),
            inject_tasks.as_deref(),
            dir,
            false,
            None,
            None,
        )?;
        eprintln!(
            "collected {} episodes ({} frames) into {}",
            c.episodes,
            c.frames,
            dir.display()
        );
    }
    Ok(dir.to_path_buf())
}

/// Collect or open the dataset, then open (and check) or build the latent cache.
fn prepare_cache(
    config: &ForesightRunConfig,
    run_dir: &Path,
    encoder: &ImageEncoder,
    device: &Device,
) -> Result<LatentCache> {
    let dataset_dir = match (&config.data.dataset, &config.data.sim) {
        (Some(dir), _) => dir.clone(),
        (None, Some(sim)) => collect_or_reuse(&run_dir.join("data"), sim)?,
        (None, None) => unreachable!("checked when loading"),
    };
    let dataset = LeRobotDataset::open(&dataset_dir)?;
    let cache_dir = config
        .data
        .cache
        .clone()
        .unwrap_or_else(|| run_dir.join("latents"));
    if cache_dir.exists() {
        let cache = LatentCache::open(&cache_dir)?;
        cache.check_encoder(encoder.identity())?;
        cache.check_dataset(&DatasetIdentity::of(&dataset)?)?;
        eprintln!("reusing the latent cache {}", cache_dir.display());
        return Ok(cache);
    }
    let options = EncodeOptions {
        camera: config.data.camera.clone(),
        dtype: config.data.latent_dtype,
        ..Default::default()
    };
    let bar = crate::progress(dataset.num_frames() as u64, "encode");
    encode_dataset(&dataset, encoder, device, &cache_dir, &options, |p| {
        bar.set_position(p.frames_done as u64)
    })?;
    bar.finish_and_clear();
    Ok(LatentCache::open(&cache_dir)?)
}

/// The run folder of a training command: `--run-dir`, or `runs/<config name>`; refused when it
/// already holds a run and `--resume` was not given; created otherwise, and swept of what an
/// interrupted start left in it.
pub(crate) fn prepare_run_dir(
    config: &Path,
    run_dir: Option<&Path>,
    resume: bool,
) -> Result<PathBuf> {
    let run_dir = run_dir.map(Path::to_path_buf).unwrap_or_else(|| {
        let stem = config
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "run".into());
        PathBuf::from("runs").join(stem)
    });
    if !resume && run_dir.join(oflow_trainer::stage1::STATE_FILE).exists() {
        bail!(
            "{} already holds a run: pass --resume to continue it, or choose another --run-dir",
            run_dir.display()
        );
    }
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    // A start that was killed (SIGKILL, power loss) leaves its temporary files and staging
    // folders; this command owns the folder now, so they go before anything new is written.
    for swept in oflow_core::artifact::sweep_abandoned(&run_dir)? {
        match swept {
            oflow_core::artifact::Swept::Removed(path) => {
                eprintln!("removed {} (left by an interrupted start)", path.display())
            }
            oflow_core::artifact::Swept::Restored(path) => eprintln!(
                "restored {} (an interrupted start had moved it aside)",
                path.display()
            ),
        }
    }
    Ok(run_dir)
}

pub fn train(args: TrainArgs) -> Result<()> {
    let mut config = ForesightRunConfig::load(&args.config)?;
    if let Some(dataset) = &args.dataset {
        config.data.dataset = Some(dataset.clone());
        config.data.sim = None;
    }
    let run_dir = prepare_run_dir(&args.config, args.run_dir.as_deref(), args.resume)?;
    let device = oflow_core::device::parse_device(&args.device)?;
    let encoder = ImageEncoder::from_spec(&config.encoder, &device)?;
    let cache = prepare_cache(&config, &run_dir, &encoder, &device)?;
    eprintln!("encoder: {}", encoder.identity().label);
    let resolved = toml::to_string_pretty(&config).context("serializing the resolved config")?;
    if !args.resume {
        oflow_core::artifact::write_atomic(&run_dir.join("config.toml"), resolved.as_bytes())?;
    }
    let stage = config.stage();
    let bar = crate::progress(config.train.steps, "train");
    let started = std::time::Instant::now();
    let summary = oflow_trainer::train_foresight(
        &stage,
        serde_json::to_value(&config)?,
        &cache,
        &run_dir,
        &device,
        &RunOptions {
            resume: args.resume,
            stop_after: None,
        },
        |r| {
            bar.set_position(r.step);
            bar.set_message(format!("loss {:.4} lr {:.2e}", r.loss, r.lr));
        },
    )?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    let tubes = (config.train.batch_size * config.train.accumulation) as f64 * summary.steps as f64;
    let frames = tubes * config.train.tube_frames as f64;
    let tokens = frames * config.model.tokens_per_frame() as f64;
    eprintln!(
        "trained {} steps in {secs:.1} s ({:.0} frames/s, {:.0} tokens/s), final loss {:.4}; wrote {}",
        summary.steps,
        frames / secs,
        tokens / secs,
        summary.final_loss,
        summary.checkpoint.display()
    );
    crate::plot::loss_curve(&run_dir.join("metrics.jsonl"), &run_dir.join("loss.png"))?;
    Ok(())
}

/// Encode every frame of episode `position` and standardize: `[T, L·C]`.
fn episode_latents(
    episode: &Episode,
    camera: &str,
    encoder: &ImageEncoder,
    device: &Device,
    mean: &[f32],
    std: &[f32],
) -> Result<Vec<Vec<f32>>> {
    let mut frames = Vec::with_capacity(episode.length);
    for start in (0..episode.length).step_by(16) {
        let end = (start + 16).min(episode.length);
        let pixels = frame_pixels(episode, camera, start..end, encoder, device)?;
        let values: Vec<f32> = encoder
            .patch_tokens(pixels)?
            .into_data()
            .try_to_vec()
            .map_err(|e| anyhow!("{e:?}"))?;
        let per_frame = values.len() / (end - start);
        for frame in values.chunks_exact(per_frame) {
            let mut f = frame.to_vec();
            standardize(&mut f, mean, std);
            frames.push(f);
        }
    }
    Ok(frames)
}

#[derive(Default, Clone)]
struct Errors {
    sq: Vec<f64>,
    cos: Vec<f64>,
    count: Vec<f64>,
    token_count: Vec<f64>,
}

impl Errors {
    fn new(m: usize) -> Self {
        Self {
            sq: vec![0.0; m],
            cos: vec![0.0; m],
            count: vec![0.0; m],
            token_count: vec![0.0; m],
        }
    }

    fn add(&mut self, m: usize, pred: &[f32], truth: &[f32], c: usize) {
        for (p, t) in pred.chunks_exact(c).zip(truth.chunks_exact(c)) {
            let mut dot = 0.0f64;
            let (mut np, mut nt) = (0.0f64, 0.0f64);
            for (a, b) in p.iter().zip(t) {
                let (a, b) = (*a as f64, *b as f64);
                self.sq[m] += (a - b) * (a - b);
                dot += a * b;
                np += a * a;
                nt += b * b;
            }
            self.cos[m] += dot / (np.sqrt() * nt.sqrt()).max(1e-12);
            self.token_count[m] += 1.0;
        }
        self.count[m] += pred.len() as f64;
    }

    fn mse(&self) -> Vec<f64> {
        self.sq
            .iter()
            .zip(&self.count)
            .map(|(s, n)| s / n.max(1.0))
            .collect()
    }

    fn cosine(&self) -> Vec<f64> {
        self.cos
            .iter()
            .zip(&self.token_count)
            .map(|(s, n)| s / n.max(1.0))
            .collect()
    }
}

/// A checkpoint with everything needed to run it on the images of a dataset.
struct Loaded {
    dataset: LeRobotDataset,
    camera: String,
    model: oflow_foresight::Foresight,
    rollout: RolloutConfig,
    stride: usize,
    encoder: ImageEncoder,
    mean: Vec<f32>,
    std: Vec<f32>,
    /// Which weights the file holds: `raw` or `ema DECAY`.
    weights: String,
}

fn load_checkpoint(
    path: &Path,
    encoder_weights: Option<&PathBuf>,
    dataset: &Path,
    device: &Device,
) -> Result<Loaded> {
    let (model, metadata) = checkpoint::load(path, device)?;
    let config: serde_json::Value = serde_json::from_str(&metadata[checkpoint::KEY_CONFIG])?;
    let field = |key: &str| {
        config
            .get(key)
            .cloned()
            .ok_or_else(|| anyhow!("{}: oflow.config has no '{key}'", path.display()))
    };
    let rollout: RolloutConfig = oflow_core::config::from_json_value(field("rollout")?)
        .map_err(|e| anyhow!("{}: oflow.config.rollout: {e}", path.display()))?;
    let train: TrainSettings = oflow_core::config::from_json_value(field("train")?)
        .map_err(|e| anyhow!("{}: oflow.config.train: {e}", path.display()))?;
    let mut spec: EncoderSpec = oflow_core::config::from_json_value(field("encoder")?)
        .map_err(|e| anyhow!("{}: oflow.config.encoder: {e}", path.display()))?;
    if let (Some(dir), EncoderSpec::Dinov2 { weights, .. }) = (encoder_weights, &mut spec) {
        *weights = dir.clone();
    }
    let encoder = ImageEncoder::from_spec(&spec, device)?;
    let recorded = metadata
        .get("oflow.encoder_digest")
        .cloned()
        .unwrap_or_default();
    if encoder.identity().digest() != recorded {
        bail!(
            "{}: trained on latents of encoder {}, but the config's encoder now gives {} ({}): pass --encoder-weights with the original weights",
            path.display(),
            &recorded[..recorded.len().min(12)],
            &encoder.identity().digest()[..12],
            encoder.identity().label
        );
    }
    let norm: BTreeMap<String, serde_json::Value> = serde_json::from_str(
        metadata
            .get("oflow.normalization")
            .ok_or_else(|| anyhow!("{}: no oflow.normalization", path.display()))?,
    )?;
    let dataset = LeRobotDataset::open(dataset)?;
    let camera = select_camera(&dataset, None)?;
    Ok(Loaded {
        dataset,
        camera,
        model,
        rollout,
        stride: train.stride,
        encoder,
        mean: oflow_core::config::from_json_value(norm["mean"].clone())
            .map_err(|e| anyhow!("{}: oflow.normalization.mean: {e}", path.display()))?,
        std: oflow_core::config::from_json_value(norm["std"].clone())
            .map_err(|e| anyhow!("{}: oflow.normalization.std: {e}", path.display()))?,
        weights: metadata
            .get(oflow_trainer::stage1::KEY_WEIGHTS)
            .cloned()
            .unwrap_or_else(|| "raw".to_string()),
    })
}

pub fn run(cmd: ForesightCommand) -> Result<()> {
    match cmd {
        ForesightCommand::Eval(args) => eval(args),
        ForesightCommand::Viz(args) => viz(args),
    }
}

fn viz(args: VizArgs) -> Result<()> {
    use oflow_viz::{Image, Pca, RgbRange, panel_grid};
    let device = oflow_core::device::parse_device(&args.device)?;
    let Loaded {
        dataset,
        camera,
        model,
        rollout,
        stride,
        encoder,
        mean,
        std,
        ..
    } = load_checkpoint(
        &args.checkpoint,
        args.encoder_weights.as_ref(),
        &args.dataset,
        &device,
    )?;
    let episode = dataset.read_episode(args.episode)?;
    let z = episode_latents(&episode, &camera, &encoder, &device, &mean, &std)?;
    let m = rollout.frames;
    let last = args.start + m * stride;
    if last >= z.len() {
        bail!(
            "episode {} has {} frames; --start {} needs {} (start + {m} frames at stride {stride}): choose an earlier --start",
            args.episode,
            z.len(),
            args.start,
            last + 1
        );
    }
    let (l, c) = (model.config().tokens_per_frame(), model.config().latent_dim);
    let history = Tensor::<4>::from_data(
        TensorData::new(z[args.start].clone(), [1, 1, l, c]),
        &device,
    );
    let predicted: Vec<f32> = model
        .rollout(
            history,
            &rollout,
            &mut rng_for(args.seed, 0, Stream::Sampling),
        )?
        .into_data()
        .try_to_vec()
        .map_err(|e| anyhow!("{e:?}"))?;
    let frames: Vec<usize> = (0..=m).map(|k| args.start + k * stride).collect();
    let truth: Vec<f32> = frames.iter().flat_map(|f| z[*f].iter().copied()).collect();
    // One PCA and one color range, fitted on the true latents, color both rows.
    let pca = Pca::fit(&truth, c, 3)?;
    let true_proj = pca.project(&truth)?;
    let range = RgbRange::fit(&true_proj);
    let mut pred_all = z[args.start].clone();
    pred_all.extend(&predicted);
    let pred_proj = pca.project(&pred_all)?;
    let [rows, cols] = model.config().grid;
    let (mut gt_row, mut true_row, mut pred_row) = (Vec::new(), Vec::new(), Vec::new());
    for (k, &f) in frames.iter().enumerate() {
        let im = episode.image(&camera, f)?;
        let (w, h, view) = encoder.view(oflow_encoder::RgbRef {
            width: im.width,
            height: im.height,
            data: &im.rgb,
        })?;
        let (w, h) = (w as usize, h as usize);
        gt_row.push(Image::from_rgb(w, h, view)?);
        let colors = |proj: &[f32]| range.colors(&proj[k * l * 3..(k + 1) * l * 3]);
        true_row
            .push(Image::from_patch_colors(rows, cols, &colors(&true_proj))?.resize_nearest(w, h));
        pred_row
            .push(Image::from_patch_colors(rows, cols, &colors(&pred_proj))?.resize_nearest(w, h));
    }
    let figure = panel_grid(&[gt_row, true_row, pred_row], 4, [255, 255, 255]);
    oflow_core::artifact::write_atomic(&args.out, &figure.to_png()?)?;
    eprintln!(
        "rows: frames {frames:?} of episode {}; PCA of true latents; PCA of predicted latents (first column: the history frame) -> {}",
        args.episode,
        args.out.display()
    );
    Ok(())
}

fn eval(args: EvalArgs) -> Result<()> {
    let device = oflow_core::device::parse_device(&args.device)?;
    let Loaded {
        dataset,
        camera,
        model,
        mut rollout,
        stride,
        encoder,
        mean,
        std,
        weights,
    } = load_checkpoint(
        &args.checkpoint,
        args.encoder_weights.as_ref(),
        &args.dataset,
        &device,
    )?;
    if let Some(steps) = args.steps {
        if steps == 0 {
            bail!("--steps 0: a rollout needs at least one Euler step per frame");
        }
        rollout.steps = steps;
    }
    if args.history == 0 {
        bail!("--history 0: the rollout needs at least the start frame");
    }
    let horizon = rollout.frames;
    let l = model.config().tokens_per_frame();
    let c = model.config().latent_dim;
    let episodes = args
        .episodes
        .unwrap_or(dataset.num_episodes())
        .min(dataset.num_episodes());
    let (mut model_err, mut copy_err, mut linear_err) = (
        Errors::new(horizon),
        Errors::new(horizon),
        Errors::new(horizon),
    );
    let mut starts_total = 0;
    let bar = crate::progress(episodes as u64, "eval");
    for position in 0..episodes {
        let episode = dataset.read_episode(position)?;
        let z = episode_latents(&episode, &camera, &encoder, &device, &mean, &std)?;
        // Starts leave one stride of history (for linear extrapolation, and the model's
        // history) and M strides of future.
        let first = stride * (args.history - 1).max(1);
        let starts: Vec<usize> = (first..z.len().saturating_sub(horizon * stride))
            .step_by(stride)
            .collect();
        bar.inc(1);
        if starts.is_empty() {
            continue;
        }
        starts_total += starts.len();
        let (h, frames) = (args.history, &z);
        let history: Vec<f32> = starts
            .iter()
            .flat_map(|s| {
                (0..h)
                    .rev()
                    .flat_map(move |k| frames[s - k * stride].iter().copied())
            })
            .collect();
        let history =
            Tensor::<4>::from_data(TensorData::new(history, [starts.len(), h, l, c]), &device);
        let mut rng = rng_for(args.seed, position as u64, Stream::Sampling);
        let predicted: Vec<f32> = model
            .rollout(history, &rollout, &mut rng)?
            .into_data()
            .try_to_vec()
            .map_err(|e| anyhow!("{e:?}"))?;
        for (i, &s) in starts.iter().enumerate() {
            for m in 0..horizon {
                let truth = &z[s + (m + 1) * stride];
                let at = (i * horizon + m) * l * c;
                model_err.add(m, &predicted[at..at + l * c], truth, c);
                copy_err.add(m, &z[s], truth, c);
                let linear: Vec<f32> = z[s]
                    .iter()
                    .zip(&z[s - stride])
                    .map(|(a, b)| a + (m + 1) as f32 * (a - b))
                    .collect();
                linear_err.add(m, &linear, truth, c);
            }
        }
    }
    bar.finish_and_clear();
    if starts_total == 0 {
        bail!(
            "{}: no episode among the first {episodes} has the {} frames an evaluation start needs (1 + {horizon} strides of {stride} after a history stride)",
            args.dataset.display(),
            (horizon + 1) * stride + 1
        );
    }
    let report = serde_json::json!({
        "checkpoint": args.checkpoint,
        "dataset": args.dataset,
        "encoder": encoder.identity().label,
        "episodes": episodes,
        "starts": starts_total,
        "stride": stride,
        "history": args.history,
        "rollout": rollout,
        "weights": weights,
        "space": "standardized latents (checkpoint normalization)",
        "model_mse": model_err.mse(),
        "copy_last_mse": copy_err.mse(),
        "linear_mse": linear_err.mse(),
        "model_cos": model_err.cosine(),
        "copy_last_cos": copy_err.cosine(),
        "linear_cos": linear_err.cosine(),
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        eprintln!(
            "{} starts over {episodes} episodes of {}, encoder {}, {weights} weights, T = {}",
            starts_total,
            args.dataset.display(),
            encoder.identity().label,
            rollout.steps
        );
        eprintln!("  m   model MSE   copy-last   linear      model cos  copy cos  linear cos");
        let (a, b, cc) = (model_err.mse(), copy_err.mse(), linear_err.mse());
        let (x, y, w) = (model_err.cosine(), copy_err.cosine(), linear_err.cosine());
        for m in 0..horizon {
            eprintln!(
                "  {}   {:<10.4}  {:<10.4}  {:<10.4}  {:<9.4}  {:<8.4}  {:.4}",
                m + 1,
                a[m],
                b[m],
                cc[m],
                x[m],
                y[m],
                w[m]
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{InjectionSection, SimSource, check_sim_provenance};

    fn sim(tasks: &[&str], grip_slip: f32, injected: Option<&[&str]>) -> SimSource {
        SimSource {
            tasks: tasks.iter().map(|t| t.to_string()).collect(),
            episodes: 1,
            seed: 0,
            image_size: 112,
            injection: InjectionSection {
                motion_std: 0.0,
                grip_slip,
                tasks: injected.map(|t| t.iter().map(|t| t.to_string()).collect()),
            },
        }
    }

    /// A collected folder is reused only with the injection it was collected with, the
    /// injected tasks included; a folder from before injection named its tasks injected every
    /// task.
    #[test]
    fn a_sim_dataset_is_reused_only_with_its_injected_tasks() {
        let dir = std::env::temp_dir().join(format!("oflow-provenance-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("meta")).unwrap();
        let write = |injection: serde_json::Value| {
            let meta = serde_json::json!({
                "image_size": 112,
                "injection": injection,
                "episodes": [{"task": "pick-place"}, {"task": "handover"}],
            });
            std::fs::write(dir.join("meta/oflow_sim.json"), meta.to_string()).unwrap();
        };
        let both = ["pick-place", "handover"];
        write(serde_json::json!({"motion_std": 0.0, "grip_slip": 0.2, "tasks": ["handover"]}));
        check_sim_provenance(&dir, &sim(&both, 0.2, Some(&["handover"]))).unwrap();
        let err = check_sim_provenance(&dir, &sim(&both, 0.2, None))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("\"handover\"") && err.contains("delete it"),
            "{err}"
        );
        // Older folders: no `tasks`, so every collected task was injected.
        write(serde_json::json!({"motion_std": 0.0, "grip_slip": 0.2}));
        check_sim_provenance(&dir, &sim(&both, 0.2, None)).unwrap();
        check_sim_provenance(&dir, &sim(&both, 0.2, Some(&both))).unwrap();
        assert!(check_sim_provenance(&dir, &sim(&both, 0.2, Some(&["handover"]))).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
