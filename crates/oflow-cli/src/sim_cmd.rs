//! `oflow sim ...`: list tasks, collect demonstrations, render episodes, evaluate experts.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use oflow_data::video_writer::Av1Options;
use oflow_data::{CameraSpec, DatasetSpec, DatasetWriter, FrameRecord};
use oflow_sim::{
    ACTION_NAMES, CAMERA_NAME, CONTROL_HZ, ENV_STATE_NAMES, Env, EnvConfig, Expert, Injection,
    Perturbation, PerturbationKind, STATE_NAMES, Task,
};
use serde_json::json;

#[derive(Subcommand)]
pub enum SimCommand {
    /// Print one task per line: name, then a short description.
    Tasks {
        /// Print a JSON array instead.
        #[arg(long)]
        json: bool,
    },
    /// Record scripted-expert demonstrations as a LeRobot v2.1 dataset (with `--dagger-policy`,
    /// also episodes a policy drives, labeled by the expert).
    Collect(CollectArgs),
    /// Render an expert episode as a PNG strip or (for a .gif path) an animated GIF.
    Render(RenderArgs),
    /// Success rate of the scripted expert, with a 95 % Wilson interval.
    EvalExpert(EvalArgs),
}

#[derive(Args)]
pub struct PerturbArgs {
    /// Perturbation axis: camera, robot, language, light, background, noise, layout.
    #[arg(long)]
    perturbation: Option<String>,
    /// Perturbation strength (0 none, 1 the documented full range).
    #[arg(long, default_value_t = 1.0)]
    strength: f32,
}

impl PerturbArgs {
    fn parse(&self) -> Result<Option<Perturbation>> {
        self.perturbation
            .as_deref()
            .map(|p| {
                Ok(Perturbation::new(
                    p.parse::<PerturbationKind>()?,
                    self.strength,
                ))
            })
            .transpose()
    }
}

#[derive(Args)]
pub struct CollectArgs {
    /// Task name, a comma-separated list, or `all`.
    #[arg(long)]
    task: String,
    /// Successful episodes to record per task.
    #[arg(long)]
    episodes: usize,
    /// First episode seed; episode k of a task uses seed + k (failed expert runs are skipped
    /// and the next seed is tried).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output dataset folder.
    #[arg(long)]
    out: PathBuf,
    /// Image side in pixels.
    #[arg(long, default_value_t = oflow_sim::DEFAULT_IMAGE_SIZE)]
    size: u32,
    /// Replace an existing output folder (only once the new dataset is complete).
    #[arg(long)]
    overwrite: bool,
    /// Demonstrate recovery (DART): add Gaussian noise of this standard deviation to every
    /// executed motion and record the expert's intended action instead (0: off).
    #[arg(long, default_value_t = 0.0)]
    inject_motion_std: f32,
    /// Demonstrate recovery from premature grasps: per-step probability, near the target, of
    /// closing the gripper against the expert's will for 1-3 steps (0: off).
    #[arg(long, default_value_t = 0.0)]
    inject_grip_slip: f32,
    /// The tasks whose demonstrations get the injected noise, comma-separated (default: every
    /// collected task); the others are recorded clean.
    #[arg(long, value_name = "TASKS")]
    inject_tasks: Option<String>,
    /// Write a LeRobot v3.0 dataset with the camera as AV1 video (MP4), the layout LeRobot
    /// 0.4 writes, instead of v2.1 with PNG frames in parquet.
    #[arg(long)]
    video: bool,
    /// AV1 quantizer of `--video` (0-255, lower is larger and closer to the rendering).
    #[arg(long, default_value_t = Av1Options::default().quantizer, requires = "video")]
    video_quantizer: u8,
    #[command(flatten)]
    dagger: crate::dagger::DaggerArgs,
    /// Print a JSON summary to stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
pub struct RenderArgs {
    /// Task name.
    #[arg(long)]
    task: String,
    /// Episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output file: `.gif` for an animation, anything else for a PNG strip.
    #[arg(long)]
    out: PathBuf,
    /// Image side in pixels.
    #[arg(long, default_value_t = oflow_sim::DEFAULT_IMAGE_SIZE)]
    size: u32,
    /// Frames in a PNG strip.
    #[arg(long, default_value_t = 8)]
    frames: usize,
    #[command(flatten)]
    perturb: PerturbArgs,
}

#[derive(Args)]
pub struct EvalArgs {
    /// Task name, a comma-separated list, or `all`.
    #[arg(long)]
    task: String,
    /// Episodes per task.
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// First episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    perturb: PerturbArgs,
    /// Print JSON to stdout.
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Tasks { json } => {
            if json {
                let tasks: Vec<_> = Task::ALL
                    .iter()
                    .map(|t| json!({"name": t.name(), "description": t.description(), "step_limit": t.step_limit()}))
                    .collect();
                println!("{}", serde_json::to_string_pretty(&tasks)?);
            } else {
                for t in Task::ALL {
                    println!("{:<14} {}", t.name(), t.description());
                }
            }
            Ok(())
        }
        SimCommand::Collect(args) => collect(args),
        SimCommand::Render(args) => render(args),
        SimCommand::EvalExpert(args) => eval_expert(args),
    }
}

pub fn parse_tasks(spec: &str) -> Result<Vec<Task>> {
    if spec == "all" {
        return Ok(Task::ALL.to_vec());
    }
    spec.split(',')
        .map(|s| s.trim().parse::<Task>().map_err(Into::into))
        .collect()
}

/// Run the expert on one episode, recording (observation, action) frames.
fn record_episode(
    config: &EnvConfig,
    injection: Injection,
) -> Result<(bool, String, Vec<FrameRecord>)> {
    let mut env = Env::new(config.clone())?;
    let mut expert = Expert::new(config).with_injection(injection);
    let mut frames = Vec::new();
    while !env.done() {
        let obs = env.observation();
        let (executed, label) = expert.act_and_label(&env);
        frames.push(FrameRecord {
            images: vec![obs.image.rgb],
            state: obs.state.to_vec(),
            action: label.to_vec(),
            environment_state: env.environment_state().to_vec(),
        });
        env.step(executed)?;
    }
    Ok((env.success(), env.instruction().to_string(), frames))
}

/// What a collection run wrote.
pub struct Collected {
    /// The dataset folder.
    pub out: PathBuf,
    /// Episodes written.
    pub episodes: usize,
    /// Frames written.
    pub frames: usize,
    /// Failed expert runs that were skipped.
    pub skipped: usize,
    /// Policy-driven episodes run (`dagger`), and how many of them succeeded.
    pub driven: usize,
    pub driven_successes: usize,
    /// Policy-driven episodes written (with a takeover, those that had not ended before it).
    pub driven_recorded: usize,
}

/// Record `episodes` successful expert episodes of each task (seeds from `seed` on) into a new
/// LeRobot dataset at `out` (v2.1 with PNG frames, or v3.0 with AV1 video when `video` gives
/// the encoder settings), with `injection`'s recovery noise in the executed actions of the
/// tasks in `inject_tasks` (every task when `None`). With `dagger`, each task's demonstrations
/// are followed by its policy-driven episodes, labeled by the expert.
#[allow(clippy::too_many_arguments)]
pub fn collect_dataset(
    tasks: &[Task],
    episodes: usize,
    seed: u64,
    size: u32,
    injection: Injection,
    inject_tasks: Option<&[Task]>,
    out: &Path,
    overwrite: bool,
    video: Option<Av1Options>,
    dagger: Option<&crate::dagger::Dagger>,
) -> Result<Collected> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if let Some(extra) = inject_tasks.and_then(|only| only.iter().find(|t| !tasks.contains(t))) {
        bail!(
            "--inject-tasks names {extra}, which is not collected (--task {})",
            tasks.iter().map(|t| t.name()).collect::<Vec<_>>().join(",")
        );
    }
    let injected = |task: &Task| inject_tasks.is_none_or(|only| only.contains(task));
    let probability = 0.0..=1.0;
    let valid = injection.motion_std >= 0.0
        && injection.motion_std.is_finite()
        && probability.contains(&injection.grip_slip);
    if !valid {
        bail!(
            "--inject-motion-std {} must be a finite value >= 0 and --inject-grip-slip {} a probability in [0, 1]",
            injection.motion_std,
            injection.grip_slip
        );
    }
    let spec = DatasetSpec {
        fps: CONTROL_HZ,
        robot_type: "oflow-sim-planar-gripper".into(),
        cameras: vec![CameraSpec {
            name: CAMERA_NAME.into(),
            height: size,
            width: size,
        }],
        state_names: STATE_NAMES.iter().map(|s| s.to_string()).collect(),
        action_names: ACTION_NAMES.iter().map(|s| s.to_string()).collect(),
        environment_state_names: ENV_STATE_NAMES.iter().map(|s| s.to_string()).collect(),
    };
    let mut writer = match video {
        Some(options) => DatasetWriter::create_video(out, spec, overwrite, options),
        None => DatasetWriter::create(out, spec, overwrite),
    }
    .with_context(|| format!("creating dataset {}", out.display()))?;
    let driven_per_task = dagger.map_or(0, |d| d.episodes());
    let bar = crate::progress(
        (tasks.len() * (episodes + driven_per_task)) as u64,
        "collect",
    );
    let mut provenance = Vec::new();
    let mut frames_written = 0usize;
    let mut skipped: Vec<serde_json::Value> = Vec::new();
    let mut driven_successes = serde_json::Map::new();
    let mut driven_ok = 0usize;
    let mut not_recorded: Vec<serde_json::Value> = Vec::new();
    for task in tasks {
        let injection = if injected(task) {
            injection
        } else {
            Injection::default()
        };
        let mut next_seed = seed;
        let mut recorded = 0;
        while recorded < episodes {
            if next_seed >= seed + 2 * episodes as u64 + 10 {
                let failed: Vec<u64> = skipped
                    .iter()
                    .filter(|s| s["task"] == task.name())
                    .filter_map(|s| s["seed"].as_u64())
                    .collect();
                bail!(
                    "the {task} expert failed on {} of the {} seeds tried from {seed} ({failed:?}); nothing was written{}",
                    failed.len(),
                    next_seed - seed,
                    if injection.is_active() {
                        ": lower --inject-motion-std or --inject-grip-slip"
                    } else {
                        ""
                    }
                );
            }
            let config = EnvConfig::new(*task, next_seed).with_image_size(size);
            let (success, instruction, frames) = record_episode(&config, injection)?;
            if success {
                writer.add_episode(&instruction, &frames)?;
                frames_written += frames.len();
                provenance.push(json!({"episode_index": writer.episodes() - 1, "task": task.name(), "seed": next_seed, "length": frames.len()}));
                recorded += 1;
                bar.inc(1);
                bar.set_message(format!("{task} seed {next_seed}"));
            } else {
                skipped.push(json!({"task": task.name(), "seed": next_seed}));
            }
            next_seed += 1;
        }
        if let Some(dagger) = dagger {
            bar.set_message(format!("{task} driven by {}", dagger.path().display()));
            let mut ok = 0usize;
            dagger.drive(*task, size, |e| {
                ok += usize::from(e.success);
                bar.inc(1);
                if !dagger.records(&e) {
                    // It ended before the expert's takeover (nothing of it is the expert's),
                    // or unsolved where only solved ones are kept.
                    not_recorded.push(json!({"task": task.name(), "seed": e.seed, "success": e.success,
                                        "takeover_step": e.takeover_step}));
                    return Ok(());
                }
                writer.add_episode(&e.instruction, &e.frames)?;
                frames_written += e.frames.len();
                let mut entry = json!({"episode_index": writer.episodes() - 1, "task": task.name(), "seed": e.seed,
                                       "length": e.frames.len(), "driver": "policy", "success": e.success});
                if let Some(step) = e.takeover_step {
                    entry["takeover_step"] = step.into();
                }
                provenance.push(entry);
                Ok(())
            })?;
            driven_successes.insert(task.name().into(), ok.into());
            driven_ok += ok;
        }
    }
    bar.finish_and_clear();
    let unrecorded = not_recorded.len();
    let mut meta = json!({
        "generator": "oflow-sim",
        "version": env!("CARGO_PKG_VERSION"),
        "image_size": size,
        "control_hz": CONTROL_HZ,
        "injection": { "motion_std": injection.motion_std, "grip_slip": injection.grip_slip,
                       "tasks": tasks.iter().filter(|t| injected(t)).map(|t| t.name()).collect::<Vec<_>>() },
        "state_names": STATE_NAMES,
        "action_names": ACTION_NAMES,
        "environment_state_names": ENV_STATE_NAMES,
        "episodes": provenance,
        "skipped_failed_expert_runs": skipped,
    });
    if let Some(dagger) = dagger {
        meta["dagger"] = dagger.provenance(&driven_successes.into());
        meta["dagger"]["not_recorded"] = not_recorded.into();
    }
    writer.write_meta_file(
        "oflow_sim.json",
        serde_json::to_string_pretty(&meta)?.as_bytes(),
    )?;
    let episodes = writer.episodes();
    let out = writer.finish()?;
    Ok(Collected {
        out,
        episodes,
        frames: frames_written,
        skipped: skipped.len(),
        driven: tasks.len() * driven_per_task,
        driven_recorded: tasks.len() * driven_per_task - unrecorded,
        driven_successes: driven_ok,
    })
}

fn collect(args: CollectArgs) -> Result<()> {
    let tasks = parse_tasks(&args.task)?;
    let inject_tasks = args.inject_tasks.as_deref().map(parse_tasks).transpose()?;
    let dagger = crate::dagger::Dagger::from_args(&args.dagger)?;
    let c = collect_dataset(
        &tasks,
        args.episodes,
        args.seed,
        args.size,
        Injection {
            motion_std: args.inject_motion_std,
            grip_slip: args.inject_grip_slip,
        },
        inject_tasks.as_deref(),
        &args.out,
        args.overwrite,
        args.video.then_some(Av1Options {
            quantizer: args.video_quantizer,
            ..Av1Options::default()
        }),
        dagger.as_ref(),
    )?;
    if args.json {
        println!(
            "{}",
            json!({"out": c.out, "episodes": c.episodes, "frames": c.frames, "skipped": c.skipped,
                   "policy_driven": c.driven, "policy_driven_recorded": c.driven_recorded,
                   "policy_driven_successes": c.driven_successes})
        );
    } else {
        eprintln!(
            "wrote {} episodes ({} frames) to {}; skipped {} failed expert runs",
            c.episodes,
            c.frames,
            c.out.display(),
            c.skipped
        );
        if c.driven > 0 {
            eprintln!(
                "{} episodes were driven by the policy and labeled by the expert ({} of them succeeded, {} recorded)",
                c.driven, c.driven_successes, c.driven_recorded
            );
        }
    }
    Ok(())
}

fn render(args: RenderArgs) -> Result<()> {
    let task: Task = args.task.parse()?;
    let mut config = EnvConfig::new(task, args.seed).with_image_size(args.size);
    if let Some(p) = args.perturb.parse()? {
        config = config.with_perturbation(p);
    }
    let mut env = Env::new(config.clone())?;
    let mut expert = Expert::new(&config);
    let mut frames = vec![env.render()];
    while !env.done() {
        let action = expert.act(&env);
        env.step(action)?;
        frames.push(env.render());
    }
    let is_gif = args
        .out
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("gif"));
    if is_gif {
        write_gif(&args.out, &frames)?;
    } else {
        let n = args.frames.clamp(1, frames.len());
        let picks: Vec<_> = (0..n)
            .map(|k| &frames[k * (frames.len() - 1) / (n - 1).max(1)])
            .map(|f| (f.width, f.height, f.rgb.as_slice()))
            .collect();
        let (w, h, rgb) = crate::tile(&picks, n);
        crate::write_png(&args.out, w, h, &rgb)?;
    }
    eprintln!(
        "{}: \"{}\", {} steps, success {}; wrote {}",
        task,
        env.instruction(),
        env.step_count(),
        env.success(),
        args.out.display()
    );
    Ok(())
}

pub(crate) fn write_gif(path: &Path, frames: &[oflow_sim::Image]) -> Result<()> {
    let (w, h) = (frames[0].width as u16, frames[0].height as u16);
    let mut bytes = Vec::new();
    {
        let mut encoder = gif::Encoder::new(&mut bytes, w, h, &[])?;
        encoder.set_repeat(gif::Repeat::Infinite)?;
        for f in frames {
            let mut frame = gif::Frame::from_rgb_speed(w, h, &f.rgb, 10);
            frame.delay = (100 / CONTROL_HZ) as u16; // centiseconds: real time
            encoder.write_frame(&frame)?;
        }
    }
    oflow_core::artifact::write_atomic(path, &bytes)
        .with_context(|| format!("writing {}", path.display()))
}

fn eval_expert(args: EvalArgs) -> Result<()> {
    let tasks = parse_tasks(&args.task)?;
    let perturbation = args.perturb.parse()?;
    let mut per_task = serde_json::Map::new();
    let (mut total, mut total_ok) = (0usize, 0usize);
    for task in &tasks {
        let mut ok = 0;
        let mut steps = 0u64;
        for k in 0..args.episodes {
            let mut config = EnvConfig::new(*task, args.seed + k as u64);
            if let Some(p) = perturbation {
                config = config.with_perturbation(p);
            }
            let mut env = Env::new(config.clone())?;
            let mut expert = Expert::new(&config);
            while !env.done() {
                let action = expert.act(&env);
                env.step(action)?;
            }
            ok += env.success() as usize;
            steps += env.step_count() as u64;
        }
        let (lo, hi) = oflow_core::eval::wilson_interval(ok, args.episodes);
        let rate = ok as f64 / args.episodes.max(1) as f64;
        if !args.json {
            eprintln!(
                "{:<14} success {:5.1} % [{:.1}, {:.1}] over {} episodes, mean {:.1} steps",
                task.name(),
                100.0 * rate,
                100.0 * lo,
                100.0 * hi,
                args.episodes,
                steps as f64 / args.episodes.max(1) as f64
            );
        }
        per_task.insert(
            task.name().into(),
            json!({"success": rate, "ci95": [lo, hi], "episodes": args.episodes, "successes": ok,
                   "mean_steps": steps as f64 / args.episodes.max(1) as f64}),
        );
        total += args.episodes;
        total_ok += ok;
    }
    let (lo, hi) = oflow_core::eval::wilson_interval(total_ok, total);
    let report = json!({
        "policy": "scripted-expert",
        "perturbation": perturbation.map(|p| p.kind.name()),
        "strength": perturbation.map(|p| p.strength),
        "tasks": per_task,
        "success": total_ok as f64 / total.max(1) as f64,
        "ci95": [lo, hi],
        "episodes": total,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}
