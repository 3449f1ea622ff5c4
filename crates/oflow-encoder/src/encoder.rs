//! Encoder selection (the `[encoder]` TOML table every config uses) and the encoder identity
//! recorded in caches and checkpoints.
//!
//! ```toml
//! [encoder]
//! kind = "dinov2"                 # a Hugging Face folder: config.json + model.safetensors
//! weights = "/models/dinov2-with-registers-base"
//! # preprocess = { shortest_edge = 256, crop = [224, 224] }   (the default)
//! ```
//! or `kind = "pixel-patch"`, `patch = 14`, `dim = 64`, `seed = 0` for the training-free
//! fallback.

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::dinov2::{Dinov2, Dinov2Config};
use crate::pixel_patch::{PixelPatchConfig, PixelPatchEncoder};
use crate::preprocess::{PreprocessConfig, RgbRef};
use crate::{EncoderError, load_hf_dir};

/// Which encoder, with its settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum EncoderSpec {
    /// DINOv2 (with or without registers) from a local Hugging Face folder.
    Dinov2 {
        /// Folder with `config.json` and `model.safetensors`.
        weights: PathBuf,
        /// Image preprocessing (default: the hub's `BitImageProcessor` settings).
        #[serde(default)]
        preprocess: PreprocessConfig,
    },
    /// The training-free fallback.
    PixelPatch(PixelPatchConfig),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EncoderFile {
    encoder: EncoderSpec,
}

impl EncoderSpec {
    /// Parse a TOML document holding an `[encoder]` table; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &Path) -> Result<Self, EncoderError> {
        let file: EncoderFile = toml::from_str(text).map_err(|e| {
            EncoderError::Config(format!(
                "{}: {}",
                origin.display(),
                e.to_string()
                    .split_whitespace()
                    .collect::<Vec<_>>()
                    .join(" ")
            ))
        })?;
        Ok(file.encoder)
    }

    /// Read an encoder TOML file. A relative `weights` path is taken relative to the file's
    /// folder, as cargo does with paths in manifests, so configs work from any directory.
    pub fn from_file(path: &Path) -> Result<Self, EncoderError> {
        let text = std::fs::read_to_string(path).map_err(|e| EncoderError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let mut spec = Self::from_toml(&text, path)?;
        spec.resolve_paths(path.parent().unwrap_or(Path::new("")));
        Ok(spec)
    }

    /// Make a relative `weights` path relative to `base` (the folder of the file that named it).
    pub fn resolve_paths(&mut self, base: &Path) {
        if let Self::Dinov2 { weights, .. } = self
            && weights.is_relative()
        {
            *weights = base.join(&*weights);
        }
    }
}

/// What produced a set of latents: enough to refuse latents from another encoder.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EncoderIdentity {
    /// `dinov2` or `pixel-patch`.
    pub kind: String,
    /// Human-readable name for reports (the fallback says it is not DINOv2).
    pub label: String,
    /// Architecture / projection settings as JSON.
    pub config: String,
    /// SHA-256 of the weights file (DINOv2 only).
    pub weights_sha256: Option<String>,
    /// Preprocessing settings as JSON.
    pub preprocess: String,
}

impl EncoderIdentity {
    /// One hash over every field, for comparisons and file names.
    pub fn digest(&self) -> String {
        let text = serde_json::to_string(self).expect("identity serializes");
        oflow_core::artifact::sha256_bytes(text.as_bytes())
    }
}

/// A ready encoder: images in, patch tokens out.
pub enum ImageEncoder {
    /// DINOv2.
    Dinov2 {
        /// The model.
        model: Box<Dinov2>,
        /// Its architecture.
        config: Dinov2Config,
        /// Its preprocessing.
        preprocess: PreprocessConfig,
        /// Identity (weights hash included).
        identity: EncoderIdentity,
    },
    /// The fallback.
    PixelPatch(Box<PixelPatchEncoder>, EncoderIdentity),
}

impl ImageEncoder {
    /// Load or build the encoder a spec names.
    pub fn from_spec(spec: &EncoderSpec, device: &Device) -> Result<Self, EncoderError> {
        match spec {
            EncoderSpec::Dinov2 {
                weights,
                preprocess,
            } => {
                let (config, model) = load_hf_dir(weights, device)?;
                let file = weights.join("model.safetensors");
                let sha =
                    oflow_core::artifact::sha256_file(&file).map_err(|e| EncoderError::Io {
                        path: file.clone(),
                        message: e.to_string(),
                    })?;
                let identity = EncoderIdentity {
                    kind: "dinov2".into(),
                    label: format!(
                        "{} (D={}, {} layers, {} registers)",
                        config.model_type,
                        config.hidden_size,
                        config.num_hidden_layers,
                        config.num_register_tokens
                    ),
                    config: serde_json::to_string(&config).expect("config serializes"),
                    weights_sha256: Some(sha),
                    preprocess: serde_json::to_string(preprocess).expect("preprocess serializes"),
                };
                Ok(Self::Dinov2 {
                    model: Box::new(model),
                    config,
                    preprocess: preprocess.clone(),
                    identity,
                })
            }
            EncoderSpec::PixelPatch(config) => {
                let identity = EncoderIdentity {
                    kind: "pixel-patch".into(),
                    label: PixelPatchEncoder::LABEL.into(),
                    config: serde_json::to_string(config).expect("config serializes"),
                    weights_sha256: None,
                    preprocess: "\"none: pixels / 255\"".into(),
                };
                Ok(Self::PixelPatch(Box::new(config.init(device)?), identity))
            }
        }
    }

    /// Identity for caches and checkpoints.
    pub fn identity(&self) -> &EncoderIdentity {
        match self {
            Self::Dinov2 { identity, .. } | Self::PixelPatch(_, identity) => identity,
        }
    }

    /// Side of one patch in input pixels.
    pub fn patch_size(&self) -> usize {
        match self {
            Self::Dinov2 { config, .. } => config.patch_size,
            Self::PixelPatch(e, _) => e.config().patch,
        }
    }

    /// Feature width of the patch tokens.
    pub fn dim(&self) -> usize {
        match self {
            Self::Dinov2 { config, .. } => config.hidden_size,
            Self::PixelPatch(e, _) => e.output_dim(),
        }
    }

    /// The 8-bit image the model sees after resize and crop (for figures next to features).
    pub fn view(&self, image: RgbRef<'_>) -> Result<(u32, u32, Vec<u8>), EncoderError> {
        match self {
            Self::Dinov2 { preprocess, .. } => preprocess
                .resize_and_crop(image)
                .map_err(|e| EncoderError::Config(e.to_string())),
            Self::PixelPatch(..) => Ok((image.width, image.height, image.data.to_vec())),
        }
    }

    /// Model input for a batch of images: `[B, 3, H, W]` (all images must preprocess to the
    /// same size).
    pub fn pixels(
        &self,
        images: &[RgbRef<'_>],
        device: &Device,
    ) -> Result<Tensor<4>, EncoderError> {
        let mut data = Vec::new();
        let mut size = None;
        for image in images {
            let (w, h, values) = match self {
                Self::Dinov2 { preprocess, .. } => preprocess
                    .pixel_values(*image)
                    .map_err(|e| EncoderError::Config(e.to_string()))?,
                Self::PixelPatch(..) => {
                    let plane = (image.width * image.height) as usize;
                    if image.data.len() != plane * 3 {
                        return Err(EncoderError::Config(format!(
                            "image buffer has {} bytes, expected {} for {}x{} RGB",
                            image.data.len(),
                            plane * 3,
                            image.width,
                            image.height
                        )));
                    }
                    let mut v = vec![0f32; plane * 3];
                    for (p, px) in image.data.chunks_exact(3).enumerate() {
                        for c in 0..3 {
                            v[c * plane + p] = px[c] as f32 / 255.0;
                        }
                    }
                    (image.width, image.height, v)
                }
            };
            match size {
                None => size = Some((w, h)),
                Some(s) if s != (w, h) => {
                    return Err(EncoderError::Config(format!(
                        "images of one batch preprocess to different sizes: {}x{} and {w}x{h}",
                        s.0, s.1
                    )));
                }
                _ => {}
            }
            data.extend(values);
        }
        let (w, h) = size.ok_or_else(|| EncoderError::Config("no images given".into()))?;
        Ok(Tensor::from_data(
            TensorData::new(data, [images.len(), 3, h as usize, w as usize]),
            device,
        ))
    }

    /// Patch tokens `[B, N, C]` of preprocessed pixels.
    pub fn patch_tokens(&self, pixels: Tensor<4>) -> Result<Tensor<3>, EncoderError> {
        match self {
            Self::Dinov2 { model, .. } => Ok(model.patch_tokens(model.forward(pixels)?)),
            Self::PixelPatch(e, _) => e.forward(pixels),
        }
    }

    /// Images to patch tokens `[B, N, C]`.
    pub fn encode(
        &self,
        images: &[RgbRef<'_>],
        device: &Device,
    ) -> Result<Tensor<3>, EncoderError> {
        self.patch_tokens(self.pixels(images, device)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_refuse_unknown_kinds() {
        let spec = EncoderSpec::from_toml(
            "[encoder]\nkind = \"pixel-patch\"\npatch = 14\ndim = 32\n",
            Path::new("e.toml"),
        )
        .unwrap();
        assert_eq!(
            spec,
            EncoderSpec::PixelPatch(PixelPatchConfig {
                patch: 14,
                dim: 32,
                seed: 0,
                position_dim: 0,
                position_scale: 1.0,
                cells: 0,
            })
        );
        let spec = EncoderSpec::from_toml(
            "[encoder]\nkind = \"dinov2\"\nweights = \"w\"\n",
            Path::new("e.toml"),
        )
        .unwrap();
        assert!(
            matches!(spec, EncoderSpec::Dinov2 { ref preprocess, .. } if *preprocess == PreprocessConfig::default())
        );
        let err = EncoderSpec::from_toml("[encoder]\nkind = \"clip\"\n", Path::new("bad.toml"))
            .unwrap_err();
        assert!(
            err.to_string().contains("bad.toml") && err.to_string().contains("clip"),
            "{err}"
        );
    }

    #[test]
    fn identities_differ_between_encoders() {
        let device = Device::flex();
        let a = ImageEncoder::from_spec(
            &EncoderSpec::PixelPatch(PixelPatchConfig::default()),
            &device,
        )
        .unwrap();
        let b = ImageEncoder::from_spec(
            &EncoderSpec::PixelPatch(PixelPatchConfig {
                seed: 3,
                ..Default::default()
            }),
            &device,
        )
        .unwrap();
        assert_ne!(a.identity().digest(), b.identity().digest());
        assert!(a.identity().label.contains("not DINOv2"));
        let img = vec![128u8; 28 * 28 * 3];
        let tokens = a
            .encode(
                &[RgbRef {
                    width: 28,
                    height: 28,
                    data: &img,
                }],
                &device,
            )
            .unwrap();
        assert_eq!(tokens.dims(), [1, 4, 64]);
    }
}
