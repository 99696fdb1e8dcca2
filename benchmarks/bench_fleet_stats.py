"""`fedrc stats` over CamVid written as vehicle logs vs a loop that only reads and decodes the
same messages (issue: throughput at least 0.9x), and with --workers.

    fedrc import camvid ../shared/datasets/camvid --out out/camvid-logs
    python benchmarks/bench_fleet_stats.py out/camvid-logs
"""

from __future__ import annotations

import resource
import sys
import time
from pathlib import Path

from common import machine

from fedrc_edge.vehicle_logs.fleet import ReadOptions, find_logs, fleet_stats
from fedrc_edge.vehicle_logs.reader import VehicleLog


def decode_only(root: Path) -> int:
    n = 0
    for lf in find_logs([root]):
        for _ in VehicleLog(lf.path).frames():
            n += 1
    return n


def main() -> None:
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "out/camvid-logs")
    if not root.is_dir():
        sys.exit(f"{root}: import CamVid first (see this file's docstring)")
    print(f"machine: {machine()}")
    frames = decode_only(root)  # warm the page cache
    rows = []
    for _ in range(2):
        t = time.perf_counter()
        decode_only(root)
        t_dec = time.perf_counter() - t
        t = time.perf_counter()
        fleet_stats([root], ReadOptions(cache_dir=None, workers=1))
        t_one = time.perf_counter() - t
        t = time.perf_counter()
        fleet_stats([root], ReadOptions(cache_dir=None, workers=2))
        t_two = time.perf_counter() - t
        rows.append((t_dec, t_one, t_two))
    t_dec, t_one, t_two = (min(r[i] for r in rows) for i in range(3))
    print(f"{frames} frames: read+decode loop {frames / t_dec:6.1f} frames/s; "
          f"fedrc stats {frames / t_one:6.1f} frames/s ({t_dec / t_one:.3f}x); "
          f"--workers 2 {frames / t_two:6.1f} frames/s ({t_dec / t_two:.2f}x)")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS of this process {peak:.0f} MiB (a few decoded frames at a time)")


if __name__ == "__main__":
    main()
