"""`evaluate --by-folder`: every immediate subfolder of a log folder scored as its own group
(a city, a sequence), each group exactly what evaluating that folder alone gives, and the
worst group per metric found by hand from the groups."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

from fedrc_edge.cli import main

from .helpers import trained_global


def _evaluate(args: list[str]) -> dict:  # type: ignore[type-arg]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["evaluate", *args, "--json"]) == 0
    return json.loads(out.getvalue())  # type: ignore[no-any-return]


def test_groups_are_the_folders_scored_alone(tmp_path: Path, example_logs: Path) -> None:
    g1 = trained_global(tmp_path, example_logs, "32x48", 4)
    test = example_logs / "test"
    doc = _evaluate([str(g1), str(test), "--by-folder"])
    whole = _evaluate([str(g1), str(test)])
    assert {k: doc[k] for k in ("paper", "dataset", "frames")} == {
        k: whole[k] for k in ("paper", "dataset", "frames")}  # the whole set as before
    assert sorted(doc["groups"]) == sorted(p.name for p in test.iterdir() if p.is_dir())
    for name, group in doc["groups"].items():
        alone = _evaluate([str(g1), str(test / name)])
        assert group == {k: alone[k] for k in ("frames", "paper", "dataset")}, name
    assert sum(g["frames"] for g in doc["groups"].values()) == doc["frames"]
    for definition in ("paper", "dataset"):
        for metric in ("mIoU", "mPrecision", "mRecall", "mF1"):
            values = {n: g[definition][metric] for n, g in doc["groups"].items()}
            lowest = min(values, key=lambda n: (values[n], n))
            assert doc["worst"][definition][metric] == {"group": lowest,
                                                        "value": values[lowest]}


def test_the_worst_group_curve_is_the_lowest_group_at_every_round() -> None:
    """Two cities, two rounds: the worst row takes each metric's minimum (by hand)."""
    from fedrc_edge.experiments.records import MetricsRow, Scores
    from fedrc_edge.experiments.report import worst_group_rows

    def row(group: str, rnd: int, miou: float, mf1: float) -> MetricsRow:
        return MetricsRow("fedrc-seed0", "fedrc", 0, rnd, "paper", Scores(
            mIoU=miou, mF1=mf1, mPrecision=1.0, mRecall=2.0, mPrecision_literal=1.0,
            mF1_literal=mf1), group=group)

    rows = [row("", 1, 50.0, 60.0), row("a", 1, 40.0, 70.0), row("b", 1, 45.0, 65.0),
            row("a", 2, 55.0, 72.0), row("b", 2, 48.0, 75.0)]
    worst = {r.round: r for r in worst_group_rows(rows)}
    assert (worst[1].value("mIoU"), worst[1].value("mF1")) == (40.0, 65.0)
    assert (worst[2].value("mIoU"), worst[2].value("mF1")) == (48.0, 72.0)
    assert {r.group for r in worst.values()} == {"worst"}
