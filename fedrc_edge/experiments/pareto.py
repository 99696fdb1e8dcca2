"""Speed against the worst city (issue 34): one point per algorithm, its rounds to target
(all test frames) against its worst test group's mIoU at the horizon, the mean over seeds
with the range as bars, and which points no other beats on both (the Pareto front)."""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .records import ParetoPoint

if TYPE_CHECKING:
    from ..maths.convergence import Reached
    from .records import MetricsRow

    Curves = dict[str, dict[int, dict[int, MetricsRow]]]


def pareto_points(rounds: dict[str, Reached], worst: Curves, horizon: int
                  ) -> list[ParetoPoint]:
    """Every algorithm with both measures; ``front``: no other algorithm reaches the target
    sooner on mean *and* holds a higher mean worst group (at least as good on both, better
    on one)."""
    points = []
    for strat in sorted(set(rounds) & set(worst)):
        seeds = worst[strat]
        at = {s: series[min(horizon, max(series))].value("mIoU") for s, series in seeds.items()}
        points.append(ParetoPoint(strat, dict(rounds[strat].by_seed), at, horizon))

    def means(p: ParetoPoint) -> tuple[float, float]:
        return statistics.fmean(p.x()), statistics.fmean(p.worst.values())

    out = []
    for p in points:
        px, py = means(p)
        beaten = any((qx <= px and qy >= py) and (qx < px or qy > py)
                     for q in points if q is not p for qx, qy in [means(q)])
        out.append(ParetoPoint(p.strategy, p.rounds, p.worst, p.horizon, not beaten))
    return out


def pareto_markdown(points: list[ParetoPoint], png: str) -> list[str]:
    """The picture and its table."""
    md = ["### Speed against the worst city (Pareto)", "", f"![pareto]({png})", "",
          "Rounds to target (all test frames; a seed that never held the target counts at "
          "the horizon, marked >) against the worst test group's mIoU at the horizon (each "
          "seed's lowest group); mean over seeds, [min, max]. On the front: no other "
          "algorithm is at least as good on both and better on one.", "",
          "| algorithm | rounds to target | worst group mIoU | on the front |",
          "|---|---|---|---|"]
    for p in points:
        x, y = p.x(), list(p.worst.values())
        gt = ">" if p.censored else ""
        md.append(f"| {p.strategy} | {gt}{statistics.fmean(x):.1f} [{min(x)}, "
                  f"{gt if max(x) == p.horizon and p.censored else ''}{max(x)}]"
                  f"{f' ({p.censored} of {len(x)} not reached)' if p.censored else ''} | "
                  f"{statistics.fmean(y):.2f} [{min(y):.2f}, {max(y):.2f}] | "
                  f"{'yes' if p.front else ''} |")
    return md + [""]


def pareto_figure(points: list[ParetoPoint], title: str) -> Any:
    """Each algorithm's mean with its range as bars; hollow where a seed was censored."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 6))
    for i, p in enumerate(points):
        x, y = p.x(), list(p.worst.values())
        mx, my = statistics.fmean(x), statistics.fmean(y)
        colour = f"C{i % 10}"
        ax.errorbar([mx], [my], xerr=[[mx - min(x)], [max(x) - mx]],
                    yerr=[[my - min(y)], [max(y) - my]], fmt="o", color=colour, capsize=4,
                    markerfacecolor="white" if p.censored else colour, markersize=8,
                    label=p.strategy + (" (front)" if p.front else ""))
        ax.annotate(p.strategy, (mx, my), textcoords="offset points", xytext=(6, 6),
                    fontsize=9, color=colour)
    ax.set_xlabel("rounds to target (mean over seeds; bars: min-max; hollow: some seed "
                  "censored at the horizon)")
    ax.set_ylabel("worst test group's mIoU at the horizon, %")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return fig


def plot_pareto(points: list[ParetoPoint], path: Path, title: str) -> None:
    import matplotlib.pyplot as plt

    fig = pareto_figure(points, title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
