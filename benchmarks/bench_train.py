"""A training step inside `ingest` (frames from logs, strategy terms, the product's loop) vs
a bare PyTorch loop over the same model, batch and input size (issue: at most 1.1x).

    python benchmarks/bench_train.py [--device cuda]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from common import machine

from fedrc_edge.edge.frames import VehicleFrames
from fedrc_edge.edge.training import TrainConfig, train_vehicle
from fedrc_edge.experiments.synthetic import write_example_logs
from fedrc_edge.maths.labels import SPACES
from fedrc_edge.models import build_model
from fedrc_edge.strategies import ClientHooks

STEPS = 12


def bare(model: torch.nn.Module, x: torch.Tensor, y: torch.Tensor, dev: torch.device) -> float:
    opt = torch.optim.Adam(model.parameters(), lr=3e-4, betas=(0.9, 0.999), weight_decay=1e-4)
    model.train()
    amp = dev.type == "cuda"
    t = 0.0
    for i in range(STEPS + 2):
        if i == 2:
            if amp:
                torch.cuda.synchronize()
            t = time.perf_counter()
        xb, yb = x.to(dev), y.to(dev)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=amp):
            logits = model(xb)
        loss = F.cross_entropy(logits.float(), yb, ignore_index=255)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        float(loss.detach())
    if amp:
        torch.cuda.synchronize()
    return (time.perf_counter() - t) / STEPS


def product(model: torch.nn.Module, frames: VehicleFrames, size: tuple[int, int], batch: int,
            dev: torch.device) -> float:
    cfg = TrainConfig(size, batch_size=batch, local_steps=STEPS)
    warm = TrainConfig(size, batch_size=batch, local_steps=2)
    train_vehicle(model, frames, warm, ClientHooks(), 0, dev)  # fills cache
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    train_vehicle(model, frames, cfg, ClientHooks(), 1, dev)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t) / STEPS


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--model", default="deeplabv3plus-tiny")
    ap.add_argument("--size", default="96x128")
    ap.add_argument("--batch", type=int, default=8)
    args = ap.parse_args()
    dev = torch.device(args.device)
    h, w = (int(v) for v in args.size.split("x"))
    print(f"machine: {machine()}, device {dev}")
    with tempfile.TemporaryDirectory() as tmp:
        logs = write_example_logs(Path(tmp), frames_per_vehicle=40, size=(h, w))
        frames = VehicleFrames([logs[0]], SPACES["camvid11"], (h, w))
        torch.manual_seed(0)
        model = build_model(args.model, 11).to(dev)
        x = torch.randn(args.batch, 3, h, w)
        y = torch.randint(0, 11, (args.batch, h, w))
        results = []
        for _ in range(3):  # interleaved, best of three each: the machine is noisy
            results.append((bare(model, x, y, dev), product(model, frames, (h, w), args.batch,
                                                            dev)))
        b = min(r[0] for r in results)
        p = min(r[1] for r in results)
        print(f"{args.model} {h}x{w} batch {args.batch}: bare loop {b * 1e3:.1f} ms/step "
              f"({args.batch / b:.1f} images/s), ingest training {p * 1e3:.1f} ms/step "
              f"({args.batch / p:.1f} images/s) -> {p / b:.3f}x")


if __name__ == "__main__":
    main()
