//! GR00T N1.5's backbone as a policy uses it: camera images and instructions in, ψ tokens
//! (`backbone_features` with their attention mask) out, from a GR00T checkpoint folder and an
//! Eagle processor folder that are named by path and pinned by the SHA-256 of every file the
//! features depend on.
//!
//! [`GrootBackboneSpec`] is what a policy records (serde); [`GrootBackbone`] is the loaded
//! model with its processor. What it does not do: cache features per dataset (the trainer
//! does).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::weights::checkpoint_files;
use crate::{EagleBackbone, EagleConfig, EagleProcessor, VlError, VlTokens, load_groot_backbone};

/// Files of the Eagle processor folder that the features depend on, where present: the model
/// config, the tokenizer and the processor settings.
const EAGLE_FILES: &[&str] = &[
    "config.json",
    "vocab.json",
    "merges.txt",
    "tokenizer_config.json",
    "tokenizer.json",
    "added_tokens.json",
    "special_tokens_map.json",
    "preprocessor_config.json",
    "processor_config.json",
    "chat_template.json",
    "chat_template.jinja",
];

/// Which GR00T N1.5 backbone a policy reads: the two folders and the SHA-256 of each file
/// the features depend on, keyed `checkpoint/NAME` (the GR00T `config.json`, the shard index
/// and every shard) and `eagle/NAME` (see `EAGLE_FILES` in the source).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GrootBackboneSpec {
    /// The GR00T N1.5 checkpoint folder (`config.json` with `backbone_cfg`, and
    /// `model.safetensors.index.json` with its shards, or `model.safetensors`).
    pub checkpoint: PathBuf,
    /// The Eagle 2.5 processor folder (its `config.json`, tokenizer and processor files).
    pub eagle: PathBuf,
    /// `checkpoint/NAME` or `eagle/NAME` → SHA-256 (lowercase hex).
    #[serde(default)]
    pub files: BTreeMap<String, String>,
}

/// Every file of the two folders that the features depend on, keyed as in
/// [`GrootBackboneSpec::files`].
fn identity_files(checkpoint: &Path, eagle: &Path) -> Result<Vec<(String, PathBuf)>, VlError> {
    let mut files = vec![(
        "checkpoint/config.json".to_string(),
        checkpoint.join("config.json"),
    )];
    let index = checkpoint.join("model.safetensors.index.json");
    if index.is_file() {
        files.push(("checkpoint/model.safetensors.index.json".to_string(), index));
    }
    for shard in checkpoint_files(checkpoint)? {
        let name = shard.file_name().unwrap_or_default().to_string_lossy();
        files.push((format!("checkpoint/{name}"), shard.clone()));
    }
    for name in EAGLE_FILES {
        let path = eagle.join(name);
        if path.is_file() {
            files.push((format!("eagle/{name}"), path));
        }
    }
    if let Some((_, missing)) = files.iter().find(|(_, p)| !p.is_file()) {
        return Err(VlError::File {
            path: missing.clone(),
            message: "missing: a GR00T N1.5 checkpoint folder holds config.json with backbone_cfg"
                .into(),
        });
    }
    Ok(files)
}

fn sha256(path: &Path) -> Result<String, VlError> {
    oflow_core::artifact::sha256_file(path).map_err(|e| VlError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

impl GrootBackboneSpec {
    /// Hash the files of `checkpoint` and `eagle` (paths kept as given).
    pub fn of(checkpoint: &Path, eagle: &Path) -> Result<Self, VlError> {
        let mut files = BTreeMap::new();
        for (key, path) in identity_files(checkpoint, eagle)? {
            files.insert(key, sha256(&path)?);
        }
        Ok(Self {
            checkpoint: checkpoint.to_path_buf(),
            eagle: eagle.to_path_buf(),
            files,
        })
    }

    /// Make relative folder paths relative to `base` (a policy file's folder).
    pub fn resolve_paths(&mut self, base: &Path) {
        for dir in [&mut self.checkpoint, &mut self.eagle] {
            if dir.is_relative() {
                *dir = base.join(&*dir);
            }
        }
    }

    /// Check that the folders hold exactly the recorded files with the recorded hashes; the
    /// first difference is named (file, recorded and found hash).
    pub fn verify(&self) -> Result<(), VlError> {
        let found = identity_files(&self.checkpoint, &self.eagle)?;
        for (key, path) in &found {
            let Some(recorded) = self.files.get(key) else {
                return Err(VlError::File {
                    path: path.clone(),
                    message: format!(
                        "is not among the backbone files the policy was trained with ({}); \
                         these folders hold another checkpoint",
                        self.files.keys().cloned().collect::<Vec<_>>().join(", ")
                    ),
                });
            };
            let sha = sha256(path)?;
            if &sha != recorded {
                return Err(VlError::File {
                    path: path.clone(),
                    message: format!(
                        "has sha256 {sha}, the policy was trained with {key} of sha256 {recorded}"
                    ),
                });
            }
        }
        if let Some(key) = self
            .files
            .keys()
            .find(|k| !found.iter().any(|(f, _)| f == *k))
        {
            let (root, name) = key.split_once('/').unwrap_or(("", key));
            let dir = if root == "eagle" {
                &self.eagle
            } else {
                &self.checkpoint
            };
            return Err(VlError::File {
                path: dir.join(name),
                message: format!("missing: the policy was trained with {key}"),
            });
        }
        Ok(())
    }

    /// One digest of every recorded file hash (what caches of the features are keyed by).
    pub fn digest(&self) -> String {
        let text = serde_json::to_string(&self.files).expect("a map of strings serializes");
        oflow_core::artifact::sha256_bytes(text.as_bytes())
    }
}

/// An 8-bit RGB image, `height × width × 3` bytes, row-major.
#[derive(Debug, Clone, Copy)]
pub struct RgbImage<'a> {
    /// The pixels.
    pub rgb: &'a [u8],
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
}

/// The loaded backbone and its processor.
pub struct GrootBackbone {
    spec: GrootBackboneSpec,
    config: EagleConfig,
    model: EagleBackbone,
    processor: EagleProcessor,
}

impl std::fmt::Debug for GrootBackbone {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GrootBackbone")
            .field("checkpoint", &self.spec.checkpoint)
            .field("eagle", &self.spec.eagle)
            .field("width", &self.width())
            .finish()
    }
}

impl GrootBackbone {
    /// Check `spec`'s files ([`GrootBackboneSpec::verify`]) and load the backbone and the
    /// processor from its folders.
    pub fn load(spec: &GrootBackboneSpec, device: &Device) -> Result<Self, VlError> {
        spec.verify()?;
        let (config, model) = load_groot_backbone(&spec.checkpoint, &spec.eagle, device)?;
        let processor = EagleProcessor::from_dir(&spec.eagle)?;
        Ok(Self {
            spec: spec.clone(),
            config,
            model,
            processor,
        })
    }

    /// What it was loaded from.
    pub fn spec(&self) -> &GrootBackboneSpec {
        &self.spec
    }

    /// The model's configuration.
    pub fn config(&self) -> &EagleConfig {
        &self.config
    }

    /// The processor.
    pub fn processor(&self) -> &EagleProcessor {
        &self.processor
    }

    /// Width of a feature: `backbone_cfg.project_to_dim`, or the decoder's width without it.
    pub fn width(&self) -> usize {
        self.config
            .project_to_dim
            .unwrap_or(self.config.text.hidden_size)
    }

    /// Token count of `instruction`'s prompt with `images` images.
    pub fn prompt_len(&self, instruction: &str, images: usize) -> Result<usize, VlError> {
        Ok(self.processor.input_ids(instruction, images)?.len())
    }

    /// ψ of a batch of observations, each its instruction and its camera images (GR00T
    /// puts every camera of an observation in one prompt, in order): the chat prompts, left
    /// padded to the longest, through the backbone.
    ///
    /// # Shapes
    /// `observations.len() = B` → tokens `[B, T, width]`, mask `[B, T]` (true for real
    /// tokens).
    pub fn encode(
        &self,
        observations: &[(&[RgbImage<'_>], &str)],
        device: &Device,
    ) -> Result<VlTokens, VlError> {
        if observations.is_empty() || observations.iter().any(|(images, _)| images.is_empty()) {
            return Err(VlError::Shape(
                "expected at least one observation, each with at least one image".into(),
            ));
        }
        let [th, tw] = self.processor.tile();
        let count: usize = observations.iter().map(|(images, _)| images.len()).sum();
        let mut pixels = Vec::with_capacity(count * 3 * th * tw);
        for image in observations.iter().flat_map(|(images, _)| images.iter()) {
            pixels.extend(
                self.processor
                    .pixel_values(image.rgb, image.height, image.width)?,
            );
        }
        let samples: Vec<(&str, usize)> = observations
            .iter()
            .map(|(images, text)| (*text, images.len()))
            .collect();
        let inputs = self.processor.batch(&samples)?;
        let [b, t] = inputs.shape;
        let pixel_values =
            Tensor::<4>::from_data(TensorData::new(pixels, [count, 3, th, tw]), device);
        let ids = Tensor::<2, Int>::from_data(TensorData::new(inputs.input_ids, [b, t]), device);
        let mask = Tensor::<2, Int>::from_data(
            TensorData::new(inputs.attention_mask.clone(), [b, t]),
            device,
        );
        let tokens = self.model.features(pixel_values, ids, mask)?;
        let real: Vec<bool> = inputs.attention_mask.iter().map(|m| *m != 0).collect();
        Ok(VlTokens {
            tokens,
            mask: Tensor::<2, Bool>::from_data(TensorData::new(real, [b, t]), device),
        })
    }
}
