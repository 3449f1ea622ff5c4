"""A PyTorch eager reference of oflow's foresight DiT, the yardstick of `cargo xtask bench vs-torch`.

It is the same function as `crates/oflow-foresight/src/model.rs`, written the way a PyTorch user
would write it (nn.Linear, nn.RMSNorm, F.layer_norm, F.scaled_dot_product_attention, the stock
AdamW), built from the same config TOML (`[model]`, `[rollout]`). Before timing anything it loads
the Rust model's parameters (`foresight.safetensors` written by the Rust bench's `--export DIR`)
and checks that its outputs match the Rust ones in `parity.safetensors`: a block-causal forward
over three frames and a KV-cached velocity. A mismatch exits non-zero and times nothing.

It times, like the Rust bench, the median of N calls after one warm-up:
- `train_step_s`: a Diffusion-Forcing training step (logit-normal times, 10 % of frames kept
  clean, loss, backward, AdamW at lr 1e-4 without weight decay) on a B x F tube;
- `rollout_cache_s`, `rollout_nocache_s`: an M-frame, T-step Euler rollout from H history frames
  (batch 1), with and without the KV cache.

    python benches/python/foresight_torch.py --config configs/bench/foresight-d256.toml \
        --export DIR --threads 1 --batch 8 --frames 10 --history 6 --reps 5

It prints one JSON line. This is not part of oflow: it is how oflow is measured.
"""

import argparse
import json
import math
import sys
import tomllib
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from torch import nn

from yardstick import check_close, median_time

TIME_SCALE = 1000.0  # oflow_nn::TIME_SCALE: flow times in [0, 1] embedded as t * 1000


class Config:
    def __init__(self, model: dict, rollout: dict):
        self.latent_dim = model["latent_dim"]
        self.grid = tuple(model["grid"])
        self.hidden = model["hidden"]
        self.layers = model["layers"]
        self.heads = model["heads"]
        self.mlp_ratio = model.get("mlp_ratio", 4.0)
        self.rope_axes = tuple(model["rope_axes"])
        self.rope_theta = model.get("rope_theta", 10000.0)
        self.freq_dim = model.get("freq_dim", 256)
        self.eps = model.get("eps", 1e-6)
        self.rollout_frames = rollout.get("frames", 4)
        self.rollout_steps = rollout.get("steps", 4)

    @property
    def tokens_per_frame(self) -> int:
        return self.grid[0] * self.grid[1]


def rope_tables(cfg: Config, first_frame: int, frames: int):
    """cos, sin [T, head_dim] over (frame, row, col) positions, frame-major; each axis's chunk
    rotates its two halves (rotate-half), angle = p * theta^(-2i/s), i = j mod s/2."""
    rows, cols = cfg.grid
    f = torch.arange(first_frame, first_frame + frames, dtype=torch.float64)
    r = torch.arange(rows, dtype=torch.float64)
    c = torch.arange(cols, dtype=torch.float64)
    pos = torch.stack(torch.meshgrid(f, r, c, indexing="ij"), -1).reshape(-1, 3)
    angles = []
    for axis, s in enumerate(cfg.rope_axes):
        half = s // 2
        i = torch.arange(s, dtype=torch.float64) % half
        inv = cfg.rope_theta ** (-2.0 * i / s)
        angles.append(pos[:, axis : axis + 1] * inv)
    angle = torch.cat(angles, -1)
    return angle.cos().float(), angle.sin().float()


def rotate_half(x: torch.Tensor, axes) -> torch.Tensor:
    parts, offset = [], 0
    for s in axes:
        a, b = x[..., offset : offset + s // 2], x[..., offset + s // 2 : offset + s]
        parts += [-b, a]
        offset += s
    return torch.cat(parts, -1)


def block_causal_mask(past_frames: int, new_frames: int, l: int) -> torch.Tensor:
    """True where a query token may attend: causal across frames, dense within one."""
    q = torch.arange(new_frames * l) // l + past_frames
    k = torch.arange((past_frames + new_frames) * l) // l
    return k[None, :] <= q[:, None]


class Attention(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        d, hd = cfg.hidden, cfg.hidden // cfg.heads
        self.heads = cfg.heads
        self.qkv = nn.Linear(d, 3 * d)
        self.q_norm = nn.RMSNorm(hd, eps=cfg.eps)
        self.k_norm = nn.RMSNorm(hd, eps=cfg.eps)
        self.proj = nn.Linear(d, d)

    def forward(self, x, cos, sin, axes, mask, past):
        b, t, d = x.shape
        qkv = self.qkv(x).reshape(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = self.q_norm(qkv[0]), self.k_norm(qkv[1]), qkv[2]
        q = q * cos + rotate_half(q, axes) * sin
        k = k * cos + rotate_half(k, axes) * sin
        own = (k, v)
        if past is not None:
            k = torch.cat([past[0], k], 2)
            v = torch.cat([past[1], v], 2)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(out.transpose(1, 2).reshape(b, t, d)), own


class Mlp(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        width = round(cfg.hidden * cfg.mlp_ratio)
        self.fc1 = nn.Linear(cfg.hidden, width)
        self.fc2 = nn.Linear(width, cfg.hidden)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class DitBlock(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.eps = cfg.eps
        self.ada_ln_modulation = nn.Linear(cfg.hidden, 6 * cfg.hidden)
        self.attn = Attention(cfg)
        self.mlp = Mlp(cfg)

    def forward(self, x, c, cos, sin, axes, mask, past):
        b, f, l, d = x.shape
        m = self.ada_ln_modulation(c).unsqueeze(2).chunk(6, -1)
        h = F.layer_norm(x, (d,), eps=self.eps) * (1 + m[1]) + m[0]
        a, kv = self.attn(h.reshape(b, f * l, d), cos, sin, axes, mask, past)
        x = x + m[2] * a.reshape(b, f, l, d)
        h = F.layer_norm(x, (d,), eps=self.eps) * (1 + m[4]) + m[3]
        return x + m[5] * self.mlp(h), kv


class TimestepEmbedder(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.freq_dim = cfg.freq_dim
        self.linear_1 = nn.Linear(cfg.freq_dim, cfg.hidden)
        self.linear_2 = nn.Linear(cfg.hidden, cfg.hidden)

    def forward(self, t: torch.Tensor):
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float64) / half)
        args = (t.double() * TIME_SCALE)[:, None] * freqs[None]
        features = torch.cat([args.cos(), args.sin()], -1).float()  # DiT: cos first
        return self.linear_2(F.silu(self.linear_1(features)))


class FinalLayer(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.ada_ln_modulation = nn.Linear(cfg.hidden, 2 * cfg.hidden)
        self.linear = nn.Linear(cfg.hidden, cfg.latent_dim)


class Foresight(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.x_embedder = nn.Linear(cfg.latent_dim, cfg.hidden)
        self.t_embedder = TimestepEmbedder(cfg)
        self.blocks = nn.ModuleList(DitBlock(cfg) for _ in range(cfg.layers))
        self.final_layer = FinalLayer(cfg)

    def run_blocks(self, latents, times, past):
        """`latents` [B, F, L, C] after `past` (a list of per-block (k, v), or None); `times` [B*F]."""
        b, f, l, _ = latents.shape
        past_frames = 0 if past is None else past[0][0].shape[2] // l
        c = F.silu(self.t_embedder(times)).reshape(b, f, -1)
        cos, sin = rope_tables(self.cfg, past_frames, f)
        mask = block_causal_mask(past_frames, f, l) if f > 1 else None
        x = self.x_embedder(latents)
        kvs = []
        for i, block in enumerate(self.blocks):
            x, kv = block(x, c, cos, sin, self.cfg.rope_axes, mask, None if past is None else past[i])
            kvs.append(kv)
        return x, c, kvs

    def head(self, x, c):
        shift, scale = self.final_layer.ada_ln_modulation(c).unsqueeze(2).chunk(2, -1)
        h = F.layer_norm(x, (x.shape[-1],), eps=self.cfg.eps) * (1 + scale) + shift
        return self.final_layer.linear(h)

    def forward(self, latents, times):
        x, c, _ = self.run_blocks(latents, times, None)
        return self.head(x, c)

    def extend_cache(self, cache, frames):
        b, f = frames.shape[:2]
        _, _, kvs = self.run_blocks(frames, torch.ones(b * f), cache)
        if cache is None:
            return kvs
        return [(torch.cat([k0, k1], 2), torch.cat([v0, v1], 2)) for (k0, v0), (k1, v1) in zip(cache, kvs)]

    def velocity_cached(self, cache, noisy, t: float):
        x, c, _ = self.run_blocks(noisy, torch.full((noisy.shape[0],), t), cache)
        return self.head(x, c)

    def rollout(self, history, kv_cache: bool, generator):
        b, _, l, ch = history.shape
        frames, steps = self.cfg.rollout_frames, self.cfg.rollout_steps
        predicted = []
        if kv_cache:
            cache = self.extend_cache(None, history)
        sequence = history
        for _ in range(frames):
            x = torch.randn(b, 1, l, ch, generator=generator)
            for k in range(steps):
                t = k / steps
                if kv_cache:
                    v = self.velocity_cached(cache, x, t)
                else:
                    f = sequence.shape[1]
                    times = torch.tensor(([1.0] * f + [t]) * b)
                    v = self.forward(torch.cat([sequence, x], 1), times)[:, f:]
                x = x + v / steps
            if kv_cache:
                cache = self.extend_cache(cache, x)
            else:
                sequence = torch.cat([sequence, x], 1)
            predicted.append(x)
        return torch.cat(predicted, 1)


def load_rust_weights(model: Foresight, path: Path):
    """burn's names (RMSNorm `gamma`) and linear layout (`[in, out]`) to PyTorch's."""
    tensors = load_file(str(path))
    state = {}
    for key, value in tensors.items():
        key = key.replace(".gamma", ".weight")
        if key.endswith(".weight") and value.dim() == 2:
            value = value.t().contiguous()
        state[key] = value
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        sys.exit(f"{path}: missing {missing}, unexpected {unexpected}")


def check_parity(model: Foresight, path: Path, tolerance: float) -> dict:
    p = load_file(str(path))
    with torch.inference_mode():
        velocity = model(p["latents"], p["times"])
        cache = model.extend_cache(None, p["history"])
        cached = model.velocity_cached(cache, p["noisy"], float(p["cached_t"][0]))
    return check_close(path, [("forward", velocity, p["velocity"]), ("cached", cached, p["cached_velocity"])], tolerance)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--export", type=Path, required=True, help="folder the Rust bench's --export wrote")
    ap.add_argument("--threads", type=int, required=True, help="torch.set_num_threads: the Rust side's thread count")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--history", type=int, default=6)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--tolerance", type=float, default=1e-4, help="largest output difference, relative to the largest output")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    file = tomllib.loads(args.config.read_text())
    if "model" not in file:
        sys.exit(f"{args.config}: no [model] table")
    cfg = Config(file["model"], file.get("rollout", {}))
    model = Foresight(cfg)
    load_rust_weights(model, args.export / "foresight.safetensors")
    parity = check_parity(model, args.export / "parity.safetensors", args.tolerance)

    l, c = cfg.tokens_per_frame, cfg.latent_dim
    tube = torch.randn(args.batch, args.frames, l, c)
    optim = torch.optim.AdamW(model.parameters(), lr=1e-4, eps=1e-5, weight_decay=0.0)

    def train_step():
        n = args.batch * args.frames
        times = torch.sigmoid(torch.randn(n))
        keep_clean = torch.rand(n) < 0.1
        times = torch.where(keep_clean, torch.ones(n), times)
        weights = (~keep_clean).float().reshape(args.batch, args.frames)
        noise = torch.randn_like(tube)
        t = times.reshape(args.batch, args.frames, 1, 1)
        noisy = noise + (tube - noise) * t
        per_frame = (model(noisy, times) - (tube - noise)).square().mean((2, 3))
        loss = (per_frame * weights).sum() / weights.sum().clamp(min=1)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()

    train_step_s = median_time(args.reps, train_step)
    history = torch.randn(1, args.history, l, c)
    generator = torch.Generator().manual_seed(0)

    def rollout(kv_cache):
        with torch.inference_mode():
            model.rollout(history, kv_cache, generator).sum().item()

    rollout_cache_s = median_time(args.reps, lambda: rollout(True))
    rollout_nocache_s = median_time(args.reps, lambda: rollout(False))
    print(json.dumps({
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "parity_max_rel_err": parity,
        "batch": args.batch,
        "frames": args.frames,
        "history": args.history,
        "rollout_frames": cfg.rollout_frames,
        "rollout_steps": cfg.rollout_steps,
        "reps": args.reps,
        "train_step_s": train_step_s,
        "rollout_cache_s": rollout_cache_s,
        "rollout_nocache_s": rollout_nocache_s,
    }))


if __name__ == "__main__":
    main()
