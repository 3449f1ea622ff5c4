//! `oflow encode-dataset` and `oflow cache ...`: build and inspect latent caches.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use oflow_data::LeRobotDataset;
use oflow_encoder::{EncoderSpec, ImageEncoder};
use oflow_latents::{EncodeOptions, LatentCache, LatentDtype, encode_dataset};

#[derive(Args)]
pub struct EncodeDatasetArgs {
    /// LeRobot dataset folder (v2.1 or v3.0).
    #[arg(long)]
    dataset: PathBuf,
    /// TOML file with an `[encoder]` table (kind = "dinov2" with weights, or "pixel-patch").
    #[arg(long)]
    encoder: PathBuf,
    /// Cache folder to create.
    #[arg(long)]
    out: PathBuf,
    /// Camera feature to encode; needed only when the dataset has several.
    #[arg(long)]
    camera: Option<String>,
    /// Storage precision: f16 (half the disk) or f32 (exact).
    #[arg(long, default_value = "f16")]
    dtype: LatentDtype,
    /// Frames per encoder call.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
    /// Replace an existing cache (only once the new one is complete).
    #[arg(long)]
    overwrite: bool,
}

#[derive(Subcommand)]
pub enum CacheCommand {
    /// Print what a latent cache holds and how it was made.
    Inspect(InspectArgs),
}

#[derive(Args)]
pub struct InspectArgs {
    /// Cache folder.
    cache: PathBuf,
    /// Print the manifest as JSON (without the per-channel statistics) on stdout.
    #[arg(long)]
    json: bool,
}

pub fn encode(args: EncodeDatasetArgs) -> Result<()> {
    // Refuse before loading weights or hashing the dataset.
    if args.out.exists() && !args.overwrite {
        return Err(oflow_core::artifact::ArtifactError::Exists(args.out).into());
    }
    let device = oflow_core::device::parse_device(&args.device)?;
    let spec = EncoderSpec::from_file(&args.encoder)?;
    let encoder = ImageEncoder::from_spec(&spec, &device)
        .with_context(|| format!("building the encoder of {}", args.encoder.display()))?;
    let dataset = LeRobotDataset::open(&args.dataset)?;
    let options = EncodeOptions {
        camera: args.camera,
        dtype: args.dtype,
        batch: args.batch,
        overwrite: args.overwrite,
    };
    eprintln!(
        "encoding {} frames of {} with {}",
        dataset.num_frames(),
        args.dataset.display(),
        encoder.identity().label
    );
    let bar = crate::progress(dataset.num_frames() as u64, "encode");
    let start = std::time::Instant::now();
    let manifest = encode_dataset(&dataset, &encoder, &device, &args.out, &options, |p| {
        bar.set_position(p.frames_done as u64);
        bar.set_message(format!("episode {}/{}", p.episodes_done, p.episodes));
    })
    .with_context(|| {
        format!(
            "encoding {} into {}",
            args.dataset.display(),
            args.out.display()
        )
    })?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    eprintln!(
        "wrote {}: {} episodes, {} frames of {}x{} tokens x {} ({}) in {secs:.1} s ({:.1} frames/s)",
        args.out.display(),
        manifest.episodes.len(),
        manifest.frames,
        manifest.grid[0],
        manifest.grid[1],
        manifest.dim,
        manifest.dtype,
        manifest.frames as f64 / secs.max(1e-9)
    );
    Ok(())
}

pub fn run(cmd: CacheCommand) -> Result<()> {
    let CacheCommand::Inspect(args) = cmd;
    let cache = LatentCache::open(&args.cache)?;
    let m = cache.manifest();
    if args.json {
        let mut value = serde_json::to_value(m)?;
        if let Some(obj) = value.as_object_mut() {
            obj.remove("channel_mean");
            obj.remove("channel_std");
        }
        println!("{}", serde_json::to_string_pretty(&value)?);
        return Ok(());
    }
    let mean_std = m.channel_std.iter().map(|s| *s as f64).sum::<f64>() / m.dim.max(1) as f64;
    eprintln!("cache      {}", args.cache.display());
    eprintln!(
        "encoder    {} [{}], identity {}",
        m.encoder.label,
        m.encoder.kind,
        &m.encoder_digest[..12]
    );
    eprintln!("dataset    {}", m.dataset);
    eprintln!("camera     {}", m.camera);
    eprintln!(
        "latents    {} episodes, {} frames, {}x{} tokens x {} channels, {:?}",
        m.episodes.len(),
        m.frames,
        m.grid[0],
        m.grid[1],
        m.dim,
        m.dtype
    );
    eprintln!("stats      mean channel std {mean_std:.4}");
    Ok(())
}
