"""transformers' DINOv2 as the yardstick of oflow's encoder in `cargo xtask bench vs-torch`.

Loads the Hugging Face folder the Rust encoder bench wrote (`--export DIR`: `DIR/dinov2-base/`,
a ViT-B/14 with 4 registers and random weights) with `AutoModel.from_pretrained`, checks that
its `last_hidden_state` on the bench's input matches oflow's (`DIR/dinov2_parity.safetensors`,
relative 1e-4; a mismatch exits non-zero and times nothing), then times, as the Rust side does,
the median of N batch-1 forwards at 224 x 224 after a warm-up (`forward_s`, under
`torch.inference_mode`, eager attention) and the median rate of N f32 1024³ `torch.matmul`s
(`matmul_gflops`), on `--threads` threads.

    python benches/python/dinov2_torch.py --export DIR --threads 1 --reps 5

It prints one JSON line. This is not part of oflow: it is how oflow is measured.
"""

import argparse
import json
from pathlib import Path

import torch
import transformers
from safetensors.torch import load_file
from transformers import AutoModel

from yardstick import check_close, median_time


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--export", type=Path, required=True, help="folder the Rust bench's --export wrote")
    ap.add_argument("--threads", type=int, required=True)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--tolerance", type=float, default=1e-4)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = AutoModel.from_pretrained(args.export / "dinov2-base", attn_implementation="eager").eval()
    p = load_file(str(args.export / "dinov2_parity.safetensors"))
    with torch.inference_mode():
        ours = model(pixel_values=p["pixel_values"]).last_hidden_state
    parity = check_close(args.export / "dinov2_parity.safetensors", [("last_hidden_state", ours, p["last_hidden_state"])], args.tolerance)

    x = p["pixel_values"]

    def forward():
        with torch.inference_mode():
            model(pixel_values=x).last_hidden_state.sum().item()

    forward_s = median_time(args.reps, forward)
    n = 1024
    a, b = torch.randn(n, n), torch.randn(n, n)
    matmul_s = median_time(args.reps, lambda: torch.matmul(a, b).sum().item())
    print(json.dumps({
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "threads": torch.get_num_threads(),
        "model": type(model).__name__,
        "parity_max_rel_err": parity,
        "reps": args.reps,
        "forward_s": forward_s,
        "matmul_gflops": 2.0 * n**3 / matmul_s / 1e9,
    }))


if __name__ == "__main__":
    main()
