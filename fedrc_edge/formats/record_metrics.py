"""A round record's ``metrics``, checked for the shape its readers rely on (status, the page,
the metrics file): a malformed record is a ValueError, never a reader's crash."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


def check_metrics(value: object) -> Mapping[str, Any] | None:
    """A record's ``metrics``, checked for the shape its readers (status, the page, the
    metrics file) rely on: ``frames`` and the ``paper`` and ``dataset`` scores, the same
    for each of ``groups``, and ``worst``'s groups and values. Anything else is a
    malformed record (ValueError), never a reader's crash."""
    if value is None:
        return None
    _scored(value)
    assert isinstance(value, Mapping)
    groups = value.get("groups", {})
    worst = value.get("worst", {})
    if not isinstance(groups, Mapping) or not isinstance(worst, Mapping):
        raise ValueError("metrics: groups and worst must be objects")
    for group in groups.values():
        _scored(group)
    for by_metric in worst.values():
        if not isinstance(by_metric, Mapping) or not all(
                isinstance(w, Mapping) and isinstance(w.get("group"), str)
                and _number(w.get("value")) for w in by_metric.values()):
            raise ValueError("metrics: worst must name a group and a value")
    return value


def _scored(obj: object) -> None:
    if not isinstance(obj, Mapping) or not isinstance(obj.get("frames"), int):
        raise ValueError("metrics: an object with frames")
    for definition in ("paper", "dataset"):
        scores = obj.get(definition)
        if not isinstance(scores, Mapping) or "mIoU" not in scores or not all(
                isinstance(k, str) and (v is None or _number(v)) for k, v in scores.items()):
            raise ValueError(f"metrics: {definition} must map metrics to numbers")


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) \
        and math.isfinite(value)
