"""Server rules composed with FedRC's weights (``weighting = "fedrc"``), by value at both
tiers with unequal weights.

The weights come from the paper's equations written out in numpy (tests/test_merge.py's
``_fedrc_from_the_paper``: Eqs. 9, 14, 15), the rules from their papers (FedDyn: Acar et al.
2021, Algorithm 1; FedAvgM: Hsu et al. 2019 as Flower's FedAvgM; FedAdam: Reddi et al. 2021,
Algorithm 2; SCAFFOLD: Karimireddy et al. 2020, Algorithm 1). A composition is the rule
applied to the FedRC-weighted sums in place of the data-proportion ones: at the cloud through
the real ``merge`` on checkpoint files (the weights computed from the edges' headers), at the
edge through the node aggregation every edge round uses, with the weights the edge chooses
from its vehicles' Gaussians.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fedrc_edge.maths.stats import Gaussian
from fedrc_edge.maths.weights import child_weights
from fedrc_edge.strategies import Child, make_strategy, state_name

from .test_merge import _fedrc_from_the_paper
from .test_strategies import BIG, PARAM, _federation, _merged, _np

# the two edges of _federation: (n, mean, var)
EDGES = [(30, 100.0, 20.0), (10, 80.0, 20.0)]
W, _, _ = _fedrc_from_the_paper(EDGES)


def test_the_fedrc_weights_are_far_from_the_proportions() -> None:
    assert abs(W[0] - 0.894) < 1e-3 and abs(W[1] - 0.106) < 1e-3  # proportions: 0.75, 0.25


def _mean(arrays: list[np.ndarray], weights: list[float]) -> np.ndarray:
    return sum(w * a for w, a in zip(weights, arrays, strict=True))  # type: ignore[return-value]


CLOUD = {  # entry, the base's state, what each edge hands up
    "fedavg": ({}, (), ()),
    "feddyn": ({"alpha": 0.01, "max_grad_norm": 10.0}, ("hbar",), ("h",)),
    "fedavgm": ({"beta": 0.9, "server_lr": 0.7}, ("v",), ()),
    "fedadam": ({"server_lr": 0.01, "beta_1": 0.9, "beta_2": 0.99, "tau": 1e-3}, ("m", "v"), ()),
    "scaffold": ({"control": "gradients"}, ("c",), ("dc",)),
}


def _cloud_expect(name: str, base: dict[str, torch.Tensor], edges: list[dict[str, torch.Tensor]],
                  params: dict[str, object], k: str) -> dict[str, np.ndarray]:
    """The global tensor ``k`` (and its state) from the papers' rules over FedRC weights."""
    w0 = _np(base[k])
    avg = _mean([_np(e[k]) for e in edges], W)
    if name == "fedavg":
        return {k: avg}
    if name == "feddyn":  # tiers = "edge": the cloud averages the models and the edges' h
        return {k: avg, state_name("hbar", k): _mean([_np(e[state_name("h", k)]) for e in edges],
                                                      W)}
    if name == "fedavgm":
        v = float(params["beta"]) * _np(base[state_name("v", k)]) + (w0 - avg)  # type: ignore[arg-type]
        return {k: w0 - float(params["server_lr"]) * v, state_name("v", k): v}  # type: ignore[arg-type]
    if name == "fedadam":
        b1, b2 = float(params["beta_1"]), float(params["beta_2"])  # type: ignore[arg-type]
        delta = avg - w0
        m = b1 * _np(base[state_name("m", k)]) + (1 - b1) * delta
        v = b2 * _np(base[state_name("v", k)]) + (1 - b2) * delta ** 2
        model = w0 + float(params["server_lr"]) * m / (np.sqrt(v) + float(params["tau"]))  # type: ignore[arg-type]
        return {k: model, state_name("m", k): m, state_name("v", k): v}
    assert name == "scaffold"  # c <- c + sum_e W_e dc_e (the weighted form of Alg. 1, line 17)
    return {k: avg, state_name("c", k): _np(base[state_name("c", k)])
            + _mean([_np(e[state_name("dc", k)]) for e in edges], W)}


@pytest.mark.parametrize("name", list(CLOUD))
def test_each_rule_with_fedrc_weights_at_the_cloud(tmp_path: Path, name: str) -> None:
    params, cloud_state, upward = CLOUD[name]
    entry = {"name": name, "weighting": "fedrc", **params}
    base, edges, a = _federation(tmp_path, entry, cloud_state, upward)
    got = _merged(tmp_path, base, edges)
    for k in (PARAM, BIG):
        for key, expect in _cloud_expect(name, a["base"], a["edges"], params, k).items():
            np.testing.assert_allclose(_np(got[key]), expect, rtol=1e-5, atol=1e-6,
                                       err_msg=f"{name}: {key}")
    # and the same rule with its own weighting is a different global: the weighting matters
    (tmp_path / "plain").mkdir()
    pbase, pedges, _ = _federation(tmp_path / "plain", {**entry, "weighting": "proportion"},
                                   cloud_state, upward)
    other = _merged(tmp_path / "plain", pbase, pedges)
    assert not torch.allclose(other[PARAM].double(), got[PARAM].double(), atol=1e-4)


# -- the edge: three vehicles with unequal Gaussians ----------------------------------------
VEHICLES = [(40, 110.0, 30.0), (25, 70.0, 60.0), (10, 95.0, 15.0)]
ALPHA = 0.05


def _edge_expect(name: str, kids: list[np.ndarray], up: list[np.ndarray], start: np.ndarray,
                 h0: np.ndarray, hbar: np.ndarray, wv: list[float]
                 ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray | None]:
    """The edge's model, what it hands up, and where its next edge round starts."""
    avg = _mean(kids, wv)
    if name == "feddyn":  # Acar et al. Alg. 1's server at the edge, below an averaging cloud
        h = h0 - ALPHA * (avg - start)
        return avg, {"h": h}, avg - (hbar + h - h0) / ALPHA
    if name == "scaffold":  # the vehicles' control changes, summed with their weights
        return avg, {"dc": _mean(up, wv)}, None
    return avg, {}, None  # FedAvg, and FedAvgM / FedAdam (their rule acts at the cloud)


@pytest.mark.parametrize("name", ["fedavg", "feddyn", "fedavgm", "fedadam", "scaffold"])
def test_each_rule_with_fedrc_weights_at_the_edge(name: str) -> None:
    strategy = make_strategy(name, "fedrc", {"alpha": ALPHA} if name == "feddyn" else None)
    wv, _, _ = _fedrc_from_the_paper(VEHICLES)
    chosen = strategy.weights(child_weights([Gaussian(*v) for v in VEHICLES]), 1)
    np.testing.assert_allclose(chosen, wv, rtol=1e-12)  # the edge weighs its vehicles by FedRC
    assert max(abs(x - y) for x, y in zip(wv, (40 / 75, 25 / 75, 10 / 75), strict=True)) > 0.05
    rng = np.random.default_rng(3)
    start, h0, hbar = (rng.normal(size=(6,)) for _ in range(3))
    kids = [start + rng.normal(scale=0.3, size=(6,)) for _ in VEHICLES]
    up = [rng.normal(size=(6,)) for _ in VEHICLES]
    agg = strategy.aggregator("edge", {"hbar": torch.from_numpy(hbar)})
    for kid, u, w in zip(kids, up, chosen, strict=True):
        agg.add(torch.from_numpy(kid), Child(w, 1.0, {"dc": torch.from_numpy(u)}))
    state = {"h": torch.from_numpy(h0)} if name == "feddyn" else {}
    fin = agg.finish(torch.from_numpy(start), state, {})
    model, handed, nxt = _edge_expect(name, kids, up, start, h0, hbar, wv)
    np.testing.assert_allclose(fin.model.double().numpy(), model, rtol=1e-12, atol=1e-12)
    for key, expect in handed.items():
        np.testing.assert_allclose(fin.up[key].double().numpy(), expect, rtol=1e-6, atol=1e-6)
    if nxt is not None:
        assert fin.next_start is not None
        np.testing.assert_allclose(fin.next_start.double().numpy(), nxt, rtol=1e-6, atol=1e-6)
