//! Action-expert throughput on the CPU backend (`flex`) at the shapes of one config file:
//! a fine-tuning step (conditioning, the flow-matching loss, backward and an AdamW update) on one
//! batch, and one 4-step sampling call for one observation (a policy query). It prints one JSON
//! line (`train_step_s`, `sample_s`: the median of N timed runs after one warm-up).
//!
//! ```sh
//! cargo bench -p oflow-action-expert --bench head -- --config configs/bench/action-expert-demo.toml --json [--reps N] [--export DIR]
//! ```
//!
//! `FILE` holds `[head]` (an `ActionHeadConfig`, unset fields GR00T-N1.5's) and `[inputs]`
//! (`batch`, `vl_tokens`, `object_tokens`). With `--export DIR` it first writes what the PyTorch
//! reference (`benches/python/action_expert_torch.py`) needs to check that it computes the same
//! function: `DIR/action_expert.safetensors` (this head's parameters, perturbed away from the
//! zero-initialized object values so that every weight matters; burn's key names and `[in, out]`
//! linear layout) and `DIR/action_parity.safetensors` (inputs and this head's velocity, loss and
//! sampled chunk). `cargo xtask bench vs-torch` runs both.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Distribution, Int, Tensor};
use oflow_action_expert::{ActionHead, ActionHeadConfig, ObjectTokens};
use oflow_nn::bench::{Perturb, median_time, named, write_f32_safetensors};

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct BenchFile {
    head: ActionHeadConfig,
    inputs: Inputs,
}

#[derive(Clone, Copy, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Inputs {
    /// Samples per training step.
    batch: usize,
    /// VL tokens per sample (the stand-in: image tokens + words).
    vl_tokens: usize,
    /// Object prototypes per sample (frames × prototypes per frame); 0 without the branch.
    object_tokens: usize,
}

struct Args {
    config: PathBuf,
    reps: usize,
    export: Option<PathBuf>,
}

fn parse_args() -> Result<Args, String> {
    let mut args = std::env::args().skip(1);
    let (mut config, mut json, mut reps, mut export) = (None, false, 5, None);
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--bench" => {}
            "--json" => json = true,
            "--config" => config = Some(PathBuf::from(args.next().ok_or("--config needs a file")?)),
            "--export" => {
                export = Some(PathBuf::from(args.next().ok_or("--export needs a folder")?))
            }
            "--reps" => {
                let v = args.next().ok_or("--reps needs a value")?;
                reps = match v.parse::<usize>() {
                    Ok(n) if n > 0 => n,
                    _ => return Err(format!("--reps {v}: expected a positive integer")),
                };
            }
            other => return Err(format!("unknown argument '{other}'")),
        }
    }
    match (config, json) {
        (Some(config), true) => Ok(Args {
            config,
            reps,
            export,
        }),
        _ => Err("usage: --config FILE --json [--reps N] [--export DIR]".into()),
    }
}

/// The prototypes of `object_tokens` tokens: frame-major, each frame's levels 1, 2, 4, 8, …
/// prototypes (the hierarchical factorizer's order).
fn object_indices(config: &ActionHeadConfig, n: usize) -> Result<(Vec<usize>, Vec<usize>), String> {
    let Some(branch) = &config.objects else {
        return if n == 0 {
            Ok((Vec::new(), Vec::new()))
        } else {
            Err(format!(
                "[inputs] object_tokens = {n}, but [head] has no objects branch"
            ))
        };
    };
    let per_frame: usize = (0..branch.levels).map(|l| 1usize << l).sum();
    if n != branch.frames * per_frame {
        return Err(format!(
            "[inputs] object_tokens = {n}: expected frames × prototypes per frame = {} × {per_frame}",
            branch.frames
        ));
    }
    let level_of = |j: usize| {
        (0..branch.levels)
            .find(|l| j < (2usize << l) - 1)
            .unwrap_or(0)
    };
    Ok((
        (0..n).map(|i| i / per_frame).collect(),
        (0..n).map(|i| level_of(i % per_frame)).collect(),
    ))
}

/// One set of random inputs for `b` samples.
struct Batch {
    vl: Tensor<3>,
    state: Tensor<3>,
    actions: Tensor<3>,
    noise: Tensor<3>,
    objects: Option<Tensor<3>>,
    t: Vec<f32>,
}

fn batch(config: &ActionHeadConfig, inputs: &Inputs, b: usize, device: &Device) -> Batch {
    let normal =
        |dims: [usize; 3]| Tensor::<3>::random(dims, Distribution::Normal(0.0, 1.0), device);
    Batch {
        vl: normal([b, inputs.vl_tokens, config.backbone_embedding_dim]),
        state: normal([b, 1, config.max_state_dim]),
        actions: normal([b, config.action_horizon, config.action_dim]),
        noise: normal([b, config.action_horizon, config.action_dim]),
        objects: config
            .objects
            .as_ref()
            .map(|o| normal([b, inputs.object_tokens, o.latent_dim])),
        t: (0..b)
            .map(|i| (0.1 + 0.8 * i as f32 / b.max(2) as f32).min(0.999))
            .collect(),
    }
}

fn conditioned(
    head: &ActionHead,
    x: &Batch,
    indices: &(Vec<usize>, Vec<usize>),
) -> oflow_action_expert::Conditioning {
    let b = x.vl.dims()[0];
    let device = x.vl.device();
    head.condition(
        x.vl.clone(),
        None,
        x.state.clone(),
        Tensor::<1, Int>::zeros([b], &device),
        x.objects.clone().map(|tokens| ObjectTokens {
            tokens,
            frames: indices.0.clone(),
            levels: indices.1.clone(),
        }),
    )
    .expect("bench inputs fit the head")
}

fn export(config: &ActionHeadConfig, inputs: &Inputs, dir: &Path) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let device = Device::flex();
    let head = config
        .init(0, &device)
        .map_err(|e| e.to_string())?
        .map(&mut Perturb(0.05));
    let weights = oflow_nn::store::to_safetensors(&head, &Default::default(), &[])?;
    let path = dir.join("action_expert.safetensors");
    std::fs::write(&path, weights).map_err(|e| format!("{}: {e}", path.display()))?;
    let indices = object_indices(config, inputs.object_tokens)?;
    let x = batch(config, inputs, 2, &device);
    let cond = conditioned(&head, &x, &indices);
    let buckets: Vec<i64> = x.t.iter().map(|t| head.bucket(*t)).collect();
    let times = Tensor::<3>::from_data(
        burn::tensor::TensorData::new(x.t.clone(), [2, 1, 1]),
        &device,
    );
    let noisy = x.noise.clone() + (x.actions.clone() - x.noise.clone()) * times;
    let velocity = head
        .velocity(noisy, &buckets, &cond)
        .map_err(|e| e.to_string())?;
    let mask = Tensor::<3>::ones(x.actions.dims(), &device);
    let loss = head
        .loss(x.actions.clone(), mask, x.noise.clone(), &x.t, &cond)
        .map_err(|e| e.to_string())?;
    let sampled = head
        .sample(x.noise.clone(), &cond)
        .map_err(|e| e.to_string())?;
    let mut tensors = vec![
        named("vl", x.vl.clone()),
        named("state", x.state.clone()),
        named("actions", x.actions.clone()),
        named("noise", x.noise.clone()),
        ("t".to_string(), vec![2], x.t.clone()),
    ];
    if let Some(objects) = &x.objects {
        let as_f32 = |v: &[usize]| v.iter().map(|i| *i as f32).collect::<Vec<_>>();
        tensors.extend([
            named("objects", objects.clone()),
            (
                "object_frames".to_string(),
                vec![indices.0.len()],
                as_f32(&indices.0),
            ),
            (
                "object_levels".to_string(),
                vec![indices.1.len()],
                as_f32(&indices.1),
            ),
        ]);
    }
    tensors.extend([
        named("velocity", velocity),
        named("loss", loss),
        named("sampled", sampled),
    ]);
    write_f32_safetensors(&dir.join("action_parity.safetensors"), &tensors)
}

fn bench(args: &Args) -> Result<(), String> {
    let where_ = args.config.display();
    let text = std::fs::read_to_string(&args.config).map_err(|e| format!("{where_}: {e}"))?;
    let file: BenchFile = toml::from_str(&text).map_err(|e| format!("{where_}: {e}"))?;
    let (config, inputs) = (file.head, file.inputs);
    config
        .validate()
        .map_err(|e| format!("{where_}: [head]: {e}"))?;
    let indices =
        object_indices(&config, inputs.object_tokens).map_err(|e| format!("{where_}: {e}"))?;
    if let Some(dir) = &args.export {
        export(&config, &inputs, dir)?;
    }
    let train_device = Device::flex().autodiff();
    let mut head = Some(config.init(0, &train_device).map_err(|e| e.to_string())?);
    // GR00T's fine-tuning optimizer (the trainer's defaults): betas (0.95, 0.999), eps 1e-8.
    let mut optim = AdamWConfig::new()
        .with_beta_1(0.95)
        .with_beta_2(0.999)
        .with_epsilon(1e-8)
        .with_weight_decay(0.0)
        .init();
    let x = batch(&config, &inputs, inputs.batch, &train_device);
    let mask = Tensor::<3>::ones(x.actions.dims(), &train_device);
    let train_step_s = median_time(args.reps, || {
        let h = head.take().expect("put back after every step");
        let cond = conditioned(&h, &x, &indices);
        let loss = h
            .loss(
                x.actions.clone(),
                mask.clone(),
                x.noise.clone(),
                &x.t,
                &cond,
            )
            .expect("bench inputs fit the head");
        let grads = GradientsParams::from_grads(loss.backward(), &h);
        head = Some(optim.step(1e-4, h, grads));
    });
    let device = Device::flex();
    let head = config.init(0, &device).map_err(|e| e.to_string())?;
    let one = batch(&config, &inputs, 1, &device);
    let sample_s = median_time(args.reps, || {
        let cond = conditioned(&head, &one, &indices);
        let out = head
            .sample(one.noise.clone(), &cond)
            .expect("bench inputs fit the head");
        let _: f32 = out.sum().into_scalar();
    });
    println!(
        "{}",
        serde_json::json!({
            "config": args.config.display().to_string(),
            "batch": inputs.batch,
            "vl_tokens": inputs.vl_tokens,
            "object_tokens": inputs.object_tokens,
            "sample_steps": config.num_inference_timesteps,
            "reps": args.reps,
            "train_step_s": train_step_s,
            "sample_s": sample_s,
        })
    );
    Ok(())
}

fn main() {
    let result = parse_args().and_then(|args| bench(&args));
    if let Err(e) = result {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
