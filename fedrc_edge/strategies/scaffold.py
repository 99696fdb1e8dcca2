"""SCAFFOLD (Karimireddy et al. 2020) over vehicles, edges and the cloud.

Vehicles step on g - c_k + c. The control variate c is global: the global checkpoint
carries it, each vehicle's c_k lives in its edge's state folder. c is weighted as the model
is: with the model averaged by p (the edge's vehicle weights times the cloud's edge
weights), c = sum_k P_k c_k, so sum_k P_k (c - c_k) = 0 stays true. An edge hands up
dc = sum_k p_k (c_k+ - c_k) over its vehicles and edge rounds; the cloud sets
c <- c + sum_e p_e dc_e. The model is averaged at both tiers (global step size 1).

c_k+ (``control``): ``gradients`` (default) is the mean of the raw minibatch gradients the
vehicle saw along its local trajectory, on the gradient scale whatever the local optimiser:
under plain SGD exactly option II's value (not option I's, the gradient at the server model,
which needs an extra pass); ``option-ii`` is the paper's c_k - c + (w_start - w_k)/(K lr),
which is on the gradient scale only for plain SGD."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from .base import (
    Child,
    ClientContext,
    ClientHooks,
    ClientOutput,
    Finished,
    Param,
    Strategy,
    Tensors,
    Tier,
    WeightedMean,
    wide,
)

if TYPE_CHECKING:
    import torch


class _Controlled(ClientHooks):
    def __init__(self, ctx: ClientContext, control: str) -> None:
        self.start, self.c, self.c_k = ctx.start, ctx.down["c"], ctx.state["c"]
        self.lr, self.control = ctx.lr, control
        self._correction: Tensors = {}
        self._grad_sum: Tensors = {}

    def after_backward(self, params: Tensors) -> None:
        if not self._correction:
            self._correction = {k: (self.c[k] - self.c_k[k]).to(p.device)
                                for k, p in params.items()}
        for k, p in params.items():
            if p.grad is None:
                continue
            if self.control == "gradients":
                s = self._grad_sum.get(k)
                self._grad_sum[k] = p.grad.detach().clone() if s is None else s.add_(p.grad)
            p.grad.add_(self._correction[k])

    def finish(self, trained: Tensors, steps: int) -> ClientOutput:
        new: Tensors = {}
        for k in self.c_k:
            if self.control == "gradients":
                s = self._grad_sum.get(k)
                new[k] = (s.cpu() / steps).float() if s is not None else \
                    self.c_k[k].new_zeros(self.c_k[k].shape)
            else:
                new[k] = (self.c_k[k] - self.c[k]
                          + (self.start[k] - trained[k]) / (steps * self.lr)).float()
        return ClientOutput(state={"c": new},
                            up={"dc": {k: new[k] - self.c_k[k] for k in new}})


class EdgeSum(WeightedMean):
    def __init__(self) -> None:
        super().__init__()
        self.dc: torch.Tensor | None = None

    def add(self, w: torch.Tensor, child: Child) -> None:
        super().add(w, child)
        d = wide(child.up["dc"]) * child.weight
        self.dc = d if self.dc is None else self.dc.add_(d)

    def finish(self, start: torch.Tensor | None, state: Mapping[str, torch.Tensor],
               carried: Mapping[str, torch.Tensor]) -> Finished:
        assert self.dc is not None
        total = self.dc + wide(carried["dc"]) if "dc" in carried else self.dc
        return Finished(self.mean(), up={"dc": total.float()})


class CloudControl(EdgeSum):
    def finish(self, start: torch.Tensor | None, state: Mapping[str, torch.Tensor],
               carried: Mapping[str, torch.Tensor]) -> Finished:
        assert self.dc is not None
        c = wide(state["c"]) + self.dc if "c" in state else self.dc
        return Finished(self.mean(), {"c": c.float()})


class Scaffold(Strategy):
    name = "scaffold"
    summary = "SCAFFOLD: control variates correct client drift"
    reference = "Karimireddy et al., ICML 2020"
    params = (Param("control", "gradients", "how c_k is re-estimated: the mean raw gradient "
                    "(any optimiser) or option II (plain SGD)",
                    choices=("gradients", "option-ii")),)
    vehicle_state = ("c",)

    def node_state(self, tier: Tier) -> tuple[str, ...]:
        return ("c",) if tier == "cloud" else ()

    def upward(self) -> tuple[str, ...]:
        return ("dc",)

    def client(self, ctx: ClientContext) -> ClientHooks:
        return _Controlled(ctx, str(self.values["control"]))

    def aggregator(self, tier: Tier, down: Mapping[str, torch.Tensor] | None = None
                   ) -> WeightedMean:
        return CloudControl() if tier == "cloud" else EdgeSum()
