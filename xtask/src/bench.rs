//! `cargo xtask bench <sim|data|encoder|foresight|factorization|policy|server|soak|vs-torch|all>
//! [ARGS]`:
//! release-build benchmarks (ARGS go to the bench binary: `bench server POLICY`,
//! `bench soak POLICY [--minutes N] [--clients N]`, `bench foresight --config FILE [--batch B]
//! [--frames F] [--history H] [--reps N] --json`). Each is a `harness = false` bench target
//! that prints a Markdown table; copy it into `docs/BENCHMARKS.md` with the machine it ran on.
//! `soak` drives the release `oflow serve` as a process (built first) for 10 minutes by
//! default, so `all` leaves it out, as it does `vs-torch` (its own module: the foresight DiT,
//! the action expert and DINOv2-B against PyTorch references, which need a 5.6 GB venv), and
//! `gpu` (its own module: the policy benchmark built with a GPU feature, for a GPU machine).

use std::ffi::OsString;

use anyhow::{Result, bail};

use crate::{cargo, phase, run_cmd};

pub fn run(args: &[String]) -> Result<()> {
    let which = args.first().map(String::as_str).unwrap_or("all");
    if which == "vs-torch" {
        return crate::vs_torch::run(&args[1..]);
    }
    if which == "gpu" {
        return crate::gpu::bench(&args[1..]);
    }
    let targets: &[(&str, &str)] = match which {
        "sim" => &[("oflow-sim", "sim")],
        "data" => &[("oflow-data", "data")],
        "encoder" => &[("oflow-encoder", "encoder")],
        "foresight" => &[("oflow-foresight", "foresight")],
        "factorization" => &[("oflow-factorization", "factorize")],
        "policy" => &[("oflow-policy", "policy")],
        "server" => &[("oflow-server", "server")],
        "soak" => &[("oflow-server", "soak")],
        "vl" => &[("oflow-vl", "vl")],
        "all" => &[
            ("oflow-sim", "sim"),
            ("oflow-data", "data"),
            ("oflow-encoder", "encoder"),
            ("oflow-foresight", "foresight"),
            ("oflow-factorization", "factorize"),
            ("oflow-policy", "policy"),
            ("oflow-server", "server"),
        ],
        other => {
            bail!(
                "unknown benchmark '{other}': expected sim, data, encoder, foresight, factorization, policy, server, soak, vl, vs-torch, gpu or all"
            )
        }
    };
    if which == "soak" {
        phase("build oflow (release)", || {
            run_cmd(cargo().args(["build", "--release", "-p", "oflow-cli"]))
        })?;
    }
    for (package, bench) in targets {
        phase(&format!("bench {bench}"), || {
            let mut cmd = cargo();
            cmd.args(["bench", "-p", package, "--bench", bench]);
            let mut bench_args: Vec<OsString> = Vec::new();
            if *bench == "soak" {
                bench_args.push("--oflow".into());
                bench_args.push(crate::oflow_bin("release").into());
            }
            // cargo runs benches in the package folder: paths are the workspace's.
            bench_args.extend(args.iter().skip(1).map(|a| {
                let p = crate::root().join(a);
                if p.exists() {
                    p.into_os_string()
                } else {
                    a.into()
                }
            }));
            if !bench_args.is_empty() {
                cmd.arg("--").args(bench_args);
            }
            run_cmd(&mut cmd)
        })?;
    }
    Ok(())
}
