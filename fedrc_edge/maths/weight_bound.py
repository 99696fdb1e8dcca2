"""The bound on one child's weight (formats/strategies.md, "The bound on one child's
weight"): `fedrc init`'s default and the water-filling cap. Pure Python, no numpy, so that
the command line's option defaults import it without the numeric stack."""

from __future__ import annotations

import math
from collections.abc import Sequence

from ..errors import FedrcError

# `fedrc init`'s bound on one child's weight: none (issue 45). A bound on every weight made
# two honest children equal and cost FedRC its lead on CamVid; what self-reported statistics
# can buy at the cloud is held by plausibility instead (maths/plausibility.py). 0.5, the
# largest weight at which one child alone cannot decide a weighted median, is the value to
# give `--max-weight` for an explicit cap (docs/results/camvid-weightings.md, "The bound").
DEFAULT_BOUND: float | None = None


def cap_weights(weights: Sequence[float], cap: float) -> list[float]:
    """Cap every weight at ``cap`` and give the excess to the uncapped ones in proportion to
    their weights (water-filling), so the result still sums to 1."""
    m = len(weights)
    if not 0.0 < cap <= 1.0:
        raise FedrcError(f"max_weight must be in (0, 1], got {cap}")
    if cap * m < 1.0 - 1e-12:
        raise FedrcError(f"max_weight {cap} cannot hold for {m} children (weights sum to 1; "
                         f"the cap must be at least 1/{m})")
    out = [float(w) for w in weights]
    fixed: set[int] = set()
    while True:
        over = [i for i in range(m) if i not in fixed and out[i] > cap]
        if not over:
            return out
        fixed.update(over)
        free = [i for i in range(m) if i not in fixed]
        room = 1.0 - cap * len(fixed)
        free_sum = math.fsum(out[i] for i in free)
        for i in fixed:
            out[i] = cap
        for i in free:
            out[i] = room * out[i] / free_sum if free_sum > 0 else room / len(free)
