"""Header cost against header size: an edge listing N vehicles (one frame each, the header
of a large fleet's edge), read and checked as `inspect` does, and merged, against a plain
``json.loads`` of the same header text measured in the same run. Work linear in the
header's size keeps every per-child cost flat as N grows (issue 21: 250,000 children hung
for minutes; the schema check was jsonschema's interpreter, about 300 us a child).

    python benchmarks/bench_header.py [N ...]    (default: 25000 100000 250000)
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

from common import machine

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fedrc_edge.cli import main  # noqa: E402
from fedrc_edge.cloud.screening import check_edge_claims  # noqa: E402
from fedrc_edge.formats.checkpoint import open_checkpoint  # noqa: E402
from tests.helpers import many_vehicles_edge  # noqa: E402


def _wall(fn: object) -> float:
    t = time.perf_counter()
    fn()  # type: ignore[operator]
    return time.perf_counter() - t


def run(n: int, work: Path) -> dict[str, float]:
    path = many_vehicles_edge(work / f"e{n}.fedrc", n)
    with open_checkpoint(path) as ck:
        text = ck.file.metadata["fedrc"]
        header = ck.header
    out = work / f"g{n}.fedrc"

    def merge() -> None:
        out.unlink(missing_ok=True)
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            assert main(["merge", str(path), "--out", str(out)]) == 0

    def read() -> None:
        with open_checkpoint(path):
            pass

    return {"children": n, "mb": path.stat().st_size / 1e6,
            "json": _wall(lambda: json.loads(text)), "open": _wall(read),
            "claims": _wall(lambda: check_edge_claims("e", header)), "merge": _wall(merge)}


def main_() -> None:
    sizes = [int(a) for a in sys.argv[1:]] or [25_000, 100_000, 250_000]
    print(machine())
    print(f"{'children':>9} {'MB':>6} {'json.loads':>10} {'open+check':>10} {'claims':>8} "
          f"{'merge':>8} {'open/json':>9} {'us/child open':>13} {'us/child merge':>14}")
    with tempfile.TemporaryDirectory() as d:
        for n in sizes:
            r = run(n, Path(d))
            print(f"{n:>9} {r['mb']:>6.1f} {r['json']:>9.2f}s {r['open']:>9.2f}s "
                  f"{r['claims']:>7.2f}s {r['merge']:>7.2f}s {r['open'] / r['json']:>8.1f}x "
                  f"{1e6 * r['open'] / n:>13.1f} {1e6 * r['merge'] / n:>14.1f}")


if __name__ == "__main__":
    main_()
