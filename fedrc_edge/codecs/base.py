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
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Protocol

from ..errors import FedrcError, UsageError
from ..strategies.params import Param

if TYPE_CHECKING:
    import torch

    from ..strategies.workspace import Workspace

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

    def __init__(self, kind: str, field: str, message: str, where: str | None = None) -> None:
        super().__init__(f"{field}: {message}" if where is None else
                         f"{where}: {field}: {message}")
        self.kind, self.field, self.detail, self.where = kind, field, message, where

    def naming(self, where: str) -> CodecError:
        """The same refusal naming the file it was read from (``FILE: FIELD: ...``)."""
        return CodecError(self.kind, self.field, self.detail, where)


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
    def decoder(self, name: str, stored: StoredForm, shape: tuple[int, ...]) -> Decoder:
        """A decoder of one tensor's delta of shape ``shape`` from its stored tensors,
        their layout checked (§3)."""

    def rows_decoder(self, name: str, stored: Sequence[StoredForm], shape: tuple[int, ...],
                     workspace: Workspace) -> RowsDecoder | None:
        """The decoder of one tensor in several contributions at once (the merge's edges),
        every check of ``decoder`` done for all of them together: one operation a piece
        for all edges in place of one an edge (buffers borrowed from ``workspace``, slots
        100 and up). None where the codec has no such path or any check fails: the caller
        then makes each contribution's ``decoder``, whose refusal names its file."""
        return None

    def decode(self, name: str, stored: Mapping[str, torch.Tensor],
               shape: tuple[int, ...]) -> torch.Tensor:
        """The delta of shape ``shape``, after checking the stored form (§3): the decoder's
        whole range."""
        import torch

        n = numel_of(shape)
        dec = self.decoder(name, InMemory(stored), shape)
        return dec.delta_into(0, n, torch.empty(n)).reshape(shape)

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


class StoredForm(Protocol):
    """A tensor's stored tensors as a decoder reads them: each one's dtype and shape from
    the file's header, and a range of its elements (a file read, or a slice of tensors in
    memory). A read is valid until the next read of the same stored tensor: a decoder
    copies what it keeps."""

    def meta(self, key: str) -> tuple[torch.dtype, tuple[int, ...]] | None:
        """The stored tensor's dtype and shape; None when the file has no such tensor."""

    def read(self, key: str, lo: int, hi: int, into: torch.Tensor | None = None
             ) -> torch.Tensor:
        """Elements [lo, hi) of a one-dimensional stored tensor (into ``into``, a
        contiguous tensor of its dtype and ``hi - lo`` values, when given)."""


@dataclass(frozen=True)
class InMemory:
    """Stored tensors held in memory, as a `StoredForm`."""

    tensors: Mapping[str, torch.Tensor]

    def meta(self, key: str) -> tuple[torch.dtype, tuple[int, ...]] | None:
        t = self.tensors.get(key)
        return None if t is None else (t.dtype, tuple(t.shape))

    def read(self, key: str, lo: int, hi: int, into: torch.Tensor | None = None
             ) -> torch.Tensor:
        part = self.tensors[key].reshape(-1)[lo:hi]
        return part if into is None else into.copy_(part)


class Decoder(ABC):
    """One tensor's delta, a range of elements at a time: what the merge reads piece by
    piece (memory: the piece and the codec's side tensors, not the tensor). Its stored
    layout and side tensors (scales, indices) are checked when it is made, before any value
    is decoded; values stored one an element (half precision) as a range reads them."""

    @abstractmethod
    def delta_into(self, lo: int, hi: int, out: torch.Tensor) -> torch.Tensor:
        """Elements [lo, hi) of the decoded delta into ``out`` (float32, ``hi - lo``
        values); returns ``out``."""

    def value_into(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
                   ) -> torch.Tensor:
        """Elements [lo, hi) of the value, ``start`` (the base's same elements) plus the
        delta in float32 (formats/codecs.md §4), into ``out``; returns ``out``."""
        import torch

        self.delta_into(lo, hi, out)
        return torch.add(start, out, out=out)

    def value_and_norm_into(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
                            ) -> float:
        """``value_into``'s value, and the squared norm of the delta's range (a float32
        dot product): the update screen's measure of a compressed contribution, taken
        from its decoded update rather than from the value less the base (which differs
        from it by the float32 rounding of the sum)."""
        import torch

        d = self.delta_into(lo, hi, out)
        sq = float(torch.dot(d, d))
        d.add_(start)
        return sq


class RowsDecoder(ABC):
    """One tensor's delta in several contributions, decoded a range at a time for all of
    them: row ``i`` of the output contribution ``i``'s, bit for bit as its own
    `Decoder.value_into` gives it."""

    @abstractmethod
    def values_into(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
                    ) -> torch.Tensor:
        """Elements [lo, hi) of every contribution's value into the rows of ``out``
        (float32, a row a contribution, ``hi - lo`` columns); returns ``out``."""

    @abstractmethod
    def row(self, i: int) -> Decoder:
        """Contribution ``i``'s decoder alone (checked with the others)."""

    def values_and_norms_into(self, lo: int, hi: int, start: torch.Tensor, out: torch.Tensor
                              ) -> list[float]:
        """``values_into``'s rows, and each row's ``value_and_norm_into`` squared norm."""
        return [self.row(i).value_and_norm_into(lo, hi, start, row)
                for i, row in enumerate(out)]

    def changed(self, lo: int, hi: int, start: torch.Tensor) -> Changed | None:
        """For a codec whose contributions differ from the base at a few positions
        (top-k): the positions in [lo, hi) where any contribution's delta is stored, with
        every contribution's value there; None for a codec that changes every value (the
        caller decodes rows)."""
        return None


@dataclass(frozen=True)
class Changed:
    """Several contributions' values of a range [lo, hi) at the positions where any of
    them stores a delta; at every other position each one's value is the base's plus
    zero (``-0.0`` made ``+0.0``, as ``Decoder.value_into`` gives it)."""

    at: torch.Tensor  # int64, relative to lo; a position may appear more than once
    values: torch.Tensor  # float32, a row a contribution: column ``column[e]`` at ``at[e]``
    squares: list[float]  # each contribution's squared update norm of the range
    column: torch.Tensor  # int64, for each appearance in ``at``, its values' column


def take(stored: StoredForm, key: str, dtypes: tuple[torch.dtype, ...],
         length: int | None) -> int:
    """A stored tensor's layout checked from the header: its dtype, one dimension and (if
    given) its length; returns its length."""
    m = stored.meta(key)
    if m is None:
        raise CodecError("missing", key, "is not in the file")
    dtype, shape = m
    if dtype not in dtypes:
        wanted = " or ".join(_dtype_name(d) for d in dtypes)
        raise CodecError("dtype", key, f"is {_dtype_name(dtype)}, where the codec stores "
                         f"{wanted}")
    if len(shape) != 1:
        raise CodecError("layout", key, f"has shape {tuple(shape)}, where the codec "
                         "stores one dimension")
    if length is not None and shape[0] != length:
        raise CodecError("count", key, f"holds {shape[0]} values, where the tensor's "
                         f"shape needs {length}")
    return shape[0]


def _dtype_name(d: torch.dtype) -> str:

    return str(d).removeprefix("torch.")


def check_finite(t: torch.Tensor, key: str) -> None:
    import torch

    if t.numel() and not bool(torch.isfinite(t.float()).all()):
        raise CodecError("non-finite", key, "holds a value that is not finite")
