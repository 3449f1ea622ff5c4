//! `oflow train-encoder` (stage 0): collect or open the dataset, decode its frames, train a
//! DINOv2-architecture encoder with masked-image modelling, write the Hugging Face folder that
//! every `[encoder] kind = "dinov2"` table can name, and an `encoder.toml` that names it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use oflow_data::{DatasetIdentity, LeRobotDataset, RgbImage};
use oflow_encoder::PreprocessConfig;
use oflow_trainer::stage0::{
    ENCODER_DIR, EncoderArch, EncoderRunOptions, EncoderTrainConfig, EncoderTrainSettings, Frames,
    MaskedImageModelling, Provenance, train_encoder,
};
use serde::{Deserialize, Serialize};

use crate::foresight_cmd::SimSource;

/// `[data]` of a stage-0 config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct EncoderData {
    /// An existing LeRobot dataset (relative paths: to the config file).
    pub dataset: Option<PathBuf>,
    /// Or simulator episodes, collected into `RUN/data` on first use.
    pub sim: Option<SimSource>,
    /// Camera when the dataset has several.
    pub camera: Option<String>,
    /// Use every N-th frame of each episode (consecutive frames are near duplicates).
    #[serde(default = "one")]
    pub frame_stride: usize,
}

fn one() -> usize {
    1
}

/// A whole stage-0 config file (`configs/encoder.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderRunConfig {
    /// Frames.
    #[serde(default)]
    pub data: EncoderData,
    /// Architecture.
    #[serde(default)]
    pub model: EncoderArch,
    /// Objective.
    #[serde(default)]
    pub objective: MaskedImageModelling,
    /// Optimization.
    pub train: EncoderTrainSettings,
}

impl EncoderRunConfig {
    /// Read a config file; relative paths become relative to its folder.
    pub fn load(path: &Path) -> Result<Self> {
        let mut config: Self = oflow_core::config::load_toml(path)?;
        let base = path.parent().unwrap_or(Path::new(""));
        if let Some(p) = &mut config.data.dataset
            && p.is_relative()
        {
            *p = base.join(&*p);
        }
        if config.data.frame_stride == 0 {
            bail!("{}: [data] frame_stride must be at least 1", path.display());
        }
        Ok(config)
    }

    fn stage(&self) -> EncoderTrainConfig {
        EncoderTrainConfig {
            model: self.model.clone(),
            objective: self.objective,
            train: self.train.clone(),
        }
    }
}

/// The preprocessing a stage-0 encoder is trained with and must be used with: frames at their
/// rendered size (no resize or crop), rescaled and normalized with ImageNet's statistics.
pub fn stage0_preprocess() -> PreprocessConfig {
    PreprocessConfig {
        shortest_edge: 0,
        crop: [0, 0],
        ..PreprocessConfig::default()
    }
}

#[derive(Args)]
pub struct TrainEncoderArgs {
    /// Stage-0 config (configs/encoder.toml).
    #[arg(long)]
    config: PathBuf,
    /// Train on this LeRobot dataset instead of the config's `[data]` source.
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Run folder (default: `runs/<config name>`).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Continue the run in --run-dir from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

/// Every `stride`-th frame of every episode of the camera.
fn read_frames(dataset: &LeRobotDataset, camera: &str, stride: usize) -> Result<Vec<RgbImage>> {
    let bar = crate::progress(dataset.num_episodes() as u64, "decode");
    let mut frames = Vec::new();
    for i in 0..dataset.num_episodes() {
        let episode = dataset.read_episode(i)?;
        for f in (0..episode.length).step_by(stride) {
            frames.push(
                episode
                    .image(camera, f)
                    .with_context(|| format!("episode {}, frame {f}", episode.index))?,
            );
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(frames)
}

pub fn run(args: TrainEncoderArgs) -> Result<()> {
    let mut config = EncoderRunConfig::load(&args.config)?;
    if let Some(dataset) = &args.dataset {
        config.data.dataset = Some(dataset.clone());
        config.data.sim = None;
    }
    let run_dir =
        crate::foresight_cmd::prepare_run_dir(&args.config, args.run_dir.as_deref(), args.resume)?;
    let dataset_dir = match (&config.data.dataset, &config.data.sim) {
        (Some(dir), _) => dir.clone(),
        (None, Some(sim)) => crate::foresight_cmd::collect_or_reuse(&run_dir.join("data"), sim)?,
        (None, None) => bail!(
            "{}: no frames: give --dataset DIR or a [data] table with `dataset = \"DIR\"` or `sim = {{ tasks = [...], episodes = N }}`",
            args.config.display()
        ),
    };
    let dataset = LeRobotDataset::open(&dataset_dir)?;
    let camera = oflow_latents::select_camera(&dataset, config.data.camera.as_deref())?;
    let images = read_frames(&dataset, &camera, config.data.frame_stride)?;
    eprintln!(
        "{} frames of '{camera}' from {} episodes of {}",
        images.len(),
        dataset.num_episodes(),
        dataset_dir.display()
    );
    let identity = DatasetIdentity::of(&dataset)?;
    let metadata = BTreeMap::from([
        (
            "oflow.dataset".to_string(),
            serde_json::to_string(&identity)?,
        ),
        ("oflow.dataset_sha256".to_string(), identity.sha256.clone()),
        ("oflow.camera".to_string(), camera.clone()),
    ]);
    let resolved = toml::to_string_pretty(&config).context("serializing the resolved config")?;
    if !args.resume {
        oflow_core::artifact::write_atomic(&run_dir.join("config.toml"), resolved.as_bytes())?;
    }
    let device = oflow_core::device::parse_device(&args.device)?;
    let preprocess = stage0_preprocess();
    let frames = Frames {
        images: &images,
        preprocess: &preprocess,
    };
    let bar = crate::progress(config.train.steps, "train-encoder");
    let started = std::time::Instant::now();
    let summary = train_encoder(
        &config.stage(),
        Provenance {
            resolved_config: serde_json::to_value(&config)?,
            metadata,
        },
        &frames,
        &run_dir,
        &device,
        &EncoderRunOptions {
            resume: args.resume,
            stop_after: None,
        },
        |r| {
            bar.set_position(r.step);
            bar.set_message(format!(
                "loss {:.4} (masked {:.4}, visible {:.4}) lr {:.2e}",
                r.loss, r.masked_error, r.visible_error, r.lr
            ));
        },
    )?;
    bar.finish_and_clear();
    // A ready-made [encoder] table for stage I / II configs and `oflow encode-dataset`.
    let table = format!(
        "# The stage-0 encoder trained in this folder (oflow train-encoder --config {}).\n\
         [encoder]\nkind = \"dinov2\"\nweights = \"{ENCODER_DIR}\"\n\
         preprocess = {{ shortest_edge = 0, crop = [0, 0] }}\n",
        args.config.display()
    );
    oflow_core::artifact::write_atomic(&run_dir.join("encoder.toml"), table.as_bytes())?;
    crate::plot::loss_curve_titled(
        &run_dir.join("metrics.jsonl"),
        &run_dir.join("loss.png"),
        "stage 0: masked-image-modelling loss",
        "pixel MSE (masked + weighted visible)",
    )?;
    let secs = started.elapsed().as_secs_f64();
    eprintln!(
        "trained {} steps in {secs:.1} s ({:.0} frames/s), final loss {:.4}; wrote {} (use {})",
        summary.steps,
        (summary.steps as f64 * config.train.batch_size as f64) / secs.max(1e-9),
        summary.final_loss,
        summary.encoder_dir.display(),
        run_dir.join("encoder.toml").display()
    );
    Ok(())
}
