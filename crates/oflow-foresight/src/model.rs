//! The foresight DiT: latent patches of several frames in, flow-matching velocities out.
//!
//! Tokens are the patches of each frame (one token per DINOv2 patch), frame-major. Attention is
//! causal across frames and dense within a frame; every frame has its own timestep, embedded
//! once and broadcast to its tokens through adaLN-Zero. Positions are 3D RoPE over
//! (frame, row, col). The adaLN linears and the output projection start at zero, so an
//! untrained model predicts zero velocity and every block starts as the identity.

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::activation::silu;
use burn::tensor::{Bool, Device, Tensor, TensorData};
use oflow_nn::TIME_SCALE;
use oflow_nn::activation::gelu_tanh;
use oflow_nn::attention::{Attention, AttentionConfig, AttentionMask, KeyValue};
use oflow_nn::embedding::{SinusoidalConfig, TimestepEmbedder, TimestepEmbedderConfig};
use oflow_nn::init::SeededInit;
use oflow_nn::linear::LinearRows;
use oflow_nn::norm::{layer_norm, modulate};
use oflow_nn::rope::{RopeConfig, video_positions};
use serde::{Deserialize, Serialize};

use crate::ForesightError;

/// Architecture of the foresight DiT.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ForesightConfig {
    /// Latent channels C (768 for DINOv2-B).
    pub latent_dim: usize,
    /// Patch grid `[rows, cols]` of one frame (16×16 for 224 px at patch 14).
    pub grid: [usize; 2],
    /// Model width d.
    pub hidden: usize,
    /// Transformer blocks.
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// MLP width as a multiple of d (default 4).
    #[serde(default = "default_mlp_ratio")]
    pub mlp_ratio: f64,
    /// RoPE dimensions for (frame, row, col); they sum to the head dimension.
    pub rope_axes: [usize; 3],
    /// RoPE base θ (default 10000).
    #[serde(default = "default_theta")]
    pub rope_theta: f64,
    /// Sinusoidal timestep features (default 256).
    #[serde(default = "default_freq_dim")]
    pub freq_dim: usize,
    /// LayerNorm / RMSNorm epsilon (default 1e-6).
    #[serde(default = "default_eps")]
    pub eps: f64,
}

fn default_mlp_ratio() -> f64 {
    4.0
}
fn default_theta() -> f64 {
    10000.0
}
fn default_freq_dim() -> usize {
    256
}
fn default_eps() -> f64 {
    1e-6
}

impl ForesightConfig {
    /// The paper's model: DINOv2-B latents (16×16×768), width 768, 12 layers, 12 heads of 64
    /// with RoPE split 16 + 24 + 24 as in FAR.
    pub fn paper() -> Self {
        Self {
            latent_dim: 768,
            grid: [16, 16],
            hidden: 768,
            layers: 12,
            heads: 12,
            mlp_ratio: 4.0,
            rope_axes: [16, 24, 24],
            rope_theta: 10000.0,
            freq_dim: 256,
            eps: 1e-6,
        }
    }

    /// Tokens per frame.
    pub fn tokens_per_frame(&self) -> usize {
        self.grid[0] * self.grid[1]
    }

    /// Check the numbers fit together.
    pub fn validate(&self) -> Result<(), ForesightError> {
        let bad = |m: String| Err(ForesightError::Config(m));
        if self.latent_dim == 0 || self.hidden == 0 || self.layers == 0 || self.heads == 0 {
            return bad("latent_dim, hidden, layers and heads must be positive".into());
        }
        if self.grid[0] == 0 || self.grid[1] == 0 {
            return bad(format!("grid {:?} must be positive", self.grid));
        }
        if !self.hidden.is_multiple_of(self.heads) {
            return bad(format!(
                "hidden = {} is not divisible by heads = {}",
                self.hidden, self.heads
            ));
        }
        let head_dim = self.hidden / self.heads;
        if self.rope_axes.iter().sum::<usize>() != head_dim
            || self.rope_axes.iter().any(|a| *a == 0 || a % 2 == 1)
        {
            return bad(format!(
                "rope_axes {:?} must be positive even numbers summing to the head dimension {head_dim}",
                self.rope_axes
            ));
        }
        if self.freq_dim == 0 || self.freq_dim % 2 == 1 || self.mlp_ratio <= 0.0 {
            return bad("freq_dim must be even and positive, mlp_ratio positive".into());
        }
        Ok(())
    }

    /// Build the model from seed 0 (see [`init_seeded`](Self::init_seeded)).
    pub fn init(&self, device: &Device) -> Result<Foresight, ForesightError> {
        self.init_seeded(0, device)
    }

    /// Build the model: xavier-uniform linears with zero biases, the timestep MLP `N(0, 0.02²)`,
    /// adaLN and output projections zeroed (DiT's init). Every value derives from `seed`, so
    /// the same seed gives the same model on any thread or backend.
    pub fn init_seeded(&self, seed: u64, device: &Device) -> Result<Foresight, ForesightError> {
        self.validate()?;
        let d = self.hidden;
        let mut init = SeededInit::new(seed);
        let mlp_width = (d as f64 * self.mlp_ratio).round() as usize;
        let x_embedder = init.xavier_linear(self.latent_dim, d, device);
        let t_embedder = TimestepEmbedderConfig {
            sinusoidal: SinusoidalConfig::dit(self.freq_dim),
            dim: d,
        }
        .init(&mut init, device);
        let blocks = (0..self.layers)
            .map(|_| DitBlock {
                ada_ln_modulation: init.zero_linear(d, 6 * d, device),
                attn: AttentionConfig {
                    dim: d,
                    heads: self.heads,
                    qk_norm: true,
                    eps: self.eps,
                }
                .init(&mut init, device),
                mlp: Mlp {
                    fc1: init.xavier_linear(d, mlp_width, device),
                    fc2: init.xavier_linear(mlp_width, d, device),
                },
            })
            .collect();
        Ok(Foresight {
            x_embedder,
            t_embedder,
            blocks,
            final_layer: FinalLayer {
                ada_ln_modulation: init.zero_linear(d, 2 * d, device),
                linear: init.zero_linear(d, self.latent_dim, device),
            },
            config: self.clone(),
        })
    }
}

/// The MLP of a block (tanh-GELU).
#[derive(Module, Debug)]
pub struct Mlp {
    /// d → mlp width.
    pub fc1: Linear,
    /// mlp width → d.
    pub fc2: Linear,
}

/// One adaLN-Zero block.
#[derive(Module, Debug)]
pub struct DitBlock {
    /// `SiLU(temb) → (shift, scale, gate) × (attention, MLP)`, zero-initialized.
    pub ada_ln_modulation: Linear,
    /// Self-attention with qk RMSNorm.
    pub attn: Attention,
    /// Feed-forward.
    pub mlp: Mlp,
}

/// Output head: modulated non-affine LayerNorm, then `Linear(d, C)` (zero-initialized).
#[derive(Module, Debug)]
pub struct FinalLayer {
    /// `SiLU(temb) → (shift, scale)`.
    pub ada_ln_modulation: Linear,
    /// d → C.
    pub linear: Linear,
}

/// The foresight model.
#[derive(Module, Debug)]
pub struct Foresight {
    /// Latent patch → token.
    pub x_embedder: Linear,
    /// Per-frame timestep embedding.
    pub t_embedder: TimestepEmbedder,
    /// Transformer blocks.
    pub blocks: Vec<DitBlock>,
    /// Output head.
    pub final_layer: FinalLayer,
    #[module(skip)]
    config: ForesightConfig,
}

/// Keys and values of clean frames already seen, one entry per block.
#[derive(Debug, Clone)]
pub struct KvCache {
    layers: Vec<KeyValue>,
    frames: usize,
}

impl KvCache {
    /// Frames held.
    pub fn frames(&self) -> usize {
        self.frames
    }
}

/// `allowed[i][j]` for `new_frames` frames of `l` tokens attending to `past_frames` frames
/// before them and to themselves, causal across frames and dense within one.
pub fn block_causal_mask(
    past_frames: usize,
    new_frames: usize,
    l: usize,
    device: &Device,
) -> Tensor<2, Bool> {
    let (tq, tk) = (new_frames * l, (past_frames + new_frames) * l);
    let allowed: Vec<bool> = (0..tq * tk)
        .map(|n| {
            let (i, j) = (n / tk, n % tk);
            j / l <= past_frames + i / l
        })
        .collect();
    Tensor::from_data(TensorData::new(allowed, [tq, tk]), device)
}

impl DitBlock {
    /// # Shapes
    /// `x`: `[B, F, L, d]`, `c` (= SiLU(temb)): `[B, F, d]` → `[B, F, L, d]`.
    fn forward(
        &self,
        x: Tensor<4>,
        c: Tensor<3>,
        rope: &oflow_nn::RopeTables,
        mask: Option<&AttentionMask>,
        past: Option<&KeyValue>,
        eps: f64,
    ) -> (Tensor<4>, KeyValue) {
        let [b, f, l, d] = x.dims();
        let m = self
            .ada_ln_modulation
            .rows(c)
            .unsqueeze_dim::<4>(2)
            .chunk(6, 3);
        let (shift_msa, scale_msa, gate_msa) = (m[0].clone(), m[1].clone(), m[2].clone());
        let (shift_mlp, scale_mlp, gate_mlp) = (m[3].clone(), m[4].clone(), m[5].clone());
        let h = modulate(layer_norm(x.clone(), eps), shift_msa, scale_msa).reshape([b, f * l, d]);
        let (a, kv) = self.attn.forward(h, Some(rope), mask, past);
        let x = x + gate_msa * a.reshape([b, f, l, d]);
        let h = modulate(layer_norm(x.clone(), eps), shift_mlp, scale_mlp);
        let h = self.mlp.fc2.rows(gelu_tanh(self.mlp.fc1.rows(h)));
        (x + gate_mlp * h, kv)
    }
}

impl Foresight {
    /// The architecture.
    pub fn config(&self) -> &ForesightConfig {
        &self.config
    }

    fn check_input(&self, latents: &Tensor<4>, times: &[f32]) -> Result<(), ForesightError> {
        let [b, f, l, c] = latents.dims();
        let want_l = self.config.tokens_per_frame();
        if l != want_l || c != self.config.latent_dim {
            return Err(ForesightError::Shape(format!(
                "latents are [{b}, {f}, {l}, {c}], expected [B, F, {want_l}, {}] (grid {:?}, latent_dim {})",
                self.config.latent_dim, self.config.grid, self.config.latent_dim
            )));
        }
        if times.len() != b * f {
            return Err(ForesightError::Shape(format!(
                "{} times for {b} sequences of {f} frames, expected {}",
                times.len(),
                b * f
            )));
        }
        Ok(())
    }

    /// Blocks over `latents` placed after `past` frames; returns the last hidden state and each
    /// block's keys/values of these frames.
    fn run_blocks(
        &self,
        latents: Tensor<4>,
        times: &[f32],
        past: Option<&KvCache>,
    ) -> Result<(Tensor<4>, Tensor<3>, Vec<KeyValue>), ForesightError> {
        self.check_input(&latents, times)?;
        let [b, f, l, _] = latents.dims();
        let device = latents.device();
        let d = self.config.hidden;
        let past_frames = past.map_or(0, |p| p.frames);
        let scaled: Vec<f32> = times.iter().map(|t| t * TIME_SCALE).collect();
        let c = silu(self.t_embedder.forward(&scaled, &device).reshape([b, f, d]));
        let rope = RopeConfig {
            axes: self.config.rope_axes.to_vec(),
            theta: self.config.rope_theta,
        }
        .tables(
            &video_positions(past_frames, f, self.config.grid[0], self.config.grid[1]),
            &device,
        );
        // One frame attends densely to itself and everything cached: no mask needed.
        let mask =
            (f > 1).then(|| AttentionMask::Allowed(block_causal_mask(past_frames, f, l, &device)));
        let mut x = self.x_embedder.rows(latents);
        let mut kvs = Vec::with_capacity(self.blocks.len());
        for (i, block) in self.blocks.iter().enumerate() {
            let (y, kv) = block.forward(
                x,
                c.clone(),
                &rope,
                mask.as_ref(),
                past.map(|p| &p.layers[i]),
                self.config.eps,
            );
            x = y;
            kvs.push(kv);
        }
        Ok((x, c, kvs))
    }

    fn head(&self, x: Tensor<4>, c: Tensor<3>) -> Tensor<4> {
        let m = self
            .final_layer
            .ada_ln_modulation
            .rows(c)
            .unsqueeze_dim::<4>(2)
            .chunk(2, 3);
        let h = modulate(layer_norm(x, self.config.eps), m[0].clone(), m[1].clone());
        self.final_layer.linear.rows(h)
    }

    /// Velocities of every frame, attending causally across frames.
    ///
    /// # Shapes
    /// `latents`: `[B, F, L, C]` (normalized); `times`: `B·F` values in `[0, 1]`, frame-major
    /// per sequence (1 marks a clean frame) → `[B, F, L, C]`.
    pub fn forward(&self, latents: Tensor<4>, times: &[f32]) -> Result<Tensor<4>, ForesightError> {
        let (x, c, _) = self.run_blocks(latents, times, None)?;
        Ok(self.head(x, c))
    }

    /// Add clean frames (t = 1) to a cache, computing their keys and values once.
    ///
    /// # Shapes
    /// `frames`: `[B, F, L, C]`.
    pub fn extend_cache(
        &self,
        cache: Option<KvCache>,
        frames: Tensor<4>,
    ) -> Result<KvCache, ForesightError> {
        let [b, f, _, _] = frames.dims();
        let (_, _, kvs) = self.run_blocks(frames, &vec![1.0; b * f], cache.as_ref())?;
        Ok(match cache {
            None => KvCache {
                layers: kvs,
                frames: f,
            },
            Some(cache) => KvCache {
                layers: cache
                    .layers
                    .iter()
                    .zip(&kvs)
                    .map(|(old, new)| old.concat(new))
                    .collect(),
                frames: cache.frames + f,
            },
        })
    }

    /// Velocity of one noisy frame at time `t` following the cached clean frames.
    ///
    /// # Shapes
    /// `noisy`: `[B, 1, L, C]` → `[B, 1, L, C]`.
    pub fn velocity_cached(
        &self,
        cache: &KvCache,
        noisy: Tensor<4>,
        t: f32,
    ) -> Result<Tensor<4>, ForesightError> {
        let b = noisy.dims()[0];
        if noisy.dims()[1] != 1 {
            return Err(ForesightError::Shape(format!(
                "velocity_cached takes one frame, got {}",
                noisy.dims()[1]
            )));
        }
        let (x, c, _) = self.run_blocks(noisy, &vec![t; b], Some(cache))?;
        Ok(self.head(x, c))
    }
}
