"""JSON from untrusted files, with bounded nesting and numbers that fit float64 and int64.

The standard parser turns ``1e999`` into infinity, accepts integers of any size (which later
overflow float conversions) and recurses without a limit of its own; each of those became an
internal error somewhere downstream. Every JSON document a file gives us goes through here.
"""

from __future__ import annotations

import json
import math
from typing import Any

MAX_DEPTH = 64
MAX_INT_DIGITS = 19  # |x| < 10**19 covers int64


class JsonLimitError(ValueError):
    """A JSON document beyond the limits (too deep, a number out of range, non-finite)."""


def _float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise JsonLimitError(f"number {text[:40]} overflows float64")
    return value


def _int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise JsonLimitError(f"integer of {len(text)} digits is out of range")
    return int(text)


def _constant(text: str) -> Any:
    raise JsonLimitError(f"non-finite number {text}")


def loads(text: str | bytes, max_depth: int = MAX_DEPTH) -> Any:
    """Parse; raises ``JsonLimitError`` (a ValueError) for anything beyond the limits."""
    try:
        doc = json.loads(text, parse_float=_float, parse_int=_int, parse_constant=_constant)
    except RecursionError as exc:
        raise JsonLimitError("nested too deeply") from exc
    _check_depth(doc, max_depth)
    return doc


def _check_depth(doc: Any, max_depth: int) -> None:
    stack: list[tuple[Any, int]] = [(doc, 1)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, dict):
            children = list(node.values())
        elif isinstance(node, list):
            children = node
        else:
            continue
        if depth > max_depth:
            raise JsonLimitError(f"nested deeper than {max_depth} levels")
        stack.extend((c, depth + 1) for c in children if isinstance(c, (dict, list)))
