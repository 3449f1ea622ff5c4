//! Loading Hugging Face DINOv2 checkpoints (`config.json` + `model.safetensors`, local files).
//!
//! The checkpoint keys equal the module paths (the struct tree mirrors them); burn-store's
//! PyTorch adapter transposes Linear weights and maps LayerNorm `weight`/`bias` to
//! `gamma`/`beta`, and enum variants (`Ffn::Mlp` / `Ffn::SwiGlu`) are skipped in paths. Every
//! missing, unexpected or wrong-shaped tensor is reported by name.

use std::path::Path;

use burn::store::{ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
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
