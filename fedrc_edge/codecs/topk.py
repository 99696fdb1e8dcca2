"""``topk``: the ``k`` fraction of the delta's values largest in magnitude (at least one
of a non-empty tensor), as Deep Gradient Compression sends them (Lin et al., ICLR 2018):
their flat indices, strictly increasing (int32, or int64 for a tensor of 2^31 values or
more), and their values in f16 or in int8 with one
float32 scale. The rest is carried to the next round by error feedback
(`Codec.compress`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from ..strategies.params import Param
from .base import (
    Changed,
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


def kept(numel: int, k: float) -> int:
    """How many values a tensor of ``numel`` keeps: ceil(k * numel), at least 1 (0 for an
    empty tensor)."""
    return 0 if numel == 0 else min(numel, max(1, math.ceil(k * numel)))


@dataclass(frozen=True)
class TopK(Codec):
    name: ClassVar[str] = "topk"
    summary: ClassVar[str] = "the largest-magnitude fraction k of the delta, with error " \
                             "feedback"
    params: ClassVar[tuple[Param, ...]] = (
        Param("k", 0.01, "the fraction of each tensor's values sent", 0.0, 1.0,
              low_open=True),
        Param("values", "f16", "how the kept values are stored", choices=("f16", "int8")),
    )

    def encode(self, name: str, delta: torch.Tensor) -> Encoded:
        import torch

        x = delta.detach().float().flatten()
        m = kept(x.numel(), float(self.values["k"]))
        idx = torch.topk(x.abs(), m, sorted=False).indices.sort().values if m else \
            torch.zeros(0, dtype=torch.int64)
        v = x[idx]
        wide = x.numel() > 2 ** 31 - 1
        out = {side_name(name, "indices"): idx.to(torch.int64 if wide else torch.int32)}
        if self.values["values"] == "f16":
            out[name] = v.to(torch.float16)
        else:
            peak = float(v.abs().max()) if m else 0.0
            scale = torch.tensor([peak / 127.0 if peak > 0 else 1.0])
            out[name] = torch.round(v / scale).clamp_(-127, 127).to(torch.int8)
            out[side_name(name, "scale")] = scale
        return Encoded(out)

    def _layout(self, name: str, stored: StoredForm, m: int) -> None:
        import torch

        take(stored, side_name(name, "indices"), (torch.int32, torch.int64), m)
        if self.values["values"] == "f16":
            take(stored, name, (torch.float16,), m)
        else:
            take(stored, side_name(name, "scale"), (torch.float32,), 1)
            take(stored, name, (torch.int8,), m)

    def decoder(self, name: str, stored: StoredForm, shape: tuple[int, ...]) -> Decoder:

        n = numel_of(shape)
        m = kept(n, float(self.values["k"]))
        ikey = side_name(name, "indices")
        self._layout(name, stored, m)
        idx = stored.read(ikey, 0, m).long().clone()  # .long() of int64 is no copy
        if m:
            lo, hi = int(idx.min()), int(idx.max())
            if lo < 0 or hi >= n:
                raise CodecError("out-of-range", ikey, f"holds index {lo if lo < 0 else hi}"
                                 f", outside 0..{n - 1}")
            step = idx[1:] - idx[:-1]
            if bool((step == 0).any()):
                raise CodecError("repeated", ikey, "holds an index twice")
            if bool((step < 0).any()):
                raise CodecError("unsorted", ikey, "is not in increasing order")
        if self.values["values"] == "f16":
            v = stored.read(name, 0, m).float()
            check_finite(v, name)
        else:
            skey = side_name(name, "scale")
            scale = stored.read(skey, 0, 1).clone()
            check_finite(scale, skey)
            if not float(scale[0]) > 0:
                raise CodecError("scale", skey, "is not positive")
            v = stored.read(name, 0, m).float() * scale[0]
        return _TopKDecoder(idx, v)

    def rows_decoder(self, name: str, stored: Sequence[StoredForm], shape: tuple[int, ...],
                     workspace: Workspace) -> RowsDecoder | None:
        import torch

        n = numel_of(shape)
        m, rows = kept(n, float(self.values["k"])), len(stored)
        try:
            for s in stored:
                self._layout(name, s, m)
        except CodecError:
            return None
        idx = _side_by_side(stored, side_name(name, "indices"), m).long()
        v = _side_by_side(stored, name, m).float()
        if m and (int(idx.min()) < 0 or int(idx.max()) >= n
                  or bool((idx[:, 1:] <= idx[:, :-1]).any())):
            return None
        if self.values["values"] == "int8":
            scale = torch.empty((rows, 1))
            for s, row in zip(stored, scale, strict=True):
                s.read(side_name(name, "scale"), 0, 1, into=row)
            if not bool(((scale > 0) & (scale < math.inf)).all()):  # NaN is not > 0
                return None
            v.mul_(scale)  # each value times its contribution's scale, as ``decoder``'s
        elif m and not bool(torch.isfinite(v).all()):
            return None
        return _TopKRows(idx, v, n, torch.arange(rows).view(rows, 1).expand(rows, m),
                         workspace)


def _side_by_side(stored: Sequence[StoredForm], key: str, m: int) -> torch.Tensor:
    """Stored tensor ``key`` (``m`` values, its layout checked) of every contribution, a
    row each, read straight into one tensor where they share a dtype (indices may be
    int32 in one and int64 in another: then each is widened to int64)."""
    import torch

    dtypes = []
    for s in stored:
        meta = s.meta(key)
        assert meta is not None  # ``_layout`` checked it
        dtypes.append(meta[0])
    dtype = dtypes[0] if len(set(dtypes)) == 1 else torch.int64
    out = torch.empty((len(stored), m), dtype=dtype)
    for s, row, own in zip(stored, out, dtypes, strict=True):
        if own == dtype:
            s.read(key, 0, m, into=row)
        else:
            row.copy_(s.read(key, 0, m))
    return out


@dataclass(frozen=True)
class _TopKRows(RowsDecoder):
    """Every contribution's kept values and indices, read and checked whole: a range is
    the base's values in every row at once (plus zero), then the kept values of all rows
    added to their base values and scattered in one operation each (a row's kept values
    in a range are one run of its sorted indices: ``searchsorted`` finds them)."""

    idx: torch.Tensor  # int64, (rows, m), each row strictly increasing
    v: torch.Tensor  # float32, (rows, m)
    n: int
    owner: torch.Tensor  # each entry's row
    workspace: Workspace  # the map of a range's positions to their column (``changed``)

    def values_into(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
                    ) -> torch.Tensor:
        import torch

        width = hi - lo
        torch.add(start.expand(out.shape), 0.0, out=out)
        at, v, row, _ = self._kept(lo, hi)
        out.view(-1).scatter_(0, row * width + at, start[at] + v)
        return out

    def _kept(self, lo: int, hi: int
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[list[int]] | None]:
        """Every row's kept values in [lo, hi), the rows one after another: their positions
        (relative to ``lo``), the values, their rows; and each row's run [a, b) of kept
        values (None for the whole tensor: every one)."""
        import torch

        if lo == 0 and hi == self.n:  # the whole tensor in one piece
            return self.idx.reshape(-1), self.v.reshape(-1), self.owner.reshape(-1), None
        runs = torch.searchsorted(self.idx, torch.tensor([[lo, hi]]).expand(
            len(self.idx), 2).contiguous()).tolist()
        at = torch.cat([i[a:b] for i, (a, b) in zip(self.idx, runs, strict=True)]).sub_(lo)
        v = torch.cat([x[a:b] for x, (a, b) in zip(self.v, runs, strict=True)])
        row = torch.cat([r[a:b] for r, (a, b) in zip(self.owner, runs, strict=True)])
        return at, v, row, runs

    def row(self, i: int) -> Decoder:
        return _TopKDecoder(self.idx[i], self.v[i])

    def changed(self, lo: int, hi: int, start: torch.Tensor) -> Changed | None:
        """Every row's kept positions in the range, side by side (a position two rows
        keep appears twice), and a row a contribution of its values there: the base's
        plus zero, and at each position it keeps its base's plus its delta. A position's
        values are gathered in the column of one of its appearances (a map of the range
        to an appearance, the last one written: whichever it is), and the other
        appearances are given that column. None where the rows keep more than a third of
        the range between them (a large k): the values, a row a contribution, would
        outgrow the rows of dense values they stand for."""
        import torch

        rows, width = len(self.idx), hi - lo
        at, kept, owner, runs = self._kept(lo, hi)
        n = len(at)
        if 3 * n > width:
            return None
        squares = (self.v * self.v).sum(dim=1).tolist() if runs is None else [
            float(torch.dot(x[a:b], x[a:b])) for x, (a, b) in zip(self.v, runs, strict=True)]
        column = self.workspace.borrow(101, (width,), torch.int64)
        column.index_copy_(0, at, torch.arange(n))
        column = column.index_select(0, at)  # each appearance's column: its position's
        base = start.index_select(0, at)
        values = base.add(0.0).expand(rows, n).contiguous()
        values.view(-1).index_copy_(0, owner * n + column, base.add_(kept))
        return Changed(at, values, squares, column)


@dataclass(frozen=True)
class _TopKDecoder(Decoder):
    """The kept values and their indices, read and checked whole (a k fraction of the
    tensor); a range is zeros with the kept values of its indices."""

    idx: torch.Tensor  # int64, strictly increasing
    v: torch.Tensor  # float32

    def _within(self, lo: int, hi: int) -> tuple[int, int]:
        import torch

        bounds = torch.searchsorted(self.idx, torch.tensor([lo, hi]))
        return int(bounds[0]), int(bounds[1])

    def delta_into(self, lo: int, hi: int, out: torch.Tensor) -> torch.Tensor:
        out = out[:max(hi - lo, 0)].zero_()
        a, b = self._within(lo, hi)
        out[self.idx[a:b] - lo] = self.v[a:b]
        return out

    def value_into(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
                   ) -> torch.Tensor:
        out = out[:max(hi - lo, 0)]
        self._value(lo, hi, start, out)
        return out

    def value_and_norm_into(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
                            ) -> float:
        import torch

        a, b = self._value(lo, hi, start, out[:max(hi - lo, 0)])
        kept = self.v[a:b]
        return float(torch.dot(kept, kept))

    def _value(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
               ) -> tuple[int, int]:
        """The value of [lo, hi) into ``out``: start + 0.0 where the delta is zero (-0.0 +
        0.0 is +0.0, as the dense sum has it), the kept values added to the base's; returns
        the run of kept values they are."""
        import torch

        torch.add(start, 0.0, out=out)
        a, b = self._within(lo, hi)
        if a < b:
            at = self.idx[a:b] - lo
            out.scatter_(0, at, start[at] + self.v[a:b])
        return a, b
