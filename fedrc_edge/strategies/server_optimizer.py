"""Server optimisers on the pseudo-gradient Delta = w_start - sum_k p_k w_k (Reddi et al.).

They act at the tiers chosen (``tiers``: ``cloud`` by default, as in the papers, where the
clients are the edges and the server is the cloud; ``edge`` or ``both`` on request), and are
plain weighted means elsewhere. Momentum at both tiers compounds: with tau_2 = 1 the cloud
sees edges that already moved by their own momentum, about 1/(1-beta)^2 times FedAvg's step
(see formats/strategies.md)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from .base import Strategy, Tier, WeightedMean

if TYPE_CHECKING:
    import torch


class ServerOptimizer(Strategy):
    """Shared by FedAvgM and FedAdam: where the rule acts and what it keeps."""

    tier_choices = ("cloud", "edge", "both")
    default_tiers = "cloud"
    state_keys: tuple[str, ...] = ()

    def node_state(self, tier: Tier) -> tuple[str, ...]:
        return self.state_keys if self.acts_at(tier) else ()

    def needs_start(self, tier: Tier) -> bool:
        return self.acts_at(tier)

    def aggregator(self, tier: Tier, down: Mapping[str, torch.Tensor] | None = None
                   ) -> WeightedMean:
        return self.rule() if self.acts_at(tier) else WeightedMean()

    def rule(self) -> WeightedMean:
        raise TypeError(f"{type(self).__name__} defines no server rule")
