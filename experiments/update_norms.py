"""Honest update norms on CamVid (issue 47): for every round of every finished run of a
simulation, each edge's update norm |edge - base| in each of the screen's groups
(parameters, running_mean, running_var) as the round's global records it (its screening
record, measured by the merge), the lower median of the round's edges (the screen's
yardstick before its floor) and the group's norm |base| in the global the edges started
from (read here from that file, with safetensors). Writes a CSV and prints a
summary by round: what the floor of the screen's yardstick must stay under.

    python experiments/update_norms.py out/camvid-table --out docs/results/update-norms.csv \
        --rounds-out tests/data/camvid-screen-norms.csv

``--rounds-out`` writes one row per round and group (the round's lower median, its largest
update and |base|): what the screen's test replays to show that no honest round is refused.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any

import safetensors
import torch

from fedrc_edge.strategies.robust import group_of


def group_norms(path: Path) -> dict[str, float]:
    """The norm of each of the screen's groups of tensors: the floating parameters (not
    BatchNorm buffers, not state), the running means and the running variances."""
    totals: dict[str, float] = {}
    with safetensors.safe_open(str(path), "pt") as f:
        for name in f.keys():
            t = f.get_tensor(name)
            group = group_of(name, t.is_floating_point())
            if group is None or name.startswith("__fedrc__"):
                continue
            v = t.flatten().double()
            totals[group] = totals.get(group, 0.0) + float(torch.dot(v, v))
    return {g: math.sqrt(v) for g, v in totals.items()}


def header(path: Path) -> dict[str, object]:
    with safetensors.safe_open(str(path), "pt") as f:
        return dict(json.loads(f.metadata()["fedrc"]))


def _recorded(screening: dict[str, Any]) -> dict[str, dict[str, float]]:
    """The screening record's norms by group: ``update_norms`` (parameters) and each
    buffer group's ``norms``."""
    out = {"parameters": dict(screening.get("update_norms") or {})}
    for group, rec in (screening.get("buffers") or {}).items():
        out[group] = dict(rec.get("norms") or {})
    return {g: v for g, v in out.items() if v}


def run_rows(run: Path) -> list[dict[str, object]]:
    rows: list[dict[str, object]] = []
    globals_ = sorted(run.glob("global-r*.fedrc"))
    if len(globals_) < 2:
        return rows
    base = group_norms(globals_[0])
    for g in globals_[1:]:
        h = header(g)
        for group, norms in _recorded(dict(h.get("screening") or {})).items():
            low = statistics.median_low(norms.values())
            for edge, norm in sorted(norms.items()):
                rows.append({"run": run.name, "round": h["round"], "edge": edge,
                             "group": group, "update_norm": f"{norm:.6g}",
                             "lower_median": f"{low:.6g}", "base_norm": f"{base[group]:.6g}"})
        base = group_norms(g)
    return rows


def write_rounds(rows: list[dict[str, object]], out: Path) -> None:
    """Per run, round and group: the lower median, the largest update and |base|."""
    keys = sorted({(str(r["run"]), int(str(r["round"])), str(r["group"])) for r in rows})
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "round", "group", "edges", "lower_median", "largest_update",
                    "base_norm"])
        for run, rnd, group in keys:
            sel = [r for r in rows if (r["run"], r["round"], r["group"]) == (run, rnd, group)]
            w.writerow([run, rnd, group, len(sel), sel[0]["lower_median"],
                        f"{max(float(str(r['update_norm'])) for r in sel):.6g}",
                        sel[0]["base_norm"]])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir", type=Path, help="a simulation's output folder")
    ap.add_argument("--out", type=Path, required=True, help="the CSV to write")
    ap.add_argument("--runs", default="*", help="glob of the run folders to read")
    ap.add_argument("--rounds-out", type=Path, help="also one row per round and group")
    args = ap.parse_args(argv)
    rows = []
    for run in sorted(args.out_dir.glob(args.runs)):
        if run.is_dir() and (run / "global-r040.fedrc").exists():
            rows += run_rows(run)
    if not rows:
        print(f"error: no finished run in {args.out_dir}", file=sys.stderr)
        return 3
    with open(args.out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    if args.rounds_out is not None:
        write_rounds(rows, args.rounds_out)
    print(f"{len(rows)} edge updates of {len({r['run'] for r in rows})} runs -> {args.out}")
    print("| round | smallest update | lower median (smallest) | |base| | smallest "
          "update / |base| | smallest lower median / |base| |")
    print("|---|---|---|---|---|---|")
    for rnd in (1, 2, 5, 10, 20, 30, 40):
        sel = [r for r in rows if r["round"] == rnd and r["group"] == "parameters"]
        if not sel:
            continue
        u = min(float(str(r["update_norm"])) for r in sel)
        lm = min(float(str(r["lower_median"])) for r in sel)
        b = statistics.median(float(str(r["base_norm"])) for r in sel)
        ub = min(float(str(r["update_norm"])) / float(str(r["base_norm"])) for r in sel)
        lb = min(float(str(r["lower_median"])) / float(str(r["base_norm"])) for r in sel)
        print(f"| {rnd} | {u:.4g} | {lm:.4g} | {b:.4g} | {ub:.3g} | {lb:.3g} |")
    for group in sorted({str(r["group"]) for r in rows}):
        sel = [r for r in rows if r["group"] == group and float(str(r["base_norm"])) > 0]
        low = min(float(str(r["update_norm"])) / float(str(r["base_norm"])) for r in sel)
        print(f"\n{group}: smallest update / |base| over every round: {low:.3g}", end="")
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
