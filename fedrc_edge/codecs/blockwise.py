"""``int8``: the delta, flattened, cut into blocks of ``block`` consecutive values (the last
one shorter); each block stored as signed bytes ``q`` with one float32 scale ``s``, the
value ``q * s`` (s = the block's largest magnitude / 127; 1 for a block of zeros), as
NVIDIA FLARE's blockwise8 filter and bitsandbytes' blockwise quantization do."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from ..errors import UsageError
from ..strategies.params import Param
from .base import Codec, CodecError, Encoded, check_finite, numel_of, side_name, take

if TYPE_CHECKING:
    import torch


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

    def decode(self, name: str, stored: Mapping[str, torch.Tensor],
               shape: tuple[int, ...]) -> torch.Tensor:
        import torch

        n, b = numel_of(shape), self.block
        q = take(stored, name, (torch.int8,), n)
        key = side_name(name, "scales")
        scale = take(stored, key, (torch.float32,), None)
        if scale.numel() != blocks(n, b):
            raise CodecError("layout", key, f"holds {scale.numel()} scales, where "
                             f"{n} values in blocks of {b} need {blocks(n, b)}")
        check_finite(scale, key)
        if scale.numel() and not bool((scale > 0).all()):
            raise CodecError("scale", key, "holds a scale that is not positive")
        out = q.float()  # each value times its block's scale, in place
        full = n // b
        out[:full * b].view(full, b).mul_(scale[:full, None])
        if full * b < n:
            out[full * b:].mul_(scale[full])
        return out.reshape(shape)
