//! Numerical parity with LeRobot 0.4.4's PyTorch GR00T-N1.5 action head on the committed
//! fixture (`tests/fixtures/gr00t`, made by `make_fixtures.py` there): a tiny head with every
//! parameter perturbed. Tolerance 1e-4 absolute (the reference's f32 sinusoids alone differ
//! from exact ones by up to 4e-5 at arguments near 900 rad; NOTES.md section 8). With the
//! OFlow object branch added at its initialization the output is bit-identical.

use std::path::{Path, PathBuf};

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use oflow_action_expert::load::load_gr00t;
use oflow_action_expert::{ActionHeadConfig, ObjectBranchConfig, ObjectTokens};
use safetensors::{Dtype, SafeTensors};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/gr00t")
        .join(name)
}

struct Io {
    bytes: Vec<u8>,
}

impl Io {
    fn load() -> Self {
        Self {
            bytes: std::fs::read(fixture("io.safetensors")).unwrap(),
        }
    }
    fn floats(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let file = SafeTensors::deserialize(&self.bytes).unwrap();
        let t = file.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(t.dtype(), Dtype::F32, "{name}");
        let v = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        (t.shape().to_vec(), v)
    }
    fn ints(&self, name: &str) -> Vec<i64> {
        let file = SafeTensors::deserialize(&self.bytes).unwrap();
        let t = file.tensor(name).unwrap();
        assert_eq!(t.dtype(), Dtype::I64, "{name}");
        t.data()
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }
    fn tensor3(&self, name: &str, device: &Device) -> Tensor<3> {
        let (shape, v) = self.floats(name);
        Tensor::from_data(TensorData::new(v, [shape[0], shape[1], shape[2]]), device)
    }
}

fn config() -> ActionHeadConfig {
    ActionHeadConfig {
        action_dim: 8,
        action_horizon: 16,
        max_state_dim: 16,
        hidden_size: 32,
        input_embedding_dim: 48,
        backbone_embedding_dim: 40,
        max_num_embodiments: 3,
        num_target_vision_tokens: 4,
        max_seq_len: 24,
        dit_layers: 4,
        dit_heads: 2,
        dit_head_dim: 24,
        vl_layers: 2,
        vl_heads: 2,
        vl_head_dim: 20,
        num_inference_timesteps: 4,
        num_timestep_buckets: 1000,
        objects: None,
    }
}

fn max_diff(a: Tensor<3>, b: &[f32]) -> f32 {
    let a: Vec<f32> = a.into_data().try_to_vec().unwrap();
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn velocity_and_sampling_match_lerobot() {
    let device = Device::flex();
    let io = Io::load();
    let head = load_gr00t(&config(), &fixture("weights.safetensors"), &device).unwrap();
    let ids = io.ints("embodiment_id");
    let ids = Tensor::<1, Int>::from_data(TensorData::new(ids, [3]), &device);
    let t = io.floats("t").1;
    let buckets: Vec<i64> = t.iter().map(|t| head.bucket(*t)).collect();
    assert_eq!(buckets, io.ints("t_bucket"), "time buckets truncate t·1000");

    let vl = io.tensor3("vl_embs", &device);
    let processed = head.process_vl(vl.clone(), None);
    let d = max_diff(processed, &io.floats("vl_processed").1);
    println!("VL features: max |diff| {d:.2e}");
    assert!(d < 1e-4, "VL features differ by {d}");

    // GR00T attends to padded VL tokens too (no mask).
    let cond = head
        .condition(
            vl.clone(),
            None,
            io.tensor3("state", &device),
            ids.clone(),
            None,
        )
        .unwrap();
    let v = head
        .velocity(io.tensor3("noisy_action", &device), &buckets, &cond)
        .unwrap();
    let d = max_diff(v, &io.floats("velocity").1);
    println!("velocity: max |diff| {d:.2e}");
    assert!(d < 1e-4, "velocity differs from LeRobot's by {d}");

    let sampled = head
        .sample(io.tensor3("sample_init_noise", &device), &cond)
        .unwrap();
    let d = max_diff(sampled, &io.floats("sample_action_pred").1);
    println!("4-step sample: max |diff| {d:.2e}");
    assert!(
        d < 1e-4,
        "4-step sample differs from LeRobot's get_action by {d}"
    );

    // The training loss on the fixture's action, noise, time and mask.
    let loss = head
        .loss(
            io.tensor3("action", &device),
            io.tensor3("action_mask", &device),
            io.tensor3("noise", &device),
            &t,
            &cond,
        )
        .unwrap()
        .into_scalar::<f32>();
    let reference = io.floats("loss").1[0];
    println!("loss: {loss} vs {reference}");
    assert!((loss - reference).abs() < 1e-4 * reference.abs().max(1.0));

    // Honouring the padding mask (ours) is a different computation.
    let mask = io.ints("vl_attention_mask");
    let mask = Tensor::<2, Bool>::from_data(
        TensorData::new(mask.iter().map(|m| *m != 0).collect::<Vec<_>>(), [3, 7]),
        &device,
    );
    let masked = head
        .condition(vl, Some(mask), io.tensor3("state", &device), ids, None)
        .unwrap();
    let v_masked = head
        .velocity(io.tensor3("noisy_action", &device), &buckets, &masked)
        .unwrap();
    assert!(max_diff(v_masked, &io.floats("velocity").1) > 1e-2);
}

#[test]
fn object_branch_at_init_leaves_the_head_unchanged() {
    let device = Device::flex();
    let io = Io::load();
    let plain = load_gr00t(&config(), &fixture("weights.safetensors"), &device).unwrap();
    let oflow_config = ActionHeadConfig {
        objects: Some(ObjectBranchConfig {
            latent_dim: 12,
            frames: 4,
            levels: 4,
        }),
        ..config()
    };
    let oflow = load_gr00t(&oflow_config, &fixture("weights.safetensors"), &device).unwrap();
    let ids = Tensor::<1, Int>::from_data(TensorData::new(io.ints("embodiment_id"), [3]), &device);
    let buckets = io.ints("t_bucket");
    let objects = ObjectTokens {
        tokens: Tensor::<3>::random(
            [3, 60, 12],
            burn::tensor::Distribution::Normal(0.0, 3.0),
            &device,
        ),
        frames: (0..60).map(|i| i / 15).collect(),
        levels: (0..60)
            .map(|i| [0, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 3, 3, 3, 3][i % 15])
            .collect(),
    };
    let run = |head: &oflow_action_expert::ActionHead, objects: Option<ObjectTokens>| {
        let cond = head
            .condition(
                io.tensor3("vl_embs", &device),
                None,
                io.tensor3("state", &device),
                ids.clone(),
                objects,
            )
            .unwrap();
        let v: Vec<f32> = head
            .velocity(io.tensor3("noisy_action", &device), &buckets, &cond)
            .unwrap()
            .into_data()
            .try_to_vec()
            .unwrap();
        v
    };
    let without = run(&plain, None);
    let with = run(&oflow, Some(objects.clone()));
    assert_eq!(
        without, with,
        "a zero-initialized object branch must not change the output"
    );
    // The branch is live: once its value projection is non-zero the output moves.
    let mut moved = oflow;
    let block = moved.model.transformer_blocks[0].objects.as_mut().unwrap();
    block.to_v_obj.weight = block.to_v_obj.weight.clone().map(|w| w.ones_like());
    assert_ne!(run(&moved, Some(objects)), without);
}

#[test]
fn published_key_names_with_prefix_and_backbone_load() {
    // A checkpoint laid out as GR00T-N1.5 publishes it: `action_head.` prefix, backbone keys
    // alongside (ignored).
    let bytes = std::fs::read(fixture("weights.safetensors")).unwrap();
    let file = SafeTensors::deserialize(&bytes).unwrap();
    let mut renamed: Vec<(String, safetensors::tensor::TensorView)> = file
        .tensors()
        .into_iter()
        .map(|(name, view)| (format!("action_head.{name}"), view))
        .collect();
    let extra = vec![0u8; 16];
    renamed.push((
        "backbone.eagle_model.dummy".into(),
        safetensors::tensor::TensorView::new(Dtype::F32, vec![4], &extra).unwrap(),
    ));
    let dir = std::env::temp_dir().join(format!("oflow-gr00t-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("model.safetensors");
    std::fs::write(&path, safetensors::serialize(renamed, None).unwrap()).unwrap();
    let device = Device::flex();
    let published = load_gr00t(&config(), &path, &device).unwrap();
    let plain = load_gr00t(&config(), &fixture("weights.safetensors"), &device).unwrap();
    let w = |h: &oflow_action_expert::ActionHead| -> Vec<f32> {
        h.model.transformer_blocks[1]
            .attn1
            .to_k
            .weight
            .val()
            .into_data()
            .try_to_vec()
            .unwrap()
    };
    assert_eq!(w(&published), w(&plain));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn wrong_checkpoints_are_refused_by_name() {
    let device = Device::flex();
    let wider = ActionHeadConfig {
        hidden_size: 40,
        ..config()
    };
    let err = load_gr00t(&wider, &fixture("weights.safetensors"), &device)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("weights.safetensors") && err.contains("state_encoder.layer1.weight"),
        "{err}"
    );
    let err = load_gr00t(&config(), Path::new("no/such.safetensors"), &device)
        .unwrap_err()
        .to_string();
    assert!(err.contains("no/such.safetensors"), "{err}");
}

#[test]
fn gr00t_n15_config_has_the_published_parameter_count() {
    // Shapes of the 314 published action-head tensors (`n1_5_action_head_keys.json`).
    let text = std::fs::read_to_string(fixture("n1_5_action_head_keys.json")).unwrap();
    let keys: serde_json::Map<String, serde_json::Value> = serde_json::from_str(&text).unwrap();
    let published: usize = keys
        .values()
        .map(|shape| {
            shape
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap() as usize)
                .product::<usize>()
        })
        .sum();
    assert_eq!(keys.len(), 314);
    // Parameters are created lazily, so counting them allocates nothing.
    let head = ActionHeadConfig::gr00t_n15()
        .init(0, &Device::flex())
        .unwrap();
    assert_eq!(burn::module::Module::num_params(&head), published);
    assert_eq!(published, 1_068_806_144);
}
