//! Safetensors plumbing shared by every checkpoint format of the project: serializing a module
//! with string metadata (written in key order, so the same weights give the same bytes),
//! reading (and checking) a file's metadata, and readable reports of a weights load (every
//! problem burn-store's `ApplyResult` records, one sentence per tensor, so loaders of every
//! model name the offending tensor the same way). It defines no format: kinds,
//! versions and required keys belong to each checkpoint module.

use burn::store::{ApplyError, ApplyResult};

/// Metadata key naming what a checkpoint holds (`foresight`, `policy`, …).
pub const KEY_KIND: &str = "oflow.kind";
/// Metadata key of a checkpoint's layout version.
pub const KEY_FORMAT_VERSION: &str = "oflow.format_version";

/// Refuse metadata whose [`KEY_KIND`] is not `kind` or whose [`KEY_FORMAT_VERSION`] is not
/// `version`; `what` names the expected file in the message ("a policy checkpoint").
pub fn check_kind_version(
    metadata: &std::collections::BTreeMap<String, String>,
    kind: &str,
    version: &str,
    what: &str,
) -> Result<(), String> {
    let found = metadata.get(KEY_KIND).map(String::as_str).unwrap_or("");
    if found != kind {
        return Err(format!(
            "{KEY_KIND} is '{found}', expected '{kind}': this is not {what}"
        ));
    }
    let found = metadata
        .get(KEY_FORMAT_VERSION)
        .map(String::as_str)
        .unwrap_or("");
    if found != version {
        return Err(format!(
            "{KEY_FORMAT_VERSION} is '{found}', this build reads version {version}"
        ));
    }
    Ok(())
}

/// One message per problem of `result`: shape mismatches, missing tensors (unless
/// `may_be_missing` accepts them) and tensors the module has no place for (unless
/// `may_be_unused` accepts them; `unused_what` completes "is not part of …").
pub fn load_problems(
    result: &ApplyResult,
    unused_what: &str,
    may_be_missing: impl Fn(&str) -> bool,
    may_be_unused: impl Fn(&str) -> bool,
) -> Vec<String> {
    let mut problems: Vec<String> = result
        .errors
        .iter()
        .map(|e| match e {
            ApplyError::ShapeMismatch {
                path,
                expected,
                found,
            } => format!(
                "tensor '{path}' has shape {:?}, expected {:?}",
                found.as_slice(),
                expected.as_slice()
            ),
            other => format!("{other:?}"),
        })
        .collect();
    problems.extend(
        result
            .missing
            .iter()
            .filter(|(p, _)| !may_be_missing(p))
            .map(|(p, _)| format!("tensor '{p}' is missing")),
    );
    problems.extend(
        result
            .unused
            .iter()
            .filter(|p| !may_be_unused(p))
            .map(|p| format!("tensor '{p}' is not part of {unused_what}")),
    );
    problems
}

/// Serialize `module` to safetensors bytes with string metadata (`metadata`, then `extra`,
/// which wins on a repeated key). Errors are burn-store's, as text.
pub fn to_safetensors<M: burn::module::Module>(
    module: &M,
    metadata: &std::collections::BTreeMap<String, String>,
    extra: &[(&str, &str)],
) -> Result<Vec<u8>, String> {
    use burn::store::ModuleSnapshot;
    let mut store = burn::store::SafetensorsStore::from_bytes(None);
    for (k, v) in metadata {
        store = store.metadata(k.clone(), v.clone());
    }
    for (k, v) in extra {
        store = store.metadata(*k, *v);
    }
    module
        .save_into(&mut store)
        .map_err(|e| format!("serializing weights: {e}"))?;
    let mut bytes = store
        .get_bytes()
        .map_err(|e| format!("serializing weights: {e}"))?;
    sort_safetensors_metadata(&mut bytes)?;
    Ok(bytes)
}

/// Rewrite the `__metadata__` of safetensors `bytes` in key order, in place. safetensors
/// writes its metadata map in hash order, which differs from run to run, so the same command
/// would write different bytes (and file hashes are provenance here). The sorted map has the
/// same entries, hence the same length; a file without metadata is left as it is.
pub fn sort_safetensors_metadata(bytes: &mut [u8]) -> Result<(), String> {
    const PREFIX: &[u8] = b"{\"__metadata__\":";
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| format!("not a readable safetensors file ({e})"))?;
    let Some(metadata) = header.metadata() else {
        return Ok(());
    };
    let sorted: std::collections::BTreeMap<_, _> = metadata.iter().collect();
    let sorted = serde_json::to_vec(&sorted).expect("string maps serialize");
    let start = 8 + PREFIX.len();
    let region = start..start + sorted.len();
    let same_entries = bytes.get(region.clone()).is_some_and(|written| {
        let (mut a, mut b) = (written.to_vec(), sorted.clone());
        a.sort_unstable();
        b.sort_unstable();
        a == b
    });
    if bytes.get(8..start) != Some(PREFIX) || !same_entries {
        return Err(
            "safetensors wrote its header in an unexpected layout; cannot sort its metadata".into(),
        );
    }
    bytes[region].copy_from_slice(&sorted);
    Ok(())
}

/// The `__metadata__` of safetensors `bytes`, after checking that the header parses and that
/// the tensor data it describes is all there (a truncated file is refused, not half-read).
pub fn safetensors_metadata(
    bytes: &[u8],
) -> Result<std::collections::BTreeMap<String, String>, String> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| {
        format!("not a readable safetensors file ({e}): truncated or another format?")
    })?;
    safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| format!("tensor data is incomplete ({e}): truncated?"))?;
    Ok(meta
        .metadata()
        .clone()
        .map(|m| m.into_iter().collect())
        .unwrap_or_default())
}

/// Fill `module` from safetensors `bytes` by module path, requiring every tensor to be there
/// with the module's shape and no tensor to be left over; the error lists every problem
/// (`unused_what` as in [`load_problems`]).
pub fn load_exact<M: burn::module::Module>(
    module: &mut M,
    bytes: Vec<u8>,
    unused_what: &str,
) -> Result<(), String> {
    use burn::store::ModuleSnapshot;
    let mut store = burn::store::SafetensorsStore::from_bytes(Some(bytes))
        .validate(false)
        .allow_partial(true);
    let result = module.load_from(&mut store).map_err(|e| e.to_string())?;
    let problems = load_problems(&result, unused_what, |_| false, |_| false);
    if problems.is_empty() {
        Ok(())
    } else {
        Err(problems.join("; "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::{Dtype, tensor::TensorView};
    use std::collections::HashMap;

    /// Each `HashMap` draws its own hash seed, so twenty maps of eight keys would not all
    /// iterate alike: without the sorting these files would differ.
    #[test]
    fn metadata_is_written_in_key_order_every_time() {
        let data = [0u8; 16];
        let write = || {
            let view = TensorView::new(Dtype::F32, vec![2, 2], &data).unwrap();
            let metadata: HashMap<String, String> = (0..8)
                .map(|i| (format!("oflow.key{i}"), format!("value \"{i}\"")))
                .collect();
            let mut bytes = safetensors::serialize([("t", view)], Some(metadata)).unwrap();
            sort_safetensors_metadata(&mut bytes).unwrap();
            bytes
        };
        let first = write();
        assert!((0..20).all(|_| write() == first));
        let read = safetensors_metadata(&first).unwrap();
        assert_eq!(read.len(), 8);
        assert_eq!(read["oflow.key3"], "value \"3\"");
        let header = String::from_utf8_lossy(&first[8..]);
        assert!(
            header.starts_with(r#"{"__metadata__":{"oflow.key0""#),
            "{header}"
        );
    }
}
