//! Per-chunk latency of a whole policy, stage by stage (encoder, foresight rollout,
//! factorization, VL stand-in with `vlln` and the VL self-attention, action expert), at the
//! demo's size (batch 1 and the evaluation's batch of 50) and at the paper's size (DINOv2-B at
//! 224 px, the 12-layer foresight DiT on 16×16×768 latents with M = 4 frames and T = 4 steps,
//! K = 1, 2, 4, 8, GR00T-N1.5's 1.07 B-parameter head with the object branch). Weights are
//! random: latency does not depend on them. Prints a Markdown table for docs/BENCHMARKS.md.

use std::time::Instant;

use burn::tensor::Device;
use oflow_action_expert::ActionHeadConfig;
use oflow_encoder::{
    Dinov2Config, EncoderIdentity, EncoderSpec, ImageEncoder, PixelPatchConfig, PreprocessConfig,
    RgbRef,
};
use oflow_factorization::FactorizerConfig;
use oflow_foresight::{ForesightConfig, RolloutConfig};
use oflow_policy::checkpoint::PolicyWeights;
use oflow_policy::{
    ForesightSpec, Latency, MinMax, Normalization, Policy, PolicyInput, PolicySpec, Variant,
};
use oflow_vl::StandInConfig;

struct Size {
    name: &'static str,
    head: ActionHeadConfig,
    foresight: ForesightConfig,
    encoder: ImageEncoder,
    image: u32,
    vl_pool: usize,
    batches: &'static [usize],
    reps: usize,
}

fn spec(size: &Size) -> PolicySpec {
    let c = size.foresight.latent_dim;
    let mut spec = PolicySpec {
        variant: Variant::Oflow,
        head: size.head.clone(),
        factorizer: FactorizerConfig::default(),
        patch_pool: 1,
        vl: StandInConfig {
            width: size.head.backbone_embedding_dim,
            encoder_dim: c,
            pool: size.vl_pool,
            ..Default::default()
        },
        encoder: EncoderSpec::PixelPatch(PixelPatchConfig::default()),
        grid: size.foresight.grid,
        foresight: Some(ForesightSpec {
            model: size.foresight.clone(),
            rollout: RolloutConfig {
                frames: 4,
                steps: 4,
                kv_cache: true,
            },
            mean: vec![0.0; c],
            std: vec![1.0; c],
            history: 1,
            history_stride: 0,
        }),
        state_dim: 6,
        state_indices: None,
        action_dim: 3,
        embodiment: 0,
        observation: Default::default(),
        object_place_dim: 0,
        backbone: None,
    };
    spec.head.objects = spec.object_branch();
    spec
}

fn main() {
    let device = Device::flex();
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
        },
    ];
    println!(
        "| size | batch | encode ms | foresight ms | factorize ms | VL ms | action expert ms | total ms | factorize share of foresight |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for size in sizes {
        let spec = spec(&size);
        let built = Instant::now();
        let weights = PolicyWeights::init(&spec, 0, &device).unwrap();
        let normalization = Normalization {
            kind: "min_max".into(),
            state: MinMax::from_rows(&[0.0; 6], 6),
            action: MinMax {
                min: vec![-1.0; 3],
                max: vec![1.0; 3],
            },
        };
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
            for r in 0..size.reps {
                sum.add(&policy.infer(&inputs, r as u64).unwrap().latency);
            }
            let n = size.reps as f64;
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
}
