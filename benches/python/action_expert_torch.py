"""A PyTorch eager reference of oflow's action expert, the yardstick of `cargo xtask bench vs-torch`.

The same function as `crates/oflow-action-expert/src/{head,layers}.rs`: GR00T-N1.5's flow-matching
action head (embodiment-specific MLPs, the VL self-attention, the AdaLN DiT whose even blocks
cross-attend to the VL tokens and odd blocks self-attend) with OFlow's object branch (a second
cross-attention over object prototypes inside the even blocks, sharing their queries). Written
the way a PyTorch user would (nn.Linear, nn.LayerNorm, F.scaled_dot_product_attention, the
stock AdamW), from the same bench file (`[head]`, `[inputs]`). Before timing it loads the Rust
head's parameters (`action_expert.safetensors`, written by the Rust bench's `--export DIR`)
and checks its velocity, loss and sampled chunk against `action_parity.safetensors`; a
mismatch exits non-zero and times nothing.

It times, like the Rust bench, the median of N calls after one warm-up:
- `train_step_s`: conditioning, the flow-matching loss, backward and AdamW (betas 0.95, 0.999,
  eps 1e-8, no weight decay) on one `[inputs] batch`;
- `sample_s`: one `num_inference_timesteps`-step Euler sampling for one observation.

    python benches/python/action_expert_torch.py --config configs/bench/action-expert-demo.toml \
        --export DIR --threads 1 --reps 5

It prints one JSON line. This is not part of oflow: it is how oflow is measured.
"""

import argparse
import json
import math
import sys
import tomllib
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from torch import nn

from yardstick import check_close, median_time

# ActionHeadConfig::gr00t_n15(): the defaults of every [head] field left out.
GR00T_N15 = dict(
    action_dim=32, action_horizon=16, max_state_dim=64, hidden_size=1024, input_embedding_dim=1536,
    backbone_embedding_dim=2048, max_num_embodiments=32, num_target_vision_tokens=32, max_seq_len=1024,
    dit_layers=16, dit_heads=32, dit_head_dim=48, vl_layers=4, vl_heads=32, vl_head_dim=64,
    num_inference_timesteps=4, num_timestep_buckets=1000, objects=None,
)


class CategorySpecificLinear(nn.Module):
    def __init__(self, e, d_in, d_out):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(e, d_in, d_out))
        self.bias = nn.Parameter(torch.zeros(e, d_out))

    def forward(self, x, ids):
        return torch.bmm(x, self.weight[ids]) + self.bias[ids].unsqueeze(1)


class CategorySpecificMlp(nn.Module):
    def __init__(self, e, d_in, hidden, d_out):
        super().__init__()
        self.layer1 = CategorySpecificLinear(e, d_in, hidden)
        self.layer2 = CategorySpecificLinear(e, hidden, d_out)

    def forward(self, x, ids):
        return self.layer2(F.relu(self.layer1(x, ids)), ids)


def bucket_sinusoid(buckets: torch.Tensor, dim: int, sin_first: bool) -> torch.Tensor:
    """GR00T's two sinusoidal encodings: the action encoder's (sin first, frequencies
    exp(-i·(ln 1e4 / half))) and the timestep projection's (cos first, exp(-ln 1e4 · i /
    (half − 1))). The frequencies are rounded to f32 step by step as the Rust side computes
    them (correctly rounded ln and exp), so that the arguments, up to 999 · f, agree to the bit."""
    f32 = np.float32
    half = dim // 2
    log = f32(math.log(10000.0))
    freqs = []
    for i in range(half):
        if sin_first:
            x = f32(-f32(i) * f32(log / f32(half)))
        else:
            x = f32(f32(-log * f32(i)) / f32(half - 1))
        freqs.append(f32(math.exp(float(x))))
    args = buckets.float()[:, None] * torch.tensor(np.array(freqs, dtype=np.float32))[None]
    parts = [args.sin(), args.cos()] if sin_first else [args.cos(), args.sin()]
    return torch.cat(parts, -1)


class MultiEmbodimentActionEncoder(nn.Module):
    def __init__(self, e, action_dim, d):
        super().__init__()
        self.w1 = CategorySpecificLinear(e, action_dim, d)
        self.w2 = CategorySpecificLinear(e, 2 * d, d)
        self.w3 = CategorySpecificLinear(e, d, d)

    def forward(self, actions, buckets, ids):
        b, h, _ = actions.shape
        a = self.w1(actions, ids)
        tau = bucket_sinusoid(buckets, a.shape[-1], True)[:, None].expand(b, h, -1)
        x = self.w2(torch.cat([a, tau], -1), ids)
        return self.w3(F.silu(x), ids)


def attend(q, k, v, key_mask):
    """q, k, v [B, H, N, D]; `key_mask` [B, Nk] (True: attend) or None → [B, N, H·D]."""
    mask = None if key_mask is None else key_mask[:, None, None, :]
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    b, h, n, d = out.shape
    return out.transpose(1, 2).reshape(b, n, h * d)


class Attention(nn.Module):
    def __init__(self, query_dim, context_dim, heads, head_dim):
        super().__init__()
        inner = heads * head_dim
        self.heads = heads
        self.to_q = nn.Linear(query_dim, inner)
        self.to_k = nn.Linear(context_dim, inner)
        self.to_v = nn.Linear(context_dim, inner)
        self.to_out = nn.Linear(inner, query_dim)

    def split(self, x):
        b, n, inner = x.shape
        return x.reshape(b, n, self.heads, inner // self.heads).transpose(1, 2)

    def forward(self, x, context, key_mask=None):
        q, k, v = self.split(self.to_q(x)), self.split(self.to_k(context)), self.split(self.to_v(context))
        return self.to_out(attend(q, k, v, key_mask))


class FeedForward(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.proj_in = nn.Linear(d, 4 * d)
        self.proj_out = nn.Linear(4 * d, d)

    def forward(self, x):
        return self.proj_out(F.gelu(self.proj_in(x), approximate="tanh"))


class AdaLayerNorm(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.linear = nn.Linear(d, 2 * d)

    def forward(self, x, temb):
        scale, shift = self.linear(F.silu(temb))[:, None].chunk(2, -1)
        return F.layer_norm(x, (x.shape[-1],), eps=1e-5) * (1 + scale) + shift


class VlBlock(nn.Module):
    def __init__(self, v, heads, head_dim):
        super().__init__()
        self.norm1 = nn.LayerNorm(v, eps=1e-5)
        self.attn1 = Attention(v, v, heads, head_dim)
        self.norm3 = nn.LayerNorm(v, eps=1e-5)
        self.ff = FeedForward(v)

    def forward(self, h, key_mask):
        n = self.norm1(h)
        h = h + self.attn1(n, n, key_mask)
        return h + self.ff(self.norm3(h))


class ObjectAttention(nn.Module):
    def __init__(self, latent_dim, d):
        super().__init__()
        self.obj_norm = nn.LayerNorm(latent_dim, eps=1e-5)
        self.to_k_obj = nn.Linear(latent_dim, d)
        self.to_v_obj = nn.Linear(latent_dim, d)


class DitBlock(nn.Module):
    def __init__(self, cfg, cross: bool):
        super().__init__()
        d = cfg["input_embedding_dim"]
        context = cfg["backbone_embedding_dim"] if cross else d
        self.norm1 = AdaLayerNorm(d)
        self.attn1 = Attention(d, context, cfg["dit_heads"], cfg["dit_head_dim"])
        self.ff = FeedForward(d)
        self.objects = ObjectAttention(cfg["objects"]["latent_dim"], d) if cross and cfg["objects"] else None


class TimestepEmbedder(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.linear_1 = nn.Linear(256, d)
        self.linear_2 = nn.Linear(d, d)


class TimestepEncoder(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.timestep_embedder = TimestepEmbedder(d)


class Dit(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d, c = cfg["input_embedding_dim"], cfg["hidden_size"]
        self.timestep_encoder = TimestepEncoder(d)
        self.transformer_blocks = nn.ModuleList(DitBlock(cfg, i % 2 == 0) for i in range(cfg["dit_layers"]))
        self.proj_out_1 = nn.Linear(d, 2 * d)
        self.proj_out_2 = nn.Linear(d, c)


class VlSelfAttention(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        v = cfg["backbone_embedding_dim"]
        self.transformer_blocks = nn.ModuleList(
            VlBlock(v, cfg["vl_heads"], cfg["vl_head_dim"]) for _ in range(cfg["vl_layers"])
        )


class ActionHead(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        e, d, c, v = cfg["max_num_embodiments"], cfg["input_embedding_dim"], cfg["hidden_size"], cfg["backbone_embedding_dim"]
        self.state_encoder = CategorySpecificMlp(e, cfg["max_state_dim"], c, d)
        self.action_encoder = MultiEmbodimentActionEncoder(e, cfg["action_dim"], d)
        self.action_decoder = CategorySpecificMlp(e, c, c, cfg["action_dim"])
        self.future_tokens = nn.Embedding(cfg["num_target_vision_tokens"], d)
        self.position_embedding = nn.Embedding(cfg["max_seq_len"], d)
        self.vlln = nn.LayerNorm(v, eps=1e-5)
        self.vl_self_attention = VlSelfAttention(cfg)
        self.model = Dit(cfg)
        o = cfg["objects"]
        if o:
            self.obj_frame_embed = nn.Parameter(torch.zeros(o["frames"], o["latent_dim"]))
            self.obj_level_embed = nn.Parameter(torch.zeros(o["levels"], o["latent_dim"]))

    def condition(self, vl, state, ids, objects):
        """→ (processed VL tokens, encoded state, ids, object tokens with their embeddings or None)."""
        h = self.vlln(vl)
        for block in self.vl_self_attention.transformer_blocks:
            h = block(h, None)
        if objects is not None:
            tokens, frames, levels = objects
            objects = tokens + (self.obj_frame_embed[frames] + self.obj_level_embed[levels])[None]
        return h, self.state_encoder(state, ids), ids, objects

    def bucket(self, t: torch.Tensor) -> torch.Tensor:
        return (t.float() * float(self.cfg["num_timestep_buckets"])).long().clamp(min=0)

    def velocity(self, actions, buckets, cond):
        vl, state, ids, objects = cond
        b, h, _ = actions.shape
        d = self.cfg["input_embedding_dim"]
        tokens = self.action_encoder(actions, buckets, ids) + self.position_embedding.weight[:h][None]
        future = self.future_tokens.weight[None].expand(b, -1, -1)
        x = torch.cat([state, future, tokens], 1)
        emb = self.model.timestep_encoder.timestep_embedder
        temb = emb.linear_2(F.silu(emb.linear_1(bucket_sinusoid(buckets, 256, False))))
        for i, block in enumerate(self.model.transformer_blocks):
            n = block.norm1(x, temb)
            attn = block.attn1
            if i % 2 == 0:
                q = attn.split(attn.to_q(n))
                mixed = attend(q, attn.split(attn.to_k(vl)), attn.split(attn.to_v(vl)), None)
                if block.objects is not None and objects is not None:
                    s = block.objects.obj_norm(objects)
                    mixed = mixed + attend(q, attn.split(block.objects.to_k_obj(s)), attn.split(block.objects.to_v_obj(s)), None)
                a = attn.to_out(mixed)
            else:
                a = attn(n, n)
            x = x + a
            x = x + block.ff(F.layer_norm(x, (d,), eps=1e-5))
        shift, scale = self.model.proj_out_1(F.silu(temb))[:, None].chunk(2, -1)
        out = self.model.proj_out_2(F.layer_norm(x, (d,), eps=1e-6) * (1 + scale) + shift)
        return self.action_decoder(out, ids)[:, -h:]

    def loss(self, actions, noise, t, cond):
        noisy = noise + (actions - noise) * t[:, None, None]
        v = self.velocity(noisy, self.bucket(t), cond)
        return (v - (actions - noise)).square().mean()

    def sample(self, noise, cond):
        steps = self.cfg["num_inference_timesteps"]
        a = noise
        for s in range(steps):
            bucket = int(s / steps * self.cfg["num_timestep_buckets"])
            a = a + self.velocity(a, torch.full((a.shape[0],), bucket), cond) / steps
        return a


def load_rust_weights(model: nn.Module, path: Path):
    """burn's names (LayerNorm `gamma` / `beta`) and linear layout (`[in, out]`) to PyTorch's."""
    linear_weights = {f"{name}.weight" for name, m in model.named_modules() if isinstance(m, nn.Linear)}
    state = {}
    for key, value in load_file(str(path)).items():
        key = key.replace(".gamma", ".weight").replace(".beta", ".bias")
        if key in linear_weights:
            value = value.t().contiguous()
        state[key] = value
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        sys.exit(f"{path}: missing {missing}, unexpected {unexpected}")


def objects_of(p, key="objects"):
    if key not in p:
        return None
    return p[key], p["object_frames"].long(), p["object_levels"].long()


def check_parity(model: ActionHead, path: Path, tolerance: float) -> dict:
    p = load_file(str(path))
    b = p["vl"].shape[0]
    ids = torch.zeros(b, dtype=torch.long)
    with torch.inference_mode():
        cond = model.condition(p["vl"], p["state"], ids, objects_of(p))
        t = p["t"]
        noisy = p["noise"] + (p["actions"] - p["noise"]) * t[:, None, None]
        velocity = model.velocity(noisy, model.bucket(t), cond)
        loss = model.loss(p["actions"], p["noise"], t, cond).reshape(1)
        sampled = model.sample(p["noise"], cond)
    return check_close(path, [("velocity", velocity, p["velocity"]), ("loss", loss, p["loss"]), ("sampled", sampled, p["sampled"])], tolerance)


def object_indices(cfg, n):
    o = cfg["objects"]
    if not o:
        return None
    per_frame = sum(1 << l for l in range(o["levels"]))
    levels = [next(l for l in range(o["levels"]) if j < (2 << l) - 1) for j in range(per_frame)]
    return torch.arange(n) // per_frame, torch.tensor(levels * o["frames"])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--export", type=Path, required=True, help="folder the Rust bench's --export wrote")
    ap.add_argument("--threads", type=int, required=True, help="torch.set_num_threads: the Rust side's thread count")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--tolerance", type=float, default=1e-4, help="largest output difference, relative to the largest output")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    file = tomllib.loads(args.config.read_text())
    cfg = dict(GR00T_N15, **file["head"])
    inputs = file["inputs"]
    model = ActionHead(cfg)
    load_rust_weights(model, args.export / "action_expert.safetensors")
    parity = check_parity(model, args.export / "action_parity.safetensors", args.tolerance)

    def batch(b):
        x = dict(
            vl=torch.randn(b, inputs["vl_tokens"], cfg["backbone_embedding_dim"]),
            state=torch.randn(b, 1, cfg["max_state_dim"]),
            actions=torch.randn(b, cfg["action_horizon"], cfg["action_dim"]),
            noise=torch.randn(b, cfg["action_horizon"], cfg["action_dim"]),
            t=torch.tensor([min(0.1 + 0.8 * i / max(b, 2), 0.999) for i in range(b)]),
            ids=torch.zeros(b, dtype=torch.long),
            objects=None,
        )
        indices = object_indices(cfg, inputs["object_tokens"])
        if indices is not None:
            x["objects"] = (torch.randn(b, inputs["object_tokens"], cfg["objects"]["latent_dim"]), *indices)
        return x

    x = batch(inputs["batch"])
    optim = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=0.0)

    def train_step():
        cond = model.condition(x["vl"], x["state"], x["ids"], x["objects"])
        loss = model.loss(x["actions"], x["noise"], x["t"], cond)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()

    train_step_s = median_time(args.reps, train_step)
    one = batch(1)

    def sample():
        with torch.inference_mode():
            cond = model.condition(one["vl"], one["state"], one["ids"], one["objects"])
            model.sample(one["noise"], cond).sum().item()

    sample_s = median_time(args.reps, sample)
    print(json.dumps({
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "parity_max_rel_err": parity,
        "batch": inputs["batch"],
        "vl_tokens": inputs["vl_tokens"],
        "object_tokens": inputs["object_tokens"],
        "sample_steps": cfg["num_inference_timesteps"],
        "reps": args.reps,
        "train_step_s": train_step_s,
        "sample_s": sample_s,
    }))


if __name__ == "__main__":
    main()
