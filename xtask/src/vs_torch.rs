//! `cargo xtask bench vs-torch [--config FILE] [--head-config FILE] [--batch B] [--frames F]
//! [--history H] [--reps N] [--python PY]`: the foresight DiT and the action expert timed side
//! by side with PyTorch eager references of them (benches/python/foresight_torch.py,
//! action_expert_torch.py), and DINOv2-B with transformers' (dinov2_torch.py), on this
//! machine, at the same shapes and thread count.
//!
//! 1. A venv with benches/python/requirements.txt in `runs/bench/venv-torch` (skipped with
//!    `--python`; PyPI's torch wheel, about 4 GB, runs on the CPU).
//! 2. Each Rust bench (`cargo bench -p oflow-foresight --bench foresight -- --config FILE --json
//!    --export DIR`, `cargo bench -p oflow-action-expert --bench head -- …`) writes its model's
//!    parameters and outputs to DIR, then times itself.
//! 3. Each reference loads those parameters, refuses to time anything unless its outputs match
//!    (relative 1e-4), and times the same workloads on as many threads as the Rust side uses.
//! 4. A ratio table on stdout, and every JSON line in `runs/bench/vs-torch/results.json`.
//!
//! `--config` is a stage-I config or its `[model]` and `[rollout]` (default
//! configs/bench/foresight-d256.toml); `--head-config` a head bench file (default
//! configs/bench/action-expert-demo.toml). The encoder rows (DINOv2-B with 4 registers against
//! transformers, and the f32 1024³ matmul) need no file.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};

use crate::{cargo, phase, root, run_cmd};

/// Threads the Rust side computes on: the workspace builds burn-flex without its `rayon`
/// feature, so every kernel runs on the calling thread.
const RUST_THREADS: usize = 1;

struct Options {
    config: PathBuf,
    head_config: PathBuf,
    shape: Vec<String>,
    reps: Vec<String>,
    python: Option<PathBuf>,
}

fn parse(args: &[String]) -> Result<Options> {
    let mut o = Options {
        config: root().join("configs/bench/foresight-d256.toml"),
        head_config: root().join("configs/bench/action-expert-demo.toml"),
        shape: Vec::new(),
        reps: Vec::new(),
        python: None,
    };
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut value = || {
            it.next()
                .cloned()
                .with_context(|| format!("{a} needs a value"))
        };
        match a.as_str() {
            "--config" => o.config = root().join(value()?),
            "--head-config" => o.head_config = root().join(value()?),
            "--python" => o.python = Some(PathBuf::from(value()?)),
            "--batch" | "--frames" | "--history" | "--reps" => {
                let v = value()?;
                match v.parse::<usize>() {
                    Ok(n) if n > 0 && a == "--reps" => o.reps.extend([a.clone(), v]),
                    Ok(n) if n > 0 => o.shape.extend([a.clone(), v]),
                    _ => bail!("{a} {v}: expected a positive integer"),
                }
            }
            other => bail!(
                "unknown option '{other}' (expected --config FILE, --head-config FILE, --batch B, --frames F, --history H, --reps N, --python PY)"
            ),
        }
    }
    for (flag, file) in [("--config", &o.config), ("--head-config", &o.head_config)] {
        if !file.is_file() {
            bail!("{flag} {}: no such file", file.display());
        }
    }
    Ok(o)
}

/// The venv python with torch, safetensors and transformers, created on first use.
fn python(o: &Options) -> Result<PathBuf> {
    if let Some(p) = &o.python {
        return Ok(p.clone());
    }
    let venv = root().join("runs/bench/venv-torch");
    let py = venv.join("bin/python");
    let ready = py.exists()
        && Command::new(&py)
            .args(["-c", "import torch, safetensors, transformers"])
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
    if !ready {
        phase(
            "python venv (benches/python/requirements.txt, about 4 GB)",
            || {
                run_cmd(Command::new("python3").args(["-m", "venv"]).arg(&venv))?;
                run_cmd(
                    Command::new(venv.join("bin/pip"))
                        .args(["install", "--quiet", "-r"])
                        .arg(root().join("benches/python/requirements.txt")),
                )
            },
        )?;
    }
    Ok(py)
}

/// The last stdout line of `cmd` as JSON (stderr passes through).
fn json_line(cmd: &mut Command) -> Result<Value> {
    let line = format!("{cmd:?}");
    let out = cmd
        .current_dir(root())
        .stderr(Stdio::inherit())
        .output()
        .with_context(|| format!("cannot start {line}"))?;
    if !out.status.success() {
        bail!("{line} failed ({})", out.status);
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .with_context(|| format!("{line} printed nothing"))?;
    serde_json::from_str(last).with_context(|| format!("{line} printed '{last}', not JSON"))
}

/// One model on both sides: the Rust bench (`cargo bench -p PACKAGE --bench BENCH -- --config
/// FILE --json --export DIR ARGS`), then the reference (`SCRIPT --config FILE --export DIR
/// --threads N ARGS`); their JSON lines.
fn both_sides(
    py: &Path,
    (package, bench, script): (&str, &str, &str),
    config: Option<&Path>,
    args: &[String],
    dir: &Path,
) -> Result<(Value, Value)> {
    let mut rust = None;
    phase(&format!("oflow: {bench} (cargo bench, release)"), || {
        let mut cmd = cargo();
        cmd.args(["bench", "-p", package, "--bench", bench, "--"]);
        if let Some(config) = config {
            cmd.arg("--config").arg(config);
        }
        cmd.args(["--json", "--export"]).arg(dir).args(args);
        rust = Some(json_line(&mut cmd)?);
        Ok(())
    })?;
    let mut torch = None;
    phase(
        &format!("PyTorch eager: {script} (parity check, then timing)"),
        || {
            let mut cmd = Command::new(py);
            cmd.arg(root().join("benches/python").join(script));
            if let Some(config) = config {
                cmd.arg("--config").arg(config);
            }
            cmd.arg("--export")
                .arg(dir)
                .args(["--threads", &RUST_THREADS.to_string()])
                .args(args);
            torch = Some(json_line(&mut cmd)?);
            Ok(())
        },
    )?;
    Ok((
        rust.expect("set by the phase"),
        torch.expect("set by the phase"),
    ))
}

pub fn run(args: &[String]) -> Result<()> {
    let o = parse(args)?;
    let py = python(&o)?;
    let dir = root().join("runs/bench/vs-torch");
    std::fs::create_dir_all(&dir)?;
    let foresight_args: Vec<String> = o.shape.iter().chain(&o.reps).cloned().collect();
    let (rust, torch) = both_sides(
        &py,
        ("oflow-foresight", "foresight", "foresight_torch.py"),
        Some(&o.config),
        &foresight_args,
        &dir,
    )?;
    let (rust_head, torch_head) = both_sides(
        &py,
        ("oflow-action-expert", "head", "action_expert_torch.py"),
        Some(&o.head_config),
        &o.reps,
        &dir,
    )?;
    let (rust_encoder, torch_encoder) = both_sides(
        &py,
        ("oflow-encoder", "encoder", "dinov2_torch.py"),
        None,
        &o.reps,
        &dir,
    )?;
    let table = ratio_table(&rust, &torch)?
        + &head_rows(&rust_head, &torch_head)?
        + &encoder_rows(&rust_encoder, &torch_encoder)?
        + &format!(
            "\nParity (max relative error): action expert {}, DINOv2 {} (transformers {})\n",
            torch_head["parity_max_rel_err"],
            torch_encoder["parity_max_rel_err"],
            torch_encoder["transformers"].as_str().unwrap_or("?")
        );
    println!("{table}");
    std::fs::write(
        dir.join("results.json"),
        serde_json::to_string_pretty(&json!({
            "config": o.config.display().to_string(),
            "head_config": o.head_config.display().to_string(),
            "threads": RUST_THREADS,
            "oflow": {"foresight": rust, "action_expert": rust_head, "dinov2": rust_encoder},
            "torch": {"foresight": torch, "action_expert": torch_head, "dinov2": torch_encoder},
        }))?,
    )?;
    eprintln!("wrote {}", dir.join("results.json").display());
    Ok(())
}

fn seconds(v: &Value, key: &str) -> Result<f64> {
    v[key]
        .as_f64()
        .with_context(|| format!("'{key}' missing from {v}"))
}

fn row(label: &str, torch: f64, rust: f64) -> String {
    format!(
        "| {label} | {torch:.3} s | {rust:.3} s | {:.2}× |\n",
        torch / rust
    )
}

/// DINOv2-B's forward (a time) and the 1024³ matmul (a rate: speed = oflow's / PyTorch's).
fn encoder_rows(rust: &Value, torch: &Value) -> Result<String> {
    let rate = |v: &Value| seconds(v, "matmul_gflops");
    let (r, t) = (rate(rust)?, rate(torch)?);
    Ok(row(
        "DINOv2-B (4 registers) forward, one 224 × 224 image (transformers, eager)",
        seconds(torch, "forward_s")?,
        seconds(rust, "forward_s")?,
    ) + &format!(
        "| f32 matmul 1024³ (GFLOP/s) | {t:.1} | {r:.1} | {:.2}× |\n",
        r / t
    ))
}

/// The action expert's rows of the ratio table.
fn head_rows(rust: &Value, torch: &Value) -> Result<String> {
    for k in ["batch", "vl_tokens", "object_tokens", "sample_steps"] {
        if rust[k] != torch[k] {
            bail!(
                "the two action-expert benches ran different shapes: {k} = {} (oflow) and {} (PyTorch)",
                rust[k],
                torch[k]
            );
        }
    }
    Ok(row(
        &format!(
            "action expert training step, batch {} ({} VL and {} object tokens)",
            rust["batch"], rust["vl_tokens"], rust["object_tokens"]
        ),
        seconds(torch, "train_step_s")?,
        seconds(rust, "train_step_s")?,
    ) + &row(
        &format!(
            "action expert {}-step sampling, one observation",
            rust["sample_steps"]
        ),
        seconds(torch, "sample_s")?,
        seconds(rust, "sample_s")?,
    ))
}

/// `| workload | PyTorch | oflow | oflow speed |`, speed = PyTorch's time / oflow's.
fn ratio_table(rust: &Value, torch: &Value) -> Result<String> {
    let shape = |v: &Value, k: &str| v[k].as_u64().unwrap_or(0);
    for k in [
        "batch",
        "frames",
        "history",
        "rollout_frames",
        "rollout_steps",
    ] {
        if shape(rust, k) != shape(torch, k) {
            bail!(
                "the two sides ran different shapes: {k} = {} (oflow) and {} (PyTorch)",
                rust[k],
                torch[k]
            );
        }
    }
    let mut md = format!(
        "PyTorch {} eager, {} thread(s) on both sides; foresight parity (max relative error) {}\n\n\
         | workload | PyTorch | oflow | oflow speed |\n|---|---|---|---|\n",
        torch["torch"].as_str().unwrap_or("?"),
        torch["threads"],
        torch["parity_max_rel_err"]
    );
    let rows = [
        (
            "train_step_s",
            format!(
                "training step (DF loss, backward, AdamW), batch {} × {} frames",
                rust["batch"], rust["frames"]
            ),
        ),
        (
            "rollout_cache_s",
            format!(
                "{}-frame rollout (T = {}) from {} history frames, KV cache",
                rust["rollout_frames"], rust["rollout_steps"], rust["history"]
            ),
        ),
        (
            "rollout_nocache_s",
            "the same without the cache".to_string(),
        ),
    ];
    for (key, label) in rows {
        md += &row(&label, seconds(torch, key)?, seconds(rust, key)?);
    }
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn side(train: f64) -> Value {
        json!({"batch": 8, "frames": 10, "history": 6, "rollout_frames": 4, "rollout_steps": 4,
               "train_step_s": train, "rollout_cache_s": 0.5, "rollout_nocache_s": 2.0,
               "torch": "2.15.0", "threads": 1, "parity_max_rel_err": {"forward": 1e-6}})
    }

    #[test]
    fn the_ratio_is_torchs_time_over_oflows() {
        let md = ratio_table(&side(4.0), &side(2.0)).unwrap();
        assert!(md.contains("| 2.000 s | 4.000 s | 0.50× |"), "{md}");
        assert!(md.contains("| 0.500 s | 0.500 s | 1.00× |"), "{md}");
    }

    #[test]
    fn the_head_rows_refuse_other_shapes() {
        let rust = json!({"batch": 16, "vl_tokens": 80, "object_tokens": 60, "sample_steps": 4,
                          "train_step_s": 0.2, "sample_s": 0.01});
        let mut torch = rust.clone();
        torch["train_step_s"] = json!(0.1);
        let md = head_rows(&rust, &torch).unwrap();
        assert!(md.contains("| 0.100 s | 0.200 s | 0.50× |"), "{md}");
        torch["object_tokens"] = json!(0);
        let err = head_rows(&rust, &torch).unwrap_err().to_string();
        assert!(
            err.contains("object_tokens = 60 (oflow) and 0 (PyTorch)"),
            "{err}"
        );
    }

    #[test]
    fn the_matmul_speed_is_a_ratio_of_rates() {
        let rust = json!({"forward_s": 2.0, "matmul_gflops": 90.0});
        let torch = json!({"forward_s": 1.0, "matmul_gflops": 100.0});
        let md = encoder_rows(&rust, &torch).unwrap();
        assert!(md.contains("| 1.000 s | 2.000 s | 0.50× |"), "{md}");
        assert!(md.contains("| 100.0 | 90.0 | 0.90× |"), "{md}");
    }

    #[test]
    fn different_shapes_are_refused_by_name() {
        let mut other = side(2.0);
        other["history"] = json!(2);
        let err = ratio_table(&side(4.0), &other).unwrap_err().to_string();
        assert!(err.contains("history = 6 (oflow) and 2 (PyTorch)"), "{err}");
    }
}
