//! Properties the foresight model must have: zero output at init, causal across frames,
//! cached rollout equal to uncached rollout, reproducible objective, the paper's size.

use burn::module::Module;
use burn::nn::LinearConfig;
use burn::tensor::{Device, Distribution, Tensor};
use oflow_foresight::{DiffusionForcing, Foresight, ForesightConfig, RolloutConfig};
use oflow_nn::noise::{Stream, rng_for};

fn tiny() -> ForesightConfig {
    ForesightConfig {
        latent_dim: 6,
        grid: [2, 3],
        hidden: 32,
        layers: 2,
        heads: 2,
        mlp_ratio: 2.0,
        rope_axes: [4, 6, 6],
        rope_theta: 10000.0,
        freq_dim: 16,
        eps: 1e-6,
    }
}

/// Replace the zero-initialized layers by random ones, so outputs depend on the inputs.
fn trained_like(config: &ForesightConfig, device: &Device) -> Foresight {
    let mut model = config.init_seeded(11, device).unwrap();
    let d = config.hidden;
    for block in &mut model.blocks {
        block.ada_ln_modulation = LinearConfig::new(d, 6 * d).init(device);
    }
    model.final_layer.ada_ln_modulation = LinearConfig::new(d, 2 * d).init(device);
    model.final_layer.linear = LinearConfig::new(d, config.latent_dim).init(device);
    model
}

fn max_abs(a: Tensor<4>, b: Tensor<4>) -> f32 {
    (a - b).abs().max().into_scalar::<f32>()
}

#[test]
fn untrained_model_predicts_exactly_zero() {
    let device = Device::flex();
    let model = tiny().init(&device).unwrap();
    let x = Tensor::<4>::random([2, 3, 6, 6], Distribution::Normal(0.0, 1.0), &device);
    let v = model.forward(x, &[0.3, 1.0, 0.5, 0.0, 0.9, 0.2]).unwrap();
    assert_eq!(v.dims(), [2, 3, 6, 6]);
    assert_eq!(v.abs().max().into_scalar::<f32>(), 0.0);
}

#[test]
fn future_frames_cannot_influence_earlier_outputs() {
    let device = Device::flex();
    let model = trained_like(&tiny(), &device);
    let x = Tensor::<4>::random([1, 4, 6, 6], Distribution::Normal(0.0, 1.0), &device);
    let times = [1.0, 0.7, 0.4, 0.1];
    let base = model.forward(x.clone(), &times).unwrap();
    let changed = x.slice_assign(
        [0..1, 2..3, 0..6, 0..6],
        Tensor::random([1, 1, 6, 6], Distribution::Normal(0.0, 1.0), &device),
    );
    let out = model.forward(changed, &times).unwrap();
    let frames = |t: &Tensor<4>, r: std::ops::Range<usize>| t.clone().slice([0..1, r, 0..6, 0..6]);
    assert!(
        max_abs(frames(&base, 0..2), frames(&out, 0..2)) <= 1e-6,
        "past frames moved"
    );
    assert!(
        max_abs(frames(&base, 2..3), frames(&out, 2..3)) > 1e-3,
        "the changed frame must move"
    );
    assert!(
        max_abs(frames(&base, 3..4), frames(&out, 3..4)) > 1e-3,
        "later frames see it"
    );
    // Tokens within a frame attend to each other densely: changing one patch moves the others.
    let patch = base.clone();
    let y = model
        .forward(
            patch.clone().slice_assign(
                [0..1, 1..2, 0..1, 0..6],
                Tensor::ones([1, 1, 1, 6], &device) * 3.0,
            ),
            &times,
        )
        .unwrap();
    assert!(
        max_abs(
            frames(&y, 1..2).slice([0..1, 0..1, 1..6, 0..6]),
            frames(&model.forward(patch, &times).unwrap(), 1..2).slice([0..1, 0..1, 1..6, 0..6])
        ) > 1e-4
    );
}

#[test]
fn cached_rollout_equals_uncached_rollout() {
    let device = Device::flex();
    let model = trained_like(&tiny(), &device);
    let history = Tensor::<4>::random([2, 2, 6, 6], Distribution::Normal(0.0, 1.0), &device);
    let run = |kv_cache: bool| {
        let config = RolloutConfig {
            frames: 3,
            steps: 4,
            kv_cache,
        };
        model
            .rollout(
                history.clone(),
                &config,
                &mut rng_for(5, 0, Stream::Sampling),
            )
            .unwrap()
    };
    let (cached, uncached) = (run(true), run(false));
    assert_eq!(cached.dims(), [2, 3, 6, 6]);
    let err = max_abs(cached.clone(), uncached);
    assert!(err <= 1e-5, "cached vs uncached rollout differ by {err}");
    // And the prediction is not trivially the noise-free mean: different seeds differ.
    let other = model
        .rollout(
            history,
            &RolloutConfig::default(),
            &mut rng_for(6, 0, Stream::Sampling),
        )
        .unwrap();
    assert!(
        max_abs(
            cached.slice([0..2, 0..3, 0..6, 0..6]),
            other.slice([0..2, 0..3, 0..6, 0..6])
        ) > 1e-3
    );
}

#[test]
fn wrong_shapes_and_configs_are_refused_by_name() {
    let device = Device::flex();
    let model = tiny().init(&device).unwrap();
    let err = model
        .forward(Tensor::zeros([1, 2, 5, 6], &device), &[1.0, 1.0])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("[1, 2, 5, 6]") && err.contains("[B, F, 6, 6]"),
        "{err}"
    );
    let err = model
        .forward(Tensor::zeros([1, 2, 6, 6], &device), &[1.0])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("1 times") && err.contains("expected 2"),
        "{err}"
    );
    let bad = ForesightConfig {
        rope_axes: [4, 4, 4],
        ..tiny()
    };
    let err = bad.init(&device).unwrap_err().to_string();
    assert!(err.contains("rope_axes") && err.contains("16"), "{err}");
}

#[test]
fn objective_is_reproducible_and_ignores_clean_frames() {
    let device = Device::flex().autodiff();
    let model = trained_like(&tiny(), &device);
    let tube = Tensor::<4>::random([2, 5, 6, 6], Distribution::Normal(0.0, 1.0), &device);
    let objective = DiffusionForcing::default();
    let (a, draw_a) = objective.loss(&model, tube.clone(), 3, 17).unwrap();
    let (b, draw_b) = objective.loss(&model, tube.clone(), 3, 17).unwrap();
    let (c, _) = objective.loss(&model, tube.clone(), 3, 18).unwrap();
    assert_eq!(draw_a, draw_b);
    assert_eq!(a.clone().into_scalar::<f32>(), b.into_scalar::<f32>());
    assert_ne!(a.clone().into_scalar::<f32>(), c.into_scalar::<f32>());
    assert!(draw_a.times.iter().all(|t| (0.0..=1.0).contains(t)));
    // Gradients reach the input embedding through every block.
    let grads = a.backward();
    let g = model
        .x_embedder
        .weight
        .grad(&grads)
        .expect("x_embedder gets a gradient");
    assert!(g.abs().max().into_scalar::<f32>() > 0.0);
    // Zero-initialized biases are parameters too (a bias outside the graph never trains).
    for bias in [
        &model.blocks[0].attn.qkv.bias,
        &model.blocks[1].mlp.fc2.bias,
        &model.x_embedder.bias,
    ] {
        assert!(
            bias.as_ref().unwrap().grad(&grads).is_some(),
            "a bias gets no gradient"
        );
    }
    // All frames clean: nothing to learn, loss exactly zero.
    let all_clean = DiffusionForcing {
        clean_prob: 1.0,
        ..objective
    };
    let (z, draw) = all_clean.loss(&model, tube.clone(), 3, 17).unwrap();
    assert_eq!((draw.noised_frames, z.into_scalar::<f32>()), (0, 0.0));
    // A clean history frame: frame 0 of every tube is context only, the later frames keep
    // exactly the times they drew without it.
    let with_history = DiffusionForcing {
        clean_history: 1,
        ..objective
    };
    let (_, draw_h) = with_history.loss(&model, tube.clone(), 3, 17).unwrap();
    for (i, (t, t0)) in draw_h.times.iter().zip(&draw_a.times).enumerate() {
        if i % 5 == 0 {
            assert_eq!(*t, 1.0, "frame 0 of tube {} is not clean", i / 5);
        } else {
            assert_eq!(t, t0);
        }
    }
    let noised_later = draw_a
        .times
        .iter()
        .enumerate()
        .filter(|(i, t)| i % 5 != 0 && **t < 1.0)
        .count();
    assert_eq!(draw_h.noised_frames, noised_later);
    let all_history = DiffusionForcing {
        clean_history: 5,
        ..objective
    };
    let err = all_history
        .loss(&model, tube, 3, 17)
        .unwrap_err()
        .to_string();
    assert!(err.contains("clean_history = 5"), "{err}");
}

#[test]
fn paper_config_has_the_expected_size() {
    let device = Device::flex();
    let model = ForesightConfig::paper().init(&device).unwrap();
    let params = model.num_params();
    // Per block: adaLN 768·4608 + 4608, qkv 768·2304 + 2304, proj 768² + 768, MLP
    // 2·768·3072 + 3072 + 768, qk-norm 2·64; plus embedders and the head.
    let block =
        768 * 4608 + 4608 + 768 * 2304 + 2304 + 768 * 768 + 768 + 2 * 768 * 3072 + 3072 + 768 + 128;
    let rest = (768 * 768 + 768)
        + (256 * 768 + 768 + 768 * 768 + 768)
        + (768 * 1536 + 1536 + 768 * 768 + 768);
    assert_eq!(params, 12 * block + rest);
    // 130.7 M: FAR-B's size; the paper rounds its foresight model to "about 0.2B".
    assert!((120_000_000..140_000_000).contains(&params), "{params}");
}
