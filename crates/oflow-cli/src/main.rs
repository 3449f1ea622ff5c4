//! `oflow`: the command-line interface. The only place (with xtask) that reads argv and the
//! environment; every command is a thin layer over the library crates.
//!
//! Output convention: progress bars and human-readable reports go to stderr; with `--json` a
//! command writes only JSON to stdout. Listings (`oflow sim tasks`) print their lines to
//! stdout.

mod dagger;
mod dataset_cmd;
mod device_cmd;
mod encoder_cmd;
mod factorize_cmd;
mod foresight_cmd;
mod latents_cmd;
mod open_loop_cmd;
mod plot;
mod policy_cmd;
mod probe_cmd;
mod serve_cmd;
mod sim_cmd;
mod train_encoder_cmd;
mod vl_cmd;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "oflow",
    version,
    about = "OFlow: object-aware temporal foresight for VLA policies"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The embedded tabletop simulator: tasks, demonstrations, renders, expert evaluation.
    #[command(subcommand)]
    Sim(sim_cmd::SimCommand),
    /// LeRobot-format datasets.
    #[command(subcommand)]
    Dataset(dataset_cmd::DatasetCommand),
    /// Image encoders (DINOv2).
    #[command(subcommand)]
    Encoder(encoder_cmd::EncoderCommand),
    /// Encode every frame of a dataset into a latent cache (what stage I and II train on).
    EncodeDataset(latents_cmd::EncodeDatasetArgs),
    /// Linear probe of a latent cache: R² of ridge regression to the privileged scene state
    /// (per task and quantity, λ on validation episodes, R² on test episodes).
    Probe(probe_cmd::ProbeArgs),
    /// Latent caches made by `encode-dataset`.
    #[command(subcommand)]
    Cache(latents_cmd::CacheCommand),
    /// Stage 0: train a DINOv2-architecture encoder on a dataset's frames (masked-image
    /// modelling) and write it as a Hugging Face folder, for when no DINOv2 weights exist.
    TrainEncoder(train_encoder_cmd::TrainEncoderArgs),
    /// Stage I: collect or open the data, build the latent cache, train the foresight model.
    TrainForesight(foresight_cmd::TrainArgs),
    /// Foresight checkpoints: evaluation.
    #[command(subcommand)]
    Foresight(foresight_cmd::ForesightCommand),
    /// Stage II: train the action expert with the foresight model and VL frozen; writes a
    /// self-contained policy.safetensors.
    TrainPolicy(policy_cmd::TrainPolicyArgs),
    /// Stage II's foresight rollouts of every training frame, once, on every core: `oflow`
    /// and `no-oa` fine-tunes of one config then read them (`train-policy --rollouts`).
    PrecomputeRollouts(policy_cmd::PrecomputeRolloutsArgs),
    /// Closed-loop success of a policy in the simulator (95 % Wilson intervals).
    Eval(policy_cmd::EvalArgs),
    /// A policy's error on recorded (held-out) demonstrations: first action and whole chunk.
    OpenLoop(open_loop_cmd::OpenLoopArgs),
    /// Serve a policy over the openpi websocket protocol (openpi-client works unchanged).
    Serve(serve_cmd::ServeArgs),
    /// Object-aware factorization: hierarchical K-means over patch features.
    Factorize(factorize_cmd::FactorizeCmd),
    /// GR00T N1.5's vision-language backbone (Eagle 2.5) in-process.
    #[command(subcommand)]
    Vl(vl_cmd::VlCommand),
    /// Compute backends.
    #[command(subcommand)]
    Device(DeviceCommand),
}

#[derive(Subcommand)]
enum DeviceCommand {
    /// Check that a backend is compiled in and computes correctly; report matmul GFLOP/s.
    Check(device_cmd::CheckArgs),
}

fn main() {
    keep_freed_buffers();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sim(cmd) => sim_cmd::run(cmd),
        Command::Dataset(cmd) => dataset_cmd::run(cmd),
        Command::Device(DeviceCommand::Check(args)) => device_cmd::check(args),
        Command::Encoder(cmd) => encoder_cmd::run(cmd),
        Command::EncodeDataset(args) => latents_cmd::encode(args),
        Command::Cache(cmd) => latents_cmd::run(cmd),
        Command::Probe(args) => probe_cmd::run(args),
        Command::TrainEncoder(args) => train_encoder_cmd::run(args),
        Command::TrainForesight(args) => foresight_cmd::train(args),
        Command::Foresight(cmd) => foresight_cmd::run(cmd),
        Command::Factorize(cmd) => factorize_cmd::run(cmd),
        Command::TrainPolicy(args) => policy_cmd::train(args),
        Command::PrecomputeRollouts(args) => policy_cmd::precompute_rollouts(args),
        Command::Eval(args) => policy_cmd::eval(args),
        Command::OpenLoop(args) => open_loop_cmd::run(args),
        Command::Serve(args) => serve_cmd::run(args),
        Command::Vl(cmd) => vl_cmd::run(cmd),
    };
    if let Err(err) = result {
        // One line: the cause chain joined by ": ".
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}

/// Keeps freed tensor buffers in the heap instead of handing them back to the kernel.
///
/// glibc serves an allocation above its (dynamic) mmap threshold with fresh pages and unmaps
/// them on free, and trims the heap's top as soon as it passes twice that. A training step or
/// a rollout allocates and frees hundreds of buffers of a few hundred KiB to a few MiB, so the
/// process kept faulting in and zeroing new pages: a quarter of stage I's time was system
/// time (docs/BENCHMARKS.md, "CPU path"). Fixed thresholds (32 MiB, the largest glibc allows
/// for mmap; 512 MiB of free heap before trimming) keep those buffers for reuse. No result
/// changes; the peak resident memory of a stage-I run stayed within 5 %.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_buffers() {
    // SAFETY: mallopt only sets allocator parameters; it runs first in main, before any
    // thread exists. A rejected value (return 0) leaves glibc's default, which is correct.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn keep_freed_buffers() {}

/// A progress bar on stderr with ETA (hidden when stderr is not a terminal).
pub(crate) fn progress(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} eta {eta} {msg}",
        )
        .expect("valid template"),
    );
    bar.set_prefix(what.to_string());
    bar
}

/// Encode RGB8 as PNG and write it atomically.
pub(crate) fn write_png(
    path: &std::path::Path,
    width: u32,
    height: u32,
    rgb: &[u8],
) -> anyhow::Result<()> {
    use anyhow::Context;
    let png = oflow_data::encode_png(width, height, rgb).map_err(anyhow::Error::msg)?;
    oflow_core::artifact::write_atomic(path, &png)
        .with_context(|| format!("writing {}", path.display()))
}

/// Tile equally sized RGB8 images into a grid with `columns` columns.
pub(crate) fn tile(images: &[(u32, u32, &[u8])], columns: usize) -> (u32, u32, Vec<u8>) {
    let (w, h) = (images[0].0 as usize, images[0].1 as usize);
    let columns = columns.min(images.len()).max(1);
    let rows = images.len().div_ceil(columns);
    let (tw, th) = (w * columns, h * rows);
    let mut out = vec![0u8; tw * th * 3];
    for (k, (_, _, rgb)) in images.iter().enumerate() {
        let (cx, cy) = ((k % columns) * w, (k / columns) * h);
        for y in 0..h {
            let src = &rgb[y * w * 3..(y + 1) * w * 3];
            let dst = ((cy + y) * tw + cx) * 3;
            out[dst..dst + w * 3].copy_from_slice(src);
        }
    }
    (tw as u32, th as u32, out)
}
