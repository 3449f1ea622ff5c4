//! Loading Hugging Face DINOv2 checkpoints (`config.json` + `model.safetensors`, local files).
//!
//! The checkpoint keys equal the module paths (the struct tree mirrors them); burn-store's
//! PyTorch adapter transposes Linear weights and maps LayerNorm `weight`/`bias` to
//! `gamma`/`beta`, and enum variants (`Ffn::Mlp` / `Ffn::SwiGlu`) are skipped in paths. Every
//! missing, unexpected or wrong-shaped tensor is reported by name.

use std::path::Path;

use burn::store::{BurnToPyTorchAdapter, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
use burn::tensor::Device;
use oflow_nn::store::load_problems;

use crate::EncoderError;
use crate::dinov2::{Dinov2, Dinov2Config};

/// Read `DIR/config.json`.
pub fn read_config(dir: &Path) -> Result<Dinov2Config, EncoderError> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path).map_err(|e| EncoderError::Io {
        path: path.clone(),
        message: e.to_string(),
    })?;
    Dinov2Config::from_hf_json(&text).map_err(|e| EncoderError::File {
        path,
        source: Box::new(e),
    })
}

/// Load `DIR/config.json` and `DIR/model.safetensors` onto `device`.
pub fn load_hf_dir(dir: &Path, device: &Device) -> Result<(Dinov2Config, Dinov2), EncoderError> {
    if !dir.is_dir() {
        return Err(EncoderError::Config(format!(
            "DINOv2 weights folder {} does not exist: it should hold config.json and \
             model.safetensors (e.g. a local copy of facebook/dinov2-with-registers-base)",
            dir.display()
        )));
    }
    let config = read_config(dir)?;
    let weights = dir.join("model.safetensors");
    let model = load_weights(&config, &weights, device)?;
    Ok((config, model))
}

/// Build the model for `config` and load `weights` into it, checking every tensor.
pub fn load_weights(
    config: &Dinov2Config,
    weights: &Path,
    device: &Device,
) -> Result<Dinov2, EncoderError> {
    if !weights.exists() {
        return Err(EncoderError::Io {
            path: weights.to_path_buf(),
            message: "no such file (expected the checkpoint's model.safetensors)".into(),
        });
    }
    let mut model = config.init(device);
    let mut store = SafetensorsStore::from_file(weights)
        .with_from_adapter(PyTorchToBurnAdapter)
        .skip_enum_variants(true)
        .validate(false)
        .allow_partial(true);
    let result = model
        .load_from(&mut store)
        .map_err(|e| EncoderError::Weights {
            path: weights.to_path_buf(),
            message: e.to_string(),
        })?;
    let problems = load_problems(
        &result,
        &format!("a {} model", config.model_type),
        |_| false,
        |_| false,
    );
    if !problems.is_empty() {
        return Err(EncoderError::Weights {
            path: weights.to_path_buf(),
            message: problems.join("; "),
        });
    }
    Ok(model)
}

/// The Hugging Face `model.safetensors` bytes of `model`: transformers' key names and layouts
/// (Linear weights `[out, in]`, LayerNorm `weight`/`bias`), `format = pt` metadata, as
/// `save_pretrained` writes them. The metadata is in key order, so the same weights give the
/// same bytes (the shipped encoder's hash depends on it).
pub fn hf_safetensors(model: &Dinov2) -> Result<Vec<u8>, EncoderError> {
    let mut store = SafetensorsStore::from_bytes(None)
        .with_to_adapter(BurnToPyTorchAdapter)
        .skip_enum_variants(true)
        .metadata("format", "pt");
    model
        .save_into(&mut store)
        .map_err(|e| EncoderError::Config(format!("serializing DINOv2 weights: {e}")))?;
    let mut bytes = store
        .get_bytes()
        .map_err(|e| EncoderError::Config(format!("serializing DINOv2 weights: {e}")))?;
    oflow_nn::store::sort_safetensors_metadata(&mut bytes)
        .map_err(|e| EncoderError::Config(format!("serializing DINOv2 weights: {e}")))?;
    Ok(bytes)
}

/// Write `DIR/config.json` and `DIR/model.safetensors` (a folder [`load_hf_dir`] and
/// transformers' `AutoModel.from_pretrained` both read). Each file is replaced atomically, the
/// weights first, so a reader never finds a config describing weights that are not there.
pub fn save_hf_dir(dir: &Path, config: &Dinov2Config, model: &Dinov2) -> Result<(), EncoderError> {
    let io = |path: &Path, e: std::io::Error| EncoderError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let written = |path: &Path, e: oflow_core::artifact::ArtifactError| EncoderError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let weights = hf_safetensors(model)?;
    let path = dir.join("model.safetensors");
    oflow_core::artifact::write_atomic(&path, &weights).map_err(|e| written(&path, e))?;
    let path = dir.join("config.json");
    oflow_core::artifact::write_atomic(&path, config.to_hf_json().as_bytes())
        .map_err(|e| written(&path, e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Distribution, Tensor};

    use super::*;

    fn tiny() -> Dinov2Config {
        Dinov2Config::from_hf_json(
            r#"{"model_type": "dinov2_with_registers", "hidden_size": 16, "num_hidden_layers": 2,
                "num_attention_heads": 2, "mlp_ratio": 2, "image_size": 28, "patch_size": 14,
                "layerscale_value": 0.1}"#,
        )
        .unwrap()
    }

    fn close(a: Tensor<3>, b: Tensor<3>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    #[test]
    fn the_written_config_types_mlp_ratio_as_transformers_does() {
        // transformers 5 validates config fields by type and refuses `"mlp_ratio": 4.0`.
        let json: serde_json::Value = serde_json::from_str(&tiny().to_hf_json()).unwrap();
        assert!(json["mlp_ratio"].is_u64(), "{}", json["mlp_ratio"]);
        assert_eq!(json["mlp_ratio"], 2);
        let fractional = Dinov2Config {
            mlp_ratio: 2.5,
            ..tiny()
        };
        let json: serde_json::Value = serde_json::from_str(&fractional.to_hf_json()).unwrap();
        assert_eq!(json["mlp_ratio"].as_f64(), Some(2.5));
        assert_eq!(
            Dinov2Config::from_hf_json(&fractional.to_hf_json()).unwrap(),
            fractional
        );
        // The shipped stage-0 encoder's config.json is what this writes.
        let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../configs/encoders/sim-mim/config.json");
        let text = std::fs::read_to_string(&shipped).unwrap();
        let config = Dinov2Config::from_hf_json(&text).unwrap();
        assert_eq!(text, config.to_hf_json(), "{}", shipped.display());
    }

    #[test]
    fn seeded_weights_round_trip_through_the_hf_folder() {
        let device = Device::flex();
        let config = tiny();
        assert_eq!(
            Dinov2Config::from_hf_json(&config.to_hf_json()).unwrap(),
            config
        );
        let model = config.init_seeded(3, &device);
        let again = config.init_seeded(3, &device);
        let other = config.init_seeded(4, &device);
        let x = Tensor::<4>::random([2, 3, 28, 28], Distribution::Normal(0.0, 1.0), &device);
        let y = model.forward(x.clone()).unwrap();
        assert_eq!(close(y.clone(), again.forward(x.clone()).unwrap()), 0.0);
        assert!(close(y.clone(), other.forward(x.clone()).unwrap()) > 1e-3);

        let dir = tempfile::tempdir().unwrap();
        save_hf_dir(dir.path(), &config, &model).unwrap();
        let (read, loaded) = load_hf_dir(dir.path(), &device).unwrap();
        assert_eq!(read, config);
        assert!(close(y, loaded.forward(x).unwrap()) < 1e-6);
        // transformers' key names, not burn's.
        let bytes = std::fs::read(dir.path().join("model.safetensors")).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let names: Vec<String> = st.names().into_iter().map(str::to_string).collect();
        for key in [
            "embeddings.mask_token",
            "encoder.layer.1.mlp.fc1.weight",
            "encoder.layer.0.norm1.weight",
            "layernorm.bias",
        ] {
            assert!(
                names.iter().any(|n| n == key),
                "{key} missing from {names:?}"
            );
        }
        assert_eq!(
            st.tensor("encoder.layer.1.mlp.fc1.weight").unwrap().shape(),
            [32, 16]
        );
    }

    #[test]
    fn masking_replaces_patches_with_the_mask_token() {
        let device = Device::flex();
        let model = tiny().init_seeded(0, &device);
        let x = Tensor::<4>::random([2, 3, 28, 28], Distribution::Normal(0.0, 1.0), &device);
        let plain = model.forward(x.clone()).unwrap();
        let none = model
            .forward_masked(x.clone(), Some(Tensor::zeros([2, 4], &device)))
            .unwrap();
        assert!(close(plain.clone(), none) < 1e-6);
        // Masking every patch makes the output independent of the image.
        let all = Tensor::ones([2, 4], &device);
        let a = model.forward_masked(x, Some(all.clone())).unwrap();
        let other = Tensor::<4>::random([2, 3, 28, 28], Distribution::Normal(0.0, 1.0), &device);
        let b = model.forward_masked(other, Some(all)).unwrap();
        assert!(close(a, b) < 1e-5);
        let err = model
            .forward_masked(
                Tensor::zeros([2, 3, 28, 28], &device),
                Some(Tensor::zeros([2, 5], &device)),
            )
            .unwrap_err()
            .to_string();
        assert!(err.contains("[2, 4]"), "{err}");
    }
}
