//! Loading GR00T-N1.5 action-head weights by their published names.
//!
//! The remap table is the whole translation: the checkpoint prefix (`action_head.` in a
//! GR00T-N1.5 checkpoint, `_groot_model.action_head.` in one saved by LeRobot) is dropped,
//! category-specific `W`/`b` become `weight`/`bias`, the action encoder's `W1..W3` become
//! `w1..w3`, and diffusers' `to_out.0`, `ff.net.0.proj`, `ff.net.2` become `to_out`,
//! `ff.proj_in`, `ff.proj_out`. burn-store's PyTorch adapter transposes `nn.Linear` weights
//! and renames LayerNorm `weight`/`bias`.

use std::collections::{BTreeSet, HashSet};
use std::path::{Path, PathBuf};

use burn::store::{
    FloatCastAdapter, KeyRemapper, ModuleAdapter, ModuleSnapshot, PyTorchToBurnAdapter,
    SafetensorsStore,
};
use burn::tensor::{DType, Device};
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
    let mut head = config.init(0, device)?;
    fill_gr00t(&mut head, &[path.to_path_buf()])?;
    Ok(head)
}

/// Fill an existing head (its object branch keeps its values) from the weight files of a
/// GR00T-N1.5 checkpoint: one file, or every shard of a sharded one. A head tensor found in
/// no file is missing; an action-head tensor of any file that the head has no place for, or
/// whose shape differs, is an error; bf16 / f16 tensors are cast to the head's f32.
pub fn fill_gr00t(head: &mut ActionHead, files: &[PathBuf]) -> Result<(), ActionExpertError> {
    if files.is_empty() {
        return Err(ActionExpertError::Config(
            "no weight files given for the GR00T action head".into(),
        ));
    }
    let mut applied: HashSet<String> = HashSet::new();
    let mut missing: BTreeSet<String> = BTreeSet::new();
    let mut problems = Vec::new();
    for path in files {
        if !path.is_file() {
            return Err(ActionExpertError::Io {
                path: path.clone(),
                message: "no such file (expected GR00T-N1.5 action-head weights in safetensors)"
                    .into(),
            });
        }
        let mut remapper = KeyRemapper::new();
        for (pattern, replacement) in REMAP {
            remapper = remapper
                .add_pattern(*pattern, *replacement)
                .map_err(|e| ActionExpertError::Config(format!("remap pattern {pattern}: {e}")))?;
        }
        let mut store = SafetensorsStore::from_file(path)
            // Published checkpoints are bf16; the head computes in f32.
            .with_from_adapter(PyTorchToBurnAdapter.chain(FloatCastAdapter::to(DType::F32)))
            .remap(remapper)
            .validate(false)
            .allow_partial(true);
        let result = head
            .load_from(&mut store)
            .map_err(|e| ActionExpertError::Weights {
                path: path.clone(),
                message: e.to_string(),
            })?;
        applied.extend(result.applied.iter().cloned());
        missing.extend(result.missing.iter().map(|(p, _)| p.clone()));
        // The object branch is absent from GR00T checkpoints (it keeps its values), and
        // backbone keys keep their own prefix after the remap; only head keys must match.
        // Missing tensors are judged over all files, below.
        let found = load_problems(
            &result,
            "the action head",
            |_| true,
            |p| p.starts_with("backbone.") || p.starts_with("_groot_model.backbone"),
        );
        problems.extend(found.into_iter().map(|p| match files {
            [_] => p,
            _ => format!(
                "{}: {p}",
                path.file_name().unwrap_or_default().to_string_lossy()
            ),
        }));
    }
    problems.extend(
        missing
            .iter()
            .filter(|p| !applied.contains(*p) && !crate::is_object_branch_key(p))
            .map(|p| format!("tensor '{p}' is missing")),
    );
    if problems.is_empty() {
        return Ok(());
    }
    let path = match files {
        [one] => one.clone(),
        _ => files[0].parent().map(Path::to_path_buf).unwrap_or_default(),
    };
    Err(ActionExpertError::Weights {
        path,
        message: problems.join("; "),
    })
}
