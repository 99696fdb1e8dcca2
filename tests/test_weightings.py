"""The weightings beyond the paper's (formats/strategies.md, "Weightings"), by value against
numpy re-implementations of their equations, and through both tiers of a real round."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fedrc_edge.errors import UsageError
from fedrc_edge.formats.checkpoint import read_header
from fedrc_edge.maths.stats import Gaussian
from fedrc_edge.maths.weights import child_weights
from fedrc_edge.strategies import make_strategy, strategy_from_json
from fedrc_edge.strategies.weightings import WEIGHTINGS, weighting

gaussians = st.lists(st.tuples(st.integers(1, 10_000), st.floats(0.0, 255.0),
                               st.floats(0.5, 4000.0)), min_size=1, max_size=8)


def _cw(children: list[tuple[int, float, float]]):  # type: ignore[no-untyped-def]
    return child_weights([Gaussian(n, m, v) for n, m, v in children])


def _floor_by_bisection(f: np.ndarray, p: np.ndarray, phi: float) -> np.ndarray:
    """max(phi p_k, c f_k) with the c that makes the weights sum to 1 (the sum grows with
    c): the floor's solution, found another way than the water-filling."""
    lo, hi = 0.0, 1.0
    while np.maximum(phi * p, hi * f).sum() < 1.0:
        hi *= 2
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if np.maximum(phi * p, mid * f).sum() < 1.0 else (lo, mid)
    return np.maximum(phi * p, hi * f)


@settings(max_examples=200, deadline=None)
@given(gaussians, st.floats(0.0, 1.0))
def test_tempered_is_the_geometric_mix(children: list[tuple[int, float, float]],
                                       gamma: float) -> None:
    cw = _cw(children)
    got = np.array(weighting("tempered", {"gamma": gamma}).weights(cw, 1))
    f, p = np.array(cw.fedrc), np.array(cw.proportion)
    want = f ** gamma * p ** (1 - gamma)
    np.testing.assert_allclose(got, want / want.sum(), rtol=1e-12, atol=1e-15)
    assert weighting("tempered", {"gamma": 1.0}).weights(cw, 1) == cw.fedrc  # bit for bit
    assert weighting("tempered", {"gamma": 0.0}).weights(cw, 1) == cw.proportion


@settings(max_examples=100, deadline=None)
@given(gaussians, st.integers(1, 30), st.integers(1, 40))
def test_the_schedule_moves_from_fedrc_to_the_proportions(
        children: list[tuple[int, float, float]], k: int, rnd: int) -> None:
    cw = _cw(children)
    got = weighting("schedule", {"schedule_rounds": k}).weights(cw, rnd)
    lam = min(1.0, (rnd - 1) / k)
    np.testing.assert_allclose(got, (1 - lam) * np.array(cw.fedrc)
                               + lam * np.array(cw.proportion), rtol=1e-12, atol=1e-15)
    if rnd == 1:
        assert got == cw.fedrc
    if rnd > k:
        assert got == cw.proportion
    assert abs(sum(got) - 1.0) < 1e-12


def test_the_floor_by_hand() -> None:
    """proportions 1/4, 1/4, 1/2 and FedRC 0.9, 0.08, 0.02 with phi 1/2: the floors are
    1/8, 1/8, 1/4; the second and third are below theirs and hold them; the first takes the
    5/8 left."""
    class CW:
        fedrc = [0.9, 0.08, 0.02]
        proportion = [0.25, 0.25, 0.5]

    got = weighting("floor", {"floor": 0.5}).weights(CW(), 1)  # type: ignore[arg-type]
    assert got == [0.625, 0.125, 0.25]


@settings(max_examples=200, deadline=None)
@given(gaussians, st.floats(0.0, 1.0))
def test_the_floor_against_bisection(children: list[tuple[int, float, float]],
                                     phi: float) -> None:
    cw = _cw(children)
    got = np.array(weighting("floor", {"floor": phi}).weights(cw, 1))
    f, p = np.array(cw.fedrc), np.array(cw.proportion)
    np.testing.assert_allclose(got, _floor_by_bisection(f, p, phi), rtol=1e-9, atol=1e-12)
    assert (got >= phi * p - 1e-15).all() and abs(got.sum() - 1.0) < 1e-12


def test_a_weighting_is_part_of_the_strategy_record() -> None:
    s = make_strategy("fedavg", "tempered", {"gamma": 0.25})
    assert s.to_json() == {"name": "fedavg", "weighting": "tempered", "gamma": 0.25}
    assert s.label() == "fedavg+tempered(gamma=0.25)"
    again = strategy_from_json(s.to_json())
    assert again.to_json() == s.to_json() and again.weighter.values == {"gamma": 0.25}
    assert make_strategy("feddyn", "fedrc").label() == "feddyn+fedrc"  # as before
    assert make_strategy("fedrc").to_json() == {"name": "fedrc", "weighting": "fedrc"}
    with pytest.raises(UsageError, match="weighting fedrc takes no parameter gamma"):
        make_strategy("fedavg", "fedrc", {"gamma": 0.5})
    with pytest.raises(UsageError, match="outside"):
        make_strategy("fedavg", "tempered", {"gamma": 1.5})
    with pytest.raises(UsageError, match="unknown weighting 'fair'"):
        make_strategy("fedavg", "fair")
    assert list(WEIGHTINGS) == ["fedrc", "proportion", "uniform", "tempered", "schedule",
                                "floor"]
    from fedrc_edge.strategies import ALGORITHMS
    from fedrc_edge.strategies.weightings import WEIGHTING_PARAMS

    # one record holds both kinds of parameter: no name may be an algorithm's and a weighting's
    assert not WEIGHTING_PARAMS & {p.name for cls in ALGORITHMS.values() for p in cls.params}


def test_both_tiers_weigh_by_the_floor(tmp_path: Path, example_logs: Path) -> None:
    """A round with ``--weighting floor --param floor=0.9``: each edge's vehicles and the
    cloud's edges carry the floor of their own FedRC weights and proportions."""
    from fedrc_edge.cli import main

    g0, out = tmp_path / "g0.fedrc", tmp_path / "g1.fedrc"
    assert main(["init", "--out", str(g0), "--model", "deeplabv3plus-tiny", "--label-space",
                 "camvid11", "--input-size", "32x48", "--strategy", "fedavg", "--weighting",
                 "floor", "--param", "floor=0.9"]) == 0
    edges = []
    for city in ("city-a", "city-b"):
        e = tmp_path / f"{city}.fedrc"
        assert main(["ingest", str(example_logs / city), "--base", str(g0), "--edge-id", city,
                     "--out", str(e), "--local-steps", "1", "--batch-size", "2",
                     "--seed", "0"]) == 0
        edges.append(e)
    assert main(["merge", *map(str, edges), "--base", str(g0), "--out", str(out)]) == 0
    for path in [*edges, out]:
        h = read_header(path)
        assert h.strategy.to_json()["floor"] == 0.9
        f = np.array([c.fedrc_weight if c.fedrc_weight is not None else np.nan
                      for c in h.children])
        if np.isnan(f).any():  # the cloud records FedRC's weight through the distances
            d = np.array([c.distance for c in h.children])
            f = (1 / d) / (1 / d).sum()
        p = np.array([c.proportion for c in h.children])
        np.testing.assert_allclose([c.weight for c in h.children],
                                   _floor_by_bisection(f, p, 0.9), rtol=1e-9)


def test_users_find_the_weightings(capsys: pytest.CaptureFixture[str]) -> None:
    """`fedrc strategies --json` lists them; an experiment entry takes one with its
    parameter, checked against the schema and labelled with it."""
    import json

    from fedrc_edge.cli import main
    from fedrc_edge.experiments.records import ExperimentFile
    from fedrc_edge.experiments.simulation import experiment_schema
    from fedrc_edge.files.config_files import validate

    assert main(["strategies", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    rows = {w["name"]: w for w in doc["weightings"]}
    assert list(rows) == list(WEIGHTINGS)
    assert rows["tempered"]["params"] == [{"name": "gamma", "default": 0.5, "range": "[0, 1]",
                                           "help": "1: FedRC's weights; 0: the proportions"}]
    assert all(w["summary"] and w["reference"] for w in rows.values())
    exp = {"logs": "l", "out": "o", "strategy": [
        {"name": "fedavg", "weighting": "tempered", "gamma": 0.3},
        {"name": "feddyn", "weighting": "schedule", "schedule_rounds": 5}]}
    validate(exp, experiment_schema(), "exp.toml")
    labels = [r.label for r in ExperimentFile.from_json(exp).runs()]
    assert labels == ["fedavg+tempered(gamma=0.3)", "feddyn+schedule(schedule_rounds=5)"]
