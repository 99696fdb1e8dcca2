"""Gaussian statistics (DESIGN §2, paper Eqs. 6-9): exactness and pooling algebra."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fedrc_edge.errors import FedrcError
from fedrc_edge.maths import stats
from fedrc_edge.maths.stats import Gaussian, image_moments, image_sums, pool, vehicle_gaussian


def _naive(img: np.ndarray) -> tuple[float, float]:
    x = img.astype(np.float64).reshape(-1)
    mu = x.mean()
    return float(mu), float(((x - mu) ** 2).sum() / (x.size - 1))


def test_sums_are_exact_integers() -> None:
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    s = image_sums(img)
    flat = [int(v) for v in img.reshape(-1)]
    assert s.count == len(flat)
    assert s.s1 == sum(flat)
    assert s.s2 == sum(v * v for v in flat)


def test_histogram_path_equals_fast_path(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (64, 80, 3), dtype=np.uint8)
    fast = image_sums(img)
    monkeypatch.setattr(stats, "_EXACT_LIMIT", 10)
    assert image_sums(img) == fast


def test_moments_match_two_pass_float64() -> None:
    rng = np.random.default_rng(3)
    for shape in [(10, 10, 3), (480, 360, 3), (7, 3, 3)]:
        img = rng.integers(0, 256, shape, dtype=np.uint8)
        mu, var = image_moments(image_sums(img))
        ref_mu, ref_var = _naive(img)
        assert mu == pytest.approx(ref_mu, rel=1e-12)
        assert var == pytest.approx(ref_var, rel=1e-12)


def test_4k_sized_sums_need_big_integers() -> None:
    # L * S2 overflows int64 for a 4K frame of bright pixels; the result must stay exact.
    big_l, s2 = 3 * 3840 * 2160, 3 * 3840 * 2160 * 255 * 255
    assert big_l * s2 > 2**63
    mu, var = image_moments(stats.ImageSums(big_l, 255 * big_l, s2))
    assert (mu, var) == (255.0, 0.0)


def test_mono_counts_three_times_and_alpha_is_dropped() -> None:
    rng = np.random.default_rng(4)
    mono = rng.integers(0, 256, (20, 30), dtype=np.uint8)
    rgb = np.repeat(mono[:, :, None], 3, axis=2)
    assert image_sums(mono) == image_sums(rgb)
    rgba = np.concatenate([rgb, np.full((20, 30, 1), 7, np.uint8)], axis=2)
    assert image_sums(rgba) == image_sums(rgb)


def test_bad_images_are_errors() -> None:
    with pytest.raises(FedrcError):
        image_sums(np.zeros((4, 4, 3), np.uint16))
    with pytest.raises(FedrcError):
        image_sums(np.zeros((0, 4, 3), np.uint8))
    with pytest.raises(FedrcError):
        image_sums(np.zeros((4, 4, 2), np.uint8))


def test_eq7_vehicle() -> None:
    g = vehicle_gaussian([100.0, 110.0], [40.0, 60.0])
    assert (g.n, g.mean, g.var) == (2, 105.0, 25.0)


def test_validation_rejects_what_would_make_nan_weights() -> None:
    for bad in [Gaussian(0, 1.0, 1.0), Gaussian(1, math.nan, 1.0), Gaussian(1, 1.0, 0.0),
                Gaussian(1, 1.0, -1.0), Gaussian(1, math.inf, 1.0)]:
        with pytest.raises(FedrcError):
            pool([bad])
    with pytest.raises(FedrcError):
        pool([])


moment = st.tuples(st.floats(0, 255), st.floats(0.01, 20000))
datasets = st.lists(st.lists(moment, min_size=1, max_size=8), min_size=1, max_size=6)


@settings(max_examples=200, deadline=None)
@given(datasets)
def test_pooling_is_associative(groups: list[list[tuple[float, float]]]) -> None:
    """Pooling pooled tuples (edge from vehicles) equals pooling all images directly."""
    vehicles = [vehicle_gaussian([m for m, _ in g], [v for _, v in g]) for g in groups]
    edge = pool(vehicles)
    flat = [x for g in groups for x in g]
    direct = vehicle_gaussian([m for m, _ in flat], [v for _, v in flat])
    assert edge.n == direct.n
    assert edge.mean == pytest.approx(direct.mean, rel=1e-12, abs=1e-12)
    assert edge.var == pytest.approx(direct.var, rel=1e-12)
    # and two levels: cloud from edges == cloud from all vehicles
    half = max(1, len(vehicles) // 2)
    parts = [vehicles[:half], vehicles[half:]] if len(vehicles) > 1 else [vehicles]
    cloud = pool([pool(p) for p in parts])
    assert cloud.mean == pytest.approx(edge.mean, rel=1e-12, abs=1e-12)
    assert cloud.var == pytest.approx(edge.var, rel=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 1000), st.floats(0, 255), st.floats(0.01, 1e4)),
                min_size=1, max_size=10), st.randoms())
def test_pooling_is_order_independent(kids: list[tuple[int, float, float]], rnd: object) -> None:
    gs = [Gaussian(n, m, v) for n, m, v in kids]
    shuffled = list(gs)
    rnd.shuffle(shuffled)  # type: ignore[attr-defined]
    a, b = pool(gs), pool(shuffled)
    assert a == b  # fsum is correctly rounded, so order cannot change a single bit
