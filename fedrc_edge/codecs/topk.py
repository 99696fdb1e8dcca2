"""``topk``: the ``k`` fraction of the delta's values largest in magnitude (at least one
of a non-empty tensor), as Deep Gradient Compression sends them (Lin et al., ICLR 2018):
their flat indices, strictly increasing (int32, or int64 for a tensor of 2^31 values or
more), and their values in f16 or in int8 with one
float32 scale. The rest is carried to the next round by error feedback
(`Codec.compress`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from ..strategies.params import Param
from .base import Codec, CodecError, Encoded, check_finite, numel_of, side_name, take

if TYPE_CHECKING:
    import torch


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

    def decode(self, name: str, stored: Mapping[str, torch.Tensor],
               shape: tuple[int, ...]) -> torch.Tensor:
        import torch

        n = numel_of(shape)
        m = kept(n, float(self.values["k"]))
        ikey = side_name(name, "indices")
        idx = take(stored, ikey, (torch.int32, torch.int64), m).long()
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
            v = take(stored, name, (torch.float16,), m).float()
            check_finite(v, name)
        else:
            skey = side_name(name, "scale")
            scale = take(stored, skey, (torch.float32,), 1)
            check_finite(scale, skey)
            if not float(scale[0]) > 0:
                raise CodecError("scale", skey, "is not positive")
            v = take(stored, name, (torch.int8,), m).float() * scale[0]
        out = torch.zeros(n)
        out[idx] = v
        return out.reshape(shape)
