"""A parameter of an algorithm or a weighting: its default, its range (or choices) and
what it means, checked before any work (a bad value is wrong use, exit 2)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import UsageError


@dataclass(frozen=True)
class Param:
    """One parameter of an algorithm: default, range (or choices) and what it means."""

    name: str
    default: float | str
    help: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()

    def check(self, value: object, owner: str) -> float | str:
        """The value, checked against the range or the choices; a clear error otherwise."""
        if self.choices:
            if value not in self.choices:
                raise UsageError(f"{owner} parameter {self.name} must be one of "
                                 f"{', '.join(self.choices)}, not {value!r}")
            return str(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UsageError(f"{owner} parameter {self.name} must be a number, not {value!r}")
        v = float(value)
        ok = math.isfinite(v)
        if self.low is not None:
            ok = ok and (v > self.low if self.low_open else v >= self.low)
        if self.high is not None:
            ok = ok and (v < self.high if self.high_open else v <= self.high)
        if not ok:
            raise UsageError(f"{owner} parameter {self.name} = {value!r} is outside "
                             f"{self.range_text()}")
        return v

    def range_text(self) -> str:
        if self.choices:
            return " | ".join(self.choices)
        lo = "-inf" if self.low is None else f"{self.low:g}"
        hi = "inf" if self.high is None else f"{self.high:g}"
        return (f"{'(' if self.low_open or self.low is None else '['}{lo}, {hi}"
                f"{')' if self.high_open or self.high is None else ']'}")


# The bound on any one child's weight, a parameter of every strategy (formats/strategies.md,
# "The bound on one child's weight"); absent: no bound. `fedrc init` writes it only when
# given (maths.weight_bound.DEFAULT_BOUND is None).
MAX_WEIGHT = Param("max_weight", 1.0, "the most weight any one child may take (raised to "
                   "1/K for K children); the excess goes to the others in their ratios",
                   0.0, 1.0, low_open=True)
