"""FedNova (Wang et al. 2020): updates normalised by each child's optimizer steps.

w = w_start - tau_eff * sum_k p_k (w_start - w_k) / tau_k with tau_eff = sum_k p_k tau_k, at
both tiers (an edge reports its effective steps in its header). The normaliser is the
paper's for SGD-type local solvers; under Adam (whose steps are normalised by the optimiser)
it is a heuristic (formats/strategies.md)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from ..errors import FedrcError
from .base import Child, Finished, Strategy, Tier, WeightedMean, need

if TYPE_CHECKING:
    import torch


class NovaAggregate(WeightedMean):
    def __init__(self) -> None:
        super().__init__()
        self.per_step: torch.Tensor | None = None  # sum p_k w_k / tau_k
        self.inv_tau = 0.0  # sum p_k / tau_k
        self.tau_eff = 0.0

    def add(self, w: torch.Tensor, child: Child) -> None:
        super().add(w, child)
        if child.steps <= 0:
            raise FedrcError("fednova needs each child's optimizer steps (> 0)")
        scaled = w.double() * (child.weight / child.steps)
        self.per_step = scaled if self.per_step is None else self.per_step.add_(scaled)
        self.inv_tau += child.weight / child.steps
        self.tau_eff += child.weight * child.steps

    def finish(self, start: torch.Tensor | None, state: Mapping[str, torch.Tensor],
               carried: Mapping[str, torch.Tensor]) -> Finished:
        w0 = need(start, "fednova")
        assert self.per_step is not None
        d = w0 * self.inv_tau - self.per_step  # sum p_k (w_start - w_k) / tau_k
        return Finished(w0 - self.tau_eff * d)


class FedNova(Strategy):
    name = "fednova"
    summary = "FedNova: updates normalised by local optimizer steps"
    reference = "Wang et al., NeurIPS 2020"
    tier_choices = ("both",)
    default_tiers = "both"
    edge_fields = ("steps",)  # tau_k of an edge at the cloud tier

    def needs_start(self, tier: Tier) -> bool:
        return True

    def aggregator(self, tier: Tier, down: Mapping[str, torch.Tensor] | None = None
                   ) -> WeightedMean:
        return NovaAggregate()
