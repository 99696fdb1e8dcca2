"""The paper's Table 3 (CamVid column) beside this tool's run of experiments/camvid-table.toml
(issue 45): each configuration's mIoU, mF1, mPrecision and mRecall (the paper's per-image
definition, percent) at rounds 13 and 40, mean ± std over the seeds run so far, with the
paper's figure beside each (the paper reports one value per configuration, at its end).

    python experiments/table3.py out/camvid-table/metrics.csv
"""

from __future__ import annotations

import csv
import statistics
import sys
from collections import defaultdict

# Table 3 of the paper (CamVid, DeepLabv3+): mIoU, mF1, mPrecision, mRecall
PAPER = {
    "FedAvg": (76.72, 85.59, 89.89, 84.45), "FedProx (0.005)": (75.46, 82.10, 82.46, 81.78),
    "FedProx (0.01)": (73.57, 80.81, 81.47, 80.44), "FedDyn (0.005)": (75.44, 82.07, 82.65, 81.70),
    "FedDyn (0.01)": (64.55, 71.60, 80.85, 71.55), "FedAvgM (0.7)": (76.29, 82.67, 83.21, 82.28),
    "FedAvgM (0.9)": (79.23, 87.07, 90.03, 85.26), "FedIR": (60.38, 67.27, 77.12, 63.89),
    "FedNova": (75.90, 82.41, 83.40, 81.63), "SCAFFOLD": (23.74, 30.12, 42.85, 31.48),
    "FedRC": (80.12, 87.70, 91.34, 86.16), "FedDyn+FedRC": (None, None, None, None),
}
METRICS = ("mIoU", "mF1", "mPrecision", "mRecall")


def main(path: str) -> None:
    values: dict[tuple[str, int, str], list[float]] = defaultdict(list)
    seeds: dict[str, set[int]] = defaultdict(set)
    last: dict[tuple[str, int], int] = defaultdict(int)
    with open(path, newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["definition"] == "paper" and not r["group"]]
    for r in rows:
        key = (r["strategy"], int(r["seed"]))
        last[key] = max(last[key], int(r["round"]))
    for r in rows:
        s, seed, rnd = r["strategy"], int(r["seed"]), int(r["round"])
        if last[(s, seed)] < 40:
            continue  # a run not finished yet is left out
        seeds[s].add(seed)
        for m in METRICS:
            if rnd in (13, 40):
                values[(s, rnd, m)].append(float(r[m]))

    def cell(s: str, rnd: int, m: str) -> str:
        v = values.get((s, rnd, m), [])
        if not v:
            return "n/a"
        sd = statistics.stdev(v) if len(v) > 1 else 0.0
        return f"{statistics.mean(v):.2f} ± {sd:.2f}"

    print("| configuration | seeds | " + " | ".join(
        f"{m} r13 | {m} r40 | {m} paper" for m in METRICS) + " |")
    print("|---|---|" + "---|" * (3 * len(METRICS)))
    for s in PAPER:
        if s not in seeds:
            print(f"| {s} | 0 (not run yet) |" + " |" * (3 * len(METRICS)))
            continue
        paper = PAPER[s]
        cells = []
        for i, m in enumerate(METRICS):
            p = "n/a" if paper[i] is None else f"{paper[i]:.2f}"
            cells += [cell(s, 13, m), cell(s, 40, m), p]
        print(f"| {s} | {len(seeds[s])} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1])
