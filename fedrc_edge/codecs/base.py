"""What every update codec declares: its name, its parameters with ranges, how it turns a
float32 delta from the base into stored tensors and back, and what a stored tensor must
satisfy before it is decoded (formats/codecs.md).

A codec is one subclass of `Codec` (as the strategies are). It acts on one tensor's delta
at a time, flattened in row-major order: ``encode`` returns the named tensors to store
(the payload under the tensor's own name, side tensors under
``__fedrc_codec__/NAME/PART``) and ``decode`` checks them against the spec and returns the
delta. Error feedback (Lin et al., ICLR 2018) is the codec-independent `compress`: what a
round's encoding dropped is carried to the next round's delta.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

from ..errors import FedrcError, UsageError
from ..strategies.params import Param

if TYPE_CHECKING:
    import torch

SIDE_PREFIX = "__fedrc_codec__/"
Stored = dict[str, "torch.Tensor"]


def side_name(name: str, part: str) -> str:
    """The stored name of a side tensor (scales, indices) of model tensor ``name``."""
    return f"{SIDE_PREFIX}{name}/{part}"


def side_owner(stored: str) -> str | None:
    """The model tensor a stored side tensor belongs to (``side_name``'s inverse); None for
    a name that is not a side tensor's."""
    if not stored.startswith(SIDE_PREFIX) or "/" not in stored[len(SIDE_PREFIX):]:
        return None
    return stored[len(SIDE_PREFIX):].rsplit("/", 1)[0]


def sides_by_owner(names: Iterable[str]) -> dict[str, list[str]]:
    """Stored names grouped by the model tensor whose side tensors they are, in one pass
    (a reader looks each tensor's sides up, not every name for each tensor)."""
    out: dict[str, list[str]] = {}
    for n in names:
        owner = side_owner(n)
        if owner is not None:
            out.setdefault(owner, []).append(n)
    return out


class CodecError(FedrcError):
    """A stored tensor that does not decode as its codec's spec says (exit 3). ``kind`` is
    machine-readable (``out-of-range``, ``unsorted``, ``repeated``, ``count``, ``scale``,
    ``layout``, ``dtype``, ``missing``); ``field`` names the stored tensor."""

    def __init__(self, kind: str, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.kind = kind
        self.field = field


@dataclass(frozen=True)
class Encoded:
    """One tensor's stored form and what it costs to ship."""

    tensors: Stored

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.tensors.values())


@dataclass(frozen=True)
class Codec(ABC):
    """An update codec with its parameter values (checked at construction)."""

    values: Mapping[str, float | str] = field(default_factory=dict)
    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    params: ClassVar[tuple[Param, ...]] = ()
    lossless: ClassVar[bool] = False

    def __post_init__(self) -> None:
        known = {p.name: p for p in self.params}
        for k in self.values:
            if k not in known:
                raise UsageError(f"codec {self.name} has no parameter {k!r} (it has: "
                                 f"{', '.join(known) or 'none'})")
        checked = {p.name: p.check(self.values.get(p.name, p.default), f"codec {self.name}")
                   for p in self.params}
        object.__setattr__(self, "values", checked)

    def param(self, name: str) -> float | str:
        return self.values[name]

    def record_params(self) -> dict[str, float | int | str]:
        """Every parameter's value as the header records it (a whole-number parameter as
        an integer: ``block=256``)."""
        whole = {p.name for p in self.params if isinstance(p.default, int)}
        return {k: int(v) if k in whole and isinstance(v, float) else v
                for k, v in self.values.items()}

    def record(self) -> dict[str, object]:
        """The header's record of this codec: its name and every parameter's value."""
        return {"name": self.name, "params": self.record_params()}

    def text(self) -> str:
        """``NAME[:PARAM=VALUE,...]``, as ``--compress`` takes it (``int8:block=256``)."""
        params = ",".join(f"{k}={v}" for k, v in self.record_params().items())
        return f"{self.name}:{params}" if params else self.name

    @abstractmethod
    def encode(self, name: str, delta: torch.Tensor) -> Encoded:
        """The stored tensors of one tensor's delta (formats/codecs.md §2)."""

    @abstractmethod
    def decode(self, name: str, stored: Mapping[str, torch.Tensor],
               shape: tuple[int, ...]) -> torch.Tensor:
        """The delta of shape ``shape``, after checking the stored form (§3)."""

    def compress(self, name: str, delta: torch.Tensor,
                 carry: torch.Tensor | None) -> tuple[Encoded, torch.Tensor | None]:
        """Error feedback: encode ``delta + carry`` and return, with the stored form, what
        the encoding dropped (the next round's carry; None for a lossless codec)."""
        x = delta.float() if carry is None else delta.float() + carry.float()
        enc = self.encode(name, x)
        if self.lossless:
            return enc, None
        return enc, x - self.decode(name, enc.tensors, tuple(x.shape))


def numel_of(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= d
    return n


def take(stored: Mapping[str, torch.Tensor], key: str, dtypes: tuple[torch.dtype, ...],
         length: int | None) -> torch.Tensor:
    """A stored tensor by name, checked for dtype and (flattened) length."""
    t = stored.get(key)
    if t is None:
        raise CodecError("missing", key, "is not in the file")
    if t.dtype not in dtypes:
        wanted = " or ".join(_dtype_name(d) for d in dtypes)
        raise CodecError("dtype", key, f"is {_dtype_name(t.dtype)}, where the codec stores "
                         f"{wanted}")
    if t.dim() != 1:
        raise CodecError("layout", key, f"has shape {tuple(t.shape)}, where the codec "
                         "stores one dimension")
    if length is not None and t.numel() != length:
        raise CodecError("count", key, f"holds {t.numel()} values, where the tensor's "
                         f"shape needs {length}")
    return t


def _dtype_name(d: torch.dtype) -> str:

    return str(d).removeprefix("torch.")


def check_finite(t: torch.Tensor, key: str) -> None:
    import torch

    if t.numel() and not bool(torch.isfinite(t.float()).all()):
        raise CodecError("non-finite", key, "holds a value that is not finite")
