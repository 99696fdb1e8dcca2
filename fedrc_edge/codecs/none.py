"""``none``: today's files, every tensor whole in float32 (the delta is not what is
stored: the model's own values are)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from .base import Codec, Encoded, check_finite, numel_of, take

if TYPE_CHECKING:
    import torch


@dataclass(frozen=True)
class NoCodec(Codec):
    """The identity on the delta: stored as float32 so that ``compress`` round-trips it
    bit for bit (the file itself stores base + delta, as today)."""

    name: ClassVar[str] = "none"
    summary: ClassVar[str] = "the whole model in float32 (today's files)"
    lossless: ClassVar[bool] = True

    def encode(self, name: str, delta: torch.Tensor) -> Encoded:
        return Encoded({name: delta.detach().float().flatten().clone()})

    def decode(self, name: str, stored: Mapping[str, torch.Tensor],
               shape: tuple[int, ...]) -> torch.Tensor:
        import torch

        t = take(stored, name, (torch.float32,), numel_of(shape))
        check_finite(t, name)
        return t.reshape(shape)
