"""What every algorithm declares and the hooks `ingest`, `training`, `merge` and `init` call.

An algorithm is one subclass of `Strategy` (as Flower's strategies are): its parameters with
ranges, its client-side loss terms and client-state update (`client`), its server rule per
tier (`aggregator`), the per-parameter state tensors it keeps and where (`vehicle_state`,
`node_state`, `upward`), and the tiers its server rule acts at (`tiers`).

Tiers: vehicles train; the **edge** aggregates its vehicles; the **cloud** aggregates the
edges. State keys name per-parameter float32 tensors of the parameter's shape: a vehicle's
live in the edge's state folder, an edge's in its state folder, the cloud's in the global
checkpoint (read by every edge), and `upward` ones ride in the edge checkpoint to the cloud.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Literal

from ..errors import FedrcError, UsageError
from ..formats.checkpoint import STATE_PREFIX
from ..maths.weight_bound import cap_weights
from ..maths.weights import ChildWeights
from .params import MAX_WEIGHT, Param
from .weightings import WEIGHTING_PARAMS, Weighting, weighting
from .workspace import Workspace

if TYPE_CHECKING:
    import torch

Tier = Literal["edge", "cloud"]
BUFFER_SUFFIXES = ("running_mean", "running_var", "num_batches_tracked")
Tensors = dict[str, "torch.Tensor"]  # parameter name -> tensor
KeyedTensors = dict[str, Tensors]  # state key -> parameter name -> tensor


def is_buffer(name: str) -> bool:
    """BatchNorm statistics: averaged (floats) or maxed (counters), never given a server
    rule or state."""
    return name.rsplit(".", 1)[-1] in BUFFER_SUFFIXES


def is_parameter(name: str, floating: bool) -> bool:
    """The tensors strategies act on and keep state for: floating, not BatchNorm buffers.
    The one rule for which model tensors have state tensors."""
    return floating and not is_buffer(name) and not name.startswith(STATE_PREFIX)


def state_name(key: str, param: str) -> str:
    """The file name of state ``key`` of parameter ``param`` (in checkpoints)."""
    return f"{STATE_PREFIX}{key}.{param}"


@dataclass
class ClientContext:
    """What a vehicle's local training starts from."""

    start: Tensors  # the parameters it starts from (w_start)
    state: KeyedTensors  # its own state from its last round (zeros when new)
    down: KeyedTensors  # the cloud's state carried by the global checkpoint
    label_pixels: list[int]  # its labelled pixels per class
    edge_label_pixels: list[int]  # pooled over the edge's vehicles this round
    global_label_pixels: list[int] | None  # pooled over the edges last round (global header)
    lr: float  # the local learning rate (SCAFFOLD's option II)


@dataclass
class ClientOutput:
    """After local training: the vehicle's new state and what it hands its edge."""

    state: KeyedTensors = field(default_factory=dict)
    up: KeyedTensors = field(default_factory=dict)


class ClientHooks:
    """A vehicle's side of an algorithm during local training (plain loss by default)."""

    class_weights: torch.Tensor | None = None  # per-class weights in the cross-entropy

    def extra_loss(self, params: Tensors) -> torch.Tensor | None:
        """Terms added to the task loss (FedProx, FedDyn)."""
        return None

    def after_backward(self, params: Tensors) -> None:
        """Between backward and the optimizer step: change gradients (SCAFFOLD, clipping)."""

    def finish(self, trained: Tensors, steps: int) -> ClientOutput:
        """The vehicle's new state from its trained parameters and optimizer steps."""
        return ClientOutput()


@dataclass(frozen=True)
class Child:
    """One child's contribution to a node's aggregation of one tensor (or piece)."""

    weight: float
    steps: float = 0.0  # its optimizer steps (an edge's effective steps)
    up: Mapping[str, torch.Tensor] = field(default_factory=dict)  # its upward tensors


@dataclass
class Finished:
    """A node's result for one parameter (or piece).

    ``model`` is what the node writes and what is evaluated; ``next_start`` is what the
    node's children start from next (different only where a correction is kept apart, as
    FedDyn's client average and server model); ``state`` is the node's new state and ``up``
    what an edge hands the cloud."""

    model: torch.Tensor
    state: dict[str, torch.Tensor] = field(default_factory=dict)
    up: dict[str, torch.Tensor] = field(default_factory=dict)
    next_start: torch.Tensor | None = None


class WeightedMean:
    """Sum p_k w_k in float64, fed one child at a time (the plain server rule).

    Subclasses add their own sums in ``add`` and their rule in ``finish``. With a
    ``workspace`` lent (``NodeAggregation``), the sum lives in its buffers: ``mean()`` is
    then valid until the workspace's next borrower."""

    def __init__(self) -> None:
        self.avg: torch.Tensor | None = None
        self._wide: torch.Tensor | None = None
        self.summed = True  # False: a robust rule's centre replaces the mean (use_center)
        self.workspace: Workspace | None = None

    def add(self, w: torch.Tensor, child: Child) -> None:
        if not self.summed:
            return
        # the child is widened into a reused buffer first, several times faster than a
        # mixed-dtype in-place add
        if self.avg is None:
            self.avg = self._float64(0, w).copy_(w).mul_(child.weight)
        else:
            if self._wide is None:
                self._wide = self._float64(1, w)
            self.avg.add_(self._wide.copy_(w), alpha=child.weight)

    def add_changed(self, common: torch.Tensor, at: torch.Tensor, values: torch.Tensor,
                    column: torch.Tensor, weights: Sequence[float]) -> bool:
        """``add`` of every child at once, each one's value ``common`` (float32, flat) but
        at the positions ``at``, where child ``i``'s value at ``at[e]`` is
        ``values[i, column[e]]`` (a position appearing twice has one column): the float32
        mean, in ``common`` (patched in place), without any child's dense value (top-k
        contributions differ from their base at a k fraction).

        It is the dense sums' mean bit for bit. At ``at``, the same float64 operations
        element by element as adding the dense values in turn. At any other position every
        child's value is the same float32 b; with weights non-negative and summing to one
        (within ``WEIGHTS_SUM_SLACK``) the dense float64 sum of K products is within
        (K + 1) 2^-53 + 2^-40 of b relatively, far inside half the float32 spacing about b
        (2^-25 of it), so it rounds to b itself: ``common`` there. ``mean()`` is then that
        float32 mean, not a float64 sum. False, nothing added, where this aggregation
        keeps sums of its own (a subclass) or the weights are not such."""
        import torch

        if type(self) is not WeightedMean or not self.summed or self.avg is not None \
                or not weights or common.dtype != torch.float32 or common.dim() != 1 \
                or not all(0.0 <= w < math.inf for w in weights) \
                or abs(math.fsum(weights) - 1.0) > WEIGHTS_SUM_SLACK:
            return False
        total = values[0].double().mul_(weights[0])  # the first widened, times its weight,
        for row, w in zip(values[1:], weights[1:], strict=True):  # each next one widened
            total.add_(row.double(), alpha=w)  # and added with its weight: ``add``'s
        self.avg = common.index_copy_(0, at, total.index_select(0, column).float())
        return True

    def _float64(self, slot: int, like: torch.Tensor) -> torch.Tensor:
        import torch

        if self.workspace is None:
            return torch.empty(like.shape, dtype=torch.float64)
        return self.workspace.borrow(slot, like.shape, torch.float64)

    def mean(self) -> torch.Tensor:
        if self.avg is None:
            raise FedrcError("no child delivered this tensor")
        return self.avg

    def use_center(self, center: torch.Tensor) -> None:
        """A robust rule's centre (a median, a trimmed mean) in place of the weighted mean;
        the children's other sums (upward state, steps) stay as added."""
        self.avg = center.double()

    def finish(self, start: torch.Tensor | None, state: Mapping[str, torch.Tensor],
               carried: Mapping[str, torch.Tensor]) -> Finished:
        """The node's result from the children's sums, the model they started from, the
        node's state and (edges, over tau_2 edge rounds) what earlier edge rounds handed
        up."""
        return Finished(self.mean())


class BufferAggregate(WeightedMean):
    """BatchNorm buffers: weighted mean of floats, element-wise maximum of counters."""

    def add(self, w: torch.Tensor, child: Child) -> None:
        import torch

        if w.is_floating_point():
            super().add(w, child)
        else:
            self.avg = w.clone() if self.avg is None else torch.maximum(self.avg, w)


# `WeightedMean.add_changed`: how far from one the weights' sum may be for the mean at the
# positions no child changes to be their common value
WEIGHTS_SUM_SLACK = 2.0 ** -40


def wide(t: torch.Tensor) -> torch.Tensor:

    return t.double()


def _weighter(name: str, values: Mapping[str, object]) -> Weighting:
    """The weighting ``name`` with the parameters of ``values`` that are a weighting's (a
    parameter of another weighting is refused)."""
    return weighting(name, {k: v for k, v in values.items()
                            if k in WEIGHTING_PARAMS and v is not None})


def need(start: torch.Tensor | None, who: str) -> torch.Tensor:
    if start is None:
        raise FedrcError(f"{who} needs the model the children started from")
    return wide(start)


class Strategy:
    """One federated algorithm with its parameter values, weighting and tiers.

    Subclasses set the class attributes and override the hooks they need; the defaults are
    FedAvg's (plain loss, weighted mean at both tiers, no state)."""

    name: ClassVar[str]
    summary: ClassVar[str]
    reference: ClassVar[str]
    default_weighting: ClassVar[str] = "proportion"
    params: ClassVar[tuple[Param, ...]] = ()
    tier_choices: ClassVar[tuple[str, ...]] = ()  # where a server rule may act; () none
    default_tiers: ClassVar[str | None] = None
    vehicle_state: ClassVar[tuple[str, ...]] = ()
    # optional edge-header fields (formats/checkpoint.md §3) the cloud's rule cannot do
    # without; an edge lacking one (or holding a value <= 0) is refused at merge
    edge_fields: ClassVar[tuple[str, ...]] = ()

    def __init__(self, weighting: str | None = None,
                 values: Mapping[str, object] | None = None, tiers: str | None = None) -> None:
        given = {k: v for k, v in (values or {}).items()
                 if v is not None and k not in WEIGHTING_PARAMS and k != MAX_WEIGHT.name}
        known = {p.name for p in self.params}
        extra = sorted(set(given) - known)
        if extra:
            raise UsageError(f"strategy {self.name} takes no parameter {', '.join(extra)}"
                             + (f" (it takes {', '.join(sorted(known))})" if known else ""))
        self.values: dict[str, float | str] = {
            p.name: p.check(given.get(p.name, p.default), self.name) for p in self.params}
        bound = (values or {}).get(MAX_WEIGHT.name)
        self.max_weight: float | None = (
            None if bound is None else float(MAX_WEIGHT.check(bound, self.name)))
        self.weighting = weighting or self.default_weighting
        self.weighter: Weighting = _weighter(self.weighting, values or {})
        if tiers is not None and tiers not in self.tier_choices:
            raise UsageError(f"strategy {self.name} acts at tiers "
                             f"{' | '.join(self.tier_choices) or '(none: plain averages)'}, "
                             f"not {tiers!r}")
        self.tiers = tiers or self.default_tiers

    def num(self, key: str) -> float:
        value = self.values[key]
        assert isinstance(value, float)
        return value

    def acts_at(self, tier: Tier) -> bool:
        """Whether the algorithm's own server rule runs at ``tier``'s node."""
        return self.tiers is not None and self.tiers in (tier, "both")

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {"name": self.name, "weighting": self.weighting}
        if self.tiers is not None:
            out["tiers"] = self.tiers
        out.update(self.values)
        out.update(self.weighter.values)
        if self.max_weight is not None:
            out[MAX_WEIGHT.name] = self.max_weight
        return out

    @property
    def needs_start_loss(self) -> bool:
        """Whether the weighting weighs by each child's loss at the start of its round."""
        return "start_loss" in self.weighter.edge_fields

    def required_edge_fields(self) -> tuple[str, ...]:
        """The edge-header fields the cloud needs: the rule's and the weighting's."""
        return (*self.edge_fields, *self.weighter.edge_fields)

    def chosen_weights(self, cw: ChildWeights, rnd: int) -> list[float]:
        """The children's weights by this strategy's weighting, before the bound, for the
        node that produces round ``rnd``."""
        return self.weighter.weights(cw, rnd)

    def bound(self, weights: list[float]) -> list[float]:
        """``weights`` with no child above ``max_weight`` (the excess shared by the others
        in their ratios, `cap_weights`); a bound under 1/K is raised to 1/K, the uniform
        weights, since K weights summing to 1 cannot all sit below it."""
        if self.max_weight is None:
            return list(weights)
        return cap_weights(weights, max(self.max_weight, 1.0 / len(weights)))

    def weights(self, cw: ChildWeights, rnd: int) -> list[float]:
        """The children's weights for the node that produces round ``rnd``: the weighting's,
        held to the strategy's bound on one child's weight."""
        return self.bound(self.chosen_weights(cw, rnd))

    def label(self) -> str:
        """A short name with the values that differ from the defaults, for reports; a
        weighting other than the algorithm's own is appended (``feddyn+fedrc``: FedDyn's
        server rule with FedRC's weights)."""
        diff = [f"{p.name}={self.values[p.name]:g}" if isinstance(self.values[p.name], float)
                else f"{p.name}={self.values[p.name]}" for p in self.params
                if self.values[p.name] != p.default]
        if self.tiers != self.default_tiers:
            diff.append(f"tiers={self.tiers}")
        if self.max_weight is not None:
            diff.append(f"max_weight={self.max_weight:g}")
        own = self.weighting == self.default_weighting and not self.weighter.values
        weighted = "" if own else f"+{self.weighter.label()}"
        return self.name + (f"({', '.join(diff)})" if diff else "") + weighted

    # -- the client side ---------------------------------------------------------------
    def client(self, ctx: ClientContext) -> ClientHooks:
        """The hooks of one vehicle's local training."""
        return ClientHooks()

    def start_model(self, params: Tensors, down: KeyedTensors) -> Tensors:
        """The parameters an edge's vehicles start from, given the global checkpoint's."""
        return params

    # -- the server side ---------------------------------------------------------------
    def node_state(self, tier: Tier) -> tuple[str, ...]:
        """State keys the node at ``tier`` keeps between rounds."""
        return ()

    def upward(self) -> tuple[str, ...]:
        """State keys an edge checkpoint carries to the cloud."""
        return ()

    def needs_start(self, tier: Tier) -> bool:
        """Whether the rule at ``tier`` reads the model the children started from."""
        return False

    def aggregator(self, tier: Tier, down: Mapping[str, torch.Tensor] | None = None
                   ) -> WeightedMean:
        """A fresh aggregation of one parameter (or piece) at ``tier``; ``down`` is the
        cloud's state the node's children started from (at an edge: what the global
        checkpoint carries for this parameter)."""
        return WeightedMean()

    def needs_base(self) -> bool:
        """Whether `merge` needs the global checkpoint the edges started from."""
        return self.needs_start("cloud") or bool(self.node_state("cloud"))

    def keeps_state(self) -> bool:
        """Whether an edge needs a state folder between rounds."""
        return bool(self.vehicle_state or self.node_state("edge"))

    def round_notes(self, has_global_labels: bool) -> dict[str, object]:
        """What an edge records about how it applied the algorithm this round."""
        return {}
