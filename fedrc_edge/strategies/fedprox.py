"""FedProx (Li et al. 2020): a proximal term (mu/2)|w - w_start|^2 in every local loss."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .base import ClientContext, ClientHooks, Param, Strategy, Tensors

if TYPE_CHECKING:
    import torch


class _Proximal(ClientHooks):
    def __init__(self, start: Tensors, mu: float) -> None:
        self.start, self.mu = start, mu
        self._dev: Tensors = {}  # the start weights on the parameters' device, copied once

    def extra_loss(self, params: Tensors) -> torch.Tensor | None:
        if not self._dev:
            self._dev = {k: self.start[k].to(p.device) for k, p in params.items()}
        return (self.mu / 2) * sum(  # type: ignore[return-value]
            (p - self._dev[k]).pow(2).sum() for k, p in params.items())


class FedProx(Strategy):
    name = "fedprox"
    summary = "FedProx: local loss + (mu/2)|w - w_start|^2"
    reference = "Li et al., MLSys 2020"
    params = (Param("mu", 0.005, "proximal weight (the FedRC paper's setting)", low=0.0),)

    def client(self, ctx: ClientContext) -> ClientHooks:
        return _Proximal(ctx.start, self.num("mu"))
