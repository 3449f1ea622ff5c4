//! Qwen3's decoder against transformers' `Qwen3Model` (eager attention) on the tiny model of
//! `tests/fixtures/qwen3/make_fixtures.py`: a full row and a left-padded one, from f32 and
//! bf16 weights, with the last layer of the file dropped as GR00T N1.5 drops its.

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Int, Tensor, TensorData};
use oflow_vl::{Qwen3Config, load_qwen3};
use safetensors::SafeTensors;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/qwen3/tiny")
}

fn read(file: &Path, name: &str) -> (Vec<u8>, Vec<usize>) {
    let bytes = std::fs::read(file).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let view = st.tensor(name).unwrap();
    (view.data().to_vec(), view.shape().to_vec())
}

fn floats(file: &Path, name: &str, device: &Device) -> Tensor<3> {
    let (data, shape) = read(file, name);
    let values: Vec<f32> = data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

fn ints(file: &Path, name: &str, device: &Device) -> Tensor<2, Int> {
    let (data, shape) = read(file, name);
    let values: Vec<i64> = data
        .chunks_exact(8)
        .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

fn config() -> Qwen3Config {
    let text = std::fs::read_to_string(fixtures().join("config.json")).unwrap();
    Qwen3Config::from_hf_json(&serde_json::from_str(&text).unwrap()).unwrap()
}

/// Max |a − b| over the real tokens (mask 1): padded rows are ignored downstream.
fn real_token_diff(a: Tensor<3>, b: Tensor<3>, mask: &Tensor<2, Int>) -> f32 {
    let keep = mask.clone().float().unsqueeze_dim::<3>(2);
    ((a - b) * keep).abs().max().into_scalar()
}

#[test]
fn last_hidden_state_equals_transformers_on_full_and_left_padded_rows() {
    let device = Device::flex();
    let config = config();
    let io = fixtures().join("io.safetensors");
    let ids = ints(&io, "input_ids", &device);
    let mask = ints(&io, "attention_mask", &device);
    for (weights, expected) in [
        ("model.safetensors", "last_hidden_state"),
        ("model-bf16.safetensors", "last_hidden_state_bf16_weights"),
    ] {
        let model = load_qwen3(&config, &[fixtures().join(weights)], "model.", &device).unwrap();
        let got = model.forward(ids.clone(), mask.clone()).unwrap();
        let want = floats(&io, expected, &device);
        assert_eq!(got.dims(), want.dims());
        let diff = real_token_diff(got, want, &mask);
        eprintln!("qwen3 {weights}: max |oflow - transformers| on real tokens = {diff:.2e}");
        assert!(diff <= 1e-4, "{weights}: {diff}");
    }
}

#[test]
fn fewer_layers_load_from_the_file_and_bad_tensors_are_named() {
    let device = Device::flex();
    let weights = [fixtures().join("model.safetensors")];
    // GR00T keeps a model's first layers: the file's later ones are ignored.
    let mut first = config();
    first.num_hidden_layers = 1;
    let model = load_qwen3(&first, &weights, "model.", &device).unwrap();
    assert_eq!(model.layers.len(), 1);
    // More layers than the file has: the missing ones are named.
    let mut more = config();
    more.num_hidden_layers = 3;
    let e = load_qwen3(&more, &weights, "model.", &device)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("model.safetensors") && e.contains("layers.2.") && e.contains("missing"),
        "{e}"
    );
    let mut wider = config();
    wider.intermediate_size = 64;
    let e = load_qwen3(&wider, &weights, "model.", &device)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("layers.0.mlp.gate_proj.weight") && e.contains("shape"),
        "{e}"
    );
    let e = load_qwen3(&config(), &weights, "language_model.model.", &device)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("under prefix 'language_model.model.'") && e.contains("missing"),
        "{e}"
    );
}
