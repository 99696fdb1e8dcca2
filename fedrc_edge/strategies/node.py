"""One node's aggregation of one tensor (or a piece of it) over its children: the edge's
over its vehicles in each edge round, the cloud's over its edges, streamed in pieces.

Both tiers go through this one class, so which tensors get the strategy's server rule is
decided in one place (``is_parameter``: floating, not a BatchNorm buffer); the rest are
``BufferAggregate``'s (weighted mean of floats, maximum of counters). The sums are float64
(``WeightedMean``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

from .base import BufferAggregate, Child, Finished, Strategy, Tier, WeightedMean, is_parameter
from .workspace import Workspace

if TYPE_CHECKING:
    import torch


class NodeAggregation:
    """The aggregation of tensor ``name`` at one node of ``tier``: children are added one
    at a time (``add``), then ``finish`` gives the node's model, state and upward tensors."""

    def __init__(self, strategy: Strategy, tier: Tier, name: str, floating: bool,
                 down: Mapping[str, torch.Tensor] | None = None, centered: bool = False,
                 workspace: Workspace | None = None) -> None:
        """``down``: the cloud's state for this tensor that the node's children started from
        (an edge's: the global checkpoint's). ``centered``: a robust rule's centre will
        replace the weighted mean of a floating tensor (``finish``), so the mean is not
        summed (the strategy's other sums are); ``sum_is_finite`` then has no sum to
        check. ``workspace``: buffers the sums borrow (the merge's, reused from piece to
        piece), in place of fresh ones."""
        self.name = name
        self.param = is_parameter(name, floating)
        self.floating = floating
        self._agg: WeightedMean = strategy.aggregator(tier, down) if self.param \
            else BufferAggregate()
        self._agg.summed = not (centered and floating)
        self._agg.workspace = workspace

    def add(self, value: torch.Tensor, weight: float, steps: float = 0.0,
            up: Mapping[str, torch.Tensor] | None = None) -> None:
        """One child's tensor (or piece) with its weight, its optimizer steps and (for a
        parameter) the state it hands up."""
        self._agg.add(value, Child(weight, steps, (up or {}) if self.param else {}))

    @property
    def plain_mean(self) -> bool:
        """Whether the tensor's aggregation is the weighted mean alone (``add_changed``
        applies)."""
        return type(self._agg) is WeightedMean and self._agg.summed

    def add_changed(self, common: torch.Tensor, at: torch.Tensor, values: torch.Tensor,
                    column: torch.Tensor, weights: Sequence[float]) -> bool:
        """Every child at once, each one's value ``common`` but at the positions ``at``
        (``WeightedMean.add_changed``); False where the aggregation is not the plain
        mean."""
        return self._agg.add_changed(common, at, values, column, weights)

    def sum_is_finite(self) -> bool:
        """Whether the float64 weighted sum is finite: a NaN or infinity in any child
        propagates into it (even at weight 0), so one check covers them all."""
        import torch

        avg = self._agg.avg
        if avg is None or not avg.is_floating_point():
            return True
        if avg.dtype != torch.float64:  # a float32 mean (``add_changed``): its sum may overflow
            return bool(torch.isfinite(avg).all())
        return math.isfinite(float(avg.sum()))

    def finish(self, start: torch.Tensor | None, state: Mapping[str, torch.Tensor],
               carried: Mapping[str, torch.Tensor], center: torch.Tensor | None = None
               ) -> Finished:
        """The node's result, from the model its children started from, its own state and
        what earlier edge rounds handed up (state and carried apply to parameters only).
        ``center``: a robust rule's value of the floats in place of their weighted mean."""
        if center is not None and self.floating:
            self._agg.use_center(center)
        if not self.param:
            return self._agg.finish(start, {}, {})
        return self._agg.finish(start, state, carried)
