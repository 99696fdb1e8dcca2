"""How a node weighs its children (formats/strategies.md, "Weightings"): one class per
weighting, as the algorithms are, each with its parameters, its source and its equation,
all in float64 from the same distances and sizes (`maths.weights.ChildWeights`). Pure.

- ``proportion``: FedAvg's n_k / n.
- ``fedrc``: the paper's Eq. 15, 1 / D_B(child, parent), normalised.
- ``uniform``: 1 / K.
- ``tempered``: FedRC's weights tempered towards the proportions, the geometric mix
  p_k ∝ fedrc_k^γ · proportion_k^(1-γ); γ = 1 is FedRC's weights, γ = 0 the proportions.
- ``schedule``: FedRC's weights for the first round, moving linearly to the proportions by
  round K + 1: p_k = (1 - λ) fedrc_k + λ proportion_k, λ = min(1, (r - 1) / K).
- ``floor``: FedRC's weights with no child below φ times its proportion weight (the floored
  children hold exactly that; the rest share what is left in FedRC's ratios).
- ``qffl``: q-FFL's loss-tilted weights, p_k ∝ (n_k / n) F_k^q, F_k the loss child k
  reports on its own frames at the start of its round; q = 0 is the proportions.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import ClassVar

from ..errors import FedrcError, UsageError
from ..maths.weights import ChildWeights
from .params import Param


class Weighting(ABC):
    """One weighting with its parameter values. ``weights`` is given the children's
    distances and sizes (one parent's ``ChildWeights``) and the round the node produces."""

    name: ClassVar[str]
    summary: ClassVar[str]
    reference: ClassVar[str]
    params: ClassVar[tuple[Param, ...]] = ()
    # the header fields a child must report for these weights (formats/checkpoint.md §3):
    # the edges' at the cloud; the vehicles' are measured in their training
    edge_fields: ClassVar[tuple[str, ...]] = ()

    def __init__(self, values: Mapping[str, object] | None = None) -> None:
        given = {k: v for k, v in (values or {}).items() if v is not None}
        extra = sorted(set(given) - {p.name for p in self.params})
        if extra:
            raise UsageError(f"weighting {self.name} takes no parameter {', '.join(extra)}")
        self.values: dict[str, float | str] = {
            p.name: p.check(given.get(p.name, p.default), f"weighting {self.name}")
            for p in self.params}

    def num(self, key: str) -> float:
        value = self.values[key]
        assert isinstance(value, float)
        return value

    @abstractmethod
    def weights(self, cw: ChildWeights, rnd: int) -> list[float]:
        """The children's weights, summing to 1, in the children's order."""

    def label(self) -> str:
        """The name, with the parameters that differ from their defaults."""
        diff = [f"{p.name}={self.values[p.name]:g}" for p in self.params
                if self.values[p.name] != p.default]
        return self.name + (f"({', '.join(diff)})" if diff else "")


class Proportion(Weighting):
    name = "proportion"
    summary = "FedAvg's weights: each child's share of the frames, n_k / n"
    reference = "McMahan et al., AISTATS 2017"

    def weights(self, cw: ChildWeights, rnd: int) -> list[float]:
        return list(cw.proportion)


class FedRC(Weighting):
    name = "fedrc"
    summary = "the paper's Eq. 15: 1 / D_B(child, parent), normalised"
    reference = "FedRC, IROS 2024, Eq. 15"

    def weights(self, cw: ChildWeights, rnd: int) -> list[float]:
        return list(cw.fedrc)


class Uniform(Weighting):
    name = "uniform"
    summary = "every child the same weight, 1 / K"
    reference = "(baseline)"

    def weights(self, cw: ChildWeights, rnd: int) -> list[float]:
        return list(cw.uniform)


def _normalised(values: list[float]) -> list[float]:
    total = math.fsum(values)
    return [v / total for v in values]


class Tempered(Weighting):
    name = "tempered"
    summary = ("FedRC's weights tempered towards the proportions: p_k ∝ fedrc_k^gamma "
               "proportion_k^(1-gamma)")
    reference = "FedRC, IROS 2024, Eq. 15, tempered (this project)"
    params = (Param("gamma", 0.5, "1: FedRC's weights; 0: the proportions", 0.0, 1.0),)

    def weights(self, cw: ChildWeights, rnd: int) -> list[float]:
        gamma = self.num("gamma")
        if gamma == 1.0:
            return list(cw.fedrc)
        if gamma == 0.0:
            return list(cw.proportion)
        return _normalised([f ** gamma * p ** (1.0 - gamma)
                            for f, p in zip(cw.fedrc, cw.proportion, strict=True)])


class Schedule(Weighting):
    name = "schedule"
    summary = ("FedRC's weights in round 1, moving linearly to the proportions by round "
               "K + 1")
    reference = "FedRC, IROS 2024, Eq. 15, then FedAvg (this project)"
    params = (Param("schedule_rounds", 10.0, "K: the rounds over which the weights move",
                    0.0, None, low_open=True),)

    def weights(self, cw: ChildWeights, rnd: int) -> list[float]:
        mix = min(1.0, max(0, rnd - 1) / self.num("schedule_rounds"))
        if mix == 0.0:
            return list(cw.fedrc)
        if mix == 1.0:
            return list(cw.proportion)
        return [(1.0 - mix) * f + mix * p for f, p in zip(cw.fedrc, cw.proportion, strict=True)]


class Floor(Weighting):
    name = "floor"
    summary = "FedRC's weights with no child below phi times its proportion weight"
    reference = "FedRC, IROS 2024, Eq. 15, floored (this project)"
    params = (Param("floor", 0.5, "phi: the fraction of its proportion weight a child keeps",
                    0.0, 1.0),)

    def weights(self, cw: ChildWeights, rnd: int) -> list[float]:
        low = [self.num("floor") * p for p in cw.proportion]
        out = list(cw.fedrc)
        held = [False] * len(low)
        # water-filling, at most one pass per child: the child with the largest ratio of
        # FedRC weight to proportion is never floored, so the others' share stays positive
        while any(under := [not h and w < lo for w, lo, h in zip(out, low, held,
                                                                    strict=True)]):
            held = [h or u for h, u in zip(held, under, strict=True)]
            free = 1.0 - math.fsum(lo for lo, h in zip(low, held, strict=True) if h)
            rest = math.fsum(f for f, h in zip(cw.fedrc, held, strict=True) if not h)
            out = [lo if h else free * f / rest
                   for f, lo, h in zip(cw.fedrc, low, held, strict=True)]
        return out


class QFFL(Weighting):
    name = "qffl"
    summary = ("q-FFL's loss-tilted weights: p_k ∝ (n_k / n) F_k^q, F_k the child's loss "
               "on its own frames at the start of its round")
    reference = "Li et al., Fair Resource Allocation in Federated Learning, ICLR 2020"
    params = (Param("q", 1.0, "the tilt: 0 the proportions; larger weighs the worse-off "
                    "children up", 0.0, None),)
    edge_fields = ("start_loss",)

    def weights(self, cw: ChildWeights, rnd: int) -> list[float]:
        # the gradient of q-FFL's objective sum_k p_k F_k^(q+1) / (q+1) is
        # sum_k p_k F_k^q grad F_k: the children's updates averaged with p_k F_k^q
        if cw.losses is None:
            raise FedrcError("weighting qffl needs each child's loss at the start of its "
                             "round (start_loss)")
        q = self.num("q")
        if q == 0.0:
            return list(cw.proportion)
        tilted = [p * f ** q for p, f in zip(cw.proportion, cw.losses, strict=True)]
        return _normalised(tilted) if math.fsum(tilted) > 0 else list(cw.proportion)


WEIGHTINGS: dict[str, type[Weighting]] = {
    cls.name: cls for cls in (FedRC, Proportion, Uniform, Tempered, Schedule, Floor, QFFL)}
WEIGHTING_PARAMS = frozenset(p.name for cls in WEIGHTINGS.values() for p in cls.params)


def weighting(name: str, values: Mapping[str, object] | None = None) -> Weighting:
    cls = WEIGHTINGS.get(name)
    if cls is None:
        raise UsageError(f"unknown weighting {name!r}; choose one of {', '.join(WEIGHTINGS)}")
    return cls(values)
