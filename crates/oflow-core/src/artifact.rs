//! Atomic artifact writes: a file or a whole folder appears complete or not at all.
//!
//! Files go to a temporary sibling, are fsynced and renamed over the target. Folders (datasets,
//! run directories) are built in a hidden staging sibling and renamed into place on
//! [`StagedDir::commit`]; a staging folder that is dropped without commit is deleted. An
//! existing target is only replaced when the caller says so, and then only after the new one
//! is complete.

use std::fs::{self, File};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use sha2::{Digest, Sha256};

/// Errors from artifact I/O. Every variant names the path involved.
#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    /// An I/O operation failed.
    #[error("{action} {path}: {source}")]
    Io {
        /// What was being done ("write", "rename", ...).
        action: &'static str,
        /// The path it was done to.
        path: PathBuf,
        /// The underlying error.
        source: io::Error,
    },
    /// The output exists and the caller did not allow replacing it.
    #[error("{0} already exists: pass --overwrite to replace it, or choose another output")]
    Exists(PathBuf),
}

fn io_err<'a>(
    action: &'static str,
    path: &'a Path,
) -> impl FnOnce(io::Error) -> ArtifactError + 'a {
    move |source| ArtifactError::Io {
        action,
        path: path.to_path_buf(),
        source,
    }
}

/// A name for a temporary sibling of `path` that no other process picks at the same time.
fn temp_sibling(path: &Path, tag: &str) -> PathBuf {
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "artifact".into());
    let parent = path.parent().unwrap_or(Path::new("."));
    parent.join(format!(".{name}.{tag}-{}-{nanos}", std::process::id()))
}

/// Write `bytes` to `path` atomically (temporary file, fsync, rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ArtifactError> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// Write `path` atomically with a writer callback; on error the target is untouched.
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut io::BufWriter<File>) -> io::Result<()>,
) -> Result<(), ArtifactError> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        fs::create_dir_all(parent).map_err(io_err("create folder", parent))?;
    }
    let tmp = temp_sibling(path, "tmp");
    let result = (|| {
        let file = File::create(&tmp).map_err(io_err("create", &tmp))?;
        let mut writer = io::BufWriter::new(file);
        write(&mut writer).map_err(io_err("write", &tmp))?;
        let file = writer
            .into_inner()
            .map_err(|e| e.into_error())
            .map_err(io_err("write", &tmp))?;
        file.sync_all().map_err(io_err("fsync", &tmp))?;
        fs::rename(&tmp, path).map_err(io_err("rename into", path))
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// A folder under construction, renamed to its final path on [`commit`](Self::commit).
#[derive(Debug)]
pub struct StagedDir {
    staging: PathBuf,
    target: PathBuf,
    overwrite: bool,
    committed: bool,
}

impl StagedDir {
    /// Start building `target`. Fails early if `target` exists and `overwrite` is false, so no
    /// work is wasted; the check is repeated at commit time.
    pub fn new(target: &Path, overwrite: bool) -> Result<Self, ArtifactError> {
        if target.exists() && !overwrite {
            return Err(ArtifactError::Exists(target.to_path_buf()));
        }
        if let Some(parent) = target.parent().filter(|p| !p.as_os_str().is_empty()) {
            fs::create_dir_all(parent).map_err(io_err("create folder", parent))?;
        }
        let staging = temp_sibling(target, "staging");
        fs::create_dir_all(&staging).map_err(io_err("create folder", &staging))?;
        Ok(Self {
            staging,
            target: target.to_path_buf(),
            overwrite,
            committed: false,
        })
    }

    /// Where to write the folder's contents now.
    pub fn path(&self) -> &Path {
        &self.staging
    }

    /// The final location.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Move the finished folder into place. An existing target (allowed by `overwrite`) is
    /// moved aside first and deleted only once the new folder is in place.
    pub fn commit(mut self) -> Result<PathBuf, ArtifactError> {
        let mut displaced = None;
        if self.target.exists() {
            if !self.overwrite {
                return Err(ArtifactError::Exists(self.target.clone()));
            }
            let aside = temp_sibling(&self.target, "old");
            fs::rename(&self.target, &aside).map_err(io_err("move aside", &self.target))?;
            displaced = Some(aside);
        }
        if let Err(e) = fs::rename(&self.staging, &self.target) {
            // Put the previous artifact back rather than lose it.
            if let Some(aside) = &displaced {
                let _ = fs::rename(aside, &self.target);
            }
            return Err(ArtifactError::Io {
                action: "rename into",
                path: self.target.clone(),
                source: e,
            });
        }
        self.committed = true;
        if let Some(aside) = displaced {
            let _ = if aside.is_dir() {
                fs::remove_dir_all(&aside)
            } else {
                fs::remove_file(&aside)
            };
        }
        Ok(self.target.clone())
    }
}

impl Drop for StagedDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_dir_all(&self.staging);
        }
    }
}

/// SHA-256 of a file's contents, as lowercase hex.
pub fn sha256_file(path: &Path) -> Result<String, ArtifactError> {
    let mut file = File::open(path).map_err(io_err("open", path))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = file.read(&mut buf).map_err(io_err("read", path))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(to_hex(&hasher.finalize()))
}

/// SHA-256 of bytes, as lowercase hex.
pub fn sha256_bytes(bytes: &[u8]) -> String {
    to_hex(&Sha256::digest(bytes))
}

fn to_hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_failed_write_keeps_old() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/a.bin");
        write_atomic(&path, b"one").unwrap();
        write_atomic(&path, b"two").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"two");
        let err = write_atomic_with(&path, |w| {
            w.write_all(b"partial")?;
            Err(io::Error::other("boom"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("boom"));
        assert_eq!(fs::read(&path).unwrap(), b"two");
        // No temporary files are left behind.
        assert_eq!(fs::read_dir(path.parent().unwrap()).unwrap().count(), 1);
    }

    #[test]
    fn staged_dir_commits_refuses_and_cleans_up() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("data");
        let staged = StagedDir::new(&target, false).unwrap();
        fs::write(staged.path().join("x"), b"1").unwrap();
        assert!(!target.exists(), "nothing visible before commit");
        staged.commit().unwrap();
        assert_eq!(fs::read(target.join("x")).unwrap(), b"1");

        let err = StagedDir::new(&target, false).unwrap_err();
        assert!(matches!(err, ArtifactError::Exists(_)));
        assert!(err.to_string().contains("--overwrite"));

        // Dropped without commit: the old folder is intact and no staging folder remains.
        {
            let staged = StagedDir::new(&target, true).unwrap();
            fs::write(staged.path().join("y"), b"2").unwrap();
        }
        assert!(target.join("x").exists() && !target.join("y").exists());
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);

        let staged = StagedDir::new(&target, true).unwrap();
        fs::write(staged.path().join("y"), b"2").unwrap();
        staged.commit().unwrap();
        assert!(!target.join("x").exists() && target.join("y").exists());
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn sha256_matches_known_digest() {
        assert_eq!(
            sha256_bytes(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        fs::write(&path, b"abc").unwrap();
        assert_eq!(sha256_file(&path).unwrap(), sha256_bytes(b"abc"));
    }
}
