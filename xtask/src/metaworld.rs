//! `cargo xtask metaworld [--run-dir runs/metaworld] [--episodes 30] [--eval-episodes 50]
//! [--python PY]`: the MetaWorld benchmark end to end, on a simulator and scripted experts this
//! project did not write. Phases:
//!
//! 1. a Python venv with datasets/metaworld/requirements.txt (skipped with `--python`);
//! 2. demonstrations of five tasks with MetaWorld's scripted policies (datasets/metaworld/
//!    collect.py, LeRobot v2.1), then their latent cache;
//! 3. stage I (configs/metaworld.toml) beside the `plain` base (configs/metaworld-policy.toml);
//! 4. `oflow` and `no-foresight` fine-tuned from the base for the same steps;
//! 5. closed-loop evaluation: each variant behind `oflow serve`, driven by
//!    datasets/metaworld/eval.py through openpi-client; the scripted expert alone;
//! 6. `DIR/report.md` and `DIR/results.json`.
//!
//! Every phase is cached on disk: a finished phase leaves a marker in `DIR/.done/`, trainings
//! resume from their checkpoints, and the collector and the evaluation client continue after
//! their last finished episode. Rerunning the command continues where it stopped.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{Context, Result, bail};
use oflow_viz::{Bar, BarChart, categorical};
use serde_json::{Value, json};

use crate::demo::{
    Progress, ci, encode_dataset, pct, plain_base_cmd, read_json, run_parallel, write_encoder_of,
};
use crate::serve::Served;
use crate::{cargo, oflow_bin, phase, root, run_cmd};

const TASKS: [&str; 5] = [
    "reach-v3",
    "button-press-topdown-v3",
    "drawer-close-v3",
    "door-open-v3",
    "pick-place-v3",
];
const VARIANTS: [&str; 2] = ["oflow", "no-foresight"];
const FINETUNE_STEPS: &str = "1500";
const FINETUNE_LR: &str = "1e-4";
const EVAL_SEED: &str = "1000";
const EXEC_HORIZON: &str = "8";

struct Options {
    run_dir: PathBuf,
    episodes: usize,
    eval_episodes: usize,
    python: Option<PathBuf>,
}

fn parse(args: &[String]) -> Result<Options> {
    let mut o = Options {
        run_dir: root().join("runs/metaworld"),
        episodes: 30,
        eval_episodes: 50,
        python: None,
    };
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut value = || {
            it.next()
                .cloned()
                .ok_or_else(|| anyhow::anyhow!("{a} needs a value"))
        };
        match a.as_str() {
            "--run-dir" => o.run_dir = PathBuf::from(value()?),
            "--episodes" => o.episodes = value()?.parse().context("--episodes")?,
            "--eval-episodes" => o.eval_episodes = value()?.parse().context("--eval-episodes")?,
            "--python" => o.python = Some(PathBuf::from(value()?)),
            other => bail!(
                "unknown option '{other}' (expected --run-dir DIR, --episodes N, --eval-episodes N, --python PY)"
            ),
        }
    }
    Ok(o)
}

/// The venv python, created on first use.
fn python(o: &Options) -> Result<PathBuf> {
    if let Some(p) = &o.python {
        return Ok(p.clone());
    }
    let venv = o.run_dir.join("venv");
    let py = venv.join("bin/python");
    let ready = py.exists()
        && Command::new(&py)
            .args([
                "-c",
                "import metaworld, pyarrow, openpi_client.websocket_client_policy",
            ])
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
    if !ready {
        phase("python venv (datasets/metaworld/requirements.txt)", || {
            run_cmd(Command::new("python3").args(["-m", "venv"]).arg(&venv))?;
            run_cmd(
                Command::new(venv.join("bin/pip"))
                    .args(["install", "--quiet", "-r"])
                    .arg(root().join("datasets/metaworld/requirements.txt")),
            )
        })?;
    }
    Ok(py)
}

fn eval_cmd(py: &Path, o: &Options, out: &Path) -> Command {
    let mut cmd = Command::new(py);
    cmd.arg(root().join("datasets/metaworld/eval.py"))
        .args(["--tasks", "all", "--episodes", &o.eval_episodes.to_string()])
        .args(["--seed", EVAL_SEED, "--exec-horizon", EXEC_HORIZON])
        .arg("--out")
        .arg(out)
        .env("MUJOCO_GL", "osmesa")
        .current_dir(root());
    cmd
}

/// MuJoCo renders through OSMesa here; without the library the collector fails deep inside
/// PyOpenGL, so say what to install first.
fn check_osmesa() -> Result<()> {
    let found = Command::new("ldconfig")
        .arg("-p")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).contains("libOSMesa"))
        .unwrap_or(true);
    if !found {
        bail!(
            "libOSMesa is not installed: MetaWorld renders with MUJOCO_GL=osmesa (apt-get install libosmesa6)"
        );
    }
    Ok(())
}

pub fn run(args: &[String]) -> Result<()> {
    let o = parse(args)?;
    check_osmesa()?;
    let dir = &o.run_dir;
    std::fs::create_dir_all(dir)?;
    let py = python(&o)?;
    phase("build oflow (release)", || {
        run_cmd(cargo().args(["build", "--release", "-p", "oflow-cli"]))
    })?;
    let oflow = oflow_bin("release");
    let mut progress = Progress::new(dir)?;
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs)?;
    let stage1_config = root().join("configs/metaworld.toml");
    let policy_config = root().join("configs/metaworld-policy.toml");
    let stage1 = dir.join("foresight");
    let foresight = stage1.join("foresight.safetensors");
    let data = dir.join("data");
    let latents = stage1.join("latents");
    let encoder_file = dir.join("encoder.toml");
    write_encoder_of(&stage1_config, &encoder_file)?;

    progress.step("collect MetaWorld demonstrations", || {
        run_cmd(
            Command::new(&py)
                .arg(root().join("datasets/metaworld/collect.py"))
                .arg("--out")
                .arg(&data)
                .args(["--tasks", "all", "--episodes", &o.episodes.to_string()])
                .env("MUJOCO_GL", "osmesa"),
        )
    })?;
    progress.step("encode the demonstrations", || {
        encode_dataset(&oflow, &data, &encoder_file, &latents)
    })?;
    let base = dir.join("base-plain");
    progress.step("stage I and the plain base", || {
        let mut fs = Command::new(&oflow);
        fs.args(["train-foresight", "--config"])
            .arg(&stage1_config)
            .arg("--dataset")
            .arg(&data)
            .arg("--run-dir")
            .arg(&stage1);
        if stage1.join("trainer_state.json").exists() {
            fs.arg("--resume");
        }
        let mut plain = plain_base_cmd(
            &oflow,
            &policy_config,
            &encoder_file,
            &data,
            &latents,
            &base,
        );
        if base.join("trainer_state.json").exists() {
            plain.arg("--resume");
        }
        run_parallel(vec![
            (fs, None, logs.join("train-foresight.log")),
            (plain, None, logs.join("train-plain-base.log")),
        ])
    })?;
    progress.step("fine-tune oflow and no-foresight", || {
        let mut jobs = Vec::new();
        for v in VARIANTS {
            let out = dir.join("variants").join(v);
            let mut cmd = Command::new(&oflow);
            cmd.args(["train-policy", "--variant", v, "--steps", FINETUNE_STEPS])
                .args(["--lr", FINETUNE_LR, "--config"])
                .arg(&policy_config)
                .arg("--foresight")
                .arg(&foresight)
                .arg("--dataset")
                .arg(&data)
                .arg("--cache")
                .arg(&latents)
                .arg("--run-dir")
                .arg(&out);
            if out.join("trainer_state.json").exists() {
                cmd.arg("--resume");
            } else {
                cmd.arg("--init").arg(base.join("policy.safetensors"));
            }
            jobs.push((cmd, None, logs.join(format!("train-{v}.log"))));
        }
        run_parallel(jobs)
    })?;
    let eval_dir = dir.join("eval");
    std::fs::create_dir_all(&eval_dir)?;
    // More episodes than an earlier run evaluated: reopen the phase; the client keeps the
    // episodes it already has and runs only the new ones.
    const EVAL_PHASE: &str = "evaluate through oflow serve";
    let evaluated = eval_dir.join("episodes_per_task.txt");
    let before = std::fs::read_to_string(&evaluated).ok();
    if before.as_deref().map(str::trim) != Some(o.eval_episodes.to_string().as_str()) {
        progress.reopen(EVAL_PHASE)?;
    }
    progress.step(EVAL_PHASE, || {
        // One server and one client per variant, both variants at once (two cores).
        std::thread::scope(|scope| {
            let handles: Vec<_> = VARIANTS
                .iter()
                .map(|v| {
                    let (oflow, py, o, eval_dir, logs) = (&oflow, &py, &o, &eval_dir, &logs);
                    scope.spawn(move || -> Result<()> {
                        let policy = dir.join("variants").join(v).join("policy.safetensors");
                        let log = logs.join(format!("serve-{v}.log"));
                        let server = Served::start(oflow, &policy, &[], File::create(&log)?.into())
                            .with_context(|| format!("see {}", log.display()))?;
                        let result = run_cmd(
                            eval_cmd(py, o, &eval_dir.join(format!("{v}.json")))
                                .args(["--port", &server.port])
                                .stderr(File::create(logs.join(format!("eval-{v}.log")))?),
                        );
                        server.stop()?;
                        result
                    })
                })
                .collect();
            handles
                .into_iter()
                .try_for_each(|h| h.join().expect("evaluation thread panicked"))
        })?;
        run_cmd(
            eval_cmd(&py, &o, &eval_dir.join("expert.json"))
                .arg("--expert")
                .stderr(std::fs::File::create(logs.join("eval-expert.log"))?),
        )?;
        std::fs::write(&evaluated, format!("{}\n", o.eval_episodes))?;
        Ok(())
    })?;
    report(dir, &o, &progress)
}

fn report(dir: &Path, o: &Options, progress: &Progress) -> Result<()> {
    let eval_dir = dir.join("eval");
    let mut results = serde_json::Map::new();
    let mut table = String::from("| policy | ");
    table += &TASKS.join(" | ");
    table += " | mean [95 % CI] |\n|---|";
    table += &"---|".repeat(TASKS.len() + 1);
    table += "\n";
    for name in ["oflow", "no-foresight", "expert"] {
        let r = read_json(&eval_dir.join(format!("{name}.json")))?;
        let label = if name == "expert" {
            "scripted expert"
        } else {
            name
        };
        let mut row = format!("| {label} |");
        for t in TASKS {
            let v = &r["tasks"][t];
            row += &format!(" {} {} |", pct(&v["success"]), ci(&v["ci95"]));
        }
        row += &format!(" **{}** {} |\n", pct(&r["success"]), ci(&r["ci95"]));
        table += &row;
        results.insert(name.to_string(), r);
    }
    // Success bars with their intervals, one group per task.
    let names = ["oflow", "no-foresight", "expert"];
    let chart = BarChart {
        title: format!("MetaWorld success, {} episodes per task", o.eval_episodes),
        y_label: "success (95% Wilson)".into(),
        groups: TASKS
            .iter()
            .map(|t| t.trim_end_matches("-v3").to_string())
            .collect(),
        series: names
            .iter()
            .enumerate()
            .map(|(i, v)| (v.to_string(), categorical(i + 1)))
            .collect(),
        bars: TASKS
            .iter()
            .map(|t| {
                names
                    .iter()
                    .map(|v| {
                        let r = &results.get(*v)?["tasks"][t];
                        Some(Bar {
                            value: r["success"].as_f64()?,
                            interval: (r["ci95"][0].as_f64()?, r["ci95"][1].as_f64()?),
                        })
                    })
                    .collect()
            })
            .collect(),
    };
    std::fs::write(dir.join("success.png"), chart.render(1000, 420).to_png()?)?;
    table += "\n![success per task](success.png)\n";
    let info = read_json(&dir.join("data/meta/info.json"))?;
    let timings: Value = json!(progress.timings);
    let total: f64 = progress.timings.values().sum();
    let md = format!(
        "# MetaWorld benchmark\n\n{} demonstrations ({} frames) of {} tasks, {} evaluation episodes per task \
         and policy (seeds from {EVAL_SEED}, held out), chunks of 16 with {EXEC_HORIZON} actions executed per query. \
         Success in %, 95 % Wilson intervals.\n\n{table}\nPhases (s): {}\n\nTotal: {:.1} min.\n",
        info["total_episodes"],
        info["total_frames"],
        TASKS.len(),
        o.eval_episodes,
        serde_json::to_string(&timings)?,
        total / 60.0
    );
    std::fs::write(dir.join("report.md"), &md)?;
    std::fs::write(
        dir.join("results.json"),
        serde_json::to_string_pretty(&json!({
            "demonstrations": info["total_episodes"],
            "frames": info["total_frames"],
            "eval_episodes_per_task": o.eval_episodes,
            "results": results,
            "timings_s": timings,
        }))?,
    )?;
    println!("{md}");
    Ok(())
}
