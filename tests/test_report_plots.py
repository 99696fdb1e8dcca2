"""The report's plots read at a glance (issue 18): a 2x2 grid of the four metrics with one
legend and the rounds-to-target threshold drawn, a distinct (colour, dash) pair for every
run, Gaussian legends below their panels, absent classes marked in the confusion matrix.
Checked on the figures' layout, and looked at (the closing note)."""

from __future__ import annotations

import math

import matplotlib.pyplot as plt

from fedrc_edge.experiments.records import MetricsRow, Scores
from fedrc_edge.experiments.report import (
    METRICS,
    confusion_figure,
    convergence_figure,
    gaussians_figure,
    line_styles,
)

NAMES = ["fedavg", "fedrc", "fedprox", "feddyn", "fedavgm", "fedadam", "scaffold", "fednova",
         "fedir", "feddyn-fedrc", "fedavgm-fedrc"]  # 11 runs: one more than ten colours


def _curves() -> dict[str, dict[int, dict[int, MetricsRow]]]:
    return {n: {s: {r: MetricsRow(f"{n}-seed{s}", n, s, r, "paper", Scores.of(
        {m: 40 * (1 - math.exp(-r / (5 + k))) + s for m in METRICS}))
        for r in range(1, 11)} for s in range(2)} for k, n in enumerate(NAMES)}


def test_convergence_is_a_2x2_grid_with_one_legend_and_the_target() -> None:
    fig = convergence_figure(_curves(), "t", dict.fromkeys(METRICS, 33.0))
    try:
        axes = fig.axes
        assert len(axes) == 4
        boxes = [ax.get_position() for ax in axes]
        assert len({round(b.x0, 3) for b in boxes}) == 2 == len({round(b.y0, 3) for b in boxes})
        assert [ax.get_title() for ax in axes] == list(METRICS)
        assert len(fig.legends) == 1 and all(ax.get_legend() is None for ax in axes)
        labels = [t.get_text() for t in fig.legends[0].get_texts()]
        assert labels == [*sorted(NAMES), "target"]
        for ax in axes:
            targets = [ln for ln in ax.get_lines() if ln.get_label() == "target"]
            assert len(targets) == 1 and list(targets[0].get_ydata()) == [33.0, 33.0]
        pairs = {(ln.get_color(), ln.get_linestyle()) for ln in axes[0].get_lines()
                 if ln.get_label() != "target"}
        assert len(pairs) == len(NAMES)  # every run told apart, colour and dash together
    finally:
        plt.close(fig)


def test_forty_runs_before_a_style_repeats() -> None:
    styles = line_styles([f"run{i}" for i in range(41)])
    pairs = [(s["color"], s["linestyle"]) for s in styles.values()]
    assert len(set(pairs[:40])) == 40 and pairs[40] == pairs[0]
    assert line_styles(["fedavg", "fedrc"])["fedrc"]["linewidth"] > 2


def test_gaussian_legends_sit_below_their_panels() -> None:
    stats = {"edges": [{"id": "a", "vehicles": [
        {"id": f"v{i}", "n": 10, "mean": 100 + 5 * i, "var": 30, "weight": 0.25,
         "proportion": 0.25} for i in range(4)], "edge": {"n": 40, "mean": 107, "var": 8}}],
        "cloud": {"n": 40, "mean": 107, "var": 8, "edges": [
            {"id": "a", "n": 40, "mean": 107, "var": 8, "weight": 1.0, "proportion": 1.0}]}}
    fig = gaussians_figure(stats)
    try:
        fig.canvas.draw()
        for ax in fig.axes:
            legend = ax.get_legend().get_window_extent()
            assert legend.y1 < ax.get_window_extent().y0  # wholly below the plotting area
    finally:
        plt.close(fig)


def test_absent_classes_are_marked() -> None:
    fig = confusion_figure([[50, 3, 0], [0, 0, 0], [4, 1, 30]], ["sky", "pole", "road"], "t")
    try:
        labels = [t.get_text() for t in fig.axes[0].get_yticklabels()]
        assert labels == ["sky", "pole (absent)", "road"]
        hatched = [p for p in fig.axes[0].patches if p.get_hatch()]
        assert len(hatched) == 1 and hatched[0].get_y() == 0.5  # row 1, pole
    finally:
        plt.close(fig)
