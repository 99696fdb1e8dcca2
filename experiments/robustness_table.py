"""The tables and the figure of docs/results/robustness.md from a finished (or partial)
`fedrc simulate experiments/camvid-robustness.toml`: final mIoU per attack and rule (mean
± std over seeds), and the curves, one panel per attack.

    python experiments/robustness_table.py out/camvid-robustness docs/results/robustness.png
"""

from __future__ import annotations

import csv
import statistics
import sys
from collections import defaultdict
from pathlib import Path

ATTACKS = ("honest", "one-x1000", "one-flip", "two-x1000", "two-flip")
RULES = ("none", "clip", "median", "trimmed-mean", "multi-krum")


def load(out: Path, definition: str) -> dict[str, dict[int, dict[int, float]]]:
    """label -> seed -> round -> mIoU (the whole test set), up to the experiment's rounds
    (rows of an earlier, longer run are not part of it)."""
    import tomllib

    last = int(tomllib.loads((out / "experiment.toml").read_text())["rounds"])
    curves: dict[str, dict[int, dict[int, float]]] = defaultdict(lambda: defaultdict(dict))
    with open(out / "metrics.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            if r["definition"] == definition and not r.get("group") \
                    and int(r["round"]) <= last:
                curves[r["strategy"]][int(r["seed"])][int(r["round"])] = float(r["mIoU"])
    return curves


def cell(seeds: dict[int, dict[int, float]], rnd: int) -> str:
    vals = [s[rnd] for s in seeds.values() if rnd in s]
    if not vals:
        return "—"
    sd = statistics.stdev(vals) if len(vals) > 1 else 0.0
    return f"{statistics.fmean(vals):.2f} ± {sd:.2f} ({len(vals)})"


def table(curves: dict[str, dict[int, dict[int, float]]], rnd: int) -> str:
    lines = ["| attack | " + " | ".join(RULES) + " |", "|---|" + "---|" * len(RULES)]
    for a in ATTACKS:
        lines.append(f"| {a} | " + " | ".join(
            cell(curves.get(f"{a}/{r}", {}), rnd) for r in RULES) + " |")
    return "\n".join(lines)


def figure(curves: dict[str, dict[int, dict[int, float]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(ATTACKS), figsize=(4 * len(ATTACKS), 3.6), sharey=True)
    for ax, a in zip(axes, ATTACKS, strict=True):
        for r in RULES:
            seeds = curves.get(f"{a}/{r}", {})
            if not seeds:
                continue
            rounds = sorted(set.intersection(*(set(s) for s in seeds.values())))
            mean = [statistics.fmean(s[x] for s in seeds.values()) for x in rounds]
            ax.plot(rounds, mean, label=r, marker="o", markersize=3)
        honest = curves.get("honest/none", {})
        if honest and a != "honest":
            rounds = sorted(set.intersection(*(set(s) for s in honest.values())))
            ax.plot(rounds, [statistics.fmean(s[x] for s in honest.values()) for x in rounds],
                    color="black", linestyle=":", label="FedRC, no attack")
        if a != "honest":
            ax.axvline(2.5, color="grey", linewidth=0.8)
        ax.set_title(a)
        ax.set_xlabel("round")
    axes[0].set_ylabel("mIoU (paper definition), %")
    axes[-1].legend(fontsize=8)
    fig.suptitle("FedRC with each robust rule, attacks from round 3 (mean over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    out, png = Path(sys.argv[1]), Path(sys.argv[2])
    for definition in ("paper", "dataset"):
        curves = load(out, definition)
        last = max((r for c in curves.values() for s in c.values() for r in s), default=0)
        print(f"## {definition} definition, round {last} (mean ± std over seeds (seeds))\n")
        print(table(curves, last) + "\n")
        if definition == "paper":
            print("## round 2 (before any attack)\n")
            print(table(curves, 2) + "\n")
            figure(curves, png)


if __name__ == "__main__":
    main()
