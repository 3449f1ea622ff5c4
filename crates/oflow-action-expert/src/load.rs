//! Loading GR00T-N1.5 action-head weights by their published names.
//!
//! The remap table is the whole translation: the checkpoint prefix (`action_head.` in a
//! GR00T-N1.5 checkpoint, `_groot_model.action_head.` in one saved by LeRobot) is dropped,
//! category-specific `W`/`b` become `weight`/`bias`, the action encoder's `W1..W3` become
//! `w1..w3`, and diffusers' `to_out.0`, `ff.net.0.proj`, `ff.net.2` become `to_out`,
//! `ff.proj_in`, `ff.proj_out`. burn-store's PyTorch adapter transposes `nn.Linear` weights
//! and renames LayerNorm `weight`/`bias`.

use std::path::Path;

use burn::store::{KeyRemapper, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
use burn::tensor::Device;
use oflow_nn::store::load_problems;

use crate::{ActionExpertError, ActionHead, ActionHeadConfig};

/// `(pattern, replacement)` pairs applied to every checkpoint key, in order.
pub const REMAP: &[(&str, &str)] = &[
    (r"^(_groot_model\.)?action_head\.", ""),
    (r"\.W$", ".weight"),
    (r"\.b$", ".bias"),
    (r"^action_encoder\.W([123])\.", "action_encoder.w$1."),
    (r"\.to_out\.0\.", ".to_out."),
    (r"\.ff\.net\.0\.proj\.", ".ff.proj_in."),
    (r"\.ff\.net\.2\.", ".ff.proj_out."),
];

/// Build a head for `config` and fill it from the safetensors file at `path`.
///
/// Every tensor the head has must be in the file with the right shape, and every action-head
/// tensor in the file must be used; the object branch of an OFlow config is the exception
/// (a GR00T checkpoint has none, so it keeps its initialization: zero values). Keys outside
/// the action head (backbone, with another prefix) are ignored.
pub fn load_gr00t(
    config: &ActionHeadConfig,
    path: &Path,
    device: &Device,
) -> Result<ActionHead, ActionExpertError> {
    if !path.exists() {
        return Err(ActionExpertError::Io {
            path: path.to_path_buf(),
            message: "no such file (expected GR00T-N1.5 action-head weights in safetensors)".into(),
        });
    }
    let mut head = config.init(0, device)?;
    let mut remapper = KeyRemapper::new();
    for (pattern, replacement) in REMAP {
        remapper = remapper
            .add_pattern(*pattern, *replacement)
            .map_err(|e| ActionExpertError::Config(format!("remap pattern {pattern}: {e}")))?;
    }
    let mut store = SafetensorsStore::from_file(path)
        .with_from_adapter(PyTorchToBurnAdapter)
        .remap(remapper)
        .validate(false)
        .allow_partial(true);
    let result = head
        .load_from(&mut store)
        .map_err(|e| ActionExpertError::Weights {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    // The object branch is absent from GR00T checkpoints (it keeps its zero values), and
    // backbone keys keep their own prefix after the remap; only head keys must match.
    let problems = load_problems(
        &result,
        "the action head",
        crate::is_object_branch_key,
        |p| p.starts_with("backbone.") || p.starts_with("_groot_model.backbone"),
    );
    if !problems.is_empty() {
        return Err(ActionExpertError::Weights {
            path: path.to_path_buf(),
            message: problems.join("; "),
        });
    }
    Ok(head)
}
