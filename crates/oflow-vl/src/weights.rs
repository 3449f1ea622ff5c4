//! Loading a module's tensors from checkpoint files by key prefix: one safetensors file, or
//! the shards a Hugging Face `model.safetensors.index.json` lists (how GR00T N1.5 is
//! published). Tensors are read lazily, Linear weights transposed and norm weights renamed by
//! burn-store's PyTorch adapter, and bf16 / f16 cast to f32.
//!
//! What it does not do: download, or keep a second copy of a checkpoint in memory (each
//! tensor is read from its file when its parameter is filled).

use std::collections::{BTreeSet, HashSet};
use std::path::{Path, PathBuf};

use burn::store::{
    FloatCastAdapter, ModuleAdapter, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore,
};
use burn::tensor::DType;

use oflow_nn::store::load_problems;

use crate::VlError;

/// The weight files of a checkpoint folder: the shards of `model.safetensors.index.json`
/// (in name order) or `model.safetensors`.
pub fn checkpoint_files(dir: &Path) -> Result<Vec<PathBuf>, VlError> {
    let index = dir.join("model.safetensors.index.json");
    if index.is_file() {
        let text = std::fs::read_to_string(&index).map_err(|e| VlError::File {
            path: index.clone(),
            message: e.to_string(),
        })?;
        let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| VlError::File {
            path: index.clone(),
            message: format!("not JSON: {e}"),
        })?;
        let Some(map) = value["weight_map"].as_object() else {
            return Err(VlError::File {
                path: index,
                message: "field 'weight_map': expected an object of tensor name → shard file"
                    .into(),
            });
        };
        let mut shards = BTreeSet::new();
        for (tensor, shard) in map {
            let Some(name) = shard
                .as_str()
                .filter(|s| !s.contains('/') && !s.contains(".."))
            else {
                return Err(VlError::File {
                    path: index,
                    message: format!(
                        "field 'weight_map.{tensor}': {shard} is not a file name in this folder"
                    ),
                });
            };
            shards.insert(name.to_string());
        }
        let files: Vec<PathBuf> = shards.into_iter().map(|s| dir.join(s)).collect();
        if let Some(missing) = files.iter().find(|f| !f.is_file()) {
            return Err(VlError::File {
                path: missing.clone(),
                message: format!("missing: {} lists it as a shard", index.display()),
            });
        }
        return Ok(files);
    }
    let single = dir.join("model.safetensors");
    if single.is_file() {
        return Ok(vec![single]);
    }
    Err(VlError::File {
        path: dir.to_path_buf(),
        message: "holds neither model.safetensors.index.json nor model.safetensors".into(),
    })
}

/// Fill `module` from `files`, whose keys for it are `prefix` + the module's own paths.
/// A tensor found in no file is missing; a file's tensor under the prefix for which
/// `belongs` is true but that the module has no place for, or whose shape differs, is an
/// error; everything else in the files is ignored. Errors name the file(s) and tensors.
pub(crate) fn load_from_files<M: ModuleSnapshot>(
    module: &mut M,
    files: &[PathBuf],
    prefix: &str,
    what: &str,
    belongs: impl Fn(&str) -> bool,
) -> Result<(), VlError> {
    let where_ = || match files {
        [one] => one.clone(),
        _ => files
            .first()
            .and_then(|f| f.parent())
            .map(Path::to_path_buf)
            .unwrap_or_default(),
    };
    if let Some(absent) = files.iter().find(|f| !f.is_file()) {
        return Err(VlError::File {
            path: absent.clone(),
            message: "no such file (expected the checkpoint's safetensors)".into(),
        });
    }
    let mut applied: HashSet<String> = HashSet::new();
    let mut missing: BTreeSet<String> = BTreeSet::new();
    let mut problems = Vec::new();
    for file in files {
        let mut store = SafetensorsStore::from_file(file)
            // Published checkpoints are bf16; computing is f32.
            .with_from_adapter(PyTorchToBurnAdapter.chain(FloatCastAdapter::to(DType::F32)))
            .with_key_remapping(format!("^{}", regex_escape(prefix)), "")
            .validate(false)
            .allow_partial(true);
        let result = module.load_from(&mut store).map_err(|e| VlError::File {
            path: file.clone(),
            message: e.to_string(),
        })?;
        applied.extend(result.applied.iter().cloned());
        missing.extend(result.missing.iter().map(|(p, _)| p.clone()));
        let mut found = load_problems(&result, what, |_| true, |p| !belongs(p));
        if files.len() > 1 {
            let name = file.file_name().unwrap_or_default().to_string_lossy();
            for p in &mut found {
                *p = format!("{name}: {p}");
            }
        }
        problems.extend(found);
    }
    problems.extend(
        missing
            .iter()
            .filter(|p| !applied.contains(*p))
            .map(|p| format!("tensor '{p}' is missing")),
    );
    if problems.is_empty() {
        Ok(())
    } else {
        Err(VlError::File {
            path: where_(),
            message: format!("under prefix '{prefix}': {}", problems.join("; ")),
        })
    }
}

/// `text` as a regular expression matching itself.
fn regex_escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        if "\\.+*?()|[]{}^$#&-~".contains(c) {
            out.push('\\');
        }
        out.push(c);
    }
    out
}
