"""Each algorithm's rules checked against independent expectations.

- Flower's own code (`flwr.server.strategy`: `aggregate`, `FedAvgM`, `FedAdam`) for the
  server rules it has;
- numpy re-implementations written from the papers (FedNova Eq. 6 of Wang et al., FedDyn
  Algorithm 1 of Acar et al., SCAFFOLD Algorithm 1 of Karimireddy et al., FedAdam Algorithm 2
  of Reddi et al.), checked by value through the real `merge` on real checkpoint files;
- small problems where the papers' claims show (client drift, objective inconsistency,
  momentum at one tier vs both), through the product's own client and server code.
"""

from __future__ import annotations

import importlib
import math
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from fedrc_edge.cloud.cloud_round import MergeOptions, merge
from fedrc_edge.edge.training import TrainConfig, local_update
from fedrc_edge.errors import FedrcError, UsageError
from fedrc_edge.files.atomic import sha256_file
from fedrc_edge.formats.checkpoint import load_all, write_checkpoint
from fedrc_edge.models import build_model
from fedrc_edge.strategies import (
    ALGORITHMS,
    Child,
    ClientContext,
    Strategy,
    make_strategy,
    state_name,
)
from fedrc_edge.strategies.node import NodeAggregation

from .helpers import header


@pytest.fixture
def flower() -> types.SimpleNamespace:
    """Flower's own strategy code, for the three tests that use it as their oracle (the
    rest of this file runs without Flower)."""
    pytest.importorskip("flwr", reason="Flower is a test dependency (scripts/setup.sh --test)")
    from flwr.common import Code, FitRes, Status, ndarrays_to_parameters, parameters_to_ndarrays
    from flwr.server.strategy import FedAdam, FedAvgM
    from flwr.server.strategy.aggregate import aggregate

    def fit(arrays: list[np.ndarray], n: int) -> tuple[None, object]:
        return None, FitRes(Status(Code.OK, ""), ndarrays_to_parameters(arrays), n, {})

    return types.SimpleNamespace(FedAdam=FedAdam, FedAvgM=FedAvgM, aggregate=aggregate,
                                 fit=fit, to_params=ndarrays_to_parameters,
                                 to_arrays=parameters_to_ndarrays)

CPU = torch.device("cpu")
RNG = np.random.default_rng(7)


# -- one tensor through a node's aggregator ------------------------------------------------
def _aggregate(strategy: Strategy, tier: str, kids: list[np.ndarray], weights: list[float],
               start: np.ndarray, state: dict[str, np.ndarray] | None = None,
               steps: list[float] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    agg = strategy.aggregator(tier)  # type: ignore[arg-type]
    for i, (k, w) in enumerate(zip(kids, weights, strict=True)):
        agg.add(torch.from_numpy(k), Child(w, steps[i] if steps else 1.0))
    fin = agg.finish(torch.from_numpy(start),
                     {k: torch.from_numpy(v) for k, v in (state or {}).items()}, {})
    return fin.model.numpy(), {k: v.double().numpy() for k, v in fin.state.items()}



def test_weighted_mean_is_flowers_aggregate(flower: types.SimpleNamespace) -> None:
    kids = [RNG.normal(size=(4, 3)) for _ in range(3)]
    n = [10, 30, 5]
    ours, _ = _aggregate(make_strategy("fedavg"), "cloud", kids,
                         [k / sum(n) for k in n], kids[0])
    theirs = flower.aggregate([([k], m) for k, m in zip(kids, n, strict=True)])[0]
    np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-14)


def test_fedavgm_is_flowers_fedavgm_over_rounds(flower: types.SimpleNamespace) -> None:
    w = RNG.normal(size=(5,))
    theirs = flower.FedAvgM(initial_parameters=flower.to_params([w.copy()]),
                            server_learning_rate=0.7, server_momentum=0.9,
                            min_fit_clients=1, min_available_clients=1)
    ours = make_strategy("fedavgm", params={"beta": 0.9, "server_lr": 0.7})
    state: dict[str, np.ndarray] = {}
    n = [3, 5]
    for rnd in (1, 2, 3):
        kids = [w + RNG.normal(scale=0.1, size=w.shape) for _ in n]
        got, _ = theirs.aggregate_fit(
            rnd, [flower.fit([k], m) for k, m in zip(kids, n, strict=True)], [])
        assert got is not None
        expect = flower.to_arrays(got)[0]
        w_new, state = _aggregate(ours, "cloud", kids, [m / sum(n) for m in n], w, state)
        np.testing.assert_allclose(w_new, expect, rtol=1e-6, atol=1e-6)  # v kept as float32
        w = expect


def test_fedadam_is_flowers_fedadam_over_rounds(flower: types.SimpleNamespace) -> None:
    """Flower scales eta by Adam's bias correction for round t; Reddi et al.'s Algorithm 2
    (ours) has none, so each round here runs ours with Flower's corrected eta."""
    w = RNG.normal(size=(6,))
    eta, b1, b2, tau = 0.05, 0.9, 0.99, 1e-3
    theirs = flower.FedAdam(initial_parameters=flower.to_params([w.copy()]), eta=eta,
                            beta_1=b1, beta_2=b2, tau=tau, min_fit_clients=1,
                            min_available_clients=1)
    state: dict[str, np.ndarray] = {}
    n = [4, 4, 2]
    for rnd in (1, 2, 3, 4):
        kids = [w + RNG.normal(scale=0.05, size=w.shape) for _ in n]
        got, _ = theirs.aggregate_fit(
            rnd, [flower.fit([k], m) for k, m in zip(kids, n, strict=True)], [])
        assert got is not None
        expect = flower.to_arrays(got)[0]
        eta_t = eta * math.sqrt(1 - b2 ** (rnd + 1)) / (1 - b1 ** (rnd + 1))
        ours = make_strategy("fedadam", params={"server_lr": eta_t, "beta_1": b1,
                                                "beta_2": b2, "tau": tau})
        w_new, state = _aggregate(ours, "cloud", kids, [m / sum(n) for m in n], w, state)
        np.testing.assert_allclose(w_new, expect, rtol=1e-5, atol=1e-7)
        w = expect


def test_server_rules_act_only_at_their_tiers() -> None:
    kids = [RNG.normal(size=(3,)) for _ in range(2)]
    start = RNG.normal(size=(3,))
    mean = 0.5 * kids[0] + 0.5 * kids[1]
    for name in ("fedavgm", "fedadam"):
        s = make_strategy(name)
        assert s.tiers == "cloud" and s.node_state("edge") == () and s.node_state("cloud")
        at_edge, _ = _aggregate(s, "edge", kids, [0.5, 0.5], start)
        np.testing.assert_allclose(at_edge, mean)  # a plain mean where it does not act
        both = make_strategy(name, tiers="both")
        assert both.node_state("edge") == both.node_state("cloud") != ()
        with pytest.raises(UsageError, match="acts at tiers"):
            make_strategy(name, tiers="vehicle")
    with pytest.raises(UsageError, match="acts at tiers"):
        make_strategy("feddyn", tiers="cloud")  # the cloud has no client half


def test_parameters_are_declared_with_ranges() -> None:
    with pytest.raises(UsageError, match="outside"):
        make_strategy("fedavgm", params={"beta": 1.0})
    with pytest.raises(UsageError, match="outside"):
        make_strategy("feddyn", params={"alpha": 0.0})
    with pytest.raises(UsageError, match="takes no parameter mu"):
        make_strategy("fedavg", params={"mu": 0.1})
    with pytest.raises(UsageError, match="one of gradients, option-ii"):
        make_strategy("scaffold", params={"control": "option-iii"})
    for cls in ALGORITHMS.values():
        s = cls()
        assert s.to_json()["name"] == cls.name
        assert make_strategy(cls.name, s.weighting, {k: v for k, v in s.values.items()},
                             s.tiers).to_json() == s.to_json()


# -- by value through merge, on checkpoint files --------------------------------------------
PARAM = "classifier.weight"  # (11, 64, 1, 1), 704 elements
BIG = "backbone.layer4.1.conv2.weight"  # (128, 128, 3, 3): 147,456 elements


def _random_model(seed: int, dtype: torch.dtype = torch.float32) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, t in build_model("deeplabv3plus-tiny", 11).state_dict().items():
        if t.is_floating_point():
            v = torch.rand(t.shape, generator=g, dtype=torch.float64)
            out[k] = (v if k.endswith("running_var") else v - 0.5).to(
                dtype if k == PARAM else torch.float32)
        else:
            out[k] = torch.full(t.shape, seed, dtype=t.dtype)
    return out


def _params(tensors: dict[str, torch.Tensor]) -> list[str]:
    return [k for k, t in tensors.items() if t.is_floating_point()
            and k.rsplit(".", 1)[-1] not in ("running_mean", "running_var")]


def _federation(tmp_path: Path, strategy: dict[str, Any], cloud_state: tuple[str, ...],
                upward: tuple[str, ...], steps: list[float] | None = None,
                dtype: torch.dtype = torch.float32
                ) -> tuple[Path, list[Path], dict[str, Any]]:
    """A base global checkpoint and two edges (n 30 and 10: proportions 3/4, 1/4; Gaussians
    (30, 100, 20) and (10, 80, 20)) with random models and state; returns them and the
    arrays to compute expectations from. The weighting is the strategy entry's."""
    weighting = str(strategy.get("weighting", "proportion"))
    base_t = _random_model(0, dtype)
    names = _params(base_t)
    g = torch.Generator().manual_seed(9)
    for key in cloud_state:
        for k in names:
            base_t[state_name(key, k)] = torch.rand(base_t[k].shape, generator=g) * 0.01
    bh = header(kind="global", ident="cloud", strategy=strategy["name"], weighting=weighting)
    bh.update(round=0, base=None, stats=None, children=[], strategy=strategy)
    base = tmp_path / "g0.fedrc"
    write_checkpoint(base, bh, base_t, force=False)
    edges, arrays = [], {"base": base_t, "edges": []}
    for i, (n, mean) in enumerate(((30, 100.0), (10, 80.0))):
        t = _random_model(i + 1, dtype)
        for key in upward:
            for k in names:
                t[state_name(key, k)] = torch.rand(t[k].shape, generator=g) - 0.5
        h = header(ident=f"e{i}", n=n, mean=mean, var=20.0, strategy=strategy["name"],
                   weighting=weighting, base_sha=sha256_file(base))
        h["strategy"] = strategy
        h["round"] = 1
        h["base"]["round"] = 0
        if steps:
            h["steps"] = steps[i]
        path = tmp_path / f"e{i}.fedrc"
        write_checkpoint(path, h, t, force=False)
        edges.append(path)
        arrays["edges"].append(t)
    return base, edges, arrays


P = (0.75, 0.25)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.double().numpy()


def _merged(tmp_path: Path, base: Path, edges: list[Path]) -> dict[str, torch.Tensor]:
    out = tmp_path / "g1.fedrc"
    merge(edges, out, MergeOptions(base_path=base, force=True))
    return load_all(out)[1]


def test_fednova_at_the_cloud_by_value(tmp_path: Path) -> None:
    base, edges, a = _federation(tmp_path, {"name": "fednova", "weighting": "proportion",
                                            "tiers": "both"}, (), (), steps=[12.0, 3.0])
    got = _merged(tmp_path, base, edges)
    for k in (PARAM, BIG):
        w0 = _np(a["base"][k])
        tau = (12.0, 3.0)
        d = sum(p * (w0 - _np(e[k])) / t for p, e, t in zip(P, a["edges"], tau, strict=True))
        expect = w0 - (P[0] * tau[0] + P[1] * tau[1]) * d  # Wang et al. 2020, Eq. (6)
        np.testing.assert_allclose(_np(got[k]), expect, rtol=1e-5, atol=1e-6)


def test_scaffold_at_the_cloud_by_value(tmp_path: Path) -> None:
    base, edges, a = _federation(tmp_path, {"name": "scaffold", "weighting": "proportion",
                                            "control": "gradients"}, ("c",), ("dc",))
    got = _merged(tmp_path, base, edges)
    for k in (PARAM, BIG):
        mean = sum(p * _np(e[k]) for p, e in zip(P, a["edges"], strict=True))
        c = _np(a["base"][state_name("c", k)]) + sum(
            p * _np(e[state_name("dc", k)]) for p, e in zip(P, a["edges"], strict=True))
        np.testing.assert_allclose(_np(got[k]), mean, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(_np(got[state_name("c", k)]), c, rtol=1e-6, atol=1e-7)
    assert not any(k.startswith("__fedrc__.dc.") for k in got)  # consumed, not copied


@pytest.mark.parametrize("tiers", ["edge", "both"])
def test_feddyn_at_the_cloud_by_value(tmp_path: Path, tiers: str) -> None:
    alpha = 0.01
    strat = {"name": "feddyn", "weighting": "proportion", "tiers": tiers, "alpha": alpha,
             "max_grad_norm": 10.0}
    key = "hbar" if tiers == "edge" else "h"
    base, edges, a = _federation(tmp_path, strat, (key,), ("h",))
    got = _merged(tmp_path, base, edges)
    for k in (PARAM, BIG):
        w = [_np(e[k]) for e in a["edges"]]
        h = [_np(e[state_name("h", k)]) for e in a["edges"]]
        if tiers == "edge":  # the client averages and the edges' h, averaged
            model = P[0] * w[0] + P[1] * w[1]
            state = P[0] * h[0] + P[1] * h[1]
        else:  # Acar et al. Alg. 1's server over the edges' server models w_e - h_e/alpha
            theta = P[0] * (w[0] - h[0] / alpha) + P[1] * (w[1] - h[1] / alpha)
            state = _np(a["base"][state_name("h", k)]) - alpha * (theta - _np(a["base"][k]))
            model = theta - state / alpha
        np.testing.assert_allclose(_np(got[k]), model, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(_np(got[state_name(key, k)]), state, rtol=1e-5, atol=1e-6)


def _adam_expect(a: dict[str, Any], k: str, eta: float, b1: float, b2: float, tau: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w0 = _np(a["base"][k])
    delta = sum(p * _np(e[k]) for p, e in zip(P, a["edges"], strict=True)) - w0
    m = b1 * _np(a["base"][state_name("m", k)]) + (1 - b1) * delta
    v = b2 * _np(a["base"][state_name("v", k)]) + (1 - b2) * delta ** 2
    return w0 + eta * m / (np.sqrt(v) + tau), m, v  # Reddi et al. 2021, Algorithm 2


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_fedadam_at_the_cloud_by_value_in_pieces(tmp_path: Path, dtype: torch.dtype,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Pieces of 1000 elements (every tensor over 1000 split, PARAM's 704 not), and PARAM
    stored as F64 or BF16 beside float32 state."""
    strat = {"name": "fedadam", "weighting": "proportion", "tiers": "cloud",
             "server_lr": 0.01, "beta_1": 0.9, "beta_2": 0.99, "tau": 1e-3}
    base, edges, a = _federation(tmp_path, strat, ("m", "v"), (), dtype=dtype)
    whole = _merged(tmp_path, base, edges)
    monkeypatch.setattr(importlib.import_module("fedrc_edge.cloud.cloud_round"), "CHUNK", 1000)
    got = _merged(tmp_path, base, edges)
    assert got[PARAM].dtype == dtype
    for k in (PARAM, BIG):
        model, m, v = _adam_expect(a, k, 0.01, 0.9, 0.99, 1e-3)
        tol = 1e-2 if (k == PARAM and dtype == torch.bfloat16) else 1e-5
        np.testing.assert_allclose(_np(got[k]), model, rtol=tol, atol=tol)
        np.testing.assert_allclose(_np(got[state_name("m", k)]), m, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(_np(got[state_name("v", k)]), v, rtol=1e-5, atol=1e-9)
    assert all(torch.equal(whole[k], got[k]) for k in whole)  # pieces change nothing


def test_merge_refuses_edges_without_the_state_they_must_carry(tmp_path: Path) -> None:
    base, edges, _ = _federation(tmp_path, {"name": "scaffold", "weighting": "proportion",
                                            "control": "gradients"}, ("c",), ())
    with pytest.raises(FedrcError, match="missing state tensor '__fedrc__.dc."):
        merge(edges, tmp_path / "g1.fedrc", MergeOptions(base_path=base))


# -- the papers' claims on small problems, through the product's own code ----------------
class Quadratic(nn.Module):
    """f_k(w) = 1/2 sum_i a_ki (w_i - b_ki)^2."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.zeros(dim, dtype=torch.float64))

    def loss(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return 0.5 * (a * (self.w - b) ** 2).sum()


A = [torch.tensor([1.0, 0.5], dtype=torch.float64), torch.tensor([4.0, 2.0], dtype=torch.float64)]
B = [torch.tensor([1.0, -2.0], dtype=torch.float64), torch.tensor([-1.0, 3.0], dtype=torch.float64)]
# the optimum of sum_k f_k by hand: w_i = sum a_ki b_ki / sum a_ki
W_STAR = torch.tensor([(1.0 * 1 + 4.0 * -1) / 5.0, (0.5 * -2 + 2.0 * 3) / 2.5],
                      dtype=torch.float64)


def _train(strategy: Strategy, model: Quadratic, i: int, start: torch.Tensor,
           vstate: dict[str, dict[str, torch.Tensor]], down: dict[str, torch.Tensor],
           tau: int, lr: float, optimizer: str) -> tuple[Any, Child]:
    with torch.no_grad():
        model.w.copy_(start)
    cfg = TrainConfig((1, 1), lr=lr, weight_decay=0.0, local_steps=tau, optimizer=optimizer)
    ctx = ClientContext({"w": start}, vstate, {k: {"w": t} for k, t in down.items()}, [1], [1],
                        None, lr)
    res = local_update(model, [lambda: model.loss(A[i], B[i])] * tau, cfg, strategy.client(ctx))
    return res, Child(0.5, res.steps, {key: t["w"] for key, t in res.client.up.items()})


def federate(strategy: Strategy, taus: list[int], rounds: int, lr: float,
             optimizer: str = "sgd", tiers: int = 1) -> torch.Tensor:
    """Two clients under one server (``tiers = 1``: the server whose children are the
    clients), or each client alone under its own edge below a cloud (``tiers = 2``), with
    full participation and equal weights. Returns the model the clients would start from."""
    model = Quadratic(2)
    zero = torch.zeros(2, dtype=torch.float64)
    vstate = [{key: {"w": zero} for key in strategy.vehicle_state} for _ in A]
    if tiers == 1:
        tier = "edge" if strategy.acts_at("edge") and not strategy.acts_at("cloud") else "cloud"
        start, state = zero, {}
        for _ in range(rounds):
            agg = strategy.aggregator(tier)  # type: ignore[arg-type]
            for i in range(len(A)):
                res, child = _train(strategy, model, i, start, vstate[i],
                                    {k: state.get(k, zero) for k in strategy.node_state(
                                        "cloud")}, taus[i], lr, optimizer)
                vstate[i] = res.client.state or vstate[i]
                agg.add(res.state["w"], child)
            fin = agg.finish(start, state, {})
            state = {k: v.double() for k, v in fin.state.items()} or state
            start = fin.model if fin.next_start is None else fin.next_start
        return start
    w = zero
    edge_state: list[dict[str, torch.Tensor]] = [{} for _ in A]
    cloud_state = {key: zero for key in strategy.node_state("cloud")}
    for _ in range(rounds):
        down = {key: {"w": t} for key, t in cloud_state.items()}
        start = strategy.start_model({"w": w}, down)["w"]
        cloud = strategy.aggregator("cloud")
        for i in range(len(A)):
            res, child = _train(strategy, model, i, start, vstate[i], cloud_state, taus[i], lr,
                                optimizer)
            vstate[i] = res.client.state or vstate[i]
            edge = strategy.aggregator("edge")  # an edge with this one vehicle
            edge.add(res.state["w"], Child(1.0, child.steps, child.up))
            fin = edge.finish(start, edge_state[i], {})
            edge_state[i] = fin.state or edge_state[i]
            cloud.add(fin.model, Child(0.5, res.steps, fin.up))
        fin = cloud.finish(w, cloud_state, {})
        cloud_state = {k: v.double() for k, v in fin.state.items()} or cloud_state
        w = fin.model
    return strategy.start_model({"w": w}, {k: {"w": t} for k, t in cloud_state.items()})["w"]


def test_scaffold_reaches_the_optimum_under_client_drift() -> None:
    taus = [20, 20]
    avg = federate(make_strategy("fedavg"), taus, 300, 0.1)
    for control in ("option-ii", "gradients"):
        scaf = federate(make_strategy("scaffold", params={"control": control}), taus, 300,
                        0.1)
        assert float((avg - W_STAR).norm()) > 0.2  # drift: many local steps, unlike clients
        assert float((scaf - W_STAR).norm()) < 0.05, control


def test_fednova_removes_the_objective_inconsistency_of_unequal_steps() -> None:
    """FedAvg's fixed point with unequal local steps is biased whatever the step size;
    FedNova's residual bias is O(lr * tau) and vanishes as the step size shrinks."""
    taus = [1, 10]
    err_avg, err_nova = [], []
    for lr, rounds in ((0.004, 400), (0.002, 800)):
        err_avg.append(float((federate(make_strategy("fedavg"), taus, rounds, lr)
                              - W_STAR).norm()))
        err_nova.append(float((federate(make_strategy("fednova"), taus, rounds, lr)
                               - W_STAR).norm()))
    assert min(err_avg) > 0.5
    assert err_nova[1] < 0.1 * err_avg[1]
    assert err_nova[1] < 0.6 * err_nova[0]


@pytest.mark.parametrize("tiers", [1, 2])
def test_feddyn_fixed_point_is_the_global_optimum(tiers: int) -> None:
    """At one tier, and with each client under its own edge below a cloud that averages
    (the default ``tiers = "edge"``): the server model reaches sum_k f_k's optimum."""
    taus = [60, 60]
    avg = federate(make_strategy("fedavg"), taus, 30, 0.15)
    dyn = federate(make_strategy("feddyn", params={"alpha": 1.0, "max_grad_norm": 0.0}),
                   taus, 60, 0.15, tiers=tiers)
    assert float((avg - W_STAR).norm()) > 0.2
    assert float((dyn - W_STAR).norm()) < 1e-3


def test_momentum_at_one_tier_is_stable_at_both_it_compounds() -> None:
    """FedAvgM(0.9) with each client under its own edge: at the cloud only it ends where
    FedAvg does; at both tiers the edge's momentum is compounded by the cloud's."""
    taus = [5, 5]
    avg = federate(make_strategy("fedavg"), taus, 200, 0.05, tiers=2)
    one = federate(make_strategy("fedavgm"), taus, 200, 0.05, tiers=2)
    both = federate(make_strategy("fedavgm", tiers="both"), taus, 200, 0.05, tiers=2)
    assert float((one - avg).norm()) < 1e-3
    assert not bool(torch.isfinite(both).all()) or float((both - avg).norm()) > 1.0


def test_fedprox_large_mu_stays_near_start() -> None:
    far = []
    for mu in (0.0, 100.0):
        model = Quadratic(2)
        cfg = TrainConfig((1, 1), lr=0.005, weight_decay=0.0, local_steps=50, optimizer="sgd")
        ctx = ClientContext({"w": torch.zeros(2, dtype=torch.float64)}, {}, {}, [1], [1],
                            None, 0.005)
        res = local_update(model, [lambda m=model: m.loss(A[0], B[0])] * 50, cfg,
                           make_strategy("fedprox", params={"mu": mu}).client(ctx))
        far.append(float(res.state["w"].norm()))
    assert far[1] < 0.05 * far[0]


def test_scaffold_gradient_control_is_the_mean_raw_gradient() -> None:
    """With Adam, c_k+ is the mean of the minibatch gradients (by hand for a quadratic:
    a * (w - b) at each iterate), not option II's (w_start - w_k)/(K lr)."""
    model = Quadratic(2)
    zero = torch.zeros(2, dtype=torch.float64)
    ctx = ClientContext({"w": zero}, {"c": {"w": zero}}, {"c": {"w": zero}}, [1], [1], None,
                        0.01)
    hooks = make_strategy("scaffold").client(ctx)
    seen = []

    def loss() -> torch.Tensor:
        seen.append(A[0] * (model.w.detach().clone() - B[0]))
        return model.loss(A[0], B[0])

    cfg = TrainConfig((1, 1), lr=0.01, weight_decay=0.0, local_steps=4, optimizer="adam")
    res = local_update(model, [loss] * 4, cfg, hooks)
    expect = sum(seen) / 4  # type: ignore[operator]
    assert torch.allclose(res.client.state["c"]["w"].double(), expect, atol=1e-6)
    assert torch.allclose(res.client.up["dc"]["w"].double(), expect, atol=1e-6)


def _feddyn_two_tiers(tau2: int, rounds: int, alpha: float = 1.0) -> torch.Tensor:
    """FedDyn at two tiers through the product's classes (client hooks, one
    NodeAggregation a tier, start_model), 2 edges x 2 quadratic vehicles
    f(w) = 1/2 sum_i a_i (w_i - b_i)^2 with unequal weights, each local problem solved
    exactly: argmin f - <g, w> + alpha/2 |w - s|^2 = (a b + g + alpha s) / (a + alpha).
    Returns the model the next round's vehicles would start from."""
    strategy = make_strategy("feddyn", params={"alpha": alpha, "max_grad_norm": 0.0})
    a = [[torch.tensor([1.0, 0.5]), torch.tensor([4.0, 2.0])],
         [torch.tensor([2.0, 3.0]), torch.tensor([0.5, 1.0])]]
    b = [[torch.tensor([1.0, -2.0]), torch.tensor([-1.0, 3.0])],
         [torch.tensor([2.0, 0.5]), torch.tensor([-3.0, 1.0])]]
    p_edge, p_veh = [0.7, 0.3], [[0.2, 0.8], [0.6, 0.4]]
    zero = torch.zeros(2, dtype=torch.float64)
    w, hbar = zero, zero
    g = [[zero, zero], [zero, zero]]
    h_edge: list[dict[str, torch.Tensor]] = [{}, {}]
    for _ in range(rounds):
        cloud = NodeAggregation(strategy, "cloud", "w", True)
        start = strategy.start_model({"w": w}, {"hbar": {"w": hbar}})["w"]
        for e in range(2):
            s, state, carried = start, h_edge[e], {}
            for _ in range(tau2):
                node = NodeAggregation(strategy, "edge", "w", True, {"hbar": hbar})
                for v in range(2):
                    ctx = ClientContext({"w": s}, {"g": {"w": g[e][v]}}, {}, [1], [1], None,
                                        0.1)
                    hooks = strategy.client(ctx)
                    solved = (a[e][v].double() * b[e][v].double() + g[e][v] + alpha * s) / (
                        a[e][v].double() + alpha)
                    g[e][v] = hooks.finish({"w": solved}, 1).state["g"]["w"].double()
                    node.add(solved, p_veh[e][v], 1.0)
                fin = node.finish(s, state, carried)
                state = {k: t.double() for k, t in fin.state.items()}
                carried = fin.up
                s = fin.model if fin.next_start is None else fin.next_start
            h_edge[e] = state
            cloud.add(fin.model, p_edge[e], 1.0, {"h": fin.up["h"]})
        done = cloud.finish(w, {"hbar": hbar}, {})
        w, hbar = done.model, done.state["hbar"].double()
    return strategy.start_model({"w": w}, {"hbar": {"w": hbar}})["w"]


@pytest.mark.parametrize("tau2", [1, 2, 4])
def test_feddyn_reaches_the_optimum_at_every_tau2(tau2: int) -> None:
    """The weighted optimum sum_e p_e sum_k p_k f_k, in closed form (w_i = sum P a b / sum
    P a per coordinate, P = p_e p_k): reached whatever the number of edge rounds (before the
    intermediate rounds restarted from avg - h_e/alpha: 0.28 away at tau_2 = 2)."""
    P = [0.7 * 0.2, 0.7 * 0.8, 0.3 * 0.6, 0.3 * 0.4]
    a = [[1.0, 0.5], [4.0, 2.0], [2.0, 3.0], [0.5, 1.0]]
    b = [[1.0, -2.0], [-1.0, 3.0], [2.0, 0.5], [-3.0, 1.0]]
    star = torch.tensor([sum(P[k] * a[k][i] * b[k][i] for k in range(4))
                         / sum(P[k] * a[k][i] for k in range(4)) for i in range(2)],
                        dtype=torch.float64)
    got = _feddyn_two_tiers(tau2, 400 if tau2 <= 2 else 1500)
    # the floor: h and g are kept in float32 between rounds, as in the files
    assert float((got - star).norm()) < 1e-5, (tau2, float((got - star).norm()))
