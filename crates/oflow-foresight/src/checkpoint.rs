//! Foresight checkpoints: one safetensors file holding the weights (by module path, e.g.
//! `blocks.3.attn.qkv.weight`) and string metadata.
//!
//! Required `__metadata__` keys: `oflow.format_version` ([`FORMAT_VERSION`]), `oflow.kind`
//! (`foresight`) and `oflow.config`, a JSON object whose `model` field is the
//! [`ForesightConfig`]. Callers add their own keys (step, normalization statistics, encoder
//! identity); they come back untouched from [`load`]. Loading checks the kind, the version, the
//! config and every tensor's name and shape, and names the file and the offending tensor.

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::Device;
use oflow_nn::store::{check_kind_version, load_exact, safetensors_metadata, to_safetensors};

use crate::{Foresight, ForesightConfig, ForesightError};

/// Checkpoint layout version written and read by this crate.
pub const FORMAT_VERSION: &str = "1";
/// `oflow.kind` of foresight checkpoints.
pub const KIND: &str = "foresight";

/// Metadata keys of the kind and the format version, shared by every checkpoint format.
pub use oflow_nn::store::{KEY_FORMAT_VERSION, KEY_KIND};
/// Metadata key of the resolved config (JSON, with the architecture under `model`).
pub const KEY_CONFIG: &str = "oflow.config";

fn file_err(path: &Path, message: impl Into<String>) -> ForesightError {
    ForesightError::Checkpoint {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Serialize `model` with `metadata` (which must include [`KEY_CONFIG`]; kind and version are
/// added) to safetensors bytes. Write them with an atomic file write.
pub fn to_bytes(
    model: &Foresight,
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>, ForesightError> {
    let config = metadata.get(KEY_CONFIG).ok_or_else(|| {
        ForesightError::Config(format!("checkpoint metadata lacks '{KEY_CONFIG}'"))
    })?;
    let stored = model_config(config).map_err(ForesightError::Config)?;
    if &stored != model.config() {
        return Err(ForesightError::Config(
            "the 'model' table of oflow.config differs from the model being saved".into(),
        ));
    }
    to_safetensors(
        model,
        metadata,
        &[(KEY_KIND, KIND), (KEY_FORMAT_VERSION, FORMAT_VERSION)],
    )
    .map_err(ForesightError::Config)
}

fn model_config(config_json: &str) -> Result<ForesightConfig, String> {
    let value: serde_json::Value =
        serde_json::from_str(config_json).map_err(|e| format!("{KEY_CONFIG} is not JSON: {e}"))?;
    let model = value
        .get("model")
        .ok_or_else(|| format!("{KEY_CONFIG} has no 'model' table"))?;
    oflow_core::config::from_json_value(model.clone())
        .map_err(|e| format!("{KEY_CONFIG}.model: {e}"))
}

/// Read the metadata of a checkpoint file without loading weights.
pub fn read_metadata(path: &Path) -> Result<BTreeMap<String, String>, ForesightError> {
    let bytes = std::fs::read(path).map_err(|e| file_err(path, e.to_string()))?;
    metadata_of(path, &bytes)
}

fn metadata_of(path: &Path, bytes: &[u8]) -> Result<BTreeMap<String, String>, ForesightError> {
    safetensors_metadata(bytes).map_err(|m| file_err(path, m))
}

/// Load a foresight checkpoint: the model and all its metadata.
pub fn load(
    path: &Path,
    device: &Device,
) -> Result<(Foresight, BTreeMap<String, String>), ForesightError> {
    let bytes = std::fs::read(path).map_err(|e| file_err(path, e.to_string()))?;
    let metadata = metadata_of(path, &bytes)?;
    check_kind_version(&metadata, KIND, FORMAT_VERSION, "a foresight checkpoint")
        .map_err(|m| file_err(path, m))?;
    let config_json = metadata
        .get(KEY_CONFIG)
        .ok_or_else(|| file_err(path, format!("metadata lacks '{KEY_CONFIG}'")))?;
    let config = model_config(config_json).map_err(|m| file_err(path, m))?;
    let mut model = config
        .init(device)
        .map_err(|e| file_err(path, e.to_string()))?;
    load_exact(&mut model, bytes, "the configured model").map_err(|problems| {
        file_err(
            path,
            format!("weights do not match oflow.config: {problems}"),
        )
    })?;
    Ok((model, metadata))
}
