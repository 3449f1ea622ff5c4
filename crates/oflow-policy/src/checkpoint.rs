//! `policy.safetensors`: one file with everything a trained policy needs.
//!
//! Tensors: the action expert under `action_head.` (GR00T's prefix) and, for variants with
//! object tokens, the frozen foresight model under `foresight.`. `__metadata__`:
//! `oflow.format_version`, `oflow.kind` = `policy`, `oflow.config` (the resolved training
//! config as JSON; its `policy` field is the [`PolicySpec`]), `oflow.step`,
//! `oflow.normalization` ([`Normalization`]), `oflow.encoder` (identity) and
//! `oflow.encoder_digest`, `oflow.foresight_sha256` (the stage-I file the policy was trained
//! with) and `oflow.dataset_sha256`. Pretrained DINOv2 weights are not embedded: the spec
//! names their folder and the identity their SHA-256.

use std::collections::BTreeMap;
use std::path::Path;

use burn::module::Module;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use oflow_action_expert::{ActionHead, is_object_branch_key};
use oflow_foresight::Foresight;
use oflow_nn::store::{
    check_kind_version, load_exact, load_problems, safetensors_metadata, to_safetensors,
};

use crate::{Normalization, PolicyError, PolicySpec};

/// Layout version written and read here.
pub const FORMAT_VERSION: &str = "1";
/// `oflow.kind` of policy checkpoints.
pub const KIND: &str = "policy";
pub use oflow_nn::store::{KEY_FORMAT_VERSION, KEY_KIND};
/// Resolved config (JSON, the spec under `policy`).
pub const KEY_CONFIG: &str = "oflow.config";
/// Normalization statistics (JSON).
pub const KEY_NORMALIZATION: &str = "oflow.normalization";
/// Encoder identity (JSON).
pub const KEY_ENCODER: &str = "oflow.encoder";
/// Digest of the encoder identity.
pub const KEY_ENCODER_DIGEST: &str = "oflow.encoder_digest";
/// SHA-256 of the stage-I checkpoint file.
pub const KEY_FORESIGHT_SHA256: &str = "oflow.foresight_sha256";
/// Optimizer steps of the run that wrote the file.
pub const KEY_STEP: &str = "oflow.step";
/// For a run started from another policy (`--init`): that file's SHA-256.
pub const KEY_INIT_SHA256: &str = "oflow.init_sha256";
/// For a run started from another policy: the steps that policy had been trained for in all
/// (its own [`KEY_STEP`] plus its own `oflow.init_steps`), so `oflow.step` + this is the
/// policy's whole training.
pub const KEY_INIT_STEPS: &str = "oflow.init_steps";

/// The trained tensors of a policy, as one module tree (the file's key tree).
#[derive(Module, Debug)]
pub struct PolicyWeights {
    /// The action expert.
    pub action_head: ActionHead,
    /// The frozen foresight model (absent for `plain`).
    pub foresight: Option<Foresight>,
}

impl PolicyWeights {
    /// Freshly initialized weights for `spec` (head seeded, foresight default-initialized).
    pub fn init(spec: &PolicySpec, seed: u64, device: &Device) -> Result<Self, PolicyError> {
        spec.validate()?;
        Ok(Self {
            action_head: spec.head.init(seed, device)?,
            foresight: spec
                .foresight
                .as_ref()
                .map(|f| f.model.init(device))
                .transpose()?,
        })
    }
}

fn file_err(path: &Path, message: impl Into<String>) -> PolicyError {
    PolicyError::Checkpoint {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Serialize a policy. `metadata` must hold [`KEY_CONFIG`] with the spec under `policy`
/// (checked against `spec`) and [`KEY_NORMALIZATION`]; kind and version are added.
pub fn to_bytes(
    weights: &PolicyWeights,
    spec: &PolicySpec,
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>, PolicyError> {
    let stored = spec_of(metadata).map_err(PolicyError::Config)?;
    if &stored != spec {
        return Err(PolicyError::Config(
            "oflow.config.policy differs from the policy being saved".into(),
        ));
    }
    if !metadata.contains_key(KEY_NORMALIZATION) {
        return Err(PolicyError::Config(format!(
            "policy metadata lacks '{KEY_NORMALIZATION}'"
        )));
    }
    to_safetensors(
        weights,
        metadata,
        &[(KEY_KIND, KIND), (KEY_FORMAT_VERSION, FORMAT_VERSION)],
    )
    .map_err(PolicyError::Config)
}

fn spec_of(metadata: &BTreeMap<String, String>) -> Result<PolicySpec, String> {
    let text = metadata
        .get(KEY_CONFIG)
        .ok_or_else(|| format!("metadata lacks '{KEY_CONFIG}'"))?;
    let value: serde_json::Value =
        serde_json::from_str(text).map_err(|e| format!("{KEY_CONFIG} is not JSON: {e}"))?;
    let policy = value
        .get("policy")
        .ok_or_else(|| format!("{KEY_CONFIG} has no 'policy' table"))?;
    oflow_core::config::from_json_value(policy.clone())
        .map_err(|e| format!("{KEY_CONFIG}.policy: {e}"))
}

/// The header of a policy file: its spec, normalization and all metadata (no weights).
pub struct PolicyHeader {
    /// The spec.
    pub spec: PolicySpec,
    /// The statistics.
    pub normalization: Normalization,
    /// Every metadata entry.
    pub metadata: BTreeMap<String, String>,
}

/// Read and check the metadata of `bytes` (the contents of `path`).
pub fn header(path: &Path, bytes: &[u8]) -> Result<PolicyHeader, PolicyError> {
    let metadata = safetensors_metadata(bytes).map_err(|m| file_err(path, m))?;
    check_kind_version(&metadata, KIND, FORMAT_VERSION, "a policy checkpoint")
        .map_err(|m| file_err(path, m))?;
    let spec = spec_of(&metadata).map_err(|m| file_err(path, m))?;
    spec.validate().map_err(|e| file_err(path, e.to_string()))?;
    let normalization: Normalization = oflow_core::config::parse_json(
        metadata
            .get(KEY_NORMALIZATION)
            .ok_or_else(|| file_err(path, format!("metadata lacks '{KEY_NORMALIZATION}'")))?,
    )
    .map_err(|e| file_err(path, format!("{KEY_NORMALIZATION}: {e}")))?;
    if normalization.state.dim() != spec.state_dim || normalization.action.dim() != spec.action_dim
    {
        return Err(file_err(
            path,
            format!(
                "{KEY_NORMALIZATION} has {} state and {} action dimensions, the spec has {} and {}",
                normalization.state.dim(),
                normalization.action.dim(),
                spec.state_dim,
                spec.action_dim
            ),
        ));
    }
    Ok(PolicyHeader {
        spec,
        normalization,
        metadata,
    })
}

/// Read only the header of a policy file.
pub fn read_header(path: &Path) -> Result<PolicyHeader, PolicyError> {
    let bytes = std::fs::read(path).map_err(|e| file_err(path, e.to_string()))?;
    header(path, &bytes)
}

/// Load a policy file: its header and weights. Every tensor must be present with the shape the
/// spec gives, and no tensor may be left over.
pub fn load(path: &Path, device: &Device) -> Result<(PolicyHeader, PolicyWeights), PolicyError> {
    let bytes = std::fs::read(path).map_err(|e| file_err(path, e.to_string()))?;
    let header = header(path, &bytes)?;
    let mut weights =
        PolicyWeights::init(&header.spec, 0, device).map_err(|e| file_err(path, e.to_string()))?;
    load_exact(&mut weights, bytes, "the configured policy").map_err(|problems| {
        file_err(
            path,
            format!("weights do not match oflow.config.policy: {problems}"),
        )
    })?;
    Ok((header, weights))
}

/// Start `head` from the action expert of another policy file (`--init`): every tensor of the
/// head must be there with the same shape, except the object branch, which a `plain` policy
/// lacks and which then keeps its initialization (its values at zero, so the fine-tuned head
/// starts out computing exactly what the initial one did).
pub fn init_head_from(path: &Path, head: &mut ActionHead) -> Result<PolicyHeader, PolicyError> {
    let bytes = std::fs::read(path).map_err(|e| file_err(path, e.to_string()))?;
    let header = header(path, &bytes)?;
    let mut keep = burn::store::KeyRemapper::new();
    keep = keep
        .add_pattern(r"^action_head\.", "")
        .map_err(|e| PolicyError::Config(e.to_string()))?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes))
        .remap(keep)
        .validate(false)
        .allow_partial(true);
    let result = head
        .load_from(&mut store)
        .map_err(|e| file_err(path, e.to_string()))?;
    // The foresight tensors of the file are not part of the head.
    let problems = load_problems(
        &result,
        "the configured action head",
        is_object_branch_key,
        |p| p.starts_with("foresight."),
    );
    if !problems.is_empty() {
        return Err(file_err(
            path,
            format!(
                "its action head does not fit the configured one: {}",
                problems.join("; ")
            ),
        ));
    }
    Ok(header)
}
