//! `cargo xtask demo [--run-dir DIR] [--episodes N]`: the main job, until the policy exists:
//! build `oflow` (release), collect expert demonstrations of every simulator task into a
//! LeRobot v2.1 dataset, inspect it (stats, contact sheet), render one GIF per task, and
//! measure the scripted experts' success rate under each perturbation.

use std::path::PathBuf;
use std::process::Command;

use anyhow::{Result, bail};

use crate::{cargo, oflow_bin, phase, root, run_cmd};

const TASKS: [&str; 5] = ["reach", "push", "pick-place", "conveyor-pick", "handover"];
const PERTURBATIONS: [&str; 7] = [
    "camera",
    "robot",
    "language",
    "light",
    "background",
    "noise",
    "layout",
];

pub fn run(args: &[String]) -> Result<()> {
    let mut run_dir = root().join("runs/demo");
    let mut episodes = 20usize;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--run-dir" => {
                run_dir = PathBuf::from(
                    it.next()
                        .ok_or_else(|| anyhow::anyhow!("--run-dir needs a value"))?,
                )
            }
            "--episodes" => {
                episodes = it
                    .next()
                    .ok_or_else(|| anyhow::anyhow!("--episodes needs a value"))?
                    .parse()?
            }
            other => bail!(
                "unknown option '{other}' for `cargo xtask demo` (expected --run-dir DIR, --episodes N)"
            ),
        }
    }
    std::fs::create_dir_all(&run_dir)?;
    phase("build oflow (release)", || {
        run_cmd(cargo().args(["build", "--release", "-p", "oflow-cli"]))
    })?;
    let oflow = oflow_bin("release");
    let data = run_dir.join("data");
    let n = episodes.to_string();
    phase("collect demonstrations", || {
        run_cmd(
            Command::new(&oflow)
                .args([
                    "sim",
                    "collect",
                    "--task",
                    "all",
                    "--episodes",
                    &n,
                    "--seed",
                    "0",
                    "--overwrite",
                    "--out",
                ])
                .arg(&data),
        )
    })?;
    phase("inspect dataset", || {
        run_cmd(
            Command::new(&oflow)
                .args(["dataset", "inspect", "--validate", "--contact-sheet"])
                .arg(run_dir.join("contact_sheet.png"))
                .arg(&data),
        )
    })?;
    phase("render episodes", || {
        for task in TASKS {
            run_cmd(
                Command::new(&oflow)
                    .args(["sim", "render", "--task", task, "--seed", "100", "--out"])
                    .arg(run_dir.join(format!("{task}.gif"))),
            )?;
        }
        Ok(())
    })?;
    phase("expert success under perturbations", || {
        run_cmd(Command::new(&oflow).args([
            "sim",
            "eval-expert",
            "--task",
            "all",
            "--episodes",
            "50",
            "--seed",
            "10000",
        ]))?;
        for p in PERTURBATIONS {
            eprintln!("-- perturbation {p}");
            run_cmd(Command::new(&oflow).args([
                "sim",
                "eval-expert",
                "--task",
                "all",
                "--episodes",
                "20",
                "--seed",
                "10000",
                "--perturbation",
                p,
            ]))?;
        }
        Ok(())
    })?;
    eprintln!("demo outputs in {}", run_dir.display());
    Ok(())
}
