"""``none``: today's files, every tensor whole in float32 (the delta is not what is
stored: the model's own values are)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from .base import Codec, Decoder, Encoded, StoredForm, numel_of, take
from .half import Widened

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

    def decoder(self, name: str, stored: StoredForm, shape: tuple[int, ...]) -> Decoder:
        import torch

        take(stored, name, (torch.float32,), numel_of(shape))
        return Widened(name, stored)
