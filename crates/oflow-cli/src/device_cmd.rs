//! `oflow device check`: confirm a backend is compiled in and computes correctly.

use std::time::Instant;

use anyhow::{Result, bail};
use burn::tensor::{Distribution, Tensor};
use clap::Args;
use oflow_core::DeviceSpec;
use serde_json::json;

#[derive(Args)]
pub struct CheckArgs {
    /// flex, ndarray, wgpu, wgpu-cpu, vulkan or cuda:N.
    #[arg(long, default_value = "flex")]
    device: String,
    /// Side of the square matmul used for the throughput figure.
    #[arg(long, default_value_t = 512)]
    size: usize,
    /// Print JSON to stdout.
    #[arg(long)]
    json: bool,
}

pub fn check(args: CheckArgs) -> Result<()> {
    let spec: DeviceSpec = args.device.parse()?;
    let device = spec.to_device()?;
    // Correctness first: a product with a known sum.
    let a = Tensor::<2>::from_floats([[1.0, 2.0], [3.0, 4.0]], &device);
    let sum: f32 = a.clone().matmul(a).sum().into_scalar();
    if sum != 54.0 {
        bail!("device {spec}: [[1,2],[3,4]]² sums to {sum}, expected 54");
    }
    let n = args.size;
    let x = Tensor::<2>::random([n, n], Distribution::Normal(0.0, 1.0), &device);
    let y = Tensor::<2>::random([n, n], Distribution::Normal(0.0, 1.0), &device);
    // Warm-up (kernel compilation on GPU backends), then a timed run.
    let _: f32 = x.clone().matmul(y.clone()).sum().into_scalar();
    let start = Instant::now();
    let reps = 5;
    for _ in 0..reps {
        let _: f32 = x.clone().matmul(y.clone()).sum().into_scalar();
    }
    let secs = start.elapsed().as_secs_f64() / reps as f64;
    let gflops = 2.0 * (n as f64).powi(3) / secs / 1e9;
    if args.json {
        println!(
            "{}",
            json!({"device": spec.to_string(), "matmul_size": n, "gflops": gflops})
        );
    } else {
        eprintln!(
            "device {spec}: ok; {n}x{n} f32 matmul {:.2} ms ({gflops:.1} GFLOP/s)",
            secs * 1e3
        );
    }
    Ok(())
}
