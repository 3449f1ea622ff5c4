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

/// What [`sweep_abandoned`] did with one leftover of a killed writer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Swept {
    /// An unfinished temporary file or staging folder, deleted.
    Removed(PathBuf),
    /// A displaced previous artifact whose replacement never arrived, put back.
    Restored(PathBuf),
}

/// Clean up what killed writers left in `dir` (not its subfolders): the temporary files of
/// [`write_atomic`], the staging folders of [`StagedDir`], and targets [`StagedDir::commit`]
/// had moved aside. A process killed with SIGKILL runs no destructor, so these stay behind;
/// an owner that resumes work in `dir` (a trainer on `--resume`) calls this first. Leftovers
/// of the calling process itself are not touched, and names that merely start with a dot are
/// ignored: only the exact `.NAME.TAG-PID-NANOS` pattern this module writes is swept.
pub fn sweep_abandoned(dir: &Path) -> Result<Vec<Swept>, ArtifactError> {
    let mut swept = Vec::new();
    let entries = fs::read_dir(dir).map_err(io_err("list", dir))?;
    let mut names: Vec<String> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().into_string().ok())
        .collect();
    names.sort();
    for name in names {
        let Some((target, tag, pid)) = parse_temp_sibling(&name) else {
            continue;
        };
        if pid == std::process::id() {
            continue;
        }
        let path = dir.join(&name);
        match tag {
            "tmp" | "staging" => {
                remove_any(&path)?;
                swept.push(Swept::Removed(path));
            }
            "old" => {
                let original = dir.join(target);
                if original.exists() {
                    // The replacement is in place; only its deletion was interrupted.
                    remove_any(&path)?;
                    swept.push(Swept::Removed(path));
                } else {
                    fs::rename(&path, &original).map_err(io_err("restore", &original))?;
                    swept.push(Swept::Restored(original));
                }
            }
            _ => {}
        }
    }
    Ok(swept)
}

/// Split `.NAME.TAG-PID-NANOS` into (NAME, TAG, PID).
fn parse_temp_sibling(name: &str) -> Option<(&str, &str, u32)> {
    let rest = name.strip_prefix('.')?;
    let (rest, nanos) = rest.rsplit_once('-')?;
    let (rest, pid) = rest.rsplit_once('-')?;
    let (target, tag) = rest.rsplit_once('.')?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if target.is_empty() || !digits(nanos) || !digits(pid) {
        return None;
    }
    matches!(tag, "tmp" | "staging" | "old").then_some((target, tag, pid.parse().ok()?))
}

fn remove_any(path: &Path) -> Result<(), ArtifactError> {
    let result = if path.is_dir() {
        fs::remove_dir_all(path)
    } else {
        fs::remove_file(path)
    };
    result.map_err(io_err("remove", path))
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
    fn sweep_removes_and_restores_what_killed_writers_left() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        fs::write(d.join("kept.bin"), b"k").unwrap();
        fs::write(d.join(".hidden"), b"h").unwrap();
        fs::write(d.join(".a.bin.tmp-notapid-1"), b"x").unwrap();
        // A half-written temporary file, a staging folder, a displaced artifact whose
        // replacement landed and one whose replacement never did.
        fs::write(d.join(".a.bin.pending.tmp-1-22"), b"partial").unwrap();
        fs::create_dir(d.join(".latents.staging-1-33")).unwrap();
        fs::write(d.join(".latents.staging-1-33/x"), b"1").unwrap();
        fs::write(d.join("kept.bin"), b"new").unwrap();
        fs::write(d.join(".kept.bin.old-1-44"), b"old").unwrap();
        fs::create_dir(d.join(".run.old-1-55")).unwrap();
        fs::write(d.join(".run.old-1-55/y"), b"2").unwrap();
        // This process's own temporary file may be in use.
        let own = format!(".b.bin.tmp-{}-66", std::process::id());
        fs::write(d.join(&own), b"mine").unwrap();

        let swept = sweep_abandoned(d).unwrap();
        assert_eq!(
            swept,
            vec![
                Swept::Removed(d.join(".a.bin.pending.tmp-1-22")),
                Swept::Removed(d.join(".kept.bin.old-1-44")),
                Swept::Removed(d.join(".latents.staging-1-33")),
                Swept::Restored(d.join("run")),
            ]
        );
        let mut left: Vec<String> = fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        left.sort();
        let mut expected = vec![".a.bin.tmp-notapid-1", ".hidden", &own, "kept.bin", "run"];
        expected.sort();
        assert_eq!(left, expected);
        assert_eq!(fs::read(d.join("kept.bin")).unwrap(), b"new");
        assert_eq!(fs::read(d.join("run/y")).unwrap(), b"2");
        assert!(
            sweep_abandoned(d).unwrap().is_empty(),
            "a second sweep finds nothing"
        );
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
