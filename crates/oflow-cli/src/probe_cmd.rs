//! `oflow probe`: a linear probe of a latent cache against the privileged scene state of the
//! dataset it was made from (per task and quantity: λ chosen on validation episodes, R² on
//! test episodes). A diagnostic of the encoder, not of a policy.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use oflow_probe::{ProbeOptions, probe_paths};

#[derive(Args)]
pub struct ProbeArgs {
    /// The dataset (it must record `observation.environment_state`).
    #[arg(long)]
    dataset: PathBuf,
    /// A latent cache made from that dataset (`oflow encode-dataset`).
    #[arg(long)]
    cache: PathBuf,
    /// Fraction of each task's episodes used for training (in episode order).
    #[arg(long, default_value_t = 0.6)]
    train_fraction: f64,
    /// Fraction used for choosing λ; the rest are the test episodes.
    #[arg(long, default_value_t = 0.2)]
    val_fraction: f64,
    /// Use every N-th frame (bounds memory for wide encoders).
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Give the read-out the episode's instruction too (features `z ⊗ [1, one-hot of the
    /// words that vary]`): what a language-conditioned policy can read, when the instruction
    /// picks the object among look-alikes.
    #[arg(long)]
    condition_on_instruction: bool,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    json: bool,
}

pub fn run(args: ProbeArgs) -> Result<()> {
    let options = ProbeOptions {
        train_fraction: args.train_fraction,
        val_fraction: args.val_fraction,
        stride: args.stride,
        lambdas: Vec::new(),
        condition_on_instruction: args.condition_on_instruction,
    };
    let report = probe_paths(&args.dataset, &args.cache, &options).with_context(|| {
        format!(
            "probing {} against {}",
            args.cache.display(),
            args.dataset.display()
        )
    })?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "linear probe of {} ({} features per frame{}); R² on test episodes (validation R², λ)",
        report.encoder,
        report.features,
        if report.instruction_conditioned {
            ", conditioned on the instruction"
        } else {
            ""
        }
    );
    for task in &report.tasks {
        let [train, val, test] = task.episodes.each_ref().map(Vec::len);
        println!("{} ({train} / {val} / {test} episodes):", task.task);
        for q in &task.quantities {
            println!(
                "  {:<10} R² {:>7.3}   (val {:.3}, λ {:.3e}; {} / {} / {} frames)",
                q.quantity, q.test_r2, q.val_r2, q.lambda, q.frames[0], q.frames[1], q.frames[2]
            );
        }
        for (q, why) in &task.skipped {
            println!("  {q:<10} skipped: {why}");
        }
    }
    Ok(())
}
