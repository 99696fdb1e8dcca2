"""experiments/table3.py's reading of the table, by hand: ranks with ties, Spearman's rho
(the textbook 1 - 6 sum d^2 / (n (n^2 - 1)) where there are no ties), rounds to target held
three rounds within the horizon, and the censored median."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "table3", Path(__file__).parents[1] / "experiments" / "table3.py")
assert _spec is not None and _spec.loader is not None
table3 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(table3)


def test_ranks_share_ties() -> None:
    assert table3.ranks({"a": 3.0, "b": 5.0, "c": 3.0, "d": 1.0}) == {
        "b": 1, "a": 2.5, "c": 2.5, "d": 4}


def test_spearman_by_the_textbook_formula() -> None:
    a = {"w": 1.0, "x": 2.0, "y": 3.0, "z": 4.0}
    b = {"w": 1.0, "x": 3.0, "y": 2.0, "z": 4.0}  # two ranks swapped: sum d^2 = 2
    assert table3.spearman(a, b) == pytest.approx(1 - 6 * 2 / (4 * 15))
    assert table3.spearman(a, a) == pytest.approx(1.0)
    assert table3.spearman(a, {k: -v for k, v in a.items()}) == pytest.approx(-1.0)


def test_rounds_to_target_holds_three_rounds_within_the_horizon() -> None:
    curve = {1: 5.0, 2: 9.0, 3: 8.0, 4: 9.5, 5: 9.1, 6: 9.9, 7: 2.0}
    assert table3.rounds_to(curve, 9.0, 7) == 4  # round 2 is followed by 8.0
    assert table3.rounds_to(curve, 9.0, 5) is None  # 4, 5, 6 does not fit in 5 rounds
    assert table3.rounds_to(curve, 9.0, 6) == 4


def test_the_censored_median_counts_censored_runs_as_longest() -> None:
    assert table3.censored_median([7, None, 5]) == 7
    assert table3.censored_median([None, None, 5]) is None
    assert table3.censored_median([9, 4]) == 4  # the lower median of two
