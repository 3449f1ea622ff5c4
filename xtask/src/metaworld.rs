//! `cargo xtask metaworld [--run-dir runs/metaworld] [--episodes 50] [--eval-episodes 50]
//! [--validation] [--python PY]`: the MetaWorld benchmark end to end, on a simulator and
//! scripted experts this project did not write. Phases:
//!
//! 1. a Python venv with datasets/metaworld/requirements.txt (skipped with `--python`);
//! 2. demonstrations of five tasks with MetaWorld's scripted policies (datasets/metaworld/
//!    collect.py, LeRobot v2.1);
//! 3. stage 0: an encoder trained on those frames (configs/encoder.toml, as the demo's
//!    `--retrain-encoder` does), frozen from here on, then the demonstrations' latent cache;
//! 4. stage I (configs/metaworld.toml with that encoder) beside the `plain` base
//!    (configs/metaworld-policy.toml);
//! 5. `oflow` and `no-foresight` fine-tuned from the base for the same steps (the demo's
//!    fine-tune: DIR/metaworld-finetune.toml);
//! 6. closed-loop evaluation: each variant behind `oflow serve`, driven by
//!    datasets/metaworld/eval.py through openpi-client; the scripted expert alone. The test
//!    seeds (from 1000) by default; `--validation` evaluates the same policies on the
//!    validation seeds (from 2000) instead, for choices, into `eval-validation/`;
//! 7. `DIR/report.md` and `DIR/results.json` (`report-validation.md`, `results-validation.json`),
//!    with the paired comparison of `oflow` against `no-foresight`.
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
    Progress, ci, encode_dataset, paired_cells, paired_json, pct, plain_base_cmd, read_json,
    run_parallel, with_encoder, write_encoder_of,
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
/// The fine-tunes' `[train]`: configs/metaworld-policy.toml's with the demo's fine-tune
/// (configs/demo-policy.toml: 1,500 steps at batch 16; rates chosen on the simulator's
/// validation seeds, 3e-5 keeps what the base learned, 1e-4 for the zero-initialized object
/// branch).
fn finetune_train() -> [(&'static str, toml::Value); 4] {
    use toml::Value::{Float, Integer};
    [
        ("steps", Integer(1500)),
        ("batch_size", Integer(16)),
        ("lr", Float(3e-5)),
        ("branch_lr", Float(1e-4)),
    ]
}
/// Reported numbers: episode seeds from here (demonstrations use 0..).
const TEST_SEED: &str = "1000";
/// Choices: a disjoint range (each task's seeds span 10000, a task uses fewer than 1000).
const VALIDATION_SEED: &str = "2000";
const EXEC_HORIZON: &str = "8";

struct Options {
    run_dir: PathBuf,
    episodes: usize,
    eval_episodes: usize,
    validation: bool,
    python: Option<PathBuf>,
}

impl Options {
    fn eval_seed(&self) -> &'static str {
        if self.validation {
            VALIDATION_SEED
        } else {
            TEST_SEED
        }
    }

    /// `eval` or `eval-validation`, `report` or `report-validation`, …
    fn suffixed(&self, name: &str) -> String {
        if self.validation {
            format!("{name}-validation")
        } else {
            name.to_string()
        }
    }
}

fn parse(args: &[String]) -> Result<Options> {
    let mut o = Options {
        run_dir: root().join("runs/metaworld"),
        episodes: 50,
        eval_episodes: 50,
        validation: false,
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
            "--validation" => o.validation = true,
            "--python" => o.python = Some(PathBuf::from(value()?)),
            other => bail!(
                "unknown option '{other}' (expected --run-dir DIR, --episodes N, --eval-episodes N, --validation, --python PY)"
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
        .args(["--seed", o.eval_seed(), "--exec-horizon", EXEC_HORIZON])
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
    let policy_config = root().join("configs/metaworld-policy.toml");
    let stage1 = dir.join("foresight");
    let foresight = stage1.join("foresight.safetensors");
    let data = dir.join("data");
    let latents = stage1.join("latents");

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
    // Stage 0 on MetaWorld's own frames: no DINOv2 weights exist here, and the simulator's
    // shipped encoder never saw this camera. Stage I reads a copy of configs/metaworld.toml
    // whose [encoder] names the result.
    let stage0 = dir.join("encoder");
    progress.step("stage 0: train the encoder", || {
        let mut cmd = Command::new(&oflow);
        cmd.args(["train-encoder", "--config"])
            .arg(root().join("configs/encoder.toml"))
            .arg("--dataset")
            .arg(&data)
            .arg("--run-dir")
            .arg(&stage0);
        if stage0.join("trainer_state.json").exists() {
            cmd.arg("--resume");
        }
        run_cmd(&mut cmd)
    })?;
    let stage1_config = dir.join("metaworld.toml");
    with_encoder(
        &root().join("configs/metaworld.toml"),
        &stage0.join("encoder.toml"),
        &stage1_config,
    )?;
    let encoder_file = dir.join("encoder.toml");
    write_encoder_of(&stage1_config, &encoder_file)?;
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
    let finetune_config = dir.join("metaworld-finetune.toml");
    write_finetune_config(&policy_config, &finetune_config)?;
    progress.step("fine-tune oflow and no-foresight", || {
        let mut jobs = Vec::new();
        for v in VARIANTS {
            let out = dir.join("variants").join(v);
            let mut cmd = Command::new(&oflow);
            cmd.args(["train-policy", "--variant", v, "--config"])
                .arg(&finetune_config)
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
    let eval_dir = dir.join(o.suffixed("eval"));
    std::fs::create_dir_all(&eval_dir)?;
    // More episodes than an earlier run evaluated: reopen the phase; the client keeps the
    // episodes it already has and runs only the new ones.
    let eval_phase = if o.validation {
        "evaluate through oflow serve (validation seeds)"
    } else {
        "evaluate through oflow serve"
    };
    let evaluated = eval_dir.join("episodes_per_task.txt");
    let before = std::fs::read_to_string(&evaluated).ok();
    if before.as_deref().map(str::trim) != Some(o.eval_episodes.to_string().as_str()) {
        progress.reopen(eval_phase)?;
    }
    progress.step(eval_phase, || {
        // One server and one client per variant, both variants at once (two cores).
        std::thread::scope(|scope| {
            let handles: Vec<_> = VARIANTS
                .iter()
                .map(|v| {
                    let (oflow, py, o, eval_dir, logs) = (&oflow, &py, &o, &eval_dir, &logs);
                    scope.spawn(move || -> Result<()> {
                        let policy = dir.join("variants").join(v).join("policy.safetensors");
                        let log = logs.join(format!("{}-{v}.log", o.suffixed("serve")));
                        let server = Served::start(oflow, &policy, &[], File::create(&log)?.into())
                            .with_context(|| format!("see {}", log.display()))?;
                        let result = run_cmd(
                            eval_cmd(py, o, &eval_dir.join(format!("{v}.json")))
                                .args(["--port", &server.port])
                                .stderr(File::create(
                                    logs.join(format!("{}-{v}.log", o.suffixed("eval"))),
                                )?),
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
                .stderr(std::fs::File::create(
                    logs.join(format!("{}-expert.log", o.suffixed("eval"))),
                )?),
        )?;
        std::fs::write(&evaluated, format!("{}\n", o.eval_episodes))?;
        Ok(())
    })?;
    report(dir, &o, &progress)
}

/// `config` (the base's stage-II config) with [`finetune_train`] in its `[train]`, at `out`.
fn write_finetune_config(config: &Path, out: &Path) -> Result<()> {
    let text =
        std::fs::read_to_string(config).with_context(|| format!("reading {}", config.display()))?;
    let mut value: toml::Value =
        toml::from_str(&text).with_context(|| format!("parsing {}", config.display()))?;
    let train = value
        .get_mut("train")
        .and_then(|t| t.as_table_mut())
        .with_context(|| format!("{}: no [train] table", config.display()))?;
    for (key, v) in finetune_train() {
        train.insert(key.to_string(), v);
    }
    std::fs::write(out, toml::to_string(&value)?)?;
    Ok(())
}

fn report(dir: &Path, o: &Options, progress: &Progress) -> Result<()> {
    let eval_dir = dir.join(o.suffixed("eval"));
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
    std::fs::write(
        dir.join(format!("{}.png", o.suffixed("success"))),
        chart.render(1000, 420).to_png()?,
    )?;
    table += &format!("\n![success per task]({}.png)\n", o.suffixed("success"));
    let paired = paired_section(&eval_dir, o.eval_episodes)?;
    let paired_md = paired_markdown(&paired);
    let info = read_json(&dir.join("data/meta/info.json"))?;
    let timings: Value = json!(progress.timings);
    let total: f64 = progress.timings.values().sum();
    let md = format!(
        "# MetaWorld benchmark\n\n{} demonstrations ({} frames) of {} tasks, {} evaluation episodes per task \
         and policy (the {} seeds, from {}; demonstrations use seeds from 0), chunks of 16 with {EXEC_HORIZON} actions executed per query. \
         Success in %, 95 % Wilson intervals.\n\n{table}\n{paired_md}\nPhases (s): {}\n\nTotal: {:.1} min.\n",
        info["total_episodes"],
        info["total_frames"],
        TASKS.len(),
        o.eval_episodes,
        if o.validation { "validation" } else { "test" },
        o.eval_seed(),
        serde_json::to_string(&timings)?,
        total / 60.0
    );
    std::fs::write(dir.join(format!("{}.md", o.suffixed("report"))), &md)?;
    std::fs::write(
        dir.join(format!("{}.json", o.suffixed("results"))),
        serde_json::to_string_pretty(&json!({
            "demonstrations": info["total_episodes"],
            "frames": info["total_frames"],
            "eval_episodes_per_task": o.eval_episodes,
            "eval_seed": o.eval_seed(),
            "results": results,
            "paired": paired,
            "timings_s": timings,
        }))?,
    )?;
    println!("{md}");
    Ok(())
}

/// Per-episode outcomes of one evaluation (`NAME.episodes.jsonl`, eval.py's log), keyed by
/// task and then in episode order; the first `episodes` per task.
fn outcomes(path: &Path, episodes: usize) -> Result<Vec<Vec<(u64, bool)>>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut by_task: Vec<Vec<Option<(u64, bool)>>> = vec![vec![None; episodes]; TASKS.len()];
    for (n, line) in text.lines().enumerate() {
        let r: Value = serde_json::from_str(line)
            .with_context(|| format!("{}: line {}", path.display(), n + 1))?;
        let field = |k: &str| {
            r.get(k)
                .with_context(|| format!("{}: line {} has no '{k}'", path.display(), n + 1))
        };
        let task = field("task")?.as_str().unwrap_or_default();
        let Some(t) = TASKS.iter().position(|x| *x == task) else {
            continue;
        };
        let episode = field("episode")?.as_u64().with_context(|| {
            format!(
                "{}: line {}: 'episode' is not an integer",
                path.display(),
                n + 1
            )
        })? as usize;
        let seed = field("seed")?.as_u64().unwrap_or_default();
        let success = field("success")?.as_bool().with_context(|| {
            format!(
                "{}: line {}: 'success' is not a boolean",
                path.display(),
                n + 1
            )
        })?;
        if episode < episodes {
            by_task[t][episode] = Some((seed, success));
        }
    }
    by_task
        .into_iter()
        .zip(TASKS)
        .map(|(rs, task)| {
            rs.into_iter()
                .enumerate()
                .map(|(k, r)| {
                    r.with_context(|| format!("{}: {task} episode {k} is missing", path.display()))
                })
                .collect()
        })
        .collect()
}

/// `oflow` against `no-foresight` on the same episodes: counts won by each side and the exact
/// McNemar p, per task and pooled. Refuses outcomes whose seeds differ.
fn paired_section(eval_dir: &Path, episodes: usize) -> Result<Value> {
    let a = outcomes(&eval_dir.join("oflow.episodes.jsonl"), episodes)?;
    let b = outcomes(&eval_dir.join("no-foresight.episodes.jsonl"), episodes)?;
    paired_of(&a, &b)
}

fn paired_of(a: &[Vec<(u64, bool)>], b: &[Vec<(u64, bool)>]) -> Result<Value> {
    let mut tasks = serde_json::Map::new();
    let (mut all_a, mut all_b) = (Vec::new(), Vec::new());
    for ((ra, rb), task) in a.iter().zip(b).zip(TASKS) {
        for (k, (x, y)) in ra.iter().zip(rb).enumerate() {
            if x.0 != y.0 {
                bail!(
                    "{task} episode {k}: oflow ran seed {} and no-foresight seed {}: paired outcomes need the same episodes",
                    x.0,
                    y.0
                );
            }
        }
        let xa: Vec<bool> = ra.iter().map(|r| r.1).collect();
        let xb: Vec<bool> = rb.iter().map(|r| r.1).collect();
        tasks.insert(task.to_string(), paired_json(&xa, &xb));
        all_a.extend(xa);
        all_b.extend(xb);
    }
    Ok(json!({"other": "no-foresight", "pooled": paired_json(&all_a, &all_b), "tasks": tasks}))
}

fn paired_markdown(paired: &Value) -> String {
    let mut md = String::from(
        "Paired on the same episodes, `oflow` against `no-foresight` (episodes won by each side, exact McNemar p):\n\n\
         | task | `oflow` / `no-foresight` | p |\n|---|---|---|\n",
    );
    for t in TASKS {
        md += &format!("| {t} |{}\n", paired_cells(&paired["tasks"][t]));
    }
    md += &format!("| **pooled** |{}\n", paired_cells(&paired["pooled"]));
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episodes(outcomes: &[bool], seed0: u64) -> Vec<Vec<(u64, bool)>> {
        TASKS
            .iter()
            .map(|_| {
                outcomes
                    .iter()
                    .enumerate()
                    .map(|(k, s)| (seed0 + k as u64, *s))
                    .collect()
            })
            .collect()
    }

    #[test]
    fn the_paired_section_counts_episodes_won_and_refuses_other_seeds() {
        let a = episodes(&[true, true, false, true], 1000);
        let b = episodes(&[true, false, false, false], 1000);
        let p = paired_of(&a, &b).unwrap();
        // Per task: 2 won by oflow, 0 by no-foresight; pooled over 5 tasks: 10 / 0,
        // p = 2 · 0.5^10.
        assert_eq!(p["tasks"]["reach-v3"]["oflow_only"], 2);
        assert_eq!(p["tasks"]["reach-v3"]["other_only"], 0);
        assert_eq!(p["pooled"]["oflow_only"], 10);
        assert_eq!(p["pooled"]["both"], 5);
        assert_eq!(p["pooled"]["neither"], 5);
        let pooled = p["pooled"]["mcnemar_p"].as_f64().unwrap();
        assert!((pooled - 2.0 * 0.5f64.powi(10)).abs() < 1e-12, "{pooled}");
        let other = episodes(&[true, false, false, false], 2000);
        let err = paired_of(&a, &other).unwrap_err().to_string();
        assert!(
            err.contains("seed 1000") && err.contains("seed 2000"),
            "{err}"
        );
    }

    #[test]
    fn the_finetune_config_is_the_base_config_with_the_demos_finetune() {
        let dir = std::env::temp_dir().join(format!("oflow-mw-finetune-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("finetune.toml");
        write_finetune_config(&root().join("configs/metaworld-policy.toml"), &out).unwrap();
        let v: toml::Value = toml::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        let base: toml::Value = toml::from_str(
            &std::fs::read_to_string(root().join("configs/metaworld-policy.toml")).unwrap(),
        )
        .unwrap();
        assert_eq!(
            v["policy"], base["policy"],
            "the fine-tunes read the base's inputs"
        );
        assert_eq!(v["train"]["steps"].as_integer(), Some(1500));
        assert_eq!(v["train"]["batch_size"].as_integer(), Some(16));
        assert_eq!(v["train"]["lr"].as_float(), Some(3e-5));
        assert_eq!(v["train"]["branch_lr"].as_float(), Some(1e-4));
        assert_eq!(v["train"]["sampling"], base["train"]["sampling"]);
        let missing = write_finetune_config(&dir.join("none.toml"), &out).unwrap_err();
        assert!(format!("{missing:#}").contains("none.toml"), "{missing:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn outcomes_name_a_missing_episode() {
        let dir = std::env::temp_dir().join(format!("oflow-mw-outcomes-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("oflow.episodes.jsonl");
        let line = |t: &str, k: u64| {
            format!("{{\"task\": \"{t}\", \"episode\": {k}, \"seed\": {k}, \"success\": true}}\n")
        };
        let mut text = String::new();
        for t in TASKS {
            text += &line(t, 0);
            if t != "door-open-v3" {
                text += &line(t, 1);
            }
        }
        std::fs::write(&path, text).unwrap();
        assert_eq!(outcomes(&path, 1).unwrap()[0], vec![(0, true)]);
        let err = outcomes(&path, 2).unwrap_err().to_string();
        assert!(err.contains("door-open-v3 episode 1 is missing"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
