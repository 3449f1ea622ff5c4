//! SigLIP's vision tower against transformers' `SiglipVisionModel` (eager attention), on the
//! tiny towers of `tests/fixtures/siglip/make_fixtures.py` at two image sizes, from f32 and
//! bf16 weights, and under the key prefixes of the published checkpoints.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use oflow_vl::{SiglipVisionConfig, load_siglip_vision};
use safetensors::SafeTensors;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/siglip")
}

fn tensor<const D: usize>(file: &Path, name: &str, device: &Device) -> Tensor<D> {
    let bytes = std::fs::read(file).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let view = st.tensor(name).unwrap();
    let values: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    Tensor::from_data(TensorData::new(values, view.shape().to_vec()), device)
}

fn config(name: &str) -> SiglipVisionConfig {
    let text = std::fs::read_to_string(fixtures().join(name).join("config.json")).unwrap();
    SiglipVisionConfig::from_hf_json(&serde_json::from_str(&text).unwrap()).unwrap()
}

fn max_abs_diff(a: Tensor<3>, b: Tensor<3>) -> f32 {
    (a - b).abs().max().into_scalar()
}

/// `file`'s tensors with `prefix` put before every key (the layout of a bigger checkpoint),
/// plus one tensor of another model.
fn with_prefix(file: &Path, prefix: &str, out: &Path) {
    let bytes = std::fs::read(file).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut views: Vec<(String, safetensors::tensor::TensorView<'_>)> = st
        .tensors()
        .into_iter()
        .map(|(name, view)| {
            (
                format!("{prefix}{}", name.trim_start_matches("vision_model.")),
                view,
            )
        })
        .collect();
    let other = [0u8; 8];
    views.push((
        "backbone.eagle_model.mlp1.0.weight".into(),
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![2], &other).unwrap(),
    ));
    let metadata: HashMap<String, String> = [("format".to_string(), "pt".to_string())].into();
    safetensors::serialize_to_file(views, Some(metadata), out).unwrap();
}

#[test]
fn last_hidden_state_equals_transformers_at_two_image_sizes() {
    let device = Device::flex();
    for name in ["tiny-56", "tiny-42"] {
        let config = config(name);
        let dir = fixtures().join(name);
        let io = dir.join("io.safetensors");
        let pixels = tensor::<4>(&io, "pixel_values", &device);
        for (weights, expected) in [
            ("model.safetensors", "last_hidden_state"),
            ("model-bf16.safetensors", "last_hidden_state_bf16_weights"),
        ] {
            let tower = load_siglip_vision(&config, &[dir.join(weights)], "vision_model.", &device)
                .unwrap();
            let got = tower.forward(pixels.clone()).unwrap();
            let want = tensor::<3>(&io, expected, &device);
            assert_eq!(got.dims(), want.dims());
            assert_eq!(got.dims()[1], config.num_patches());
            let diff = max_abs_diff(got, want);
            eprintln!("{name} {weights}: max |oflow - transformers| = {diff:.2e}");
            assert!(diff <= 1e-4, "{name} {weights}: {diff}");
        }
    }
}

#[test]
fn groot_and_eagle_key_prefixes_load_and_bad_tensors_are_named() {
    let device = Device::flex();
    let config = config("tiny-56");
    let dir = fixtures().join("tiny-56");
    let io = dir.join("io.safetensors");
    let pixels = tensor::<4>(&io, "pixel_values", &device);
    let want = tensor::<3>(&io, "last_hidden_state", &device);
    let tmp = tempfile::tempdir().unwrap();
    for prefix in [
        "vision_model.vision_model.",
        "backbone.eagle_model.vision_model.vision_model.",
    ] {
        let file = tmp.path().join("prefixed.safetensors");
        with_prefix(&dir.join("model.safetensors"), prefix, &file);
        let tower =
            load_siglip_vision(&config, std::slice::from_ref(&file), prefix, &device).unwrap();
        assert!(max_abs_diff(tower.forward(pixels.clone()).unwrap(), want.clone()) <= 1e-4);
        // The wrong prefix finds no tower tensors.
        let e = load_siglip_vision(
            &config,
            std::slice::from_ref(&file),
            "vision_model.",
            &device,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("prefixed.safetensors") && e.contains("is missing"),
            "{e}"
        );
    }
    // A tower of another size: every misshapen tensor is named.
    let mut wider = config.clone();
    wider.intermediate_size = 64;
    let e = load_siglip_vision(
        &wider,
        &[dir.join("model.safetensors")],
        "vision_model.",
        &device,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("encoder.layers.0.mlp.fc1.weight") && e.contains("shape"),
        "{e}"
    );
    let e = load_siglip_vision(&config, &[tmp.path().join("none.safetensors")], "", &device)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("none.safetensors") && e.contains("no such file"),
        "{e}"
    );
}
