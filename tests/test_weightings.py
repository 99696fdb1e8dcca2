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
                                "floor", "qffl"]
    from fedrc_edge.strategies import ALGORITHMS
    from fedrc_edge.strategies.weightings import WEIGHTING_PARAMS

    # one record holds both kinds of parameter: no name may be an algorithm's and a weighting's
    assert not WEIGHTING_PARAMS & {p.name for cls in ALGORITHMS.values() for p in cls.params}


def _two_edges(tmp_path: Path, example_logs: Path, weighting: list[str]) -> list[Path]:
    """g0.fedrc with FedAvg's rule and ``weighting`` (no bound: the weighting's own
    weights), and the two example cities ingested from it."""
    from fedrc_edge.cli import main

    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--out", str(g0), "--model", "deeplabv3plus-tiny", "--label-space",
                 "camvid11", "--input-size", "32x48", "--strategy", "fedavg", "--weighting",
                 *weighting, "--max-weight", "1"]) == 0
    edges = []
    for city in ("city-a", "city-b"):
        e = tmp_path / f"{city}.fedrc"
        assert main(["ingest", str(example_logs / city), "--base", str(g0), "--edge-id", city,
                     "--out", str(e), "--local-steps", "1", "--batch-size", "2",
                     "--seed", "0"]) == 0
        edges.append(e)
    return edges


def test_both_tiers_weigh_by_the_floor(tmp_path: Path, example_logs: Path) -> None:
    """A round with ``--weighting floor --param floor=0.9``: each edge's vehicles and the
    cloud's edges carry the floor of their own FedRC weights and proportions."""
    from fedrc_edge.cli import main

    g0, out = tmp_path / "g0.fedrc", tmp_path / "g1.fedrc"
    edges = _two_edges(tmp_path, example_logs, ["floor", "--param", "floor=0.9"])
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


@settings(max_examples=200, deadline=None)
@given(gaussians, st.floats(0.0, 6.0), st.data())
def test_qffl_tilts_the_proportions_by_the_start_losses(
        children: list[tuple[int, float, float]], q: float, data: st.DataObject) -> None:
    """q-FFL (Li et al. 2020): the gradient of sum_k p_k F_k^(q+1) / (q+1) is
    sum_k p_k F_k^q grad F_k, so the children's updates are averaged with p_k F_k^q."""
    import dataclasses

    losses = data.draw(st.lists(st.floats(0.01, 10.0), min_size=len(children),
                                max_size=len(children)))
    cw = dataclasses.replace(_cw(children), losses=losses)
    got = weighting("qffl", {"q": q}).weights(cw, 1)
    n = np.array([c[0] for c in children], dtype=np.float64)
    want = n / n.sum() * np.array(losses) ** q
    np.testing.assert_allclose(got, want / want.sum(), rtol=1e-12)
    assert weighting("qffl", {"q": 0.0}).weights(cw, 1) == cw.proportion
    with pytest.raises(Exception, match="start_loss"):
        weighting("qffl").weights(_cw(children), 1)


def test_the_start_loss_is_the_pixel_mean_cross_entropy() -> None:
    """The loss a vehicle reports for q-FFL: cross-entropy of the model it received, in eval
    mode, over every labelled pixel of its frames, computed here in one batch by torch."""
    import torch
    import torch.nn.functional as F

    from fedrc_edge.edge.frames import Sample, to_tensors
    from fedrc_edge.edge.training import start_loss
    from fedrc_edge.models import build_model

    rng = np.random.default_rng(3)
    samples = [Sample(rng.integers(0, 256, (16, 24, 3), dtype=np.uint8),
                      rng.choice([0, 1, 2, 255], (16, 24)).astype(np.uint8)) for _ in range(11)]

    class Frames:
        def epoch(self, rng: np.random.Generator) -> list[Sample]:
            return [samples[i] for i in rng.permutation(len(samples))]

    torch.manual_seed(0)
    model = build_model("deeplabv3plus-tiny", 11)
    got = start_loss(model, Frames(), None, torch.device("cpu"), batch_size=4)  # type: ignore[arg-type]
    model.eval()
    x, y = to_tensors(samples)
    with torch.no_grad():
        per_pixel = F.cross_entropy(model(x), y, ignore_index=255, reduction="sum")
    assert got == pytest.approx(float(per_pixel) / int((y != 255).sum()), rel=1e-5)


def test_both_tiers_weigh_by_qffl(tmp_path: Path, example_logs: Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    """``--weighting qffl --param q=2``: each vehicle reports its start loss, its edge
    weighs by p_k F_k^2 and reports the frame-weighted loss, the cloud weighs the edges by
    theirs; an edge without one is refused at merge."""
    import json

    from fedrc_edge.cli import main
    from fedrc_edge.formats.checkpoint import write_checkpoint

    g0, out = tmp_path / "g0.fedrc", tmp_path / "g1.fedrc"
    edges = _two_edges(tmp_path, example_logs, ["qffl", "--param", "q=2"])
    for e in edges:
        h = read_header(e)
        p = np.array([c.proportion for c in h.children])
        f = np.array([c.start_loss for c in h.children], dtype=np.float64)
        assert (f > 0).all()
        np.testing.assert_allclose([c.weight for c in h.children], p * f**2 / (p * f**2).sum(),
                                   rtol=1e-12)
        assert h.start_loss == pytest.approx(float((p * f).sum()), rel=1e-12)
    assert main(["merge", *map(str, edges), "--base", str(g0), "--out", str(out)]) == 0
    h = read_header(out)
    p = np.array([c.proportion for c in h.children])
    f = np.array([read_header(e).start_loss for e in edges], dtype=np.float64)
    np.testing.assert_allclose([c.weight for c in h.children], p * f**2 / (p * f**2).sum(),
                               rtol=1e-12)
    assert [c.start_loss for c in h.children] == list(f)
    # an edge that leaves its start loss out cannot be weighed: refused, one line
    doc = read_header(edges[1]).to_json()
    del doc["start_loss"]
    import safetensors.torch

    write_checkpoint(edges[1], doc, safetensors.torch.load_file(str(edges[1])), force=True)
    capsys.readouterr()
    assert main(["merge", *map(str, edges), "--base", str(g0), "--out",
                 str(tmp_path / "g1b.fedrc")]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "start_loss" in err[0], json.dumps(err)
