//! GR00T N1.5's backbone at its real sizes (SigLIP-so400m at 224 px, Qwen3-1.7B cut to 12
//! layers, features 2048 wide) with random weights on the CPU backend (`flex`): the time
//! of one camera frame's features (the tower on one image, then the decoder on a prompt of
//! 256 image tokens and 40 text tokens), each part apart, and the process's peak memory.
//! Run with `cargo xtask bench vl` (release build). `--reps N` sets the timed runs (default 3,
//! after one warm-up).

use std::time::Instant;

use burn::tensor::{Device, Distribution, Int, Tensor, TensorData};
use oflow_nn::bench::median_time;
use oflow_vl::EagleConfig;

/// The process's peak resident memory (`VmHWM`), in GiB.
fn peak_rss_gib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / (1024.0 * 1024.0))
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let reps = args
        .iter()
        .position(|a| a == "--reps")
        .and_then(|i| args.get(i + 1))
        .and_then(|r| r.parse().ok())
        .unwrap_or(3);
    let device = Device::flex();
    let config = EagleConfig::groot_n1_5();
    let start = Instant::now();
    let backbone = config.init(&device);
    let init_s = start.elapsed().as_secs_f64();
    let parameters = |n: usize| n as f64 / 1e9;
    use burn::module::Module;
    let counts = [
        ("SigLIP tower", backbone.vision_model.num_params()),
        ("mlp1", backbone.connector.num_params()),
        ("Qwen3, 12 layers", backbone.language_model.num_params()),
    ];

    let text_tokens = 40;
    let tokens = 256 + text_tokens;
    let image = Tensor::<4>::random([1, 3, 224, 224], Distribution::Normal(0.0, 1.0), &device);
    let mut ids: Vec<i64> = (0..text_tokens as i64).map(|i| 1000 + i).collect();
    ids.splice(8..8, std::iter::repeat_n(config.image_token_index, 256));
    let input_ids = Tensor::<2, Int>::from_data(TensorData::new(ids, [1, tokens]), &device);
    let mask = Tensor::<2, Int>::ones([1, tokens], &device);

    let tower_s = median_time(reps, || {
        let _: f32 = backbone
            .vision_model
            .forward(image.clone())
            .unwrap()
            .sum()
            .into_scalar();
    });
    let embeddings =
        Tensor::<3>::random([1, tokens, 2048], Distribution::Normal(0.0, 1.0), &device);
    let decoder_s = median_time(reps, || {
        let _: f32 = backbone
            .language_model
            .forward_embeddings(embeddings.clone(), mask.clone())
            .unwrap()
            .sum()
            .into_scalar();
    });
    let frame_s = median_time(reps, || {
        let _: f32 = backbone
            .features(image.clone(), input_ids.clone(), mask.clone())
            .unwrap()
            .sum()
            .into_scalar();
    });
    println!(
        "GR00T N1.5 backbone, random weights, f32, flex CPU backend, median of {reps} after a warm-up"
    );
    for (name, n) in counts {
        println!("  {name:<18} {:.3} B parameters", parameters(n));
    }
    println!("  init (random weights)         {init_s:8.2} s");
    println!("  SigLIP tower, one 224 image   {tower_s:8.2} s");
    println!("  Qwen3 decoder, {tokens} tokens     {decoder_s:8.2} s");
    println!("  features of one frame (all)   {frame_s:8.2} s");
    if let Some(gib) = peak_rss_gib() {
        println!("  peak resident memory          {gib:8.2} GiB");
    }
}
