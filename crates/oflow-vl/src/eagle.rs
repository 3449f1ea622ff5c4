//! GR00T N1.5's backbone: Eagle 2.5 (a SigLIP tower, the `mlp1` connector and a Qwen3
//! decoder cut to its first layers) with GR00T's `eagle_linear` projection, computing
//! `backbone_features` as GR00T's `EagleBackbone` does:
//!
//! 1. every image → the tower's last hidden state (after `post_layernorm`);
//! 2. `mlp1`: one Linear from the tower's width to the decoder's (N1.5 has no pixel shuffle
//!    and one connector layer);
//! 3. the token embedding at every `image_token_index` position (`<IMG_CONTEXT>`), taken over
//!    the flattened batch × sequence in row-major order, is replaced by the next image row
//!    (images in order, each image's tokens in raster order);
//! 4. the decoder with the prompt's attention mask; its last hidden state after the final norm;
//! 5. `eagle_linear` to the action head's width (`project_to_dim`), when the checkpoint has one.
//!
//! What it does not do: tokenize or build the prompt, resize or normalize images (Eagle's
//! processor: 224 × 224, `(x − 127.5) / 127.5`).

use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleMapper, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{DType, Device, Int, Tensor, TensorData};

use crate::VlError;
use crate::qwen3::{Qwen3Config, Qwen3Model, load_qwen3};
use crate::siglip::{SiglipVisionConfig, SiglipVisionTransformer, load_siglip_vision};
use crate::weights::{checkpoint_files, load_from_files};

/// What GR00T N1.5's backbone is made of: the Eagle 2.5 `config.json` and the entries of
/// GR00T's `backbone_cfg` that change the computation.
#[derive(Debug, Clone, PartialEq)]
pub struct EagleConfig {
    /// The image tower (`vision_config`, with `force_image_size` applied).
    pub vision: SiglipVisionConfig,
    /// The decoder (`text_config`, with `num_hidden_layers` = the layers GR00T keeps).
    pub text: Qwen3Config,
    /// The `<IMG_CONTEXT>` token id (151669 in N1.5).
    pub image_token_index: i64,
    /// `eagle_linear`'s output width, or `None` for none (GR00T's `project_to_dim`).
    pub project_to_dim: Option<usize>,
}

impl EagleConfig {
    /// From an Eagle 2.5 `config.json` value and GR00T's `backbone_cfg` `select_layer` (the
    /// decoder layers kept) and `project_to_dim`. Anything N1.5 does not use (pixel shuffle,
    /// a two-layer connector, an intermediate vision layer, another language model) is
    /// refused by field.
    pub fn from_hf_json(
        eagle: &serde_json::Value,
        kept_layers: usize,
        project_to_dim: Option<usize>,
    ) -> Result<Self, VlError> {
        let bad = |field: &str, what: String| VlError::Config(format!("field '{field}': {what}"));
        if eagle["use_pixel_shuffle"].as_bool() != Some(false) {
            return Err(bad(
                "use_pixel_shuffle",
                format!(
                    "{}: GR00T N1.5's Eagle has no pixel shuffle (false)",
                    eagle["use_pixel_shuffle"]
                ),
            ));
        }
        if eagle["mlp_connector_layers"].as_u64() != Some(1) {
            return Err(bad(
                "mlp_connector_layers",
                format!(
                    "{}: only the one-Linear connector (1)",
                    eagle["mlp_connector_layers"]
                ),
            ));
        }
        if eagle["select_layer"].as_i64() != Some(-1) {
            return Err(bad(
                "select_layer",
                format!(
                    "{}: only the tower's last layer (-1) is implemented",
                    eagle["select_layer"]
                ),
            ));
        }
        let architecture = eagle["text_config"]["architectures"][0].as_str();
        if architecture.is_some_and(|a| a != "Qwen3ForCausalLM") {
            return Err(bad(
                "text_config.architectures",
                format!("{architecture:?}: only Qwen3ForCausalLM"),
            ));
        }
        let image_token_index = eagle["image_token_index"].as_i64().ok_or_else(|| {
            bad(
                "image_token_index",
                format!("expected an integer, found {}", eagle["image_token_index"]),
            )
        })?;
        let mut vision = SiglipVisionConfig::from_hf_json(&eagle["vision_config"])?;
        if let Some(size) = eagle["force_image_size"].as_u64() {
            vision.image_size = size as usize;
        }
        let mut text = Qwen3Config::from_hf_json(&eagle["text_config"])?;
        if kept_layers == 0 || kept_layers > text.num_hidden_layers {
            return Err(bad(
                "select_layer (backbone_cfg)",
                format!(
                    "{kept_layers}: expected 1 to the decoder's {} layers",
                    text.num_hidden_layers
                ),
            ));
        }
        text.num_hidden_layers = kept_layers;
        Ok(Self {
            vision,
            text,
            image_token_index,
            project_to_dim,
        })
    }
}

impl EagleConfig {
    /// GR00T N1.5's sizes: SigLIP-so400m at 224 px, Qwen3-1.7B cut to 12 layers, image token
    /// 151669, no `eagle_linear` (its action head cross-attends to 2048-wide features), for
    /// benchmarks and tests with random weights.
    pub fn groot_n1_5() -> Self {
        Self {
            vision: SiglipVisionConfig::default(),
            text: Qwen3Config {
                num_hidden_layers: 12,
                ..Qwen3Config::default()
            },
            image_token_index: 151_669,
            project_to_dim: None,
        }
    }

    /// A backbone with untrained parameters (load weights with [`load_eagle`]).
    pub fn init(&self, device: &Device) -> EagleBackbone {
        self.assemble(self.vision.init(device), self.text.init(device), device)
    }

    /// The backbone around a tower and a decoder that exist already, with untrained
    /// connector and projection (loading builds each big part once, never a second copy).
    fn assemble(
        &self,
        vision_model: SiglipVisionTransformer,
        language_model: Qwen3Model,
        device: &Device,
    ) -> EagleBackbone {
        EagleBackbone {
            vision_model,
            connector: Connector {
                mlp1: vec![
                    LinearConfig::new(self.vision.hidden_size, self.text.hidden_size).init(device),
                ],
            },
            language_model,
            projection: self.project_to_dim.map(|width| Projection {
                eagle_linear: LinearConfig::new(self.text.hidden_size, width).init(device),
            }),
            image_token_index: self.image_token_index,
        }
    }
}

/// The connector, `mlp1.0` in the checkpoint.
#[derive(Module, Debug)]
pub struct Connector {
    /// One Linear, vision width → decoder width.
    pub mlp1: Vec<Linear>,
}

/// GR00T's projection, `eagle_linear` in the checkpoint.
#[derive(Module, Debug)]
pub struct Projection {
    /// Decoder width → `project_to_dim`.
    pub eagle_linear: Linear,
}

/// The loaded backbone.
#[derive(Debug)]
pub struct EagleBackbone {
    /// SigLIP tower.
    pub vision_model: SiglipVisionTransformer,
    /// `mlp1`.
    pub connector: Connector,
    /// Qwen3 decoder, cut to the kept layers.
    pub language_model: Qwen3Model,
    /// `eagle_linear`, if any.
    pub projection: Option<Projection>,
    image_token_index: i64,
}

/// Casts every float parameter of a module to one dtype.
struct CastParameters(DType);

impl ModuleMapper for CastParameters {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let dtype = self.0;
        param.map(|t| t.cast(dtype))
    }
}

impl EagleBackbone {
    /// The backbone with every parameter cast to `dtype` (`DType::BF16` for bf16 compute,
    /// where the backend has it). Norms and attention softmaxes still run in f32 inside, as
    /// transformers does in bf16.
    pub fn to_dtype(self, dtype: DType) -> Self {
        let mut cast = CastParameters(dtype);
        Self {
            vision_model: self.vision_model.map(&mut cast),
            connector: self.connector.map(&mut cast),
            language_model: self.language_model.map(&mut cast),
            projection: self.projection.map(|p| p.map(&mut cast)),
            image_token_index: self.image_token_index,
        }
    }

    /// The dtype the backbone computes in (its parameters').
    pub fn dtype(&self) -> DType {
        self.language_model.norm.weight.val().dtype()
    }

    /// `backbone_features` of a tokenized prompt and its images, in [`Self::dtype`] (pixel
    /// values are cast to it).
    ///
    /// # Shapes
    /// - `pixel_values`: `[N, 3, S, S]`, normalized, every image of the batch in prompt order
    /// - `input_ids`, `attention_mask`: `[B, T]`, with `(S/P)²` image tokens per image
    /// - returns `[B, T, project_to_dim]` (or the decoder width without a projection)
    pub fn features(
        &self,
        pixel_values: Tensor<4>,
        input_ids: Tensor<2, Int>,
        attention_mask: Tensor<2, Int>,
    ) -> Result<Tensor<3>, VlError> {
        let [b, t] = input_ids.dims();
        let images = pixel_values.dims()[0];
        let pixel_values = pixel_values.cast(self.dtype());
        let vit = self.vision_model.forward(pixel_values)?;
        let [_, per_image, _] = vit.dims();
        let vit = self.connector.mlp1[0].forward(vit);
        let d = vit.dims()[2];
        let ids: Vec<i64> = input_ids
            .clone()
            .into_data()
            .convert::<i64>()
            .try_into_vec::<i64>()
            .map_err(|e| VlError::Shape(format!("input_ids: {e:?}")))?;
        let slots = ids.iter().filter(|&&i| i == self.image_token_index).count();
        if slots != images * per_image {
            return Err(VlError::Shape(format!(
                "the prompt has {slots} image tokens (id {}) but {images} images of \
                 {per_image} tokens make {}",
                self.image_token_index,
                images * per_image
            )));
        }
        // Row k of [text embeddings; image rows] for every flattened position.
        let mut next_image_row = b * t;
        let index: Vec<i64> = ids
            .iter()
            .enumerate()
            .map(|(position, &id)| {
                if id == self.image_token_index {
                    next_image_row += 1;
                    (next_image_row - 1) as i64
                } else {
                    position as i64
                }
            })
            .collect();
        let device = vit.device();
        let text = self.language_model.embed(input_ids).reshape([b * t, d]);
        let rows = Tensor::cat(vec![text, vit.reshape([images * per_image, d])], 0);
        let index = Tensor::<1, Int>::from_data(TensorData::new(index, [b * t]), &device);
        let embeddings = rows.select(0, index).reshape([b, t, d]);
        let hidden = self
            .language_model
            .forward_embeddings(embeddings, attention_mask)?;
        Ok(match &self.projection {
            Some(p) => p.eagle_linear.forward(hidden),
            None => hidden,
        })
    }
}

/// Load the backbone from the weight files of a GR00T N1.5 checkpoint (one safetensors file
/// or all its shards), whose backbone keys start with `prefix` (`backbone.`):
/// `eagle_model.vision_model.vision_model.*`, `eagle_model.mlp1.0.*`,
/// `eagle_model.language_model.model.*` and `eagle_linear.*`. The action head, the LM head and
/// the decoder layers GR00T drops are ignored; bf16 is cast to f32. Every missing or
/// misshapen backbone tensor is named.
pub fn load_eagle(
    config: &EagleConfig,
    weights: &[PathBuf],
    prefix: &str,
    device: &Device,
) -> Result<EagleBackbone, VlError> {
    let vision_model = load_siglip_vision(
        &config.vision,
        weights,
        &format!("{prefix}eagle_model.vision_model.vision_model."),
        device,
    )?;
    let language_model = load_qwen3(
        &config.text,
        weights,
        &format!("{prefix}eagle_model.language_model.model."),
        device,
    )?;
    let mut backbone = config.assemble(vision_model, language_model, device);
    load_from_files(
        &mut backbone.connector,
        weights,
        &format!("{prefix}eagle_model."),
        "the connector",
        |p| p.starts_with("mlp1."),
    )?;
    if let Some(projection) = backbone.projection.as_mut() {
        load_from_files(projection, weights, prefix, "the projection", |p| {
            p.starts_with("eagle_linear.")
        })?;
    }
    Ok(backbone)
}

/// A GR00T N1.5 checkpoint folder's backbone: `GROOT_DIR/config.json`'s `backbone_cfg`
/// (`select_layer`, `project_to_dim`), the Eagle 2.5 `config.json` in `eagle_dir` (the
/// processor folder LeRobot caches), and the weights of `GROOT_DIR` (sharded with
/// `model.safetensors.index.json`, or one `model.safetensors`) under `backbone.`.
pub fn load_groot_backbone(
    groot_dir: &Path,
    eagle_dir: &Path,
    device: &Device,
) -> Result<(EagleConfig, EagleBackbone), VlError> {
    let read = |path: PathBuf| -> Result<serde_json::Value, VlError> {
        let text = std::fs::read_to_string(&path).map_err(|e| VlError::File {
            path: path.clone(),
            message: e.to_string(),
        })?;
        serde_json::from_str(&text).map_err(|e| VlError::File {
            path,
            message: format!("not JSON: {e}"),
        })
    };
    let groot_config = groot_dir.join("config.json");
    let groot = read(groot_config.clone())?;
    let field_error = |field: &str, what: String| VlError::File {
        path: groot_config.clone(),
        message: format!("field 'backbone_cfg.{field}': {what}"),
    };
    let backbone_cfg = &groot["backbone_cfg"];
    let kept = backbone_cfg["select_layer"].as_u64().ok_or_else(|| {
        field_error(
            "select_layer",
            format!(
                "expected the number of decoder layers kept, found {}",
                backbone_cfg["select_layer"]
            ),
        )
    })? as usize;
    let project_to_dim = match &backbone_cfg["project_to_dim"] {
        serde_json::Value::Null => None,
        x => Some(x.as_u64().ok_or_else(|| {
            field_error(
                "project_to_dim",
                format!("expected an integer or null, found {x}"),
            )
        })? as usize),
    };
    let eagle_config = eagle_dir.join("config.json");
    let config = EagleConfig::from_hf_json(&read(eagle_config.clone())?, kept, project_to_dim)
        .map_err(|e| VlError::File {
            path: eagle_config,
            message: e.to_string(),
        })?;
    let files = checkpoint_files(groot_dir)?;
    let backbone = load_eagle(&config, &files, "backbone.", device)?;
    Ok((config, backbone))
}
