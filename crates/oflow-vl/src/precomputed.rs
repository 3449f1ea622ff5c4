//! Backbone tokens computed elsewhere (e.g. Eagle 2.5 in Python), one row per dataset frame.
//!
//! File layout (safetensors): `vl_tokens` `[N, T, V]` f32 and `vl_mask` `[N, T]` u8
//! (1 = real token); optional `__metadata__` is kept for the caller (which backbone, which
//! layer). Rows are addressed by the dataset's global frame index. [`Precomputed::new`] and
//! [`Precomputed::save`] write the same layout (how the trainer caches GR00T's features).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::tensor::{Bool, Device, Tensor, TensorData};
use safetensors::{Dtype, SafeTensors};

use crate::{VlError, VlTokens};

/// Precomputed ψ tokens held in memory.
#[derive(Debug, Clone)]
pub struct Precomputed {
    path: PathBuf,
    shape: [usize; 3],
    tokens: Vec<f32>,
    mask: Vec<bool>,
    metadata: HashMap<String, String>,
}

impl Precomputed {
    /// Read a token file, checking names, dtypes and shapes.
    pub fn open(path: &Path) -> Result<Self, VlError> {
        let err = |message: String| VlError::File {
            path: path.to_path_buf(),
            message,
        };
        let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
        let (_, header) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| err(format!("not a safetensors file: {e}")))?;
        let file = SafeTensors::deserialize(&bytes)
            .map_err(|e| err(format!("not a safetensors file: {e}")))?;
        let tokens = file
            .tensor("vl_tokens")
            .map_err(|_| err("no tensor 'vl_tokens' [N, T, V] (f32)".into()))?;
        let shape: [usize; 3] = tokens.shape().try_into().map_err(|_| {
            err(format!(
                "'vl_tokens' has shape {:?}, expected [N, T, V]",
                tokens.shape()
            ))
        })?;
        if tokens.dtype() != Dtype::F32 {
            return Err(err(format!(
                "'vl_tokens' is {:?}, expected F32",
                tokens.dtype()
            )));
        }
        let mask = file
            .tensor("vl_mask")
            .map_err(|_| err("no tensor 'vl_mask' [N, T] (u8, 1 = real token)".into()))?;
        if mask.dtype() != Dtype::U8 || mask.shape() != [shape[0], shape[1]] {
            return Err(err(format!(
                "'vl_mask' is {:?} {:?}, expected U8 [{}, {}]",
                mask.dtype(),
                mask.shape(),
                shape[0],
                shape[1]
            )));
        }
        Ok(Self {
            path: path.to_path_buf(),
            shape,
            tokens: tokens
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            mask: mask.data().iter().map(|m| *m != 0).collect(),
            metadata: header.metadata().clone().unwrap_or_default(),
        })
    }

    /// Tokens held in memory, to be written to `path` by [`Self::save`]: `tokens` is
    /// `[N, T, V]` row-major, `mask` `[N, T]`.
    pub fn new(
        path: &Path,
        shape: [usize; 3],
        tokens: Vec<f32>,
        mask: Vec<bool>,
        metadata: HashMap<String, String>,
    ) -> Result<Self, VlError> {
        let [n, t, v] = shape;
        if tokens.len() != n * t * v || mask.len() != n * t {
            return Err(VlError::Shape(format!(
                "{}: {} token values and {} mask values for shape [{n}, {t}, {v}]",
                path.display(),
                tokens.len(),
                mask.len()
            )));
        }
        Ok(Self {
            path: path.to_path_buf(),
            shape,
            tokens,
            mask,
            metadata,
        })
    }

    /// Write the file (atomically: a reader finds the old file or the whole new one).
    pub fn save(&self) -> Result<(), VlError> {
        let [n, t, v] = self.shape;
        let tokens: Vec<u8> = self.tokens.iter().flat_map(|x| x.to_le_bytes()).collect();
        let mask: Vec<u8> = self.mask.iter().map(|&m| m as u8).collect();
        let err = |message: String| VlError::File {
            path: self.path.clone(),
            message,
        };
        let views = [
            (
                "vl_tokens",
                safetensors::tensor::TensorView::new(Dtype::F32, vec![n, t, v], &tokens)
                    .map_err(|e| err(e.to_string()))?,
            ),
            (
                "vl_mask",
                safetensors::tensor::TensorView::new(Dtype::U8, vec![n, t], &mask)
                    .map_err(|e| err(e.to_string()))?,
            ),
        ];
        let bytes = safetensors::serialize(views, Some(self.metadata.clone()))
            .map_err(|e| err(e.to_string()))?;
        oflow_core::artifact::write_atomic(&self.path, &bytes).map_err(|e| err(e.to_string()))
    }

    /// The file it was read from or is written to.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// `[N, T, V]`.
    pub fn shape(&self) -> [usize; 3] {
        self.shape
    }

    /// The file's `__metadata__`.
    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.metadata
    }

    /// The tokens of the given frames.
    ///
    /// # Shapes
    /// `frames.len() = B` → tokens `[B, T, V]`, mask `[B, T]`.
    pub fn batch(&self, frames: &[usize], device: &Device) -> Result<VlTokens, VlError> {
        let [n, t, v] = self.shape;
        let mut tokens = Vec::with_capacity(frames.len() * t * v);
        let mut mask = Vec::with_capacity(frames.len() * t);
        for &f in frames {
            if f >= n {
                return Err(VlError::File {
                    path: self.path.clone(),
                    message: format!("frame {f} asked for, the file holds {n} frames"),
                });
            }
            tokens.extend_from_slice(&self.tokens[f * t * v..(f + 1) * t * v]);
            mask.extend_from_slice(&self.mask[f * t..(f + 1) * t]);
        }
        let b = frames.len();
        Ok(VlTokens {
            tokens: Tensor::from_data(TensorData::new(tokens, [b, t, v]), device),
            mask: Tensor::<2, Bool>::from_data(TensorData::new(mask, [b, t]), device),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::tensor::TensorView;

    fn write(path: &Path, tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)>) {
        let views: Vec<(String, TensorView)> = tensors
            .iter()
            .map(|(n, d, s, b)| (n.to_string(), TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        let meta = HashMap::from([("backbone".to_string(), "eagle2.5 layer 12".to_string())]);
        std::fs::write(path, safetensors::serialize(views, Some(meta)).unwrap()).unwrap();
    }

    #[test]
    fn reads_rows_by_frame_and_refuses_bad_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("psi.safetensors");
        let tokens: Vec<u8> = (0..3 * 2 * 4)
            .flat_map(|i| (i as f32).to_le_bytes())
            .collect();
        write(
            &path,
            vec![
                ("vl_tokens", Dtype::F32, vec![3, 2, 4], tokens.clone()),
                ("vl_mask", Dtype::U8, vec![3, 2], vec![1, 1, 1, 0, 1, 1]),
            ],
        );
        let vl = Precomputed::open(&path).unwrap();
        assert_eq!(vl.shape(), [3, 2, 4]);
        assert_eq!(vl.metadata()["backbone"], "eagle2.5 layer 12");
        let out = vl.batch(&[1, 1], &Device::flex()).unwrap();
        let t: Vec<f32> = out.tokens.into_data().try_to_vec().unwrap();
        assert_eq!(&t[..8], &[8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0]);
        let m: Vec<bool> = out.mask.into_data().try_to_vec().unwrap();
        assert_eq!(m, vec![true, false, true, false]);
        let err = vl.batch(&[3], &Device::flex()).unwrap_err().to_string();
        assert!(
            err.contains("frame 3") && err.contains("psi.safetensors"),
            "{err}"
        );

        // What `new` + `save` write, `open` reads back.
        let copy = dir.path().join("copy.safetensors");
        let mask = vec![true, true, true, false, true, true];
        let values: Vec<f32> = (0..24).map(|i| i as f32).collect();
        let written = Precomputed::new(
            &copy,
            [3, 2, 4],
            values.clone(),
            mask.clone(),
            HashMap::from([("k".to_string(), "v".to_string())]),
        )
        .unwrap();
        written.save().unwrap();
        let back = Precomputed::open(&copy).unwrap();
        assert_eq!(
            (back.shape(), &back.tokens, &back.mask),
            ([3, 2, 4], &values, &mask)
        );
        assert_eq!(back.metadata()["k"], "v");
        let err = Precomputed::new(&copy, [3, 2, 5], values, mask, HashMap::new())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("copy.safetensors") && err.contains("[3, 2, 5]"),
            "{err}"
        );

        let bad = dir.path().join("bad.safetensors");
        write(&bad, vec![("vl_tokens", Dtype::F32, vec![3, 2, 4], tokens)]);
        let err = Precomputed::open(&bad).unwrap_err().to_string();
        assert!(
            err.contains("bad.safetensors") && err.contains("vl_mask"),
            "{err}"
        );
    }
}
