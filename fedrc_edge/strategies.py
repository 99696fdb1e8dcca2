"""The federated algorithms of the paper's Table 2, at both tiers (vehicle->edge, edge->cloud).

A strategy is a name, its parameters, a default weighting, and two halves:
- the client side (what a vehicle's local training adds), used by ``training``;
- the server side, here as a pure function over one tensor of every child, so that edges and
  the cloud can stream a checkpoint tensor by tensor (see formats/strategies.md).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from .errors import FedrcError, UsageError
from .weights import WEIGHTINGS

if TYPE_CHECKING:
    import torch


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
    name: str, weighting: str | None = None, params: Mapping[str, float | None] | None = None
) -> Strategy:
    """A strategy by name (see `fedrc strategies`), with its default weighting and
    parameters unless given; parameters it does not take are refused."""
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


class Aggregate:
    """Running sums for one tensor over a node's children, fed one child at a time.

    Holds sum p_k w_k (float64), and for FedNova sum p_k (w_start - w_k)/tau_k and
    sum p_k tau_k; integer tensors keep an element-wise maximum.
    """

    def __init__(self, strategy: Strategy) -> None:
        self.strategy = strategy
        self.avg: torch.Tensor | None = None
        self.nova: torch.Tensor | None = None
        self.tau_eff = 0.0
        self.dtype: torch.dtype | None = None
        self._wide: torch.Tensor | None = None

    def add(self, child: torch.Tensor, weight: float, steps: float = 0,
            start: torch.Tensor | None = None) -> None:
        import torch

        if self.dtype is None:
            self.dtype = child.dtype
        if not child.is_floating_point():
            self.avg = child.clone() if self.avg is None else torch.maximum(self.avg, child)
            return
        # float64 accumulators; the child is widened into a reused buffer first, which is
        # several times faster than a mixed-dtype in-place add
        if self.avg is None:
            self.avg = torch.empty(child.shape, dtype=torch.float64).copy_(child).mul_(weight)
        else:
            if self._wide is None:
                self._wide = torch.empty_like(self.avg)
            self.avg.add_(self._wide.copy_(child), alpha=weight)
        if self.strategy.name == "fednova":
            if steps <= 0:
                raise FedrcError("fednova needs each child's optimizer steps (> 0)")
            if start is None:
                raise FedrcError("fednova needs the model the children started from")
            if self.nova is None:
                self.nova = torch.zeros(child.shape, dtype=torch.float64)
            self.nova.add_(start, alpha=weight / steps).add_(child, alpha=-weight / steps)
            self.tau_eff += weight * steps

    def finish(
        self, name: str, start: torch.Tensor | None, state: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The node's new tensor (stored dtype) and its new state for this tensor."""
        import torch

        if self.avg is None or self.dtype is None:
            raise FedrcError(f"no child delivered tensor {name!r}")
        avg, dtype, name_ = self.avg, self.dtype, self.strategy.name
        if not avg.is_floating_point() or is_buffer(name) or name_ in PLAIN_SERVER:
            # SCAFFOLD with global step size 1: w_start + sum p_k (w_k - w_start) = avg.
            return avg.to(dtype), {}
        if start is None:
            raise FedrcError(f"{name_} needs the model the children started from")
        w0 = start.to(torch.float64)
        p = self.strategy.params
        if name_ == "fedavgm":
            v = state.get("v", torch.zeros_like(w0)).to(torch.float64)
            v = p["beta"] * v + (w0 - avg)
            return (w0 - v).to(dtype), {"v": v.to(torch.float32)}
        if name_ == "fednova":
            assert self.nova is not None
            return (w0 - self.tau_eff * self.nova).to(dtype), {}
        if name_ == "feddyn":
            alpha = p["alpha"]
            h = state.get("h", torch.zeros_like(w0)).to(torch.float64)
            h = h - alpha * (avg - w0)
            return (avg - h / alpha).to(dtype), {"h": h.to(torch.float32)}
        raise FedrcError(f"no server update for strategy {name_!r}")


PLAIN_SERVER = ("fedavg", "fedrc", "fedprox", "fedir", "scaffold")


def server_update(
    strategy: Strategy,
    name: str,
    children: Sequence[torch.Tensor],
    weights: Sequence[float],
    start: torch.Tensor | None = None,
    steps: Sequence[float] | None = None,
    state: dict[str, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Aggregate one tensor of every child at once (see ``Aggregate``)."""
    agg = Aggregate(strategy)
    for i, (c, w) in enumerate(zip(children, weights, strict=True)):
        agg.add(c, w, steps[i] if steps else 0, start)
    return agg.finish(name, start, state or {})


def scaffold_control(c: torch.Tensor, delta_sum: torch.Tensor, clients: int) -> torch.Tensor:
    """SCAFFOLD's server control variate: c + (|S|/N) mean(c_k+ - c_k) with every client
    taking part (|S| = N), i.e. c + sum(c_k+ - c_k) / N."""
    import torch

    if clients <= 0:
        raise FedrcError("scaffold needs at least one client")
    return (c.to(torch.float64) + delta_sum.to(torch.float64) / clients).to(torch.float32)
