"""The whole-test-set tables and curves of issue 34's 40-round, 5-seed CamVid run, rebuilt
from docs/results/camvid-test-rounds.csv with the report's own functions.

That run's output folder was lost before `fedrc report` could be kept (a symlink named
``out``, committed by mistake from a work tree, replaced the ignored folder when merged);
what survived is each shard's progress log, one line a round with the whole test set's
mIoU in both definitions, which the CSV holds. So this rebuilds what the report computes
from those two numbers (rounds to target with censoring, the horizon, the sensitivity
table, the means), not the per-city tables, which need the lost per-group rows.

    python experiments/camvid_from_rounds.py docs/results/camvid-test-rounds.csv OUT.png
"""

from __future__ import annotations

import csv
import statistics
import sys
from pathlib import Path

from fedrc_edge.experiments import report as R
from fedrc_edge.experiments.records import MetricsRow, Scores


def curves(path: Path, definition: str) -> R.Curves:
    c: R.Curves = {}
    with path.open() as fh:
        for row in csv.DictReader(fh):
            rnd, seed = int(row["round"]), int(row["seed"])
            c.setdefault(row["strategy"], {}).setdefault(seed, {})[rnd] = MetricsRow(
                f"{row['strategy']}-{seed}", row["strategy"], seed, rnd, definition,
                Scores(mIoU=float(row[f"mIoU_{definition}"])))
    return c


def tables(c: R.Curves, definition: str) -> list[str]:
    rtt = R.rounds_to_target(c, metrics=("mIoU",))
    assert rtt is not None
    res = rtt.metrics["mIoU"]
    h = rtt.horizon
    md = [f"**{definition} definition**: horizon {h} "
          f"({'plateau' if rtt.plateau == h else 'the cap'}), target {res.target:.2f}", "",
          f"| algorithm | rounds to target | mIoU at round {h} | mIoU at round 40 |",
          "|---|---|---|---|"]
    for a in sorted(c):
        cell = R.rounds_cell(res.rounds[a])
        at = [c[a][s][h].value("mIoU") for s in c[a]]
        end = [c[a][s][40].value("mIoU") for s in c[a]]
        md.append(f"| {a} | {cell} | {statistics.fmean(at):.2f} ± {statistics.stdev(at):.2f} "
                  f"| {statistics.fmean(end):.2f} ± {statistics.stdev(end):.2f} |")
    red = res.fedrc_reduction
    md += ["", f"FedRC's reduction of the median against FedAvg's: "
               f"{'n/a (a median is censored)' if red is None else f'{red:.1%}'}", "",
           "| target | hold | value | FedAvg median | FedRC median | reduction |",
           "|---|---|---|---|---|---|"]
    for s in R.sensitivity(c):
        md.append(f"| {s.target:.0%} | {s.hold} | {s.value:.2f} | {R.reached_text(s.fedavg)} "
                  f"| {R.reached_text(s.fedrc)} | "
                  f"{'n/a' if s.reduction is None else f'{s.reduction:.1%}'} |")
    return md + [""]


def figure(by_definition: dict[str, R.Curves], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5), sharex=True)
    for ax, (definition, c) in zip(axes, by_definition.items(), strict=True):
        styles = R.line_styles(sorted(c))
        for a in sorted(c):
            rounds = sorted(c[a][0])
            vals = [[c[a][s][r].value("mIoU") for s in c[a]] for r in rounds]
            ax.plot(rounds, [statistics.fmean(v) for v in vals], label=a, **styles[a])
            ax.fill_between(rounds, [min(v) for v in vals], [max(v) for v in vals],
                            alpha=0.12, color=styles[a]["color"])
        ax.set_title(f"mIoU, {definition} definition (5 seeds; band: min-max)")
        ax.set_xlabel("round")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("% on the 101 test frames")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> None:
    path, png = Path(argv[0]), Path(argv[1])
    by_definition = {d: curves(path, d) for d in ("paper", "dataset")}
    for d, c in by_definition.items():
        print("\n".join(tables(c, d)))
    figure(by_definition, png)


if __name__ == "__main__":
    main(sys.argv[1:])
