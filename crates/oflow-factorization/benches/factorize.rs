//! Factorization cost on the CPU backend (`flex`): hierarchical K-means (K = 1, 2, 4, 8,
//! 8 Lloyd iterations, no tolerance stop) over a batch of 64 frames of L = 256 patches of
//! width d = 768 (DINOv2-B at 224²), as time per frame per level and in total, and the share
//! of an OFlow policy step it costs next to the paper-size 4-frame foresight rollout measured
//! by `cargo xtask bench foresight` (M = 4 frames to factorize per step). Run with
//! `cargo xtask bench factorization` (release build).

use std::time::Instant;

use burn::tensor::{Device, Distribution, Tensor};
use oflow_factorization::{FactorizerConfig, KMeansConfig};

/// Paper-size cached rollout latency on the same 2-core machine (docs/BENCHMARKS.md,
/// `cargo xtask bench foresight`), seconds per 4-frame prediction.
const PAPER_ROLLOUT_S: f64 = 20.2;

fn main() {
    let device = Device::flex();
    let (b, l, d) = (64usize, 256usize, 768usize);
    // Blob-structured features so Lloyd's iterations do real work (8 centers + noise).
    let centers = Tensor::<3>::random([b, 8, d], Distribution::Normal(0.0, 3.0), &device);
    let which = Tensor::<3>::random([b, l, 1], Distribution::Uniform(0.0, 8.0), &device)
        .int()
        .clamp(0, 7)
        .expand([b, l, d]);
    let features = centers.gather(1, which)
        + Tensor::<3>::random([b, l, d], Distribution::Normal(0.0, 1.0), &device);
    let reps = 3;
    println!("| K | ms per frame (B = {b}) |");
    println!("|---|---|");
    let mut total = 0.0;
    for k in [1usize, 2, 4, 8] {
        let kmeans = KMeansConfig::new(k).init().unwrap();
        kmeans.forward(features.clone()).unwrap(); // warm-up
        let start = Instant::now();
        for _ in 0..reps {
            let out = kmeans.forward(features.clone()).unwrap();
            out.inertia.into_data();
        }
        let per_frame = start.elapsed().as_secs_f64() / (reps * b) as f64;
        total += per_frame;
        println!("| {k} | {:.2} |", per_frame * 1e3);
    }
    let factorizer = FactorizerConfig::default().init().unwrap();
    factorizer.forward(features.clone()).unwrap();
    let start = Instant::now();
    for _ in 0..reps {
        factorizer
            .forward(features.clone())
            .unwrap()
            .prototypes
            .into_data();
    }
    let hierarchy = start.elapsed().as_secs_f64() / (reps * b) as f64;
    println!("| 1+2+4+8 (Factorizer) | {:.2} |", hierarchy * 1e3);
    println!();
    println!(
        "sum of levels {:.2} ms/frame; a policy step factorizes M = 4 frames: {:.1} ms, {:.3} % of the {PAPER_ROLLOUT_S} s paper-size foresight rollout",
        total * 1e3,
        4.0 * hierarchy * 1e3,
        100.0 * 4.0 * hierarchy / PAPER_ROLLOUT_S
    );
}
