//! `cargo xtask demo [--run-dir DIR] [--robustness] [--episodes N] [--retrain-base]
//! [--retrain-encoder]`: the main job, the paper's protocol at small scale. Collect
//! demonstrations of every simulator task and encode them with the shipped stage-0 encoder,
//! train the foresight model (configs/demo.toml), fine-tune from the shipped `plain` base (no
//! object branch: the stand-in for the pretrained VLA that OFlow fine-tunes,
//! [`crate::base::SHIPPED_BASE`]) for the same number of steps the full model and the
//! ablations (`oflow`, `no-foresight`, `no-oa`, and `plain` itself), evaluate every variant on
//! every task in closed loop, and write `DIR/report.md` (tables and figures) and
//! `DIR/results.json`. `--robustness` adds the seven perturbation axes. `--retrain-base` trains
//! the base afresh first (`cargo xtask train-base`'s phases, beside stage I); `--retrain-encoder`
//! trains stage 0 afresh, and with it the base, which must read the encoder it was trained on.
//!
//! Two disjoint evaluation seed ranges: the **test** range (seeds from [`TEST_SEED`]) gives
//! every reported number and is used for nothing else; the **validation** range (seeds from
//! [`VALIDATION_SEED`], where every earlier choice of sizes, steps and rates was made) is what
//! `--validation` evaluates, into `eval-validation/`, `results-validation.json` and
//! `report-validation.md`. Every variant runs on the same seeds, so the report pairs them
//! episode by episode (exact McNemar).
//!
//! Every phase leaves a marker in `DIR/.done/`, so rerunning the command after an interruption
//! continues with the first unfinished phase. Two processes run at once where phases are
//! independent (the machine has two cores and small trainings use one each). The foresight
//! is rolled out from every training frame once, on both cores, for the `oflow` and `no-oa`
//! fine-tunes to share (`oflow precompute-rollouts`); the file goes when stage II is done.
//!
//! `cargo xtask smoke [--run-dir DIR]` is the same pipeline with the tiny configs, one
//! variant on the fallback encoder and one on the tiny DINOv2 fixture.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use oflow_viz::{Bar, BarChart, LinePlot, Series, categorical};
use serde_json::{Value, json};

use crate::base::{self, BASE_EPISODES_PER_TASK, SHIPPED_BASE};
use crate::{cargo, oflow_bin, phase, root, run_cmd};

const TASKS: [&str; 5] = ["reach", "push", "pick-place", "conveyor-pick", "handover"];
const VARIANTS: [&str; 4] = ["oflow", "no-foresight", "no-oa", "plain"];
const PERTURBATIONS: [&str; 7] = [
    "camera",
    "robot",
    "language",
    "light",
    "background",
    "noise",
    "layout",
];
/// Fine-tuning steps of every variant (matched, as in the paper's comparison).
const FINETUNE_STEPS: u64 = 1500;
/// Fine-tuning learning rate of the base's parameters, chosen on the validation seeds (GR00T's
/// 1e-4 cost the base 4 points there; docs/BENCHMARKS.md, "A gentler fine-tune keeps the
/// base"). The object branch keeps 1e-4 (`[train] branch_lr` in configs/demo-policy.toml).
const FINETUNE_LR: &str = "3e-5";
/// Steps of the timing-only run without prototype precomputation.
const TIMING_STEPS: u64 = 100;
/// Episodes per task and perturbation in `--robustness`.
const ROBUSTNESS_EPISODES: usize = 20;
/// The phase `--robustness` adds (not counted against the 30-minute budget).
const ROBUSTNESS_PHASE: &str = "evaluate under perturbations";
/// The phase that rolls the foresight out once for `oflow` and `no-oa`.
const ROLLOUTS_PHASE: &str = "stage II: foresight rollouts of every frame";
/// The phase that fine-tunes every variant.
const STAGE2_PHASE: &str = "stage II: fine-tune every variant";
/// The sampler's initial-noise scale in every closed-loop evaluation: 0, the deterministic
/// sampler (the flow from the noise distribution's mean). Chosen on the validation seeds:
/// the shipped base solves 63.2 % there with it against 56.0 % with GR00T's unit noise
/// (33 / 15 episodes, exact McNemar p = 0.013), and 0.5 gives 57.2 % (docs/BENCHMARKS.md).
const EVAL_NOISE_SCALE: &str = "0";
/// Held-out expert episodes per task for the object-mask check, from this seed: away from the
/// demonstrations (from 0) and both evaluation ranges.
const MASK_EPISODES: &str = "10";
const MASK_SEED: &str = "20000";
/// First seed of the test range: the reported numbers (demonstrations use seeds from 0).
const TEST_SEED: &str = "30000";
/// First seed of the validation range: where choices are made (`--validation`).
const VALIDATION_SEED: &str = "10000";
/// Axes pooled for the robustness comparison (language waits for a real language model).
const NON_LANGUAGE: [&str; 6] = ["camera", "robot", "light", "background", "noise", "layout"];
/// The variants `oflow` is compared with, episode by episode.
const BASELINES: [&str; 3] = ["no-foresight", "no-oa", "plain"];

struct Options {
    run_dir: PathBuf,
    robustness: bool,
    episodes: usize,
    validation: bool,
    retrain_encoder: bool,
    retrain_base: bool,
}

impl Options {
    /// First evaluation seed of the chosen range.
    fn eval_seed(&self) -> &'static str {
        if self.validation {
            VALIDATION_SEED
        } else {
            TEST_SEED
        }
    }

    /// `name` for the test range, `name-validation` for the validation range.
    fn tagged(&self, name: &str) -> String {
        if self.validation {
            format!("{name}-validation")
        } else {
            name.to_string()
        }
    }

    /// A phase name marked with its seed range, so both ranges resume independently and a
    /// run folder from before the test range existed re-evaluates rather than reusing
    /// results of other seeds.
    fn phase(&self, name: &str) -> String {
        format!("{name}{}", range_suffix(self.validation))
    }

    /// The phases of this invocation's pipeline: a run folder evaluated on both seed ranges
    /// holds both evaluations, and only one of them belongs to this run's wall time.
    fn own_timings(&self, timings: &BTreeMap<String, f64>) -> BTreeMap<String, f64> {
        let other = range_suffix(!self.validation);
        timings
            .iter()
            .filter(|(k, _)| !k.ends_with(other))
            .map(|(k, s)| (k.clone(), *s))
            .collect()
    }
}

/// What [`Options::phase`] appends to a phase of the validation or the test range.
fn range_suffix(validation: bool) -> &'static str {
    if validation {
        " (validation seeds)"
    } else {
        " (test seeds)"
    }
}

fn parse(args: &[String], default_dir: &str) -> Result<Options> {
    let mut o = Options {
        run_dir: root().join(default_dir),
        robustness: false,
        episodes: 50,
        validation: false,
        retrain_encoder: false,
        retrain_base: false,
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
            "--robustness" => o.robustness = true,
            "--validation" => o.validation = true,
            "--retrain-encoder" => o.retrain_encoder = true,
            "--retrain-base" => o.retrain_base = true,
            other => bail!(
                "unknown option '{other}' (expected --run-dir DIR, --episodes N, --robustness, --validation, --retrain-base, --retrain-encoder)"
            ),
        }
    }
    // The base reads the latents of the encoder it was trained on (the trainer checks it).
    o.retrain_base |= o.retrain_encoder;
    Ok(o)
}

/// Phases already finished in an earlier invocation are skipped.
pub(crate) struct Progress {
    done_dir: PathBuf,
    pub(crate) timings: BTreeMap<String, f64>,
    timings_file: PathBuf,
}

impl Progress {
    pub(crate) fn new(run_dir: &Path) -> Result<Self> {
        let done_dir = run_dir.join(".done");
        std::fs::create_dir_all(&done_dir)?;
        let timings_file = run_dir.join("timings.json");
        let timings = std::fs::read_to_string(&timings_file)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default();
        Ok(Self {
            done_dir,
            timings,
            timings_file,
        })
    }

    fn marker(&self, name: &str) -> PathBuf {
        self.done_dir.join(name.replace(' ', "_"))
    }

    /// Whether a phase finished in this or an earlier invocation.
    pub(crate) fn is_done(&self, name: &str) -> bool {
        self.marker(name).exists()
    }

    /// Run a finished phase again (it continues from what it left on disk).
    pub(crate) fn reopen(&self, name: &str) -> Result<()> {
        match std::fs::remove_file(self.marker(name)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e.into()),
            _ => Ok(()),
        }
    }

    pub(crate) fn step(&mut self, name: &str, f: impl FnOnce() -> Result<()>) -> Result<()> {
        let marker = self.marker(name);
        if marker.exists() {
            eprintln!("==> {name}: done in an earlier run, skipped");
            return Ok(());
        }
        let secs = phase(name, f)?;
        // A phase reopened after it finished (its marker removed) adds to its earlier time.
        *self.timings.entry(name.to_string()).or_insert(0.0) += secs;
        std::fs::write(
            &self.timings_file,
            serde_json::to_string_pretty(&self.timings)?,
        )?;
        std::fs::write(marker, format!("{secs:.1}\n"))?;
        Ok(())
    }
}

/// Run commands two at a time; each writes stdout to its file (if any) and stderr to its log.
pub(crate) fn run_parallel(jobs: Vec<(Command, Option<PathBuf>, PathBuf)>) -> Result<()> {
    let mut pending = jobs.into_iter();
    let mut running: Vec<(Child, String, PathBuf)> = Vec::new();
    loop {
        while running.len() < 2 {
            let Some((mut cmd, stdout, log)) = pending.next() else {
                break;
            };
            let line = format!("{cmd:?}");
            eprintln!("    start {line}");
            cmd.current_dir(root()).stderr(File::create(&log)?);
            match &stdout {
                Some(path) => cmd.stdout(File::create(path)?),
                None => cmd.stdout(Stdio::null()),
            };
            running.push((
                cmd.spawn()
                    .with_context(|| format!("cannot start {line}"))?,
                line,
                log,
            ));
        }
        if running.is_empty() {
            return Ok(());
        }
        // Whichever job ends first frees its core for the next one.
        let finished = loop {
            let mut done = None;
            for (i, (child, _, _)) in running.iter_mut().enumerate() {
                if let Some(status) = child.try_wait()? {
                    done = Some((i, status));
                    break;
                }
            }
            match done {
                Some(d) => break d,
                None => std::thread::sleep(std::time::Duration::from_millis(200)),
            }
        };
        let (i, status) = finished;
        let (_, line, log) = running.remove(i);
        if !status.success() {
            for (mut c, _, _) in running {
                let _ = c.kill();
            }
            let tail = std::fs::read_to_string(&log).unwrap_or_default();
            let last = tail
                .lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("");
            bail!("{line} failed ({status}); {}: {last}", log.display());
        }
    }
}

pub(crate) fn read_json(path: &Path) -> Result<Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

pub fn run(args: &[String]) -> Result<()> {
    let o = parse(args, "runs/demo")?;
    let dir = &o.run_dir;
    std::fs::create_dir_all(dir)?;
    phase("build oflow (release)", || {
        run_cmd(cargo().args(["build", "--release", "-p", "oflow-cli"]))
    })?;
    let oflow = oflow_bin("release");
    let mut progress = Progress::new(dir)?;
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs)?;
    let stage1 = dir.join("foresight");
    let foresight = stage1.join("foresight.safetensors");
    let policy_config = root().join("configs/demo-policy.toml");

    let encoder_file = dir.join("encoder.toml");
    let data = stage1.join("data");
    let latents = stage1.join("latents");
    progress.step("data: collect demonstrations", || {
        let (tasks, episodes, seed, size) = demo_data()?;
        run_cmd(
            Command::new(&oflow)
                .args(["sim", "collect", "--overwrite", "--task", &tasks])
                .args(["--episodes", &episodes, "--seed", &seed, "--size", &size])
                .arg("--out")
                .arg(&data),
        )
    })?;
    // Stage 0: the shipped encoder (configs/demo.toml's [encoder]), or with --retrain-encoder
    // one trained afresh on these frames by configs/encoder.toml; stage I then reads a copy of
    // configs/demo.toml whose [encoder] names it.
    let stage1_config = if o.retrain_encoder {
        let stage0 = dir.join("encoder");
        progress.step("stage 0: train the encoder", || {
            let _ = std::fs::remove_dir_all(&stage0);
            run_cmd(
                Command::new(&oflow)
                    .args(["train-encoder", "--config"])
                    .arg(root().join("configs/encoder.toml"))
                    .arg("--dataset")
                    .arg(&data)
                    .arg("--run-dir")
                    .arg(&stage0),
            )
        })?;
        let config = dir.join("demo.toml");
        with_encoder(
            &root().join("configs/demo.toml"),
            &stage0.join("encoder.toml"),
            &config,
        )?;
        config
    } else {
        root().join("configs/demo.toml")
    };
    write_encoder_of(&stage1_config, &encoder_file)?;
    progress.step("data: encode the demonstrations", || {
        encode_dataset(&oflow, &data, &encoder_file, &latents)
    })?;
    // What a linear map can read off the encoder's latents: if the objects' positions are not
    // there, no policy on them will find the objects (report section "Linear probe"). Beside
    // it, on the other core, whether one K-means cluster covers each task's object (section
    // "Object masks"), on held-out expert episodes.
    progress.step("linear probe of the encoder", || {
        let mut cmd = Command::new(&oflow);
        cmd.args(["probe", "--json", "--dataset"])
            .arg(&data)
            .arg("--cache")
            .arg(&latents);
        let mut masks = Command::new(&oflow);
        masks
            .args(["factorize", "masks", "--json", "--encoder"])
            .arg(&encoder_file)
            .args(["--episodes", MASK_EPISODES, "--seed", MASK_SEED]);
        run_parallel(vec![
            (cmd, Some(dir.join("probe.json")), logs.join("probe.log")),
            (masks, Some(dir.join("masks.json")), logs.join("masks.log")),
        ])
    })?;
    let base_dir = dir.join("base");
    let base_file = if o.retrain_base {
        base::policy_file(&base_dir)
    } else {
        let shipped = root().join(SHIPPED_BASE);
        if !shipped.exists() {
            bail!(
                "{} is missing: restore it from the repository, or train one with `cargo xtask demo --retrain-base` (or `cargo xtask train-base --install`)",
                shipped.display()
            );
        }
        shipped
    };
    // With --retrain-base the base's own demonstrations come first; it then trains beside
    // stage I (one core each). With the shipped base, the `plain` fine-tune (it attends to no
    // object tokens, so needs no foresight) takes that core instead.
    let base_cmd = if o.retrain_base {
        Some(base::prepare(
            &oflow,
            &base_dir,
            &encoder_file,
            &mut progress,
        )?)
    } else {
        None
    };
    // `oflow` and `no-oa` roll the foresight out from the same frames with the same noise:
    // one phase does it on both cores, and both fine-tunes read the file.
    let rollouts = stage1.join("rollouts.safetensors");
    let finetune = |v: &str| {
        let out = dir.join("variants").join(v);
        let _ = std::fs::remove_dir_all(&out);
        let mut cmd = Command::new(&oflow);
        cmd.args(["train-policy", "--variant", v])
            .args(["--steps", &FINETUNE_STEPS.to_string()])
            .args(["--lr", FINETUNE_LR, "--config"])
            .arg(&policy_config)
            .arg("--foresight")
            .arg(&foresight)
            .arg("--init")
            .arg(&base_file)
            .arg("--run-dir")
            .arg(&out);
        if matches!(v, "oflow" | "no-oa") {
            cmd.arg("--rollouts").arg(&rollouts);
        }
        (cmd, None, logs.join(format!("train-{v}.log")))
    };
    // `plain` reads no foresight, so it fine-tunes from the cache alone (and may start before
    // stage I has finished).
    let finetune_plain = || {
        let out = dir.join("variants").join("plain");
        let _ = std::fs::remove_dir_all(&out);
        let mut cmd = plain_base_cmd(&oflow, &policy_config, &encoder_file, &data, &latents, &out);
        cmd.args(["--steps", &FINETUNE_STEPS.to_string()])
            .args(["--lr", FINETUNE_LR, "--init"])
            .arg(&base_file);
        (cmd, None, logs.join("train-plain.log"))
    };
    let stage1_phase = if o.retrain_base {
        "stage I and the plain base"
    } else {
        "stage I beside the plain fine-tune"
    };
    progress.step(stage1_phase, || {
        let mut fs = Command::new(&oflow);
        fs.args(["train-foresight", "--config"])
            .arg(&stage1_config)
            .arg("--run-dir")
            .arg(&stage1);
        if stage1.join("trainer_state.json").exists() {
            fs.arg("--resume");
        }
        let beside = match base_cmd {
            Some(cmd) => (cmd, None, logs.join("train-plain-base.log")),
            None => finetune_plain(),
        };
        run_parallel(vec![(fs, None, logs.join("train-foresight.log")), beside])
    })?;
    if o.retrain_base {
        base::continue_all(
            &oflow,
            &base_dir,
            &base::first_phase_file(&base_dir),
            &mut progress,
        )?;
    }
    // The rollouts serve stage II alone and take 0.7 GB here: stage II deletes them when it
    // has finished, and a stage II that must run again has them recomputed first.
    if !progress.is_done(STAGE2_PHASE) && !rollouts.exists() {
        progress.reopen(ROLLOUTS_PHASE)?;
    }
    progress.step(ROLLOUTS_PHASE, || {
        run_cmd(
            Command::new(&oflow)
                .args(["precompute-rollouts", "--variant", "oflow", "--config"])
                .arg(&policy_config)
                .arg("--foresight")
                .arg(&foresight)
                .arg("--out")
                .arg(&rollouts),
        )
    })?;
    progress.step(STAGE2_PHASE, || {
        // The two that precompute object tokens for every frame (oflow's prototypes take
        // longest) first.
        let mut jobs: Vec<_> = ["oflow", "no-oa", "no-foresight"]
            .into_iter()
            .map(finetune)
            .collect();
        if o.retrain_base {
            jobs.push(finetune_plain());
        }
        // Timing only: the full model without precomputed prototypes.
        let out = dir.join("timing-no-precompute");
        let _ = std::fs::remove_dir_all(&out);
        let mut cmd = Command::new(&oflow);
        cmd.args([
            "train-policy",
            "--variant",
            "oflow",
            "--precompute",
            "false",
            "--steps",
            &TIMING_STEPS.to_string(),
            "--config",
        ])
        .arg(&policy_config)
        .arg("--foresight")
        .arg(&foresight)
        .arg("--run-dir")
        .arg(&out);
        jobs.push((cmd, None, logs.join("train-timing-no-precompute.log")));
        run_parallel(jobs)?;
        std::fs::remove_file(&rollouts)
            .with_context(|| format!("removing {} after stage II", rollouts.display()))
    })?;
    let eval_dir = dir.join(o.tagged("eval"));
    std::fs::create_dir_all(&eval_dir)?;
    let episodes = o.episodes.to_string();
    let eval_seed = o.eval_seed();
    progress.step(&o.phase("evaluate every variant"), || {
        let mut jobs = Vec::new();
        for v in VARIANTS {
            let mut cmd = Command::new(&oflow);
            cmd.args(["eval", "--task", "all", "--json", "--episodes", &episodes])
                .args(["--noise-scale", EVAL_NOISE_SCALE])
                .args(["--seed", eval_seed, "--gifs", "1", "--gif-dir"])
                .arg(dir.join(o.tagged("gifs")).join(v))
                .arg("--policy")
                .arg(dir.join("variants").join(v).join("policy.safetensors"));
            jobs.push((
                cmd,
                Some(eval_dir.join(format!("{v}.json"))),
                logs.join(format!("eval-{v}.log")),
            ));
        }
        let mut cmd = Command::new(&oflow);
        cmd.args([
            "sim",
            "eval-expert",
            "--task",
            "all",
            "--json",
            "--episodes",
        ])
        .arg(&episodes)
        .args(["--seed", eval_seed]);
        jobs.push((
            cmd,
            Some(eval_dir.join("expert.json")),
            logs.join("eval-expert.log"),
        ));
        run_parallel(jobs)
    })?;
    if o.robustness {
        progress.step(&o.phase(ROBUSTNESS_PHASE), || {
            let n = ROBUSTNESS_EPISODES.to_string();
            let mut jobs = Vec::new();
            for p in PERTURBATIONS {
                for v in VARIANTS {
                    let mut cmd = Command::new(&oflow);
                    cmd.args(["eval", "--task", "all", "--json", "--episodes", &n])
                        .args(["--noise-scale", EVAL_NOISE_SCALE])
                        .args(["--seed", eval_seed, "--perturbation", p, "--policy"])
                        .arg(dir.join("variants").join(v).join("policy.safetensors"));
                    jobs.push((
                        cmd,
                        Some(eval_dir.join(format!("{v}--{p}.json"))),
                        logs.join(format!("eval-{v}-{p}.log")),
                    ));
                }
            }
            run_parallel(jobs)
        })?;
    }
    progress.step("figures", || figures(&oflow, dir, &stage1, &base_file))?;
    // Phases run one after another, so their sum is the pipeline's wall time, also when an
    // earlier invocation ran some of them.
    let timings = o.own_timings(&progress.timings);
    let total: f64 = timings.values().sum();
    report(dir, &o, &base_file, &timings, total)?;
    eprintln!(
        "demo finished in {:.1} min: {} and {}",
        total / 60.0,
        dir.join(o.tagged("report") + ".md").display(),
        dir.join(o.tagged("results") + ".json").display()
    );
    Ok(())
}

fn figures(oflow: &Path, dir: &Path, stage1: &Path, base_file: &Path) -> Result<()> {
    let fig = dir.join("figures");
    std::fs::create_dir_all(&fig)?;
    // Foresight PCA strip of a conveyor-pick episode (tasks are recorded in TASKS order).
    let conveyor = TASKS
        .iter()
        .position(|t| *t == "conveyor-pick")
        .expect("task");
    let per_task = demo_episodes_per_task()?;
    run_cmd(
        Command::new(oflow)
            .args(["foresight", "viz", "--checkpoint"])
            .arg(stage1.join("foresight.safetensors"))
            .arg("--dataset")
            .arg(stage1.join("data"))
            .args(["--episode", &(conveyor * per_task).to_string()])
            .arg("--out")
            .arg(fig.join("foresight_pca.png")),
    )?;
    // K-means maps of one frame with the demo's encoder.
    let frame = fig.join("conveyor_frame.png");
    run_cmd(
        Command::new(oflow)
            .args([
                "sim",
                "render",
                "--task",
                "conveyor-pick",
                "--seed",
                VALIDATION_SEED,
                "--frames",
                "1",
                "--out",
            ])
            .arg(&frame),
    )?;
    let encoder_file = dir.join("encoder.toml");
    run_cmd(
        Command::new(oflow)
            .args(["factorize", "viz", "--image"])
            .arg(&frame)
            .arg("--encoder")
            .arg(&encoder_file)
            .args(["--k", "1,2,4,8"])
            .arg("--out")
            .arg(fig.join("kmeans.png")),
    )?;
    // Loss curves of every stage-II run.
    let mut series = Vec::new();
    // The base's own curves when this run trained it (each phase from where the last ended);
    // a shipped base brings no metrics.
    let mut runs = Vec::new();
    let base_steps = base::trained_steps(base_file)? as f64;
    let base_dir = dir.join("base");
    let first_phase = base::first_phase_file(&base_dir);
    let first_run = first_phase.parent().expect("a run folder").to_path_buf();
    if first_run.join("metrics.jsonl").exists() {
        runs.push(("base (plain)".to_string(), first_run, 0.0));
        let mut before = first_phase;
        for (_, run) in base::BASE_CONTINUATIONS {
            let file = base::phase_file(&base_dir, run);
            let folder = file.parent().expect("a run folder").to_path_buf();
            if !folder.join("metrics.jsonl").exists() {
                break;
            }
            let offset = base::trained_steps(&before)? as f64;
            runs.push((format!("base, {run}"), folder, offset));
            before = file;
        }
    }
    runs.extend(VARIANTS.iter().map(|v| {
        (
            format!("fine-tune {v}"),
            dir.join("variants").join(v),
            base_steps,
        )
    }));
    for (i, (name, run, offset)) in runs.iter().enumerate() {
        let text = std::fs::read_to_string(run.join("metrics.jsonl"))?;
        let mut ema: Option<f64> = None;
        let offset = *offset;
        let points = text
            .lines()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
            .filter_map(|v| Some((v["step"].as_f64()?, v["loss"].as_f64()?)))
            .map(|(s, l)| {
                let e = ema.map_or(l, |p| 0.97 * p + 0.03 * l);
                ema = Some(e);
                (s + offset, e)
            })
            .collect();
        series.push(Series {
            name: name.clone(),
            color: categorical(i),
            points,
        });
    }
    let plot = LinePlot {
        title: "stage II loss (smoothed)".into(),
        x_label: "optimizer step (fine-tunes continue the base)".into(),
        y_label: "velocity MSE".into(),
        log_y: true,
        series,
    };
    std::fs::write(fig.join("loss.png"), plot.render(900, 480).to_png()?)?;
    Ok(())
}

/// `[encoder]` of configs/demo.toml as a file of its own (what `--encoder` options take).
/// `oflow encode-dataset` (f16) of `data` with `encoder` into `latents`, replacing any partial
/// cache an interrupted run left.
pub(crate) fn encode_dataset(
    oflow: &Path,
    data: &Path,
    encoder: &Path,
    latents: &Path,
) -> Result<()> {
    let _ = std::fs::remove_dir_all(latents);
    run_cmd(
        Command::new(oflow)
            .args(["encode-dataset", "--dtype", "f16", "--dataset"])
            .arg(data)
            .arg("--encoder")
            .arg(encoder)
            .arg("--out")
            .arg(latents),
    )
}

/// `oflow train-policy --variant plain`: the base needs only the latent cache (no foresight),
/// so it trains beside stage I.
pub(crate) fn plain_base_cmd(
    oflow: &Path,
    config: &Path,
    encoder: &Path,
    data: &Path,
    latents: &Path,
    out: &Path,
) -> Command {
    let mut cmd = Command::new(oflow);
    cmd.args(["train-policy", "--variant", "plain", "--config"])
        .arg(config)
        .arg("--encoder")
        .arg(encoder)
        .arg("--dataset")
        .arg(data)
        .arg("--cache")
        .arg(latents)
        .arg("--run-dir")
        .arg(out);
    cmd
}

/// The `[encoder]` table of the TOML file `path`, with a relative `weights` made absolute
/// (relative paths in configs are relative to the file that holds them).
fn encoder_table(path: &Path) -> Result<toml::Value> {
    let config: toml::Value = toml::from_str(
        &std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("parsing {}", path.display()))?;
    let mut encoder = config
        .get("encoder")
        .cloned()
        .with_context(|| format!("{}: no [encoder] table", path.display()))?;
    if let Some(table) = encoder.as_table_mut() {
        absolutize(table, &["weights"], path);
    }
    Ok(encoder)
}

/// Make the relative paths under `keys` of `table` (read from the file `origin`) absolute.
fn absolutize(table: &mut toml::map::Map<String, toml::Value>, keys: &[&str], origin: &Path) {
    let base = origin.parent().unwrap_or(Path::new(""));
    for key in keys {
        if let Some(p) = table.get(*key).and_then(|p| p.as_str())
            && Path::new(p).is_relative()
        {
            let absolute = base.join(p).to_string_lossy().into_owned();
            table.insert(key.to_string(), toml::Value::String(absolute));
        }
    }
}

/// The `[encoder]` section of a stage-I config as its own file (what `encode-dataset` takes).
pub(crate) fn write_encoder_of(config: &Path, path: &Path) -> Result<()> {
    let mut table = toml::map::Map::new();
    table.insert("encoder".into(), encoder_table(config)?);
    std::fs::write(path, toml::to_string(&table)?)?;
    Ok(())
}

/// `config` (a stage-I config) with its `[encoder]` replaced by the one in `encoder`, written
/// to `out`; a relative dataset or cache path of `config` is made absolute.
pub(crate) fn with_encoder(config: &Path, encoder: &Path, out: &Path) -> Result<()> {
    let mut value: toml::Value = toml::from_str(&std::fs::read_to_string(config)?)?;
    value["encoder"] = encoder_table(encoder)?;
    if let Some(data) = value.get_mut("data").and_then(|d| d.as_table_mut()) {
        absolutize(data, &["dataset", "cache"], config);
    }
    std::fs::write(out, toml::to_string(&value)?)?;
    Ok(())
}

/// `[data] sim` of configs/demo.toml as `oflow sim collect` arguments.
fn demo_data() -> Result<(String, String, String, String)> {
    let config: toml::Value =
        toml::from_str(&std::fs::read_to_string(root().join("configs/demo.toml"))?)?;
    let sim = &config["data"]["sim"];
    let tasks: Vec<&str> = sim["tasks"]
        .as_array()
        .context("configs/demo.toml: data.sim.tasks")?
        .iter()
        .filter_map(|t| t.as_str())
        .collect();
    let int = |k: &str, d: i64| sim.get(k).and_then(|v| v.as_integer()).unwrap_or(d);
    Ok((
        tasks.join(","),
        int("episodes", 30).to_string(),
        int("seed", 0).to_string(),
        int("image_size", 112).to_string(),
    ))
}

fn demo_episodes_per_task() -> Result<usize> {
    let config: toml::Value =
        toml::from_str(&std::fs::read_to_string(root().join("configs/demo.toml"))?)?;
    config["data"]["sim"]["episodes"]
        .as_integer()
        .map(|n| n as usize)
        .context("configs/demo.toml: data.sim.episodes")
}

fn task_table(v: &Value) -> Value {
    let mut tasks = serde_json::Map::new();
    for t in TASKS {
        let r = &v["tasks"][t];
        let mut entry =
            json!({"success": r["success"], "ci95": r["ci95"], "episodes": r["episodes"]});
        // Evaluations from before the milestones existed have none.
        if let Some(f) = failure_summary(r) {
            entry["failures"] = f;
        }
        tasks.insert(t.into(), entry);
    }
    let mean = TASKS
        .iter()
        .filter_map(|t| v["tasks"][t]["success"].as_f64())
        .sum::<f64>()
        / TASKS.len() as f64;
    json!({"tasks": tasks, "mean": mean})
}

/// An object that never came this much closer to its goal (m) was not moved toward it.
const STALLED_M: f64 = 0.02;

/// How one task's failed episodes failed, from the per-episode milestones of an `oflow eval
/// --json` task entry: how many held the object, lost it, closed more than once, and the
/// median distance of their closest grasp (a grasp needs 0.045 m).
fn failure_summary(r: &Value) -> Option<Value> {
    let outcomes = r["outcomes"].as_array()?;
    let attempts = r["grasp_attempts"].as_array()?;
    let closest = r["closest_grasp"].as_array()?;
    let failed: Vec<usize> = (0..outcomes.len())
        .filter(|&k| outcomes[k].as_bool() == Some(false))
        .collect();
    let mut distances: Vec<f64> = failed
        .iter()
        .filter_map(|&k| closest.get(k)?.as_f64())
        .collect();
    distances.sort_by(f64::total_cmp);
    let median = match distances.len() {
        0 => None,
        n if n % 2 == 1 => Some(distances[n / 2]),
        n => Some(0.5 * (distances[n / 2 - 1] + distances[n / 2])),
    };
    let retried = failed
        .iter()
        .filter(|&&k| attempts.get(k).and_then(Value::as_u64).unwrap_or(0) > 1)
        .count();
    // Episodes whose object (in `reach`, gripper) never came 2 cm closer to its goal than it
    // started: it was not moved toward it at all.
    let stalled = failed
        .iter()
        .filter(|&&k| {
            let closest = r["closest_to_goal"][k].as_f64();
            let start = r["start_to_goal"][k].as_f64();
            matches!((closest, start), (Some(c), Some(s)) if c > s - STALLED_M)
        })
        .count();
    Some(json!({
        "episodes": failed.len(),
        "target_held": r["failures"]["target_held"],
        "target_lost": r["failures"]["target_lost"],
        "retried": retried,
        "closest_grasp_median": median,
        "stalled": stalled,
    }))
}

/// The report's table of how each variant's failed episodes failed (absent when the
/// evaluations predate the milestones).
fn failures_section(results: &Value) -> String {
    let mut rows = String::new();
    for v in VARIANTS {
        for t in TASKS {
            let f = &results["variants"][v]["tasks"][t]["failures"];
            let Some(n) = f["episodes"].as_u64() else {
                return String::new();
            };
            if n == 0 {
                continue;
            }
            rows.push_str(&format!(
                "| {v} | {t} | {n} | {} | {} | {} | {} | {} |\n",
                f["target_held"],
                f["target_lost"],
                f["stalled"],
                f["retried"],
                f["closest_grasp_median"]
                    .as_f64()
                    .map_or("–".into(), |d| format!("{d:.3}")),
            ));
        }
    }
    format!(
        "\n## How the episodes failed\n\n\
         Per variant and task, the failed episodes: how many ever held the object, lost it off \
         the table, never brought it (in reach, the gripper) 2 cm closer to its goal than it \
         started (stalled), or closed the gripper more than once (retried), and the median \
         distance (m) between the gripper and the object at their closest grasp attempt (a \
         grasp needs 0.045). In `push` the gripper closes once to push, so its grasp distance \
         is not a miss.\n\n\
         | variant | task | failed | held | lost | stalled | retried | closest grasp (m) |\n\
         |---|---|---|---|---|---|---|---|\n{rows}"
    )
}

pub(crate) fn pct(v: &Value) -> String {
    v.as_f64()
        .map_or("–".into(), |x| format!("{:.0}", 100.0 * x))
}

pub(crate) fn ci(v: &Value) -> String {
    match (v[0].as_f64(), v[1].as_f64()) {
        (Some(a), Some(b)) => format!("[{:.0}, {:.0}]", 100.0 * a, 100.0 * b),
        _ => "–".into(),
    }
}

/// One task's per-episode outcomes and seeds from an `oflow eval --json` file.
fn outcomes(e: &Value, task: &str, file: &Path) -> Result<(Vec<u64>, Vec<bool>)> {
    let r = &e["tasks"][task];
    let seeds: Option<Vec<u64>> = r["seeds"]
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_u64).collect());
    let wins: Option<Vec<bool>> = r["outcomes"]
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_bool).collect());
    match (seeds, wins) {
        (Some(s), Some(w)) if s.len() == w.len() => Ok((s, w)),
        _ => bail!(
            "{}: task '{task}' has no per-episode 'seeds' and 'outcomes' (rerun this evaluation phase with the current oflow)",
            file.display()
        ),
    }
}

/// A run's `oflow eval --json` files (`<variant>.json`, `<variant>--<axis>.json`), each read
/// once and shared by the success tables and the paired comparisons.
struct Evals {
    files: BTreeMap<String, (PathBuf, Value)>,
}

impl Evals {
    fn file_name(variant: &str, axis: Option<&str>) -> String {
        match axis {
            Some(p) => format!("{variant}--{p}.json"),
            None => format!("{variant}.json"),
        }
    }

    /// Read every file of `variants`, unperturbed and under each of `axes`.
    fn load(eval_dir: &Path, variants: &[&str], axes: &[&str]) -> Result<Self> {
        let mut files = BTreeMap::new();
        for v in variants {
            let names = std::iter::once(None).chain(axes.iter().map(|p| Some(*p)));
            for axis in names {
                let name = Self::file_name(v, axis);
                let path = eval_dir.join(&name);
                let value = read_json(&path)?;
                files.insert(name, (path, value));
            }
        }
        Ok(Self { files })
    }

    /// The file of `variant` under `axis`, with its path for error messages.
    fn get(&self, variant: &str, axis: Option<&str>) -> (&Path, &Value) {
        let (path, value) = &self.files[&Self::file_name(variant, axis)];
        (path, value)
    }

    /// Outcomes of `variant` (perturbation `axis`, if any) over `tasks`, concatenated in order.
    fn outcomes(
        &self,
        variant: &str,
        axis: Option<&str>,
        tasks: &[&str],
    ) -> Result<(Vec<u64>, Vec<bool>)> {
        let (file, e) = self.get(variant, axis);
        let (mut seeds, mut wins) = (Vec::new(), Vec::new());
        for t in tasks {
            let (s, w) = outcomes(e, t, file)?;
            seeds.extend(s);
            wins.extend(w);
        }
        Ok((seeds, wins))
    }
}

/// `oflow` against `other` on the same episodes: counts and exact McNemar p.
fn compare(evals: &Evals, other: &str, axes: &[Option<&str>], tasks: &[&str]) -> Result<Value> {
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for axis in axes {
        let (sa, wa) = evals.outcomes("oflow", *axis, tasks)?;
        let (sb, wb) = evals.outcomes(other, *axis, tasks)?;
        if sa != sb {
            bail!(
                "oflow and {other} were evaluated on different seeds ({axis:?}): they cannot be paired"
            );
        }
        a.extend(wa);
        b.extend(wb);
    }
    Ok(paired_json(&a, &b))
}

/// `oflow`'s outcomes `a` against another variant's `b` on the same episodes, in order: the
/// counts of each kind of episode and the exact McNemar p (a `paired` cell of results.json).
pub(crate) fn paired_json(a: &[bool], b: &[bool]) -> Value {
    let p = oflow_core::eval::paired(a, b);
    json!({
        "episodes": a.len(),
        "oflow_only": p.a_only, "other_only": p.b_only, "both": p.both, "neither": p.neither,
        "mcnemar_p": p.p_value,
    })
}

/// The `paired` section of results.json: `oflow` against every baseline, overall and per task,
/// unperturbed and (with `--robustness`) per axis and pooled over the non-language axes.
fn paired_section(evals: &Evals, o: &Options) -> Result<Value> {
    let mut out = serde_json::Map::new();
    for other in BASELINES {
        let mut entry = serde_json::Map::new();
        entry.insert("overall".into(), compare(evals, other, &[None], &TASKS)?);
        let mut per_task = serde_json::Map::new();
        for t in TASKS {
            per_task.insert(t.into(), compare(evals, other, &[None], &[t])?);
        }
        entry.insert("tasks".into(), Value::Object(per_task));
        if o.robustness {
            let mut axes = serde_json::Map::new();
            for p in PERTURBATIONS {
                axes.insert(p.into(), compare(evals, other, &[Some(p)], &TASKS)?);
            }
            entry.insert("perturbations".into(), Value::Object(axes));
            let pooled: Vec<Option<&str>> = NON_LANGUAGE.iter().map(|p| Some(*p)).collect();
            entry.insert(
                "non_language_pooled".into(),
                compare(evals, other, &pooled, &TASKS)?,
            );
        }
        out.insert(other.into(), Value::Object(entry));
    }
    Ok(Value::Object(out))
}

/// The report's table of `oflow probe --json`: test R² per task and quantity.
fn probe_section(probe: &Value) -> String {
    let mut md = format!(
        "\n## Linear probe of the encoder ({})\n\n\
         Ridge regression from one frame's latents (every token, flattened) to the privileged \
         positions; λ chosen on validation episodes, R² on test episodes (the demonstration \
         episodes of each task split in order 60 / 20 / 20). Goal: R² ≥ 0.9 for the object and \
         the goal (in reach, the gripper and the marker).\n\n| task | quantity | test R² | validation R² |\n|---|---|---|---|\n",
        probe["encoder"].as_str().unwrap_or("?")
    );
    for t in probe["tasks"].as_array().into_iter().flatten() {
        for q in t["quantities"].as_array().into_iter().flatten() {
            md.push_str(&format!(
                "| {} | {} | {:.2} | {:.2} |\n",
                t["task"].as_str().unwrap_or("?"),
                q["quantity"].as_str().unwrap_or("?"),
                q["test_r2"].as_f64().unwrap_or(f64::NAN),
                q["val_r2"].as_f64().unwrap_or(f64::NAN)
            ));
        }
    }
    md
}

/// The report's table of `oflow factorize masks --json`: per task, how often the best K-means
/// cluster covers the object, beside the patch grid's own ceiling.
fn masks_section(masks: &Value) -> String {
    let mut md = format!(
        "\n## Object masks against K-means clusters ({})\n\n\
         Per frame of {} held-out expert episodes per task (seeds from {}, every {}th step), the \
         K-means cluster (K in {}) of the frame's patch latents that best overlaps the simulator's \
         mask of the task's object (in reach, the marker), as IoU at pixel resolution; the patch \
         ceiling is the best IoU any union of whole {}-px patches reaches. Goal: IoU ≥ {} on ≥ 80 % \
         of the frames of every task.\n\n\
         | task | frames | IoU ≥ {} | mean IoU | patch ceiling ≥ {} | mean ceiling | object px |\n\
         |---|---|---|---|---|---|---|\n",
        masks["encoder"].as_str().unwrap_or("?"),
        masks["episodes_per_task"],
        masks["seed"],
        masks["every"],
        masks["k"]
            .as_array()
            .map(|k| k
                .iter()
                .map(|v| v.to_string())
                .collect::<Vec<_>>()
                .join(", "))
            .unwrap_or_default(),
        masks["patch_size"],
        masks["threshold"],
        masks["threshold"],
        masks["threshold"],
    );
    for t in masks["tasks"].as_array().into_iter().flatten() {
        let f = |key: &str| t[key].as_f64().unwrap_or(f64::NAN);
        md.push_str(&format!(
            "| {} | {} | {:.0} % | {:.2} | {:.0} % | {:.2} | {:.0} |\n",
            t["task"].as_str().unwrap_or("?"),
            t["frames"],
            100.0 * f("covered"),
            f("mean_iou"),
            100.0 * f("ceiling_covered"),
            f("mean_patch_ceiling"),
            f("mean_object_pixels"),
        ));
    }
    md
}

/// One paired comparison as table cells: "a / b" episodes won by each side, and p.
pub(crate) fn paired_cells(v: &Value) -> String {
    format!(
        " {} / {} | {:.3} |",
        v["oflow_only"],
        v["other_only"],
        v["mcnemar_p"].as_f64().unwrap_or(f64::NAN)
    )
}

fn report(
    dir: &Path,
    o: &Options,
    base_file: &Path,
    timings: &BTreeMap<String, f64>,
    total: f64,
) -> Result<()> {
    let eval_dir = dir.join(o.tagged("eval"));
    let axes: &[&str] = if o.robustness { &PERTURBATIONS } else { &[] };
    let evals = Evals::load(&eval_dir, &VARIANTS, axes)?;
    let base_steps = base::trained_steps(base_file)?;
    let mut variants = serde_json::Map::new();
    let mut latency = serde_json::Map::new();
    for v in VARIANTS {
        let (_, e) = evals.get(v, None);
        let mut entry = task_table(e);
        latency.insert(v.into(), e["latency"].clone());
        if o.robustness {
            let mut per = serde_json::Map::new();
            for p in PERTURBATIONS {
                per.insert(p.into(), task_table(evals.get(v, Some(p)).1));
            }
            entry["perturbations"] = Value::Object(per);
        }
        variants.insert(v.into(), entry);
    }
    let expert = task_table(&read_json(&eval_dir.join("expert.json"))?);
    let with = read_json(&dir.join("variants/oflow/timing.json"))?;
    let without = read_json(&dir.join("timing-no-precompute/timing.json"))?;
    let (on_ms, off_ms) = (
        with["ms_per_step"].as_f64().unwrap_or(f64::NAN),
        without["ms_per_step"].as_f64().unwrap_or(f64::NAN),
    );
    // The shared rollouts (a phase of their own since they serve two variants; absent in
    // folders from before it), then oflow's own prototypes.
    let rollouts_s = timings.get(ROLLOUTS_PHASE).copied().unwrap_or(0.0);
    let pre_s = with["precompute_s"].as_f64().unwrap_or(0.0);
    let steps = with["steps"].as_f64().unwrap_or(0.0);
    let speedup = (steps * off_ms / 1e3) / (rollouts_s + pre_s + steps * on_ms / 1e3);
    let paired = paired_section(&evals, o)?;
    let results = json!({
        "variants": variants,
        "expert": expert,
        "paired": paired,
        "episodes_per_task": o.episodes,
        "seed_range": if o.validation { "validation" } else { "test" },
        "eval_seed": o.eval_seed().parse::<u64>().unwrap_or(0),
        "base": {
            "file": base_file.strip_prefix(root()).unwrap_or(base_file),
            "steps": base_steps,
            "sha256": oflow_core::artifact::sha256_file(base_file)?,
            "trained_in_this_run": o.retrain_base,
        },
        "finetune_steps": FINETUNE_STEPS,
        "finetune_lr": FINETUNE_LR,
        "eval_noise_scale": EVAL_NOISE_SCALE.parse::<f64>().unwrap_or(f64::NAN),
        "precompute": {
            "ms_per_step_with": on_ms, "ms_per_step_without": off_ms,
            "rollouts_s": rollouts_s, "precompute_s": pre_s, "speedup_over_finetune": speedup,
        },
        "latency": latency,
        "timings_s": timings,
        "total_s": total,
    });
    std::fs::write(
        dir.join(o.tagged("results") + ".json"),
        serde_json::to_string_pretty(&results)?,
    )?;

    // Success bars with intervals.
    let chart = BarChart {
        title: format!("closed-loop success, {} episodes per task", o.episodes),
        y_label: "success (95% Wilson)".into(),
        groups: TASKS.iter().map(|t| t.to_string()).collect(),
        series: VARIANTS
            .iter()
            .enumerate()
            .map(|(i, v)| (v.to_string(), categorical(i + 1)))
            .collect(),
        bars: TASKS
            .iter()
            .map(|t| {
                VARIANTS
                    .iter()
                    .map(|v| {
                        let r = &results["variants"][v]["tasks"][t];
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
        dir.join("figures").join(o.tagged("success") + ".png"),
        chart.render(900, 420).to_png()?,
    )?;

    let mut md = String::new();
    md.push_str("# OFlow demo report\n\n");
    md.push_str(&format!(
        "Generated by `cargo xtask demo{}{}{}` in {:.1} min (wall clock, after compilation). \
         Everything below was measured in this run.\n\n",
        if o.robustness { " --robustness" } else { "" },
        if o.retrain_base && !o.retrain_encoder {
            " --retrain-base"
        } else {
            ""
        },
        if o.retrain_encoder {
            " --retrain-encoder"
        } else {
            ""
        },
        total / 60.0
    ));
    let encoder = read_json(&dir.join("probe.json"))?["encoder"]
        .as_str()
        .unwrap_or("?")
        .to_string();
    let stage0 = if dir.join("encoder/encoder.toml").exists() {
        "trained afresh on these demonstrations by stage 0, `configs/encoder.toml`"
    } else {
        "the `[encoder]` of `configs/demo.toml`"
    };
    md.push_str(&format!(
        "**Setting.** The embedded 2-D simulator, every task, expert demonstrations \
         (`configs/demo.toml`), the frozen encoder {encoder} ({stage0}), the VL \
         stand-in (pooled encoder tokens and hashed instruction words: not a language model, \
         so language-perturbation results reflect the stand-in), a 4-block action expert of \
         width 128 (`configs/demo-policy.toml`). Every variant is fine-tuned for the same \
         number of steps ({FINETUNE_STEPS}, lr {FINETUNE_LR}, the object branch at the \
         config's `branch_lr`) from one `plain` base, the \
         stand-in for the pretrained VLA OFlow fine-tunes: {base_origin}, trained for \
         {base_steps} steps in all on {BASE_EPISODES_PER_TASK} demonstrations per task \
         (`configs/base-policy.toml`, then its continuations `configs/base-policy-continue.toml`, `-words.toml` and `-words-anneal.toml`{dagger}). The fine-tuned `plain` is the control for the extra \
         training. Closed loop runs the deterministic sampler (`--noise-scale \
         {EVAL_NOISE_SCALE}`), chosen on the validation seeds, and executes 8 actions of \
         each 16-step chunk.\n\n",
        base_origin = if o.retrain_base {
            "trained in this run (`--retrain-base`)".to_string()
        } else {
            format!("the shipped `{SHIPPED_BASE}` (docs/POLICY.md)")
        },
        dagger = if o.retrain_base {
            ""
        } else {
            ", and for the shipped file `configs/base-policy-dagger.toml` twice, each time on \
             the demonstrations plus episodes the previous phase drove itself, taken over by the \
             expert (DAgger)"
        },
    ));
    md.push_str(&format!(
        "## Success rate (%), {} episodes per task, {} seeds from {}\n\n",
        o.episodes,
        if o.validation {
            "validation (not for reporting)"
        } else {
            "test"
        },
        o.eval_seed()
    ));
    md.push_str("| variant | ");
    md.push_str(&TASKS.join(" | "));
    md.push_str(" | mean |\n|---|");
    md.push_str(&"---|".repeat(TASKS.len() + 1));
    md.push('\n');
    let mut rows: Vec<(String, &Value)> = VARIANTS
        .iter()
        .map(|v| (v.to_string(), &results["variants"][v]))
        .collect();
    rows.push(("scripted expert".into(), &results["expert"]));
    for (name, r) in rows {
        md.push_str(&format!("| {name} |"));
        for t in TASKS {
            let e = &r["tasks"][t];
            md.push_str(&format!(" {} {} |", pct(&e["success"]), ci(&e["ci95"])));
        }
        // Means to a tenth: a goal of 80 % is not met by 79.6 %, which rounds to 80.
        md.push_str(&format!(
            " **{}** |\n",
            r["mean"]
                .as_f64()
                .map_or("–".into(), |x| format!("{:.1}", 100.0 * x))
        ));
    }
    md.push_str(
        "\n## Paired comparisons: `oflow` against each baseline on the same episodes\n\n\
         Episodes only `oflow` solved / only the baseline solved, and the exact McNemar p.\n\n\
         | baseline | overall | p | conveyor-pick | p |",
    );
    if o.robustness {
        md.push_str(" six non-language axes pooled | p |");
    }
    md.push_str("\n|---|---|---|---|---|");
    if o.robustness {
        md.push_str("---|---|");
    }
    md.push('\n');
    for other in BASELINES {
        let e = &results["paired"][other];
        md.push_str(&format!("| {other} |"));
        md.push_str(&paired_cells(&e["overall"]));
        md.push_str(&paired_cells(&e["tasks"]["conveyor-pick"]));
        if o.robustness {
            md.push_str(&paired_cells(&e["non_language_pooled"]));
        }
        md.push('\n');
    }
    md.push_str("\nPer task (only `oflow` / only the baseline, p):\n\n| baseline |");
    for t in TASKS {
        md.push_str(&format!(" {t} |"));
    }
    md.push_str("\n|---|");
    md.push_str(&"---|".repeat(TASKS.len()));
    md.push('\n');
    for other in BASELINES {
        md.push_str(&format!("| {other} |"));
        for t in TASKS {
            let v = &results["paired"][other]["tasks"][t];
            md.push_str(&format!(
                " {} / {} ({:.2}) |",
                v["oflow_only"],
                v["other_only"],
                v["mcnemar_p"].as_f64().unwrap_or(f64::NAN)
            ));
        }
        md.push('\n');
    }
    let cp = |v: &str| &results["variants"][v]["tasks"]["conveyor-pick"];
    let (a, b) = (cp("oflow"), cp("no-foresight"));
    let gap = 100.0 * (a["success"].as_f64().unwrap_or(0.0) - b["success"].as_f64().unwrap_or(0.0));
    let overlap = a["ci95"][0].as_f64() <= b["ci95"][1].as_f64()
        && b["ci95"][0].as_f64() <= a["ci95"][1].as_f64();
    let mean = results["variants"]["oflow"]["mean"].as_f64().unwrap_or(0.0);
    let met = |ok: bool| if ok { "met" } else { "not met" };
    let success = |v: &str, t: Option<&str>| match t {
        Some(t) => results["variants"][v]["tasks"][t]["success"]
            .as_f64()
            .unwrap_or(0.0),
        None => results["variants"][v]["mean"].as_f64().unwrap_or(0.0),
    };
    let plain_mean = success("plain", None);
    let plain_worst = TASKS
        .iter()
        .map(|t| success("plain", Some(t)))
        .fold(f64::INFINITY, f64::min);
    md.push_str("\n## Goals (the paper's claims at this scale)\n\n");
    md.push_str(&format!(
        "- `plain` ≥ 80 % mean and ≥ 60 % on every task: **{:.1} %** mean, worst task {:.0} %: {}.\n",
        100.0 * plain_mean,
        100.0 * plain_worst,
        met(plain_mean >= 0.8 && plain_worst >= 0.6)
    ));
    md.push_str(&format!(
        "- `oflow` ≥ `plain` − 2 points: {:.1} % vs {:.1} %: {}.\n",
        100.0 * mean,
        100.0 * plain_mean,
        met(mean >= plain_mean - 0.02)
    ));
    md.push_str(&format!(
        "- `conveyor-pick`, `oflow` − `no-foresight` ≥ 10 points: {gap:+.0} points (intervals {} {} \
         vs {}; paired p = {:.3}): **{}**.\n",
        if overlap { "overlap" } else { "do not overlap" },
        ci(&a["ci95"]),
        ci(&b["ci95"]),
        results["paired"]["no-foresight"]["tasks"]["conveyor-pick"]["mcnemar_p"]
            .as_f64()
            .unwrap_or(f64::NAN),
        met(gap >= 10.0)
    ));
    // A baseline above 90 % leaves less than the goal's 10 points to gain: say so, so that a
    // reader does not take the miss for a measured absence of the effect alone.
    let headroom = 100.0 * (1.0 - b["success"].as_f64().unwrap_or(0.0));
    if headroom < 10.0 {
        md.push_str(&format!(
            "  `no-foresight` solves {:.0} % of `conveyor-pick` here, so at most {headroom:.0} \
             points are left to gain: the goal cannot be met on this benchmark, and the paired \
             counts above are what measures the effect.\n",
            100.0 - headroom
        ));
    }
    if o.robustness {
        let pooled = &results["paired"]["no-foresight"]["non_language_pooled"];
        let (w, l) = (
            pooled["oflow_only"].as_u64().unwrap_or(0),
            pooled["other_only"].as_u64().unwrap_or(0),
        );
        let p = pooled["mcnemar_p"].as_f64().unwrap_or(f64::NAN);
        md.push_str(&format!(
            "- Under the six non-language perturbations pooled, `oflow` above `no-foresight` with \
             exact McNemar p < 0.05: {w} episodes won against {l}, p = {p:.3}: **{}**.\n",
            met(w > l && p < 0.05)
        ));
    }
    let without: f64 = timings
        .iter()
        .filter(|(k, _)| !k.starts_with(ROBUSTNESS_PHASE))
        .map(|(_, s)| s)
        .sum();
    md.push_str(&format!(
        "- Demo (without `--robustness`) within 40 minutes: **{:.1} min**, {}.\n",
        without / 60.0,
        met(without <= 2400.0)
    ));
    if o.robustness {
        md.push_str("\n## Robustness: mean success (%) over tasks per perturbation\n\n| variant |");
        for p in PERTURBATIONS {
            md.push_str(&format!(" {p} |"));
        }
        md.push_str("\n|---|");
        md.push_str(&"---|".repeat(PERTURBATIONS.len()));
        md.push('\n');
        for v in VARIANTS {
            md.push_str(&format!("| {v} |"));
            for p in PERTURBATIONS {
                md.push_str(&format!(
                    " {} |",
                    pct(&results["variants"][v]["perturbations"][p]["mean"])
                ));
            }
            md.push('\n');
        }
        md.push_str(&format!(
            "\n{ROBUSTNESS_EPISODES} episodes per task and perturbation at strength 1.\n"
        ));
    }
    md.push_str(&failures_section(&results));
    md.push_str(&probe_section(&read_json(&dir.join("probe.json"))?));
    // Folders made before the mask check have no masks.json.
    let masks = dir.join("masks.json");
    if masks.exists() {
        md.push_str(&masks_section(&read_json(&masks)?));
    }
    md.push_str("\n## Prototype precomputation\n\n");
    md.push_str(&format!(
        "The foresight's rollouts of every training frame took {rollouts_s:.1} s (once, on every \
         core, for `oflow` and `no-oa` both), `oflow`'s prototypes of them {pre_s:.1} s more; then \
         a fine-tuning step took {on_ms:.1} ms. Without precomputation a step took {off_ms:.1} ms \
         ({TIMING_STEPS} timing steps). Over {steps:.0} fine-tuning steps that is a \
         {speedup:.1}x speed-up for `oflow` alone.\n"
    ));
    md.push_str("\n## Policy latency (mean per batched call, ms)\n\n| variant | batch | encode | foresight | factorize | vl | action | total |\n|---|---|---|---|---|---|---|---|\n");
    for v in VARIANTS {
        let l = &results["latency"][v];
        let m = &l["per_call_ms"];
        let f = |k: &str| m[k].as_f64().map_or("–".into(), |x| format!("{x:.1}"));
        md.push_str(&format!(
            "| {v} | {:.1} | {} | {} | {} | {} | {} | {} |\n",
            l["mean_batch"].as_f64().unwrap_or(0.0),
            f("encode"),
            f("foresight"),
            f("factorize"),
            f("vl"),
            f("action"),
            f("total")
        ));
    }
    md.push_str("\n## Time per phase (s)\n\n| phase | seconds |\n|---|---|\n");
    for (k, s) in timings {
        md.push_str(&format!("| {k} | {s:.1} |\n"));
    }
    md.push_str(
        "\n## Figures\n\n\
         ![success](figures/success.png) (test seeds; `figures/success-validation.png` for the validation run)\n\n\
         ![stage II loss](figures/loss.png)\n\n\
         Stage I loss: ![stage I loss](foresight/loss.png)\n\n\
         Foresight on a conveyor-pick episode (frames, PCA of true latents, PCA of \
         predicted latents): ![foresight](figures/foresight_pca.png)\n\n\
         K-means maps of a conveyor-pick frame (K = 1, 2, 4, 8): ![kmeans](figures/kmeans.png)\n\n\
         Sample episodes: `gifs/<variant>/`.\n",
    );
    std::fs::write(dir.join(o.tagged("report") + ".md"), md)?;
    Ok(())
}

/// `cargo xtask smoke [--run-dir DIR]`: the demo's pipeline with the tiny configs (seconds per
/// stage). Leaves `DIR/foresight/foresight.safetensors` and `DIR/policy/policy.safetensors`
/// (the full model fine-tuned from a `plain` base) and their evaluations, plus the same
/// pipeline on the tiny DINOv2 fixture in `DIR/dinov2/`.
pub fn smoke(args: &[String]) -> Result<()> {
    let o = parse(args, "runs/smoke-pipeline")?;
    let started = Instant::now();
    phase("build oflow (release)", || {
        run_cmd(cargo().args(["build", "--release", "-p", "oflow-cli"]))
    })?;
    let policy = smoke_pipeline(&oflow_bin("release"), &o.run_dir, true)?;
    eprintln!(
        "smoke pipeline finished in {:.1} s: {}",
        started.elapsed().as_secs_f64(),
        policy.display()
    );
    Ok(())
}

/// The tiny pipeline (stage I, plain base, oflow fine-tune, evaluation) with `oflow`, on the
/// pixel-patch encoder and, with `dinov2`, again on the tiny DINOv2 fixture. Returns the
/// pixel-patch oflow policy.
pub fn smoke_pipeline(oflow: &Path, dir: &Path, dinov2: bool) -> Result<PathBuf> {
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir)?;
    let pipelines: &[(&str, &str)] = if dinov2 {
        &[
            ("pixel-patch", "configs/tiny.toml"),
            ("dinov2", "configs/tiny-dinov2.toml"),
        ]
    } else {
        &[("pixel-patch", "configs/tiny.toml")]
    };
    for &(name, stage1_config) in pipelines {
        let sub = if name == "dinov2" {
            dir.join("dinov2")
        } else {
            dir.to_path_buf()
        };
        let stage1 = sub.join("foresight");
        let foresight = stage1.join("foresight.safetensors");
        let policy_config = root().join("configs/tiny-policy.toml");
        phase(&format!("{name}: stage I"), || {
            run_cmd(
                Command::new(oflow)
                    .args(["train-foresight", "--config"])
                    .arg(root().join(stage1_config))
                    .arg("--run-dir")
                    .arg(&stage1),
            )
        })?;
        phase(
            &format!("{name}: stage II (plain base, then oflow from it)"),
            || {
                run_cmd(
                    Command::new(oflow)
                        .args(["train-policy", "--variant", "plain", "--config"])
                        .arg(&policy_config)
                        .arg("--foresight")
                        .arg(&foresight)
                        .arg("--run-dir")
                        .arg(sub.join("base-plain")),
                )?;
                run_cmd(
                    Command::new(oflow)
                        .args(["train-policy", "--variant", "oflow", "--config"])
                        .arg(&policy_config)
                        .arg("--foresight")
                        .arg(&foresight)
                        .arg("--init")
                        .arg(sub.join("base-plain/policy.safetensors"))
                        .arg("--run-dir")
                        .arg(sub.join("policy")),
                )
            },
        )?;
        phase(&format!("{name}: closed-loop evaluation"), || {
            let out = File::create(sub.join("eval.json"))?;
            let status = Command::new(oflow)
                .args([
                    "eval",
                    "--task",
                    "all",
                    "--episodes",
                    "2",
                    "--json",
                    "--policy",
                ])
                .arg(sub.join("policy/policy.safetensors"))
                .current_dir(root())
                .stdout(out)
                .status()?;
            if !status.success() {
                bail!("oflow eval failed ({status})");
            }
            let report = read_json(&sub.join("eval.json"))?;
            eprintln!(
                "    {name}: {} episodes, success {:.0} % (tiny settings: plumbing, not skill)",
                report["episodes"],
                100.0 * report["success"].as_f64().unwrap_or(0.0)
            );
            Ok(())
        })?;
    }
    Ok(dir.join("policy/policy.safetensors"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_retrained_encoder_replaces_the_stage1_encoder_with_absolute_paths() {
        let tmp = std::env::temp_dir().join(format!("oflow-demo-enc-{}", std::process::id()));
        let (configs, run) = (tmp.join("configs"), tmp.join("run/encoder"));
        std::fs::create_dir_all(&configs).unwrap();
        std::fs::create_dir_all(&run).unwrap();
        let stage1 = configs.join("demo.toml");
        std::fs::write(
            &stage1,
            "[data]\ncache = \"latents\"\nsim = { tasks = [\"reach\"], episodes = 2 }\n\n\
             [encoder]\nkind = \"pixel-patch\"\npatch = 14\ndim = 16\n\n[model]\nhidden = 8\n",
        )
        .unwrap();
        std::fs::write(
            run.join("encoder.toml"),
            "[encoder]\nkind = \"dinov2\"\nweights = \"encoder\"\n\
             preprocess = { shortest_edge = 0, crop = [0, 0] }\n",
        )
        .unwrap();
        let out = tmp.join("run/demo.toml");
        with_encoder(&stage1, &run.join("encoder.toml"), &out).unwrap();
        let v: toml::Value = toml::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        assert_eq!(v["encoder"]["kind"].as_str(), Some("dinov2"));
        assert_eq!(
            v["encoder"]["weights"].as_str().map(PathBuf::from),
            Some(run.join("encoder"))
        );
        assert_eq!(
            v["data"]["cache"].as_str().map(PathBuf::from),
            Some(configs.join("latents"))
        );
        assert_eq!(v["model"]["hidden"].as_integer(), Some(8));
        // The [encoder] file the demo hands to encode-dataset names the same folder.
        let file = tmp.join("run/encoder-file.toml");
        write_encoder_of(&out, &file).unwrap();
        let e: toml::Value = toml::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        assert_eq!(e["encoder"], v["encoder"]);
        let err = encoder_table(&configs.join("missing.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing.toml"), "{err}");
        let _ = std::fs::remove_dir_all(&tmp);
    }

    fn write_eval(dir: &Path, name: &str, seeds: &[u64], wins: &[bool]) {
        let tasks: serde_json::Map<String, Value> = TASKS
            .iter()
            .map(|t| (t.to_string(), json!({"seeds": seeds, "outcomes": wins})))
            .collect();
        std::fs::write(
            dir.join(format!("{name}.json")),
            json!({ "tasks": tasks }).to_string(),
        )
        .unwrap();
    }

    #[test]
    fn paired_comparisons_count_episodes_and_refuse_other_seeds() {
        let dir = std::env::temp_dir().join(format!("oflow-paired-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let seeds = [30000, 30001, 30002, 30003];
        write_eval(&dir, "oflow", &seeds, &[true, true, false, true]);
        write_eval(&dir, "plain", &seeds, &[false, true, false, false]);
        write_eval(&dir, "no-oa", &[1, 2, 3, 4], &[true; 4]);
        let evals = Evals::load(&dir, &["oflow", "plain", "no-oa"], &[]).unwrap();
        // Per task: 2 episodes only oflow solved, 0 only plain, 1 both, 1 neither; over the
        // five tasks 10 against 0, p = 2 / 2^10.
        let one = compare(&evals, "plain", &[None], &["push"]).unwrap();
        assert_eq!(
            (
                &one["oflow_only"],
                &one["other_only"],
                &one["both"],
                &one["neither"]
            ),
            (&json!(2), &json!(0), &json!(1), &json!(1))
        );
        assert_eq!(one["mcnemar_p"], json!(0.5));
        let all = compare(&evals, "plain", &[None], &TASKS).unwrap();
        assert_eq!(all["episodes"], json!(20));
        assert!((all["mcnemar_p"].as_f64().unwrap() - 2.0 / 1024.0).abs() < 1e-12);
        let err = compare(&evals, "no-oa", &[None], &TASKS).unwrap_err();
        assert!(err.to_string().contains("different seeds"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The whole report from a run folder's files: results.json carries the keys and
    /// the paired section, report.md the tables, and a missing per-episode record is named.
    #[test]
    fn the_report_is_written_from_the_run_folder() {
        let dir = std::env::temp_dir().join(format!("oflow-report-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        for sub in ["eval", "figures", "variants/oflow", "timing-no-precompute"] {
            std::fs::create_dir_all(dir.join(sub)).unwrap();
        }
        let seeds: Vec<u64> = (30000..30004).collect();
        let eval = |wins: [bool; 4]| {
            let ok = wins.iter().filter(|w| **w).count();
            let tasks: serde_json::Map<String, Value> = TASKS
                .iter()
                .map(|t| {
                    let lost = wins.iter().filter(|w| !**w).count().min(1);
                    let r = json!({"success": ok as f64 / 4.0, "ci95": [0.1, 0.9], "episodes": 4,
                                   "seeds": seeds, "outcomes": wins,
                                   "failures": {"episodes": 4 - ok, "target_held": 0, "target_lost": lost},
                                   "grasp_attempts": [1, 2, 1, 3],
                                   "closest_grasp": [0.01, 0.06, null, 0.08],
                                   "start_to_goal": [0.3, 0.3, 0.3, 0.3],
                                   "closest_to_goal": [0.29, 0.1, 0.29, 0.2]});
                    (t.to_string(), r)
                })
                .collect();
            json!({"tasks": tasks, "latency": {"mean_batch": 4.0, "per_call_ms": {"total": 1.0}}})
        };
        for (v, wins) in [
            ("oflow", [true, true, true, false]),
            ("no-foresight", [true, false, false, false]),
            ("no-oa", [true, true, true, false]),
            ("plain", [false, true, true, false]),
            ("expert", [true; 4]),
        ] {
            std::fs::write(dir.join(format!("eval/{v}.json")), eval(wins).to_string()).unwrap();
        }
        let timing = json!({"ms_per_step": 10.0, "precompute_s": 1.0, "steps": 100});
        for f in [
            "variants/oflow/timing.json",
            "timing-no-precompute/timing.json",
        ] {
            std::fs::write(dir.join(f), timing.to_string()).unwrap();
        }
        let probe = json!({"encoder": "pixel-patch", "features": 8, "tasks": [
            {"task": "reach", "quantities": [{"quantity": "goal", "test_r2": 0.25, "val_r2": 0.5}]}
        ]});
        std::fs::write(dir.join("probe.json"), probe.to_string()).unwrap();
        let masks = json!({"encoder": "pixel-patch", "patch_size": 14, "episodes_per_task": 10,
            "seed": 20000, "every": 4, "k": [2, 4, 8], "threshold": 0.5, "tasks": [
            {"task": "push", "frames": 120, "covered": 0.25, "mean_iou": 0.31,
             "ceiling_covered": 0.5, "mean_patch_ceiling": 0.42, "mean_object_pixels": 61.2}
        ]});
        std::fs::write(dir.join("masks.json"), masks.to_string()).unwrap();
        let o = Options {
            run_dir: dir.clone(),
            robustness: false,
            episodes: 4,
            validation: false,
            retrain_encoder: false,
            retrain_base: false,
        };
        // A base file: only its header's step count is read.
        let header = json!({"__metadata__": {"oflow.step": "123"}}).to_string();
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        let base_file = dir.join("base.safetensors");
        std::fs::write(&base_file, bytes).unwrap();
        // A folder evaluated on both ranges: only this run's own evaluation counts.
        let both = BTreeMap::from([
            ("train".to_string(), 60.0),
            (
                "evaluate every variant (validation seeds)".to_string(),
                30.0,
            ),
            ("evaluate every variant (test seeds)".to_string(), 20.0),
        ]);
        let timings = o.own_timings(&both);
        assert_eq!(timings.values().sum::<f64>(), 80.0);
        report(&dir, &o, &base_file, &timings, 80.0).unwrap();
        let results = read_json(&dir.join("results.json")).unwrap();
        assert_eq!(results["seed_range"], "test");
        assert_eq!(results["base"]["steps"], 123);
        assert_eq!(results["variants"]["oflow"]["tasks"]["push"]["episodes"], 4);
        assert_eq!(results["variants"]["oflow"]["mean"], 0.75);
        let nf = &results["paired"]["no-foresight"]["overall"];
        assert_eq!(
            (&nf["oflow_only"], &nf["other_only"]),
            (&json!(10), &json!(0))
        );
        let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
        for needle in [
            "test seeds from 30000",
            "| no-foresight | 10 / 0 | 0.002 |",
            "| reach | goal | 0.25 | 0.50 |",
            "## Object masks against K-means clusters (pixel-patch)",
            "(K in 2, 4, 8)",
            "| push | 120 | 25 % | 0.31 | 50 % | 0.42 | 61 |",
            // no-foresight failed episodes 1-3: retried twice (2 and 3 attempts), closest
            // grasps 0.06 and 0.08 (episode 2 made none), episode 2 alone stalled (0.29 from
            // 0.3); plain failed 0 (stalled) and 3, closest grasps 0.01 and 0.08.
            "| no-foresight | handover | 3 | 0 | 1 | 1 | 2 | 0.070 |",
            "| plain | reach | 2 | 0 | 1 | 1 | 1 | 0.045 |",
            "## How the episodes failed",
            "`plain` ≥ 80 % mean",
            "trained for 123 steps in all on 600 demonstrations per task",
            "in 1.3 min",
        ] {
            assert!(md.contains(needle), "{needle:?} missing from:\n{md}");
        }
        assert!(!md.contains("validation seeds)"), "{md}");
        assert!(!md.contains("points are left to gain"), "{md}");
        assert!(dir.join("figures/success.png").exists());
        // A `no-foresight` that solves every `conveyor-pick` episode leaves no room for the
        // +10-point goal: the report says so instead of only "not met".
        std::fs::write(
            dir.join("eval/no-foresight.json"),
            eval([true; 4]).to_string(),
        )
        .unwrap();
        report(&dir, &o, &base_file, &timings, 80.0).unwrap();
        let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
        assert!(
            md.contains("solves 100 % of `conveyor-pick` here, so at most 0 points are left"),
            "{md}"
        );
        // An evaluation file without per-episode outcomes cannot be paired: named.
        std::fs::write(
            dir.join("eval/plain.json"),
            json!({"tasks": {}}).to_string(),
        )
        .unwrap();
        let err = report(&dir, &o, &base_file, &timings, 80.0)
            .unwrap_err()
            .to_string();
        assert!(err.contains("plain.json"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
