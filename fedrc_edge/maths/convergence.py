"""Rounds-to-target that cannot flatter (pure math, no I/O).

- The **horizon** runs until the baseline plateaus: the first round r > ``window`` where its
  mean curve gained less than ``min_gain`` points a round over the last ``window`` rounds
  (``curve[r] - curve[r - window] < window * min_gain``), else the last round run (a cap).
- A run **reaches** the target at the first round from which it stays at or above it for
  ``hold`` consecutive rounds within the horizon; one lucky round does not count.
- A run that never does is **censored** at the horizon ("> H"): it is never averaged as a
  number. Per algorithm we report the censored count, the observed range and the
  Kaplan-Meier median (with every run censored at the same horizon, the smallest R by which
  at least half the runs reached the target; "> H" when fewer than half did).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass


def plateau_round(curve: Mapping[int, float], window: int = 5, min_gain: float = 0.2
                  ) -> int | None:
    """The first round at which ``curve`` (round -> value) has plateaued; None if never."""
    for r in sorted(curve):
        if r - window in curve and curve[r] - curve[r - window] < window * min_gain:
            return r
    return None


def held_round(series: Mapping[int, float], target: float, horizon: int, hold: int = 3
               ) -> int | None:
    """The first round r <= horizon - hold + 1 with series >= target at r .. r + hold - 1;
    None (censored at the horizon) otherwise. Missing rounds break a run of rounds."""
    for r in sorted(k for k in series if k <= horizon - hold + 1):
        if all(r + i in series and series[r + i] >= target for i in range(hold)):
            return r
    return None


@dataclass(frozen=True)
class Reached:
    """One algorithm's rounds-to-target over its seeds."""

    by_seed: dict[int, int | None]  # None: censored at the horizon
    horizon: int

    @property
    def censored(self) -> int:
        return sum(v is None for v in self.by_seed.values())

    @property
    def observed(self) -> list[int]:
        return sorted(v for v in self.by_seed.values() if v is not None)

    def median(self) -> int | None:
        """Kaplan-Meier median: with all censoring at the horizon, the survival function
        drops only at observed rounds, so the median is the smallest observed R with at
        least half of all runs reached by then; None ("> H") otherwise."""
        total = len(self.by_seed)
        for i, r in enumerate(self.observed, start=1):
            if i >= total / 2:
                return r
        return None

    def text(self, r: int | None) -> str:
        return f"> {self.horizon}" if r is None else str(r)

    def to_json(self) -> dict[str, object]:
        return {"by_seed": {str(k): v for k, v in sorted(self.by_seed.items())},
                "horizon": self.horizon, "censored": self.censored,
                "median": self.median(), "observed_range": [self.observed[0], self.observed[-1]]
                if self.observed else None}


def reduction(baseline: Reached, other: Reached) -> float | None:
    """(median R_baseline - median R_other) / median R_baseline; None unless both medians
    are observed (a censored median is no number to divide)."""
    a, b = baseline.median(), other.median()
    if a is None or b is None:
        return None
    return (a - b) / a


def reached(curves: Mapping[int, Mapping[int, float]], target: float, horizon: int,
            hold: int = 3) -> Reached:
    """Rounds-to-target of every seed's curve (seed -> round -> value)."""
    return Reached({s: held_round(c, target, horizon, hold) for s, c in curves.items()}, horizon)


def mean_curve(curves: Sequence[Mapping[int, float]]) -> dict[int, float]:
    """The mean over runs at every round all of them have."""
    rounds = set.intersection(*(set(c) for c in curves)) if curves else set()
    return {r: sum(c[r] for c in curves) / len(curves) for r in sorted(rounds)}
