//! DINOv2 forward throughput at 224×224 on the CPU backend (`flex`), with the real ViT-S/14
//! and ViT-B/14 shapes (4 registers) and random weights, next to the machine's measured f32
//! matmul rate. Run with `cargo xtask bench encoder` (release build).
//!
//! `--json --export DIR [--reps N]` instead times one model for `cargo xtask bench vs-torch`:
//! it writes a ViT-B/14 with 4 registers (random weights) as a Hugging Face folder
//! (`DIR/dinov2-base/`, what transformers' `AutoModel.from_pretrained` reads) and
//! `DIR/dinov2_parity.safetensors` (one 224 × 224 input and this model's `last_hidden_state`),
//! then prints one JSON line: `forward_s` (the median of N batch-1 forwards after a warm-up) and
//! `matmul_gflops` (the median rate of N f32 1024³ products).

use std::path::PathBuf;
use std::time::Instant;

use burn::tensor::{Device, Distribution, Tensor};
use oflow_encoder::Dinov2Config;
use oflow_nn::bench::{median_time, named, write_f32_safetensors};

/// Multiply-adds ×2 of one forward pass with `t` tokens and `n` patches.
fn flops(c: &Dinov2Config, n: usize) -> f64 {
    let (d, l) = (c.hidden_size as f64, c.num_hidden_layers as f64);
    let t = (1 + c.num_register_tokens + n) as f64;
    let m = c.ffn_width() as f64;
    let per_layer = 4.0 * t * d * d + 2.0 * t * d * m + 2.0 * t * t * d;
    let patch = n as f64 * (3 * c.patch_size * c.patch_size) as f64 * d;
    2.0 * (l * per_layer + patch)
}

fn base_config() -> Dinov2Config {
    Dinov2Config::from_hf_json(
        r#"{"model_type": "dinov2_with_registers", "hidden_size": 768, "num_hidden_layers": 12,
            "num_attention_heads": 12, "mlp_ratio": 4, "image_size": 518, "patch_size": 14,
            "num_register_tokens": 4}"#,
    )
    .expect("a valid config")
}

/// `--json --export DIR [--reps N]` (see the crate docs above).
fn export_and_time(dir: &std::path::Path, reps: usize) -> Result<(), String> {
    let device = Device::flex();
    let config = base_config();
    let model = config.init(&device);
    let folder = dir.join("dinov2-base");
    oflow_encoder::save_hf_dir(&folder, &config, &model).map_err(|e| e.to_string())?;
    let x = Tensor::<4>::random([1, 3, 224, 224], Distribution::Normal(0.0, 1.0), &device);
    let out = model.forward(x.clone()).map_err(|e| e.to_string())?;
    let tensors = [
        named("pixel_values", x.clone()),
        named("last_hidden_state", out),
    ];
    write_f32_safetensors(&dir.join("dinov2_parity.safetensors"), &tensors)?;
    let forward_s = median_time(reps, || {
        let _: f32 = model.forward(x.clone()).unwrap().sum().into_scalar();
    });
    let n = 1024;
    let a = Tensor::<2>::random([n, n], Distribution::Normal(0.0, 1.0), &device);
    let b = Tensor::<2>::random([n, n], Distribution::Normal(0.0, 1.0), &device);
    let matmul_s = median_time(reps, || {
        let _: f32 = a.clone().matmul(b.clone()).sum().into_scalar();
    });
    println!(
        "{}",
        serde_json::json!({
            "model": "dinov2-with-registers ViT-B/14, 224 x 224, batch 1",
            "reps": reps,
            "forward_s": forward_s,
            "matmul_gflops": 2.0 * (n as f64).powi(3) / matmul_s / 1e9,
        })
    );
    Ok(())
}

/// `Some((DIR, N))` for `--json --export DIR [--reps N]`; `None` without arguments.
fn parse_args() -> Result<Option<(PathBuf, usize)>, String> {
    let mut args = std::env::args().skip(1);
    let (mut json, mut export, mut reps) = (false, None, 5);
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--bench" => {}
            "--json" => json = true,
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
    match (json, export) {
        (false, None) => Ok(None),
        (true, Some(dir)) => Ok(Some((dir, reps))),
        _ => Err("usage: --json --export DIR [--reps N] (or no arguments for the tables)".into()),
    }
}

fn main() {
    match parse_args() {
        Ok(None) => {}
        Ok(Some((dir, reps))) => {
            if let Err(e) = export_and_time(&dir, reps) {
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
    // Matmul reference: the best of a few square sizes.
    let mut best = 0.0f64;
    for n in [512usize, 1024, 2048] {
        let a = Tensor::<2>::random([n, n], Distribution::Normal(0.0, 1.0), &device);
        let b = Tensor::<2>::random([n, n], Distribution::Normal(0.0, 1.0), &device);
        let _: f32 = a.clone().matmul(b.clone()).sum().into_scalar();
        let reps = if n >= 2048 { 2 } else { 5 };
        let start = Instant::now();
        for _ in 0..reps {
            let _: f32 = a.clone().matmul(b.clone()).sum().into_scalar();
        }
        let g = 2.0 * (n as f64).powi(3) * reps as f64 / start.elapsed().as_secs_f64() / 1e9;
        println!("matmul {n}x{n} f32: {g:.1} GFLOP/s");
        best = best.max(g);
    }
    println!();
    println!(
        "| model | batch | images/s | GFLOP per image | achieved GFLOP/s | % of matmul peak |"
    );
    println!("|---|---|---|---|---|---|");
    for (name, d, heads) in [("ViT-S/14", 384usize, 6usize), ("ViT-B/14", 768, 12)] {
        let config = Dinov2Config::from_hf_json(&format!(
            r#"{{"model_type": "dinov2_with_registers", "hidden_size": {d}, "num_hidden_layers": 12,
                "num_attention_heads": {heads}, "mlp_ratio": 4, "image_size": 518, "patch_size": 14,
                "num_register_tokens": 4}}"#
        ))
        .unwrap();
        let model = config.init(&device);
        let batch = 4;
        let x = Tensor::<4>::random(
            [batch, 3, 224, 224],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let _: f32 = model.forward(x.clone()).unwrap().sum().into_scalar();
        let reps = 3;
        let start = Instant::now();
        for _ in 0..reps {
            let _: f32 = model.forward(x.clone()).unwrap().sum().into_scalar();
        }
        let secs = start.elapsed().as_secs_f64() / reps as f64;
        let per_image = flops(&config, 256) / 1e9;
        let achieved = per_image * batch as f64 / secs;
        println!(
            "| {name} | {batch} | {:.2} | {per_image:.1} | {achieved:.1} | {:.0} % |",
            batch as f64 / secs,
            100.0 * achieved / best
        );
    }
}
