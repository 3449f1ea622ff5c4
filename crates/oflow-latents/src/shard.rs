//! One-tensor safetensors files written as a stream and read a row at a time.
//!
//! The header (tensor name, dtype, shape, byte range) is known before any latent is computed,
//! so the writer emits it first and appends rows as batches arrive: memory stays at one batch
//! however long the episode. The reader seeks to the rows it is asked for instead of loading
//! the file. Files are plain safetensors; the `safetensors` Python package reads them.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::LatentError;

/// Storage precision of cached latents. Values are always handed out as f32.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum LatentDtype {
    /// 4 bytes per value, exact.
    F32,
    /// 2 bytes per value; DINOv2 features keep about 3 significant digits.
    #[default]
    F16,
}

impl LatentDtype {
    /// Bytes per stored value.
    pub fn size(self) -> usize {
        match self {
            Self::F32 => 4,
            Self::F16 => 2,
        }
    }

    /// The safetensors dtype string.
    pub fn safetensors_name(self) -> &'static str {
        match self {
            Self::F32 => "F32",
            Self::F16 => "F16",
        }
    }

    fn encode(self, values: &[f32], out: &mut Vec<u8>) {
        out.clear();
        match self {
            Self::F32 => out.extend(values.iter().flat_map(|v| v.to_le_bytes())),
            Self::F16 => out.extend(
                values
                    .iter()
                    .flat_map(|v| half::f16::from_f32(*v).to_le_bytes()),
            ),
        }
    }

    fn decode(self, bytes: &[u8], out: &mut Vec<f32>) {
        match self {
            Self::F32 => out.extend(
                bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            ),
            Self::F16 => out.extend(
                bytes
                    .chunks_exact(2)
                    .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()),
            ),
        }
    }
}

impl std::fmt::Display for LatentDtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
        })
    }
}

impl std::str::FromStr for LatentDtype {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Self::F32),
            "f16" => Ok(Self::F16),
            other => Err(format!(
                "unknown latent dtype '{other}': expected f32 or f16"
            )),
        }
    }
}

#[derive(Serialize, Deserialize)]
struct TensorEntry {
    dtype: String,
    shape: Vec<usize>,
    data_offsets: [u64; 2],
}

fn shard_err(path: &Path, message: impl Into<String>) -> LatentError {
    LatentError::Shard {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> LatentError + '_ {
    move |source| LatentError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Streams the rows of one tensor into a new safetensors file.
pub struct ShardWriter {
    path: PathBuf,
    file: BufWriter<File>,
    dtype: LatentDtype,
    expected_values: usize,
    written_values: usize,
    scratch: Vec<u8>,
}

impl ShardWriter {
    /// Create `path` holding tensor `name` of `shape`; the caller then pushes exactly
    /// `shape.iter().product()` values.
    pub fn create(
        path: &Path,
        name: &str,
        shape: &[usize],
        dtype: LatentDtype,
        metadata: &BTreeMap<String, String>,
    ) -> Result<Self, LatentError> {
        let values: usize = shape.iter().product();
        let bytes = (values * dtype.size()) as u64;
        let mut header = serde_json::Map::new();
        header.insert(
            name.to_string(),
            serde_json::to_value(TensorEntry {
                dtype: dtype.safetensors_name().into(),
                shape: shape.to_vec(),
                data_offsets: [0, bytes],
            })
            .expect("entry serializes"),
        );
        if !metadata.is_empty() {
            header.insert(
                "__metadata__".into(),
                serde_json::to_value(metadata).expect("metadata serializes"),
            );
        }
        let mut text = serde_json::to_string(&header).expect("header serializes");
        // The data section starts 8-byte aligned, as the format recommends.
        while !(8 + text.len()).is_multiple_of(8) {
            text.push(' ');
        }
        let file = File::create(path).map_err(io_err(path))?;
        let mut file = BufWriter::with_capacity(1 << 20, file);
        file.write_all(&(text.len() as u64).to_le_bytes())
            .and_then(|_| file.write_all(text.as_bytes()))
            .map_err(io_err(path))?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
            dtype,
            expected_values: values,
            written_values: 0,
            scratch: Vec::new(),
        })
    }

    /// Append values (row-major continuation of the tensor).
    pub fn push(&mut self, values: &[f32]) -> Result<(), LatentError> {
        if self.written_values + values.len() > self.expected_values {
            return Err(shard_err(
                &self.path,
                format!(
                    "more values than the declared {} (got {} so far)",
                    self.expected_values,
                    self.written_values + values.len()
                ),
            ));
        }
        self.dtype.encode(values, &mut self.scratch);
        self.file
            .write_all(&self.scratch)
            .map_err(io_err(&self.path))?;
        self.written_values += values.len();
        Ok(())
    }

    /// Check the tensor is complete, flush and fsync.
    pub fn finish(self) -> Result<(), LatentError> {
        if self.written_values != self.expected_values {
            return Err(shard_err(
                &self.path,
                format!(
                    "{} values written, the header declares {}",
                    self.written_values, self.expected_values
                ),
            ));
        }
        let file = self.file.into_inner().map_err(|e| LatentError::Io {
            path: self.path.clone(),
            source: e.into_error(),
        })?;
        file.sync_all().map_err(io_err(&self.path))
    }
}

/// Reads rows of one tensor of a safetensors file without loading the file.
#[derive(Debug)]
pub struct ShardReader {
    path: PathBuf,
    file: File,
    shape: Vec<usize>,
    dtype: LatentDtype,
    data_start: u64,
    metadata: BTreeMap<String, String>,
    scratch: Vec<u8>,
}

/// Headers larger than this are refused rather than allocated.
const MAX_HEADER_BYTES: u64 = 100 << 20;

impl ShardReader {
    /// Open `path` and locate tensor `name`; the file size must match the header.
    pub fn open(path: &Path, name: &str) -> Result<Self, LatentError> {
        let mut file = File::open(path).map_err(io_err(path))?;
        let file_len = file.metadata().map_err(io_err(path))?.len();
        let mut len = [0u8; 8];
        file.read_exact(&mut len)
            .map_err(|_| shard_err(path, "shorter than a safetensors header: truncated?"))?;
        let header_len = u64::from_le_bytes(len);
        if header_len > MAX_HEADER_BYTES || 8 + header_len > file_len {
            return Err(shard_err(
                path,
                format!(
                    "header length {header_len} does not fit the {file_len}-byte file: truncated or not safetensors"
                ),
            ));
        }
        let mut header = vec![0u8; header_len as usize];
        file.read_exact(&mut header).map_err(io_err(path))?;
        let header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&header)
            .map_err(|e| shard_err(path, format!("header is not valid JSON: {e}")))?;
        let metadata = match header.get("__metadata__") {
            Some(m) => oflow_core::config::from_json_value(m.clone())
                .map_err(|e| shard_err(path, format!("__metadata__: {e}")))?,
            None => BTreeMap::new(),
        };
        let names: Vec<&str> = header
            .keys()
            .map(String::as_str)
            .filter(|k| *k != "__metadata__")
            .collect();
        let entry = header.get(name).ok_or_else(|| {
            shard_err(
                path,
                format!("no tensor '{name}' (has: {})", names.join(", ")),
            )
        })?;
        let entry: TensorEntry = oflow_core::config::from_json_value(entry.clone())
            .map_err(|e| shard_err(path, format!("tensor '{name}': {e}")))?;
        let dtype = match entry.dtype.as_str() {
            "F32" => LatentDtype::F32,
            "F16" => LatentDtype::F16,
            other => {
                return Err(shard_err(
                    path,
                    format!("tensor '{name}' has dtype {other}, expected F32 or F16"),
                ));
            }
        };
        let bytes = (entry.shape.iter().product::<usize>() * dtype.size()) as u64;
        let data_start = 8 + header_len;
        if entry.data_offsets[1] - entry.data_offsets[0] != bytes {
            return Err(shard_err(
                path,
                format!(
                    "tensor '{name}' of shape {:?} needs {bytes} bytes, data_offsets span {}",
                    entry.shape,
                    entry.data_offsets[1].saturating_sub(entry.data_offsets[0])
                ),
            ));
        }
        if data_start + entry.data_offsets[1] > file_len {
            return Err(shard_err(
                path,
                format!(
                    "file has {file_len} bytes but tensor '{name}' ends at byte {}: truncated",
                    data_start + entry.data_offsets[1]
                ),
            ));
        }
        Ok(Self {
            path: path.to_path_buf(),
            file,
            shape: entry.shape,
            dtype,
            data_start: data_start + entry.data_offsets[0],
            metadata,
            scratch: Vec::new(),
        })
    }

    /// The tensor's shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Storage dtype.
    pub fn dtype(&self) -> LatentDtype {
        self.dtype
    }

    /// The file's `__metadata__`.
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// Values per row (product of all dimensions but the first).
    pub fn row_len(&self) -> usize {
        self.shape.iter().skip(1).product()
    }

    /// Append rows `first..first + count` (as f32) to `out`.
    pub fn read_rows(
        &mut self,
        first: usize,
        count: usize,
        out: &mut Vec<f32>,
    ) -> Result<(), LatentError> {
        let rows = self.shape.first().copied().unwrap_or(0);
        if first + count > rows {
            return Err(shard_err(
                &self.path,
                format!(
                    "rows {first}..{} requested, the tensor has {rows}",
                    first + count
                ),
            ));
        }
        let row_bytes = self.row_len() * self.dtype.size();
        self.scratch.resize(count * row_bytes, 0);
        self.file
            .seek(SeekFrom::Start(
                self.data_start + (first * row_bytes) as u64,
            ))
            .and_then(|_| self.file.read_exact(&mut self.scratch))
            .map_err(io_err(&self.path))?;
        self.dtype.decode(&self.scratch, out);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streamed_shards_are_standard_safetensors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.safetensors");
        let meta = BTreeMap::from([("oflow.kind".to_string(), "latents".to_string())]);
        let values: Vec<f32> = (0..24).map(|v| v as f32 * 0.5 - 3.0).collect();
        for dtype in [LatentDtype::F32, LatentDtype::F16] {
            let mut w = ShardWriter::create(&path, "latents", &[4, 3, 2], dtype, &meta).unwrap();
            w.push(&values[..6]).unwrap();
            w.push(&values[6..]).unwrap();
            w.finish().unwrap();

            let bytes = std::fs::read(&path).unwrap();
            let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            assert_eq!(st.tensor("latents").unwrap().shape(), &[4, 3, 2]);

            let mut r = ShardReader::open(&path, "latents").unwrap();
            assert_eq!(r.metadata()["oflow.kind"], "latents");
            let mut out = Vec::new();
            r.read_rows(1, 2, &mut out).unwrap();
            // Every value here is exactly representable in f16.
            assert_eq!(out, values[6..18].to_vec(), "{dtype:?}");
            assert!(r.read_rows(3, 2, &mut out).is_err());
        }
    }

    #[test]
    fn incomplete_and_truncated_shards_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.safetensors");
        let mut w = ShardWriter::create(
            &path,
            "latents",
            &[2, 2],
            LatentDtype::F32,
            &BTreeMap::new(),
        )
        .unwrap();
        w.push(&[1.0, 2.0, 3.0]).unwrap();
        let err = w.finish().unwrap_err().to_string();
        assert!(
            err.contains("3 values written") && err.contains("x.safetensors"),
            "{err}"
        );
        assert!(
            ShardReader::open(&path, "latents")
                .unwrap_err()
                .to_string()
                .contains("truncated")
        );
        std::fs::write(&path, b"abc").unwrap();
        assert!(
            ShardReader::open(&path, "latents")
                .unwrap_err()
                .to_string()
                .contains("truncated")
        );
    }
}
