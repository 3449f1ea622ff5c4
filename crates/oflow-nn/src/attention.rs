//! Multi-head self-attention for DiT blocks: fused `qkv` projection with bias, optional
//! per-head RMSNorm on queries and keys, optional RoPE, an additive or boolean mask, and
//! key/value caching (past keys and values are prepended to this call's own).

use burn::module::Module;
use burn::nn::{Linear, RmsNorm, RmsNormConfig};
use burn::tensor::activation::softmax;
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Bool, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::init::SeededInit;
use crate::linear::LinearRows;
use crate::rope::RopeTables;

/// Value added to the scores of forbidden pairs. Finite so a fully masked row cannot produce
/// NaN; `exp` of it underflows to exactly zero, so masked keys have exactly no influence.
pub const MASKED: f32 = -1.0e9;

/// Attention settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AttentionConfig {
    /// Model width.
    pub dim: usize,
    /// Heads (must divide `dim`).
    pub heads: usize,
    /// Per-head RMSNorm on queries and keys (with learned scale).
    pub qk_norm: bool,
    /// Epsilon of the qk RMSNorm.
    pub eps: f64,
}

/// Self-attention with a fused `qkv` projection and an output projection `proj`.
#[derive(Module, Debug)]
pub struct Attention {
    /// `[dim] → [3·dim]` (queries, keys, values).
    pub qkv: Linear,
    /// Per-head RMSNorm of the queries.
    pub q_norm: Option<RmsNorm>,
    /// Per-head RMSNorm of the keys.
    pub k_norm: Option<RmsNorm>,
    /// Output projection.
    pub proj: Linear,
    #[module(skip)]
    heads: usize,
}

/// Which key positions each query may attend to.
#[derive(Debug, Clone)]
pub enum AttentionMask {
    /// Added to the scores, `[T_query, T_key]` (0 allowed, large negative forbidden).
    Additive(Tensor<2>),
    /// `true` where attending is allowed, `[T_query, T_key]`.
    Allowed(Tensor<2, Bool>),
}

impl AttentionMask {
    fn additive(&self) -> Tensor<2> {
        match self {
            Self::Additive(t) => t.clone(),
            Self::Allowed(allowed) => {
                let [q, k] = allowed.dims();
                Tensor::<2>::zeros([q, k], &allowed.device())
                    .mask_fill(allowed.clone().bool_not(), MASKED)
            }
        }
    }
}

/// Keys and values of some tokens, `[B, H, T, head_dim]` each (keys normed and rotated).
#[derive(Debug, Clone)]
pub struct KeyValue {
    /// Keys.
    pub keys: Tensor<4>,
    /// Values.
    pub values: Tensor<4>,
}

impl KeyValue {
    /// Append `other`'s tokens after these.
    pub fn concat(&self, other: &KeyValue) -> KeyValue {
        KeyValue {
            keys: Tensor::cat(vec![self.keys.clone(), other.keys.clone()], 2),
            values: Tensor::cat(vec![self.values.clone(), other.values.clone()], 2),
        }
    }

    /// Number of tokens.
    pub fn len(&self) -> usize {
        self.keys.dims()[2]
    }

    /// Whether there are no tokens.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl AttentionConfig {
    /// Build with xavier-uniform projections and zero biases (DiT's init), drawn from `init`.
    pub fn init(&self, init: &mut SeededInit, device: &Device) -> Attention {
        assert!(self.dim.is_multiple_of(self.heads), "heads must divide dim");
        let hd = self.dim / self.heads;
        let norm = || {
            self.qk_norm
                .then(|| RmsNormConfig::new(hd).with_epsilon(self.eps).init(device))
        };
        Attention {
            qkv: init.xavier_linear(self.dim, 3 * self.dim, device),
            q_norm: norm(),
            k_norm: norm(),
            proj: init.xavier_linear(self.dim, self.dim, device),
            heads: self.heads,
        }
    }
}

/// `softmax(q·kᵀ/√d + mask)·v`.
///
/// On the CPU backend without autodiff (rollouts, evaluation, serving) it runs burn-flex's
/// fused attention, which scales, masks, normalizes and multiplies per head without
/// materializing the intermediate tensors ([`fused_attention_applies`]). Under autodiff, and
/// on the GPU backends, it stays the composition of matmuls and softmax whose backward burn
/// knows (burn's own autodiff attention is that composition too, with two extra clamps), so
/// training results do not depend on it.
///
/// # Shapes
/// `q`: `[B, H, Tq, d]`, `k`, `v`: `[B, H, Tk, d]`, mask `[Tq, Tk]` → `[B, H, Tq, d]`.
pub fn scaled_dot_product(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    mask: Option<&AttentionMask>,
) -> Tensor<4> {
    if fused_attention_applies(&q.device()) {
        return fused_scaled_dot_product(q, k, v, mask);
    }
    let d = q.dims()[3];
    let mut scores = q.matmul(k.swap_dims(2, 3)) * (1.0 / (d as f64).sqrt());
    if let Some(mask) = mask {
        scores = scores + mask.additive().unsqueeze::<4>();
    }
    softmax(scores, 3).matmul(v)
}

/// Whether attention on `device` takes burn's fused kernel: the CPU backend (flex) without
/// autodiff, where the kernel is measured (docs/BENCHMARKS.md, "The CPU path") and tested
/// against the composition with this project's broadcast `[1, 1, Tq, Tk]` masks. An autodiff
/// device needs the composition's backward; the cubecl backends' flash kernel is not
/// checked against those masks here, so they keep the composition.
pub fn fused_attention_applies(device: &Device) -> bool {
    // Device equality ignores autodiff, hence the two checks.
    !device.is_autodiff() && *device == Device::flex()
}

/// [`scaled_dot_product`] through `burn::tensor::module::attention`: the mask broadcast over
/// batch and heads as a `[1, 1, Tq, Tk]` boolean (blocked where not allowed) or additive bias.
fn fused_scaled_dot_product(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    mask: Option<&AttentionMask>,
) -> Tensor<4> {
    let (blocked, bias) = match mask {
        None => (None, None),
        Some(AttentionMask::Allowed(allowed)) => {
            let [tq, tk] = allowed.dims();
            (
                Some(allowed.clone().bool_not().reshape([1, 1, tq, tk])),
                None,
            )
        }
        Some(AttentionMask::Additive(add)) => {
            let [tq, tk] = add.dims();
            (None, Some(add.clone().reshape([1, 1, tq, tk])))
        }
    };
    attention(q, k, v, blocked, bias, AttentionModuleOptions::default())
}

impl Attention {
    /// Heads.
    pub fn heads(&self) -> usize {
        self.heads
    }

    /// Attend from `x` to `past` (if any) followed by `x` itself. Returns the output and the
    /// keys/values of `x` (for a cache).
    ///
    /// # Shapes
    /// `x`: `[B, T, dim]`; `rope` covers the T tokens of `x`; `mask`: `[T, T_past + T]`;
    /// output `[B, T, dim]`.
    pub fn forward(
        &self,
        x: Tensor<3>,
        rope: Option<&RopeTables>,
        mask: Option<&AttentionMask>,
        past: Option<&KeyValue>,
    ) -> (Tensor<3>, KeyValue) {
        let [b, t, dim] = x.dims();
        let h = self.heads;
        let hd = dim / h;
        let qkv = self.qkv.rows(x).reshape([b, t, 3, h, hd]);
        let part = |i: usize| {
            qkv.clone()
                .slice([0..b, 0..t, i..i + 1, 0..h, 0..hd])
                .reshape([b, t, h, hd])
                .swap_dims(1, 2)
        };
        let (mut q, mut k, v) = (part(0), part(1), part(2));
        if let Some(norm) = &self.q_norm {
            q = norm.forward(q);
        }
        if let Some(norm) = &self.k_norm {
            k = norm.forward(k);
        }
        if let Some(rope) = rope {
            q = rope.apply(q);
            k = rope.apply(k);
        }
        let own = KeyValue { keys: k, values: v };
        let all = match past {
            Some(past) => past.concat(&own),
            None => own.clone(),
        };
        let out = scaled_dot_product(q, all.keys, all.values, mask)
            .swap_dims(1, 2)
            .reshape([b, t, dim]);
        (self.proj.rows(out), own)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, TensorData};

    fn config() -> AttentionConfig {
        AttentionConfig {
            dim: 16,
            heads: 2,
            qk_norm: true,
            eps: 1e-6,
        }
    }

    #[test]
    fn boolean_and_additive_masks_agree_and_block_exactly() {
        let device = Device::flex();
        let attn = config().init(&mut SeededInit::new(0), &device);
        let x = Tensor::<3>::random([2, 4, 16], Distribution::Normal(0.0, 1.0), &device);
        // Causal over 4 tokens.
        let allowed: Vec<bool> = (0..16).map(|i| i % 4 <= i / 4).collect();
        let allowed = Tensor::<2, Bool>::from_data(TensorData::new(allowed, [4, 4]), &device);
        let bool_mask = AttentionMask::Allowed(allowed.clone());
        let add_mask = AttentionMask::Additive(bool_mask.additive());
        let (a, _) = attn.forward(x.clone(), None, Some(&bool_mask), None);
        let (b, _) = attn.forward(x.clone(), None, Some(&add_mask), None);
        assert!((a.clone() - b).abs().max().into_scalar::<f32>() == 0.0);
        // Changing the last token leaves the first three outputs bit-identical.
        let mut y = x.clone();
        y = y.slice_assign(
            [0..2, 3..4, 0..16],
            Tensor::random([2, 1, 16], Distribution::Normal(0.0, 1.0), &device),
        );
        let (c, _) = attn.forward(y, None, Some(&bool_mask), None);
        let early = |t: Tensor<3>| t.slice([0..2, 0..3, 0..16]);
        assert_eq!(early(a).into_data(), early(c).into_data());
    }

    #[test]
    fn fused_inference_attention_matches_the_training_composition() {
        let inference = Device::flex();
        let training = Device::flex().autodiff();
        let q = Tensor::<4>::random([2, 3, 10, 8], Distribution::Normal(0.0, 1.0), &inference);
        let k = Tensor::<4>::random([2, 3, 14, 8], Distribution::Normal(0.0, 1.0), &inference);
        let v = Tensor::<4>::random([2, 3, 14, 8], Distribution::Normal(0.0, 1.0), &inference);
        // Block-causal over a 4-token past and 10 new tokens; row 0 sees only the past.
        let allowed: Vec<bool> = (0..10 * 14).map(|i| i % 14 <= 4 + i / 14).collect();
        let allowed = Tensor::<2, Bool>::from_data(TensorData::new(allowed, [10, 14]), &inference);
        let on = |t: &Tensor<4>| Tensor::<4>::from_data(t.to_data(), &training);
        assert!(fused_attention_applies(&inference) && !fused_attention_applies(&training));
        for mask in [
            None,
            Some(AttentionMask::Allowed(allowed.clone())),
            Some(AttentionMask::Additive(
                AttentionMask::Allowed(allowed.clone()).additive(),
            )),
        ] {
            let fused = scaled_dot_product(q.clone(), k.clone(), v.clone(), mask.as_ref());
            let mask_t = mask.as_ref().map(|m| match m {
                AttentionMask::Allowed(a) => {
                    AttentionMask::Allowed(Tensor::from_data(a.to_data(), &training))
                }
                AttentionMask::Additive(a) => {
                    AttentionMask::Additive(Tensor::from_data(a.to_data(), &training))
                }
            });
            let composed = scaled_dot_product(on(&q), on(&k), on(&v), mask_t.as_ref());
            let composed = Tensor::<4>::from_data(composed.to_data(), &inference);
            let diff = (fused - composed).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-5, "fused and composed attention differ by {diff}");
        }
    }

    #[test]
    fn cached_keys_give_the_same_output_as_one_pass() {
        let device = Device::flex();
        let attn = config().init(&mut SeededInit::new(0), &device);
        let x = Tensor::<3>::random([1, 6, 16], Distribution::Normal(0.0, 1.0), &device);
        // Tokens 0..4 then 4..6, the second block attending to everything before it.
        let (full, _) = attn.forward(x.clone(), None, None, None);
        let (_, past) = attn.forward(x.clone().slice([0..1, 0..4, 0..16]), None, None, None);
        // The first pass's keys are those of tokens 0..4 alone, same as inside the full pass.
        let (tail, own) = attn.forward(x.slice([0..1, 4..6, 0..16]), None, None, Some(&past));
        assert_eq!(own.len(), 2);
        let want = full.slice([0..1, 4..6, 0..16]);
        assert!((tail - want).abs().max().into_scalar::<f32>() < 1e-5);
    }
}
