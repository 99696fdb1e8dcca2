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


def _constant(text: str) -> Any:
    raise JsonLimitError(f"non-finite number {text}")


def loads(text: str | bytes, max_depth: int = MAX_DEPTH) -> Any:
    """Parse; raises ``JsonLimitError`` (a ValueError) for anything beyond the limits.

    Integers are range-checked after the parse, in the walk that checks the nesting (a
    callback for each integer made a safetensors header's parse twice as slow); the
    parse itself bounds them, as ``int`` refuses strings over ``sys.get_int_max_str_digits``
    (4,300 by default)."""
    try:
        doc = json.loads(text, parse_float=_float, parse_constant=_constant)
    except RecursionError as exc:
        raise JsonLimitError("nested too deeply") from exc
    except ValueError as exc:
        if isinstance(exc, json.JSONDecodeError):
            raise
        raise JsonLimitError(f"integer is out of range ({exc})") from exc  # int's own limit
    _check_tree(doc, max_depth)
    return doc


def _check_tree(doc: Any, max_depth: int) -> None:
    """Nesting within ``max_depth`` and every integer within ``MAX_INT_DIGITS`` digits."""
    limit = 10 ** MAX_INT_DIGITS
    stack: list[tuple[Any, int]] = [([doc], 0)]  # the document as the child of a list
    while stack:
        node, depth = stack.pop()
        if depth > max_depth:
            raise JsonLimitError(f"nested deeper than {max_depth} levels")
        for child in (node.values() if type(node) is dict else node):
            t = type(child)
            if t is dict or t is list:
                stack.append((child, depth + 1))
            elif t is int and not -limit < child < limit:
                raise JsonLimitError(f"integer of {len(str(abs(child)))} digits is out of "
                                     "range")
