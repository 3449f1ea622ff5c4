//! `cargo xtask check-gpu` and `cargo xtask bench gpu`: the GPU builds, for a machine without a
//! GPU (check) and for a person with one (bench).
//!
//! `check-gpu` runs `cargo check` of the `oflow` binary and of the GPU benchmark with each GPU
//! feature (`cuda`, `wgpu`), so a change that breaks a build nobody here can run shows before
//! it reaches a GPU machine. It does not run anything on a GPU and needs no GPU driver or CUDA
//! toolkit (burn's CUDA runtime loads the driver when a device is first used). CI leaves it out:
//! a cold check of both features adds more than the cold run's budget leaves.
//!
//! burn 0.22's `cuda` backend compiles kernels through cubecl's LLVM, whose build scripts
//! download an LLVM 23 bundle (`tracel-llvm-bundler`, into `~/.local/share/tracel`) and build
//! C++ shims against it. A machine without network cannot do that, so the `cuda` check runs
//! with `DOCS_RS=1`, the switch with which those two build scripts skip the native part (as on
//! docs.rs): the Rust code is type-checked in full, and nothing is linked, which a check never
//! does anyway. A real `cuda` build needs that download once, on a machine with network.
//!
//! `bench gpu [--backend cuda|wgpu|vulkan] [--device SPEC] [--reps N] [--size paper|demo]`
//! builds `oflow-policy`'s `policy` benchmark with that backend's feature (release) and runs it
//! on the device (default `cuda:0`, `wgpu` or `vulkan`): the paper-size policy chunk stage by
//! stage (DINOv2-B at 224 px, the 12-layer foresight DiT rolled out M = 4 frames of T = 4
//! steps, K-means with K = 1, 2, 4, 8, GR00T N1.5's head with the object branch) and a
//! paper-size stage-I training step (batch 1 × 2 frames of 16 × 16 × 768). Random weights:
//! latency does not depend on them.

use anyhow::{Result, bail};

use crate::{cargo, phase, run_cmd};

/// The GPU features `check-gpu` builds, one after the other.
const FEATURES: [&str; 2] = ["cuda", "wgpu"];

pub fn check(args: &[String]) -> Result<()> {
    if let Some(other) = args.first() {
        bail!("unknown option '{other}' for `cargo xtask check-gpu` (it takes none)");
    }
    for feature in FEATURES {
        let check = |args: &[&str]| {
            let mut cmd = cargo();
            cmd.arg("check").args(args).args(["--features", feature]);
            if feature == "cuda" {
                cmd.env("DOCS_RS", "1");
            }
            run_cmd(&mut cmd)
        };
        phase(
            &format!("check the oflow binary with --features {feature}"),
            || check(&["-p", "oflow-cli"]),
        )?;
        phase(
            &format!("check the GPU benchmark with --features {feature}"),
            || check(&["-p", "oflow-policy", "--bench", "policy"]),
        )?;
    }
    Ok(())
}

pub fn bench(args: &[String]) -> Result<()> {
    let mut backend = "cuda".to_string();
    let mut device = None;
    let mut passed: Vec<String> = vec!["--stage1".into()];
    let mut size = "paper".to_string();
    let mut it = args.iter();
    while let Some(arg) = it.next() {
        let mut value = |flag: &str| -> Result<String> {
            match it.next() {
                Some(v) => Ok(v.clone()),
                None => bail!("{flag} needs a value"),
            }
        };
        match arg.as_str() {
            "--backend" => backend = value("--backend")?,
            "--device" => device = Some(value("--device")?),
            "--size" => size = value("--size")?,
            "--reps" => {
                passed.push("--reps".into());
                passed.push(value("--reps")?);
            }
            other => bail!(
                "unknown option '{other}' for `cargo xtask bench gpu` (expected --backend \
                 cuda|wgpu|vulkan, --device SPEC, --size paper|demo, --reps N)"
            ),
        }
    }
    let default_device = match backend.as_str() {
        "cuda" => "cuda:0",
        "wgpu" => "wgpu",
        "vulkan" => "vulkan",
        other => bail!("--backend {other}: expected cuda, wgpu or vulkan"),
    };
    let device = device.unwrap_or_else(|| default_device.to_string());
    passed.extend(["--device".into(), device.clone(), "--size".into(), size]);
    phase(&format!("bench gpu ({backend}, {device})"), || {
        let mut cmd = cargo();
        cmd.args([
            "bench",
            "-p",
            "oflow-policy",
            "--bench",
            "policy",
            "--features",
            &backend,
            "--",
        ])
        .args(&passed);
        crate::with_runtime_dir(&mut cmd)?;
        run_cmd(&mut cmd)
    })?;
    Ok(())
}
