"""Per coordinate, a few children's values in order (pure math): what the coordinate-wise
robust rules (median, trimmed mean) need of every piece of every tensor.

A piece holds a few children's values (rows) for 262,144 coordinates (columns). Sorting
262,144 short rows one by one, as ``torch.sort`` or NumPy's sort of the transposed piece
do, is mostly per-row overhead: 35–80 ms a piece of 8 children, 10 times the rest of the
merge. A sorting network orders every column at once instead: a fixed sequence of
compare-exchanges between two rows (Batcher's odd–even merge sort: 19 for 8 rows), each a
vectorised minimum and maximum of two whole rows. No library offers a column-wise sorting
network; ``torch.sort`` along the short dimension is the row-by-row sort above, hence this
module. The columns go in blocks (``BLOCK``), so that a block's rows stay in cache through
the network and the rules' sums, and every buffer is reused from block to block.

The rows are compared as int64 keys that sort as the values do, with the child's index in
their low half: keys are distinct, so the network's order is the stable one (ties, -0 and
+0 among them, in the children's order) whatever the network. Each half is written and
read as an int32 view of the keys (no widening casts: a key's value half is the float32's
bits mapped to signed order, its child half the index), and each row's last exchange
writes into the ordered block itself. The keys hold float32's order; pieces of float64
values, and more children than ``MAX_KEYED``, go to ``torch.sort`` (stable) along the
children.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from functools import cache
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from typing import TypeAlias

    import numpy as np
    import torch

    Rows: TypeAlias = Sequence[torch.Tensor] | torch.Tensor  # a row of values a child

MAX_KEYED = 256  # children the network orders (beyond, its size outgrows torch.sort's)
BLOCK = 16384  # columns ordered at once (8 children's keys: 1 MiB)
_FLIP = 0x7FFFFFFF  # a float32's magnitude bits
_VALUE, _CHILD = (1, 0) if sys.byteorder == "little" else (0, 1)  # int32 halves of a key


class Ranks:
    """One block of columns, each column's children in order: rank r is the r-th smallest
    value of every column. Valid until the next block (its arrays are reused)."""

    def __init__(self, keys: np.ndarray | None, ordered: np.ndarray | None = None,
                 children: np.ndarray | None = None, scratch: Scratch | None = None
                 ) -> None:
        self._keys, self._ordered, self._children = keys, ordered, children
        self._scratch = scratch

    def children(self, lo: int = 0, hi: int | None = None) -> np.ndarray:
        """Which child holds each of ranks [lo, hi) (ranks x columns, int64)."""
        import numpy as np

        if self._keys is None:
            assert self._children is not None
            return self._children[lo:hi]
        return _half(self._keys[lo:hi], _CHILD).astype(np.int64)

    def weights(self, w: np.ndarray, lo: int = 0, hi: int | None = None) -> np.ndarray:
        """The weights ``w`` (one a child) of ranks [lo, hi), float64 (ranks x columns)."""
        import numpy as np

        if self._keys is None:
            return np.take(w, self.children(lo, hi))
        keys = self._keys[lo:hi]
        assert self._scratch is not None  # keyed ranks always come with their arrays
        # every index is a child's (in range): NumPy's checking mode doubles the time
        return np.take(w, _half(keys, _CHILD), mode="clip",
                       out=self._scratch.take("weight", keys.shape, np.float64))

    def values(self, lo: int = 0, hi: int | None = None) -> np.ndarray:
        """Ranks [lo, hi) as float64 (ranks x columns)."""
        if self._keys is not None:
            return _decoded(self._keys[lo:hi])
        assert self._ordered is not None
        return self._ordered[lo:hi]

    def pick(self, rank: np.ndarray) -> np.ndarray:
        """Each column's value at its own rank (``rank``: one integer a column), float64."""
        if self._keys is not None:
            return _decoded(at_rank(self._keys, rank))
        assert self._ordered is not None
        return at_rank(self._ordered, rank)


def at_rank(rows: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """``rows[rank[c], c]`` for every column c (NumPy's ``take_along_axis`` without its
    per-call overhead, which a block's few microseconds of work cannot carry)."""
    import numpy as np

    width = rows.shape[1]
    flat = rank.astype(np.int64) * width
    flat += np.arange(width)
    return np.take(rows.reshape(-1), flat, mode="clip")


def column_map(values: Rows, rule: Callable[[Ranks], np.ndarray],
               block: int = BLOCK, scratch: Scratch | None = None) -> np.ndarray:
    """``rule`` of every column of ``values`` (one row of coordinates a child: a list of
    equal-length tensors, or a children x coordinates tensor), given the column's children
    in order: one float64 a coordinate, a block of columns at a time. Rows of one float
    dtype of at most 32 bits are ordered as they are; others as float64. The result and
    the work arrays are ``scratch``'s (lent by a caller that calls again: the result is
    then valid until the next call with it), else fresh."""
    import numpy as np
    import torch

    rows = list(values)
    n, width = len(rows), rows[0].numel()
    scratch = Scratch() if scratch is None else scratch
    out = scratch.take("out", (width,), np.float64)
    keyed = len({r.dtype for r in rows}) == 1 and n <= MAX_KEYED and \
        rows[0].dtype in (torch.float32, torch.float16, torch.bfloat16)
    source = [r.float().numpy() if keyed else r.double().numpy() for r in rows]
    for a in range(0, width, block):
        b = min(width, a + block)
        part = [r[a:b] for r in source]
        out[a:b] = rule(_keyed(part, scratch) if keyed else _sorted(np.stack(part)))
    return out


class Scratch:
    """Arrays reused from block to block (and from call to call, when lent): fresh arrays
    of a block's size each cost the kernel's page faults (about as much as the work on
    them). One thread's at a time."""

    def __init__(self) -> None:
        self._flat: dict[str, np.ndarray] = {}

    def take(self, name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        import numpy as np

        size = 1
        for d in shape:
            size *= d
        flat = self._flat.get(name)
        if flat is None or flat.size < size or flat.dtype != dtype:
            flat = self._flat[name] = np.empty(size, dtype)
        return flat[:size].reshape(shape)


def _keyed(v: list[np.ndarray], scratch: Scratch) -> Ranks:
    """A block of float32 values (one row a child) ordered by the network over their keys:
    float32's bits mapped so that signed integer order is the values' order (negative
    values' magnitude bits flipped) in the value half, the child's index in the other."""
    import numpy as np

    n, w = len(v), len(v[0])
    f = scratch.take("bits", (n, w), np.float32)
    sign = scratch.take("sign", (n, w), np.int32)
    for r, row in enumerate(v):
        np.add(row, np.float32(0.0), out=f[r])  # -0 becomes +0
    bits = f.view(np.int32)
    np.right_shift(bits, 31, out=sign)
    np.bitwise_and(sign, _FLIP, out=sign)
    keys = scratch.take("keys", (n, w), np.int64)
    np.bitwise_xor(bits, sign, out=_half(keys, _VALUE))
    _half(keys, _CHILD)[...] = np.arange(n, dtype=np.int32)[:, None]
    if n == 1:
        return Ranks(keys, scratch=scratch)
    ordered = scratch.take("ordered", (n, w), np.int64)
    rows = list(keys)
    spare = scratch.take("spare", (w,), np.int64)
    network = batcher_network(n)
    last = _last_exchanges(n)
    for k, (i, j) in enumerate(network):
        low = ordered[i] if last[i] == k else spare
        np.minimum(rows[i], rows[j], out=low)
        np.maximum(rows[i], rows[j], out=ordered[j] if last[j] == k else rows[j])
        if last[i] != k:
            rows[i], spare = spare, rows[i]
    return Ranks(ordered, scratch=scratch)


def _half(keys: np.ndarray, which: int) -> np.ndarray:
    """The value or the child half of every key (an int32 view: no copy)."""
    import numpy as np

    return keys.view(np.int32)[..., which::2]


@cache
def _last_exchanges(n: int) -> tuple[int, ...]:
    """For each row, the index of the network's last exchange that writes it."""
    last = [0] * n
    for k, pair in enumerate(batcher_network(n)):
        for row in pair:
            last[row] = k
    return tuple(last)


def _sorted(block: np.ndarray) -> Ranks:
    """A block of values the keys cannot order (float64, or too many children), by
    ``torch.sort`` (stable)."""
    import torch

    ordered, idx = torch.sort(torch.from_numpy(block) + 0.0, dim=0, stable=True)
    return Ranks(None, ordered.numpy(), idx.numpy())


def _decoded(keys: np.ndarray) -> np.ndarray:
    """The float64 values that a block's keys encode."""
    import numpy as np

    bits = _half(keys, _VALUE).copy()
    bits ^= (bits >> 31) & _FLIP
    return bits.view(np.float32).astype(np.float64)


@cache
def batcher_network(n: int) -> tuple[tuple[int, int], ...]:
    """The compare-exchanges (i < j: the smaller value to row i) of Batcher's odd–even
    merge sort for ``n`` rows: the network of the next power of two, less the exchanges
    with a row past ``n`` (rows of +infinity, which never move)."""
    out = []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        out.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return tuple(out)
