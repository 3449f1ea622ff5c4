//! Parity with Hugging Face transformers 5.27.1 on the committed fixtures
//! (`tests/fixtures/dinov2/make_fixtures.py`): tiny random models with every parameter
//! perturbed, at the native grid, a smaller non-square grid, a non-square grid with the
//! trained patch count, and an upsampling grid. Tolerances: 1e-4 on `last_hidden_state`,
//! 1e-5 on the interpolated position embeddings (f32).

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use oflow_encoder::{Dinov2Config, PreprocessConfig, RgbRef, load_hf_dir};
use safetensors::SafeTensors;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/dinov2")
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn tensor_f32(st: &SafeTensors<'_>, name: &str) -> (Vec<usize>, Vec<f32>) {
    let view = st.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    let data = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    (view.shape().to_vec(), data)
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

const SIZES: [(usize, usize); 4] = [(56, 56), (42, 28), (28, 112), (84, 70)];

#[test]
fn models_match_transformers() {
    let device = Device::flex();
    let inputs_bytes = read(&fixtures().join("inputs.safetensors"));
    let inputs = SafeTensors::deserialize(&inputs_bytes).unwrap();
    for name in ["registers-tiny", "plain-tiny", "registers-swiglu-tiny"] {
        let dir = fixtures().join(name);
        let (config, model) = load_hf_dir(&dir, &device).unwrap();
        let io_bytes = read(&dir.join("io.safetensors"));
        let io = SafeTensors::deserialize(&io_bytes).unwrap();
        for (h, w) in SIZES {
            let key = format!("{h}x{w}");
            let (shape, pixels) = tensor_f32(&inputs, &format!("pixel_values_{key}"));
            let pixels = Tensor::<4>::from_data(TensorData::new(pixels, shape), &device);
            let (_, want_pos) = tensor_f32(&io, &format!("pos_embed_{key}"));
            let p = config.patch_size;
            let pos: Vec<f32> = model
                .position_embeddings(h / p, w / p)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            let pos_err = max_abs_diff(&pos, &want_pos);
            assert!(
                pos_err <= 1e-5,
                "{name} {key}: position embeddings differ by {pos_err}"
            );

            let (want_shape, want) = tensor_f32(&io, &format!("last_hidden_state_{key}"));
            let out = model.forward(pixels).unwrap();
            assert_eq!(out.dims().to_vec(), want_shape, "{name} {key}");
            let got: Vec<f32> = out.into_data().try_to_vec::<f32>().unwrap();
            let err = max_abs_diff(&got, &want);
            eprintln!("{name} {key}: max abs error {err:.2e} (position embeddings {pos_err:.2e})");
            assert!(
                err <= 1e-4,
                "{name} {key}: last_hidden_state differs by {err}"
            );
        }
    }
}

#[test]
fn wrong_shaped_or_missing_tensors_are_refused_by_name() {
    let device = Device::flex();
    let src = fixtures().join("registers-tiny");
    let bytes = read(&src.join("model.safetensors"));
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.shape().to_vec(), v.data().to_vec()))
        .collect();
    let victim = "encoder.layer.1.mlp.fc1.weight";
    for t in &mut tensors {
        if t.0 == victim {
            // [64, 32] -> [32, 64]: same bytes, wrong shape.
            t.1 = vec![t.1[1], t.1[0]];
        }
    }
    tensors.retain(|t| t.0 != "encoder.layer.0.norm2.bias");
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), d)
                    .unwrap(),
            )
        })
        .collect();
    let dir = std::env::temp_dir().join(format!("oflow-encoder-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(src.join("config.json"), dir.join("config.json")).unwrap();
    safetensors::serialize_to_file(views, None, &dir.join("model.safetensors")).unwrap();
    let err = load_hf_dir(&dir, &device).unwrap_err().to_string();
    std::fs::remove_dir_all(&dir).unwrap();
    assert!(err.contains(victim) && err.contains("[32, 64]"), "{err}");
    assert!(
        err.contains("encoder.layer.0.norm2.beta") || err.contains("encoder.layer.0.norm2"),
        "{err}"
    );
    assert!(err.contains("model.safetensors"), "{err}");
}

#[test]
fn unsupported_configs_are_refused_by_field() {
    let err = Dinov2Config::from_hf_json(r#"{"model_type": "dinov2", "hidden_act": "relu"}"#)
        .unwrap_err();
    assert!(
        err.to_string().contains("hidden_act") && err.to_string().contains("relu"),
        "{err}"
    );
    let err = Dinov2Config::from_hf_json(r#"{"model_type": "vit"}"#).unwrap_err();
    assert!(err.to_string().contains("model_type"), "{err}");
    let err = Dinov2Config::from_hf_json(
        r#"{"model_type": "dinov2", "hidden_size": 30, "num_attention_heads": 4}"#,
    )
    .unwrap_err();
    assert!(err.to_string().contains("num_attention_heads"), "{err}");
}

fn decode_png(path: &Path) -> (u32, u32, Vec<u8>) {
    let decoder = png::Decoder::new(std::io::Cursor::new(read(path)));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(
        info.color_type,
        png::ColorType::Rgb,
        "fixture images are RGB8"
    );
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

#[test]
fn preprocessing_matches_bit_image_processor() {
    let bytes = read(&fixtures().join("preprocess/expected.safetensors"));
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let config = PreprocessConfig::default();
    for (file, key) in [
        ("input.png", "unnormalized_u8"),
        ("input_portrait.png", "portrait_unnormalized_u8"),
    ] {
        let (w, h, rgb) = decode_png(&fixtures().join("preprocess").join(file));
        let (cw, ch, cropped) = config
            .resize_and_crop(RgbRef {
                width: w,
                height: h,
                data: &rgb,
            })
            .unwrap();
        assert_eq!((cw, ch), (224, 224));
        let want = st.tensor(key).unwrap();
        let want = want.data(); // [1, 3, 224, 224] channel-first
        let plane = 224 * 224;
        let mut total = 0u64;
        let mut worst = 0u8;
        for p in 0..plane {
            for c in 0..3 {
                let d = cropped[p * 3 + c].abs_diff(want[c * plane + p]);
                total += d as u64;
                worst = worst.max(d);
            }
        }
        let mean = total as f64 / (3 * plane) as f64 / 255.0;
        // The issue's bound is a mean of 1/255 in [0, 1] units; the Pillow-exact resize gives 0.
        assert!(
            mean <= 1.0 / 255.0 && worst == 0,
            "{file}: mean {mean}, worst {worst} levels"
        );
        let (_, _, values) = config
            .pixel_values(RgbRef {
                width: w,
                height: h,
                data: &rgb,
            })
            .unwrap();
        let mean_c = [0.485f32, 0.456, 0.406];
        let std_c = [0.229f32, 0.224, 0.225];
        for c in 0..3 {
            let x = (want[c * plane] as f64 * (1.0 / 255.0)) as f32;
            assert_eq!(values[c * plane], (x - mean_c[c]) / std_c[c]);
        }
    }
}

/// Loading a `save_pretrained` folder and writing it back with `save_hf_dir` gives the same
/// tensors (names, shapes, dtypes and bytes) and a config that parses to the same model: the
/// export is the transformers layout, not burn's.
#[test]
fn exported_folders_round_trip_transformers_checkpoints() {
    let device = Device::flex();
    for name in ["registers-tiny", "plain-tiny", "registers-swiglu-tiny"] {
        let dir = fixtures().join(name);
        let (config, model) = load_hf_dir(&dir, &device).unwrap();
        let out = tempfile::tempdir().unwrap();
        oflow_encoder::save_hf_dir(out.path(), &config, &model).unwrap();
        let original = read(&dir.join("model.safetensors"));
        let original = SafeTensors::deserialize(&original).unwrap();
        let exported = read(&out.path().join("model.safetensors"));
        let exported = SafeTensors::deserialize(&exported).unwrap();
        let mut want: Vec<&str> = original.names();
        let mut got: Vec<&str> = exported.names();
        want.sort();
        got.sort();
        assert_eq!(got, want, "{name}: tensor names");
        for key in want {
            let (a, b) = (original.tensor(key).unwrap(), exported.tensor(key).unwrap());
            assert_eq!(a.shape(), b.shape(), "{name} {key}");
            assert_eq!(a.dtype(), b.dtype(), "{name} {key}");
            assert_eq!(a.data(), b.data(), "{name} {key}: values");
        }
        let (again, _) = load_hf_dir(out.path(), &device).unwrap();
        assert_eq!(again, config, "{name}: config.json");
    }
}
