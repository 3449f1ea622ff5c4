//! The GR00T-N1.5 flow-matching action head with OFlow's object branch.
//!
//! Struct tree = checkpoint key tree (after the short remap in [`crate::load`]):
//! `state_encoder`, `action_encoder`, `action_decoder`, `future_tokens`, `position_embedding`,
//! `vlln`, `vl_self_attention.transformer_blocks.*`, `model.timestep_encoder`,
//! `model.transformer_blocks.*`, `model.proj_out_{1,2}`. The object branch lives in the
//! cross-attention blocks (`obj_norm`, `to_k_obj`, `to_v_obj`) and the head
//! (`obj_frame_embed`, `obj_level_embed`); `to_v_obj` starts at zero, so a freshly added
//! branch leaves the pretrained head's output exactly unchanged.

use burn::module::{Module, Param};
use burn::nn::{Embedding, LayerNorm, LayerNormConfig, Linear};
use burn::tensor::activation::silu;
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use oflow_nn::init::SeededInit;
use oflow_nn::linear::LinearRows;
use oflow_nn::norm::layer_norm;
use serde::{Deserialize, Serialize};

use crate::ActionExpertError;
use crate::layers::{
    AdaLayerNorm, Attention, CategorySpecificMlp, FeedForward, MultiEmbodimentActionEncoder,
    VlBlock, bucket_sinusoid,
};

/// Sizes of the head. Defaults are GR00T-N1.5-3B's; a config file names only what differs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActionHeadConfig {
    /// Padded action width (32).
    pub action_dim: usize,
    /// Actions per chunk (16).
    pub action_horizon: usize,
    /// Padded state width (64).
    pub max_state_dim: usize,
    /// State-encoder hidden width and DiT output width (1024).
    pub hidden_size: usize,
    /// Token width = DiT heads × head dim (1536).
    pub input_embedding_dim: usize,
    /// VL feature width (2048).
    pub backbone_embedding_dim: usize,
    /// Embodiment slots of the category-specific layers (32).
    pub max_num_embodiments: usize,
    /// Learned future tokens (32).
    pub num_target_vision_tokens: usize,
    /// Rows of the action position embedding (1024).
    pub max_seq_len: usize,
    /// DiT blocks (16); even blocks cross-attend to the VL tokens, odd blocks self-attend.
    pub dit_layers: usize,
    /// DiT heads (32).
    pub dit_heads: usize,
    /// DiT head width (48).
    pub dit_head_dim: usize,
    /// VL self-attention blocks (4).
    pub vl_layers: usize,
    /// VL self-attention heads (32).
    pub vl_heads: usize,
    /// VL self-attention head width (64).
    pub vl_head_dim: usize,
    /// Euler steps at inference (4).
    pub num_inference_timesteps: usize,
    /// Time buckets (1000): the head sees `⌊t·1000⌋`.
    pub num_timestep_buckets: usize,
    /// The OFlow object branch; `None` is the plain GR00T head.
    #[serde(default)]
    pub objects: Option<ObjectBranchConfig>,
}

/// OFlow's object tokens: `S` (width `latent_dim`) from `frames` predicted frames with
/// `levels` granularity levels each.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectBranchConfig {
    /// Width of the prototypes (the latent width, 768 for DINOv2-B).
    pub latent_dim: usize,
    /// Predicted frames M (4).
    pub frames: usize,
    /// Granularity levels (4: K = 1, 2, 4, 8).
    pub levels: usize,
}

impl Default for ActionHeadConfig {
    fn default() -> Self {
        Self::gr00t_n15()
    }
}

impl ActionHeadConfig {
    /// GR00T-N1.5-3B's action head.
    pub fn gr00t_n15() -> Self {
        Self {
            action_dim: 32,
            action_horizon: 16,
            max_state_dim: 64,
            hidden_size: 1024,
            input_embedding_dim: 1536,
            backbone_embedding_dim: 2048,
            max_num_embodiments: 32,
            num_target_vision_tokens: 32,
            max_seq_len: 1024,
            dit_layers: 16,
            dit_heads: 32,
            dit_head_dim: 48,
            vl_layers: 4,
            vl_heads: 32,
            vl_head_dim: 64,
            num_inference_timesteps: 4,
            num_timestep_buckets: 1000,
            objects: None,
        }
    }

    /// Check that the widths fit together.
    pub fn validate(&self) -> Result<(), ActionExpertError> {
        let bad = |m: String| Err(ActionExpertError::Config(m));
        if self.dit_heads * self.dit_head_dim != self.input_embedding_dim {
            return bad(format!(
                "dit_heads × dit_head_dim = {} × {} must equal input_embedding_dim = {}",
                self.dit_heads, self.dit_head_dim, self.input_embedding_dim
            ));
        }
        if self.vl_heads * self.vl_head_dim != self.backbone_embedding_dim {
            return bad(format!(
                "vl_heads × vl_head_dim = {} × {} must equal backbone_embedding_dim = {}",
                self.vl_heads, self.vl_head_dim, self.backbone_embedding_dim
            ));
        }
        if self.action_horizon > self.max_seq_len || self.action_horizon == 0 {
            return bad(format!(
                "action_horizon = {} must be in 1..={} (max_seq_len)",
                self.action_horizon, self.max_seq_len
            ));
        }
        if !self.input_embedding_dim.is_multiple_of(2) || self.max_num_embodiments == 0 {
            return bad("input_embedding_dim must be even and max_num_embodiments positive".into());
        }
        Ok(())
    }

    /// A head with seeded weights (GR00T-style init; the object branch's values at zero).
    pub fn init(&self, seed: u64, device: &Device) -> Result<ActionHead, ActionExpertError> {
        self.validate()?;
        let mut init = SeededInit::new(seed);
        let (e, d, c, v) = (
            self.max_num_embodiments,
            self.input_embedding_dim,
            self.hidden_size,
            self.backbone_embedding_dim,
        );
        let layer_norm_affine =
            |width: usize| LayerNormConfig::new(width).with_epsilon(1e-5).init(device);
        let blocks = (0..self.dit_layers)
            .map(|i| {
                let cross = i % 2 == 0;
                DitBlock {
                    norm1: AdaLayerNorm {
                        linear: init.xavier_linear(d, 2 * d, device),
                    },
                    attn1: Attention::init(
                        d,
                        if cross { v } else { d },
                        self.dit_heads,
                        self.dit_head_dim,
                        &mut init,
                        device,
                    ),
                    ff: FeedForward::init(d, &mut init, device),
                    objects: match (&self.objects, cross) {
                        (Some(o), true) => Some(ObjectAttention {
                            obj_norm: layer_norm_affine(o.latent_dim),
                            to_k_obj: init.xavier_linear(o.latent_dim, d, device),
                            to_v_obj: init.zero_linear(o.latent_dim, d, device),
                        }),
                        _ => None,
                    },
                }
            })
            .collect();
        let embedding = |rows: usize, init: &mut SeededInit| Embedding {
            weight: init.normal([rows, d], 0.02, device),
        };
        Ok(ActionHead {
            state_encoder: CategorySpecificMlp::init(
                e,
                self.max_state_dim,
                c,
                d,
                &mut init,
                device,
            ),
            action_encoder: MultiEmbodimentActionEncoder::init(
                e,
                self.action_dim,
                d,
                &mut init,
                device,
            ),
            action_decoder: CategorySpecificMlp::init(e, c, c, self.action_dim, &mut init, device),
            future_tokens: embedding(self.num_target_vision_tokens, &mut init),
            position_embedding: embedding(self.max_seq_len, &mut init),
            vlln: layer_norm_affine(v),
            vl_self_attention: VlSelfAttention {
                transformer_blocks: (0..self.vl_layers)
                    .map(|_| VlBlock {
                        norm1: layer_norm_affine(v),
                        attn1: Attention::init(
                            v,
                            v,
                            self.vl_heads,
                            self.vl_head_dim,
                            &mut init,
                            device,
                        ),
                        norm3: layer_norm_affine(v),
                        ff: FeedForward::init(v, &mut init, device),
                    })
                    .collect(),
            },
            model: Dit {
                timestep_encoder: TimestepEncoder {
                    timestep_embedder: TimestepEmbedder {
                        linear_1: init.xavier_linear(256, d, device),
                        linear_2: init.xavier_linear(d, d, device),
                    },
                },
                transformer_blocks: blocks,
                proj_out_1: init.xavier_linear(d, 2 * d, device),
                proj_out_2: init.xavier_linear(d, c, device),
            },
            obj_frame_embed: self
                .objects
                .as_ref()
                .map(|o| init.normal([o.frames, o.latent_dim], 0.02, device)),
            obj_level_embed: self
                .objects
                .as_ref()
                .map(|o| init.normal([o.levels, o.latent_dim], 0.02, device)),
            config: self.clone(),
        })
    }
}

/// diffusers `TimestepEmbedding`: `linear_2(silu(linear_1(x)))`.
#[derive(Module, Debug)]
pub struct TimestepEmbedder {
    /// `256 → D`.
    pub linear_1: Linear,
    /// `D → D`.
    pub linear_2: Linear,
}

/// The DiT's timestep encoder.
#[derive(Module, Debug)]
pub struct TimestepEncoder {
    /// Sinusoid → MLP.
    pub timestep_embedder: TimestepEmbedder,
}

/// Substrings that mark a parameter path (equally, a checkpoint key) as OFlow's object
/// branch: the `obj_frame_embed` / `obj_level_embed` embeddings and every block's `objects`.
/// A GR00T or `plain` checkpoint holds none of them.
pub const OBJECT_BRANCH_KEY_PARTS: [&str; 2] = ["obj_", ".objects."];

/// Whether `key` (a parameter path or checkpoint key) belongs to the object branch.
pub fn is_object_branch_key(key: &str) -> bool {
    OBJECT_BRANCH_KEY_PARTS
        .iter()
        .any(|part| key.contains(part))
}

/// OFlow's extra keys and values over the object tokens, sharing the block's queries.
#[derive(Module, Debug)]
pub struct ObjectAttention {
    /// LayerNorm of the object tokens (affine).
    pub obj_norm: LayerNorm,
    /// Keys, `latent_dim → D`.
    pub to_k_obj: Linear,
    /// Values, `latent_dim → D`, zero-initialized.
    pub to_v_obj: Linear,
}

/// A DiT block: `h += Attn(AdaLN(h, temb), kv)`, `h += FF(LN(h))`.
#[derive(Module, Debug)]
pub struct DitBlock {
    /// AdaLN on the timestep embedding.
    pub norm1: AdaLayerNorm,
    /// Cross-attention to the VL tokens (even blocks) or self-attention (odd blocks).
    pub attn1: Attention,
    /// Feed-forward (after a non-affine LayerNorm, eps 1e-5).
    pub ff: FeedForward,
    /// The object branch (cross-attention blocks of an OFlow head).
    pub objects: Option<ObjectAttention>,
}

/// The action DiT.
#[derive(Module, Debug)]
pub struct Dit {
    /// Timestep embedding.
    pub timestep_encoder: TimestepEncoder,
    /// Blocks.
    pub transformer_blocks: Vec<DitBlock>,
    /// Output modulation `D → 2D` (shift first).
    pub proj_out_1: Linear,
    /// Output projection `D → hidden_size`.
    pub proj_out_2: Linear,
}

/// The VL self-attention stack.
#[derive(Module, Debug)]
pub struct VlSelfAttention {
    /// Blocks.
    pub transformer_blocks: Vec<VlBlock>,
}

/// The head.
#[derive(Module, Debug)]
pub struct ActionHead {
    /// State `[B, 1, S]` → one token.
    pub state_encoder: CategorySpecificMlp,
    /// Noisy actions + time → action tokens.
    pub action_encoder: MultiEmbodimentActionEncoder,
    /// DiT output → velocity.
    pub action_decoder: CategorySpecificMlp,
    /// Learned future tokens `[F, D]`.
    pub future_tokens: Embedding,
    /// Position embedding of the action tokens `[max_seq_len, D]`.
    pub position_embedding: Embedding,
    /// LayerNorm of the VL features.
    pub vlln: LayerNorm,
    /// Self-attention over the VL features.
    pub vl_self_attention: VlSelfAttention,
    /// The DiT.
    pub model: Dit,
    /// Learned embedding of the predicted-frame index, added to the object tokens `[M, d]`.
    pub obj_frame_embed: Option<Param<Tensor<2>>>,
    /// Learned embedding of the granularity level `[levels, d]`.
    pub obj_level_embed: Option<Param<Tensor<2>>>,
    /// Sizes (not a parameter).
    #[module(skip)]
    pub config: ActionHeadConfig,
}

/// Object tokens for the OFlow branch.
#[derive(Debug, Clone)]
pub struct ObjectTokens {
    /// `[B, N_obj, latent_dim]` prototypes (frames × levels' centroids).
    pub tokens: Tensor<3>,
    /// Predicted-frame index of each token (`< frames`).
    pub frames: Vec<usize>,
    /// Level index of each token (`< levels`).
    pub levels: Vec<usize>,
}

/// Inputs of one velocity evaluation besides the noisy actions.
#[derive(Debug, Clone)]
pub struct Conditioning {
    /// Processed VL tokens `[B, T_vl, V]` (after [`ActionHead::process_vl`]).
    pub vl: Tensor<3>,
    /// Which VL tokens are real (`[B, T_vl]`, true = attend); `None` attends to all of
    /// them, as GR00T does.
    pub vl_mask: Option<Tensor<2, Bool>>,
    /// State tokens `[B, 1, D]` (after the state encoder).
    pub state: Tensor<3>,
    /// Embodiment of each sample `[B]`.
    pub embodiment: Tensor<1, Int>,
    /// Object tokens for the OFlow branch (ignored by a head without one).
    pub objects: Option<ObjectTokens>,
}

impl ActionHead {
    /// The sizes.
    pub fn config(&self) -> &ActionHeadConfig {
        &self.config
    }

    /// `vlln` then the VL self-attention stack.
    ///
    /// # Shapes
    /// `[B, T_vl, V]` → `[B, T_vl, V]`.
    pub fn process_vl(&self, vl: Tensor<3>, mask: Option<&Tensor<2, Bool>>) -> Tensor<3> {
        let mut h = self.vlln.forward(vl);
        for block in &self.vl_self_attention.transformer_blocks {
            h = block.forward(h, mask);
        }
        h
    }

    /// Everything that does not depend on the noisy actions, computed once per chunk.
    pub fn condition(
        &self,
        vl: Tensor<3>,
        vl_mask: Option<Tensor<2, Bool>>,
        state: Tensor<3>,
        embodiment: Tensor<1, Int>,
        objects: Option<ObjectTokens>,
    ) -> Result<Conditioning, ActionExpertError> {
        let [b, _, v] = vl.dims();
        let [bs, one, s] = state.dims();
        if v != self.config.backbone_embedding_dim
            || bs != b
            || one != 1
            || s != self.config.max_state_dim
        {
            return Err(ActionExpertError::Shape(format!(
                "VL tokens [{b}, _, {v}] and state [{bs}, {one}, {s}]: expected [B, T, {}] and [B, 1, {}]",
                self.config.backbone_embedding_dim, self.config.max_state_dim
            )));
        }
        if embodiment.dims()[0] != b {
            return Err(ActionExpertError::Shape(format!(
                "{} embodiment ids for {b} samples",
                embodiment.dims()[0]
            )));
        }
        let ids = embodiment.clone().into_data().convert::<i64>();
        let ids = ids.as_slice::<i64>().map_err(|e| {
            ActionExpertError::Shape(format!("embodiment ids are not readable as i64: {e:?}"))
        })?;
        if let Some(&bad) = ids
            .iter()
            .find(|&&id| id < 0 || id as usize >= self.config.max_num_embodiments)
        {
            return Err(ActionExpertError::Shape(format!(
                "embodiment id {bad}: expected 0..{} (max_num_embodiments)",
                self.config.max_num_embodiments
            )));
        }
        let vl = self.process_vl(vl, vl_mask.as_ref());
        let state = self.state_encoder.forward(state, &embodiment);
        Ok(Conditioning {
            vl,
            vl_mask,
            state,
            embodiment,
            objects,
        })
    }

    /// The time bucket GR00T feeds the head: `⌊t·1000⌋` (truncation, f32 product).
    pub fn bucket(&self, t: f32) -> i64 {
        ((t * self.config.num_timestep_buckets as f32) as i64).max(0)
    }

    /// The predicted velocity `v(x_t, t)` of the action chunk.
    ///
    /// # Shapes
    /// `actions`: `[B, H, A]`, `buckets`: one per sample → `[B, H, A]`.
    pub fn velocity(
        &self,
        actions: Tensor<3>,
        buckets: &[i64],
        cond: &Conditioning,
    ) -> Result<Tensor<3>, ActionExpertError> {
        let [b, h, a] = actions.dims();
        let cfg = &self.config;
        if h != cfg.action_horizon || a != cfg.action_dim || buckets.len() != b {
            return Err(ActionExpertError::Shape(format!(
                "actions [{b}, {h}, {a}] with {} time buckets: expected [B, {}, {}] and B buckets",
                buckets.len(),
                cfg.action_horizon,
                cfg.action_dim
            )));
        }
        let device = actions.device();
        let d = cfg.input_embedding_dim;
        let action_tokens = self
            .action_encoder
            .forward(actions, buckets, &cond.embodiment)
            + self
                .position_embedding
                .weight
                .val()
                .slice([0..h, 0..d])
                .unsqueeze_dim::<3>(0);
        let future = self
            .future_tokens
            .weight
            .val()
            .unsqueeze_dim::<3>(0)
            .expand([b, cfg.num_target_vision_tokens, d]);
        let mut x = Tensor::cat(vec![cond.state.clone(), future, action_tokens], 1);

        let temb = self.timestep_embedding(buckets, &device);
        let objects = self.object_tokens(cond)?;
        for (i, block) in self.model.transformer_blocks.iter().enumerate() {
            let n = block.norm1.forward(x.clone(), temb.clone());
            let attn = &block.attn1;
            let a = if i % 2 == 0 {
                let q = attn.split(attn.to_q.rows(n));
                let k = attn.split(attn.to_k.rows(cond.vl.clone()));
                let v = attn.split(attn.to_v.rows(cond.vl.clone()));
                let mut mixed = Attention::attend(q.clone(), k, v, cond.vl_mask.as_ref());
                if let (Some(branch), Some(s)) = (&block.objects, &objects) {
                    let s = branch.obj_norm.forward(s.clone());
                    let k = attn.split(branch.to_k_obj.rows(s.clone()));
                    let v = attn.split(branch.to_v_obj.rows(s));
                    mixed = mixed + Attention::attend(q, k, v, None);
                }
                attn.to_out.rows(mixed)
            } else {
                attn.forward(n.clone(), n, None)
            };
            x = x + a;
            x = x.clone() + block.ff.forward(layer_norm(x, 1e-5));
        }
        let e = self.model.proj_out_1.rows(silu(temb)).unsqueeze_dim::<3>(1);
        let [shift, scale] = e.chunk(2, 2).try_into().expect("two chunks");
        let out = self
            .model
            .proj_out_2
            .rows(layer_norm(x, 1e-6) * (scale + 1.0) + shift);
        let pred = self.action_decoder.forward(out, &cond.embodiment);
        let n = pred.dims()[1];
        Ok(pred.slice([0..b, n - h..n, 0..a]))
    }

    /// `temb` `[B, D]` from the time buckets.
    fn timestep_embedding(&self, buckets: &[i64], device: &Device) -> Tensor<2> {
        let emb = &self.model.timestep_encoder.timestep_embedder;
        let features = bucket_sinusoid(buckets, 256, false, device);
        emb.linear_2.rows(silu(emb.linear_1.rows(features)))
    }

    /// Object tokens with their frame and level embeddings added, or `None` without a branch.
    fn object_tokens(&self, cond: &Conditioning) -> Result<Option<Tensor<3>>, ActionExpertError> {
        let (Some(branch), Some(objects)) = (&self.config.objects, &cond.objects) else {
            return Ok(None);
        };
        let [b, n, w] = objects.tokens.dims();
        if w != branch.latent_dim
            || objects.frames.len() != n
            || objects.levels.len() != n
            || objects.frames.iter().any(|f| *f >= branch.frames)
            || objects.levels.iter().any(|l| *l >= branch.levels)
        {
            return Err(ActionExpertError::Shape(format!(
                "object tokens [{b}, {n}, {w}] with {} frame and {} level indices: expected width {}, frames < {}, levels < {}",
                objects.frames.len(),
                objects.levels.len(),
                branch.latent_dim,
                branch.frames,
                branch.levels
            )));
        }
        let device = objects.tokens.device();
        let index = |v: &[usize]| {
            Tensor::<1, Int>::from_data(
                TensorData::new(v.iter().map(|i| *i as i64).collect::<Vec<_>>(), [v.len()]),
                &device,
            )
        };
        let frame = self
            .obj_frame_embed
            .as_ref()
            .expect("branch has embeddings");
        let level = self
            .obj_level_embed
            .as_ref()
            .expect("branch has embeddings");
        let added = frame.val().select(0, index(&objects.frames))
            + level.val().select(0, index(&objects.levels));
        Ok(Some(objects.tokens.clone() + added.unsqueeze_dim::<3>(0)))
    }

    /// The training loss: the velocity MSE over the real action entries,
    /// `Σ (v(x_t, t) − (a − ε))² · mask / Σ mask` with `x_t = (1 − t)·ε + t·a` (the project's
    /// convention, GR00T's too). Times come from the caller (GR00T samples
    /// `t = (0.999 − u)/0.999`, `u ~ Beta(1.5, 1)`: `oflow_nn::TimeSampler::gr00t()`).
    ///
    /// # Shapes
    /// `actions`, `mask`, `noise`: `[B, H, A]`, `t`: one per sample → `[1]`.
    pub fn loss(
        &self,
        actions: Tensor<3>,
        mask: Tensor<3>,
        noise: Tensor<3>,
        t: &[f32],
        cond: &Conditioning,
    ) -> Result<Tensor<1>, ActionExpertError> {
        let [b, h, a] = actions.dims();
        if mask.dims() != [b, h, a] || noise.dims() != [b, h, a] || t.len() != b {
            return Err(ActionExpertError::Shape(format!(
                "actions [{b}, {h}, {a}], mask {:?}, noise {:?} and {} times: expected equal shapes and one time per sample",
                mask.dims(),
                noise.dims(),
                t.len()
            )));
        }
        let device = actions.device();
        let times = Tensor::<3>::from_data(TensorData::new(t.to_vec(), [b, 1, 1]), &device);
        let noisy = noise.clone() + (actions.clone() - noise.clone()) * times;
        let target = actions - noise;
        let buckets: Vec<i64> = t.iter().map(|t| self.bucket(*t)).collect();
        let v = self.velocity(noisy, &buckets, cond)?;
        let total = mask.clone().sum().clamp_min(1e-12);
        Ok(((v - target).square() * mask).sum() / total)
    }

    /// GR00T's sampler: `N` Euler steps from `noise` at buckets `⌊k/N · 1000⌋`.
    ///
    /// # Shapes
    /// `noise`: `[B, H, A]` → actions `[B, H, A]` (normalized, padded).
    pub fn sample(
        &self,
        noise: Tensor<3>,
        cond: &Conditioning,
    ) -> Result<Tensor<3>, ActionExpertError> {
        let b = noise.dims()[0];
        let steps = self.config.num_inference_timesteps;
        let mut a = noise;
        for s in 0..steps {
            let t = s as f64 / steps as f64;
            let bucket = (t * self.config.num_timestep_buckets as f64) as i64;
            let v = self.velocity(a.clone(), &vec![bucket; b], cond)?;
            a = a + v * (1.0 / steps as f64);
        }
        Ok(a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, Int};

    #[test]
    fn an_embodiment_id_outside_the_table_is_refused_by_name() {
        let device = Device::flex();
        let config = ActionHeadConfig {
            action_dim: 4,
            action_horizon: 4,
            max_state_dim: 6,
            hidden_size: 16,
            input_embedding_dim: 16,
            backbone_embedding_dim: 12,
            max_num_embodiments: 2,
            num_target_vision_tokens: 2,
            max_seq_len: 16,
            dit_layers: 1,
            dit_heads: 2,
            dit_head_dim: 8,
            vl_layers: 1,
            vl_heads: 2,
            vl_head_dim: 6,
            ..ActionHeadConfig::gr00t_n15()
        };
        let head = config.init(0, &device).unwrap();
        let vl = || Tensor::<3>::random([2, 5, 12], Distribution::Normal(0.0, 1.0), &device);
        let state = || Tensor::<3>::zeros([2, 1, 6], &device);
        let ids = |v: [i64; 2]| Tensor::<1, Int>::from_ints(v, &device);
        assert!(
            head.condition(vl(), None, state(), ids([0, 1]), None)
                .is_ok()
        );
        for bad in [[0, 2], [-1, 0]] {
            let Err(e) = head.condition(vl(), None, state(), ids(bad), None) else {
                panic!("the ids {bad:?} are outside 0..2 and must be refused");
            };
            let e = e.to_string();
            assert!(
                e.contains("embodiment id") && e.contains("0..2 (max_num_embodiments)"),
                "{e}"
            );
        }
    }
}
