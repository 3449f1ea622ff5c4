//! Dataset identity: a content hash that tells whether derived artifacts (latent caches,
//! checkpoints) were made from this dataset.
//!
//! The hash covers every regular file under `meta/`, `data/` and `videos/` (relative path,
//! size and SHA-256 of the contents), so re-collecting, re-exporting or editing a dataset
//! changes it, while moving or renaming the dataset folder does not. Hidden files (staging
//! leftovers) are skipped. It reads every byte once: about as long as reading the dataset.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{DataError, LeRobotDataset};

/// What a derived artifact records about the dataset it was made from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DatasetIdentity {
    /// Folder name, for messages only (not part of the comparison).
    pub name: String,
    /// `v2.1` or `v3.0`.
    pub codebase_version: String,
    /// Episode count.
    pub episodes: usize,
    /// Frame count.
    pub frames: usize,
    /// SHA-256 over the dataset's files (see the module docs).
    pub sha256: String,
}

impl DatasetIdentity {
    /// Hash an opened dataset's files.
    pub fn of(dataset: &LeRobotDataset) -> Result<Self, DataError> {
        let root = dataset.root();
        let mut files = Vec::new();
        for sub in ["meta", "data", "videos"] {
            collect_files(root, &root.join(sub), &mut files)?;
        }
        files.sort();
        let mut listing = String::new();
        for rel in &files {
            let path = root.join(rel);
            let size = std::fs::metadata(&path)
                .map_err(DataError::io(&path))?
                .len();
            let sha = oflow_core::artifact::sha256_file(&path).map_err(|e| DataError::Io {
                path: path.clone(),
                source: std::io::Error::other(e.to_string()),
            })?;
            // Forward slashes so the hash does not depend on the platform.
            let rel = rel.to_string_lossy().replace('\\', "/");
            listing.push_str(&format!("{rel}\t{size}\t{sha}\n"));
        }
        let name = root
            .canonicalize()
            .unwrap_or_else(|_| root.to_path_buf())
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        Ok(Self {
            name,
            codebase_version: dataset.version().as_str().to_string(),
            episodes: dataset.num_episodes(),
            frames: dataset.num_frames(),
            sha256: oflow_core::artifact::sha256_bytes(listing.as_bytes()),
        })
    }

    /// Whether two identities name the same dataset contents (the folder name is ignored).
    pub fn same_contents(&self, other: &Self) -> bool {
        self.sha256 == other.sha256
    }
}

impl std::fmt::Display for DatasetIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "dataset '{}' ({} episodes, {} frames, sha256 {})",
            self.name,
            self.episodes,
            self.frames,
            &self.sha256[..self.sha256.len().min(12)]
        )
    }
}

fn collect_files(root: &Path, dir: &Path, out: &mut Vec<PathBuf>) -> Result<(), DataError> {
    if !dir.is_dir() {
        return Ok(());
    }
    let entries = std::fs::read_dir(dir).map_err(DataError::io(dir))?;
    for entry in entries {
        let entry = entry.map_err(DataError::io(dir))?;
        let path = entry.path();
        if entry.file_name().to_string_lossy().starts_with('.') {
            continue;
        }
        let kind = entry.file_type().map_err(DataError::io(&path))?;
        if kind.is_dir() {
            collect_files(root, &path, out)?;
        } else if kind.is_file() {
            out.push(path.strip_prefix(root).unwrap_or(&path).to_path_buf());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{CameraSpec, DatasetSpec, DatasetWriter, FrameRecord};

    fn write(dir: &Path, value: u8) -> LeRobotDataset {
        let spec = DatasetSpec {
            fps: 10,
            robot_type: "test".into(),
            cameras: vec![CameraSpec {
                name: "top".into(),
                height: 2,
                width: 2,
            }],
            state_names: vec!["x".into()],
            action_names: vec!["dx".into()],
            environment_state_names: vec![],
        };
        let mut writer = DatasetWriter::create(dir, spec, true).unwrap();
        let frames: Vec<FrameRecord> = (0..3)
            .map(|_| FrameRecord {
                images: vec![vec![value; 12]],
                state: vec![0.0],
                action: vec![0.0],
                environment_state: vec![],
            })
            .collect();
        writer.add_episode("reach", &frames).unwrap();
        writer.finish().unwrap();
        LeRobotDataset::open(dir).unwrap()
    }

    #[test]
    fn identity_follows_contents_not_location() {
        let tmp = tempfile::tempdir().unwrap();
        let a = DatasetIdentity::of(&write(&tmp.path().join("a"), 1)).unwrap();
        let b = DatasetIdentity::of(&write(&tmp.path().join("b"), 1)).unwrap();
        let c = DatasetIdentity::of(&write(&tmp.path().join("c"), 2)).unwrap();
        assert!(a.same_contents(&b), "{a} vs {b}");
        assert_ne!(a.name, b.name);
        assert!(!a.same_contents(&c), "pixel change must change the hash");
        assert_eq!((a.episodes, a.frames), (1, 3));
        assert!(a.to_string().contains("dataset 'a'"), "{a}");
    }
}
