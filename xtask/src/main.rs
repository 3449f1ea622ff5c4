//! Project automation: `cargo xtask <task>`. One module per task; each shells out to cargo and
//! the `oflow` binary, so what it runs is exactly what a person could type.

mod base;
mod bench;
mod demo;
mod fuzz;
mod gpu;
mod metaworld;
mod serve;
mod test;
mod train;
mod vs_torch;

use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result, bail};

fn main() {
    if let Err(err) = run() {
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (task, rest) = args
        .split_first()
        .map(|(t, r)| (t.as_str(), r))
        .unwrap_or(("help", &[]));
    match task {
        "test" => test::run(rest),
        "openpi-check" => test::openpi_check(rest),
        "bench" => bench::run(rest),
        "check-gpu" => gpu::check(rest),
        "fuzz" => fuzz::run(rest),
        "demo" => demo::run(rest),
        "smoke" => demo::smoke(rest),
        "metaworld" => metaworld::run(rest),
        "train-base" => base::run(rest),
        "train-encoder" => train::encoder(rest),
        "train-foresight" => train::foresight(rest),
        "train-policy" => train::policy(rest),
        "help" | "--help" | "-h" => {
            eprintln!(
                "cargo xtask <task>\n\n\
                 tasks:\n  \
                 test [--wgpu]          fmt check, clippy, docs, every workspace test (phase timings)\n  \
                 openpi-check [--repeat N] [--python PY]  the openpi-client phase of `test`, N times (default 20)\n  \
                 bench <sim|data|encoder|foresight|factorization|policy|server|soak|vl|vs-torch|gpu|all>  release-build benchmarks (results go to docs/BENCHMARKS.md by hand; soak POLICY [--minutes N]: oflow serve under 16 clients; vs-torch [--config FILE] [--head-config FILE]: the foresight DiT, the action expert and DINOv2-B against PyTorch eager references, same shapes and threads, after a parity check; gpu [--backend cuda|wgpu|vulkan] [--device SPEC] [--reps N] [--size paper|demo]: the paper-size policy chunk and stage-I step on a GPU)\n  \
                 check-gpu              cargo check of the oflow binary and the GPU benchmark with the cuda and wgpu features (no GPU needed)\n  \
                 fuzz [--minutes N]     the fuzz harnesses' long run (default 10 minutes; `test` runs a short pass)\n  \
                 demo [--run-dir DIR] [--robustness] [--episodes N] [--validation] [--retrain-base] [--retrain-encoder]  the main job: data, stage I, every variant fine-tuned from the shipped plain base, closed-loop evaluation on the test seeds (--validation: the validation seeds), paired statistics, report.md and results.json (--retrain-base: the base trained afresh; --retrain-encoder: stage 0 afresh instead of the shipped encoder, and with it the base)\n  \
                 smoke [--run-dir DIR]  the same pipeline with tiny settings (and on the tiny DINOv2 fixture)\n  \
                 metaworld [--run-dir DIR] [--episodes N] [--eval-episodes N] [--validation] [--python PY]  the MetaWorld benchmark (resumable): collect, stage 0, train, evaluate through oflow serve on the test seeds (--validation: the validation seeds), paired statistics\n  \
                 train-base [--run-dir DIR] [--continue-from FILE] [--install]  the plain base the demo fine-tunes from: 600 demonstrations per task, configs/base-policy.toml, then base-policy-continue.toml, base-policy-words.toml and base-policy-words-anneal.toml each from the last (--continue-from: skip the first phase and continue FILE; --install: write it to configs/policies/ and print its SHA-256)\n  \
                 train-encoder --config FILE [--dataset DIR] [--run-dir DIR] [--resume]  stage 0: a DINOv2-architecture encoder by masked-image modelling on the frames\n  \
                 train-foresight --config FILE [--run-dir DIR] [--resume]  stage I: data, latent cache, training\n  \
                 train-policy --config FILE [--run-dir DIR] [--foresight PATH] [--init PATH] [--rollouts FILE] [--resume]  stage II (any other `oflow train-policy` option too)"
            );
            Ok(())
        }
        other => {
            bail!(
                "unknown task '{other}': expected test, openpi-check, bench, check-gpu, fuzz, demo, smoke, metaworld, train-base, train-encoder, train-foresight or train-policy (see `cargo xtask help`)"
            )
        }
    }
}

/// The workspace root (xtask lives one level below it).
fn root() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask is inside the workspace")
        .to_path_buf()
}

/// The `oflow` binary of a build profile (`debug` or `release`) in the target folder cargo
/// uses (`CARGO_TARGET_DIR` when set).
fn oflow_bin(profile: &str) -> std::path::PathBuf {
    std::env::var_os("CARGO_TARGET_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| root().join("target"))
        .join(profile)
        .join("oflow")
}

/// Run a command from the workspace root, failing with its command line if it fails.
fn run_cmd(cmd: &mut Command) -> Result<()> {
    let line = format!("{cmd:?}");
    let status = cmd
        .current_dir(root())
        .status()
        .with_context(|| format!("cannot start {line}"))?;
    if !status.success() {
        bail!("{line} failed ({status})");
    }
    Ok(())
}

/// Give `cmd` a runtime folder when the environment has none: wgpu's Vulkan loader (lavapipe
/// on a machine without a GPU) needs one.
fn with_runtime_dir(cmd: &mut Command) -> Result<()> {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        let dir = std::env::temp_dir().join("oflow-xdg");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        cmd.env("XDG_RUNTIME_DIR", dir);
    }
    Ok(())
}

fn cargo() -> Command {
    Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
}

/// Time a named phase and print how long it took.
fn phase(name: &str, f: impl FnOnce() -> Result<()>) -> Result<f64> {
    eprintln!("==> {name}");
    let start = Instant::now();
    f().with_context(|| format!("phase '{name}'"))?;
    let secs = start.elapsed().as_secs_f64();
    eprintln!("==> {name}: {secs:.1} s");
    Ok(secs)
}
