"""Bytes per round and codec speed on the authors' model (issue 46): every parameter of
DeepLabv3+ ResNet-50 encoded by each codec (formats/codecs.md) — the bytes a contribution's
parameters would take, their ratio to float32 (`none`), and encode and decode time as
ratios to sha256 over the float32 bytes in the same run (what reading a contribution at
least costs: its hash). BatchNorm buffers are stored whole by every codec and counted.

The delta is Gaussian noise at 1e-3 of each tensor's scale, so the relative error column
speaks of these codecs on noise, not of a trained model's update (whose large values are
fewer, which favours top-k); the bytes do not depend on the values.

    python benchmarks/bench_codecs.py [--codecs none,f16,int8,topk:k=0.01,...] [--runs 3]
"""

from __future__ import annotations

import argparse
import hashlib
import time

import torch
from common import machine

from fedrc_edge.codecs import parse_codec
from fedrc_edge.models import build_model
from fedrc_edge.strategies import is_parameter

DEFAULT = "none,f16,bf16,int8,int8:block=64,topk:k=0.1,topk:k=0.01,topk:k=0.01,values=int8"


def split(text: str) -> list[str]:
    """Codec texts separated by commas, a codec's own parameters kept with it."""
    out: list[str] = []
    for part in text.split(","):
        if "=" in part and ":" not in part and out:
            out[-1] += "," + part
        else:
            out.append(part)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--codecs", default=DEFAULT)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    torch.manual_seed(0)
    sd = build_model("deeplabv3plus-resnet50", 11).state_dict()
    params = {k: v for k, v in sd.items() if is_parameter(k, v.is_floating_point())}
    rest = sum(v.numel() * v.element_size() for k, v in sd.items() if k not in params)
    deltas = {k: torch.randn_like(v) * 1e-3 * (float(v.float().std()) or 1.0)
              for k, v in params.items()}
    n = sum(v.numel() for v in params.values())
    print(f"{machine()}; deeplabv3plus-resnet50: {n:,} parameters ({4 * n / 2**20:.1f} MiB "
          f"float32), buffers {rest / 2**20:.2f} MiB stored whole")

    def hash_all() -> None:
        h = hashlib.sha256()
        for v in params.values():
            h.update(v.numpy().tobytes())

    print("| codec | bytes (MiB) | x fewer than none | encode / sha256 | decode / sha256 "
          "| relative error |")
    print("|---|---|---|---|---|---|")
    none_bytes = 0
    for text in split(args.codecs):
        c = parse_codec(text)
        enc_t, dec_t, base_t = [], [], []
        for _ in range(args.runs):
            t = time.perf_counter()
            hash_all()
            base_t.append(time.perf_counter() - t)
            t = time.perf_counter()
            stored = {k: c.encode(k, d) for k, d in deltas.items()}
            enc_t.append(time.perf_counter() - t)
            t = time.perf_counter()
            back = {k: c.decode(k, stored[k].tensors, tuple(d.shape)) for k, d in deltas.items()}
            dec_t.append(time.perf_counter() - t)
        size = sum(e.nbytes for e in stored.values()) + rest
        none_bytes = none_bytes or size
        err = sum(float((back[k] - d).pow(2).sum()) for k, d in deltas.items()) ** 0.5 / \
            sum(float(d.pow(2).sum()) for d in deltas.values()) ** 0.5
        b = min(base_t)
        print(f"| `{text}` | {size / 2**20:.2f} | {none_bytes / size:.2f} | "
              f"{min(enc_t) / b:.1f}x | {min(dec_t) / b:.1f}x | {err:.4f} |")
    print(f"(sha256 of the float32 parameters: {b:.3f} s, the best of {args.runs})")


if __name__ == "__main__":
    main()
