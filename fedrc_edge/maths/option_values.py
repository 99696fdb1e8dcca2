"""Checks of option values before any work: a number the user gave (on the command line, in
a `--config` file or through the library's option records) is of its type, finite and in
its range, or it is refused as wrong use (exit 2) naming the option. Pure."""

from __future__ import annotations

import math

from ..errors import UsageError


def number(option: str, value: object, low: float | None = None, high: float | None = None,
           low_open: bool = False) -> float:
    """A finite real number in [low, high] (``(low, high]`` with ``low_open``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UsageError(f"{option} must be a number, got {value!r}")
    v = float(value)
    below = low is not None and (v <= low if low_open else v < low)
    if not math.isfinite(v) or below or (high is not None and v > high):
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf)" if high is None else f"{high:g}]"
        raise UsageError(f"{option} must be a finite number in {'(' if low_open else '['}"
                         f"{lo}, {hi}, got {value!r}")
    return v


def integer(option: str, value: object, low: int = 0, high: int = 2**63 - 1) -> int:
    """An integer in [low, high] (the default high: what a header's int64 holds)."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise UsageError(f"{option} must be an integer in [{low}, {high}], got {value!r}")
    return value


MAX_IDENT = 256  # formats/checkpoint.schema.json, $defs/ident


def check_ident(what: str, ident: str, error: type[Exception] = UsageError) -> str:
    """An id a checkpoint header can hold: 1 to 256 characters, no control characters."""
    if not isinstance(ident, str) or not 0 < len(ident) <= MAX_IDENT or any(
            ord(c) < 32 or ord(c) == 127 for c in ident):
        shown = repr(ident[:40]) + ("..." if len(ident) > 40 else "") \
            if isinstance(ident, str) else repr(ident)
        raise error(f"{what} {shown} must be 1 to {MAX_IDENT} characters without control "
                    "characters")
    return ident


_UNITS = {"s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}


def duration(option: str, text: str) -> float:
    """Seconds from ``90``, ``90s``, ``30m``, ``6h`` or ``2d`` (positive, finite)."""
    t = text.strip().lower()
    unit = _UNITS.get(t[-1:], None)
    digits = t[:-1] if unit is not None else t
    try:
        value = float(digits) * (unit or 1.0)
    except ValueError:
        raise UsageError(f"{option} must be a duration such as 90s, 30m, 6h or 2d, got "
                         f"{text!r}") from None
    return number(option, value, 0.0, low_open=True)
