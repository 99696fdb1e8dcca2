"""What self-reported frame counts can buy at the cloud (formats/strategies.md, "Plausible
frame counts"). Pure: no I/O, no numpy.

An edge measures its vehicles from the logs itself, so nothing at the edge tier is
self-reported. The cloud weighs edges by what they say of themselves (n and a Gaussian),
which it can refute but never prove. Instead of a bound on every weight (which makes two
honest children equal and took FedRC's lead on CamVid), an edge's n is held to what is
plausible beside its peers and its own history:

- ``peers``: with three children or more, no edge holds more frames than all the others
  together (n_e <= sum of the others' n);
- ``growth``: an edge the base records (the previous round's child of that id) may report
  at most ``growth`` times the frames it reported then.

An edge over either is *held*: its n is replaced by the plausible n in the weighting's
inputs (the parent Gaussian's pooling, the proportions), and its weight is capped at its
plausible share, n_plausible / sum of the plausible n. Honest children within both limits
are untouched: their weights are the paper's, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from ..errors import UsageError


@dataclass(frozen=True)
class Hold:
    """One edge held: what it claimed, what is plausible, and why."""

    claimed: int
    plausible: int
    why: str

    def to_json(self) -> dict[str, object]:
        return {"n": self.claimed, "plausible_n": self.plausible, "why": self.why}


@dataclass(frozen=True)
class Plausibility:
    """The cloud's default limits on self-reported n (see the module's docstring)."""

    growth: float = 10.0
    peers: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.growth) and self.growth >= 1.0):
            raise UsageError(f"--max-growth must be a finite number >= 1, got {self.growth}")

    def holds(self, ns: Sequence[int], previous: Sequence[int | None]) -> list[Hold | None]:
        """Per child (in order), its hold or None. ``previous``: each child's n as the base
        recorded it (None: not a child of the base)."""
        out: list[Hold | None] = []
        total = sum(ns)
        for n, before in zip(ns, previous, strict=True):
            limits = []
            if self.peers and len(ns) >= 3:
                limits.append((total - n, "more frames than all the other edges together "
                                          f"({total - n})"))
            if before is not None:
                cap = math.floor(self.growth * before)
                limits.append((cap, f"over {self.growth:g}x the {before} frames it reported "
                                    "the round before"))
            low = min(limits, default=None, key=lambda x: x[0])
            out.append(Hold(n, max(low[0], 1), low[1]) if low is not None and n > low[0]
                       else None)
        return out


def cap_each(weights: Sequence[float], caps: Sequence[float]) -> list[float]:
    """Each weight at most its own cap, the excess given to the children under their caps
    in proportion to their weights (water-filling), the sum kept at 1. Children whose cap
    is 1 or more are never capped; a child at exactly its cap is left as it is."""
    out = [float(w) for w in weights]
    fixed: set[int] = set()
    while True:
        over = [i for i, w in enumerate(out) if i not in fixed and w > caps[i]]
        if not over:
            return out
        fixed.update(over)
        for i in over:
            out[i] = float(caps[i])
        free = [i for i in range(len(out)) if i not in fixed]
        room = 1.0 - math.fsum(out[i] for i in fixed)
        free_sum = math.fsum(out[i] for i in free)
        if not free or room <= 0.0:
            return out
        for i in free:
            out[i] = room * out[i] / free_sum if free_sum > 0 else room / len(free)
