"""The delta from the base in half precision: IEEE binary16 (``f16``) or bfloat16
(``bf16``, float32's exponent range with 8 bits of mantissa)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from ..errors import FedrcError
from .base import Codec, Decoder, Encoded, StoredForm, check_finite, numel_of, take

if TYPE_CHECKING:
    import torch


@dataclass(frozen=True)
class _Half(Codec):
    dtype_name: ClassVar[str] = "float16"

    @property
    def dtype(self) -> torch.dtype:
        import torch

        return getattr(torch, self.dtype_name)

    def encode(self, name: str, delta: torch.Tensor) -> Encoded:
        import torch

        t = delta.detach().float().flatten().to(self.dtype)
        if t.numel() and not bool(torch.isfinite(t).all()):
            raise FedrcError(f"{name}: the delta does not fit {self.name} (a value beyond "
                             f"{torch.finfo(self.dtype).max:g}); choose bf16")
        return Encoded({name: t})

    def decoder(self, name: str, stored: StoredForm, shape: tuple[int, ...]) -> Decoder:
        take(stored, name, (self.dtype,), numel_of(shape))
        return Widened(name, stored)


@dataclass(frozen=True)
class Widened(Decoder):
    """A delta stored as values of another float dtype (checked finite as read), widened
    to float32 exactly."""

    name: str
    stored: StoredForm

    def delta_into(self, lo: int, hi: int, out: torch.Tensor) -> torch.Tensor:
        out = out[:max(hi - lo, 0)].copy_(self.stored.read(self.name, lo, hi))
        check_finite(out, self.name)  # widened exactly: finite as stored iff as float32
        return out


@dataclass(frozen=True)
class F16(_Half):
    name: ClassVar[str] = "f16"
    summary: ClassVar[str] = "the delta in IEEE half precision (2 bytes a weight)"


@dataclass(frozen=True)
class BF16(_Half):
    name: ClassVar[str] = "bf16"
    summary: ClassVar[str] = "the delta in bfloat16 (2 bytes a weight, float32's range)"
    dtype_name: ClassVar[str] = "bfloat16"
