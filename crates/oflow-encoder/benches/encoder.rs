//! DINOv2 forward throughput at 224×224 on the CPU backend (`flex`), with the real ViT-S/14
//! and ViT-B/14 shapes (4 registers) and random weights, next to the machine's measured f32
//! matmul rate. Run with `cargo xtask bench encoder` (release build).

use std::time::Instant;

use burn::tensor::{Device, Distribution, Tensor};
use oflow_encoder::Dinov2Config;

/// Multiply-adds ×2 of one forward pass with `t` tokens and `n` patches.
fn flops(c: &Dinov2Config, n: usize) -> f64 {
    let (d, l) = (c.hidden_size as f64, c.num_hidden_layers as f64);
    let t = (1 + c.num_register_tokens + n) as f64;
    let m = c.ffn_width() as f64;
    let per_layer = 4.0 * t * d * d + 2.0 * t * d * m + 2.0 * t * t * d;
    let patch = n as f64 * (3 * c.patch_size * c.patch_size) as f64 * d;
    2.0 * (l * per_layer + patch)
}

fn main() {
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
