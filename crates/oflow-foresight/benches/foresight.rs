//! Foresight throughput on the CPU backend (`flex`): training steps (Diffusion-Forcing loss,
//! backward and an AdamW update) in frames/s and tokens/s, and the latency of one 4-frame
//! prediction (H = 1 history frame, M = 4 frames, T = 4 Euler steps) with and without the KV
//! cache, at the smoke size and the paper size (random weights with the real shapes). Run with
//! `cargo xtask bench foresight` (release build).
//!
//! `cargo xtask bench foresight --config FILE [--batch B] [--frames F] [--history H] [--reps N]
//! --json` times one model instead: `FILE` is a stage-I config, or only its `[model]` and
//! `[rollout]` tables (`configs/bench/foresight-d256.toml`). It prints one JSON line with the
//! median of N timed runs after one warm-up (`train_step_s`: a training step on a B × F tube;
//! `rollout_cache_s`, `rollout_nocache_s`: an M-frame, T-step rollout from H history frames,
//! M and T from `[rollout]`, batch 1).
//!
//! With `--export DIR` as well it first writes what the PyTorch reference
//! (`benches/python/foresight_torch.py`) needs to check that it computes the same function:
//! `DIR/foresight.safetensors` (this model's parameters, perturbed away from the zero-initialized
//! adaLN and output layers so that every weight matters; burn's key names and `[in, out]`
//! linear layout) and `DIR/parity.safetensors` (inputs and this model's outputs: a block-causal
//! forward over three frames, and one KV-cached velocity after two clean frames).

use std::path::PathBuf;
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Distribution, Tensor};
use oflow_foresight::{DiffusionForcing, Foresight, ForesightConfig, RolloutConfig};
use oflow_nn::bench::{Perturb, median_time, named, write_f32_safetensors};
use oflow_nn::noise::{Stream, rng_for};

/// The model of `configs/smoke.toml` (batch 7 below, as there).
fn smoke() -> ForesightConfig {
    ForesightConfig {
        latent_dim: 16,
        grid: [8, 8],
        hidden: 128,
        layers: 2,
        heads: 2,
        mlp_ratio: 2.0,
        rope_axes: [16, 24, 24],
        rope_theta: 100.0,
        freq_dim: 64,
        eps: 1e-6,
    }
}

/// The tables of a stage-I config the shape bench reads; the others are ignored.
#[derive(serde::Deserialize)]
struct ShapeFile {
    model: ForesightConfig,
    #[serde(default)]
    rollout: RolloutConfig,
}

/// `--config FILE` and the shape it is timed at.
struct ShapeArgs {
    config: PathBuf,
    batch: usize,
    frames: usize,
    history: usize,
    reps: usize,
    export: Option<PathBuf>,
}

/// `None` without `--config` (the default tables); an error names the bad argument.
fn parse_args() -> Result<Option<ShapeArgs>, String> {
    let mut args = std::env::args().skip(1);
    let (mut config, mut json, mut export) = (None, false, None);
    let (mut batch, mut frames, mut history, mut reps) = (8, 10, 6, 5);
    while let Some(arg) = args.next() {
        let mut number = |name: &str| -> Result<usize, String> {
            let v = args.next().ok_or(format!("{name} needs a value"))?;
            match v.parse::<usize>() {
                Ok(n) if n > 0 => Ok(n),
                _ => Err(format!("{name} {v}: expected a positive integer")),
            }
        };
        match arg.as_str() {
            // cargo bench passes --bench to harness-less targets.
            "--bench" => {}
            "--json" => json = true,
            "--config" => config = Some(PathBuf::from(args.next().ok_or("--config needs a file")?)),
            "--batch" => batch = number("--batch")?,
            "--frames" => frames = number("--frames")?,
            "--history" => history = number("--history")?,
            "--reps" => reps = number("--reps")?,
            "--export" => {
                export = Some(PathBuf::from(args.next().ok_or("--export needs a folder")?))
            }
            other => return Err(format!("unknown argument '{other}'")),
        }
    }
    match (config, json) {
        (None, false) => Ok(None),
        (Some(config), true) => Ok(Some(ShapeArgs {
            config,
            batch,
            frames,
            history,
            reps,
            export,
        })),
        (Some(_), false) => Err("--config prints JSON only: add --json".into()),
        (None, true) => Err("--json needs --config FILE".into()),
    }
}

/// One Diffusion-Forcing training step (loss, backward, AdamW update) on `tube`.
fn train_step(
    objective: &DiffusionForcing,
    optim: &mut ModuleOptimizer,
    model: Foresight,
    tube: &Tensor<4>,
    step: u64,
) -> Foresight {
    let (loss, _) = objective.loss(&model, tube.clone(), 0, step).unwrap();
    let grads = GradientsParams::from_grads(loss.backward(), &model);
    optim.step(1e-4, model, grads)
}

/// One rollout from `history`, read back so its work is done before the clock stops.
fn roll_out(model: &Foresight, history: &Tensor<4>, settings: &RolloutConfig) {
    let out = model
        .rollout(
            history.clone(),
            settings,
            &mut rng_for(0, 0, Stream::Sampling),
        )
        .unwrap();
    let _: f32 = out.sum().into_scalar();
}

/// The parity files for the PyTorch reference (see the crate docs above).
fn export(config: &ForesightConfig, dir: &std::path::Path) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let device = Device::flex();
    let model = config
        .init(&device)
        .map_err(|e| e.to_string())?
        .map(&mut Perturb(0.05));
    let weights = oflow_nn::store::to_safetensors(&model, &Default::default(), &[])?;
    let path = dir.join("foresight.safetensors");
    std::fs::write(&path, weights).map_err(|e| format!("{}: {e}", path.display()))?;
    let (l, c) = (config.tokens_per_frame(), config.latent_dim);
    let normal =
        |dims: [usize; 4]| Tensor::<4>::random(dims, Distribution::Normal(0.0, 1.0), &device);
    let latents = normal([2, 3, l, c]);
    let times = [0.3f32, 1.0, 0.7, 1.0, 0.2, 0.9];
    let velocity = model
        .forward(latents.clone(), &times)
        .map_err(|e| e.to_string())?;
    let history = normal([1, 2, l, c]);
    let noisy = normal([1, 1, l, c]);
    let t = 0.25f32;
    let cache = model
        .extend_cache(None, history.clone())
        .map_err(|e| e.to_string())?;
    let cached = model
        .velocity_cached(&cache, noisy.clone(), t)
        .map_err(|e| e.to_string())?;
    let tensors = [
        named("latents", latents),
        named("velocity", velocity),
        named("history", history),
        named("noisy", noisy),
        named("cached_velocity", cached),
        ("times".to_string(), vec![times.len()], times.to_vec()),
        ("cached_t".to_string(), vec![1], vec![t]),
    ];
    write_f32_safetensors(&dir.join("parity.safetensors"), &tensors)
}

fn shape_bench(args: &ShapeArgs) -> Result<(), String> {
    let text = std::fs::read_to_string(&args.config)
        .map_err(|e| format!("{}: {e}", args.config.display()))?;
    let file: ShapeFile =
        toml::from_str(&text).map_err(|e| format!("{}: {e}", args.config.display()))?;
    let (config, rollout) = (file.model, file.rollout);
    if let Some(dir) = &args.export {
        export(&config, dir)?;
    }
    let device = Device::flex();
    let train_device = device.clone().autodiff();
    let l = config.tokens_per_frame();
    let mut model = Some(
        config
            .init(&train_device)
            .map_err(|e| format!("{}: [model]: {e}", args.config.display()))?,
    );
    let mut optim = AdamWConfig::new().with_weight_decay(0.0).init();
    let tube = Tensor::<4>::random(
        [args.batch, args.frames, l, config.latent_dim],
        Distribution::Normal(0.0, 1.0),
        &train_device,
    );
    let objective = DiffusionForcing::default();
    let mut s = 0u64;
    let train_step_s = median_time(args.reps, || {
        let m = model.take().expect("put back after every step");
        model = Some(train_step(&objective, &mut optim, m, &tube, s));
        s += 1;
    });
    let model = config.init(&device).unwrap();
    let history = Tensor::<4>::random(
        [1, args.history, l, config.latent_dim],
        Distribution::Normal(0.0, 1.0),
        &device,
    );
    let rollout_s = |kv_cache: bool| {
        let settings = RolloutConfig {
            kv_cache,
            ..rollout
        };
        median_time(args.reps, || roll_out(&model, &history, &settings))
    };
    let (rollout_cache_s, rollout_nocache_s) = (rollout_s(true), rollout_s(false));
    println!(
        "{}",
        serde_json::json!({
            "config": args.config.display().to_string(),
            "batch": args.batch,
            "frames": args.frames,
            "history": args.history,
            "rollout_frames": rollout.frames,
            "rollout_steps": rollout.steps,
            "reps": args.reps,
            "train_step_s": train_step_s,
            "rollout_cache_s": rollout_cache_s,
            "rollout_nocache_s": rollout_nocache_s,
        })
    );
    Ok(())
}

fn main() {
    match parse_args() {
        Ok(None) => {}
        Ok(Some(args)) => {
            if let Err(e) = shape_bench(&args) {
                eprintln!("error: {e}");
                std::process::exit(1);
            }
            return;
        }
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    }
    let device = Device::flex();
    println!("| size | params | tube (B x F) | step s | frames/s | tokens/s |");
    println!("|---|---|---|---|---|---|");
    let cases = [
        ("smoke", smoke(), 7usize, 5usize, 20usize),
        ("paper", ForesightConfig::paper(), 1, 2, 2),
    ];
    for (name, config, batch, frames, reps) in &cases {
        let train_device = device.clone().autodiff();
        let mut model = config.init(&train_device).unwrap();
        let params = burn::module::Module::num_params(&model);
        let mut optim = AdamWConfig::new().with_weight_decay(0.0).init();
        let l = config.tokens_per_frame();
        let tube = Tensor::<4>::random(
            [*batch, *frames, l, config.latent_dim],
            Distribution::Normal(0.0, 1.0),
            &train_device,
        );
        let objective = DiffusionForcing::default();
        let mut step =
            |model: Foresight, s: u64| train_step(&objective, &mut optim, model, &tube, s);
        model = step(model, 0); // warm-up
        let start = Instant::now();
        for s in 0..*reps {
            model = step(model, s as u64 + 1);
        }
        let secs = start.elapsed().as_secs_f64() / *reps as f64;
        let f = (*batch * *frames) as f64 / secs;
        println!(
            "| {name} | {:.1} M | {batch} x {frames} | {secs:.3} | {f:.1} | {:.0} |",
            params as f64 / 1e6,
            f * l as f64
        );
    }
    println!();
    println!("| size | 4-frame prediction, KV cache | without cache | speed-up |");
    println!("|---|---|---|---|");
    for (name, config, _, _, _) in &cases {
        let model = config.init(&device).unwrap();
        let l = config.tokens_per_frame();
        let history = Tensor::<4>::random(
            [1, 1, l, config.latent_dim],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let time = |kv_cache: bool| {
            let rollout = RolloutConfig {
                frames: 4,
                steps: 4,
                kv_cache,
            };
            let reps = if *name == "paper" { 1 } else { 10 };
            let run = || roll_out(&model, &history, &rollout);
            run();
            let start = Instant::now();
            for _ in 0..reps {
                run();
            }
            start.elapsed().as_secs_f64() / reps as f64
        };
        let (cached, uncached) = (time(true), time(false));
        println!(
            "| {name} | {:.1} ms | {:.1} ms | {:.2}x |",
            cached * 1e3,
            uncached * 1e3,
            uncached / cached
        );
    }
}
