"""Ray's overhead on this machine, as ratios measured in one run (issue #9):

- `fleet_stats` over CamVid's training logs (the work of `fedrc stats --no-cache`) with the
  Ray executor against `--workers 2` processes: throughput ratio, at least 0.9x;
- an ingest of one CamVid edge's 3 vehicles with the Ray executor against in-process:
  throughput ratio, at least 0.9x.

The runtime is started and its workers and trainer actor warmed once before timing (the
runtime's start-up is printed apart).

    fedrc import camvid ../shared/datasets/camvid --out out/camvid-logs
    python benchmarks/bench_ray.py out/camvid-logs
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import ray
from common import machine, timed

from fedrc_edge.cloud.first_global import init_global
from fedrc_edge.edge.edge_round import IngestOptions, ingest
from fedrc_edge.edge.executors import LocalExecutor, RayExecutor
from fedrc_edge.edge.training import TrainConfig
from fedrc_edge.strategies import make_strategy
from fedrc_edge.vehicle_logs.fleet import ReadOptions, fleet_stats

SIZE = (72, 96)


def main() -> None:
    logs = Path(sys.argv[1])
    edges = sorted(d for d in logs.iterdir() if d.is_dir() and d.name != "test")
    edge = next(d for d in edges if d.name.endswith("0016E5"))
    print(f"machine: {machine()}, {os.cpu_count()} cores")
    os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")
    os.environ.setdefault("RAY_worker_niceness", "0")  # as RayExecutor starts its own
    start = timed(lambda: ray.init(num_cpus=os.cpu_count(), include_dashboard=False,
                                   log_to_driver=False))
    print(f"ray.init: {start:.1f} s (not in the figures below)")
    ex = RayExecutor()
    cfg = TrainConfig(SIZE, lr=1e-3)
    with tempfile.TemporaryDirectory() as tmp:
        g0 = Path(tmp) / "g0.fedrc"
        init_global(g0, "deeplabv3plus-tiny", "camvid11", make_strategy("fedavg"), SIZE)

        def edge_ingest(executor: object, name: str) -> None:
            opts = IngestOptions(edge.name, cfg, read=ReadOptions(cache_dir=Path(tmp) / "c"),
                                 device="cpu", executor=executor)  # type: ignore[arg-type]
            ingest([edge], g0, Path(tmp) / name, opts)

        edge_ingest(LocalExecutor(), "warm.fedrc")  # statistics cached: training only
        fleet_stats(edges, ReadOptions(), executor=ex)  # warm the workers' imports
        edge_ingest(ex, "warm-ray.fedrc")  # start the trainer actor (imports torch)
        rows = []
        for i in range(3):  # interleaved, best of three each: the machine is noisy
            w2 = timed(lambda: fleet_stats(edges, ReadOptions(workers=2)))
            rs = timed(lambda: fleet_stats(edges, ReadOptions(), executor=ex))
            li = timed(lambda i=i: edge_ingest(LocalExecutor(), f"l{i}.fedrc"))
            ri = timed(lambda i=i: edge_ingest(ex, f"r{i}.fedrc"))
            rows.append((w2, rs, li, ri))
    w2, rs, li, ri = (min(r[k] for r in rows) for k in range(4))
    print(f"stats over {len(edges)} edges: --workers 2 {w2:.2f} s, ray {rs:.2f} s -> "
          f"ray at {w2 / rs:.2f}x the throughput")
    print(f"ingest {edge.name} (3 vehicles, statistics cached): in-process {li:.2f} s, "
          f"ray {ri:.2f} s -> ray at {li / ri:.2f}x the throughput")
    ray.shutdown()


if __name__ == "__main__":
    main()
