"""``int8``: the delta, flattened, cut into blocks of ``block`` consecutive values (the last
one shorter); each block stored as signed bytes ``q`` with one float32 scale ``s``, the
value ``q * s`` (s = the block's largest magnitude / 127; 1 for a block of zeros), as
NVIDIA FLARE's blockwise8 filter and bitsandbytes' blockwise quantization do."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from ..errors import UsageError
from ..strategies.params import Param
from .base import (
    Codec,
    CodecError,
    Decoder,
    Encoded,
    RowsDecoder,
    StoredForm,
    check_finite,
    numel_of,
    side_name,
    take,
)

if TYPE_CHECKING:
    import torch

    from ..strategies.workspace import Workspace


def blocks(numel: int, block: int) -> int:
    return -(-numel // block)


@dataclass(frozen=True)
class Int8(Codec):
    name: ClassVar[str] = "int8"
    summary: ClassVar[str] = "blockwise int8: one signed byte a weight and a float32 " \
                             "scale a block"
    params: ClassVar[tuple[Param, ...]] = (
        Param("block", 256, "values a float32 scale covers (an integer)", 1, 2 ** 24),)

    @property
    def block(self) -> int:
        return int(float(self.values["block"]))

    def __post_init__(self) -> None:
        super().__post_init__()
        if float(self.values["block"]) != int(float(self.values["block"])):
            raise UsageError(f"codec int8 parameter block must be an integer, not "
                             f"{self.values['block']!r}")

    def encode(self, name: str, delta: torch.Tensor) -> Encoded:
        import torch

        x = delta.detach().float().flatten()
        b, n = self.block, x.numel()
        nb = blocks(n, b)
        padded = torch.zeros(nb * b)
        padded[:n] = x
        view = padded.view(nb, b)
        peak = view.abs().amax(dim=1) if nb else torch.zeros(0)
        scale = torch.where(peak > 0, peak / 127.0, torch.ones_like(peak))
        q = torch.round(view / scale[:, None]).clamp_(-127, 127).to(torch.int8)
        return Encoded({name: q.flatten()[:n].clone(), side_name(name, "scales"): scale})

    def _layout(self, name: str, stored: StoredForm, n: int) -> int:
        """The payload's and the scales' layout checked from the header; the block count."""
        import torch

        b = self.block
        take(stored, name, (torch.int8,), n)
        key = side_name(name, "scales")
        count = take(stored, key, (torch.float32,), None)
        if count != blocks(n, b):
            raise CodecError("layout", key, f"holds {count} scales, where "
                             f"{n} values in blocks of {b} need {blocks(n, b)}")
        return count

    def decoder(self, name: str, stored: StoredForm, shape: tuple[int, ...]) -> Decoder:
        import torch

        nb = self._layout(name, stored, numel_of(shape))
        key = side_name(name, "scales")
        scale = stored.read(key, 0, nb, into=torch.empty(nb))
        check_finite(scale, key)
        if nb and not bool((scale > 0).all()):
            raise CodecError("scale", key, "holds a scale that is not positive")
        return _Int8Decoder(name, stored, self.block, scale)

    def rows_decoder(self, name: str, stored: Sequence[StoredForm], shape: tuple[int, ...],
                     workspace: Workspace) -> RowsDecoder | None:
        import torch

        n = numel_of(shape)
        try:
            nb = max(self._layout(name, s, n) for s in stored)  # one count: the same n, block
        except CodecError:
            return None
        scales = torch.empty((len(stored), nb))
        for s, row in zip(stored, scales, strict=True):
            s.read(side_name(name, "scales"), 0, nb, into=row)
        if not bool(((scales > 0) & (scales < math.inf)).all()):  # NaN is not > 0
            return None
        return _Int8Rows(name, list(stored), self.block, scales, workspace)


def _times_scales(out: torch.Tensor, scale: torch.Tensor, lo: int, block: int) -> None:
    """``out`` (rows of the values [lo, lo + columns) of a tensor, as float32) times each
    value's block's scale, in place; ``scale``: rows of every block's scale."""
    b, n = block, out.shape[-1]
    if not n:
        return
    first = lo // b
    head = min(n, (first + 1) * b - lo) if lo % b else 0  # the first block's rest
    if head:
        out[..., :head].mul_(scale[..., first:first + 1])
    full = (n - head) // b
    at = first + (1 if head else 0)
    rows = out.shape[:-1]
    out[..., head:head + full * b].view(*rows, full, b).mul_(scale[..., at:at + full, None])
    if head + full * b < n:
        out[..., head + full * b:].mul_(scale[..., at + full:at + full + 1])


@dataclass(frozen=True)
class _Int8Decoder(Decoder):
    """Its scales read and checked whole (finite, positive; a 1/block fraction of the
    tensor) when made; a range's bytes read as it is decoded: each value times its
    block's scale in float32."""

    name: str
    stored: StoredForm
    block: int
    scale: torch.Tensor

    def delta_into(self, lo: int, hi: int, out: torch.Tensor) -> torch.Tensor:
        out = out[:max(hi - lo, 0)]
        if hi > lo:
            out.copy_(self.stored.read(self.name, lo, hi))
            _times_scales(out, self.scale, lo, self.block)
        return out


@dataclass(frozen=True)
class _Int8Rows(RowsDecoder):
    """Every contribution's bytes of a range read side by side, then one operation each
    for the widening, the scales and the base."""

    name: str
    stored: list[StoredForm]
    block: int
    scales: torch.Tensor  # a row a contribution
    workspace: Workspace

    def values_into(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
                    ) -> torch.Tensor:
        self._deltas_into(lo, hi, out)
        return out.add_(start)

    def values_and_norms_into(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
                              ) -> list[float]:
        import torch

        self._deltas_into(lo, hi, out)
        squares = [float(torch.dot(row, row)) for row in out]
        out.add_(start)
        return squares

    def _deltas_into(self, lo: int, hi: int, out: torch.Tensor) -> None:
        import torch

        q = self.workspace.borrow(100, (len(self.stored), hi - lo), torch.int8)
        for s, row in zip(self.stored, q, strict=True):
            s.read(self.name, lo, hi, into=row)
        out.copy_(q)
        _times_scales(out, self.scales, lo, self.block)

    def row(self, i: int) -> Decoder:
        return _Int8Decoder(self.name, self.stored[i], self.block, self.scales[i])
