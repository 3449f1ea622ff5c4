//! Small pieces of the GR00T head: embodiment-specific ("category-specific") linear layers and
//! MLPs, the multi-embodiment action encoder, the two sinusoidal encodings it uses, diffusers'
//! attention and feed-forward, and the AdaLN used by the DiT blocks.
//!
//! Weight layouts follow the checkpoint: category-specific weights are `[E, in, out]` (the
//! transpose of a PyTorch `nn.Linear`), biases `[E, out]`.

use burn::module::{Module, Param};
use burn::nn::{LayerNorm, Linear};
use burn::tensor::activation::{relu, sigmoid, silu, softmax};
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use oflow_nn::activation::gelu_tanh;
use oflow_nn::attention::fused_attention_applies;
use oflow_nn::init::SeededInit;
use oflow_nn::linear::LinearRows;
use oflow_nn::norm::layer_norm;

/// `y[b] = x[b] · W[id[b]] + b[id[b]]`, one weight matrix per embodiment.
#[derive(Module, Debug)]
pub struct CategorySpecificLinear {
    /// `[E, in, out]`.
    pub weight: Param<Tensor<3>>,
    /// `[E, out]`.
    pub bias: Param<Tensor<2>>,
}

impl CategorySpecificLinear {
    /// PyTorch's default `nn.Linear`-like init: `U(±1/√in)` weight, zero bias.
    pub fn init(
        e: usize,
        d_in: usize,
        d_out: usize,
        init: &mut SeededInit,
        device: &Device,
    ) -> Self {
        let bound = 1.0 / (d_in as f32).sqrt();
        Self {
            weight: init.uniform([e, d_in, d_out], bound, device),
            bias: init.zeros([e, d_out], device),
        }
    }

    /// Every id must be below `E` (the head checks them once per chunk).
    ///
    /// # Shapes
    /// `x`: `[B, T, in]`, `ids`: `[B]` → `[B, T, out]`.
    pub fn forward(&self, x: Tensor<3>, ids: &Tensor<1, Int>) -> Tensor<3> {
        let [e, d_in, d_out] = self.weight.dims();
        if e == 1 {
            // One embodiment: every id is 0, so one [B·T, in] × [in, out] product replaces
            // gathering a copy of the weight per sample (and scattering its gradient back).
            let [b, t, _] = x.dims();
            let w = self.weight.val().reshape([d_in, d_out]);
            let y = x.reshape([b * t, d_in]).matmul(w) + self.bias.val();
            return y.reshape([b, t, d_out]);
        }
        let w = self.weight.val().select(0, ids.clone());
        let b = self.bias.val().select(0, ids.clone()).unsqueeze_dim::<3>(1);
        x.matmul(w) + b
    }
}

/// `layer2(relu(layer1(x)))` with embodiment-specific layers.
#[derive(Module, Debug)]
pub struct CategorySpecificMlp {
    /// First layer.
    pub layer1: CategorySpecificLinear,
    /// Second layer.
    pub layer2: CategorySpecificLinear,
}

impl CategorySpecificMlp {
    /// `in → hidden → out`.
    pub fn init(
        e: usize,
        d_in: usize,
        hidden: usize,
        d_out: usize,
        init: &mut SeededInit,
        device: &Device,
    ) -> Self {
        Self {
            layer1: CategorySpecificLinear::init(e, d_in, hidden, init, device),
            layer2: CategorySpecificLinear::init(e, hidden, d_out, init, device),
        }
    }

    /// # Shapes
    /// `[B, T, in]` → `[B, T, out]`.
    pub fn forward(&self, x: Tensor<3>, ids: &Tensor<1, Int>) -> Tensor<3> {
        self.layer2.forward(relu(self.layer1.forward(x, ids)), ids)
    }
}

/// Sinusoidal features of integer time buckets.
///
/// `sin_first` with `divisor = half` is the action encoder's encoding; cos-first with
/// `divisor = half − 1` is diffusers' `Timesteps(flip_sin_to_cos = True, shift = 1)`.
/// Frequencies are computed in f32 as the reference computes them, since arguments reach
/// ~1000 rad and the rounding of the exponent shows at 1e-5.
pub fn bucket_sinusoid(buckets: &[i64], dim: usize, sin_first: bool, device: &Device) -> Tensor<2> {
    let half = dim / 2;
    let divisor = if sin_first { half } else { half - 1 } as f32;
    let log = (10000f32).ln();
    let freqs: Vec<f32> = (0..half)
        .map(|i| {
            if sin_first {
                (-(i as f32) * (log / divisor)).exp()
            } else {
                ((-log * i as f32) / divisor).exp()
            }
        })
        .collect();
    let mut out = Vec::with_capacity(buckets.len() * dim);
    for &k in buckets {
        let args: Vec<f32> = freqs.iter().map(|f| k as f32 * f).collect();
        let (first, second): (Vec<f32>, Vec<f32>) = if sin_first {
            (
                args.iter().map(|a| a.sin()).collect(),
                args.iter().map(|a| a.cos()).collect(),
            )
        } else {
            (
                args.iter().map(|a| a.cos()).collect(),
                args.iter().map(|a| a.sin()).collect(),
            )
        };
        out.extend(first);
        out.extend(second);
    }
    Tensor::from_data(TensorData::new(out, [buckets.len(), dim]), device)
}

/// The action encoder: `W3(swish(W2([W1(a) | sin(bucket)])))`, embodiment-specific.
#[derive(Module, Debug)]
pub struct MultiEmbodimentActionEncoder {
    /// `action_dim → D`.
    pub w1: CategorySpecificLinear,
    /// `2D → D`.
    pub w2: CategorySpecificLinear,
    /// `D → D`.
    pub w3: CategorySpecificLinear,
}

impl MultiEmbodimentActionEncoder {
    /// Encoder for `action_dim`-wide actions into `d`-wide tokens.
    pub fn init(
        e: usize,
        action_dim: usize,
        d: usize,
        init: &mut SeededInit,
        device: &Device,
    ) -> Self {
        Self {
            w1: CategorySpecificLinear::init(e, action_dim, d, init, device),
            w2: CategorySpecificLinear::init(e, 2 * d, d, init, device),
            w3: CategorySpecificLinear::init(e, d, d, init, device),
        }
    }

    /// # Shapes
    /// `actions`: `[B, H, A]`, one bucket per sample → `[B, H, D]`.
    pub fn forward(&self, actions: Tensor<3>, buckets: &[i64], ids: &Tensor<1, Int>) -> Tensor<3> {
        let [b, h, _] = actions.dims();
        let a = self.w1.forward(actions.clone(), ids);
        let d = a.dims()[2];
        let tau = bucket_sinusoid(buckets, d, true, &actions.device())
            .unsqueeze_dim::<3>(1)
            .expand([b, h, d]);
        let x = self.w2.forward(Tensor::cat(vec![a, tau], 2), ids);
        self.w3.forward(x.clone() * sigmoid(x), ids)
    }
}

/// diffusers' `Attention` (biased q/k/v/out projections, no q/k norm, scale 1/√head_dim).
#[derive(Module, Debug)]
pub struct Attention {
    /// Queries.
    pub to_q: Linear,
    /// Keys (from the context).
    pub to_k: Linear,
    /// Values (from the context).
    pub to_v: Linear,
    /// Output projection (diffusers `to_out.0`).
    pub to_out: Linear,
    /// Heads.
    #[module(skip)]
    pub heads: usize,
}

impl Attention {
    /// `query_dim`-wide queries over `context_dim`-wide keys and values, `heads × head_dim`.
    pub fn init(
        query_dim: usize,
        context_dim: usize,
        heads: usize,
        head_dim: usize,
        init: &mut SeededInit,
        device: &Device,
    ) -> Self {
        let inner = heads * head_dim;
        Self {
            to_q: init.xavier_linear(query_dim, inner, device),
            to_k: init.xavier_linear(context_dim, inner, device),
            to_v: init.xavier_linear(context_dim, inner, device),
            to_out: init.xavier_linear(inner, query_dim, device),
            heads,
        }
    }

    /// Split `[B, N, inner]` into `[B, heads, N, head_dim]`.
    pub fn split(&self, x: Tensor<3>) -> Tensor<4> {
        let [b, n, inner] = x.dims();
        x.reshape([b, n, self.heads, inner / self.heads])
            .swap_dims(1, 2)
    }

    /// Per-head `softmax(q kᵀ/√d [+ mask]) v`, heads merged back to `[B, N, inner]` (before
    /// `to_out`). `mask`: `[B, Nk]`, true where a key may be attended.
    pub fn attend(
        q: Tensor<4>,
        k: Tensor<4>,
        v: Tensor<4>,
        mask: Option<&Tensor<2, Bool>>,
    ) -> Tensor<3> {
        let [b, h, n, d] = q.dims();
        if fused_attention_applies(&q.device()) {
            // CPU inference: burn-flex's fused attention (no score tensors materialized).
            // Training and the GPU backends keep the composition below.
            let blocked = mask.map(|mask| {
                let nk = mask.dims()[1];
                mask.clone().bool_not().reshape([b, 1, 1, nk])
            });
            return attention(q, k, v, blocked, None, AttentionModuleOptions::default())
                .swap_dims(1, 2)
                .reshape([b, n, h * d]);
        }
        let mut scores = q.matmul(k.swap_dims(2, 3)) * (1.0 / (d as f64).sqrt());
        if let Some(mask) = mask {
            let nk = mask.dims()[1];
            let blocked = mask
                .clone()
                .bool_not()
                .reshape([b, 1, 1, nk])
                .expand([b, h, n, nk]);
            scores = scores.mask_fill(blocked, -1e9);
        }
        softmax(scores, 3)
            .matmul(v)
            .swap_dims(1, 2)
            .reshape([b, n, h * d])
    }

    /// # Shapes
    /// `x`: `[B, N, query_dim]`, `context`: `[B, Nk, context_dim]` → `[B, N, query_dim]`.
    pub fn forward(
        &self,
        x: Tensor<3>,
        context: Tensor<3>,
        mask: Option<&Tensor<2, Bool>>,
    ) -> Tensor<3> {
        let q = self.split(self.to_q.rows(x));
        let k = self.split(self.to_k.rows(context.clone()));
        let v = self.split(self.to_v.rows(context));
        self.to_out.rows(Self::attend(q, k, v, mask))
    }
}

/// diffusers' `FeedForward` with `gelu-approximate`: `proj_out(gelu_tanh(proj_in(x)))`.
#[derive(Module, Debug)]
pub struct FeedForward {
    /// `net.0.proj`: `d → 4d`.
    pub proj_in: Linear,
    /// `net.2`: `4d → d`.
    pub proj_out: Linear,
}

impl FeedForward {
    /// Width `d`, inner width `4d`.
    pub fn init(d: usize, init: &mut SeededInit, device: &Device) -> Self {
        Self {
            proj_in: init.xavier_linear(d, 4 * d, device),
            proj_out: init.xavier_linear(4 * d, d, device),
        }
    }

    /// # Shapes
    /// `[B, N, d]` → `[B, N, d]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.proj_out.rows(gelu_tanh(self.proj_in.rows(x)))
    }
}

/// GR00T's `AdaLayerNorm`: `LN(x)·(1 + scale) + shift`, `(scale, shift) = linear(silu(temb))`
/// (scale first), non-affine LayerNorm with eps 1e-5, no gate.
#[derive(Module, Debug)]
pub struct AdaLayerNorm {
    /// `D → 2D`.
    pub linear: Linear,
}

impl AdaLayerNorm {
    /// # Shapes
    /// `x`: `[B, N, D]`, `temb`: `[B, D]` → `[B, N, D]`.
    pub fn forward(&self, x: Tensor<3>, temb: Tensor<2>) -> Tensor<3> {
        let e = self.linear.rows(silu(temb)).unsqueeze_dim::<3>(1);
        let [scale, shift] = e.chunk(2, 2).try_into().expect("two chunks");
        layer_norm(x, 1e-5) * (scale + 1.0) + shift
    }
}

/// A pre-LN self-attention block of the VL stack (diffusers `BasicTransformerBlock` with
/// affine LayerNorms, no time conditioning).
#[derive(Module, Debug)]
pub struct VlBlock {
    /// Pre-attention LayerNorm (affine, eps 1e-5).
    pub norm1: LayerNorm,
    /// Self-attention.
    pub attn1: Attention,
    /// Pre-FF LayerNorm (affine, eps 1e-5).
    pub norm3: LayerNorm,
    /// Feed-forward.
    pub ff: FeedForward,
}

impl VlBlock {
    /// # Shapes
    /// `[B, N, V]` → `[B, N, V]`.
    pub fn forward(&self, h: Tensor<3>, mask: Option<&Tensor<2, Bool>>) -> Tensor<3> {
        let n = self.norm1.forward(h.clone());
        let h = h + self.attn1.forward(n.clone(), n, mask);
        let f = self.ff.forward(self.norm3.forward(h.clone()));
        h + f
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn one_embodiment_is_the_gathered_product() {
        let device = Device::flex();
        let layer = CategorySpecificLinear {
            weight: Param::from_tensor(Tensor::random(
                [1, 6, 5],
                Distribution::Normal(0.0, 1.0),
                &device,
            )),
            bias: Param::from_tensor(Tensor::random(
                [1, 5],
                Distribution::Normal(0.0, 1.0),
                &device,
            )),
        };
        let x = Tensor::<3>::random([3, 32, 6], Distribution::Normal(0.0, 1.0), &device);
        let ids = Tensor::<1, Int>::from_ints([0, 0, 0], &device);
        // The per-sample gather the general path takes.
        let w = layer.weight.val().select(0, ids.clone());
        let b = layer
            .bias
            .val()
            .select(0, ids.clone())
            .unsqueeze_dim::<3>(1);
        let want = x.clone().matmul(w) + b;
        let got = layer.forward(x, &ids);
        assert_eq!(got.dims(), [3, 32, 5]);
        let diff = (got - want).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "differs by {diff}");
    }
}
