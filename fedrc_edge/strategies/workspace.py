"""Buffers lent to one aggregation after another: the merge aggregates a model in pieces,
each piece a node aggregation of its own, and fresh buffers a piece cost the kernel's
zeroing of their pages (half the widening copies of a 2-edge merge; nearly all the page
faults of a median merge's ordering). A borrowed buffer's contents are valid until the next
borrower of the same slot writes it, so results taken from a workspace are used (written,
copied) before the next piece starts.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .ordering import Scratch

if TYPE_CHECKING:
    import torch


class Workspace:
    """Tensor buffers by slot and dtype, and the ordering's arrays (``ordering``), reused
    for as long as the workspace lives (one merge)."""

    def __init__(self) -> None:
        self._buffers: dict[tuple[int, torch.dtype], torch.Tensor] = {}
        self.ordering = Scratch()

    def borrow(self, slot: int, shape: tuple[int, ...] | torch.Size, dtype: torch.dtype
               ) -> torch.Tensor:
        """An uninitialised tensor of ``shape`` and ``dtype``, the storage of ``slot``."""
        import torch

        n = math.prod(shape)
        buf = self._buffers.get((slot, dtype))
        if buf is None or buf.numel() < n:
            buf = self._buffers[(slot, dtype)] = torch.empty(n, dtype=dtype)
        part = buf[:n]
        return part if len(shape) == 1 else part.view(shape)
