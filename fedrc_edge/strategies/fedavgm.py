"""FedAvgM (Hsu et al. 2019): server momentum on the pseudo-gradient, as Flower's FedAvgM:
v <- beta v + (w_start - sum p_k w_k); w = w_start - server_lr v."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from .base import Finished, Param, WeightedMean, need, wide
from .server_optimizer import ServerOptimizer

if TYPE_CHECKING:
    import torch


class MomentumAggregate(WeightedMean):
    def __init__(self, beta: float, lr: float) -> None:
        super().__init__()
        self.beta, self.lr = beta, lr

    def finish(self, start: torch.Tensor | None, state: Mapping[str, torch.Tensor],
               carried: Mapping[str, torch.Tensor]) -> Finished:
        w0 = need(start, "fedavgm")
        v = self.beta * wide(state["v"]) + (w0 - self.mean()) if "v" in state \
            else w0 - self.mean()
        return Finished(w0 - self.lr * v, {"v": v.float()})


class FedAvgM(ServerOptimizer):
    name = "fedavgm"
    summary = "FedAvgM: server momentum beta on the averaged update"
    reference = "Hsu et al., arXiv:1909.06335 (2019); Flower's FedAvgM"
    params = (
        Param("beta", 0.9, "server momentum (Flower's server_momentum)", low=0.0, high=1.0,
              high_open=True),
        Param("server_lr", 1.0, "server learning rate (Flower's server_learning_rate)",
              low=0.0, low_open=True),
    )
    state_keys = ("v",)

    def rule(self) -> WeightedMean:
        return MomentumAggregate(self.num("beta"), self.num("server_lr"))
