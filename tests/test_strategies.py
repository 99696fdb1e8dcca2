"""Each baseline behaves as its paper says, shown on small problems where it shows.

Clients are quadratics f_k(w) = 1/2 sum_i a_ki (w_i - b_ki)^2 trained by the product's own
client code (``local_update``) and aggregated by its own server code (``Aggregate``), one
tier, full participation, plain SGD (the setting those papers analyse).
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from fedrc_edge.stats import Gaussian
from fedrc_edge.strategies import (
    SPECS,
    Aggregate,
    Strategy,
    make_strategy,
    scaffold_control,
    server_update,
)
from fedrc_edge.training import ClientTerms, TrainConfig, local_update, task_loss
from fedrc_edge.weights import child_weights

CPU = torch.device("cpu")


class Quadratic(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.zeros(dim, dtype=torch.float64))

    def loss(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return 0.5 * (a * (self.w - b) ** 2).sum()


def federate(strategy: Strategy, a: list[torch.Tensor], b: list[torch.Tensor],
             taus: list[int], rounds: int, lr: float, weights: list[float] | None = None
             ) -> torch.Tensor:
    k = len(a)
    p = weights or [1.0 / k] * k
    w = torch.zeros_like(a[0])
    node: dict[str, torch.Tensor] = {}
    g = [torch.zeros_like(w) for _ in range(k)]
    c_k = [torch.zeros_like(w) for _ in range(k)]
    c = torch.zeros_like(w)
    model = Quadratic(w.numel())
    for _ in range(rounds):
        agg = Aggregate(strategy)
        dc = torch.zeros_like(w)
        for i in range(k):
            with torch.no_grad():
                model.w.copy_(w)
            cfg = TrainConfig((1, 1), lr=lr, weight_decay=0.0, local_steps=taus[i],
                              optimizer="sgd")
            terms = ClientTerms(start={"w": w}, g={"w": g[i]}, c={"w": c}, c_k={"w": c_k[i]})
            res = local_update(model, [lambda i=i: model.loss(a[i], b[i])] * taus[i], cfg,
                               strategy, terms, CPU)
            agg.add(res.state["w"], p[i], res.steps, w)
            if res.new_g:
                g[i] = res.new_g["w"].double()
            if res.new_c_k:
                dc += res.new_c_k["w"].double() - c_k[i]
                c_k[i] = res.new_c_k["w"].double()
        w, node = agg.finish("w", w, node)
        if strategy.name == "scaffold":
            c = scaffold_control(c, dc, k).double()
    return w


def optimum(a: list[torch.Tensor], b: list[torch.Tensor], p: list[float]) -> torch.Tensor:
    num = sum(pi * ai * bi for pi, ai, bi in zip(p, a, b, strict=True))
    den = sum(pi * ai for pi, ai in zip(p, a, strict=True))
    return num / den  # type: ignore[operator]


A = [torch.tensor([1.0, 0.5], dtype=torch.float64), torch.tensor([4.0, 2.0], dtype=torch.float64)]
B = [torch.tensor([1.0, -2.0], dtype=torch.float64), torch.tensor([-1.0, 3.0], dtype=torch.float64)]
W_STAR = optimum(A, B, [0.5, 0.5])


def test_fedprox_large_mu_stays_near_start() -> None:
    far = []
    for mu in (0.0, 100.0):
        model = Quadratic(2)
        cfg = TrainConfig((1, 1), lr=0.005, weight_decay=0.0, local_steps=50, optimizer="sgd")
        res = local_update(model, [lambda m=model: m.loss(A[0], B[0])] * 50, cfg,
                           make_strategy("fedprox", params={"mu": mu}),
                           ClientTerms(start={"w": torch.zeros(2, dtype=torch.float64)}), CPU)
        far.append(float(res.state["w"].norm()))
    assert far[1] < 0.05 * far[0]


def test_fedavgm_with_beta_zero_is_fedavg() -> None:
    torch.manual_seed(0)
    kids = [torch.randn(5, 3) for _ in range(3)]
    start = torch.randn(5, 3)
    avg, _ = server_update(make_strategy("fedavg"), "w", kids, [0.2, 0.3, 0.5], start)
    m0, state = server_update(make_strategy("fedavgm", params={"beta": 0.0}), "w", kids,
                              [0.2, 0.3, 0.5], start)
    assert torch.allclose(avg, m0, atol=1e-7, rtol=0)
    m9, state9 = server_update(make_strategy("fedavgm", params={"beta": 0.9}), "w", kids,
                               [0.2, 0.3, 0.5], start, state={"v": torch.ones(5, 3)})
    assert torch.allclose(state9["v"], 0.9 + (start - avg), atol=1e-6)
    assert torch.allclose(m9, start - state9["v"], atol=1e-6)


def test_fednova_removes_the_objective_inconsistency_of_unequal_steps() -> None:
    """FedAvg's fixed point with unequal local steps is biased whatever the step size;
    FedNova's residual bias is O(lr * tau) and vanishes as the step size shrinks."""
    taus = [1, 10]
    err_avg, err_nova = [], []
    for lr, rounds in ((0.004, 400), (0.002, 800)):
        avg = federate(make_strategy("fedavg"), A, B, taus, rounds, lr)
        nova = federate(make_strategy("fednova"), A, B, taus, rounds, lr)
        err_avg.append(float((avg - W_STAR).norm()))
        err_nova.append(float((nova - W_STAR).norm()))
    assert min(err_avg) > 0.5  # biased towards the 10-step client
    assert err_nova[1] < 0.1 * err_avg[1]
    assert err_nova[1] < 0.6 * err_nova[0]


def test_scaffold_reaches_the_optimum_under_client_drift() -> None:
    taus, lr = [20, 20], 0.1
    avg = federate(make_strategy("fedavg"), A, B, taus, 300, lr)
    scaf = federate(make_strategy("scaffold"), A, B, taus, 300, lr)
    assert float((avg - W_STAR).norm()) > 0.2  # drift: many local steps on unlike clients
    assert float((scaf - W_STAR).norm()) < 1e-6


def test_feddyn_fixed_point_is_the_global_optimum() -> None:
    taus, lr = [60, 60], 0.15
    avg = federate(make_strategy("fedavg"), A, B, taus, 30, lr)
    dyn = federate(make_strategy("feddyn", params={"alpha": 1.0}), A, B, taus, 50, lr)
    assert float((avg - W_STAR).norm()) > 0.2
    assert float((dyn - W_STAR).norm()) < 1e-4


def test_fedir_loss_weights_each_pixel_by_its_class_ratio() -> None:
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 4, 4)
    y = torch.randint(0, 3, (2, 4, 4))
    y[0, 0, 0] = 255
    w = torch.tensor([0.5, 2.0, 1.0])
    ce = torch.nn.functional.cross_entropy(logits, y, ignore_index=255, reduction="none")
    valid = y != 255
    manual = (ce * w[torch.where(valid, y, 0)] * valid).sum() / valid.sum()
    assert torch.allclose(task_loss(logits, y, w), manual)
    assert torch.allclose(task_loss(logits, y, torch.ones(3)), task_loss(logits, y, None))


def test_fedrc_on_identical_children_is_uniform_averaging() -> None:
    g = Gaussian(12, 101.0, 333.0)
    cw = child_weights([g, g, g, g])
    torch.manual_seed(1)
    kids = [torch.randn(4, 4) for _ in range(4)]
    rc, _ = server_update(make_strategy("fedrc"), "w", kids, cw.fedrc)
    uni, _ = server_update(make_strategy("fedavg", "uniform"), "w", kids, cw.uniform)
    assert torch.equal(rc, uni)


def test_every_strategy_is_listed_with_paper_defaults() -> None:
    assert sorted(SPECS) == sorted(["fedavg", "fedrc", "fedprox", "feddyn", "fedavgm", "fedir",
                                    "fednova", "scaffold"])
    assert SPECS["fedprox"].params == {"mu": 0.005}
    assert SPECS["feddyn"].params == {"alpha": 0.005}
    assert SPECS["fedavgm"].params == {"beta": 0.9}
    assert SPECS["fedrc"].weighting == "fedrc"
    assert all(s.weighting == "proportion" for n, s in SPECS.items() if n != "fedrc")
    assert make_strategy("fedavg", "fedrc").weighting == "fedrc"  # FedRC weights, any algorithm


@pytest.mark.parametrize("name, params", [("fedavg", {"mu": 1.0}), ("fedavgm", {"beta": 1.0}),
                                          ("feddyn", {"alpha": 0.0})])
def test_bad_parameters_are_refused(name: str, params: dict[str, float]) -> None:
    from fedrc_edge.errors import UsageError

    with pytest.raises(UsageError):
        make_strategy(name, params=params)  # type: ignore[arg-type]
