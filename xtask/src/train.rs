//! `cargo xtask train-encoder --config FILE [--dataset DIR] [--run-dir DIR] [--resume]
//! [--device D]`,
//! `cargo xtask train-foresight --config FILE [--run-dir DIR] [--resume] [--device D]` and
//! `cargo xtask train-policy --config FILE [--run-dir DIR] [--foresight PATH] [--init PATH]
//! [--rollouts FILE] [--resume] [--device D]` (and `oflow train-policy`'s other options): build `oflow` (release) and run stage I or II. What they run is
//! `oflow train-encoder` / `oflow train-foresight` / `oflow train-policy` with the same arguments: data, latent
//! cache, training, the checkpoint and the loss plot all happen there.

use std::process::Command;

use anyhow::{Result, bail};

use crate::{cargo, oflow_bin, phase, run_cmd};

pub fn encoder(args: &[String]) -> Result<()> {
    forward(
        args,
        "train-encoder",
        &["--config", "--dataset", "--run-dir", "--device"],
    )
}

pub fn foresight(args: &[String]) -> Result<()> {
    forward(
        args,
        "train-foresight",
        &["--config", "--run-dir", "--device"],
    )
}

pub fn policy(args: &[String]) -> Result<()> {
    forward(
        args,
        "train-policy",
        &[
            "--config",
            "--run-dir",
            "--device",
            "--foresight",
            "--init",
            "--variant",
            "--steps",
            "--lr",
            "--branch-lr",
            "--encoder",
            "--precompute",
            "--dataset",
            "--cache",
            "--observation",
            "--rollouts",
        ],
    )
}

fn forward(args: &[String], command: &str, valued: &[&str]) -> Result<()> {
    let mut forwarded = Vec::new();
    let mut has_config = false;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            a if valued.contains(&a) => {
                let value = it
                    .next()
                    .ok_or_else(|| anyhow::anyhow!("{a} needs a value"))?;
                has_config |= a == "--config";
                forwarded.extend([a.to_string(), value.clone()]);
            }
            "--resume" => forwarded.push(a.clone()),
            other => bail!(
                "unknown option '{other}' for `cargo xtask {command}` (expected {}, --resume)",
                valued.join(", ")
            ),
        }
    }
    if !has_config {
        bail!("`cargo xtask {command}` needs --config FILE (see configs/README.md)");
    }
    phase("build oflow (release)", || {
        run_cmd(cargo().args(["build", "--release", "-p", "oflow-cli"]))
    })?;
    phase(command, || {
        run_cmd(
            Command::new(oflow_bin("release"))
                .arg(command)
                .args(&forwarded),
        )
    })?;
    Ok(())
}
