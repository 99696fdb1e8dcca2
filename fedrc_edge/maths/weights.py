"""Aggregation weights: Bhattacharyya distance (Eq. 14), FedRC (Eq. 15), proportion, uniform.

Pure float64 math, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from ..errors import FedrcError
from .stats import Gaussian, pool, validate

ZERO_DISTANCE = 1e-12


def bhattacharyya(a: Gaussian, b: Gaussian) -> float:
    """Eq. 14: 1/4 (mu1-mu2)^2/(v1+v2) + 1/2 ln((v1+v2) / (2 sqrt(v1) sqrt(v2)))."""
    validate(a, "distance input")
    validate(b, "distance input")
    s = a.var + b.var
    # sqrt each variance apart so that v1*v2 cannot overflow for extreme but finite inputs
    ratio = s / (2.0 * math.sqrt(a.var) * math.sqrt(b.var))
    d = 0.25 * (a.mean - b.mean) ** 2 / s + 0.5 * math.log(ratio)
    if not math.isfinite(d):
        raise FedrcError(f"Bhattacharyya distance is not finite for {a} and {b}")
    return max(d, 0.0)


def fedrc_weights(distances: Sequence[float]) -> list[float]:
    """Eq. 15: p_k proportional to 1/D_k; children at distance <= 1e-12 share all weight."""
    if not distances:
        raise FedrcError("weights need at least one child")
    for d in distances:
        if not math.isfinite(d) or d < 0:
            raise FedrcError(f"distance must be finite and non-negative, got {d}")
    zero = [d <= ZERO_DISTANCE for d in distances]
    if any(zero):
        share = 1.0 / sum(zero)
        return [share if z else 0.0 for z in zero]
    inv = [1.0 / d for d in distances]
    total = math.fsum(inv)
    return [v / total for v in inv]


def proportion_weights(sizes: Sequence[int]) -> list[float]:
    """FedAvg's p_k = n_k / sum n_j."""
    if not sizes or any(n <= 0 for n in sizes):
        raise FedrcError("proportion weights need children with n > 0")
    total = sum(sizes)
    return [n / total for n in sizes]


def uniform_weights(count: int) -> list[float]:
    if count <= 0:
        raise FedrcError("weights need at least one child")
    return [1.0 / count] * count


@dataclass(frozen=True)
class ChildWeights:
    """What one parent computes for each of its children."""

    parent: Gaussian
    distances: list[float]
    fedrc: list[float]
    proportion: list[float]
    uniform: list[float]
    # each child's loss at the start of its round on its own data (q-FFL's F_k), where
    # the weighting needs it and the children report it
    losses: list[float] | None = None



def child_weights(children: Sequence[Gaussian]) -> ChildWeights:
    """Pool the children into their parent and compute every weighting against it."""
    parent = pool(children)
    distances = [bhattacharyya(c, parent) for c in children]
    return ChildWeights(
        parent=parent,
        distances=distances,
        fedrc=fedrc_weights(distances),
        proportion=proportion_weights([c.n for c in children]),
        uniform=uniform_weights(len(children)),
    )


