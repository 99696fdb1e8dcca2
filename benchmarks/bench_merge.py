"""`merge` of N edge checkpoints of the ResNet-50 model vs reading and hashing the same files
(issue: wall at most 1.5x; peak memory at most 2.5x one checkpoint, whatever N).

    python benchmarks/bench_merge.py [N ...]    (default: 2 8)
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from common import machine

from fedrc_edge.checkpoint import FORMAT, VERSION, write_checkpoint
from fedrc_edge.models import build_model
from fedrc_edge.provenance import provenance

CHILD = r"""
import sys, time, json
from fedrc_edge.merge import merge
import fedrc_edge.checkpoint, fedrc_edge.strategies, torch
def status_kb(key):  # VmHWM, unlike ru_maxrss, is not inherited from the parent at exec
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1])
before = status_kb("VmRSS")
t = time.perf_counter()
merge(sys.argv[2:], sys.argv[1])
wall = time.perf_counter() - t
peak = status_kb("VmHWM")
print(json.dumps({"wall": wall, "rss_before_kb": before, "peak_kb": peak}))
"""


def make_edges(root: Path, n: int) -> list[Path]:
    torch.manual_seed(0)
    model = build_model("deeplabv3plus-resnet50", 19)
    base = {k: v.detach().clone() for k, v in model.state_dict().items()}
    paths = []
    for i in range(n):
        tensors = {k: (v + 0.01 * i if v.is_floating_point() else v) for k, v in base.items()}
        header = {"format": FORMAT, "version": VERSION, "kind": "edge", "id": f"edge-{i}",
                  "round": 1, "model": {"name": "deeplabv3plus-resnet50", "num_classes": 19,
                                        "label_space": "cityscapes-trainid",
                                        "input_size": [512, 1024]},
                  "strategy": {"name": "fedrc", "weighting": "fedrc"},
                  "stats": {"n": 100 + i, "mean": 90.0 + i, "var": 20.0 + i},
                  "children": [], "base": {"sha256": "0" * 64, "round": 0},
                  "provenance": provenance({}, [], seed=0)}
        p = root / f"edge-{i}.fedrc"
        write_checkpoint(p, header, tensors, force=True)
        paths.append(p)
    return paths


def read_and_hash(paths: list[Path]) -> float:
    t = time.perf_counter()
    for p in paths:
        h = hashlib.sha256()
        with open(p, "rb") as fh:
            while chunk := fh.read(1 << 20):
                h.update(chunk)
    return time.perf_counter() - t


def main() -> None:
    counts = [int(a) for a in sys.argv[1:]] or [2, 8]
    print(f"machine: {machine()}")
    with tempfile.TemporaryDirectory(dir=".") as tmp:
        root = Path(tmp)
        paths = make_edges(root, max(counts))
        size = paths[0].stat().st_size
        print(f"one checkpoint: {size / 2**20:.1f} MiB (deeplabv3plus-resnet50, 19 classes)")
        for n in counts:
            sub = paths[:n]
            read_and_hash(sub)  # warm the page cache for both sides alike
            base = min(read_and_hash(sub) for _ in range(3))
            out = root / f"global-{n}.fedrc"
            runs = []
            for _ in range(3):
                out.unlink(missing_ok=True)
                res = subprocess.run([sys.executable, "-c", CHILD, str(out), *map(str, sub)],
                                     check=True, capture_output=True, text=True)
                runs.append(json.loads(res.stdout))
            r = min(runs, key=lambda x: x["wall"])
            grown = (r["peak_kb"] - r["rss_before_kb"]) * 1024
            print(f"{n} edges: read+hash {base:6.2f} s, merge {r['wall']:6.2f} s "
                  f"-> {r['wall'] / base:.2f}x; memory beyond the idle process "
                  f"{grown / 2**20:7.1f} MiB = {grown / size:.2f}x one checkpoint "
                  f"(peak RSS {r['peak_kb'] / 1024:.0f} MiB, idle {r['rss_before_kb'] / 1024:.0f} "
                  "MiB)")


if __name__ == "__main__":
    main()
