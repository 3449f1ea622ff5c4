//! `cargo xtask test [--wgpu]`: the project's test command (CI runs exactly this).
//!
//! Phases: `cargo fmt --check`, clippy with `-D warnings` on every target, `cargo doc
//! --no-deps` with warnings denied, then every workspace test (unit, integration, doctests
//! and the end-to-end package `oflow-tests`, which drives the `oflow` binary). Dependencies are
//! optimized in test builds (see the workspace `Cargo.toml`), so the end-to-end tests run on an
//! optimized build. Where FFmpeg's development libraries are installed, the `ffmpeg` feature
//! is linted and its tests run last. `--wgpu` lints and runs the feature-gated GPU-path tests
//! on a CPU wgpu adapter: a matmul with its backward, and a whole `oflow` policy, whose
//! rollout must give the CPU's latents.

use anyhow::{Context, Result, bail};

use std::ffi::OsStr;
use std::process::Command;

use crate::serve::Served;
use crate::{cargo, oflow_bin, phase, run_cmd};

/// A dataset written by the `oflow` binary must read in the Python stack (pyarrow + Pillow)
/// with the column types LeRobot writes.
fn python_interop(python: &OsStr) -> Result<()> {
    let oflow = oflow_bin("debug");
    let dir = std::env::temp_dir().join(format!("oflow-interop-{}", std::process::id()));
    let data = dir.join("data");
    let result = (|| {
        run_cmd(
            Command::new(&oflow)
                .args([
                    "sim",
                    "collect",
                    "--task",
                    "all",
                    "--episodes",
                    "2",
                    "--seed",
                    "7",
                    "--out",
                ])
                .arg(&data),
        )?;
        run_cmd(
            Command::new(python)
                .arg("tests/python/check_lerobot_dataset.py")
                .arg(&data)
                .arg("tests/fixtures/lerobot/v2.1"),
        )
    })();
    let _ = std::fs::remove_dir_all(&dir);
    result
}

/// `oflow serve` on the policy the smoke pipeline trains, driven by the real `openpi-client`
/// (tests/python/openpi_client_check.py), then stopped with SIGTERM, which must end it cleanly;
/// `repeat` times, each against a fresh server, on one trained policy.
fn openpi_client(python: &OsStr, repeat: usize) -> Result<()> {
    let oflow = oflow_bin("debug");
    let dir = std::env::temp_dir().join(format!("oflow-openpi-{}", std::process::id()));
    let result = (|| {
        let policy = crate::demo::smoke_pipeline(&oflow, &dir, false)?;
        for round in 1..=repeat {
            let server = Served::start(
                &oflow,
                &policy,
                &[
                    "--api-key",
                    "ci-key",
                    "--max-batch",
                    "4",
                    "--max-message-mib",
                    "1",
                ],
                std::process::Stdio::inherit(),
            )?;
            let checked = run_cmd(
                Command::new(python)
                    .arg("tests/python/openpi_client_check.py")
                    .args([server.port.as_str(), "ci-key", "1"]),
            );
            let stopped = server.stop();
            checked.with_context(|| format!("round {round} of {repeat}"))?;
            stopped.with_context(|| format!("round {round} of {repeat}"))?;
            eprintln!("    round {round}/{repeat}: passed; oflow serve stopped cleanly on SIGTERM");
        }
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&dir);
    result
}

/// `cargo xtask openpi-check [--repeat N] [--python PY]`: the openpi-client phase of
/// `cargo xtask test` on its own, `N` times in a row (default 20), to show it is not flaky.
/// The interpreter is `--python` or `OFLOW_OPENPI_PYTHON` (a venv with
/// tests/python/requirements-openpi.txt).
pub fn openpi_check(args: &[String]) -> Result<()> {
    let mut repeat = 20usize;
    let mut python = std::env::var_os("OFLOW_OPENPI_PYTHON");
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--repeat" => {
                let v = it.next().context("--repeat needs a number")?;
                repeat = v
                    .parse()
                    .ok()
                    .filter(|n| *n > 0)
                    .with_context(|| format!("--repeat {v}: expected a positive count"))?;
            }
            "--python" => python = Some(it.next().context("--python needs a path")?.into()),
            other => bail!(
                "unknown option '{other}' for `cargo xtask openpi-check` (expected --repeat N, --python PY)"
            ),
        }
    }
    let python = python.context(
        "no interpreter: pass --python PY or set OFLOW_OPENPI_PYTHON to a venv with \
         tests/python/requirements-openpi.txt installed",
    )?;
    run_cmd(cargo().args(["build", "-p", "oflow-cli"]))?;
    phase(
        &format!("openpi-client against oflow serve, {repeat} rounds"),
        || openpi_client(&python, repeat),
    )?;
    Ok(())
}

/// Whether FFmpeg's development libraries (what the `ffmpeg` feature links) are installed.
fn ffmpeg_installed() -> bool {
    Command::new("pkg-config")
        .args(["--exists", "libavcodec", "libavformat"])
        .status()
        .is_ok_and(|s| s.success())
}

/// The `ffmpeg` feature (H.264 and HEVC through FFmpeg's libavcodec): clippy with it, then
/// `oflow-data`'s decoding tests (parity with PyAV on H.264 and HEVC fixtures) and the `oflow`
/// binary built with it on an H.264 dataset. `--workspace` keeps the workspace's feature
/// resolution, so only the crates that depend on `oflow-data` build twice. Run last: the
/// feature build replaces `target/debug/oflow` until the next default build.
fn ffmpeg_feature() -> Result<()> {
    let feature = ["--workspace", "--features", "oflow-cli/ffmpeg"];
    run_cmd(
        cargo()
            .arg("clippy")
            .args(feature)
            .args(["--all-targets", "--", "-D", "warnings"]),
    )?;
    run_cmd(
        cargo()
            .arg("test")
            .args(feature)
            .args(["--test", "video_codecs", "--test", "ffmpeg"]),
    )
}

pub fn run(args: &[String]) -> Result<()> {
    let mut wgpu = false;
    for a in args {
        match a.as_str() {
            "--wgpu" => wgpu = true,
            other => bail!("unknown option '{other}' for `cargo xtask test` (expected --wgpu)"),
        }
    }
    let mut timings = Vec::new();
    timings.push((
        "fmt",
        phase("fmt", || run_cmd(cargo().args(["fmt", "--all", "--check"])))?,
    ));
    timings.push((
        "clippy",
        phase("clippy", || {
            run_cmd(cargo().args([
                "clippy",
                "--workspace",
                "--all-targets",
                "--",
                "-D",
                "warnings",
            ]))
        })?,
    ));
    timings.push((
        "doc",
        phase("doc", || {
            run_cmd(
                cargo()
                    .args(["doc", "--workspace", "--no-deps"])
                    .env("RUSTDOCFLAGS", "-D warnings"),
            )
        })?,
    ));
    timings.push((
        "test",
        phase("test", || {
            // The end-to-end tests drive the `oflow` binary of the same profile.
            run_cmd(cargo().args(["build", "-p", "oflow-cli"]))?;
            run_cmd(cargo().args(["test", "--workspace"]))
        })?,
    ));
    match std::env::var_os("OFLOW_PYTHON") {
        Some(python) => timings.push((
            "python",
            phase("python interop", || python_interop(&python))?,
        )),
        None => eprintln!(
            "==> python interop: skipped (set OFLOW_PYTHON to an interpreter with \
             tests/python/requirements.txt installed; .ci/run does)"
        ),
    }
    match std::env::var_os("OFLOW_OPENPI_PYTHON") {
        Some(python) => timings.push((
            "openpi",
            phase("openpi-client against oflow serve", || {
                openpi_client(&python, 1)
            })?,
        )),
        None => eprintln!(
            "==> openpi-client: skipped (set OFLOW_OPENPI_PYTHON to an interpreter with \
             tests/python/requirements-openpi.txt installed; .ci/run does)"
        ),
    }
    if wgpu {
        // lavapipe needs a runtime dir; the first use compiles shaders (~12 s).
        timings.push((
            "wgpu",
            phase("wgpu", || {
                // A matmul and its backward (oflow-core), and a whole `oflow` policy with its
                // rollout against the CPU's (oflow-policy), linted and run with one feature
                // set, so burn is built with wgpu once, not once per package.
                let packages = [
                    "-p",
                    "oflow-core",
                    "-p",
                    "oflow-policy",
                    "--features",
                    "oflow-core/wgpu,oflow-policy/wgpu",
                ];
                run_cmd(cargo().arg("clippy").args(packages).args([
                    "--all-targets",
                    "--",
                    "-D",
                    "warnings",
                ]))?;
                let mut cmd = cargo();
                cmd.arg("test").args(packages).args(["--", "wgpu"]);
                crate::with_runtime_dir(&mut cmd)?;
                run_cmd(&mut cmd)
            })?,
        ));
    }
    if ffmpeg_installed() {
        timings.push(("ffmpeg", phase("ffmpeg feature", ffmpeg_feature)?));
    } else {
        eprintln!(
            "==> ffmpeg feature: skipped (FFmpeg's development libraries are not installed: \
             apt-get install libavcodec-dev libavformat-dev libclang-dev pkg-config; .ci/run does)"
        );
    }
    eprintln!("phase timings:");
    for (name, secs) in &timings {
        eprintln!("  {name:<8} {secs:7.1} s");
    }
    Ok(())
}
