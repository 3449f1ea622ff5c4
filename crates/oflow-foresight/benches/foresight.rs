//! Foresight throughput on the CPU backend (`flex`): training steps (Diffusion-Forcing loss,
//! backward and an AdamW update) in frames/s and tokens/s, and the latency of one 4-frame
//! prediction (H = 1 history frame, M = 4 frames, T = 4 Euler steps) with and without the KV
//! cache, at the smoke size and the paper size (random weights with the real shapes). Run with
//! `cargo xtask bench foresight` (release build).

use std::time::Instant;

use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Distribution, Tensor};
use oflow_foresight::{DiffusionForcing, ForesightConfig, RolloutConfig};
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

fn main() {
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
        let mut step = |model: oflow_foresight::Foresight, s: u64| {
            let (loss, _) = objective.loss(&model, tube.clone(), 0, s).unwrap();
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            optim.step(1e-4, model, grads)
        };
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
            let run = || {
                let out = model
                    .rollout(
                        history.clone(),
                        &rollout,
                        &mut rng_for(0, 0, Stream::Sampling),
                    )
                    .unwrap();
                let _: f32 = out.sum().into_scalar();
            };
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
