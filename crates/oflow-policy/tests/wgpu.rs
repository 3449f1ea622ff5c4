//! A whole `oflow` policy on wgpu's CPU adapter (Mesa lavapipe): every stage's GPU code path
//! runs (pixel-patch encoder, KV-cached foresight rollout, hierarchical K-means, VL stand-in,
//! action expert with the object branch), and the rollout gives the CPU backend's latents.
//! Built only with `--features wgpu`; `cargo xtask test --wgpu` runs it.
#![cfg(feature = "wgpu")]

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use oflow_action_expert::ActionHeadConfig;
use oflow_encoder::{EncoderSpec, ImageEncoder, PixelPatchConfig, RgbRef};
use oflow_foresight::{ForesightConfig, RolloutConfig};
use oflow_nn::bench::Perturb;
use oflow_nn::noise::{Stream, rng_for};
use oflow_policy::checkpoint::PolicyWeights;
use oflow_policy::{Normalization, Policy, PolicyInput, PolicySpec};

fn spec() -> PolicySpec {
    // 24 features: 16 of the random projection, 8 of each patch's place.
    let encoder = PixelPatchConfig {
        dim: 16,
        position_dim: 8,
        ..Default::default()
    };
    let foresight = ForesightConfig {
        latent_dim: 24,
        grid: [4, 4],
        hidden: 64,
        layers: 2,
        heads: 2,
        mlp_ratio: 2.0,
        rope_axes: [8, 12, 12],
        rope_theta: 100.0,
        freq_dim: 32,
        eps: 1e-6,
    };
    let head = ActionHeadConfig {
        hidden_size: 64,
        input_embedding_dim: 64,
        backbone_embedding_dim: 64,
        max_num_embodiments: 1,
        num_target_vision_tokens: 4,
        max_seq_len: 32,
        dit_layers: 2,
        dit_heads: 2,
        dit_head_dim: 32,
        vl_layers: 1,
        vl_heads: 2,
        vl_head_dim: 32,
        ..ActionHeadConfig::gr00t_n15()
    };
    PolicySpec::random_oflow(
        head,
        foresight,
        RolloutConfig {
            frames: 2,
            steps: 2,
            kv_cache: true,
        },
        EncoderSpec::PixelPatch(encoder),
        2,
    )
}

fn policy(weights: PolicyWeights, device: &Device) -> Policy {
    let spec = spec();
    let encoder = ImageEncoder::from_spec(&spec.encoder, device).unwrap();
    let normalization = Normalization::unit(6, 3);
    let mut policy = Policy::from_parts(spec, normalization, weights, encoder, device).unwrap();
    // The flow starts from the noise's mean: the comparison is of the kernels, not of draws.
    policy.set_noise_scale(0.0).unwrap();
    policy
}

/// Two observations of different images.
fn images() -> Vec<Vec<u8>> {
    (0..2)
        .map(|j| {
            (0..SIDE * SIDE * 3)
                .map(|i| ((i * 7 + j * 31) % 251) as u8)
                .collect()
        })
        .collect()
}

const SIDE: usize = 56;

/// Weights perturbed away from the zero-initialized layers (the object branch's values,
/// adaLN), so that every stage reaches the actions.
fn weights(device: &Device) -> PolicyWeights {
    PolicyWeights::init(&spec(), 0, device)
        .unwrap()
        .map(&mut Perturb(0.05))
}

#[test]
fn wgpu_cpu_runs_every_stage_of_an_oflow_policy() {
    let gpu = oflow_core::DeviceSpec::WgpuCpu.to_device().unwrap();
    let on_gpu = policy(weights(&Device::flex()).to_device(&gpu), &gpu);
    let images = images();
    let state = [0.1f32, -0.2, 0.3, 0.0, 0.5, -0.5];
    let inputs: Vec<PolicyInput<'_>> = images
        .iter()
        .map(|data| PolicyInput {
            image: RgbRef {
                width: SIDE as u32,
                height: SIDE as u32,
                data,
            },
            state: &state,
            instruction: "pick up the red block",
            history: &[],
        })
        .collect();
    // Before K-means read its bool tensors through an integer, this failed on every GPU
    // backend (wgpu stores bools as u32). The actions are not compared with the CPU's: a
    // K-means assignment is discontinuous, and a near tie flips under another summation order
    // (here 1.2e-2 apart in one build of burn, under 1e-3 in another); the rollout is compared
    // below.
    let actions = on_gpu.infer(&inputs, 3).unwrap().actions;
    assert_eq!(actions.len(), 2);
    let horizon = spec().head.action_horizon;
    for chunk in &actions {
        assert_eq!(chunk.len(), horizon * 3);
        assert!(chunk.iter().all(|v| v.is_finite()), "{chunk:?}");
    }
}

#[test]
fn wgpu_cpu_rollout_gives_the_cpu_latents() {
    let cpu = Device::flex();
    let gpu = oflow_core::DeviceSpec::WgpuCpu.to_device().unwrap();
    let spec = spec();
    let foresight = spec.foresight.as_ref().unwrap();
    let model = weights(&cpu).foresight.unwrap();
    let [rows, cols] = foresight.model.grid;
    let c = foresight.model.latent_dim;
    let values: Vec<f32> = (0..2 * rows * cols * c)
        .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
        .collect();
    let roll = |model: &oflow_foresight::Foresight, device: &Device| -> Vec<f32> {
        let history = Tensor::<4>::from_data(
            TensorData::new(values.clone(), [2, 1, rows * cols, c]),
            device,
        );
        model
            .rollout(
                history,
                &foresight.rollout,
                &mut rng_for(0, 0, Stream::Sampling),
            )
            .unwrap()
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .unwrap()
    };
    let a = roll(&model, &cpu);
    let b = roll(&model.clone().to_device(&gpu), &gpu);
    assert_eq!(a.len(), b.len());
    let scale = a.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let worst = a
        .iter()
        .zip(&b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    // f32 kernels that sum in another order: far below a thousandth of the latents' scale.
    assert!(
        worst <= 1e-3 * scale,
        "CPU and wgpu rollouts differ by up to {worst} (scale {scale})"
    );
}
