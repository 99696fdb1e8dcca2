"""Rounds-to-target that cannot flatter: hand-computed horizons, holds and censoring."""

from __future__ import annotations

from fedrc_edge.maths.convergence import Reached, held_round, plateau_round, reached, reduction


def test_plateau_is_under_0_2_points_a_round_over_5_rounds() -> None:
    curve = {1: 10.0, 2: 20.0, 3: 25.0, 4: 28.0, 5: 29.0, 6: 29.5, 7: 30.0, 8: 30.3,
             9: 30.9, 10: 30.95, 11: 31.0}
    # r=9: 30.9 - 28.0 = 2.9 >= 1; r=10: 30.95 - 29.0 = 1.95; r=11: 31.0 - 29.5 = 1.5 ...
    assert plateau_round(curve) is None
    curve[12] = 30.9  # 30.9 - 30.0 = 0.9 < 5 * 0.2
    assert plateau_round(curve) == 12


def test_one_lucky_round_does_not_reach_the_target() -> None:
    series = {1: 50.0, 2: 96.0, 3: 80.0, 4: 95.0, 5: 95.5, 6: 97.0, 7: 99.0}
    assert held_round(series, 95.0, horizon=7) == 4  # 2 is lucky, 4-5-6 hold
    assert held_round(series, 95.0, horizon=5) is None  # 4 needs rounds 5 and 6 in range
    assert held_round({1: 99.0, 3: 99.0, 4: 99.0}, 95.0, horizon=4) is None  # gap at 2


def test_kaplan_meier_median_with_censoring_at_the_horizon() -> None:
    assert Reached({0: 5, 1: 8, 2: None}, 12).median() == 8  # 2 of 3 by round 8
    assert Reached({0: 5, 1: None, 2: None}, 12).median() is None  # 1 of 3: "> 12"
    assert Reached({0: 3, 1: 9, 2: None, 3: None}, 12).median() == 9  # half by 9
    r = Reached({0: 5, 1: None, 2: None}, 12)
    assert r.censored == 2 and r.text(r.median()) == "> 12"
    assert r.to_json()["observed_range"] == [5, 5]


def test_reduction_only_between_observed_medians() -> None:
    avg = Reached({0: 10, 1: 12, 2: 10}, 20)
    assert reduction(avg, Reached({0: 6, 1: 5, 2: 7}, 20)) == (10 - 6) / 10
    assert reduction(avg, Reached({0: 6, 1: None, 2: None}, 20)) is None
    c = {0: {1: 1.0, 2: 2.0, 3: 3.0, 4: 3.0}, 1: {1: 3.0, 2: 3.0, 3: 3.0, 4: 3.0}}
    assert reached(c, 2.5, horizon=4).by_seed == {0: None, 1: 1}  # 0: 3, 4 is only 2 rounds
