"""The federated algorithms of the paper's Table 2, at both tiers (vehicle->edge, edge->cloud).

A strategy is a name, its parameters, a default weighting, and two halves:
- the client side (what a vehicle's local training adds), used by ``training``;
- the server side, here as a pure function over one tensor of every child, so that edges and
  the cloud can stream a checkpoint tensor by tensor (see formats/strategies.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from .errors import FedrcError, UsageError
from .weights import WEIGHTINGS


@dataclass(frozen=True)
class StrategySpec:
    name: str
    summary: str
    weighting: str  # default weighting (the paper's setting)
    params: dict[str, float] = field(default_factory=dict)
    vehicle_state: tuple[str, ...] = ()  # per-vehicle state tensors kept in --state-dir
    node_state: tuple[str, ...] = ()  # per-node (edge, cloud) server state tensors


SPECS: dict[str, StrategySpec] = {
    s.name: s
    for s in (
        StrategySpec("fedavg", "FedAvg: average of the children by dataset size", "proportion"),
        StrategySpec("fedrc", "FedRC: average with Bhattacharyya-distance weights", "fedrc"),
        StrategySpec("fedprox", "FedProx: local loss + (mu/2)|w - w_start|^2", "proportion",
                     {"mu": 0.005}),
        StrategySpec("feddyn", "FedDyn: dynamic regulariser, server correction h",
                     "proportion", {"alpha": 0.005}, vehicle_state=("g",), node_state=("h",)),
        StrategySpec("fedavgm", "FedAvgM: server momentum beta on the averaged update",
                     "proportion", {"beta": 0.9}, node_state=("v",)),
        StrategySpec("fedir", "FedIR: per-pixel class weights p_parent(y)/p_local(y)",
                     "proportion"),
        StrategySpec("fednova", "FedNova: updates normalised by local optimizer steps",
                     "proportion"),
        StrategySpec("scaffold", "SCAFFOLD: control variates correct client drift",
                     "proportion", vehicle_state=("c",), node_state=("c",)),
    )
}


@dataclass(frozen=True)
class Strategy:
    """A chosen strategy with its parameter values and weighting."""

    name: str
    weighting: str
    params: dict[str, float]

    @property
    def spec(self) -> StrategySpec:
        return SPECS[self.name]

    def to_json(self) -> dict[str, object]:
        return {"name": self.name, "weighting": self.weighting, **self.params}

    @staticmethod
    def from_json(obj: dict[str, object]) -> Strategy:
        name = str(obj.get("name"))
        spec = strategy_spec(name)
        params = {}
        for key, default in spec.params.items():
            value = obj.get(key, default)
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise FedrcError(f"strategy parameter {key} must be a number")
            params[key] = float(value)
        weighting = str(obj.get("weighting", spec.weighting))
        return make_strategy(name, weighting, params)


def strategy_spec(name: str) -> StrategySpec:
    spec = SPECS.get(name)
    if spec is None:
        raise FedrcError(f"unknown strategy {name!r}; choose one of {', '.join(SPECS)}")
    return spec


def make_strategy(
    name: str, weighting: str | None = None, params: dict[str, float | None] | None = None
) -> Strategy:
    spec = strategy_spec(name)
    given = {k: v for k, v in (params or {}).items() if v is not None}
    extra = sorted(set(given) - set(spec.params))
    if extra:
        raise UsageError(f"strategy {name} takes no parameter {', '.join(extra)}")
    values = {k: float(given.get(k, d)) for k, d in spec.params.items()}
    for k, v in values.items():
        if not v >= 0 or v != v or v == float("inf"):
            raise UsageError(f"strategy parameter {k} must be a finite number >= 0")
    if name == "fedavgm" and values["beta"] >= 1:
        raise UsageError("fedavgm needs beta < 1")
    if name == "feddyn" and values["alpha"] <= 0:
        raise UsageError("feddyn needs alpha > 0")
    w = weighting or spec.weighting
    if w not in WEIGHTINGS:
        raise UsageError(f"unknown weighting {w!r}; choose one of {', '.join(WEIGHTINGS)}")
    return Strategy(name, w, values)


BUFFER_SUFFIXES = ("running_mean", "running_var", "num_batches_tracked")


def is_buffer(name: str) -> bool:
    """BatchNorm statistics: averaged (floats) or maxed (counters), never given momentum."""
    return name.rsplit(".", 1)[-1] in BUFFER_SUFFIXES


def weighted_average(children: Sequence[torch.Tensor], weights: Sequence[float]) -> torch.Tensor:
    """Sum p_k w_k in float64. Integer tensors take the element-wise maximum instead."""
    first = children[0]
    if not first.is_floating_point():
        out = first.clone()
        for c in children[1:]:
            out = torch.maximum(out, c)
        return out
    acc = torch.zeros(first.shape, dtype=torch.float64)
    for c, p in zip(children, weights, strict=True):
        acc.add_(c.to(torch.float64), alpha=p)
    return acc


@dataclass
class ServerInput:
    """One tensor's worth of a node's aggregation."""

    name: str
    children: list[torch.Tensor]
    weights: list[float]
    start: torch.Tensor | None = None  # the model the children started from
    steps: list[int] | None = None  # optimizer steps per child (FedNova)
    state: dict[str, torch.Tensor] = field(default_factory=dict)  # this node's state


def server_update(
    strategy: Strategy, inp: ServerInput
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Aggregate one tensor; returns it (in its stored dtype) and the node's new state."""
    first = inp.children[0]
    avg = weighted_average(inp.children, inp.weights)
    if not first.is_floating_point() or is_buffer(inp.name) or strategy.name in (
        "fedavg", "fedrc", "fedprox", "fedir", "scaffold"
    ):
        # SCAFFOLD with global step size 1: w_start + sum p_k (w_k - w_start) = sum p_k w_k.
        return avg.to(first.dtype), {}
    if inp.start is None:
        raise FedrcError(f"{strategy.name} needs the model the children started from")
    start = inp.start.to(torch.float64)
    p = strategy.params
    if strategy.name == "fedavgm":
        v = inp.state.get("v", torch.zeros_like(start)).to(torch.float64)
        v = p["beta"] * v + (start - avg)
        return (start - v).to(first.dtype), {"v": v.to(torch.float32)}
    if strategy.name == "fednova":
        if inp.steps is None or any(t <= 0 for t in inp.steps):
            raise FedrcError("fednova needs each child's optimizer steps (> 0)")
        tau_eff = sum(w * t for w, t in zip(inp.weights, inp.steps, strict=True))
        d = torch.zeros_like(start)
        for c, w, t in zip(inp.children, inp.weights, inp.steps, strict=True):
            d.add_(start - c.to(torch.float64), alpha=w / t)
        return (start - tau_eff * d).to(first.dtype), {}
    if strategy.name == "feddyn":
        alpha = p["alpha"]
        h = inp.state.get("h", torch.zeros_like(start)).to(torch.float64)
        h = h - alpha * (avg - start)
        return (avg - h / alpha).to(first.dtype), {"h": h.to(torch.float32)}
    raise FedrcError(f"no server update for strategy {strategy.name!r}")
