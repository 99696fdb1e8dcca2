"""FedAdam (Reddi et al. 2021, Algorithm 2): server-side Adam on the averaged update:
m <- b1 m + (1-b1) D, v <- b2 v + (1-b2) D^2, w = w_start + eta m / (sqrt(v) + tau), with
D = sum p_k w_k - w_start."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from .base import Finished, Param, WeightedMean, need, wide
from .server_optimizer import ServerOptimizer

if TYPE_CHECKING:
    import torch


class AdamAggregate(WeightedMean):
    def __init__(self, lr: float, beta_1: float, beta_2: float, tau: float) -> None:
        super().__init__()
        self.lr, self.beta_1, self.beta_2, self.tau = lr, beta_1, beta_2, tau

    def finish(self, start: torch.Tensor | None, state: Mapping[str, torch.Tensor],
               carried: Mapping[str, torch.Tensor]) -> Finished:
        w0 = need(start, "fedadam")
        delta = self.mean() - w0  # Reddi et al.'s Delta_t = minus the pseudo-gradient
        m = (1 - self.beta_1) * delta
        if "m" in state:
            m += self.beta_1 * wide(state["m"])
        v = (1 - self.beta_2) * delta * delta
        if "v" in state:
            v += self.beta_2 * wide(state["v"])
        new = w0 + self.lr * m / (v.sqrt() + self.tau)
        return Finished(new, {"m": m.float(), "v": v.float()})


class FedAdam(ServerOptimizer):
    """Reddi et al. 2021, Algorithm 2 (no bias correction, as the paper writes it)."""

    name = "fedadam"
    summary = "FedAdam: server-side Adam on the averaged update"
    reference = "Reddi et al., ICLR 2021 (Adaptive Federated Optimization); Flower's FedAdam"
    params = (
        Param("server_lr", 0.01, "server learning rate eta (Flower's eta)", low=0.0,
              low_open=True),
        Param("beta_1", 0.9, "first-moment decay", low=0.0, high=1.0, high_open=True),
        Param("beta_2", 0.99, "second-moment decay", low=0.0, high=1.0, high_open=True),
        Param("tau", 1e-3, "adaptivity (Reddi et al.'s tau)", low=0.0, low_open=True),
    )
    state_keys = ("m", "v")

    def rule(self) -> WeightedMean:
        return AdamAggregate(self.num("server_lr"), self.num("beta_1"), self.num("beta_2"),
                             self.num("tau"))
