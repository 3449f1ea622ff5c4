//! GR00T N1.5's backbone features against the computation of LeRobot's Eagle 2.5 code,
//! built from transformers' SigLIP and Qwen3 by `tests/fixtures/eagle/make_fixtures.py`:
//! three images in a batch of two prompts (two images in one, a left-padded row), from f32
//! and bf16 weights in GR00T's key layout.

use std::path::{Path, PathBuf};

use burn::tensor::{DType, Device, Int, Tensor, TensorData};
use oflow_vl::{EagleConfig, load_eagle};
use safetensors::SafeTensors;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/eagle/tiny")
}

fn read(file: &Path, name: &str) -> (Vec<u8>, Vec<usize>) {
    let bytes = std::fs::read(file).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let view = st.tensor(name).unwrap();
    (view.data().to_vec(), view.shape().to_vec())
}

fn floats<const D: usize>(file: &Path, name: &str, device: &Device) -> Tensor<D> {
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

fn config() -> EagleConfig {
    let read_json = |name: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(fixtures().join(name)).unwrap()).unwrap()
    };
    let backbone = read_json("backbone_cfg.json");
    EagleConfig::from_hf_json(
        &read_json("config.json"),
        backbone["select_layer"].as_u64().unwrap() as usize,
        backbone["project_to_dim"].as_u64().map(|d| d as usize),
    )
    .unwrap()
}

/// The fixture's inputs, and the real-token mask `[B, T, 1]` that parity is measured over.
fn reference_inputs(
    io: &Path,
    device: &Device,
) -> (Tensor<4>, Tensor<2, Int>, Tensor<2, Int>, Tensor<3>) {
    let pixels = floats::<4>(io, "pixel_values", device);
    let ids = ints(io, "input_ids", device);
    let mask = ints(io, "attention_mask", device);
    let keep = mask.clone().float().unsqueeze_dim::<3>(2);
    (pixels, ids, mask, keep)
}

#[test]
fn backbone_features_equal_the_reference_on_real_tokens() {
    let device = Device::flex();
    let config = config();
    let io = fixtures().join("io.safetensors");
    let (pixels, ids, mask, keep) = reference_inputs(&io, &device);
    for (weights, expected) in [
        ("model.safetensors", "backbone_features"),
        ("model-bf16.safetensors", "backbone_features_bf16_weights"),
    ] {
        let backbone =
            load_eagle(&config, &[fixtures().join(weights)], "backbone.", &device).unwrap();
        let got = backbone
            .features(pixels.clone(), ids.clone(), mask.clone())
            .unwrap();
        let want = floats::<3>(&io, expected, &device);
        assert_eq!(got.dims(), want.dims());
        let diff: f32 = ((got - want) * keep.clone()).abs().max().into_scalar();
        eprintln!("eagle {weights}: max |oflow - reference| on real tokens = {diff:.2e}");
        assert!(diff <= 1e-4, "{weights}: {diff}");
    }
}

/// bf16 compute (parameters cast, norms and softmaxes in f32 inside) stays within bf16's
/// precision of the f32 reference: 8 bits of mantissa over a dozen layers, so 5 % of the
/// features' range.
#[test]
fn backbone_features_computed_in_bf16_stay_near_the_f32_reference() {
    let device = Device::flex();
    let config = config();
    let io = fixtures().join("io.safetensors");
    let (pixels, ids, mask, keep) = reference_inputs(&io, &device);
    let backbone = load_eagle(
        &config,
        &[fixtures().join("model-bf16.safetensors")],
        "backbone.",
        &device,
    )
    .unwrap()
    .to_dtype(DType::BF16);
    assert_eq!(backbone.dtype(), DType::BF16);
    let got = backbone.features(pixels, ids, mask).unwrap();
    assert_eq!(got.dtype(), DType::BF16);
    let want = floats::<3>(&io, "backbone_features_bf16_weights", &device);
    let range: f32 = (want.clone() * keep.clone()).abs().max().into_scalar();
    let diff: f32 = ((got.cast(DType::F32) - want) * keep)
        .abs()
        .max()
        .into_scalar();
    eprintln!(
        "eagle in bf16: max |oflow - f32 reference| on real tokens = {diff:.2e} (range {range:.2})"
    );
    assert!(
        diff.is_finite() && diff <= 0.05 * range,
        "{diff} against a range of {range}"
    );
}

#[test]
fn a_prompt_whose_image_tokens_do_not_match_the_images_is_refused() {
    let device = Device::flex();
    let config = config();
    let io = fixtures().join("io.safetensors");
    let backbone = load_eagle(
        &config,
        &[fixtures().join("model.safetensors")],
        "backbone.",
        &device,
    )
    .unwrap();
    let pixels = floats::<4>(&io, "pixel_values", &device);
    let two = pixels.slice([0..2, 0..3, 0..28, 0..28]);
    let e = backbone
        .features(
            two,
            ints(&io, "input_ids", &device),
            ints(&io, "attention_mask", &device),
        )
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("12 image tokens (id 95)") && e.contains("2 images of 4 tokens make 8"),
        "{e}"
    );
    let mut fewer = config.clone();
    fewer.text.num_hidden_layers = 1;
    load_eagle(
        &fewer,
        &[fixtures().join("model.safetensors")],
        "backbone.",
        &device,
    )
    .unwrap();
    let e = load_eagle(
        &config,
        &[fixtures().join("model.safetensors")],
        "",
        &device,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("missing"), "{e}");
}

#[test]
fn a_sharded_groot_folder_loads_and_its_faults_are_named() {
    let device = Device::flex();
    let io = fixtures().join("io.safetensors");
    let groot = fixtures().join("groot");
    let (config, backbone) = oflow_vl::load_groot_backbone(&groot, &fixtures(), &device).unwrap();
    assert_eq!(
        (config.text.num_hidden_layers, config.project_to_dim),
        (2, Some(20))
    );
    let mask = ints(&io, "attention_mask", &device);
    let got = backbone
        .features(
            floats::<4>(&io, "pixel_values", &device),
            ints(&io, "input_ids", &device),
            mask.clone(),
        )
        .unwrap();
    let want = floats::<3>(&io, "backbone_features_bf16_weights", &device);
    let keep = mask.float().unsqueeze_dim::<3>(2);
    let diff: f32 = ((got - want) * keep).abs().max().into_scalar();
    assert!(diff <= 1e-4, "{diff}");

    // A shard the index lists but the folder lacks; a config without backbone_cfg.
    let tmp = tempfile::tempdir().unwrap();
    let copy = tmp.path().join("groot");
    std::fs::create_dir_all(&copy).unwrap();
    for entry in std::fs::read_dir(&groot).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, copy.join(path.file_name().unwrap())).unwrap();
    }
    std::fs::remove_file(copy.join("model-00002-of-00002.safetensors")).unwrap();
    let e = oflow_vl::load_groot_backbone(&copy, &fixtures(), &device)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("model-00002-of-00002.safetensors") && e.contains("lists it as a shard"),
        "{e}"
    );
    std::fs::write(copy.join("config.json"), r#"{"backbone_cfg": {}}"#).unwrap();
    let e = oflow_vl::load_groot_backbone(&copy, &fixtures(), &device)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("backbone_cfg.select_layer") && e.contains("config.json"),
        "{e}"
    );
}
