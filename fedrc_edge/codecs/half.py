"""The delta from the base in half precision: IEEE binary16 (``f16``) or bfloat16
(``bf16``, float32's exponent range with 8 bits of mantissa)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from ..errors import FedrcError
from .base import Codec, Encoded, check_finite, numel_of, take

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

    def decode(self, name: str, stored: Mapping[str, torch.Tensor],
               shape: tuple[int, ...]) -> torch.Tensor:
        t = take(stored, name, (self.dtype,), numel_of(shape))
        check_finite(t, name)
        return t.float().reshape(shape)


@dataclass(frozen=True)
class F16(_Half):
    name: ClassVar[str] = "f16"
    summary: ClassVar[str] = "the delta in IEEE half precision (2 bytes a weight)"


@dataclass(frozen=True)
class BF16(_Half):
    name: ClassVar[str] = "bf16"
    summary: ClassVar[str] = "the delta in bfloat16 (2 bytes a weight, float32's range)"
    dtype_name: ClassVar[str] = "bfloat16"
