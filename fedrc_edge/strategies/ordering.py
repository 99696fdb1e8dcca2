"""Per coordinate, a few children's values in order (pure math): what the coordinate-wise
robust rules (median, trimmed mean) need of every piece of every tensor.

``torch.sort`` of a piece's 262,144 rows of a few values each costs about 50 ms for 8
children, 8 times the rest of the merge, most of it per-row overhead. NumPy sorts such
rows with vectorised sorting kernels several times as fast, but gives no stable argsort at
that speed; so each value becomes one int64 key that sorts as the value does, with the
child's index in its low bits (ties, -0 and +0 among them, broken by the child's index),
the keys are sorted in place, and values and children are decoded from them. The keys
hold float32's order: values of another dtype (float64 tensors), and fewer children than
``MIN_KEYED``, go to ``torch.sort``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

_INDEX_BITS = 8
MAX_KEYED = 1 << _INDEX_BITS  # children the keys can number
# below this many children torch.sort's rows are short enough to be the faster (measured
# 2026-12-18 on a piece of 262,144 coordinates: median 20 ms against 32 ms at 2 children,
# the same at 5, 55 ms against 79 ms at 8)
MIN_KEYED = 6


def sort_rows(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``values`` (children x coordinates) as rows of coordinates (coordinates x
    children) sorted along each row, in float64, and which child each sorted value came
    from (int64); equal values in the children's order."""
    import numpy as np
    import torch

    n = values.shape[0]
    if values.dtype not in (torch.float32, torch.float16, torch.bfloat16) \
            or not MIN_KEYED <= n <= MAX_KEYED:
        ordered, idx = torch.sort(values.double().T.contiguous(), dim=1, stable=True)
        return ordered, idx
    rows = np.ascontiguousarray(values.float().numpy().T) + np.float32(0.0)  # -0 is +0
    bits = rows.view(np.int32)
    flip = np.int32(0x7FFFFFFF)
    keys = (bits ^ ((bits >> 31) & flip)).astype(np.int64) << _INDEX_BITS
    keys |= np.arange(n, dtype=np.int64)
    keys.sort(axis=1)
    back = (keys >> _INDEX_BITS).astype(np.int32)
    back ^= (back >> 31) & flip
    return (torch.from_numpy(back.view(np.float32).astype(np.float64)),
            torch.from_numpy(keys & (MAX_KEYED - 1)))
