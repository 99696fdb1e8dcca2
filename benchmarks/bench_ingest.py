"""A cold first-round ingest of one CamVid edge against its limit: one decode pass of the
edge's frames on all cores plus the bare PyTorch training loop over the same frames, all
measured in this run (issue #9: at most 1.2x).

    fedrc import camvid ../shared/datasets/camvid --out out/camvid-logs
    python benchmarks/bench_ingest.py out/camvid-logs/camvid-0016E5

Cold: a fresh statistics cache, so the statistics pass decodes every frame (and keeps it,
resized, for training: one decode per frame). The bare loop is Adam over the same number
of steps on the same already-resized batches, with no strategy, no logs and no files.
"""

from __future__ import annotations

import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from common import machine

from fedrc_edge.cloud.first_global import init_global
from fedrc_edge.edge.edge_round import IngestOptions, ingest
from fedrc_edge.edge.frames import VehicleFrames, to_tensors
from fedrc_edge.edge.training import TrainConfig, batches
from fedrc_edge.maths.labels import SPACES
from fedrc_edge.models import build_model
from fedrc_edge.strategies import make_strategy
from fedrc_edge.vehicle_logs.fleet import ReadOptions, find_logs
from fedrc_edge.vehicle_logs.reader import VehicleLog

SIZE = (72, 96)


def decode_pass(edge: Path, threads: int) -> tuple[float, int]:
    """Every labelled frame of the edge decoded once, on ``threads`` threads."""
    t = time.perf_counter()
    n = 0
    with ThreadPoolExecutor(threads) as pool:
        for lf in find_logs([edge]):
            for _ in VehicleLog(lf.path).frames(pool, 2 * threads):
                n += 1
    return time.perf_counter() - t, n


def bare_loop(edge: Path, cfg: TrainConfig) -> tuple[float, int]:
    """The vehicles' training steps as a plain PyTorch loop over pre-decoded batches."""
    todo = []
    for vehicle in sorted(p for p in edge.iterdir() if p.is_dir()):
        frames = VehicleFrames(sorted(vehicle.rglob("*.mcap")), SPACES["camvid11"], SIZE)
        todo += [to_tensors(b) for b in batches(frames, cfg, np.random.default_rng(0))]
    torch.manual_seed(0)
    model = build_model("deeplabv3plus-tiny", 11)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=cfg.betas,
                           weight_decay=cfg.weight_decay)
    model.train()
    t = time.perf_counter()
    for x, y in todo:
        loss = F.cross_entropy(model(x), y, ignore_index=255)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        float(loss.detach())
    return time.perf_counter() - t, len(todo)


def cold_ingest(edge: Path, tmp: Path, cfg: TrainConfig, i: int) -> float:
    g0 = tmp / f"g0-{i}.fedrc"
    init_global(g0, "deeplabv3plus-tiny", "camvid11", make_strategy("fedavg"), SIZE)
    opts = IngestOptions(edge.name, cfg, read=ReadOptions(cache_dir=tmp / f"cache-{i}"),
                         device="cpu")
    t = time.perf_counter()
    ingest([edge], g0, tmp / f"e-{i}.fedrc", opts)
    return time.perf_counter() - t


def main() -> None:
    edge = Path(sys.argv[1])
    cfg = TrainConfig(SIZE, lr=1e-3)
    threads = torch.get_num_threads()
    print(f"machine: {machine()}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(3):  # interleaved, best of three each: the machine is noisy
            d, frames = decode_pass(edge, threads)
            b, steps = bare_loop(edge, cfg)
            c = cold_ingest(edge, Path(tmp), cfg, i)
            rows.append((d, b, c))
    d = min(r[0] for r in rows)
    b = min(r[1] for r in rows)
    c = min(r[2] for r in rows)
    print(f"{edge.name}: {frames} frames, {steps} steps at {SIZE[0]}x{SIZE[1]}")
    print(f"decode pass ({threads} threads) {d:.2f} s + bare loop {b:.2f} s = {d + b:.2f} s; "
          f"cold ingest {c:.2f} s -> {c / (d + b):.3f}x")


if __name__ == "__main__":
    main()
