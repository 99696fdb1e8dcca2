"""The paper's Table 3 (CamVid column) beside this tool's run of experiments/camvid-table.toml
(issue 45): each configuration's mIoU, mF1, mPrecision and mRecall (the paper's per-image
definition, percent) at rounds 13 and 40, mean ± std over the seeds run so far, with the
paper's figure beside each (the paper reports one value per configuration, at its end);
then the paper's ranking beside ours (each metric: ranks, who falls behind FedAvg,
Spearman's rho); rounds to target on both definitions (paper, dataset) and both horizons (13, 40),
FedRC's reduction against FedAvg beside the paper's four figures, and every city's value of
each metric at round 40 with the worst marked. Only finished runs (40 rounds) count.

Rounds to target, the rule written before the run (docs/results/camvid.md): the target is
95% of the best of FedAvg's mean curve within the horizon; a run reaches it at the first
round from which it holds the target 3 rounds running, all within the horizon; a run that
does not is censored ("> H"). A configuration's figure is the median over its seeds with
censored runs counted as longest ("> H" when the median is censored).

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
# the paper's claims: FedRC's fewer rounds than FedAvg, percent
PAPER_REDUCTION = {"mIoU": 38.7, "mPrecision": 37.5, "mRecall": 35.5, "mF1": 40.6}
HORIZONS = (13, 40)
HOLD = 3


Curves = dict[tuple[str, int], dict[int, float]]  # (configuration, seed) -> round -> value


def finished_curves(rows: list[dict[str, str]], definition: str, metric: str,
                    group: str = "") -> Curves:
    """Every finished run's curve of ``metric`` on ``definition`` (``group``: a city)."""
    out: Curves = defaultdict(dict)
    for r in rows:
        if r["definition"] == definition and r["group"] == group:
            out[(r["strategy"], int(r["seed"]))][int(r["round"])] = float(r[metric])
    return {k: v for k, v in out.items() if max(v) >= 40}


def rounds_to(curve: dict[int, float], target: float, horizon: int) -> int | None:
    """The first round from which ``curve`` holds ``target`` HOLD rounds, within the
    horizon; None (censored) if none."""
    for r in range(1, horizon - HOLD + 2):
        if all(curve.get(r + i, -1.0) >= target for i in range(HOLD)):
            return r
    return None


def censored_median(values: list[int | None]) -> int | None:
    """The lower median with censored runs counted as longest (None if it is censored)."""
    ordered = sorted(values, key=lambda v: float("inf") if v is None else v)
    return ordered[(len(ordered) - 1) // 2]


def target_of(curves: Curves, horizon: int) -> float:
    fedavg = [c for (s, _), c in curves.items() if s == "FedAvg"]
    mean = [statistics.mean(c[r] for c in fedavg) for r in range(1, horizon + 1)]
    return 0.95 * max(mean)


def rounds_table(rows: list[dict[str, str]]) -> None:
    """Rounds to target by configuration, definition, horizon and metric, and FedRC's
    reduction against FedAvg beside the paper's."""
    reductions: dict[tuple[str, int, str], str] = {}
    for definition in ("paper", "dataset"):
        for horizon in HORIZONS:
            print(f"\n#### {definition} definition, horizon {horizon}\n")
            print("| configuration | " + " | ".join(METRICS) + " |")
            print("|---|" + "---|" * len(METRICS))
            med: dict[tuple[str, str], int | None] = {}
            cells: dict[str, list[str]] = defaultdict(list)
            for m in METRICS:
                curves = finished_curves(rows, definition, m)
                target = target_of(curves, horizon)
                for s in PAPER:
                    got = [rounds_to(c, target, horizon) for (cs, _), c in sorted(
                        curves.items()) if cs == s]
                    if not got:
                        cells[s].append("n/a")
                        continue
                    med[(s, m)] = censored_median(got)
                    shown = ", ".join(f"> {horizon}" if g is None else str(g) for g in got)
                    mm = med[(s, m)]
                    cells[s].append(f"{'> ' + str(horizon) if mm is None else mm} ({shown})")
            for s in PAPER:
                print(f"| {s} | " + " | ".join(cells[s]) + " |")
            for m in METRICS:
                a, f = med.get(("FedAvg", m), None), med.get(("FedRC", m), None)
                if ("FedAvg", m) not in med or ("FedRC", m) not in med:
                    reductions[(definition, horizon, m)] = "n/a"
                elif a is None and f is not None:
                    reductions[(definition, horizon, m)] = f"> {100 * (1 - f / horizon):.1f}%"
                elif a is None or f is None:
                    reductions[(definition, horizon, m)] = "n/a (FedRC censored)"
                else:
                    reductions[(definition, horizon, m)] = f"{100 * (a - f) / a:.1f}%"
    print("\n#### FedRC's fewer rounds to target than FedAvg (median over seeds)\n")
    print("| metric | paper | " + " | ".join(
        f"{d} H{h}" for d in ("paper", "dataset") for h in HORIZONS) + " |")
    print("|---|---|" + "---|" * (2 * len(HORIZONS)))
    for m in ("mIoU", "mPrecision", "mRecall", "mF1"):
        print(f"| {m} | {PAPER_REDUCTION[m]}% | " + " | ".join(
            reductions[(d, h, m)] for d in ("paper", "dataset") for h in HORIZONS) + " |")


def cities_table(rows: list[dict[str, str]], metric: str = "mIoU") -> None:
    """Every city's ``metric`` at round 40 (paper definition, mean over seeds), worst in
    bold."""
    groups = sorted({r["group"] for r in rows if r["group"]})
    print(f"\n#### {metric} by test city at round 40 (paper definition, mean over seeds)\n")
    print("| configuration | " + " | ".join(groups) + " | worst |")
    print("|---|" + "---|" * (len(groups) + 1))
    for s in PAPER:
        means = {}
        for g in groups:
            curves = [c for (cs, _), c in finished_curves(rows, "paper", metric, g).items()
                      if cs == s]
            if curves:
                means[g] = statistics.mean(c[40] for c in curves)
        if not means:
            continue
        worst = min(means, key=means.__getitem__)
        print(f"| {s} | " + " | ".join(
            (f"**{means[g]:.2f}**" if g == worst else f"{means[g]:.2f}") if g in means
            else "n/a" for g in groups) + f" | {worst} |")


def ranks(values: dict[str, float]) -> dict[str, float]:
    """1 for the highest value; ties share their mean rank."""
    ordered = sorted(values, key=lambda k: -values[k])
    out: dict[str, float] = {}
    i = 0
    while i < len(ordered):
        j = i
        while j + 1 < len(ordered) and values[ordered[j + 1]] == values[ordered[i]]:
            j += 1
        for k in ordered[i:j + 1]:
            out[k] = (i + j) / 2 + 1
        i = j + 1
    return out


def spearman(a: dict[str, float], b: dict[str, float]) -> float:
    """Spearman's rho: Pearson's correlation of the ranks (ties as mean ranks)."""
    keys = sorted(a)
    ra, rb = ranks({k: a[k] for k in keys}), ranks({k: b[k] for k in keys})
    ma, mb = statistics.mean(ra.values()), statistics.mean(rb.values())
    cov = sum((ra[k] - ma) * (rb[k] - mb) for k in keys)
    return cov / (sum((ra[k] - ma) ** 2 for k in keys) * sum(
        (rb[k] - mb) ** 2 for k in keys)) ** 0.5


def ranking_table(values: dict[tuple[str, int, str], list[float]]) -> None:
    """The paper's ranking by final value beside ours at round 40 (mean over seeds), for
    each metric: each configuration's rank, whether it falls behind FedAvg in each, and
    Spearman's rho between the two rankings."""
    for m in METRICS:
        ours = {s: statistics.mean(values[(s, 40, m)]) for s in PAPER
                if values.get((s, 40, m)) and PAPER[s][METRICS.index(m)] is not None}
        if "FedAvg" not in ours or len(ours) < 3:
            continue
        paper = {s: float(PAPER[s][METRICS.index(m)]) for s in ours}  # type: ignore[arg-type]
        rp, ro = ranks(paper), ranks(ours)
        print(f"\n#### {m}: the paper's ranking beside ours at round 40\n")
        print("| configuration | paper | paper's rank | ours r40 | our rank | behind FedAvg: "
              "paper / ours |")
        print("|---|---|---|---|---|---|")
        for s in sorted(ours, key=lambda k: rp[k]):
            behind = ("yes" if paper[s] < paper["FedAvg"] else "no") + " / " + (
                "yes" if ours[s] < ours["FedAvg"] else "no")
            print(f"| {s} | {paper[s]:.2f} | {rp[s]:g} | {ours[s]:.2f} | {ro[s]:g} | "
                  f"{'—' if s == 'FedAvg' else behind} |")
        agree = sum((paper[s] < paper["FedAvg"]) == (ours[s] < ours["FedAvg"])
                    for s in ours if s != "FedAvg")
        early = {s: statistics.mean(values[(s, 13, m)]) for s in ours}
        print(f"\nSpearman's rho of the two rankings: {spearman(paper, ours):.2f} "
              f"({len(ours)} configurations; with ours at round 13: "
              f"{spearman(paper, early):.2f}); behind FedAvg or not, the same in {agree} of "
              f"{len(ours) - 1}.")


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
    with open(path, newline="") as fh:
        every = list(csv.DictReader(fh))
    ranking_table(values)
    rounds_table(every)
    for m in METRICS:
        cities_table(every, m)


if __name__ == "__main__":
    main(sys.argv[1])
