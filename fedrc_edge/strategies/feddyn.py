"""FedDyn (Acar et al. 2021): a dynamic regulariser at the clients, a correction h at the
server that has them.

Client k minimises L_k(w) - <g_k, w> + (alpha/2)|w - w_start|^2 (gradients clipped to
``max_grad_norm``, as the official code does), then g_k <- g_k - alpha (w_k - w_start). The
server with those clients (the edge, whose children are the vehicles) keeps
h <- h - alpha sum_k p_k (w_k - w_start); its clients next start from the server model
sum_k p_k w_k - h/alpha, while the model it writes and is evaluated on is the client
average, as the official code reports it.

``tiers = "edge"`` (default): the cloud, which has no client half (edges add no linear
term), averages the edges' client averages and their h (written as ``hbar``); vehicles start
from G - hbar/alpha. ``tiers = "both"``: the cloud also runs the server rule on the edges'
server models, the double integrator of the FedRC paper's runs (kept to show it)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from .base import (
    Child,
    ClientContext,
    ClientHooks,
    ClientOutput,
    Finished,
    KeyedTensors,
    Param,
    Strategy,
    Tensors,
    Tier,
    WeightedMean,
    need,
    wide,
)

if TYPE_CHECKING:
    import torch


class _Dynamic(ClientHooks):
    def __init__(self, start: Tensors, g: Tensors, alpha: float, max_norm: float) -> None:
        self.start, self.g, self.alpha, self.max_norm = start, g, alpha, max_norm
        self._dev: Tensors = {}

    def extra_loss(self, params: Tensors) -> torch.Tensor | None:
        if not self._dev:
            dev = next(iter(params.values())).device
            self._dev = {k: t.to(dev) for k, t in {**{f"g.{k}": v for k, v in self.g.items()},
                                                    **{f"s.{k}": v for k, v in
                                                       self.start.items()}}.items()}
        linear = sum((self._dev[f"g.{k}"] * p).sum() for k, p in params.items())
        prox = sum((p - self._dev[f"s.{k}"]).pow(2).sum() for k, p in params.items())
        return -linear + (self.alpha / 2) * prox  # type: ignore[return-value]

    def after_backward(self, params: Tensors) -> None:
        if self.max_norm > 0:
            import torch

            torch.nn.utils.clip_grad_norm_(list(params.values()), self.max_norm)

    def finish(self, trained: Tensors, steps: int) -> ClientOutput:
        return ClientOutput(state={"g": {
            k: (self.g[k] - self.alpha * (trained[k] - self.start[k])).float()
            for k in self.g}})


def _server_correction(alpha: float, avg: torch.Tensor, start: torch.Tensor,
                       state: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """h <- h - alpha sum_k p_k (w_k - w_start), in float64 (Acar et al., Algorithm 1)."""
    h = -alpha * (avg - start)
    return h + wide(state["h"]) if "h" in state else h


class EdgeServer(WeightedMean):
    """The server with the clients: h update; the client average written, the server model
    started from.

    Below a cloud that averages (``hbar`` given: the global checkpoint's), an intermediate
    edge round's vehicles start from avg - (hbar + h - h0)/alpha, h0 being the edge's h
    when the global round began: the global correction plus what this edge's own correction
    moved since. At the federation's fixed point h_e is that edge's gradient, not zero, so
    restarting from avg - h/alpha (the one-tier rule) pushed tau_2 >= 2 off the optimum for
    good (0.32 away at tau_2 = 2 and 0.36 at 4 in tests/test_strategies.py; 1e-6 now, the
    float32 floor of the state)."""

    def __init__(self, alpha: float, hbar: torch.Tensor | None = None) -> None:
        super().__init__()
        self.alpha = alpha
        self.hbar = hbar

    def finish(self, start: torch.Tensor | None, state: Mapping[str, torch.Tensor],
               carried: Mapping[str, torch.Tensor]) -> Finished:
        avg = self.mean()
        h = _server_correction(self.alpha, avg, need(start, "feddyn"), state)
        h32 = h.float()
        if self.hbar is None:
            return Finished(avg, {"h": h32}, {"h": h32}, next_start=avg - h / self.alpha)
        # h0 rides along the edge rounds in what each hands the next (never written)
        h0 = wide(carried["h0"]) if "h0" in carried else (
            wide(state["h"]) if "h" in state else h.new_zeros(h.shape))
        shift = wide(self.hbar) + h - h0
        return Finished(avg, {"h": h32}, {"h": h32, "h0": h0},
                        next_start=avg - shift / self.alpha)


class CloudAverage(WeightedMean):
    """``tiers = "edge"``: the edges' client averages and their h, averaged."""

    def __init__(self) -> None:
        super().__init__()
        self.hbar: torch.Tensor | None = None

    def add(self, w: torch.Tensor, child: Child) -> None:
        super().add(w, child)
        h = wide(child.up["h"]) * child.weight
        self.hbar = h if self.hbar is None else self.hbar.add_(h)

    def finish(self, start: torch.Tensor | None, state: Mapping[str, torch.Tensor],
               carried: Mapping[str, torch.Tensor]) -> Finished:
        assert self.hbar is not None
        return Finished(self.mean(), {"hbar": self.hbar.float()})


class CloudServer(WeightedMean):
    """``tiers = "both"``: the server rule again over the edges' server models."""

    def __init__(self, alpha: float) -> None:
        super().__init__()
        self.alpha = alpha

    def add(self, w: torch.Tensor, child: Child) -> None:
        super().add(wide(w) - wide(child.up["h"]) / self.alpha, child)

    def finish(self, start: torch.Tensor | None, state: Mapping[str, torch.Tensor],
               carried: Mapping[str, torch.Tensor]) -> Finished:
        avg = self.mean()
        h = _server_correction(self.alpha, avg, need(start, "feddyn"), state)
        return Finished(avg - h / self.alpha, {"h": h.float()})


class FedDyn(Strategy):
    name = "feddyn"
    summary = "FedDyn: dynamic regulariser at the vehicles, correction h at the edge"
    reference = "Acar et al., ICLR 2021; official code github.com/alpemreacar/FedDyn"
    params = (
        Param("alpha", 0.01, "regulariser weight (the official code's 1e-2)", low=0.0,
              low_open=True),
        Param("max_grad_norm", 10.0, "local gradient clipping, 0 for none (the official "
              "code's 10)", low=0.0),
    )
    tier_choices = ("edge", "both")
    default_tiers = "edge"
    vehicle_state = ("g",)

    def client(self, ctx: ClientContext) -> ClientHooks:
        return _Dynamic(ctx.start, ctx.state["g"], self.num("alpha"),
                        self.num("max_grad_norm"))

    def start_model(self, params: Tensors, down: KeyedTensors) -> Tensors:
        hbar = down.get("hbar")
        if not hbar:
            return params
        alpha = self.num("alpha")
        return {k: (wide(p) - wide(hbar[k]) / alpha).to(p.dtype) for k, p in params.items()}

    def node_state(self, tier: Tier) -> tuple[str, ...]:
        if tier == "edge":
            return ("h",)
        return ("h",) if self.tiers == "both" else ("hbar",)

    def upward(self) -> tuple[str, ...]:
        return ("h",)

    def needs_start(self, tier: Tier) -> bool:
        return self.acts_at(tier)

    def aggregator(self, tier: Tier, down: Mapping[str, torch.Tensor] | None = None
                   ) -> WeightedMean:
        if tier == "edge":
            return EdgeServer(self.num("alpha"), (down or {}).get("hbar"))
        return CloudServer(self.num("alpha")) if self.tiers == "both" else CloudAverage()
