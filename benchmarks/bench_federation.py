"""A federation that runs itself against the same work by hand, in one run (issue 19):

1. one 3-edge round through `edge run --once` (x3) and `cloud run --once` on a local folder
   against the same round by hand (`ingest` x3 and `merge --base`): at most 1.1x;
2. an idle poll (nothing to do) of an edge and of the cloud, in requests counted in moto's
   S3 server's own log: at most 3;
3. a 100-edge round (tiny checkpoints) merged and recorded by `cloud run --once` against
   `fedrc merge --base` of the same 100 files: at most 1.2x.

    python benchmarks/bench_federation.py
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch
from common import machine

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fedrc_edge.cli import main  # noqa: E402
from fedrc_edge.experiments.demo import example_logs  # noqa: E402
from fedrc_edge.files.atomic import sha256_file  # noqa: E402
from fedrc_edge.formats.checkpoint import load_all, read_header, write_checkpoint  # noqa: E402
from tests.s3_server import CREDENTIALS, requests_in, s3_server  # noqa: E402

LOGS = example_logs()
EDGES = {"A": LOGS / "city-a" / "veh-a1", "B": LOGS / "city-b", "C": LOGS / "city-a" / "veh-a2"}
TRAIN = ["--local-steps", "2"]


def _cli(args: list[str]) -> None:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = main(args)
    assert code == 0, args


def _wall(fn: object) -> float:
    t = time.perf_counter()
    fn()  # type: ignore[operator]
    return time.perf_counter() - t


def three_edges(work: Path) -> tuple[float, float]:
    """Best of 3 walls: the round by hand, the round through the runners."""
    g0, cache = work / "g0.fedrc", work / "cache"
    _cli(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
          "--input-size", "64x96", "--out", str(g0)])

    def by_hand(d: Path) -> None:
        outs = []
        for e, logs in EDGES.items():
            out = d / f"{e}.fedrc"
            _cli(["ingest", str(logs), "--base", str(g0), "--edge-id", e, *TRAIN, "--out",
                  str(out), "--stats-cache", str(cache)])
            outs.append(str(out))
        _cli(["merge", *outs, "--base", str(g0), "--out", str(d / "g1.fedrc")])

    def runners(fed: Path) -> None:
        for e, logs in EDGES.items():
            _cli(["edge", "run", str(fed), str(logs), "--edge-id", e, *TRAIN, "--once",
                  "--stats-cache", str(cache)])
        _cli(["cloud", "run", str(fed), "--once"])

    hand, runs = [], []
    for i in range(4):  # the first of each warms the statistics cache and the page cache
        d, fed = work / f"hand-{i}", work / f"fed-{i}"
        d.mkdir()
        _cli(["cloud", "start", str(fed), "--base", str(g0), "--quorum", "3"])
        hand.append(_wall(lambda d=d: by_hand(d)))
        runs.append(_wall(lambda fed=fed: runners(fed)))
    return min(hand[1:]), min(runs[1:])


def idle_requests(work: Path) -> dict[str, list[str]]:
    """The requests of an edge's and the cloud's idle poll on S3 (moto's log)."""
    log = work / "moto.log"
    g0 = work / "g0.fedrc"
    with s3_server(log) as srv:
        srv.client().create_bucket(Bucket="fed")
        os.environ.update(CREDENTIALS)
        os.environ["AWS_ENDPOINT_URL"] = srv.endpoint
        fed = "s3://fed/idle"
        _cli(["cloud", "start", fed, "--base", str(g0), "--quorum", "2"])
        edge = ["edge", "run", fed, str(EDGES["A"]), "--edge-id", "A", *TRAIN, "--once",
                "--stats-cache", str(work / "cache")]
        _cli(edge)
        out = {}
        for name, args in (("edge", edge), ("cloud", ["cloud", "run", fed, "--once"])):
            time.sleep(0.5)  # the server logs a request after answering it
            before = len(requests_in(log))
            _cli(args)
            time.sleep(0.5)
            out[name] = requests_in(log)[before:]
        del os.environ["AWS_ENDPOINT_URL"]
    return out


def hundred_edges(work: Path, n: int = 100) -> tuple[float, float]:
    """Best of 3 walls: `merge --base` of n tiny edges, and `cloud run --once` of the same
    n contributions (merge, refusal check, record, CURRENT)."""
    g0 = work / "g0.fedrc"
    ready = work / "fed-100"
    _cli(["cloud", "start", str(ready), "--base", str(g0), "--quorum", str(n)])
    base = read_header(g0)
    tensors = load_all(g0)[1]
    edges = ready / "rounds" / "000001" / "edges"
    edges.mkdir(parents=True)
    sha = sha256_file(g0)
    for i in range(n):
        stats = {"n": 10 + i, "mean": 90.0 + i % 50, "var": 20.0 + i % 7}
        header = {**base.to_json(), "kind": "edge", "id": f"edge-{i:03d}", "round": 1,
                  "stats": stats, "children": [{"id": f"veh-{i}", "kind": "vehicle", **stats,
                                                "frames": stats["n"], "distance": 0.0,
                                                "weight": 1.0, "proportion": 1.0}],
                  "base": {"sha256": sha, "round": 0}}
        scaled = {k: (v + 0.001 * (i + 1) if v.is_floating_point() else v)
                  for k, v in tensors.items()}
        write_checkpoint(edges / f"edge-{i:03d}.fedrc", header, scaled, force=False)
    files = sorted(map(str, edges.glob("*.fedrc")))
    merges, runs = [], []
    for i in range(4):  # the first of each warms the page cache
        out = work / f"g1-{i}.fedrc"
        merges.append(_wall(lambda out=out: _cli(["merge", *files, "--base", str(g0),
                                                 "--out", str(out)])))
        fed = work / f"fed-100-{i}"
        shutil.copytree(ready, fed)
        runs.append(_wall(lambda fed=fed: _cli(["cloud", "run", str(fed), "--once"])))
        record = json.loads((fed / "rounds" / "000001" / "record.json").read_text())
        assert sum(e["status"] == "merged" for e in record["edges"]) == n, record
    return min(merges[1:]), min(runs[1:])


def main_() -> None:
    print(f"machine: {machine()}; torch {torch.__version__}")
    with tempfile.TemporaryDirectory(dir=".") as tmp:
        work = Path(tmp).resolve()
        hand, runs = three_edges(work)
        print(f"3-edge round: by hand {hand:.2f} s, through the runners {runs:.2f} s, "
              f"ratio {runs / hand:.3f}x (limit 1.1x)")
        idle = idle_requests(work)
        for name, reqs in idle.items():
            print(f"idle {name} poll on S3: {len(reqs)} requests (limit 3): {reqs}")
        merge_s, run_s = hundred_edges(work)
        print(f"100-edge round: merge {merge_s:.2f} s, cloud run (merge + record) "
              f"{run_s:.2f} s, ratio {run_s / merge_s:.3f}x (limit 1.2x)")


if __name__ == "__main__":
    main_()
