//! `cargo xtask train-foresight --config FILE [--run-dir DIR] [--resume] [--device D]`: build
//! `oflow` (release) and run stage I. What it runs is `oflow train-foresight` with the same
//! arguments: data collection (for a simulator source), the latent cache, training, the
//! checkpoint and the loss plot all happen there.

use std::process::Command;

use anyhow::{Result, bail};

use crate::{cargo, oflow_bin, phase, run_cmd};

pub fn foresight(args: &[String]) -> Result<()> {
    let mut forwarded = Vec::new();
    let mut has_config = false;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--config" | "--run-dir" | "--device" => {
                let value = it
                    .next()
                    .ok_or_else(|| anyhow::anyhow!("{a} needs a value"))?;
                has_config |= a == "--config";
                forwarded.extend([a.clone(), value.clone()]);
            }
            "--resume" => forwarded.push(a.clone()),
            other => bail!(
                "unknown option '{other}' for `cargo xtask train-foresight` (expected --config FILE, --run-dir DIR, --resume, --device D)"
            ),
        }
    }
    if !has_config {
        bail!("`cargo xtask train-foresight` needs --config FILE (e.g. configs/smoke.toml)");
    }
    phase("build oflow (release)", || {
        run_cmd(cargo().args(["build", "--release", "-p", "oflow-cli"]))
    })?;
    phase("train foresight", || {
        run_cmd(
            Command::new(oflow_bin("release"))
                .arg("train-foresight")
                .args(&forwarded),
        )
    })?;
    Ok(())
}
