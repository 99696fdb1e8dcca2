"""`fedrc stats` over CamVid's vehicle logs on `s3://` against the same logs on local disk,
as a throughput ratio measured in one run (issue #9: at least 0.8x).

The store is moto's standalone S3 server on localhost (the one the tests use), so the ratio
shows what the tool adds for an object store (range requests, HTTP, ETag lookups), not a
network's bandwidth. Both sides decode every log (``--no-cache``) with ``--workers 2``;
a third figure is the warm path on `s3://` (the statistics cache on `s3://` too, keyed by
ETag: no log is read).

    fedrc import camvid ../shared/datasets/camvid --out out/camvid-logs
    python benchmarks/bench_s3.py out/camvid-logs
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from common import machine, timed

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from s3_server import CREDENTIALS, s3_server  # noqa: E402

from fedrc_edge.vehicle_logs.fleet import ReadOptions, fleet_stats  # noqa: E402


def main() -> None:
    logs = Path(sys.argv[1])
    edges = sorted(d.name for d in logs.iterdir() if d.is_dir() and d.name != "test")
    frames_bytes = sum(p.stat().st_size for e in edges for p in (logs / e).rglob("*.mcap"))
    print(f"machine: {machine()}, {os.cpu_count()} cores")
    with s3_server() as srv:
        os.environ.update(CREDENTIALS)
        os.environ["AWS_ENDPOINT_URL"] = srv.endpoint
        c = srv.client()
        c.create_bucket(Bucket="bench")
        t = timed(lambda: [srv.upload_tree(logs / e, "bench", f"camvid/{e}") for e in edges])
        print(f"uploaded {len(edges)} edges, {frames_bytes / 2**20:.0f} MiB, in {t:.1f} s "
              "(boto3; not in the figures)")
        local = [logs / e for e in edges]
        remote = [f"s3://bench/camvid/{e}" for e in edges]
        opts = ReadOptions(workers=2)
        fleet_stats(remote, opts)  # warm: imports, the workers' first connections
        rows = []
        for _ in range(3):  # interleaved, best of three each: the machine is noisy
            lo = timed(lambda: fleet_stats(local, opts))
            cpu = srv.cpu_seconds()
            s3 = timed(lambda: fleet_stats(remote, opts))
            rows.append((lo, s3, srv.cpu_seconds() - cpu))
        cached = ReadOptions(workers=2, cache_dir="s3://bench/cache")
        fleet_stats(remote, cached)  # fills the cache
        warm = min(timed(lambda: fleet_stats(remote, cached)) for _ in range(3))
    lo, s3, server = (min(r[k] for r in rows) for k in range(3))
    print(f"stats --no-cache --workers 2 over {len(edges)} edges: local {lo:.2f} s, "
          f"s3:// {s3:.2f} s -> s3:// at {lo / s3:.2f}x the throughput "
          f"({frames_bytes / 2**20 / s3:.0f} MiB/s read)")
    print(f"  the S3 server itself used {server:.2f} s of CPU per s3:// run, on the same 2 "
          "cores as the two decoding workers (a remote store would not)")
    print(f"stats on s3:// with the statistics cache on s3:// (warm): {warm:.2f} s")


if __name__ == "__main__":
    main()
