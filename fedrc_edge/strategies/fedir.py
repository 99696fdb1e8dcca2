"""FedIR (Hsu et al. 2020): importance weights p_target(y) / p_local(y) in the local loss.

The target is the global label distribution: the global checkpoint carries the pixels per
class pooled over every edge of the previous round (``label_pixels`` in its header). A
round-1 edge has no global histogram yet and uses its own pooled one, and says so."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..errors import FedrcError
from .base import ClientContext, ClientHooks, Strategy

if TYPE_CHECKING:
    import torch


def importance_weights(target: list[int], local: list[int]) -> torch.Tensor:
    """w(y) = p_target(y) / p_local(y); 0 where y is absent locally (it never occurs in the
    local loss)."""
    import torch

    p = np.asarray(target, dtype=np.float64)
    q = np.asarray(local, dtype=np.float64)
    if p.sum() <= 0 or q.sum() <= 0:
        raise FedrcError("FedIR needs labelled pixels at the vehicle and in its target")
    p, q = p / p.sum(), q / q.sum()
    w = np.where(q > 0, p / np.where(q > 0, q, 1.0), 0.0)
    return torch.tensor(w, dtype=torch.float32)


class _Weighted(ClientHooks):
    def __init__(self, weights: torch.Tensor) -> None:
        self.class_weights = weights


class FedIR(Strategy):
    name = "fedir"
    summary = "FedIR: per-pixel class weights p_global(y)/p_local(y)"
    reference = "Hsu et al., ECCV 2020"

    def client(self, ctx: ClientContext) -> ClientHooks:
        target = ctx.global_label_pixels or ctx.edge_label_pixels
        return _Weighted(importance_weights(target, ctx.label_pixels))

    def round_notes(self, has_global_labels: bool) -> dict[str, object]:
        return {"fedir_target": "global" if has_global_labels else
                "edge (no global label histogram yet: round 1)"}
