//! Qwen3's decoder as in Hugging Face transformers (`Qwen3Model`), the language model of
//! GR00T N1.5's Eagle 2.5 backbone (Qwen3-1.7B with the first 12 of its 28 layers kept):
//! grouped-query attention with RMSNorm on each query and key head before rotary embeddings
//! (rotate-half, θ = 1e6), a SwiGLU MLP, RMSNorm everywhere (eps 1e-6), no biases. The
//! output is the last hidden state after the final norm: what GR00T takes as backbone
//! features.
//!
//! The struct tree mirrors the checkpoint key tree below the model's prefix
//! (`embed_tokens`, `layers.N.self_attn.q_proj`, `layers.N.self_attn.q_norm`, `norm`, ...):
//! `model.` in a `Qwen3ForCausalLM` file, `language_model.model.` in Eagle 2.5's, and
//! `backbone.eagle_model.language_model.model.` in GR00T N1.5's ([`load_qwen3`]).
//!
//! What it does not do: generate text (no LM head, no KV cache), tokenize, or splice image
//! tokens in (callers pass embeddings to [`Qwen3Model::forward_embeddings`] for that).
//! Positions are `0..T` for every row, padding or not, as transformers uses when it is called
//! without `position_ids` (GR00T's call): with left padding the real tokens of a padded row
//! do not start at position 0.

use std::path::PathBuf;

use burn::module::{Module, Param};
use burn::nn::{Embedding, EmbeddingConfig, Linear, LinearConfig};
use burn::tensor::activation::{silu, softmax};
use burn::tensor::{Bool, DType, Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::VlError;
use crate::weights::load_from_files;

/// Architecture hyperparameters from a transformers `Qwen3Config` (a `config.json` of model
/// type `qwen3`, or the `text_config` of an Eagle 2.5 config). Defaults are Qwen3-1.7B's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Qwen3Config {
    /// Vocabulary (151,936).
    pub vocab_size: usize,
    /// Model width D (2048).
    pub hidden_size: usize,
    /// SwiGLU width (6144).
    pub intermediate_size: usize,
    /// Decoder layers built and run (GR00T N1.5 keeps 12 of Qwen3-1.7B's 28).
    pub num_hidden_layers: usize,
    /// Query heads (16).
    pub num_attention_heads: usize,
    /// Key/value heads (8); query heads share them in groups.
    pub num_key_value_heads: usize,
    /// Width of one head (128), its own field in Qwen3 (not D / heads).
    pub head_dim: usize,
    /// RMSNorm epsilon (1e-6).
    pub rms_norm_eps: f64,
    /// Rotary base θ (1e6).
    pub rope_theta: f64,
}

impl Default for Qwen3Config {
    fn default() -> Self {
        Self {
            vocab_size: 151_936,
            hidden_size: 2048,
            intermediate_size: 6144,
            num_hidden_layers: 28,
            num_attention_heads: 16,
            num_key_value_heads: 8,
            head_dim: 128,
            rms_norm_eps: 1e-6,
            rope_theta: 1e6,
        }
    }
}

impl Qwen3Config {
    /// Read a transformers `Qwen3Config` as JSON. Missing sizes take Qwen3-1.7B's values;
    /// what this implementation would compute differently (another activation, attention
    /// biases, sliding windows, rope scaling) is refused by field.
    pub fn from_hf_json(value: &serde_json::Value) -> Result<Self, VlError> {
        let bad = |field: &str, what: String| VlError::Config(format!("field '{field}': {what}"));
        let d = Self::default();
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
        let number = |field: &str, default: f64| -> Result<f64, VlError> {
            match &value[field] {
                serde_json::Value::Null => Ok(default),
                x => x
                    .as_f64()
                    .ok_or_else(|| bad(field, format!("expected a number, found {x}"))),
            }
        };
        let act = value["hidden_act"].as_str().unwrap_or("silu");
        if act != "silu" {
            return Err(bad(
                "hidden_act",
                format!("'{act}' is not supported: Qwen3 uses silu"),
            ));
        }
        for field in ["attention_bias", "use_sliding_window"] {
            if value[field].as_bool() == Some(true) {
                return Err(bad(field, "true is not supported".into()));
            }
        }
        if !value["rope_scaling"].is_null() {
            return Err(bad(
                "rope_scaling",
                format!(
                    "{} is not supported: plain RoPE only",
                    value["rope_scaling"]
                ),
            ));
        }
        let hidden_size = whole("hidden_size", d.hidden_size)?;
        let num_attention_heads = whole("num_attention_heads", d.num_attention_heads)?;
        let config = Self {
            vocab_size: whole("vocab_size", d.vocab_size)?,
            hidden_size,
            intermediate_size: whole("intermediate_size", d.intermediate_size)?,
            num_hidden_layers: whole("num_hidden_layers", d.num_hidden_layers)?,
            num_attention_heads,
            num_key_value_heads: whole("num_key_value_heads", num_attention_heads)?,
            head_dim: whole("head_dim", hidden_size / num_attention_heads)?,
            rms_norm_eps: number("rms_norm_eps", d.rms_norm_eps)?,
            rope_theta: number("rope_theta", d.rope_theta)?,
        };
        if !config
            .num_attention_heads
            .is_multiple_of(config.num_key_value_heads)
        {
            return Err(bad(
                "num_key_value_heads",
                format!(
                    "{} does not divide num_attention_heads {}",
                    config.num_key_value_heads, config.num_attention_heads
                ),
            ));
        }
        if !config.head_dim.is_multiple_of(2) {
            return Err(bad(
                "head_dim",
                format!("{} is odd: rotary embeddings need pairs", config.head_dim),
            ));
        }
        Ok(config)
    }

    /// A model with untrained parameters (load weights with [`load_qwen3`]).
    pub fn init(&self, device: &Device) -> Qwen3Model {
        let d = self.hidden_size;
        let q = self.num_attention_heads * self.head_dim;
        let kv = self.num_key_value_heads * self.head_dim;
        let linear = |i: usize, o: usize| LinearConfig::new(i, o).with_bias(false).init(device);
        let norm = |width: usize| RmsNorm {
            weight: Param::from_tensor(Tensor::ones([width], device)),
            eps: self.rms_norm_eps,
        };
        let layers = (0..self.num_hidden_layers)
            .map(|_| DecoderLayer {
                input_layernorm: norm(d),
                self_attn: SelfAttention {
                    q_proj: linear(d, q),
                    k_proj: linear(d, kv),
                    v_proj: linear(d, kv),
                    o_proj: linear(q, d),
                    q_norm: norm(self.head_dim),
                    k_norm: norm(self.head_dim),
                    num_heads: self.num_attention_heads,
                    num_key_value_heads: self.num_key_value_heads,
                    head_dim: self.head_dim,
                },
                post_attention_layernorm: norm(d),
                mlp: Mlp {
                    gate_proj: linear(d, self.intermediate_size),
                    up_proj: linear(d, self.intermediate_size),
                    down_proj: linear(self.intermediate_size, d),
                },
            })
            .collect();
        Qwen3Model {
            embed_tokens: EmbeddingConfig::new(self.vocab_size, d).init(device),
            layers,
            norm: norm(d),
            head_dim: self.head_dim,
            rope_theta: self.rope_theta,
        }
    }
}

/// `Qwen3Model`: token embeddings, decoder layers, final norm.
#[derive(Module, Debug)]
pub struct Qwen3Model {
    /// `[vocab, D]`.
    pub embed_tokens: Embedding,
    /// `layers.N`.
    pub layers: Vec<DecoderLayer>,
    /// Final RMSNorm.
    pub norm: RmsNorm,
    head_dim: usize,
    rope_theta: f64,
}

/// `x · rsqrt(mean(x²) + eps) · weight` over the last dimension (`Qwen3RMSNorm`).
#[derive(Module, Debug)]
pub struct RmsNorm {
    /// `[width]`.
    pub weight: Param<Tensor<1>>,
    eps: f64,
}

/// One pre-norm decoder block: `h += Attn(RMSNorm h); h += MLP(RMSNorm h)`.
#[derive(Module, Debug)]
pub struct DecoderLayer {
    /// Pre-attention RMSNorm.
    pub input_layernorm: RmsNorm,
    /// Causal grouped-query attention.
    pub self_attn: SelfAttention,
    /// Pre-MLP RMSNorm.
    pub post_attention_layernorm: RmsNorm,
    /// `down(silu(gate(x)) · up(x))`.
    pub mlp: Mlp,
}

/// `self_attn.*`.
#[derive(Module, Debug)]
pub struct SelfAttention {
    /// D → heads · head_dim.
    pub q_proj: Linear,
    /// D → kv_heads · head_dim.
    pub k_proj: Linear,
    /// D → kv_heads · head_dim.
    pub v_proj: Linear,
    /// heads · head_dim → D.
    pub o_proj: Linear,
    /// RMSNorm of each query head (width head_dim).
    pub q_norm: RmsNorm,
    /// RMSNorm of each key head.
    pub k_norm: RmsNorm,
    num_heads: usize,
    num_key_value_heads: usize,
    head_dim: usize,
}

/// `mlp.*`.
#[derive(Module, Debug)]
pub struct Mlp {
    /// D → intermediate.
    pub gate_proj: Linear,
    /// D → intermediate.
    pub up_proj: Linear,
    /// Intermediate → D.
    pub down_proj: Linear,
}

impl RmsNorm {
    /// # Shapes
    /// - `x`: `[..., width]` → the same
    fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        // As transformers: normalize in f32, cast back to the input's dtype, then the weight.
        let dtype = x.dtype();
        let x = x.cast(DType::F32);
        let variance = (x.clone() * x.clone()).mean_dim(D - 1);
        let scale = (variance + self.eps).sqrt().recip();
        (x * scale).cast(dtype) * self.weight.val().unsqueeze::<D>()
    }
}

/// The second half of the last dimension, negated, before the first: `[-x₂, x₁]`.
fn rotate_half(x: Tensor<4>) -> Tensor<4> {
    let [b, h, t, d] = x.dims();
    let first = x.clone().slice([0..b, 0..h, 0..t, 0..d / 2]);
    let second = x.slice([0..b, 0..h, 0..t, d / 2..d]);
    Tensor::cat(vec![second.neg(), first], 3)
}

impl SelfAttention {
    /// # Shapes
    /// - `x`: `[B, T, D]`; `cos`, `sin`: `[1, 1, T, head_dim]`; `mask`: `[B, 1, T, T]`, true
    ///   where a query may not look → `[B, T, D]`
    fn forward(
        &self,
        x: Tensor<3>,
        cos: &Tensor<4>,
        sin: &Tensor<4>,
        mask: &Tensor<4, Bool>,
    ) -> Tensor<3> {
        let [b, t, _] = x.dims();
        let (h, kv, hd) = (self.num_heads, self.num_key_value_heads, self.head_dim);
        let heads = |y: Tensor<3>, n: usize, norm: Option<&RmsNorm>| {
            let y = y.reshape([b, t, n, hd]);
            let y = match norm {
                Some(norm) => norm.forward(y),
                None => y,
            };
            y.swap_dims(1, 2)
        };
        let rope = |y: Tensor<4>| y.clone() * cos.clone() + rotate_half(y) * sin.clone();
        let q = rope(heads(self.q_proj.forward(x.clone()), h, Some(&self.q_norm)));
        let k = rope(heads(
            self.k_proj.forward(x.clone()),
            kv,
            Some(&self.k_norm),
        ));
        let v = heads(self.v_proj.forward(x), kv, None);
        // Query head i reads key/value head i / (h / kv), as transformers' `repeat_kv`.
        let repeat = |y: Tensor<4>| {
            y.unsqueeze_dim::<5>(2)
                .expand([b, kv, h / kv, t, hd])
                .reshape([b, h, t, hd])
        };
        let (k, v) = (repeat(k), repeat(v));
        let scores = q.matmul(k.swap_dims(2, 3)) * (1.0 / (hd as f64).sqrt());
        // The softmax in f32 (transformers' eager attention upcasts it), back in v's dtype.
        let dtype = v.dtype();
        let scores = scores
            .cast(DType::F32)
            .mask_fill(mask.clone().expand([b, h, t, t]), f32::MIN);
        let mixed = softmax(scores, 3)
            .cast(dtype)
            .matmul(v)
            .swap_dims(1, 2)
            .reshape([b, t, h * hd]);
        self.o_proj.forward(mixed)
    }
}

impl DecoderLayer {
    fn forward(
        &self,
        h: Tensor<3>,
        cos: &Tensor<4>,
        sin: &Tensor<4>,
        mask: &Tensor<4, Bool>,
    ) -> Tensor<3> {
        let h = h.clone()
            + self
                .self_attn
                .forward(self.input_layernorm.forward(h), cos, sin, mask);
        let x = self.post_attention_layernorm.forward(h.clone());
        let m = &self.mlp;
        h + m
            .down_proj
            .forward(silu(m.gate_proj.forward(x.clone())) * m.up_proj.forward(x))
    }
}

impl Qwen3Model {
    /// Model width D.
    pub fn hidden_size(&self) -> usize {
        self.norm.weight.dims()[0]
    }

    /// The token embeddings of `input_ids` (where callers splice image tokens in).
    ///
    /// # Shapes
    /// - `input_ids`: `[B, T]` → `[B, T, D]`
    pub fn embed(&self, input_ids: Tensor<2, Int>) -> Tensor<3> {
        self.embed_tokens.forward(input_ids)
    }

    /// The last hidden state (after the final norm) of `input_ids`.
    ///
    /// # Shapes
    /// - `input_ids`, `attention_mask`: `[B, T]` (mask 1 = real token, 0 = padding)
    /// - returns `[B, T, D]`; rows at padded positions are not meaningful
    pub fn forward(
        &self,
        input_ids: Tensor<2, Int>,
        attention_mask: Tensor<2, Int>,
    ) -> Result<Tensor<3>, VlError> {
        self.forward_embeddings(self.embed(input_ids), attention_mask)
    }

    /// [`Self::forward`] from embeddings instead of ids.
    ///
    /// # Shapes
    /// - `embeddings`: `[B, T, D]`; `attention_mask`: `[B, T]` → `[B, T, D]`
    pub fn forward_embeddings(
        &self,
        embeddings: Tensor<3>,
        attention_mask: Tensor<2, Int>,
    ) -> Result<Tensor<3>, VlError> {
        let [b, t, d] = embeddings.dims();
        if d != self.hidden_size() || attention_mask.dims() != [b, t] {
            return Err(VlError::Shape(format!(
                "embeddings [{b}, {t}, {d}] and attention_mask {:?}: expected [B, T, {}] and [B, T]",
                attention_mask.dims(),
                self.hidden_size()
            )));
        }
        let device = embeddings.device();
        let (cos, sin) = self.rotary(t, &device);
        // Computed in f32, applied in the hidden state's dtype (transformers' `cos.to(x.dtype)`).
        let (cos, sin) = (cos.cast(embeddings.dtype()), sin.cast(embeddings.dtype()));
        // Key j is hidden from query i when it lies ahead of it or is padding.
        let ahead = Tensor::<2, Bool>::tril_mask([t, t], 0, &device).unsqueeze::<4>();
        let padding = attention_mask
            .equal_elem(0)
            .reshape([b, 1, 1, t])
            .expand([b, 1, t, t]);
        let mask = ahead.expand([b, 1, t, t]).bool_or(padding);
        let mut h = embeddings;
        for layer in &self.layers {
            h = layer.forward(h, &cos, &sin, &mask);
        }
        Ok(self.norm.forward(h))
    }

    /// `cos` and `sin` of positions `0..t` at transformers' frequencies
    /// `θ^(−2i / head_dim)`, each frequency used for both halves of a head.
    ///
    /// # Shapes
    /// - returns two `[1, 1, t, head_dim]`
    fn rotary(&self, t: usize, device: &Device) -> (Tensor<4>, Tensor<4>) {
        let hd = self.head_dim;
        // In f32, as transformers computes them (autocast off).
        let inv_freq: Vec<f32> = (0..hd / 2)
            .map(|i| 1.0 / (self.rope_theta as f32).powf((2 * i) as f32 / hd as f32))
            .collect();
        let mut cos = Vec::with_capacity(t * hd);
        let mut sin = Vec::with_capacity(t * hd);
        for p in 0..t {
            for _half in 0..2 {
                for f in &inv_freq {
                    let angle = p as f32 * f;
                    cos.push(angle.cos());
                    sin.push(angle.sin());
                }
            }
        }
        let make = |v: Vec<f32>| Tensor::<4>::from_data(TensorData::new(v, [1, 1, t, hd]), device);
        (make(cos), make(sin))
    }
}

/// Build the model for `config` and load it from `weights` (one safetensors file, or every
/// shard of a checkpoint), whose keys start with `prefix` (`model.` for a `Qwen3ForCausalLM`,
/// `backbone.eagle_model.language_model.model.` for GR00T N1.5). Layers past
/// `config.num_hidden_layers`, the LM head and tensors of other models are ignored; a
/// missing, misshapen or unknown tensor of the kept model is an error naming it. bf16 and f16
/// tensors are converted to f32.
pub fn load_qwen3(
    config: &Qwen3Config,
    weights: &[PathBuf],
    prefix: &str,
    device: &Device,
) -> Result<Qwen3Model, VlError> {
    let mut model = config.init(device);
    let kept = config.num_hidden_layers;
    let in_model = |p: &str| {
        if let Some(rest) = p.strip_prefix("layers.") {
            // Layers GR00T drops are in the file but not in the model.
            let index = rest.split('.').next().and_then(|i| i.parse::<usize>().ok());
            return index.is_none_or(|i| i < kept);
        }
        p.starts_with("embed_tokens.") || p.starts_with("norm.")
    };
    load_from_files(&mut model, weights, prefix, "the Qwen3 model", in_model)?;
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_refuse_what_would_compute_differently() {
        let tiny = serde_json::json!({"vocab_size": 16, "hidden_size": 8, "intermediate_size": 12,
            "num_hidden_layers": 1, "num_attention_heads": 2, "num_key_value_heads": 1,
            "head_dim": 4});
        let config = Qwen3Config::from_hf_json(&tiny).unwrap();
        assert_eq!((config.head_dim, config.rope_theta), (4, 1e6));
        for (field, value, needle) in [
            ("hidden_act", serde_json::json!("gelu"), "gelu"),
            ("attention_bias", serde_json::json!(true), "attention_bias"),
            (
                "use_sliding_window",
                serde_json::json!(true),
                "use_sliding_window",
            ),
            ("rope_scaling", serde_json::json!({"type": "yarn"}), "yarn"),
            (
                "num_key_value_heads",
                serde_json::json!(3),
                "3 does not divide",
            ),
        ] {
            let mut bad = tiny.clone();
            bad[field] = value;
            let e = Qwen3Config::from_hf_json(&bad).unwrap_err().to_string();
            assert!(e.contains(field) && e.contains(needle), "{e}");
        }
    }

    #[test]
    fn a_token_does_not_see_the_tokens_after_it() {
        let device = Device::flex();
        let config = Qwen3Config {
            vocab_size: 16,
            hidden_size: 8,
            intermediate_size: 12,
            num_hidden_layers: 2,
            num_attention_heads: 2,
            num_key_value_heads: 1,
            head_dim: 4,
            ..Default::default()
        };
        let model = config.init(&device);
        let ids =
            |v: [i64; 4]| Tensor::<2, Int>::from_data(TensorData::new(v.to_vec(), [1, 4]), &device);
        let mask = Tensor::<2, Int>::ones([1, 4], &device);
        let a = model.forward(ids([3, 5, 7, 9]), mask.clone()).unwrap();
        let b = model.forward(ids([3, 5, 7, 2]), mask).unwrap();
        let prefix = |x: Tensor<3>| x.slice([0..1, 0..3, 0..8]);
        let same: f32 = (prefix(a.clone()) - prefix(b.clone()))
            .abs()
            .max()
            .into_scalar();
        assert_eq!(same, 0.0);
        let last: f32 = (a - b).abs().max().into_scalar();
        assert!(last > 0.0);
    }
}
