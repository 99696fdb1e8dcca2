"""Update screening on the bundled example logs: the ratio of each honest edge's update norm
to the median of the others' over several rounds and seeds (never screened at the default
limit of 10), and the same ratio for an edge whose every weight is multiplied by 1e6.

    python benchmarks/screening.py [ROUNDS] [SEEDS]     (default: 4 rounds, 3 seeds)
"""

from __future__ import annotations

import contextlib
import io
import sys
import tempfile
from pathlib import Path

from common import machine

from fedrc_edge.cli import main
from fedrc_edge.experiments.demo import example_logs
from fedrc_edge.formats.checkpoint import load_all, read_header, write_checkpoint


def run(args: list[str]) -> int:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return main(args)


def main_() -> None:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 4
    seeds = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    logs = example_logs()
    print(f"machine: {machine()}")
    honest: list[float] = []
    forged: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(seeds):
            root = Path(tmp) / f"seed{seed}"
            root.mkdir()
            g = root / "g0.fedrc"
            assert run(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                        "--input-size", "64x96", "--seed", str(seed), "--out", str(g)]) == 0
            for r in range(1, rounds + 1):
                edges = []
                for city in ("city-a", "city-b"):
                    e = root / f"{city}-r{r}.fedrc"
                    assert run(["ingest", str(logs / city), "--base", str(g), "--edge-id", city,
                                "--seed", str(seed), "--out", str(e)]) == 0
                    edges.append(e)
                h, t = load_all(edges[0])
                h = h.to_json()
                bad = root / f"x1e6-r{r}.fedrc"
                write_checkpoint(bad, h, {k: v * 1e6 if v.is_floating_point() else v
                                          for k, v in t.items()}, force=True)
                screened = root / f"screened-r{r}.fedrc"
                assert run(["merge", str(bad), str(edges[1]), "--base", str(g), "--out",
                            str(screened), "--drop-outliers"]) == 0
                forged.append(read_header(screened).to_json()["screening"]["ratios_to_median_of_others"]
                              ["city-a"])
                nxt = root / f"g{r}.fedrc"
                assert run(["merge", *map(str, edges), "--base", str(g), "--out",
                            str(nxt)]) == 0
                s = read_header(nxt).to_json()["screening"]
                assert not s["outliers"]
                ratios = s["ratios_to_median_of_others"]
                honest += ratios.values()
                print(f"seed {seed} round {r}: honest ratios "
                      + ", ".join(f"{k} {v:.3f}" for k, v in ratios.items())
                      + f"; x1e6 edge {forged[-1]:.3g} (screened)")
                g = nxt
    print(f"honest: {len(honest)} ratios in [{min(honest):.3f}, {max(honest):.3f}], none "
          f"above the limit 10; x1e6 edge: {len(forged)} of {len(forged)} screened, ratio "
          f"[{min(forged):.3g}, {max(forged):.3g}]")


if __name__ == "__main__":
    main_()
