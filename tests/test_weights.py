"""Bhattacharyya distance (Eq. 14) and FedRC weights (Eq. 15)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fedrc_edge.errors import FedrcError
from fedrc_edge.maths.stats import Gaussian
from fedrc_edge.maths.weights import (
    bhattacharyya,
    child_weights,
    fedrc_weights,
    proportion_weights,
    uniform_weights,
)


def test_bhattacharyya_hand_computed() -> None:
    a, b = Gaussian(1, 0.0, 1.0), Gaussian(1, 2.0, 3.0)
    # 1/4 * 4/4 + 1/2 ln(4 / (2 sqrt 3))
    expected = 0.25 + 0.5 * math.log(4 / (2 * math.sqrt(3)))
    assert bhattacharyya(a, b) == pytest.approx(expected, rel=1e-15)
    assert bhattacharyya(b, a) == pytest.approx(expected, rel=1e-15)
    assert bhattacharyya(a, a) == 0.0


def test_fedrc_weights_hand_computed() -> None:
    w = fedrc_weights([1.0, 2.0, 4.0])
    assert w == pytest.approx([4 / 7, 2 / 7, 1 / 7], rel=1e-15)


def test_zero_distance_children_share_everything() -> None:
    assert fedrc_weights([0.0, 0.5, 1e-13]) == [0.5, 0.0, 0.5]
    assert fedrc_weights([0.0]) == [1.0]


def test_single_child_gets_all_weight() -> None:
    cw = child_weights([Gaussian(10, 100.0, 50.0)])
    assert cw.distances == [0.0]
    assert cw.fedrc == [1.0] and cw.proportion == [1.0] and cw.uniform == [1.0]


def test_identical_children_are_uniform() -> None:
    """By hand: the parent of three (7, 120, 300) is (21, 120, 3 * 49 * 300 / 21**2 = 100),
    so each D_B = 1/2 ln(400 / (2 sqrt(300) sqrt(100))) = 1/2 ln(2 / sqrt 3)."""
    g = Gaussian(7, 120.0, 300.0)
    cw = child_weights([g, g, g])
    assert (cw.parent.n, cw.parent.mean, cw.parent.var) == (21, 120.0, pytest.approx(100.0))
    assert cw.distances == pytest.approx([0.5 * math.log(2 / math.sqrt(3))] * 3, rel=1e-12)
    assert cw.fedrc == pytest.approx([1 / 3] * 3, rel=1e-15)


def test_proportion_and_uniform() -> None:
    assert proportion_weights([1, 3]) == [0.25, 0.75]
    assert uniform_weights(4) == [0.25] * 4
    with pytest.raises(FedrcError):
        proportion_weights([0, 1])
    with pytest.raises(FedrcError):
        uniform_weights(0)


def test_bad_distances_are_errors() -> None:
    for bad in ([math.nan], [math.inf, 1.0], [-1.0], []):
        with pytest.raises(FedrcError):
            fedrc_weights(bad)


def test_extreme_but_finite_inputs() -> None:
    kids = [Gaussian(1, 0.0, 1e-300), Gaussian(10**9, 255.0, 1e300), Gaussian(3, 1e10, 1e-5)]
    cw = child_weights(kids)
    assert all(math.isfinite(w) and w >= 0 for w in cw.fedrc)
    assert math.fsum(cw.fedrc) == pytest.approx(1.0, abs=1e-12)


gaussians = st.builds(Gaussian, st.integers(1, 10**6), st.floats(-1e6, 1e6),
                      st.floats(1e-6, 1e8))


@settings(max_examples=300, deadline=None)
@given(st.lists(gaussians, min_size=1, max_size=12))
def test_weights_always_finite_and_sum_to_one(kids: list[Gaussian]) -> None:
    cw = child_weights(kids)
    for ws in (cw.fedrc, cw.proportion, cw.uniform):
        assert all(math.isfinite(w) and 0 <= w <= 1 for w in ws)
        assert math.fsum(ws) == pytest.approx(1.0, abs=1e-12)
    assert all(d >= 0 for d in cw.distances)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(1e-9, 1e9), min_size=2, max_size=10))
def test_closer_child_never_weighs_less(ds: list[float]) -> None:
    w = fedrc_weights(ds)
    for i in range(len(ds)):
        for j in range(len(ds)):
            if ds[i] < ds[j]:
                assert w[i] >= w[j]
