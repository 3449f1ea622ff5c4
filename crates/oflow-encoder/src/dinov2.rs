//! DINOv2 as in Hugging Face transformers: `Dinov2WithRegistersModel` and `Dinov2Model`.
//!
//! The struct tree mirrors the checkpoint key tree (`embeddings.patch_embeddings.projection`,
//! `encoder.layer.N.attention.attention.query`, ...), so loading needs no hand-written copying:
//! burn-store's PyTorch adapter transposes Linear weights and maps LayerNorm `weight`/`bias` to
//! `gamma`/`beta` (see [`crate::load_weights`]). This module computes; it does not read files
//! or know about datasets.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{gelu, silu, softmax};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use oflow_nn::init::SeededInit;

use crate::EncoderError;
use crate::interpolate::{Bicubic, resize_grid};

/// Architecture hyperparameters, read from a Hugging Face `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dinov2Config {
    /// `dinov2_with_registers` or `dinov2`.
    pub model_type: String,
    /// Token width D (768 for ViT-B).
    pub hidden_size: usize,
    /// Transformer blocks.
    pub num_hidden_layers: usize,
    /// Attention heads.
    pub num_attention_heads: usize,
    /// MLP width is `int(hidden_size * mlp_ratio)`.
    pub mlp_ratio: f64,
    /// LayerNorm epsilon (1e-6).
    pub layer_norm_eps: f64,
    /// Training resolution; the trained position grid is `image_size / patch_size`.
    pub image_size: usize,
    /// Patch side (14).
    pub patch_size: usize,
    /// Input channels (3).
    pub num_channels: usize,
    /// Bias on the q/k/v projections.
    pub qkv_bias: bool,
    /// Initial layer-scale value (only used for fresh weights).
    pub layerscale_value: f64,
    /// SwiGLU feed-forward (the giant models).
    pub use_swiglu_ffn: bool,
    /// Register tokens (4 for the registers models, 0 for plain DINOv2).
    pub num_register_tokens: usize,
}

impl Dinov2Config {
    /// Parse a transformers `config.json`; anything this implementation would compute
    /// differently is refused by name.
    pub fn from_hf_json(text: &str) -> Result<Self, EncoderError> {
        let v: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| EncoderError::Config(format!("not JSON: {e}")))?;
        let bad =
            |field: &str, what: String| EncoderError::Config(format!("field '{field}': {what}"));
        let model_type = v["model_type"].as_str().unwrap_or("").to_string();
        if model_type != "dinov2" && model_type != "dinov2_with_registers" {
            return Err(bad(
                "model_type",
                format!(
                    "'{model_type}' is not supported: expected dinov2 or dinov2_with_registers"
                ),
            ));
        }
        let usize_or = |field: &str, default: usize| -> Result<usize, EncoderError> {
            match &v[field] {
                serde_json::Value::Null => Ok(default),
                x => x
                    .as_u64()
                    .map(|u| u as usize)
                    .ok_or_else(|| bad(field, format!("expected an integer, found {x}"))),
            }
        };
        let f64_or = |field: &str, default: f64| -> Result<f64, EncoderError> {
            match &v[field] {
                serde_json::Value::Null => Ok(default),
                x => x
                    .as_f64()
                    .ok_or_else(|| bad(field, format!("expected a number, found {x}"))),
            }
        };
        let bool_or = |field: &str, default: bool| -> Result<bool, EncoderError> {
            match &v[field] {
                serde_json::Value::Null => Ok(default),
                x => x
                    .as_bool()
                    .ok_or_else(|| bad(field, format!("expected true/false, found {x}"))),
            }
        };
        let act = v["hidden_act"].as_str().unwrap_or("gelu");
        if act != "gelu" {
            return Err(bad(
                "hidden_act",
                format!("'{act}' is not supported: only exact (erf) 'gelu' is implemented"),
            ));
        }
        let registers = model_type == "dinov2_with_registers";
        let config = Self {
            hidden_size: usize_or("hidden_size", 768)?,
            num_hidden_layers: usize_or("num_hidden_layers", 12)?,
            num_attention_heads: usize_or("num_attention_heads", 12)?,
            mlp_ratio: f64_or("mlp_ratio", 4.0)?,
            layer_norm_eps: f64_or("layer_norm_eps", 1e-6)?,
            image_size: usize_or("image_size", 518)?,
            // The registers config class defaults to 16; hub checkpoints all say 14.
            patch_size: usize_or("patch_size", if registers { 16 } else { 14 })?,
            num_channels: usize_or("num_channels", 3)?,
            qkv_bias: bool_or("qkv_bias", true)?,
            layerscale_value: f64_or("layerscale_value", 1.0)?,
            use_swiglu_ffn: bool_or("use_swiglu_ffn", false)?,
            num_register_tokens: if registers {
                usize_or("num_register_tokens", 4)?
            } else {
                0
            },
            model_type,
        };
        if config.num_attention_heads == 0
            || !config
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
        if config.patch_size == 0 || !config.image_size.is_multiple_of(config.patch_size) {
            return Err(bad(
                "image_size",
                format!(
                    "{} is not a multiple of patch_size {}",
                    config.image_size, config.patch_size
                ),
            ));
        }
        Ok(config)
    }

    /// Whether position embeddings are resized with antialiasing (the registers model).
    pub fn interpolation(&self) -> Bicubic {
        if self.num_register_tokens > 0 || self.model_type == "dinov2_with_registers" {
            Bicubic::Antialias
        } else {
            Bicubic::Plain
        }
    }

    /// Side of the trained position-embedding grid.
    pub fn trained_grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Hidden width of the feed-forward: `int(D · mlp_ratio)`, and for SwiGLU
    /// `(int(S · 2/3) + 7) / 8 · 8` of that.
    pub fn ffn_width(&self) -> usize {
        let s = (self.hidden_size as f64 * self.mlp_ratio) as usize;
        if self.use_swiglu_ffn {
            ((s as f64 * 2.0 / 3.0) as usize).div_ceil(8) * 8
        } else {
            s
        }
    }

    /// Build the model with placeholder weights (load real ones with [`crate::load_hf_dir`]).
    pub fn init(&self, device: &Device) -> Dinov2 {
        let d = self.hidden_size;
        let g = self.trained_grid();
        let layers = (0..self.num_hidden_layers)
            .map(|_| Layer {
                norm1: LayerNormConfig::new(d)
                    .with_epsilon(self.layer_norm_eps)
                    .init(device),
                attention: Attention {
                    attention: SelfAttention {
                        query: LinearConfig::new(d, d)
                            .with_bias(self.qkv_bias)
                            .init(device),
                        key: LinearConfig::new(d, d)
                            .with_bias(self.qkv_bias)
                            .init(device),
                        value: LinearConfig::new(d, d)
                            .with_bias(self.qkv_bias)
                            .init(device),
                        num_heads: self.num_attention_heads,
                    },
                    output: SelfOutput {
                        dense: LinearConfig::new(d, d).init(device),
                    },
                },
                layer_scale1: LayerScale {
                    lambda1: Param::from_tensor(Tensor::full([d], self.layerscale_value, device)),
                },
                norm2: LayerNormConfig::new(d)
                    .with_epsilon(self.layer_norm_eps)
                    .init(device),
                mlp: if self.use_swiglu_ffn {
                    let s = self.ffn_width();
                    Ffn::SwiGlu(SwiGlu {
                        weights_in: LinearConfig::new(d, 2 * s).init(device),
                        weights_out: LinearConfig::new(s, d).init(device),
                    })
                } else {
                    let m = self.ffn_width();
                    Ffn::Mlp(Mlp {
                        fc1: LinearConfig::new(d, m).init(device),
                        fc2: LinearConfig::new(m, d).init(device),
                    })
                },
                layer_scale2: LayerScale {
                    lambda1: Param::from_tensor(Tensor::full([d], self.layerscale_value, device)),
                },
            })
            .collect();
        Dinov2 {
            embeddings: Embeddings {
                cls_token: Param::from_tensor(Tensor::zeros([1, 1, d], device)),
                mask_token: Param::from_tensor(Tensor::zeros([1, d], device)),
                register_tokens: (self.num_register_tokens > 0).then(|| {
                    Param::from_tensor(Tensor::zeros([1, self.num_register_tokens, d], device))
                }),
                position_embeddings: Param::from_tensor(Tensor::zeros([1, 1 + g * g, d], device)),
                patch_embeddings: PatchEmbeddings {
                    projection: Conv2dConfig::new(
                        [self.num_channels, d],
                        [self.patch_size, self.patch_size],
                    )
                    .with_stride([self.patch_size, self.patch_size])
                    .init(device),
                },
            },
            encoder: Encoder { layer: layers },
            layernorm: LayerNormConfig::new(d)
                .with_epsilon(self.layer_norm_eps)
                .init(device),
            patch_size: self.patch_size,
            trained_grid: g,
            antialias: self.interpolation() == Bicubic::Antialias,
        }
    }
}

impl Dinov2Config {
    /// The Hugging Face `config.json` for this architecture, readable by transformers'
    /// `AutoModel` and by [`Dinov2Config::from_hf_json`] (which parses it back unchanged).
    pub fn to_hf_json(&self) -> String {
        let architectures = if self.num_register_tokens > 0 {
            "Dinov2WithRegistersModel"
        } else {
            "Dinov2Model"
        };
        // transformers declares `mlp_ratio: int` and its strict config check (5.x) refuses
        // `4.0`; a fractional ratio stays a float, which only this crate reads.
        let mlp_ratio: serde_json::Value =
            if self.mlp_ratio.fract() == 0.0 && (1.0..=65536.0).contains(&self.mlp_ratio) {
                (self.mlp_ratio as u64).into()
            } else {
                self.mlp_ratio.into()
            };
        let mut v = serde_json::json!({
            "architectures": [architectures],
            "model_type": self.model_type,
            "hidden_size": self.hidden_size,
            "num_hidden_layers": self.num_hidden_layers,
            "num_attention_heads": self.num_attention_heads,
            "mlp_ratio": mlp_ratio,
            "hidden_act": "gelu",
            "hidden_dropout_prob": 0.0,
            "attention_probs_dropout_prob": 0.0,
            "drop_path_rate": 0.0,
            "initializer_range": 0.02,
            "layer_norm_eps": self.layer_norm_eps,
            "image_size": self.image_size,
            "patch_size": self.patch_size,
            "num_channels": self.num_channels,
            "qkv_bias": self.qkv_bias,
            "layerscale_value": self.layerscale_value,
            "use_swiglu_ffn": self.use_swiglu_ffn,
            "torch_dtype": "float32",
        });
        if self.num_register_tokens > 0 {
            v["num_register_tokens"] = self.num_register_tokens.into();
        }
        serde_json::to_string_pretty(&v).expect("config serializes")
    }

    /// Fresh trainable weights drawn from `seed` (DINOv2's initialization: `N(0, 0.02²)` for
    /// projections, the CLS, register and position embeddings, zero biases and mask token,
    /// `layerscale_value` for the layer scales), the same on every run and backend.
    pub fn init_seeded(&self, seed: u64, device: &Device) -> Dinov2 {
        let mut model = self.init(device);
        let mut init = SeededInit::new(seed);
        let d = self.hidden_size;
        let g = self.trained_grid();
        const STD: f32 = 0.02;
        let e = &mut model.embeddings;
        e.cls_token = init.normal([1, 1, d], STD, device);
        e.mask_token = init.zeros([1, d], device);
        if self.num_register_tokens > 0 {
            e.register_tokens = Some(init.normal([1, self.num_register_tokens, d], STD, device));
        }
        e.position_embeddings = init.normal([1, 1 + g * g, d], STD, device);
        let conv = &mut e.patch_embeddings.projection;
        conv.weight = init.normal(
            [d, self.num_channels, self.patch_size, self.patch_size],
            STD,
            device,
        );
        conv.bias = Some(init.zeros([d], device));
        let m = self.ffn_width();
        for layer in &mut model.encoder.layer {
            let a = &mut layer.attention;
            for linear in [
                &mut a.attention.query,
                &mut a.attention.key,
                &mut a.attention.value,
            ] {
                *linear = init.normal_linear(d, d, STD, device);
                if !self.qkv_bias {
                    linear.bias = None;
                }
            }
            a.output.dense = init.normal_linear(d, d, STD, device);
            layer.mlp = if self.use_swiglu_ffn {
                Ffn::SwiGlu(SwiGlu {
                    weights_in: init.normal_linear(d, 2 * m, STD, device),
                    weights_out: init.normal_linear(m, d, STD, device),
                })
            } else {
                Ffn::Mlp(Mlp {
                    fc1: init.normal_linear(d, m, STD, device),
                    fc2: init.normal_linear(m, d, STD, device),
                })
            };
            layer.layer_scale1.lambda1 = init.constant([d], self.layerscale_value as f32, device);
            layer.layer_scale2.lambda1 = init.constant([d], self.layerscale_value as f32, device);
        }
        model
    }
}

/// The ViT: embeddings, encoder blocks, final LayerNorm.
#[derive(Module, Debug)]
pub struct Dinov2 {
    /// Patch embedding, CLS, registers, position embeddings.
    pub embeddings: Embeddings,
    /// Transformer blocks.
    pub encoder: Encoder,
    /// Final LayerNorm.
    pub layernorm: LayerNorm,
    patch_size: usize,
    trained_grid: usize,
    antialias: bool,
}

/// `embeddings.*`.
#[derive(Module, Debug)]
pub struct Embeddings {
    /// `[1, 1, D]`.
    pub cls_token: Param<Tensor<3>>,
    /// `[1, D]`, only for masked pretraining (unused here, kept so checkpoints load).
    pub mask_token: Param<Tensor<2>>,
    /// `[1, R, D]` (registers model only).
    pub register_tokens: Option<Param<Tensor<3>>>,
    /// `[1, 1 + G·G, D]`.
    pub position_embeddings: Param<Tensor<3>>,
    /// Conv with kernel = stride = patch size.
    pub patch_embeddings: PatchEmbeddings,
}

/// `embeddings.patch_embeddings.*`.
#[derive(Module, Debug)]
pub struct PatchEmbeddings {
    /// `[D, C, P, P]` conv.
    pub projection: Conv2d,
}

/// `encoder.*`.
#[derive(Module, Debug)]
pub struct Encoder {
    /// `encoder.layer.N`.
    pub layer: Vec<Layer>,
}

/// One pre-norm block: `h += λ1·Attn(LN1 h); h += λ2·FFN(LN2 h)`.
#[derive(Module, Debug)]
pub struct Layer {
    /// Pre-attention LayerNorm.
    pub norm1: LayerNorm,
    /// Self-attention.
    pub attention: Attention,
    /// Attention layer scale.
    pub layer_scale1: LayerScale,
    /// Pre-FFN LayerNorm.
    pub norm2: LayerNorm,
    /// Feed-forward.
    pub mlp: Ffn,
    /// FFN layer scale.
    pub layer_scale2: LayerScale,
}

/// `attention.*`.
#[derive(Module, Debug)]
pub struct Attention {
    /// q, k, v projections.
    pub attention: SelfAttention,
    /// Output projection.
    pub output: SelfOutput,
}

/// `attention.attention.*`.
#[derive(Module, Debug)]
pub struct SelfAttention {
    /// Query projection.
    pub query: Linear,
    /// Key projection.
    pub key: Linear,
    /// Value projection.
    pub value: Linear,
    num_heads: usize,
}

/// `attention.output.*`.
#[derive(Module, Debug)]
pub struct SelfOutput {
    /// Output projection.
    pub dense: Linear,
}

/// `layer_scaleN.lambda1`: per-channel scale of a residual branch.
#[derive(Module, Debug)]
pub struct LayerScale {
    /// `[D]`.
    pub lambda1: Param<Tensor<1>>,
}

/// The feed-forward: GELU MLP or SwiGLU (giant models).
#[derive(Module, Debug)]
pub enum Ffn {
    /// `fc2(gelu(fc1(x)))`.
    Mlp(Mlp),
    /// `weights_out(silu(gate) · up)` with `[gate, up] = weights_in(x)`.
    SwiGlu(SwiGlu),
}

/// `mlp.fc1`, `mlp.fc2`.
#[derive(Module, Debug)]
pub struct Mlp {
    /// D → M.
    pub fc1: Linear,
    /// M → D.
    pub fc2: Linear,
}

/// `mlp.weights_in` (D → 2S: gate rows then up rows), `mlp.weights_out` (S → D).
#[derive(Module, Debug)]
pub struct SwiGlu {
    /// Fused gate and up projections.
    pub weights_in: Linear,
    /// Down projection.
    pub weights_out: Linear,
}

impl Ffn {
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        match self {
            Ffn::Mlp(m) => m.fc2.forward(gelu(m.fc1.forward(x))),
            Ffn::SwiGlu(s) => {
                let h = s.weights_in.forward(x);
                let [b, t, two_s] = h.dims();
                let gate = h.clone().slice([0..b, 0..t, 0..two_s / 2]);
                let up = h.slice([0..b, 0..t, two_s / 2..two_s]);
                s.weights_out.forward(silu(gate) * up)
            }
        }
    }
}

impl SelfAttention {
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, t, d] = x.dims();
        let h = self.num_heads;
        let hd = d / h;
        let split = |y: Tensor<3>| y.reshape([b, t, h, hd]).swap_dims(1, 2);
        let q = split(self.query.forward(x.clone()));
        let k = split(self.key.forward(x.clone()));
        let v = split(self.value.forward(x));
        let scores = q.matmul(k.swap_dims(2, 3)) * (1.0 / (hd as f64).sqrt());
        softmax(scores, 3)
            .matmul(v)
            .swap_dims(1, 2)
            .reshape([b, t, d])
    }
}

impl Layer {
    fn forward(&self, h: Tensor<3>) -> Tensor<3> {
        let a = self.attention.output.dense.forward(
            self.attention
                .attention
                .forward(self.norm1.forward(h.clone())),
        );
        let h = h + a * self.layer_scale1.lambda1.val().unsqueeze::<3>();
        let f = self.mlp.forward(self.norm2.forward(h.clone()));
        h + f * self.layer_scale2.lambda1.val().unsqueeze::<3>()
    }
}

impl Dinov2 {
    /// Register tokens R.
    pub fn num_registers(&self) -> usize {
        self.embeddings
            .register_tokens
            .as_ref()
            .map_or(0, |r| r.val().dims()[1])
    }

    /// Patch side in pixels.
    pub fn patch_size(&self) -> usize {
        self.patch_size
    }

    /// Token width D.
    pub fn hidden_size(&self) -> usize {
        self.layernorm.gamma.val().dims()[0]
    }

    /// Position embeddings for a `gh × gw` patch grid: `[1, 1 + gh·gw, D]` (CLS first, never
    /// resized; the trained grid is returned unchanged).
    ///
    /// # Shapes
    /// - output: `[1, 1 + gh·gw, D]`
    pub fn position_embeddings(&self, gh: usize, gw: usize) -> Tensor<3> {
        let pos = self.embeddings.position_embeddings.val();
        let g = self.trained_grid;
        if (gh, gw) == (g, g) {
            return pos;
        }
        let [_, n, d] = pos.dims();
        let device = pos.device();
        let cls = pos.clone().slice([0..1, 0..1, 0..d]);
        let grid: Vec<f32> = pos
            .slice([0..1, 1..n, 0..d])
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .expect("f32 position embeddings");
        let mode = if self.antialias {
            Bicubic::Antialias
        } else {
            Bicubic::Plain
        };
        let resized = resize_grid(&grid, (g, g), (gh, gw), d, mode);
        let patch = Tensor::<3>::from_data(TensorData::new(resized, [1, gh * gw, d]), &device);
        Tensor::cat(vec![cls, patch], 1)
    }

    /// `last_hidden_state`: CLS, R registers, then the patch tokens row-major.
    ///
    /// # Shapes
    /// - `pixel_values`: `[B, C, H, W]`, H and W multiples of the patch size
    /// - output: `[B, 1 + R + (H/P)·(W/P), D]`
    pub fn forward(&self, pixel_values: Tensor<4>) -> Result<Tensor<3>, EncoderError> {
        self.forward_masked(pixel_values, None)
    }

    /// [`Self::forward`] with some patches replaced by `embeddings.mask_token` before the
    /// position embeddings are added (transformers' `bool_masked_pos`; DINOv2's iBOT and
    /// masked-image-modelling objectives train through it).
    ///
    /// # Shapes
    /// - `pixel_values`: `[B, C, H, W]`, H and W multiples of the patch size
    /// - `mask`: `[B, (H/P)·(W/P)]`, 1 where a patch is masked and 0 where it is kept
    /// - output: `[B, 1 + R + (H/P)·(W/P), D]`
    pub fn forward_masked(
        &self,
        pixel_values: Tensor<4>,
        mask: Option<Tensor<2>>,
    ) -> Result<Tensor<3>, EncoderError> {
        let [b, _, height, width] = pixel_values.dims();
        let p = self.patch_size;
        if height % p != 0 || width % p != 0 || height == 0 || width == 0 {
            return Err(EncoderError::InputSize {
                height,
                width,
                patch: p,
            });
        }
        let (gh, gw) = (height / p, width / p);
        let x = self
            .embeddings
            .patch_embeddings
            .projection
            .forward(pixel_values);
        let d = x.dims()[1];
        let x = x.reshape([b, d, gh * gw]).swap_dims(1, 2);
        let x = match mask {
            Some(mask) => {
                if mask.dims() != [b, gh * gw] {
                    return Err(EncoderError::Config(format!(
                        "mask of shape {:?}: expected [{b}, {}] (batch, patches)",
                        mask.dims(),
                        gh * gw
                    )));
                }
                let m = mask.unsqueeze_dim::<3>(2);
                let token = self.embeddings.mask_token.val().unsqueeze::<3>();
                x * (m.clone().neg() + 1.0) + token * m
            }
            None => x,
        };
        let cls = self.embeddings.cls_token.val().expand([b, 1, d]);
        let x = Tensor::cat(vec![cls, x], 1) + self.position_embeddings(gh, gw);
        let mut h = match &self.embeddings.register_tokens {
            Some(reg) => {
                let r = reg.val().dims()[1];
                let n = x.dims()[1];
                Tensor::cat(
                    vec![
                        x.clone().slice([0..b, 0..1, 0..d]),
                        reg.val().expand([b, r, d]),
                        x.slice([0..b, 1..n, 0..d]),
                    ],
                    1,
                )
            }
            None => x,
        };
        for layer in &self.encoder.layer {
            h = layer.forward(h);
        }
        Ok(self.layernorm.forward(h))
    }

    /// The patch tokens of `last_hidden_state`: `[B, N, D]`, row-major over the grid.
    pub fn patch_tokens(&self, last_hidden_state: Tensor<3>) -> Tensor<3> {
        let [b, t, d] = last_hidden_state.dims();
        last_hidden_state.slice([0..b, 1 + self.num_registers()..t, 0..d])
    }
}
