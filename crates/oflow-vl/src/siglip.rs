//! SigLIP's vision transformer as in Hugging Face transformers (`SiglipVisionModel`), the
//! image tower of GR00T N1.5's Eagle 2.5 backbone: 224 px, patch 14 → 256 tokens, width 1152,
//! 27 layers, 16 heads, MLP 4304 with tanh-GELU, LayerNorm eps 1e-6, learned position
//! embeddings and the final `post_layernorm`. The attention-pooling head is not built (Eagle
//! uses the token sequence), and its tensors are ignored when a checkpoint has them.
//!
//! The struct tree mirrors the checkpoint key tree below the tower's prefix
//! (`embeddings.patch_embedding`, `encoder.layers.N.self_attn.q_proj`, `post_layernorm`, ...),
//! so loading is burn-store's PyTorch adapter plus one prefix remap
//! ([`load_siglip_vision`]): `vision_model.` in a `SiglipVisionModel` file,
//! `vision_model.vision_model.` in an Eagle 2.5 checkpoint, and
//! `backbone.eagle_model.vision_model.vision_model.` in GR00T N1.5's.
//!
//! What it does not do: preprocess images (Eagle's is `(x − 127.5) / 127.5` at 224 × 224),
//! interpolate position embeddings for other sizes (Eagle never asks for it), or run the
//! connector and the language model.

use std::path::PathBuf;

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Embedding, EmbeddingConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::softmax;
use burn::tensor::{DType, Device, Int, Tensor};
use serde::{Deserialize, Serialize};

use crate::VlError;
use crate::weights::load_from_files;
use oflow_nn::activation::gelu_tanh;

/// Architecture hyperparameters: transformers' `SiglipVisionConfig` (a `config.json` of
/// model type `siglip_vision_model`, or the `vision_config` of an Eagle 2.5 config).
/// Defaults are SigLIP-so400m's, the tower GR00T N1.5 uses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiglipVisionConfig {
    /// Token width D (1152).
    pub hidden_size: usize,
    /// MLP width (4304).
    pub intermediate_size: usize,
    /// Encoder layers (27).
    pub num_hidden_layers: usize,
    /// Attention heads (16).
    pub num_attention_heads: usize,
    /// Input channels (3).
    pub num_channels: usize,
    /// Input side S in pixels (224); the tower takes exactly this size.
    pub image_size: usize,
    /// Patch side P (14).
    pub patch_size: usize,
    /// LayerNorm epsilon (1e-6).
    pub layer_norm_eps: f64,
}

impl Default for SiglipVisionConfig {
    fn default() -> Self {
        Self {
            hidden_size: 1152,
            intermediate_size: 4304,
            num_hidden_layers: 27,
            num_attention_heads: 16,
            num_channels: 3,
            image_size: 224,
            patch_size: 14,
            layer_norm_eps: 1e-6,
        }
    }
}

impl SiglipVisionConfig {
    /// Read a transformers `SiglipVisionConfig` as JSON: missing fields take transformers'
    /// own defaults (its class, not so400m's), and anything this implementation would compute
    /// differently (another activation) is refused by field.
    pub fn from_hf_json(value: &serde_json::Value) -> Result<Self, VlError> {
        let bad = |field: &str, what: String| VlError::Config(format!("field '{field}': {what}"));
        let whole = |field: &str, default: usize| -> Result<usize, VlError> {
            match &value[field] {
                serde_json::Value::Null => Ok(default),
                x => x
                    .as_u64()
                    .map(|u| u as usize)
                    .filter(|&u| u > 0)
                    .ok_or_else(|| bad(field, format!("expected a positive integer, found {x}"))),
            }
        };
        let act = value["hidden_act"].as_str().unwrap_or("gelu_pytorch_tanh");
        if act != "gelu_pytorch_tanh" {
            return Err(bad(
                "hidden_act",
                format!("'{act}' is not supported: SigLIP's towers use gelu_pytorch_tanh"),
            ));
        }
        let eps = match &value["layer_norm_eps"] {
            serde_json::Value::Null => 1e-6,
            x => x
                .as_f64()
                .ok_or_else(|| bad("layer_norm_eps", format!("expected a number, found {x}")))?,
        };
        // transformers' SiglipVisionConfig defaults (the base model's).
        let config = Self {
            hidden_size: whole("hidden_size", 768)?,
            intermediate_size: whole("intermediate_size", 3072)?,
            num_hidden_layers: whole("num_hidden_layers", 12)?,
            num_attention_heads: whole("num_attention_heads", 12)?,
            num_channels: whole("num_channels", 3)?,
            image_size: whole("image_size", 224)?,
            patch_size: whole("patch_size", 16)?,
            layer_norm_eps: eps,
        };
        if !config
            .hidden_size
            .is_multiple_of(config.num_attention_heads)
        {
            return Err(bad(
                "num_attention_heads",
                format!(
                    "{} does not divide hidden_size {}",
                    config.num_attention_heads, config.hidden_size
                ),
            ));
        }
        if !config.image_size.is_multiple_of(config.patch_size) {
            return Err(bad(
                "patch_size",
                format!(
                    "{} does not divide image_size {}",
                    config.patch_size, config.image_size
                ),
            ));
        }
        Ok(config)
    }

    /// Tokens per image: `(S / P)²`.
    pub fn num_patches(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }

    /// A tower with untrained parameters (load weights with [`load_siglip_vision`]).
    pub fn init(&self, device: &Device) -> SiglipVisionTransformer {
        let d = self.hidden_size;
        let norm = || {
            LayerNormConfig::new(d)
                .with_epsilon(self.layer_norm_eps)
                .init(device)
        };
        let linear = |i: usize, o: usize| LinearConfig::new(i, o).init(device);
        let layers = (0..self.num_hidden_layers)
            .map(|_| EncoderLayer {
                layer_norm1: norm(),
                self_attn: SelfAttention {
                    q_proj: linear(d, d),
                    k_proj: linear(d, d),
                    v_proj: linear(d, d),
                    out_proj: linear(d, d),
                    num_heads: self.num_attention_heads,
                },
                layer_norm2: norm(),
                mlp: Mlp {
                    fc1: linear(d, self.intermediate_size),
                    fc2: linear(self.intermediate_size, d),
                },
            })
            .collect();
        let p = self.patch_size;
        SiglipVisionTransformer {
            embeddings: Embeddings {
                patch_embedding: Conv2dConfig::new([self.num_channels, d], [p, p])
                    .with_stride([p, p])
                    .init(device),
                position_embedding: EmbeddingConfig::new(self.num_patches(), d).init(device),
            },
            encoder: Encoder { layers },
            post_layernorm: norm(),
            image_size: self.image_size,
            num_channels: self.num_channels,
        }
    }
}

/// `SiglipVisionTransformer`: embeddings, encoder, `post_layernorm`.
#[derive(Module, Debug)]
pub struct SiglipVisionTransformer {
    /// Patch and position embeddings.
    pub embeddings: Embeddings,
    /// Pre-norm transformer layers.
    pub encoder: Encoder,
    /// Final LayerNorm, applied to every token.
    pub post_layernorm: LayerNorm,
    image_size: usize,
    num_channels: usize,
}

/// `embeddings.*`.
#[derive(Module, Debug)]
pub struct Embeddings {
    /// `[D, C, P, P]` conv, stride P, no padding.
    pub patch_embedding: Conv2d,
    /// `[(S/P)², D]`, one row per patch in raster order.
    pub position_embedding: Embedding,
}

/// `encoder.*`.
#[derive(Module, Debug)]
pub struct Encoder {
    /// `encoder.layers.N`.
    pub layers: Vec<EncoderLayer>,
}

/// One pre-norm block: `h += Attn(LN1 h); h += MLP(LN2 h)`.
#[derive(Module, Debug)]
pub struct EncoderLayer {
    /// Pre-attention LayerNorm.
    pub layer_norm1: LayerNorm,
    /// Multi-head self-attention.
    pub self_attn: SelfAttention,
    /// Pre-MLP LayerNorm.
    pub layer_norm2: LayerNorm,
    /// `fc2(gelu_tanh(fc1(x)))`.
    pub mlp: Mlp,
}

/// `self_attn.*`: bidirectional attention with separate q, k, v projections.
#[derive(Module, Debug)]
pub struct SelfAttention {
    /// Query projection.
    pub q_proj: Linear,
    /// Key projection.
    pub k_proj: Linear,
    /// Value projection.
    pub v_proj: Linear,
    /// Output projection.
    pub out_proj: Linear,
    num_heads: usize,
}

/// `mlp.*`.
#[derive(Module, Debug)]
pub struct Mlp {
    /// D → intermediate.
    pub fc1: Linear,
    /// Intermediate → D.
    pub fc2: Linear,
}

impl SelfAttention {
    /// # Shapes
    /// - `x`: `[B, T, D]` → `[B, T, D]`
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, t, d] = x.dims();
        let h = self.num_heads;
        let hd = d / h;
        let split = |y: Tensor<3>| y.reshape([b, t, h, hd]).swap_dims(1, 2);
        let q = split(self.q_proj.forward(x.clone()));
        let k = split(self.k_proj.forward(x.clone()));
        let v = split(self.v_proj.forward(x));
        let scores = q.matmul(k.swap_dims(2, 3)) * (1.0 / (hd as f64).sqrt());
        // The softmax in f32 (transformers' eager attention upcasts it), back in v's dtype.
        let dtype = v.dtype();
        let mixed = softmax(scores.cast(DType::F32), 3)
            .cast(dtype)
            .matmul(v)
            .swap_dims(1, 2)
            .reshape([b, t, d]);
        self.out_proj.forward(mixed)
    }
}

impl EncoderLayer {
    fn forward(&self, h: Tensor<3>) -> Tensor<3> {
        let h = h.clone() + self.self_attn.forward(self.layer_norm1.forward(h));
        let f = self.mlp.fc2.forward(gelu_tanh(
            self.mlp.fc1.forward(self.layer_norm2.forward(h.clone())),
        ));
        h + f
    }
}

impl SiglipVisionTransformer {
    /// Token width D.
    pub fn hidden_size(&self) -> usize {
        self.post_layernorm.gamma.dims()[0]
    }

    /// The `last_hidden_state`: every patch token after `post_layernorm`.
    ///
    /// # Shapes
    /// - `pixel_values`: `[B, C, S, S]`, already normalized (S = the config's `image_size`)
    /// - returns `[B, (S/P)², D]`
    pub fn forward(&self, pixel_values: Tensor<4>) -> Result<Tensor<3>, VlError> {
        let [b, c, height, width] = pixel_values.dims();
        if c != self.num_channels || height != self.image_size || width != self.image_size {
            return Err(VlError::Shape(format!(
                "pixel_values is [{b}, {c}, {height}, {width}]: the SigLIP tower takes \
                 [B, {}, {s}, {s}]",
                self.num_channels,
                s = self.image_size
            )));
        }
        let patches = self.embeddings.patch_embedding.forward(pixel_values);
        let [_, d, gh, gw] = patches.dims();
        let tokens = patches.reshape([b, d, gh * gw]).swap_dims(1, 2);
        let device = tokens.device();
        let positions = Tensor::<1, Int>::arange(0..(gh * gw) as i64, &device).unsqueeze::<2>();
        let mut h = tokens + self.embeddings.position_embedding.forward(positions);
        for layer in &self.encoder.layers {
            h = layer.forward(h);
        }
        Ok(self.post_layernorm.forward(h))
    }
}

/// Build the tower for `config` and load it from `weights` (one safetensors file, or every
/// shard of a checkpoint: [`crate::weights::checkpoint_files`]), whose keys for the tower
/// start with `prefix` (`vision_model.` for a `SiglipVisionModel`,
/// `backbone.eagle_model.vision_model.vision_model.` for GR00T N1.5). Tensors outside the
/// tower (the pooling head, the language model) are ignored; a missing, misshapen or unknown
/// tower tensor is an error naming it. bf16 and f16 tensors are converted to f32.
pub fn load_siglip_vision(
    config: &SiglipVisionConfig,
    weights: &[PathBuf],
    prefix: &str,
    device: &Device,
) -> Result<SiglipVisionTransformer, VlError> {
    let mut model = config.init(device);
    let in_tower = |p: &str| {
        ["embeddings.", "encoder.", "post_layernorm."]
            .iter()
            .any(|s| p.starts_with(s))
    };
    load_from_files(
        &mut model,
        weights,
        prefix,
        "the SigLIP vision tower",
        in_tower,
    )?;
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_take_transformers_defaults_and_refuse_other_activations() {
        let tiny = serde_json::json!({"hidden_size": 32, "num_attention_heads": 4,
            "intermediate_size": 48, "num_hidden_layers": 2, "image_size": 28, "patch_size": 14});
        let config = SiglipVisionConfig::from_hf_json(&tiny).unwrap();
        assert_eq!(config.num_patches(), 4);
        assert_eq!(config.layer_norm_eps, 1e-6);
        let mut relu = tiny.clone();
        relu["hidden_act"] = "relu".into();
        let e = SiglipVisionConfig::from_hf_json(&relu)
            .unwrap_err()
            .to_string();
        assert!(e.contains("hidden_act") && e.contains("relu"), "{e}");
        let mut odd = tiny;
        odd["patch_size"] = 5.into();
        let e = SiglipVisionConfig::from_hf_json(&odd)
            .unwrap_err()
            .to_string();
        assert!(e.contains("5 does not divide image_size 28"), "{e}");
    }

    #[test]
    fn the_tower_refuses_an_image_of_another_size() {
        let device = Device::flex();
        let config = SiglipVisionConfig {
            hidden_size: 8,
            intermediate_size: 16,
            num_hidden_layers: 1,
            num_attention_heads: 2,
            image_size: 28,
            ..Default::default()
        };
        let tower = config.init(&device);
        let ok = tower
            .forward(Tensor::zeros([2, 3, 28, 28], &device))
            .unwrap();
        assert_eq!(ok.dims(), [2, 4, 8]);
        let e = tower
            .forward(Tensor::zeros([1, 3, 42, 42], &device))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("[1, 3, 42, 42]") && e.contains("[B, 3, 28, 28]"),
            "{e}"
        );
    }
}
