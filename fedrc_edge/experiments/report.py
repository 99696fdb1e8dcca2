"""The experiment report, rebuilt from ``metrics.csv`` (and ``stats.json``) alone:
convergence curves (PNG), rounds-to-target (DESIGN §8), the final table in the form of the
paper's Table 2, and the paper's Fig. 6 view of the data's Gaussians."""

from __future__ import annotations

import io
import json
import math
import statistics
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict, cast

from ..errors import FedrcError
from ..files.atomic import write_bytes
from ..maths.convergence import Reached, mean_curve, plateau_round, reached, reduction
from .pareto import pareto_markdown, pareto_points, plot_pareto
from .records import (
    DEFINITIONS,
    METRICS,
    SCORES,
    BytesRow,
    CloudChild,
    Composition,
    Confusion,
    DefinitionReport,
    FinalRow,
    FinalTable,
    GroupTables,
    MeanStd,
    MetricsRow,
    ParetoPoint,
    Report,
    RoundsToTarget,
    Scores,
    SensitivityRow,
    StatsView,
    TargetResult,
)
from .tables import read_confusions, read_metrics

if TYPE_CHECKING:
    from ..maths.stats import GaussianDoc
    from ..vehicle_logs.fleet import VehicleDoc

TARGET = 0.95  # rounds-to-target: this fraction of FedAvg's best mean ...
HOLD = 3  # ... held this many consecutive rounds
SENSITIVITY = ((0.90, 0.95, 0.98), (1, 3, 5))  # the targets and holds of the sensitivity table

Curves = dict[str, dict[int, dict[int, MetricsRow]]]  # strategy -> seed -> round -> row


def _horizon(out: Path) -> int | None:
    """The experiment's rounds (from its copy in the folder): later rows, left by an earlier
    longer run, are not part of the comparison. Only the rounds are read."""
    exp = out / "experiment.toml"
    if not exp.is_file():
        return None
    import tomllib

    doc = tomllib.loads(exp.read_text())
    values = [doc.get("rounds")] + [s.get("rounds") for s in doc.get("strategy", [])]
    given = [int(v) for v in values if v is not None]
    return max(given) if given else None


def load_rows(out: Path) -> list[MetricsRow]:
    path = out / "metrics.csv"
    if not path.is_file():
        raise FedrcError(f"{path}: no metrics table (run `fedrc simulate` first)")
    horizon = _horizon(out)
    return [r for r in read_metrics(path) if horizon is None or r.round <= horizon]


REFERENCES = ("fedavg", "fedrc")  # the comparison's baseline and its method


def curves(rows: list[MetricsRow], definition: str, group: str = "") -> Curves:
    """strategy -> seed -> round -> row, of one test group ("": the whole test set). An
    entry labelled with the name of a reference in another case (``label = "FedAvg"``, as
    the paper's table spells it) is that reference: rounds to target and FedRC's
    reduction are found for it."""
    out: Curves = {}
    for r in rows:
        if r.definition == definition and r.group == group:
            key = r.strategy.lower() if r.strategy.lower() in REFERENCES else r.strategy
            out.setdefault(key, {}).setdefault(r.seed, {})[r.round] = r
    return out


def groups_of(rows: list[MetricsRow]) -> list[str]:
    """The test groups (cities, sequences) the table scores, sorted."""
    return sorted({r.group for r in rows} - {""})


def worst_group_rows(rows: list[MetricsRow]) -> list[MetricsRow]:
    """Per run, round and definition, a row of the worst group: each metric the lowest
    over the groups (a federation across cities is judged by its worst city), its group
    ``worst``."""
    by_key: dict[tuple[str, int, int, str], list[MetricsRow]] = {}
    for r in rows:
        if r.group:
            by_key.setdefault((r.strategy, r.seed, r.round, r.definition), []).append(r)
    out = []
    for _, group in sorted(by_key.items(), key=lambda kv: kv[0]):
        lowest: dict[str, float | None] = {}
        for m in SCORES:
            values = [g.value(m) for g in group if not math.isnan(g.value(m))]
            lowest[m] = min(values) if values else None
        out.append(replace(group[0], group="worst", seconds=None, scores=Scores.of(lowest)))
    return out


def last_round(seeds: dict[int, dict[int, MetricsRow]]) -> int:
    """The last round every seed of one algorithm has."""
    return min(max(series) for series in seeds.values())


def _series(seeds: dict[int, dict[int, MetricsRow]], m: str) -> list[dict[int, float]]:
    return [{r: row.value(m) for r, row in series.items()} for series in seeds.values()]


def horizon(c: Curves, baseline: str = "fedavg") -> tuple[int, int | None]:
    """The comparison's last round: where the baseline's mean mIoU plateaus (under 0.2
    points a round over 5 rounds), or the last round every run of the baseline has (the
    cap); and the plateau round itself (None if the cap came first). Algorithms run for
    fewer rounds (an experiment entry's own ``rounds``) are censored at their last round."""
    if baseline not in c:
        return min(last_round(seeds) for seeds in c.values()), None
    cap = last_round(c[baseline])
    mean = mean_curve(_series(c[baseline], "mIoU"))
    flat = plateau_round({r: v for r, v in mean.items() if r <= cap})
    return (flat if flat is not None else cap), flat


def rounds_to_target(c: Curves, baseline: str = "fedavg", fraction: float = TARGET,
                     hold: int = HOLD, metrics: tuple[str, ...] = METRICS
                     ) -> RoundsToTarget | None:
    """Per metric: the target (``fraction`` of the best of the baseline's mean curve within
    the horizon) and every algorithm's rounds-to-target over its seeds (held ``hold``
    rounds, censored at the horizon or at the algorithm's own last round if earlier), with
    FedRC's reduction of the Kaplan-Meier median against FedAvg's; None without the
    baseline."""
    if baseline not in c:
        return None
    h, flat = horizon(c, baseline)
    result = {}
    for m in metrics:
        mean = mean_curve(_series(c[baseline], m))
        target = fraction * max(v for r, v in mean.items() if r <= h)
        per = {strat: reached({seed: {r: row.value(m) for r, row in series.items()}
                               for seed, series in seeds.items()}, target,
                              min(h, last_round(seeds)), hold)
               for strat, seeds in c.items()}
        result[m] = TargetResult(target, per, reduction(per[baseline], per["fedrc"])
                                 if "fedrc" in per else None)
    return RoundsToTarget(h, flat, result)


def final_table(c: Curves, at: int | None = None) -> FinalTable:
    """Per algorithm, mean and std over seeds at round ``at`` (default: each run's last)."""
    table = {}
    for strat, seeds in c.items():
        used = min(at, last_round(seeds)) if at is not None else last_round(seeds)
        last = [series[used] for series in seeds.values()]
        scores: dict[str, MeanStd] = {
            m: MeanStd(statistics.fmean(r.value(m) for r in last),
                       statistics.stdev(r.value(m) for r in last) if len(last) > 1 else 0.0)
            for m in SCORES}
        table[strat] = FinalRow(scores, len(last), used,
                                tuple(sorted({r.covers for r in last})))
    return table


COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
           "tab:pink", "tab:gray", "tab:olive", "tab:cyan")
DASHES = ("-", "--", "-.", ":")


class LineStyle(TypedDict):
    color: str
    linestyle: str
    linewidth: float


def line_styles(names: list[str]) -> dict[str, LineStyle]:
    """A distinct (colour, dash) pair per curve, in the names' order: 40 before any repeats
    (ten colours alone repeated once 11 runs were plotted). FedRC, the method, drawn bold."""
    out = {}
    for i, name in enumerate(names):
        out[name] = LineStyle(color=COLOURS[i % len(COLOURS)],
                              linestyle=DASHES[(i // len(COLOURS)) % len(DASHES)],
                              linewidth=2.6 if name == "fedrc" else 1.4)
    return out


def convergence_figure(c: Curves, title: str,
                       targets: dict[str, float | None]) -> Any:
    """A 2x2 grid, one panel per metric: each algorithm's mean over seeds (band: min-max),
    the rounds-to-target threshold drawn, and one legend for the figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, grid = plt.subplots(2, 2, figsize=(12, 9), sharex=True)
    styles = line_styles(sorted(c))
    for ax, m in zip(grid.flat, METRICS, strict=True):
        for strat in sorted(c):
            seeds = c[strat]
            rounds = sorted(set.intersection(*(set(s) for s in seeds.values())))
            vals = [[seeds[s][r].value(m) for s in seeds] for r in rounds]
            ax.plot(rounds, [statistics.fmean(v) for v in vals], label=strat, **styles[strat])
            ax.fill_between(rounds, [min(v) for v in vals], [max(v) for v in vals],
                            alpha=0.12, color=styles[strat]["color"])
        if targets.get(m) is not None:
            ax.axhline(targets[m], color="black", linewidth=1.0, linestyle=(0, (1, 1)),
                       label="target")
        ax.set_title(m)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    for ax in grid[1]:
        ax.set_xlabel("round")
    for ax in grid[:, 0]:
        ax.set_ylabel("% (mean over seeds; band: min-max)")
    handles, labels = grid.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), fontsize=9,
               frameon=False)
    fig.suptitle(title + " (dotted: the rounds-to-target threshold)")
    fig.tight_layout(rect=(0, 0.04 + 0.025 * ((len(labels) - 1) // 6), 1, 1))
    return fig


def _plot_curves(c: Curves, path: Path, title: str,
                 targets: dict[str, float | None]) -> None:
    import matplotlib.pyplot as plt

    fig = convergence_figure(c, title, targets)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_gaussians(stats: StatsView, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig = gaussians_figure(stats)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def gaussians_figure(stats: StatsView) -> Any:
    """Each edge's vehicles and the cloud's edges as Gaussians, with their weights; the
    legends sit below the panels, never over the curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    edges = stats["edges"]
    rows = max([len(e["vehicles"]) for e in edges] + [len(stats["cloud"]["edges"])]) + 1
    fig, axes = plt.subplots(1, len(edges) + 1, figsize=(4.6 * (len(edges) + 1),
                                                          3.6 + 0.18 * rows))

    def pdf(ax: Any, g: GaussianDoc, label: str, bold: bool = False) -> None:
        sd = math.sqrt(g["var"])
        x = np.linspace(g["mean"] - 4 * sd, g["mean"] + 4 * sd, 300)
        y = np.exp(-((x - g["mean"]) ** 2) / (2 * g["var"])) / (sd * math.sqrt(2 * math.pi))
        ax.plot(x, y, label=label, linewidth=2.5 if bold else 1.2,
                linestyle="--" if bold else "-")

    def label(c: VehicleDoc | CloudChild) -> str:
        return (f"{c['id']}: n={c['n']}, FedRC w={c['weight']:.2f} (by size "
                f"{c['proportion']:.2f})")

    for ax, e in zip(axes, edges, strict=False):
        for v in e["vehicles"]:
            pdf(ax, v, label(v))
        pdf(ax, e["edge"], f"edge {e['id']}: n={e['edge']['n']} (pooled)", bold=True)
        ax.set_title(f"edge {e['id']}: its vehicles")
    ax = axes[-1]
    for child in stats["cloud"]["edges"]:
        pdf(ax, child, label(child))
    pdf(ax, stats["cloud"], f"cloud: n={stats['cloud']['n']} (pooled)", bold=True)
    ax.set_title("cloud: its edges")
    for ax in axes:
        ax.set_xlabel("mean pixel value μ (8-bit)")
        ax.set_ylabel("density of N(μ, δ²)")
        # below the panel, never over the curves
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), frameon=False)
    fig.suptitle("The data as Gaussians (Eqs. 6-9): FedRC weights each child by 1 / D_B to "
                 "its parent")
    fig.tight_layout()
    return fig


def _confusions(runs: dict[str, Confusion], out: Path) -> tuple[dict[str, str], list[str]]:
    """One confusion matrix per algorithm: its runs' final-round matrices summed over
    seeds; the PNGs' names and the report's lines."""
    import numpy as np

    by_strategy: dict[str, tuple[Any, tuple[str, ...]]] = {}
    for r in runs.values():
        m = np.asarray(r.matrix, dtype=np.int64)
        prev = by_strategy.get(r.strategy)
        by_strategy[r.strategy] = (m if prev is None else prev[0] + m, r.classes)
    md = ["## Confusion matrices (final round, seeds summed; rows: ground truth)", ""]
    pngs = {}
    for strategy, (matrix, classes) in sorted(by_strategy.items()):
        safe = "".join(c if c.isalnum() or c in "-_.+" else "_" for c in strategy)
        png = out / f"confusion-{safe}.png"  # a label may hold "/" (e.g. "one-flip/median")
        plot_confusion(matrix.tolist(), list(classes), png,
                       f"{strategy}: confusion, final round")
        pngs[strategy] = png.name
        md += [f"![{strategy}]({png.name})", ""]
    return pngs, md


def plot_confusion(matrix: list[list[int]], classes: list[str], path: Path, title: str
                   ) -> None:
    """The confusion matrix normalised per ground-truth class (each row sums to 1: the
    diagonal is the recall), as a PNG with labelled axes."""
    import matplotlib.pyplot as plt

    fig = confusion_figure(matrix, classes, title)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=110, format="png")
    plt.close(fig)
    write_bytes(path, buf.getvalue(), force=True)  # callers guard an existing file first


def confusion_figure(matrix: list[list[int]], classes: list[str], title: str) -> Any:
    """The figure of ``plot_confusion``: classes absent from the ground truth are hatched
    and labelled, so that "never seen" does not read as "never right"."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cm = np.asarray(matrix, dtype=np.float64)
    rows = cm.sum(axis=1, keepdims=True)
    norm = np.divide(cm, rows, out=np.zeros_like(cm), where=rows > 0)
    n = len(classes)
    fig, ax = plt.subplots(figsize=(1.0 + 0.55 * n, 0.8 + 0.5 * n))
    im = ax.imshow(norm, vmin=0, vmax=1, cmap="Blues")
    absent = [i for i in range(n) if rows[i, 0] == 0]  # not in the test set's truth
    for i in absent:
        ax.add_patch(plt.Rectangle((-0.5, i - 0.5), n, 1, facecolor="0.85", hatch="//",
                                   edgecolor="0.6", linewidth=0))
    ax.set_xticks(range(n), classes, rotation=60, ha="right")
    ax.set_yticks(range(n), [f"{c} (absent)" if i in absent else c
                             for i, c in enumerate(classes)])
    ax.set_xlabel("predicted class")
    ax.set_ylabel("ground-truth class")
    ax.set_title(title)
    if n <= 20:
        for i in range(n):
            for j in range(n):
                if norm[i, j] >= 0.005:
                    ax.text(j, i, f"{norm[i, j]:.2f}", ha="center", va="center", fontsize=7,
                            color="white" if norm[i, j] > 0.5 else "black")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="share of the row's pixels")
    fig.tight_layout()
    return fig


def _fmt(v: float | None, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{v * 100:.1f}%" if pct else f"{v:.2f}"


def _final_md(table: FinalTable) -> list[str]:
    md = ["### Final round (mean ± std over seeds), %", "",
          "| algorithm | seeds | round | mIoU | mF1 | mPrecision | mRecall | mF1 literal | "
          "mPrecision literal | classes covered (mIoU/mP/mR/mF1/mP lit./mF1 lit.) |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for strat, t in sorted(table.items()):
        cells = " | ".join(f"{t.scores[m].mean:.2f} ± {t.scores[m].std:.2f}"
                           for m in ("mIoU", "mF1", "mPrecision", "mRecall", "mF1_literal",
                                     "mPrecision_literal"))
        md.append(f"| {strat} | {t.seeds} | {t.round} | {cells} | {', '.join(t.covers)} |")
    return md


def _rtt_md(rtt: RoundsToTarget | None) -> list[str]:
    if rtt is None:
        return []
    h, flat = rtt.horizon, rtt.plateau
    md = [f"### Rounds to {TARGET:.0%} of FedAvg's best, held {HOLD} rounds", "",
          f"Horizon: round {h} ("
          + ("FedAvg's mean mIoU plateaued there: under 0.2 points a round over 5 rounds"
             if flat is not None else "the cap: FedAvg had not plateaued by then")
          + "). Each cell: Kaplan-Meier median over seeds (observed range; censored seeds, "
          "\"> H\" = never held the target within the horizon).", "",
          "| algorithm | " + " | ".join(METRICS) + " |", "|---|" + "---|" * len(METRICS)]
    for strat in sorted(rtt.metrics[METRICS[0]].rounds):
        cells = []
        for m in METRICS:
            cells.append(rounds_cell(rtt.metrics[m].rounds[strat]))
        md.append(f"| {strat} | " + " | ".join(cells) + " |")
    md += ["", "| metric | target | FedRC's reduction of the median vs FedAvg |", "|---|---|---|"]
    for m in METRICS:
        red = rtt.metrics[m].fedrc_reduction
        md.append(f"| {m} | {rtt.metrics[m].target:.2f} | "
                  f"{_fmt(red, True) if red is not None else 'n/a (a median is censored)'} |")
    return md


def sensitivity(c: Curves, metric: str = "mIoU") -> list[SensitivityRow]:
    """FedRC's reduction of the median rounds-to-target against FedAvg's for every target
    fraction and hold of ``SENSITIVITY``: how much the headline figure owes to the choice
    of 95% held 3 rounds."""
    out = []
    fractions, holds = SENSITIVITY
    for fraction in fractions:
        for hold in holds:
            rtt = rounds_to_target(c, fraction=fraction, hold=hold, metrics=(metric,))
            if rtt is None or "fedrc" not in rtt.metrics[metric].rounds:
                continue
            res = rtt.metrics[metric]
            out.append(SensitivityRow(fraction, hold, res.target, res.rounds["fedavg"],
                                      res.rounds["fedrc"], res.fedrc_reduction))
    return out


def rounds_cell(r: Reached) -> str:
    """A rounds-to-target cell: the Kaplan-Meier median (observed range; censored seeds)."""
    obs = r.observed
    rng = f"{obs[0]}-{obs[-1]}" if obs else "none"
    return f"{r.text(r.median())} ({rng}; {r.censored}/{len(r.by_seed)} censored)"


def reached_text(r: Reached) -> str:
    """A rounds-to-target summary: the Kaplan-Meier median (censored seeds)."""
    return f"{r.text(r.median())} ({r.censored}/{len(r.by_seed)} censored)"


def _sensitivity_md(rows: list[SensitivityRow], metric: str = "mIoU") -> list[str]:
    if not rows:
        return []
    md = [f"### Sensitivity of FedRC's reduction ({metric}) to the target and the hold", "",
          "| target | hold | value | FedAvg median R | FedRC median R | reduction |",
          "|---|---|---|---|---|---|"]
    for r in rows:
        red = r.reduction
        md.append(f"| {r.target:.0%} | {r.hold} | {r.value:.2f} | "
                  f"{reached_text(r.fedavg)} | {reached_text(r.fedrc)} | "
                  f"{_fmt(red, True) if red is not None else 'n/a (a median is censored)'} |")
    return md + [""]


def compositions(table: FinalTable, weighting: str = "fedrc") -> list[Composition]:
    """Each server rule run both with its own weighting and with ``weighting`` (labels
    ``X`` and ``X+fedrc``): both final rows, side by side."""
    suffix = f"+{weighting}"
    return [Composition(name[:-len(suffix)], table[name[:-len(suffix)]], row)
            for name, row in sorted(table.items())
            if name.endswith(suffix) and name[:-len(suffix)] in table]


def _compositions_md(pairs: list[Composition]) -> list[str]:
    if not pairs:
        return []
    md = ["### Server rules with their own weighting and with FedRC's (mIoU / mF1, mean "
          "± std over seeds), %", "",
          "| rule | round | own weighting | FedRC weighting | Δ mIoU |", "|---|---|---|---|---|"]
    for p in pairs:
        d, f = p.default.scores, p.composed.scores
        md.append(f"| {p.rule} | {p.composed.round} | {d['mIoU'].mean:.2f} ± "
                  f"{d['mIoU'].std:.2f} / {d['mF1'].mean:.2f} | {f['mIoU'].mean:.2f} "
                  f"± {f['mIoU'].std:.2f} / {f['mF1'].mean:.2f} | "
                  f"{f['mIoU'].mean - d['mIoU'].mean:+.2f} |")
    return md + [""]


def _short_final(c: Curves, h: int | None
                 ) -> tuple[list[Composition], FinalTable | None, list[str]]:
    """Where some algorithms ran fewer rounds: every algorithm's final table at the
    shortest runs' last round (a fair comparison of all), and the compositions there."""
    short = min(last_round(seeds) for seeds in c.values())
    table = final_table(c, short)
    pairs = compositions(table)
    if h is None or short >= h:
        return pairs, None, _compositions_md(pairs)
    md = _final_md(table)
    md[0] = f"### Every algorithm at round {short} (the shortest runs' last round)"
    return pairs, table, md + [""] + _compositions_md(pairs)


def _by_group(rows: list[MetricsRow], definition: str, at: int | None,
              overall: RoundsToTarget | None, out: Path
              ) -> tuple[GroupTables | None, list[str]]:
    """Each test group's final mIoU and mF1 per algorithm, the worst group marked, the
    rounds-to-target of the worst group's curve (the lowest group at every round), and the
    rounds to target against the worst group at the horizon (the Pareto picture)."""
    names = groups_of(rows)
    if not names:
        return None, []
    tables = {g: final_table(curves(rows, definition, g), at) for g in names}
    worst_rows = [r for r in worst_group_rows(rows) if r.definition == definition]
    worst = curves(worst_rows, definition, "worst")
    rtt = rounds_to_target(worst)
    md = ["### Per test group (city or sequence): final mIoU / mF1, mean over seeds, %", "",
          "| algorithm | " + " | ".join(names) + " | worst |",
          "|---|" + "---|" * (len(names) + 1)]
    for strat in sorted(tables[names[0]]):
        cells = {g: tables[g][strat].scores["mIoU"].mean for g in names if strat in tables[g]}
        low = min(cells, key=lambda g: cells[g]) if cells else None
        md.append(f"| {strat} | " + " | ".join(
            (f"**{tables[g][strat].scores['mIoU'].mean:.2f}** / " if g == low else
             f"{tables[g][strat].scores['mIoU'].mean:.2f} / ")
            + f"{tables[g][strat].scores['mF1'].mean:.2f}" if strat in tables[g] else "n/a"
            for g in names) + f" | {low} |")
    md += ["", "Bold: the algorithm's worst group. Rounds to target of the worst group's "
           "curve (at each round, the lowest group's value):", ""]
    md += _rtt_md(rtt)[2:] + [""]
    points: list[ParetoPoint] = []
    png = None
    if overall is not None:
        points = pareto_points(overall.metrics["mIoU"].rounds, worst, overall.horizon)
        png = f"pareto-{definition}.png"
        plot_pareto(points, out / png, f"Speed against the worst city ({definition} mIoU, "
                                       f"horizon {overall.horizon})")
        md += pareto_markdown(points, png)
    return GroupTables(tables, final_table(worst, at), rtt, tuple(points), png), md


def _definition(out: Path, rows: list[MetricsRow], definition: str, c: Curves
                ) -> tuple[DefinitionReport, list[str]]:
    """The report's section for one definition: curves, final table, rounds-to-target,
    sensitivity, and the table per test group."""
    png = out / f"convergence-{definition}.png"
    rtt = rounds_to_target(c)
    h = rtt.horizon if rtt is not None else None
    _plot_curves(c, png, f"Convergence ({definition} definition)",
                 {m: rtt.metrics[m].target if rtt is not None else None for m in METRICS})
    table = final_table(c, h)
    md = [f"## {definition} definition", "", f"![convergence]({png.name})", ""]
    pairs, at_shortest, short_md = _short_final(c, h)
    md += _final_md(table) + [""] + short_md
    md += _rtt_md(rtt) + [""]
    sens = sensitivity(c)
    md += _sensitivity_md(sens)
    groups, group_md = _by_group(rows, definition, h, rtt, out)
    md += group_md
    moved = bytes_table(c, rtt, h)
    md += _bytes_md(moved)
    return DefinitionReport(rtt, table, png.name, tuple(pairs), at_shortest, tuple(sens),
                            groups, tuple(moved)), md


def bytes_table(c: Curves, rtt: RoundsToTarget | None, at: int | None) -> list[BytesRow]:
    """Each algorithm's bytes per round and to target on mIoU (issue 46), from the rows
    that record them (none: an empty table)."""
    out = []
    for strat, seeds in c.items():
        rows = [row for series in seeds.values() for r, row in series.items()
                if (at is None or r <= at) and row.bytes_up is not None
                and row.bytes_down is not None]
        if not rows:
            continue
        target = rtt.metrics.get("mIoU") if rtt is not None else None
        reached_at = target.rounds[strat].by_seed \
            if target is not None and strat in target.rounds else {}
        by_seed: dict[int, int | None] = {}
        totals = []
        for seed, series in seeds.items():
            cum = [(r, (row.bytes_up or 0) + (row.bytes_down or 0))
                   for r, row in sorted(series.items()) if at is None or r <= at]
            totals.append(sum(b for _, b in cum))
            if target is None:
                continue
            stop = reached_at.get(seed)
            by_seed[seed] = None if stop is None else sum(b for r, b in cum if r <= stop)
        ordered = sorted((math.inf if v is None else v) for v in by_seed.values())
        mid = statistics.median(ordered) if ordered else math.inf
        out.append(BytesRow(strat, statistics.mean(x.bytes_up or 0 for x in rows),
                            statistics.mean(x.bytes_down or 0 for x in rows),
                            statistics.mean(totals), by_seed,
                            None if math.isinf(mid) else float(mid)))
    return out


def _bytes_md(rows: list[BytesRow]) -> list[str]:
    if not rows:
        return []
    md = ["### Bytes (all edges, up and down; MiB to target on mIoU)", "",
          "| algorithm | MiB up / round | MiB down / round | MiB over the horizon | "
          "MiB to target |", "|---|---|---|---|---|"]
    mib = 2 ** 20
    for b in rows:
        to = ("censored" if b.by_seed else "no target") if b.to_target is None \
            else f"{b.to_target / mib:.1f}"
        md.append(f"| {b.strategy} | {b.up_per_round / mib:.2f} | {b.down_per_round / mib:.2f}"
                  f" | {b.total / mib:.1f} | {to} |")
    return [*md, ""]


def write_report(out: str | Path) -> Report:
    """``report.md`` and ``report.json`` (and the pictures) rebuilt from the folder's
    tables alone."""
    out = Path(out)
    rows = load_rows(out)
    definitions = {}
    md = [f"# Experiment report: {out.name}", ""]
    for definition in DEFINITIONS:
        c = curves(rows, definition)
        if c:
            definitions[definition], lines = _definition(out, rows, definition, c)
            md += lines
    gaussians = None
    stats_file = out / "stats.json"
    if stats_file.is_file():
        png = out / "gaussians.png"
        _plot_gaussians(cast(StatsView, json.loads(stats_file.read_text())), png)
        gaussians = png.name
        md += ["## The data as Gaussians (paper Fig. 6)", "", f"![gaussians]({png.name})", ""]
    confusion_png = None
    if (out / "confusion.json").is_file():
        confusion_png, lines = _confusions(read_confusions(out / "confusion.json"), out)
        md += lines
    report = Report(definitions, gaussians, confusion_png, out / "report.md")
    write_bytes(out / "report.md", "\n".join(md).encode(), force=True)
    write_bytes(out / "report.json",
                json.dumps(report.to_json(with_markdown=False), indent=1).encode(), force=True)
    return report
