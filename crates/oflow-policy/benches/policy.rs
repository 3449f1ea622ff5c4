//! Per-chunk latency of a whole policy, stage by stage (encoder, foresight rollout,
//! factorization, VL stand-in with `vlln` and the VL self-attention, action expert), at the
//! demo's size (batch 1 and the evaluation's batch of 50) and at the paper's size (DINOv2-B at
//! 224 px, the 12-layer foresight DiT on 16×16×768 latents with M = 4 frames and T = 4 steps,
//! K = 1, 2, 4, 8, GR00T-N1.5's 1.07 B-parameter head with the object branch). Weights are
//! random: latency does not depend on them. Prints a Markdown table for docs/BENCHMARKS.md.
//!
//! `-- --device SPEC` runs on another backend (`wgpu`, `vulkan`, `cuda:0`, … in a build with
//! its feature: `cargo xtask bench gpu`), `--size demo|paper` keeps one size, `--reps N` sets
//! the timed calls after one warm-up (a policy row is their mean, a step their median), and
//! `--stage1` adds a stage-I training step of the size's foresight DiT (Diffusion-Forcing
//! loss, backward, AdamW; the paper's at batch 1 × 2 frames). Every stage ends by reading a
//! value back (the policy's own stage boundaries) and every step syncs the device, so GPU
//! times are of work done, not of work queued.

use std::time::Instant;

use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Distribution, Tensor};
use oflow_action_expert::ActionHeadConfig;
use oflow_core::DeviceSpec;
use oflow_encoder::{
    Dinov2Config, EncoderIdentity, EncoderSpec, ImageEncoder, PixelPatchConfig, PreprocessConfig,
    RgbRef,
};
use oflow_foresight::{DiffusionForcing, ForesightConfig, RolloutConfig};
use oflow_nn::bench::median_time;
use oflow_policy::checkpoint::PolicyWeights;
use oflow_policy::{Latency, Normalization, Policy, PolicyInput, PolicySpec};

struct Size {
    name: &'static str,
    head: ActionHeadConfig,
    foresight: ForesightConfig,
    encoder: ImageEncoder,
    image: u32,
    vl_pool: usize,
    batches: &'static [usize],
    reps: usize,
    /// The stage-I training tube of `--stage1`: batch × frames.
    tube: [usize; 2],
}

/// The command line after `--`: which device, sizes and rows.
struct Args {
    device: DeviceSpec,
    size: Option<String>,
    reps: Option<usize>,
    stage1: bool,
}

fn parse_args() -> Result<Args, String> {
    let mut args = std::env::args().skip(1);
    let mut parsed = Args {
        device: DeviceSpec::Flex,
        size: None,
        reps: None,
        stage1: false,
    };
    while let Some(arg) = args.next() {
        match arg.as_str() {
            // cargo bench passes --bench to harness-less targets.
            "--bench" => {}
            "--device" => {
                let v = args
                    .next()
                    .ok_or("--device needs a value (flex, wgpu, cuda:0, …)")?;
                parsed.device = v.parse().map_err(|e| format!("--device {v}: {e}"))?;
            }
            "--size" => match args.next().as_deref() {
                Some(v @ ("demo" | "paper")) => parsed.size = Some(v.to_string()),
                other => return Err(format!("--size {other:?}: expected demo or paper")),
            },
            "--reps" => {
                let v = args.next().ok_or("--reps needs a value")?;
                parsed.reps = match v.parse::<usize>() {
                    Ok(n) if n > 0 => Some(n),
                    _ => return Err(format!("--reps {v}: expected a positive integer")),
                };
            }
            "--stage1" => parsed.stage1 = true,
            other => {
                return Err(format!(
                    "unknown argument '{other}' (expected --device SPEC, --size demo|paper, --reps N, --stage1)"
                ));
            }
        }
    }
    Ok(parsed)
}

/// The median time of one stage-I training step of `config` on a random `tube` ([B, F]
/// frames), synchronized with the device after every step.
fn stage1_step_s(config: &ForesightConfig, tube: [usize; 2], reps: usize, device: &Device) -> f64 {
    let train_device = device.clone().autodiff();
    let mut model = Some(config.init(&train_device).unwrap());
    let mut optim = AdamWConfig::new().with_weight_decay(0.0).init();
    let latents = Tensor::<4>::random(
        [
            tube[0],
            tube[1],
            config.tokens_per_frame(),
            config.latent_dim,
        ],
        Distribution::Normal(0.0, 1.0),
        &train_device,
    );
    let objective = DiffusionForcing::default();
    let mut step = 0u64;
    median_time(reps, || {
        let m = model.take().expect("put back after every step");
        let (loss, _) = objective.loss(&m, latents.clone(), 0, step).unwrap();
        let grads = GradientsParams::from_grads(loss.backward(), &m);
        model = Some(optim.step(1e-4, m, grads));
        train_device.sync().expect("the device ran the step");
        step += 1;
    })
}

fn spec(size: &Size) -> PolicySpec {
    PolicySpec::random_oflow(
        size.head.clone(),
        size.foresight.clone(),
        RolloutConfig {
            frames: 4,
            steps: 4,
            kv_cache: true,
        },
        EncoderSpec::PixelPatch(PixelPatchConfig::default()),
        size.vl_pool,
    )
}

fn main() {
    let args = match parse_args() {
        Ok(args) => args,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let device = match args.device.to_device() {
        Ok(device) => device,
        Err(e) => {
            eprintln!("error: --device {}: {e}", args.device);
            std::process::exit(2);
        }
    };
    let demo_encoder = ImageEncoder::from_spec(
        &EncoderSpec::PixelPatch(PixelPatchConfig {
            patch: 14,
            dim: 16,
            seed: 0,
            position_dim: 8,
            position_scale: 1.0,
            cells: 0,
        }),
        &device,
    )
    .unwrap();
    let vit_b = Dinov2Config::from_hf_json(
        r#"{"model_type": "dinov2_with_registers", "hidden_size": 768, "num_hidden_layers": 12,
            "num_attention_heads": 12, "mlp_ratio": 4, "image_size": 518, "patch_size": 14,
            "num_register_tokens": 4}"#,
    )
    .unwrap();
    let paper_encoder = ImageEncoder::Dinov2 {
        model: Box::new(vit_b.init(&device)),
        config: vit_b,
        preprocess: PreprocessConfig::default(),
        identity: EncoderIdentity {
            kind: "dinov2".into(),
            label: "random ViT-B/14 with registers (benchmark)".into(),
            config: String::new(),
            weights_sha256: None,
            preprocess: String::new(),
        },
    };
    let sizes = vec![
        Size {
            name: "demo",
            head: ActionHeadConfig {
                hidden_size: 128,
                input_embedding_dim: 128,
                backbone_embedding_dim: 128,
                max_num_embodiments: 1,
                num_target_vision_tokens: 8,
                max_seq_len: 32,
                dit_layers: 4,
                dit_heads: 4,
                dit_head_dim: 32,
                vl_layers: 1,
                vl_heads: 4,
                vl_head_dim: 32,
                ..ActionHeadConfig::gr00t_n15()
            },
            foresight: ForesightConfig {
                latent_dim: 24,
                grid: [8, 8],
                hidden: 128,
                layers: 2,
                heads: 2,
                mlp_ratio: 2.0,
                rope_axes: [16, 24, 24],
                rope_theta: 100.0,
                freq_dim: 64,
                eps: 1e-6,
            },
            encoder: demo_encoder,
            image: 112,
            vl_pool: 4,
            batches: &[1, 50],
            reps: 5,
            tube: [8, 10],
        },
        Size {
            name: "paper",
            head: ActionHeadConfig::gr00t_n15(),
            foresight: ForesightConfig::paper(),
            encoder: paper_encoder,
            image: 224,
            vl_pool: 4,
            batches: &[1],
            reps: 2,
            tube: [1, 2],
        },
    ];
    let sizes: Vec<Size> = sizes
        .into_iter()
        .filter(|s| args.size.as_deref().is_none_or(|name| name == s.name))
        .collect();
    let mut stage1_rows = Vec::new();
    println!("device: {}\n", args.device);
    println!(
        "| size | batch | encode ms | foresight ms | factorize ms | VL ms | action expert ms | total ms | factorize share of foresight |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for size in sizes {
        let reps = args.reps.unwrap_or(size.reps);
        if args.stage1 {
            stage1_rows.push((
                size.name,
                size.tube,
                stage1_step_s(&size.foresight, size.tube, reps, &device),
            ));
        }
        let spec = spec(&size);
        let built = Instant::now();
        let weights = PolicyWeights::init(&spec, 0, &device).unwrap();
        let normalization = Normalization::unit(6, 3);
        let policy =
            Policy::from_parts(spec, normalization, weights, size.encoder, &device).unwrap();
        eprintln!(
            "{}: built in {:.1} s",
            size.name,
            built.elapsed().as_secs_f64()
        );
        let side = size.image as usize;
        let pixels: Vec<u8> = (0..side * side * 3).map(|i| (i * 7 % 251) as u8).collect();
        let state = [0.1f32; 6];
        for &b in size.batches {
            let input = PolicyInput {
                image: RgbRef {
                    width: size.image,
                    height: size.image,
                    data: &pixels,
                },
                state: &state,
                instruction: "pick up the red block",
                history: &[],
            };
            let inputs = vec![input; b];
            policy.infer(&inputs, 0).unwrap(); // warm-up
            let mut sum = Latency::default();
            for r in 0..reps {
                sum.add(&policy.infer(&inputs, r as u64).unwrap().latency);
            }
            let n = reps as f64;
            println!(
                "| {} | {b} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} % |",
                size.name,
                sum.encode_ms / n,
                sum.foresight_ms / n,
                sum.factorize_ms / n,
                sum.vl_ms / n,
                sum.action_ms / n,
                sum.total_ms / n,
                100.0 * sum.factorize_ms / sum.foresight_ms
            );
        }
    }
    if !stage1_rows.is_empty() {
        println!("\n| size | stage-I training step, tube (B × F) | median s |");
        println!("|---|---|---|");
        for (name, [b, f], secs) in stage1_rows {
            println!("| {name} | {b} × {f} | {secs:.3} |");
        }
    }
}
